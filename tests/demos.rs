//! Tasks, the scripted operator and demonstration recording: the operator succeeds in the lab,
//! monitors count staged events, recordings are deterministic and export to iDP3's zarr layout.

use std::path::PathBuf;
use std::process::Command;

use idp3::demos::{generate, stats_from_frames, DemoConfig};
use idp3::robot::{JointLayout, RobotModel, Side};
use idp3::scene::Scene;
use idp3::sensor::View;
use idp3::sim::task::{self, Outcome, TaskEvent, TaskKind};
use idp3::sim::{SimConfig, Simulator};

fn temp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("idp3-demos-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn quick_config(rounds: u32) -> DemoConfig {
    DemoConfig {
        rounds,
        max_seconds: 40.0 * rounds as f64,
        points: 2000,
        ..DemoConfig::default()
    }
}

#[test]
fn scripted_operator_succeeds_on_nine_in_ten_rounds_in_the_lab() {
    let out = temp("success");
    let scene = Scene::lab();
    let s = generate(
        &scene,
        "lab",
        TaskKind::PickPlace,
        View::Ego,
        1,
        3,
        &quick_config(10),
        &out,
        None,
        |_, _| {},
    )
    .unwrap();
    assert_eq!(s.successes, 10);
    let rate = s.successes as f64 / s.rounds as f64;
    assert!(
        rate >= 0.9,
        "{} successes in {} rounds",
        s.successes,
        s.rounds
    );
    assert!(s.attempts >= s.successes);
    // The recording's events give the same counts.
    let (_, frames) = idp3::record::read_episode(&s.files[0]).unwrap();
    let st = stats_from_frames(&frames);
    assert_eq!(
        (st.rounds, st.successes, st.attempts),
        (s.rounds, s.successes, s.attempts)
    );
    // Every frame carries what iDP3 records.
    let f = &frames[frames.len() / 2];
    assert_eq!(f.state.len(), 32);
    assert_eq!(f.action.len(), 25);
    assert_eq!(f.ego_cloud.len(), 2000);
    assert_eq!(f.rgb.as_ref().unwrap().pixels.len(), 224 * 224);
    assert!(f.poses.iter().any(|p| p.name == "cup"));
    std::fs::remove_dir_all(&out).ok();
}

#[test]
fn same_seed_gives_a_byte_identical_recording_and_runs_resume() {
    let scene = Scene::lab();
    let mut bytes = Vec::new();
    for k in 0..2 {
        let out = temp(&format!("det{k}"));
        let s = generate(
            &scene,
            "lab",
            TaskKind::PickPlace,
            View::Third,
            1,
            11,
            &quick_config(1),
            &out,
            None,
            |_, _| {},
        )
        .unwrap();
        bytes.push(std::fs::read(&s.files[0]).unwrap());
        // A second run over the same directory finds the demonstration complete.
        let again = generate(
            &scene,
            "lab",
            TaskKind::PickPlace,
            View::Third,
            1,
            11,
            &quick_config(1),
            &out,
            None,
            |_, _| panic!("nothing should be generated"),
        )
        .unwrap();
        assert_eq!(again.resumed, 1);
        assert_eq!(again.successes, s.successes);
        // A run that generated nothing has no rate (it printed 0.0 before); one that did has.
        assert_eq!(again.realtime_per_core, None);
        assert!(s.realtime_per_core.is_some_and(|r| r > 0.0), "{s:?}");
        if k == 1 {
            // The recording exports to iDP3's zarr layout.
            let zarr = out.join("train.zarr");
            let o = Command::new(env!("CARGO_BIN_EXE_idp3"))
                .args(["export", "zarr"])
                .arg(&out)
                .arg("--out")
                .arg(&zarr)
                .output()
                .unwrap();
            assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
            let store = idp3::data::read_replay_store(&zarr).unwrap();
            let t = store.episode_ends[0];
            assert_eq!(store.state.len(), t * 32);
            assert_eq!(store.action.len(), t * 25);
            assert_eq!(store.points_per_frame, 2000);
            assert_eq!(store.point_cloud.len(), t * 2000 * 6);
            let img = store.img.unwrap();
            assert_eq!(
                (img.height, img.width, img.rgb.len()),
                (224, 224, t * 224 * 224 * 3)
            );
        }
        std::fs::remove_dir_all(&out).ok();
    }
    assert_eq!(bytes[0], bytes[1]);
}

