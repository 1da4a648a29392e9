//! Closed-loop evaluation: replaying a staged demonstration through `evaluate` counts exactly the
//! rounds, grasps and attempts the demonstration's monitors counted, deterministically.

use std::collections::VecDeque;

use idp3::demos::{generate_one, DemoConfig};
use idp3::eval::{evaluate, EvalConfig};
use idp3::policy::{Observation, Policy, PolicyError};
use idp3::scene::Scene;
use idp3::sensor::{CameraSpec, L515Mode, View};
use idp3::sim::task::TaskKind;
use idp3::util::rng::Rng;

/// Plays recorded actions back in chunks, ignoring what it sees.
struct Replay {
    actions: VecDeque<Vec<f32>>,
    all: Vec<Vec<f32>>,
    frames_seen: usize,
}

impl Policy for Replay {
    fn reset(&mut self) {
        self.actions = self.all.iter().cloned().collect();
    }
    fn observe(&mut self, obs: &Observation) -> Result<(), PolicyError> {
        assert_eq!(obs.points.len(), 64);
        assert_eq!(obs.state.len(), 32);
        self.frames_seen += 1;
        Ok(())
    }
    fn n_obs_steps(&self) -> usize {
        2
    }
    fn num_points(&self) -> usize {
        64
    }
    fn act(&mut self, obs: &Observation) -> Result<Vec<Vec<f32>>, PolicyError> {
        self.observe(obs)?;
        let n = self.actions.len().min(15);
        let mut chunk: Vec<Vec<f32>> = self.actions.drain(..n).collect();
        if chunk.is_empty() {
            chunk.push(self.all.last().cloned().unwrap_or_default());
        }
        Ok(chunk)
    }
}

