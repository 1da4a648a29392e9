//! Closed-loop evaluation: a policy drives the simulated GR1 through the HAL control loop, the
//! safety layer and the noisy egocentric camera (the same path deployment uses), while the task
//! monitors count what happens. Pick&Place follows the paper's protocol: episodes of
//! [`EvalConfig::steps`] action steps, the cup respawned after every round, and the result
//! reported as successful grasps over grasp attempts ("21/38"); Pour and Wipe report their mean
//! score over rounds.
//!
//! Inference time is measured and reported but never advances simulated time, so an evaluation
//! is deterministic for a seed.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::control::{PolicyController, Uncommanded};
use crate::hardware::{ControlLoop, SafetyConfig, SafetyLayer, SimBackend};
use crate::policy::registry::CloudFrame;
use crate::policy::runtime::Policy;
use crate::record::{EpisodeMeta, EpisodeWriter, FrameRecord, RgbImage};
use crate::robot::{JointLayout, RobotModel};
use crate::scene::Scene;
use crate::sensor::pointcloud::Point;
use crate::sensor::pointcloud::{egocentric_cloud, world_cloud};
use crate::sensor::snapshot::workspace_box;
use crate::sensor::{resize_rgb, L515Mode, NoiseConfig, SceneGeometry, SimCamera, View};
use crate::sim::task::{self, TaskKind, TaskStats};
use crate::sim::{SimConfig, Simulator};
use crate::util::rng::Rng;
use rapier3d::math::Pose;

/// Side of the RGB image image policies see, as the demonstrations record it.
const RGB_SIZE: u32 = 224;

/// How an evaluation runs.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvalConfig {
    pub episodes: usize,
    /// Action steps (control ticks) per episode; the paper: 1000.
    pub steps: u64,
    pub camera_mode: L515Mode,
    pub noise: NoiseConfig,
    pub sim: SimConfig,
    /// Record every episode as `episode_NNN.mcap` in the output directory (the same format as
    /// demonstrations: the frames the policy saw, state, action, task events, ground truth).
    pub record: bool,
}

impl Default for EvalConfig {
    fn default() -> Self {
        Self {
            episodes: 3,
            steps: 1000,
            camera_mode: L515Mode::Qvga,
            noise: NoiseConfig::default(),
            sim: SimConfig::default(),
            record: false,
        }
    }
}

/// One episode's counts.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct EpisodeResult {
    pub episode: usize,
    pub seed: u64,
    pub rounds: u32,
    pub successes: u32,
    pub attempts: u32,
    pub score_sum: f64,
    pub sim_seconds: f64,
    pub policy_calls: u64,
    pub policy_ms_mean: f64,
    pub policy_ms_max: f64,
    pub safety_events: usize,
}

/// The aggregate over episodes.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct EvalSummary {
    pub task: String,
    pub scene: String,
    pub view: String,
    pub episodes: Vec<EpisodeResult>,
    pub rounds: u32,
    pub successes: u32,
    pub attempts: u32,
    /// Pick&Place: successful grasps over grasp attempts as the paper writes it ("21/38").
    pub grasps: String,
    /// Successes over attempts (Pick&Place) or the mean round score (Pour, Wipe).
    pub success_rate: f64,
    pub mean_score: f64,
    pub policy_ms_mean: f64,
}

