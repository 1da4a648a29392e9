//! `idp3 deploy` end to end on a fresh checkout: a tiny 32-state / 25-action checkpoint is made
//! here, `--backend sim --dry-run` runs it through the start-up ramp and the policy and prints
//! the commands, `--record` writes an episode the reader reads back, and `--backend gr1` on a
//! build without the `gr1` feature fails naming the feature.

use std::path::{Path, PathBuf};
use std::process::Command;

use burn::backend::Flex;
use idp3::deploy::DeployConfig;
use idp3::policy::common::checkpoint::save_camera;
use idp3::policy::common::normalizer::Normalizer;
use idp3::policy::idp3::save_checkpoint;
use idp3::policy::idp3::{Idp3Config, Idp3Model};
use idp3::sensor::{CameraSpec, L515Mode};

fn temp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("idp3-deploy-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// An untrained policy of the robot's sizes, small enough to run fast.
fn tiny_checkpoint(run: &Path) {
    let cfg = Idp3Config {
        horizon: 8,
        n_action_steps: 4,
        action_dim: 25,
        state_dim: 32,
        num_points: 32,
        encoder_hidden: 8,
        encoder_out: 8,
        encoder_stages: 2,
        state_hidden: 8,
        state_out: 8,
        down_dims: vec![16, 32],
        n_groups: 4,
        step_embed_dim: 8,
        inference_steps: 2,
        ..Idp3Config::paper()
    };
    let model = Idp3Model::<Flex>::new(&cfg, &Default::default());
    save_checkpoint(
        &model,
        &cfg,
        &Normalizer::identity(25),
        &run.join("checkpoint"),
    )
    .unwrap();
    // Trained, as demonstrations record it, through the simulated L515 in its default mode.
    camera_checkpoint(run, Some(L515Mode::Qvga));
}

/// Records the camera the checkpoint in `run` was trained through (`None`: no record).
fn camera_checkpoint(run: &Path, mode: Option<L515Mode>) {
    let ckpt = run.join("checkpoint");
    save_camera(mode.map(CameraSpec::simulated).as_ref(), &ckpt).unwrap();
}

fn idp3(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_idp3"))
        .args(args)
        .output()
        .unwrap()
}

#[test]
fn the_embedded_config_is_the_default() {
    assert_eq!(DeployConfig::embedded().unwrap(), DeployConfig::default());
}

#[test]
fn the_start_up_path_follows_idp3s_reset_within_the_robots_limits() {
    use idp3::hardware::safety::resolve_limits;
    use idp3::robot::{JointLayout, RobotModel};
    let model = RobotModel::default_gr1().unwrap();
    let layout = JointLayout::state32(&model).unwrap();
    let initial = idp3::deploy::initial_pose(&model, &layout);
    let path = idp3::deploy::startup_path(&layout, &initial);
    assert_eq!(path.len(), 3);
    assert_eq!(path[2], initial);
    let at = |k: usize, name: &str| path[k][layout.index_of(name).unwrap()];
    // Upper arms turned out first, then in; elbows bent; waist and head level; hands open.
    assert_eq!(
        (at(0, "left_shoulder_yaw"), at(0, "right_shoulder_yaw")),
        (1.5, -1.5)
    );
    assert_eq!(
        (at(1, "left_shoulder_yaw"), at(1, "right_shoulder_yaw")),
        (0.0, 0.0)
    );
    for (k, q) in path[..2].iter().enumerate() {
        assert_eq!(at(k, "left_elbow_pitch"), -1.6);
        assert_eq!(at(k, "right_shoulder_pitch"), -std::f32::consts::PI / 12.0);
        assert_eq!(at(k, "waist_pitch"), 0.0);
        assert_eq!(at(k, "head_pitch"), 0.0);
        assert!(q[20..].iter().all(|&u| u == 1.0));
    }
    let cfg = DeployConfig::default();
    let lim = resolve_limits(&layout, &cfg.safety(), "gr1").unwrap();
    for (k, q) in path.iter().enumerate() {
        for (i, v) in q.iter().enumerate() {
            assert!(
                *v >= lim.lower[i] - 1e-6 && *v <= lim.upper[i] + 1e-6,
                "waypoint {k}: {} = {v}",
                layout.names()[i]
            );
        }
    }
}

#[test]
fn config_errors_name_file_and_field() {
    let e = DeployConfig::parse("[watchdog]\nstate_max_agee = 1.0\n", "x.toml").unwrap_err();
    let m = e.to_string();
    assert!(m.contains("x.toml") && m.contains("state_max_agee"), "{m}");
    let e = DeployConfig::parse("[robot]\nip = \"robot.local\"\n", "y.toml").unwrap_err();
    assert!(
        e.to_string().contains("`robot.ip` = \"robot.local\""),
        "{e}"
    );
    let e = DeployConfig::parse("[watchdog]\nstate_max_age = -1.0\n", "z.toml").unwrap_err();
    assert!(e.to_string().contains("state_max_age"), "{e}");
    let e = DeployConfig::parse(
        "[robot.gains]\npd_control_kp = [0.2]\npd_control_kd = [0.02]\n",
        "g.toml",
    )
    .unwrap_err();
    assert!(
        e.to_string()
            .contains("`robot.gains.pd_control_kp` = [0.2]: has 1 values"),
        "{e}"
    );
    let e = DeployConfig::parse(
        "[limits]\nposition_overrides = [[\"left_knee\", 0.0, 1.0]]\n",
        "w.toml",
    )
    .unwrap_err();
    assert!(e.to_string().contains("left_knee"), "{e}");
}

#[test]
fn sim_dry_run_end_to_end_with_a_recording() {
    let dir = temp("dry");
    tiny_checkpoint(&dir);
    let cfg = dir.join("deploy.toml");
    std::fs::write(&cfg, "startup_seconds = 0.2\n").unwrap();
    let mcap = dir.join("run.mcap");
    let out = idp3(&[
        "deploy",
        "--backend",
        "sim",
        "--dry-run",
        "--checkpoint",
        dir.to_str().unwrap(),
        "--config",
        cfg.to_str().unwrap(),
        "--steps",
        "10",
        "--record",
        mcap.to_str().unwrap(),
    ]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "stdout: {stdout}\nstderr: {stderr}");
    assert!(
        stdout.contains("dry-run would enable the motors"),
        "{stdout}"
    );
    // 3 start-up ticks, 10 policy ticks and the final hold.
    let commands = stdout
        .lines()
        .filter(|l| l.contains("would command"))
        .count();
    assert_eq!(commands, 14, "{stdout}");
    assert!(stdout.contains("left_elbow_pitch="), "{stdout}");
    assert!(
        stdout.contains("(dry run): 3 start-up ticks, 10 policy ticks"),
        "{stdout}"
    );
    let (meta, frames) = idp3::record::read_episode(&mcap).unwrap();
    assert_eq!(meta.task, "deploy");
    assert_eq!(frames.len(), 10);
    assert_eq!(frames[0].state.len(), 32);
    assert_eq!(frames[0].action.len(), 25);
    assert_eq!(frames[0].ego_cloud.len(), 32);
}

/// A run directory with the tiny checkpoint and a deploy config of `toml`; returns the config.
fn sim_run_dir(dir: &Path, toml: &str) -> PathBuf {
    tiny_checkpoint(dir);
    let cfg = dir.join("deploy.toml");
    std::fs::write(&cfg, toml).unwrap();
    cfg
}

/// `deploy --backend sim` of the run in `dir` with `cfg` for `steps` ticks.
fn sim_deploy_args(dir: &Path, cfg: &Path, steps: u64) -> Vec<String> {
    [
        "deploy",
        "--backend",
        "sim",
        "--checkpoint",
        dir.to_str().unwrap(),
        "--config",
        cfg.to_str().unwrap(),
        "--steps",
        &steps.to_string(),
    ]
    .map(String::from)
    .to_vec()
}

/// A checkpoint that records no camera, or another camera than the run's, is refused before the
/// backend starts: the message names the file or both cameras.
#[test]
fn deploy_refuses_a_camera_the_policy_was_not_trained_through() {
    let dir = temp("camera");
    let cfg = sim_run_dir(&dir, "startup_seconds = 0.2\n");
    let args = sim_deploy_args(&dir, &cfg, 2);
    let run = |args: &[String]| {
        let out = idp3(&args.iter().map(String::as_str).collect::<Vec<_>>());
        (
            out.status.success(),
            String::from_utf8_lossy(&out.stderr).to_string(),
        )
    };
    // The positive case: the simulated camera the policy was trained through.
    let (ok, stderr) = run(&args);
    assert!(ok, "{stderr}");
    // Trained through the VGA mode, deployed on QVGA.
    camera_checkpoint(&dir, Some(L515Mode::Vga));
    let (ok, stderr) = run(&args);
    assert!(!ok);
    assert!(
        stderr.contains("640x480") && stderr.contains("320x240") && stderr.contains("camera_mode"),
        "{stderr}"
    );
    // ... and deployed on VGA: accepted.
    std::fs::write(
        &cfg,
        "startup_seconds = 0.2\n[sim]\ncamera_mode = \"vga\"\n",
    )
    .unwrap();
    let (ok, stderr) = run(&args);
    assert!(ok, "{stderr}");
    // No camera recorded at all.
    camera_checkpoint(&dir, None);
    let (ok, stderr) = run(&args);
    assert!(!ok);
    assert!(
        stderr.contains("records no camera") && stderr.contains("camera.json"),
        "{stderr}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_dry_run_is_never_stopped_by_the_tracking_check() {
    // Regression: nothing is sent in a dry run, so the robot stays put while the targets move;
    // the tracking check tripped after ten reads.
    let dir = temp("dry-long");
    let cfg = sim_run_dir(&dir, "startup_seconds = 0.2\n");
    let mut args = sim_deploy_args(&dir, &cfg, 40);
    args.push("--dry-run".into());
    let out = idp3(&args.iter().map(String::as_str).collect::<Vec<_>>());
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "stdout: {stdout}\nstderr: {stderr}");
    assert!(stdout.contains("40 policy ticks"), "{stdout}");
    std::fs::remove_dir_all(&dir).ok();
}

/// The real signal handler: a child `idp3 deploy --backend sim` sent SIGINT mid-run holds with the
/// motors on, ends the run, reports why and exits with an error status of its own (not killed by
/// the signal).
#[cfg(unix)]
#[test]
fn sigint_holds_and_exits_cleanly() {
    use std::io::Read;
    let dir = temp("sigint");
    // The untrained policy flails the arms into the table, which the tracking check would
    // (rightly) stop before the signal comes.
    let cfg = sim_run_dir(
        &dir,
        "startup_seconds = 0.2\n[watchdog]\ntracking_tolerance = 0.0\n",
    );
    let mut args = sim_deploy_args(&dir, &cfg, 1_000_000);
    args.push("--json".into());
    let mut child = Command::new(env!("CARGO_BIN_EXE_idp3"))
        .args(&args)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // Well into the policy phase (each tick renders the camera and runs the policy).
    std::thread::sleep(std::time::Duration::from_secs(4));
    assert!(child.try_wait().unwrap().is_none(), "the run ended early");
    // SAFETY: sending a signal to our own child process.
    assert_eq!(unsafe { libc::kill(child.id() as i32, libc::SIGINT) }, 0);
    let status = child.wait().unwrap();
    let mut stdout = String::new();
    child
        .stdout
        .take()
        .unwrap()
        .read_to_string(&mut stdout)
        .unwrap();
    let mut stderr = String::new();
    child
        .stderr
        .take()
        .unwrap()
        .read_to_string(&mut stderr)
        .unwrap();
    assert_eq!(status.code(), Some(1), "{status:?}\nstderr: {stderr}");
    assert!(stderr.contains("interrupted (Ctrl-C)"), "{stderr}");
    let start = stdout.find('{').unwrap();
    let report: serde_json::Value = serde_json::from_str(&stdout[start..]).unwrap();
    let events: Vec<&str> = report["watchdog_events"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["event"].as_str().unwrap())
        .collect();
    assert_eq!(events, ["hold", "held"], "{report}");
    assert_eq!(
        report["watchdog_events"][0]["reason"]["reason"],
        "interrupted"
    );
    assert!(report["policy_ticks"].as_u64().unwrap() > 0, "{report}");
    std::fs::remove_dir_all(&dir).ok();
}

#[cfg(not(feature = "gr1"))]
#[test]
fn gr1_without_the_feature_names_it() {
    let dir = temp("gr1");
    let out = idp3(&[
        "deploy",
        "--backend",
        "gr1",
        "--dry-run",
        "--checkpoint",
        dir.to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("--features gr1") && stderr.contains("GR1 backend"),
        "{stderr}"
    );
}
