//! The rollout engine as demonstrations, evaluation and deployment share it: the scripted operator
//! runs through the evaluation path as the positive control, a policy that ignores the task scores
//! nothing, Pour can be scored in evaluation, and a scene's robot URDF reaches every command.

use std::path::{Path, PathBuf};

use idp3::demos::{generate, DemoConfig};
use idp3::eval::{evaluate, evaluate_controller, EvalConfig, EvalController};
use idp3::policy::{Observation, Policy, PolicyError};
use idp3::scene::Scene;
use idp3::sensor::View;
use idp3::sim::task::TaskKind;

fn temp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("idp3-rollout-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn scene_file(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("scenes")
        .join(name)
}

#[test]
fn the_operator_through_evaluation_places_the_cup_in_nine_of_ten_rounds() {
    let out = temp("operator");
    let s = evaluate_controller(
        EvalController::operator(),
        &Scene::lab(),
        TaskKind::PickPlace,
        View::Ego,
        3,
        &EvalConfig {
            episodes: 2,
            steps: 1000,
            ..EvalConfig::default()
        },
        &out,
        None,
        |_, _, _| {},
    )
    .unwrap();
    assert!(s.rounds >= 6, "{s:?}");
    assert!(s.successes as f64 >= 0.9 * s.rounds as f64, "{s:?}");
    assert!(s.successes <= s.attempts, "{s:?}");
    // The operator reads ground truth, never the camera: no policy calls, no latency.
    assert!(s.episodes.iter().all(|e| e.policy_calls == 0));
    assert_eq!(s.outcomes.total(), s.rounds);
    assert_eq!(s.lifts, s.episodes.iter().map(|e| e.lifts).sum::<u32>());
    // The safety layer's tally accounts for every event: the operator's only changes are the
    // grasping hand's closing steps, limited to the hand's speed; no arm joint is ever limited.
    for e in &s.episodes {
        // Every finished round has one outcome; a placed cup was lifted first.
        assert_eq!(e.outcomes.total(), e.rounds, "{e:?}");
        assert_eq!(e.outcomes.placed, e.successes, "{e:?}");
        assert!(e.lifts >= e.outcomes.placed, "{e:?}");
        let tallied: usize = e.safety_by_channel.values().map(|c| c.events()).sum();
        assert_eq!(tallied, e.safety_events, "{e:?}");
        assert!(e.safety_events > 0, "{e:?}");
        assert!(
            e.safety_by_channel.keys().all(|c| c.contains("_hand_")),
            "{:?}",
            e.safety_by_channel
        );
    }
    assert!(out.join("eval.json").exists() && out.join("episodes.jsonl").exists());
    std::fs::remove_dir_all(&out).ok();
}

/// One evaluation of `controller` on a shipped scene (`None`: the embedded lab).
fn eval_on(
    controller: EvalController,
    scene: Option<&str>,
    task: TaskKind,
    episodes: usize,
    name: &str,
) -> idp3::eval::EvalSummary {
    let scene = match scene {
        Some(file) => Scene::load(&scene_file(file)).unwrap(),
        None => Scene::lab(),
    };
    let out = temp(name);
    let s = evaluate_controller(
        controller,
        &scene,
        task,
        View::Ego,
        0,
        &EvalConfig {
            episodes,
            steps: 1000,
            ..EvalConfig::default()
        },
        &out,
        None,
        |_, _, _| {},
    )
    .unwrap();
    std::fs::remove_dir_all(&out).ok();
    s
}

#[test]
fn the_operator_places_the_object_in_nine_of_ten_rounds_in_new_object_view_and_scene_settings() {
    // The human operator (the demonstrations' default) through the evaluation path, one
    // 1000-tick episode per setting (same seed, same result). Regression: with the rigid pull
    // (`hold_response = 0`) the tall bottle was thrown flat in the hand in about two rounds of
    // five.
    let mut pooled = (0, 0);
    for file in [
        "lab_mug.toml",
        "lab_bottle.toml",
        "lab_new_view.toml",
        "kitchen.toml",
        "office.toml",
        "meeting_room.toml",
    ] {
        let s = eval_on(
            EvalController::operator(),
            Some(file),
            TaskKind::PickPlace,
            1,
            file,
        );
        assert!(s.rounds >= 3, "{file}: {s:?}");
        assert!(s.successes <= s.attempts, "{file}: {s:?}");
        // At most one round in the episode is lost, and nine in ten overall succeed.
        assert!(s.successes + 1 >= s.rounds, "{file}: {s:?}");
        pooled = (pooled.0 + s.successes, pooled.1 + s.rounds);
    }
    assert!(pooled.0 as f64 >= 0.9 * pooled.1 as f64, "{pooled:?}");
}

#[test]
fn the_operator_with_frozen_sight_places_at_most_a_quarter_of_what_it_places_seeing() {
    // The negative control measured on the operator itself: the object's pose and the goal as
    // seen in a decoy episode's first frame, its hands and touch live: it grasps where the
    // object is not, unless the placements happen to lie close.
    let seeing = eval_on(
        EvalController::operator(),
        None,
        TaskKind::PickPlace,
        2,
        "seeing",
    );
    let blind = eval_on(
        EvalController::blind_operator(),
        None,
        TaskKind::PickPlace,
        2,
        "blind",
    );
    assert!(seeing.successes >= 6, "{seeing:?}");
    assert!(
        4 * blind.successes <= seeing.successes,
        "blind {blind:?} vs seeing {seeing:?}"
    );
}