#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error(transparent)]
    Sim(#[from] crate::sim::SimError),
    #[error(transparent)]
    Task(#[from] crate::sim::task::TaskError),
    #[error(transparent)]
    Hal(#[from] crate::hardware::HalError),
    #[error(transparent)]
    Sensor(#[from] crate::sensor::SensorError),
    #[error(transparent)]
    Robot(#[from] crate::robot::RobotError),
    #[error("cannot write {file}: {message}")]
    Io { file: String, message: String },
    #[error(transparent)]
    Record(#[from] crate::record::RecordError),
}

/// Evaluates `policy` on `task` in `scene` for `config.episodes` episodes. Per-episode records go
/// to `out/episodes.jsonl` as they finish and the aggregate to `out/eval.json`.
#[allow(clippy::too_many_arguments)]
pub fn evaluate(
    policy: &mut dyn Policy,
    scene: &Scene,
    task_kind: TaskKind,
    view: View,
    seed: u64,
    config: &EvalConfig,
    out: &Path,
    mut progress: impl FnMut(usize, u64, &TaskStats),
) -> Result<EvalSummary, EvalError> {
    let io = |p: &Path, e: std::io::Error| EvalError::Io {
        file: p.display().to_string(),
        message: e.to_string(),
    };
    std::fs::create_dir_all(out).map_err(|e| io(out, e))?;
    let records = out.join("episodes.jsonl");
    let mut lines = String::new();
    let mut summary = EvalSummary {
        task: task_kind.name().into(),
        scene: scene.name.clone(),
        view: match view {
            View::Ego => "ego".into(),
            View::Third => "third".into(),
        },
        ..Default::default()
    };
    let model = RobotModel::default_gr1()?;
    for episode in 0..config.episodes {
        let ep_seed = Rng::derive(seed, &format!("eval-{episode}")).next_u64();
        let sim = Simulator::new(
            scene,
            &scene.sample(ep_seed),
            model.clone(),
            config.sim.clone(),
        )?;
        let mut camera = match view {
            View::Ego => {
                SimCamera::egocentric(&sim, config.camera_mode, config.noise.clone(), ep_seed)?
            }
            View::Third => {
                SimCamera::third_person(scene, config.camera_mode, config.noise.clone(), ep_seed)?
            }
        };
        let mut task = task::build(task_kind, scene, ep_seed)?;
        let mut controller = PolicyController::new(
            &mut *policy,
            JointLayout::state32(&model)?,
            JointLayout::action25(&model)?,
            Uncommanded::Zero,
        );
        let mut backend = SafetyLayer::new(
            SimBackend::new(sim),
            &SafetyConfig {
                period: config.sim.control_period,
                ..SafetyConfig::default()
            },
        )?;
        let control = ControlLoop::new(config.sim.control_period);
        let start = control.begin(&mut backend, &mut controller)?;
        let mut rng = Rng::derive(ep_seed, "eval-cloud");
        let inputs = controller.policy.inputs();
        let workspace = workspace_box(scene);
        let state_layout = controller.state_layout.clone();
        let to_action = state_layout.mapping_into(&controller.action_layout);
        let action_len = controller.action_layout.len();
        let mut writer = match config.record {
            true => Some(EpisodeWriter::create(
                &out.join(format!("episode_{episode:03}.mcap")),
                &EpisodeMeta {
                    task: task_kind.name().into(),
                    scene: scene.name.clone(),
                    scene_file: scene.name.clone(),
                    seed: ep_seed,
                    view: summary.view.clone(),
                    control_period: config.sim.control_period,
                    config: serde_json::json!({ "eval_episode": episode, "steps": config.steps }),
                    crate_version: env!("CARGO_PKG_VERSION").into(),
                    state_names: state_layout.names().iter().map(|s| s.to_string()).collect(),
                    action_names: controller
                        .action_layout
                        .names()
                        .iter()
                        .map(|s| s.to_string())
                        .collect(),
                },
            )?),
            false => None,
        };
        for tick in 0..config.steps {
            // What this tick's record shows: the cloud and image the policy saw, if it saw one.
            let mut seen: Option<(Vec<Point>, Option<RgbImage>, Pose)> = None;
            if controller.needs_frame() {
                let sim = &backend.inner().sim;
                let geo = SceneGeometry::from_sim(sim);
                let pose = camera.pose(sim);
                let f = camera.capture_geometry(&geo, pose);
                // Each method's observation as the demonstrations recorded it.
                let n = inputs.num_points;
                let cloud = match inputs.cloud {
                    Some(CloudFrame::Camera) => {
                        egocentric_cloud(&f.depth, None, &f.intrinsics, n, &mut rng)
                    }
                    Some(CloudFrame::World) => {
                        world_cloud(&f.depth, None, &f.intrinsics, &pose, workspace, n)
                    }
                    None => Vec::new(),
                };
                let image = inputs.image.then(|| RgbImage {
                    width: RGB_SIZE,
                    height: RGB_SIZE,
                    pixels: resize_rgb(
                        &f.color,
                        f.intrinsics.width,
                        f.intrinsics.height,
                        RGB_SIZE,
                        RGB_SIZE,
                    ),
                });
                controller.set_frame(
                    cloud.iter().map(|p| [p[0], p[1], p[2]]).collect(),
                    image.clone(),
                );
                if writer.is_some() {
                    seen = Some((cloud, image, pose));
                }
            }
            let time = backend.inner().sim.time();
            let poses = match (&writer, &seen) {
                (Some(_), Some((_, _, pose))) => crate::demos::world_poses(
                    &backend.inner().sim,
                    &[("camera_optical_frame", *pose)],
                ),
                (Some(_), None) => crate::demos::world_poses(&backend.inner().sim, &[]),
                (None, _) => Vec::new(),
            };
            let mut sent: Option<(Vec<f32>, Vec<f32>)> = None;
            control.tick(&mut backend, &mut controller, start, tick, &mut |r| {
                if config.record {
                    let mut action = vec![0.0f32; action_len];
                    for (i, m) in to_action.iter().enumerate() {
                        if let (Some(a), Some(v)) = (m, r.sent.get(i)) {
                            action[*a] = *v;
                        }
                    }
                    sent = Some((r.state.positions.clone(), action));
                }
            })?;
            let events = task.update(&mut backend.inner_mut().sim);
            if let Some(w) = writer.as_mut() {
                let (state, action) = sent.unwrap_or_default();
                let (cloud, rgb, world) = match seen {
                    Some((c, i, _)) if inputs.cloud == Some(CloudFrame::World) => {
                        (Vec::new(), i, Some(c))
                    }
                    Some((c, i, _)) => (c, i, None),
                    None => (Vec::new(), None, None),
                };
                let (ego_cloud, third_cloud) = match view {
                    View::Ego => (cloud, None),
                    View::Third => (Vec::new(), Some(cloud)),
                };
                w.write_frame(&FrameRecord {
                    tick,
                    time,
                    state,
                    action,
                    ego_cloud,
                    third_cloud,
                    world_cloud: world,
                    rgb,
                    events: events
                        .iter()
                        .filter_map(|e| serde_json::to_value(e).ok())
                        .collect(),
                    poses,
                })?;
            }
            progress(episode, tick, task.stats());
        }
        if let Some(w) = writer {
            w.finish()?;
        }
        let st = task.stats().clone();
        let r = EpisodeResult {
            episode,
            seed: ep_seed,
            rounds: st.rounds,
            successes: st.successes,
            attempts: st.attempts,
            score_sum: st.score_sum,
            sim_seconds: backend.inner().sim.time(),
            policy_calls: controller.calls(),
            policy_ms_mean: controller.ms_mean(),
            policy_ms_max: controller.ms_max(),
            safety_events: backend.events().len(),
        };
        lines.push_str(&serde_json::to_string(&r).unwrap_or_default());
        lines.push('\n');
        crate::util::write_atomic(&records, lines.as_bytes()).map_err(|e| io(&records, e))?;
        summary.episodes.push(r);
    }
    let e = &summary.episodes;
    summary.rounds = e.iter().map(|r| r.rounds).sum();
    summary.successes = e.iter().map(|r| r.successes).sum();
    summary.attempts = e.iter().map(|r| r.attempts).sum();
    summary.grasps = format!("{}/{}", summary.successes, summary.attempts);
    let score: f64 = e.iter().map(|r| r.score_sum).sum();
    summary.mean_score = if summary.rounds > 0 {
        score / summary.rounds as f64
    } else {
        0.0
    };
    summary.success_rate = match task_kind {
        TaskKind::PickPlace if summary.attempts > 0 => {
            summary.successes as f64 / summary.attempts as f64
        }
        TaskKind::PickPlace => 0.0,
        _ => summary.mean_score,
    };
    let calls: u64 = e.iter().map(|r| r.policy_calls).sum();
    summary.policy_ms_mean = e
        .iter()
        .map(|r| r.policy_ms_mean * r.policy_calls as f64)
        .sum::<f64>()
        / calls.max(1) as f64;
    let path: PathBuf = out.join("eval.json");
    let bytes = serde_json::to_vec_pretty(&summary).unwrap_or_default();
    crate::util::write_atomic(&path, &bytes).map_err(|e| io(&path, e))?;
    Ok(summary)
}