/// The lab with the distance-only capture rule, so a cup staged in the air is taken at once (the
/// contact rule is tested in `tests/grasp.rs`; this test is about the monitor).
fn lab_sim() -> (Scene, Simulator) {
    let scene = Scene::lab();
    let mut config = SimConfig::default();
    config.grasp.require_contact = false;
    let sim = Simulator::new(
        &scene,
        &scene.sample(0),
        RobotModel::default_gr1().unwrap(),
        config,
    )
    .unwrap();
    (scene, sim)
}

/// Commands the right hand closed (1) or open (0) at once, the rest at the current pose.
fn set_right_hand(sim: &mut Simulator, closed: bool) {
    let layout = JointLayout::state32(sim.model()).unwrap();
    let mut ch = sim.channel_positions();
    for (i, c) in layout.channels().iter().enumerate() {
        if c.name.starts_with("right_hand_") {
            ch[i] = if closed { 0.0 } else { 1.0 };
        }
    }
    sim.command(&ch, 0.0).unwrap();
}

#[test]
fn pick_place_monitor_counts_a_staged_grasp_and_drop() {
    let (scene, mut sim) = lab_sim();
    let mut t = task::build(TaskKind::PickPlace, &scene, 0).unwrap();
    sim.advance(0.2).unwrap();
    assert!(t.update(&mut sim).is_empty());
    // Closing the hand far from the cup is no attempt.
    set_right_hand(&mut sim, true);
    sim.advance(0.1).unwrap();
    let ev = t.update(&mut sim);
    assert!(ev.is_empty(), "{ev:?}");
    assert!(sim.held(Side::Right).is_none());
    set_right_hand(&mut sim, false);
    sim.advance(0.1).unwrap();
    t.update(&mut sim);
    // Stage the cup in the open hand (in the air) and close it: an attempt, a grasp, a lift.
    let g = sim.grasp_point(Side::Right);
    sim.place_object(0, [g.x as f64, g.y as f64, g.z as f64 - 0.045], 0.0);
    set_right_hand(&mut sim, true);
    sim.step().unwrap();
    assert_eq!(sim.held(Side::Right).map(|h| h.object), Some(0));
    sim.advance(0.1).unwrap();
    let ev = t.update(&mut sim);
    assert!(
        ev.contains(&TaskEvent::GraspAttempt {
            round: 0,
            hand: Side::Right
        }),
        "{ev:?}"
    );
    assert!(
        ev.contains(&TaskEvent::Lifted {
            round: 0,
            hand: Side::Right
        }),
        "{ev:?}"
    );
    assert_eq!(t.stats().attempts, 1);
    // Open the hand high above the table: the cup falls, a drop, no success.
    set_right_hand(&mut sim, false);
    let mut outcome = None;
    for _ in 0..60 {
        sim.advance(1.0 / 15.0).unwrap();
        for e in t.update(&mut sim) {
            if let TaskEvent::RoundEnd {
                outcome: o,
                success,
                ..
            } = e
            {
                assert!(!success);
                outcome = Some(o);
            }
        }
        if outcome.is_some() {
            break;
        }
    }
    let o = outcome.expect("the round ends");
    assert!(
        matches!(o, Outcome::Dropped | Outcome::KnockedOver),
        "{o:?}"
    );
    assert_eq!(t.stats().rounds, 1);
    assert_eq!(t.stats().successes, 0);
    // The cup respawns in its region once the hand is clear.
    let mut respawned = false;
    for _ in 0..30 {
        sim.advance(1.0 / 15.0).unwrap();
        if t.update(&mut sim)
            .iter()
            .any(|e| matches!(e, TaskEvent::Respawn { .. }))
        {
            respawned = true;
            break;
        }
    }
    assert!(respawned);
    let p = sim.object_pose(0).translation;
    let spawn = &scene.objects[0].spawn;
    assert!((p.x as f64 - spawn.center[0]).abs() <= spawn.size[0] / 2.0 + 1e-3);
    assert!((p.y as f64 - spawn.center[1]).abs() <= spawn.size[1] / 2.0 + 1e-3);
}

