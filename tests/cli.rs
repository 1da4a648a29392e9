//! The command-line tool end to end.

use std::process::Command;

fn idp3() -> Command {
    Command::new(env!("CARGO_BIN_EXE_idp3"))
}

/// Runs the tool, requires success, and parses its JSON output.
fn run_json(args: &[&str]) -> serde_json::Value {
    let out = idp3().args(args).output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn sim_prints_the_documented_json_fields() {
    let v = run_json(&["sim", "--seconds", "2", "--seed", "3", "--json"]);
    for field in [
        "sim_seconds",
        "wall_seconds",
        "realtime_factor",
        "physics_step_s",
        "mean_contacts",
        "tracking_rms_rad",
    ] {
        assert!(v[field].is_number(), "field {field} in {v}");
    }
    assert!((v["sim_seconds"].as_f64().unwrap() - 2.0).abs() < 1e-6);
    assert!(v["tracking_rms_rad"].as_f64().unwrap() < 0.02);
}

#[test]
fn sim_with_a_bad_scene_fails_cleanly_naming_the_problem() {
    let dir = std::env::temp_dir().join(format!("idp3-cli-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let bad = dir.join("bad.toml");
    let lab =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/scenes/lab.toml")).unwrap();
    std::fs::write(&bad, lab.replace("mass = 0.08", "mass = -1.0")).unwrap();
    let out = idp3()
        .args(["sim", "--seconds", "1", "--scene"])
        .arg(&bad)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("bad.toml") && err.contains("objects[0].mass") && err.contains("-1"),
        "{err}"
    );
    assert!(!err.contains("panicked"), "{err}");
    let out = idp3()
        .args(["sim", "--scene", "/nonexistent/x.toml"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nonexistent/x.toml"));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn bench_sim_without_peer_prints_json() {
    let v = run_json(&[
        "bench",
        "sim",
        "--reps",
        "1",
        "--seconds",
        "1",
        "--no-peer",
        "--json",
    ]);
    assert!(v["steps_per_s"].as_f64().unwrap() > 0.0);
    assert!(v["realtime_factor"].as_f64().unwrap() > 0.0);
}

#[test]
fn render_writes_the_pictures_and_clouds() {
    let dir = std::env::temp_dir().join(format!("idp3-render-test-{}", std::process::id()));
    for view in ["ego", "third"] {
        let out = dir.join(view);
        let o = idp3()
            .args(["render", "--view", view, "--mode", "qvga", "--out"])
            .arg(&out)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        for f in [
            "depth.png",
            "rgb_sensor.png",
            "rgb_224.png",
            "labels.png",
            "cloud.png",
            "cloud_camera_frame.ply",
            "cloud_world_frame_fps1024.ply",
        ] {
            let p = out.join(f);
            assert!(
                std::fs::metadata(&p)
                    .map(|m| m.len() > 100)
                    .unwrap_or(false),
                "{}",
                p.display()
            );
        }
        let ply = std::fs::read_to_string(out.join("cloud_camera_frame.ply")).unwrap();
        assert!(ply.contains("element vertex 10000"));
        let png = std::fs::read(out.join("rgb_224.png")).unwrap();
        assert_eq!(&png[1..4], b"PNG");
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn bench_policy_measures_each_method_on_the_network_describe_counts() {
    for method in ["dp", "dp3"] {
        let bench = run_json(&[
            "bench",
            "policy",
            "--method",
            method,
            "--batch",
            "2",
            "--iters",
            "1",
            "--no-peer",
            "--json",
        ]);
        let described = run_json(&[
            "policy",
            "describe",
            "--method",
            method,
            "--profile",
            "cpu",
            "--json",
        ]);
        assert_eq!(bench["method"], method, "{bench}");
        assert_eq!(bench["params"], described["total"], "{method}: {bench}");
        for field in ["train_samples_per_s", "infer_ms", "infer_cached_ms"] {
            let v = bench[field].as_f64().unwrap_or(f64::NAN);
            assert!(v.is_finite() && v > 0.0, "{method} {field}: {bench}");
        }
        // The FLOP count walks the same layers the model has, and the rate is a fraction of a peak.
        assert_eq!(
            bench["flops"]["params"], bench["params"],
            "{method}: {bench}"
        );
        let fraction = bench["train_peak_fraction"].as_f64().unwrap_or(f64::NAN);
        assert!(fraction > 0.0 && fraction <= 1.0, "{method}: {bench}");
        assert!(
            bench.get("torch").is_none(),
            "--no-peer ran the peer: {bench}"
        );
    }
}

#[test]
fn eval_runs_the_operator_controls_without_a_checkpoint() {
    let dir = std::env::temp_dir().join(format!("idp3-cli-controls-{}", std::process::id()));
    for controller in ["operator", "blind-operator"] {
        let out = dir.join(controller);
        let v = run_json(&[
            "eval",
            "--controller",
            controller,
            "--episodes",
            "1",
            "--steps",
            "300",
            "--out",
            out.to_str().unwrap(),
            "--json",
        ]);
        assert!(v["rounds"].is_number() && v["attempts"].is_number(), "{v}");
        assert!(out.join("eval.json").exists(), "{controller}");
    }
    // A misspelt controller is refused, naming the choices.
    let o = idp3()
        .args(["eval", "--controller", "blindop"])
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("blind-operator"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

/// `--live` in a build without the feature says how to get it, before the run does anything;
/// a bad address is refused by value in any build.
#[test]
fn live_fails_clearly_without_the_feature_or_with_a_bad_address() {
    let bad = idp3()
        .args(["sim", "--seconds", "1", "--live=localhost:1"])
        .output()
        .unwrap();
    assert!(!bad.status.success());
    assert!(
        String::from_utf8_lossy(&bad.stderr).contains("'localhost:1' is not IP:PORT"),
        "{}",
        String::from_utf8_lossy(&bad.stderr)
    );
    if cfg!(feature = "live") {
        return;
    }
    let out = idp3()
        .args(["sim", "--seconds", "1", "--json", "--live"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(out.stdout.is_empty(), "the run did not start");
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("--features live"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}