#[test]
fn pour_can_be_scored_in_evaluation() {
    // Regression: evaluation built its simulator without Pour's wrist-following grasp, so a held
    // cup stayed level and no particle could ever leave it.
    let scene = Scene::load(&scene_file("lab_pour.toml")).unwrap();
    let out = temp("pour");
    let s = evaluate_controller(
        EvalController::operator(),
        &scene,
        TaskKind::Pour,
        View::Ego,
        0,
        &EvalConfig {
            episodes: 1,
            steps: 1000,
            ..EvalConfig::default()
        },
        &out,
        None,
        |_, _, _| {},
    )
    .unwrap();
    // One 1000-tick episode holds two rounds; the bug scored exactly 0 in every round.
    assert!(s.rounds >= 2, "{s:?}");
    assert!(s.mean_score >= 0.7, "{s:?}");
    std::fs::remove_dir_all(&out).ok();
}

#[test]
fn the_operator_pours_in_new_object_view_and_scene_settings() {
    // Regression (`lab_pour_new_view` scored 0.17): the operator rolled the forearm by a fixed
    // 1.9 rad, which from the moved cart tipped the cup to about 80 degrees, short of pouring; it
    // now rolls until it sees the cup pour.
    let mut pooled = 0.0;
    let files = [
        "lab_pour_mug.toml",
        "lab_pour_new_view.toml",
        "kitchen_pour.toml",
    ];
    for file in files {
        let s = eval_on(
            EvalController::operator(),
            Some(file),
            TaskKind::Pour,
            1,
            file,
        );
        assert!(s.rounds >= 2, "{file}: {s:?}");
        assert!(s.mean_score >= 0.5, "{file}: {s:?}");
        pooled += s.mean_score / files.len() as f64;
    }
    assert!(pooled >= 0.7, "mean Pour score {pooled}");
}

/// Commands the 25 action channels to zero, whatever it sees: the robot never reaches the cup.
struct Still;

impl Policy for Still {
    fn reset(&mut self) {}
    fn observe(&mut self, _obs: &Observation) -> Result<(), PolicyError> {
        Ok(())
    }
    fn n_obs_steps(&self) -> usize {
        2
    }
    fn num_points(&self) -> usize {
        64
    }
    fn act(&mut self, _obs: &Observation) -> Result<Vec<Vec<f32>>, PolicyError> {
        Ok(vec![vec![0.0; 25]; 8])
    }
}

#[test]
fn a_policy_that_ignores_the_task_scores_nothing() {
    let out = temp("still");
    let s = evaluate(
        &mut Still,
        &Scene::lab(),
        TaskKind::PickPlace,
        View::Ego,
        3,
        &EvalConfig {
            episodes: 1,
            steps: 300,
            ..EvalConfig::default()
        },
        &out,
        |_, _, _| {},
    )
    .unwrap();
    assert_eq!(s.successes, 0, "{s:?}");
    assert!(s.episodes[0].policy_calls >= 300 / 8);
    std::fs::remove_dir_all(&out).ok();
}

/// The lab scene on a robot whose head camera sits 5 cm higher on the head.
fn raised_camera_scene(dir: &Path) -> Scene {
    let urdf = std::fs::read_to_string(scene_file("robots/gr1t2_cart.urdf")).unwrap();
    let original = r#"<joint name="head_camera_joint" type="fixed">
    <origin xyz="0.118 0 0.085" rpy="0 0.55 0"/>"#;
    assert!(
        urdf.contains(original),
        "the URDF changed: update this test"
    );
    let raised = urdf.replace(
        original,
        r#"<joint name="head_camera_joint" type="fixed">
    <origin xyz="0.118 0 0.135" rpy="0 0.55 0"/>"#,
    );
    std::fs::write(dir.join("raised.urdf"), raised).unwrap();
    let lab = std::fs::read_to_string(scene_file("lab.toml")).unwrap();
    let scene = lab.replacen(
        "name = \"lab\"",
        "name = \"lab\"\nrobot = \"raised.urdf\"",
        1,
    );
    std::fs::write(dir.join("scene.toml"), scene).unwrap();
    Scene::load(&dir.join("scene.toml")).unwrap()
}

/// The head camera's recorded height in the first frame of an episode file.
fn first_camera_height(file: &Path) -> f32 {
    let (_, frames) = idp3::record::read_episode(file).unwrap();
    frames[0]
        .poses
        .iter()
        .find(|p| p.name == "head_camera_optical_frame")
        .expect("the camera pose is recorded")
        .translation[2]
}