#[test]
fn tasks_name_the_object_a_scene_lacks() {
    let scene = Scene::lab();
    let e = task::build(TaskKind::Wipe, &scene, 0)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("sponge") && e.contains("lab"), "{e}");
    let e = task::build(TaskKind::Pour, &scene, 0)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("bowl"), "{e}");
}

#[test]
fn demos_command_prints_the_json_summary() {
    let out = temp("cli");
    let cfg = out.with_extension("toml");
    std::fs::write(&cfg, "points = 1000\nmax_seconds = 60.0\n").unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_idp3"))
        .args([
            "demos",
            "--task",
            "pick_place",
            "--view",
            "ego",
            "--demos",
            "1",
            "--rounds",
            "1",
        ])
        .args(["--seed", "5", "--json", "--config"])
        .arg(&cfg)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    for k in [
        "rounds",
        "successes",
        "attempts",
        "sim_seconds",
        "wall_seconds",
        "files",
    ] {
        assert!(v.get(k).is_some(), "missing {k} in {v}");
    }
    assert_eq!(v["successes"], 1);
    // A config with an unknown field is refused by name.
    std::fs::write(&cfg, "pointz = 1000\n").unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_idp3"))
        .args(["demos", "--rounds", "1", "--config"])
        .arg(&cfg)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("pointz"), "{err}");
    std::fs::remove_dir_all(&out).ok();
    std::fs::remove_file(&cfg).ok();
}

#[test]
fn the_operator_wipes_dirt_off_the_table_with_the_sponge() {
    // Through evaluation (rounds are scored whether or not they reach the success fraction).
    // Regression: with the dirt 18 cm to the sponge's left the far row lay beyond the right
    // arm's downward reach and the operator cleaned about half the marks; laid beside the sponge
    // (`wipe::DIRT_OFFSET`) it cleans about four in five.
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/scenes/lab_wipe.toml");
    let scene = Scene::load(std::path::Path::new(path)).unwrap();
    let out = temp("wipe");
    let s = idp3::eval::evaluate_controller(
        idp3::eval::EvalController::operator(),
        &scene,
        TaskKind::Wipe,
        View::Ego,
        0,
        &idp3::eval::EvalConfig {
            episodes: 1,
            steps: 700,
            ..Default::default()
        },
        &out,
        None,
        |_, _, _| {},
    )
    .unwrap();
    assert!(s.rounds >= 2, "{s:?}");
    assert!(s.mean_score >= 0.7, "{s:?}");
    std::fs::remove_dir_all(&out).ok();
}

/// Regression (particles poured onto the table and floor): rolling the forearm swings the held
/// cup around the wrist, 17 cm away from the bowl at full roll. The operator now steers the seen
/// mouth of the cup over the bowl while it pours, and carries the cup away before lowering it.
#[test]
fn the_operator_pours_particles_into_the_bowl() {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/scenes/lab_pour.toml");
    let scene = Scene::load(std::path::Path::new(path)).unwrap();
    let out = temp("pour");
    let s = generate(
        &scene,
        path,
        TaskKind::Pour,
        View::Ego,
        1,
        0,
        &quick_config(2),
        &out,
        None,
        |_, _| {},
    )
    .unwrap();
    assert_eq!(s.successes, 2, "{s:?}");
    // Most of the particles of every round end in the bowl.
    assert!(s.mean_score >= 0.6, "mean score {}", s.mean_score);
    std::fs::remove_dir_all(&out).ok();
}

#[test]
fn resized_rgb_keeps_flat_colours_and_corners() {
    let (w, h) = (320u32, 240u32);
    let img: Vec<[u8; 3]> = (0..w * h)
        .map(|i| {
            if i % w < w / 2 {
                [200, 10, 10]
            } else {
                [10, 10, 200]
            }
        })
        .collect();
    let out = idp3::sensor::resize_rgb(&img, w, h, 224, 224);
    assert_eq!(out.len(), 224 * 224);
    assert_eq!(out[0], [200, 10, 10]);
    assert_eq!(out[224 * 224 - 1], [10, 10, 200]);
}