#[test]
fn evaluation_counts_what_the_staged_episode_counted() {
    let scene = Scene::lab();
    let seed = 21;
    // The evaluator's first episode runs the scene instance of this seed.
    let episode_seed = Rng::derive(seed, "eval-0").next_u64();
    let dir = std::env::temp_dir().join(format!("idp3-eval-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let demo = dir.join("demo.mcap");
    let config = DemoConfig {
        rounds: 2,
        max_seconds: 80.0,
        points: 500,
        ..DemoConfig::default()
    };
    let (stats, seconds, _) = generate_one(
        &scene,
        "lab",
        TaskKind::PickPlace,
        View::Ego,
        episode_seed,
        0,
        &config,
        &demo,
        None,
        &mut |_, _| {},
    )
    .unwrap();
    let (_, frames) = idp3::record::read_episode(&demo).unwrap();
    let ticks = frames.len() as u64;
    assert!((seconds - ticks as f64 / 15.0).abs() < 1e-9);
    let actions: Vec<Vec<f32>> = frames.iter().map(|f| f.action.clone()).collect();
    let mut results = Vec::new();
    for run in 0..2 {
        let mut policy = Replay {
            actions: VecDeque::new(),
            all: actions.clone(),
            frames_seen: 0,
        };
        let out = dir.join(format!("eval{run}"));
        let s = evaluate(
            &mut policy,
            &scene,
            TaskKind::PickPlace,
            View::Ego,
            seed,
            &EvalConfig {
                episodes: 1,
                steps: ticks,
                // The second run records its episode: the recording changes nothing.
                record: run == 1,
                ..EvalConfig::default()
            },
            &out,
            |_, _, _| {},
        )
        .unwrap();
        if run == 1 {
            let (meta, rec) = idp3::record::read_episode(&out.join("episode_000.mcap")).unwrap();
            assert_eq!(meta.task, "pick_place");
            assert_eq!(rec.len() as u64, ticks);
            let ends = rec
                .iter()
                .flat_map(|f| &f.events)
                .filter(|e| e["event"] == "round_end")
                .count();
            assert_eq!(ends as u32, s.rounds);
            // The frames the policy saw carry their cloud; the others none.
            let seen = rec.iter().filter(|f| !f.ego_cloud.is_empty()).count();
            assert_eq!(seen, policy.frames_seen);
            assert!(rec
                .iter()
                .all(|f| f.action.len() == 25 && f.state.len() == 32));
        }
        assert_eq!(
            (s.rounds, s.successes, s.attempts),
            (stats.rounds, stats.successes, stats.attempts)
        );
        assert_eq!(s.grasps, format!("{}/{}", stats.successes, stats.attempts));
        // Frames are taken only for policy calls and the tick before each.
        assert!(policy.frames_seen as u64 <= 2 * (ticks / 15 + 1));
        assert!(out.join("eval.json").exists() && out.join("episodes.jsonl").exists());
        results.push((s.rounds, s.successes, s.attempts, s.episodes[0].sim_seconds));
    }
    assert_eq!(results[0], results[1]);
    std::fs::remove_dir_all(&dir).ok();
}

/// Each method trains on recorded third-person demonstrations (camera-frame cloud, world-frame
/// FPS cloud, RGB image) and drives the simulated robot through `evaluate`, which renders the
/// observation each one asks for.
#[test]
fn every_method_trains_on_demonstrations_and_evaluates() {
    use idp3::data::episode_data_from_dataset;
    use idp3::policy::dp::DpConfig;
    use idp3::policy::idp3::{EncoderKind, Idp3Config};
    use idp3::policy::{load_policy, train_policy, CloudFrame, PolicyConfig};
    let scene = Scene::lab();
    let dir = std::env::temp_dir().join(format!("idp3-eval-methods-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.join("demos")).unwrap();
    let config = DemoConfig {
        rounds: 1,
        max_seconds: 80.0,
        points: 300,
        world_points: 128,
        ..DemoConfig::default()
    };
    generate_one(
        &scene,
        "lab",
        TaskKind::PickPlace,
        View::Third,
        5,
        0,
        &config,
        &dir.join("demos/demo-000.mcap"),
        None,
        &mut |_, _| {},
    )
    .unwrap();
    let ds = idp3::record::Dataset::load(&dir.join("demos")).unwrap();
    let small = Idp3Config {
        horizon: 8,
        n_action_steps: 7,
        num_points: 64,
        encoder_hidden: 8,
        encoder_out: 8,
        encoder_stages: 2,
        state_hidden: 8,
        state_out: 8,
        down_dims: vec![16, 32],
        n_groups: 4,
        step_embed_dim: 8,
        ..Idp3Config::paper()
    };
    let methods = [
        PolicyConfig::Idp3(small.clone()),
        PolicyConfig::Dp3(Idp3Config {
            encoder: EncoderKind::Linear,
            ..small.clone()
        }),
        PolicyConfig::Dp(DpConfig {
            horizon: 8,
            n_action_steps: 7,
            image_size: 32,
            crop_size: 28,
            resnet_width: 8,
            down_dims: vec![16, 32],
            n_groups: 4,
            step_embed_dim: 8,
            ..DpConfig::paper()
        }),
    ];
    for cfg in methods {
        let inputs = cfg.inputs();
        let data = episode_data_from_dataset(&ds, &inputs).unwrap();
        assert_eq!(data.frames(), ds.num_frames());
        match inputs.cloud {
            Some(CloudFrame::World) => assert_eq!(data.points_per_frame, 128),
            Some(CloudFrame::Camera) => assert_eq!(data.points_per_frame, 300),
            None => assert_eq!((data.image_size, data.points.len()), (224, 0)),
        }
        let run = dir.join(cfg.method().name());
        let tc = idp3::policy::TrainConfig {
            steps: 2,
            batch_size: 4,
            ..Default::default()
        };
        train_policy(&cfg, &tc, &data, &run, false, |_, _| true).unwrap();
        let mut policy = load_policy(&run, 0).unwrap();
        assert_eq!(policy.inputs(), inputs);
        // The demonstrations' camera travels with the policy, and an evaluation through another
        // camera is refused before it starts, naming both.
        let qvga = CameraSpec::simulated(L515Mode::Qvga);
        assert_eq!(data.camera.as_ref(), Some(&qvga));
        assert_eq!(policy.camera(), Some(&qvga), "{:?}", cfg.method());
        // One episode of 16 ticks through the camera of `mode`, into `run/name`.
        let mut eval_through = |mode: L515Mode, name: &str| {
            evaluate(
                policy.as_mut(),
                &scene,
                TaskKind::PickPlace,
                View::Third,
                3,
                &EvalConfig {
                    episodes: 1,
                    steps: 16,
                    camera_mode: mode,
                    ..EvalConfig::default()
                },
                &run.join(name),
                |_, _, _| {},
            )
        };
        let refused = eval_through(L515Mode::Vga, "eval-vga")
            .unwrap_err()
            .to_string();
        assert!(
            refused.contains("320x240") && refused.contains("640x480"),
            "{refused}"
        );
        assert!(!run.join("eval-vga").exists(), "nothing is written");
        let s = eval_through(L515Mode::Qvga, "eval").unwrap();
        assert_eq!(s.episodes[0].policy_calls, 3, "{:?}", cfg.method());
    }
    // The same through the command line: `train --demos` and `eval` of the stored config.
    let run = dir.join("cli-dp3");
    let cfg_file = dir.join("dp3.json");
    let tagged = PolicyConfig::Dp3(Idp3Config {
        encoder: EncoderKind::Linear,
        ..small
    });
    std::fs::write(&cfg_file, serde_json::to_vec(&tagged).unwrap()).unwrap();
    let cli = |args: &[&str]| {
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_idp3"))
            .args(args)
            .output()
            .unwrap();
        assert!(
            o.status.success(),
            "{args:?}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        o.stdout
    };
    let (demos, run_s) = (dir.join("demos"), run.to_str().unwrap().to_string());
    cli(&[
        "train",
        "--config",
        cfg_file.to_str().unwrap(),
        "--demos",
        demos.to_str().unwrap(),
        "--out",
        &run_s,
        "--steps",
        "2",
        "--batch-size",
        "2",
    ]);
    let out = cli(&[
        "eval",
        "--checkpoint",
        &run_s,
        "--view",
        "third",
        "--episodes",
        "1",
        "--steps",
        "4",
        "--json",
    ]);
    let v: serde_json::Value = serde_json::from_slice(&out).unwrap();
    assert_eq!(v["episodes"][0]["policy_calls"], 1);
    std::fs::remove_dir_all(&dir).ok();
}

/// Demonstrations recorded through different cameras cannot train one policy: loading them names
/// both recordings and both cameras.
#[test]
fn demonstrations_of_two_cameras_are_refused_naming_both() {
    use idp3::data::episode_data_from_dataset;
    use idp3::policy::{Method, PolicyConfig, Profile};
    let scene = Scene::lab();
    let dir = std::env::temp_dir().join(format!("idp3-eval-cameras-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    for (index, mode) in [L515Mode::Qvga, L515Mode::Vga].into_iter().enumerate() {
        let config = DemoConfig {
            rounds: 1,
            max_seconds: 60.0,
            points: 64,
            camera_mode: mode,
            ..DemoConfig::default()
        };
        generate_one(
            &scene,
            "lab",
            TaskKind::PickPlace,
            View::Ego,
            index as u64,
            index,
            &config,
            &dir.join(format!("demo-{index:03}.mcap")),
            None,
            &mut |_, _| {},
        )
        .unwrap();
    }
    let ds = idp3::record::Dataset::load(&dir).unwrap();
    let inputs = PolicyConfig::profile(Method::Idp3, Profile::Cpu).inputs();
    let err = episode_data_from_dataset(&ds, &inputs)
        .unwrap_err()
        .to_string();
    for needle in ["demo-000.mcap", "demo-001.mcap", "320x240", "640x480"] {
        assert!(err.contains(needle), "{needle} not in: {err}");
    }
    // Training reads the recordings one at a time, and refuses them the same way.
    let paths = idp3::record::episode_paths(&dir).unwrap();
    let by_file = idp3::data::episode_data_from_files(&dir, &paths, &inputs)
        .unwrap_err()
        .to_string();
    assert_eq!(by_file, err);
    std::fs::remove_dir_all(&dir).ok();
}