#[test]
fn a_scenes_robot_urdf_reaches_demonstrations_and_evaluation() {
    let dir = temp("urdf");
    let raised = raised_camera_scene(&dir);
    let config = DemoConfig {
        rounds: 1,
        max_seconds: 60.0,
        points: 500,
        ..DemoConfig::default()
    };
    let mut heights = Vec::new();
    for (k, scene) in [Scene::lab(), raised].iter().enumerate() {
        let demos = dir.join(format!("demos{k}"));
        let s = generate(
            scene,
            "lab",
            TaskKind::PickPlace,
            View::Ego,
            1,
            5,
            &config,
            &demos,
            None,
            |_, _| {},
        )
        .unwrap();
        let eval = dir.join(format!("eval{k}"));
        // A policy's episode records the camera pose of every frame it saw (the first tick's).
        evaluate(
            &mut Still,
            scene,
            TaskKind::PickPlace,
            View::Ego,
            5,
            &EvalConfig {
                episodes: 1,
                steps: 5,
                record: true,
                ..EvalConfig::default()
            },
            &eval,
            |_, _, _| {},
        )
        .unwrap();
        heights.push((
            first_camera_height(&s.files[0]),
            first_camera_height(&eval.join("episode_000.mcap")),
        ));
    }
    let (default, raised) = (heights[0], heights[1]);
    assert!(raised.0 - default.0 > 0.03, "demos: {heights:?}");
    assert!(raised.1 - default.1 > 0.03, "eval: {heights:?}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn replaying_a_demonstration_through_evaluation_reproduces_its_rounds() {
    let scene = Scene::lab();
    let seed = 8;
    // The evaluator's first episode runs the scene instance of this seed.
    let episode_seed = idp3::util::rng::Rng::derive(seed, "eval-0").next_u64();
    let dir = temp("replay");
    let demo = dir.join("demo.mcap");
    let (stats, _, _) = idp3::demos::generate_one(
        &scene,
        "lab",
        TaskKind::PickPlace,
        View::Ego,
        episode_seed,
        0,
        &DemoConfig {
            rounds: 2,
            max_seconds: 80.0,
            points: 500,
            ..DemoConfig::default()
        },
        &demo,
        None,
        &mut |_, _| {},
    )
    .unwrap();
    let layout =
        idp3::robot::JointLayout::action25(&idp3::robot::RobotModel::default_gr1().unwrap())
            .unwrap();
    let actions = idp3::control::ReplayController::load_actions(&demo, &layout).unwrap();
    let ticks = actions.len() as u64;
    let s = evaluate_controller(
        EvalController::Replay(actions),
        &scene,
        TaskKind::PickPlace,
        View::Ego,
        seed,
        &EvalConfig {
            episodes: 1,
            steps: ticks,
            ..EvalConfig::default()
        },
        &dir.join("eval"),
        None,
        |_, _, _| {},
    )
    .unwrap();
    assert_eq!(
        (s.rounds, s.successes, s.attempts),
        (stats.rounds, stats.successes, stats.attempts)
    );
    assert_eq!(stats.successes, 2);
    // A recording of another layout is refused with the file named.
    let other = idp3::robot::JointLayout::state32(&idp3::robot::RobotModel::default_gr1().unwrap())
        .unwrap();
    let e = idp3::control::ReplayController::load_actions(&demo, &other).unwrap_err();
    assert!(e.to_string().contains("demo.mcap"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

/// Remembers every cloud it was given.
#[derive(Default)]
struct Watcher {
    seen: Vec<Vec<[f32; 3]>>,
}

impl Policy for Watcher {
    fn reset(&mut self) {}
    fn observe(&mut self, obs: &Observation) -> Result<(), PolicyError> {
        self.seen.push(obs.points.clone());
        Ok(())
    }
    fn n_obs_steps(&self) -> usize {
        2
    }
    fn num_points(&self) -> usize {
        256
    }
    fn act(&mut self, obs: &Observation) -> Result<Vec<Vec<f32>>, PolicyError> {
        self.observe(obs)?;
        Ok(vec![vec![0.0; 25]; 4])
    }
}

#[test]
fn the_blind_control_sees_only_a_decoy_episodes_first_frame() {
    let dir = temp("blind");
    let run = |blind: bool| {
        let mut w = Watcher::default();
        let controller = match blind {
            true => EvalController::Blind(&mut w),
            false => EvalController::Policy(&mut w),
        };
        evaluate_controller(
            controller,
            &Scene::lab(),
            TaskKind::PickPlace,
            View::Ego,
            1,
            &EvalConfig {
                episodes: 1,
                steps: 20,
                ..EvalConfig::default()
            },
            &dir.join(format!("b{blind}")),
            None,
            |_, _, _| {},
        )
        .unwrap();
        w.seen
    };
    let (seeing, blind) = (run(false), run(true));
    assert_eq!(seeing.len(), blind.len());
    assert!(blind.len() >= 10);
    // With sight, the noisy camera gives a new cloud each frame; blind, always one frame, and
    // not this episode's first: another episode's, whose cup stands elsewhere.
    assert!(seeing.windows(2).any(|w| w[0] != w[1]));
    assert!(blind.iter().all(|c| *c == blind[0] && c.len() == 256));
    assert_ne!(blind[0], seeing[0]);
    std::fs::remove_dir_all(&dir).ok();
}
