//! The command-line tool end to end.

use std::process::Command;

fn idp3() -> Command {
    Command::new(env!("CARGO_BIN_EXE_idp3"))
}

#[test]
fn sim_prints_the_documented_json_fields() {
    let out = idp3()
        .args(["sim", "--seconds", "2", "--seed", "3", "--json"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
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
    let out = idp3()
        .args([
            "bench",
            "sim",
            "--reps",
            "1",
            "--seconds",
            "1",
            "--no-peer",
            "--json",
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(v["steps_per_s"].as_f64().unwrap() > 0.0);
    assert!(v["realtime_factor"].as_f64().unwrap() > 0.0);
}
