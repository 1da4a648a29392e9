//! Synthetic demonstrations: the scripted operator drives the simulated GR1 through the HAL
//! control loop (the same loop, safety layer and camera path as evaluation and deployment), task
//! monitors count what happens, and every control tick is recorded as iDP3 records it: the
//! egocentric cloud (10000 points, camera frame), the chosen view's RGB image, the 32-d state, the
//! 25-d action, plus the monitors' events and ground-truth poses. One MCAP file per
//! demonstration; one demonstration is [`DemoConfig::rounds`] successful rounds (20, the paper's
//! definition).
//!
//! Runs resume: a demonstration whose file already exists and reads back is not generated again
//! (files appear atomically, so an interrupted run leaves complete files only).

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use serde::{Deserialize, Serialize};

use crate::control::OperatorController;
use crate::hardware::{SafetyConfig, SafetyLayer, SimBackend};
use crate::live::LiveView;
use crate::record::{EpisodeMeta, FrameRecord};
use crate::robot::layout::ACTION_CHANNELS;
use crate::robot::JointLayout;
use crate::rollout::{EpisodeRecorder, RecordSensing, Rollout, Until};
use crate::scene::Scene;
use crate::sensor::pointcloud::CROP_FAR;
use crate::sensor::snapshot::workspace_box;
use crate::sensor::{L515Mode, NoiseConfig, SimCamera, View};
use crate::sim::task::{self, TaskEvent, TaskKind, TaskStats};
use crate::sim::{SimConfig, Simulator};
use crate::teleop::operator::OperatorConfig;
use crate::teleop::retarget::RetargetConfig;
use crate::util::rng::Rng;

/// Everything that defines a demonstration set (stored in each file's metadata).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DemoConfig {
    /// Successful rounds per demonstration (the paper: 20).
    pub rounds: u32,
    /// Give up on a demonstration after this much simulated time (s).
    pub max_seconds: f64,
    /// Points per recorded egocentric / third-person cloud (iDP3 records 10000).
    pub points: usize,
    /// Points of DP3's world-frame cloud.
    pub world_points: usize,
    /// Also record DP3's world-frame cloud from the head camera in the egocentric view (the
    /// third-person view always records it). Off by default: its farthest-point sampling costs
    /// about as much as the rest of the sensing.
    pub world_cloud_in_ego: bool,
    /// Side of the recorded RGB image (224 for the image baseline), resized from the recorded
    /// view's colour frame.
    pub rgb_size: u32,
    /// Depth mode of the simulated L515s.
    pub camera_mode: L515Mode,
    pub noise: NoiseConfig,
    pub sim: SimConfig,
    pub operator: OperatorConfig,
    pub retarget: RetargetConfig,
}

impl Default for DemoConfig {
    fn default() -> Self {
        Self {
            rounds: 20,
            max_seconds: 600.0,
            points: 10_000,
            world_points: 1024,
            world_cloud_in_ego: false,
            rgb_size: 224,
            camera_mode: L515Mode::Qvga,
            noise: NoiseConfig::default(),
            sim: SimConfig::default(),
            operator: OperatorConfig::default(),
            retarget: demo_retarget(),
        }
    }
}

/// Retargeting for the scripted operator: the reference's IK with its rotation weight cut tenfold
/// (6 to 0.6). The operator asks for a side-grasp orientation that a 5-DoF arm (wrist pitch and
/// roll never commanded) meets only approximately; at the reference weight the IK gives up
/// centimetres of position for it (measured: 12 mm for a 0.3 rad roll mismatch), and grasps miss.
pub fn demo_retarget() -> RetargetConfig {
    let mut r = RetargetConfig::default();
    r.ik.rotation_weight = 0.6;
    r
}

pub use crate::rollout::StageTimes;

/// What a run produced.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct DemoSummary {
    pub rounds: u32,
    pub successes: u32,
    pub attempts: u32,
    /// Mean round score: Pour, the fraction of particles poured into the bowl; Wipe, the fraction
    /// of dirt wiped; Pick&Place, the fraction of rounds placed.
    pub mean_score: f64,
    pub sim_seconds: f64,
    pub wall_seconds: f64,
    /// CPU seconds the generation used (all threads), where the platform tells.
    pub cpu_seconds: f64,
    /// Simulated seconds of demonstration generated per CPU second: real-time factor per core;
    /// `None` when nothing was generated (every demonstration was found on disk), rather than a
    /// rate of 0.
    pub realtime_per_core: Option<f64>,
    /// Where the wall time of generated demonstrations went (seconds per stage).
    pub stage_seconds: StageTimes,
    pub files: Vec<PathBuf>,
    /// Demonstrations found complete on disk and not generated again.
    pub resumed: usize,
}

#[derive(Debug, thiserror::Error)]
pub enum DemoError {
    #[error(transparent)]
    Sim(#[from] crate::sim::SimError),
    #[error(transparent)]
    Task(#[from] crate::sim::task::TaskError),
    #[error(transparent)]
    Teleop(#[from] crate::teleop::TeleopError),
    #[error(transparent)]
    Hal(#[from] crate::hardware::HalError),
    #[error(transparent)]
    Sensor(#[from] crate::sensor::SensorError),
    #[error(transparent)]
    Record(#[from] crate::record::RecordError),
    #[error(transparent)]
    Robot(#[from] crate::robot::RobotError),
    #[error(transparent)]
    Rollout(#[from] crate::rollout::RolloutError),
    #[error("cannot create output directory {}: {source}", dir.display())]
    Io {
        dir: std::path::PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("demonstration {index} reached {rounds}/{wanted} successful rounds in the {seconds} s limit")]
    TooSlow {
        index: usize,
        rounds: u32,
        wanted: u32,
        seconds: f64,
    },
}

/// The file of demonstration `index`.
pub fn demo_path(out: &Path, index: usize) -> PathBuf {
    out.join(format!("demo_{index:04}.mcap"))
}

/// Counts of a recorded demonstration, from its events.
pub fn stats_from_frames(frames: &[FrameRecord]) -> TaskStats {
    let mut s = TaskStats::default();
    for f in frames {
        for e in &f.events {
            if let Ok(ev) = serde_json::from_value::<TaskEvent>(e.clone()) {
                match ev {
                    TaskEvent::GraspAttempt { .. } => s.attempts += 1,
                    TaskEvent::Lifted { .. } => s.lifts += 1,
                    TaskEvent::RoundEnd {
                        outcome,
                        success,
                        score,
                        ..
                    } => {
                        s.rounds += 1;
                        s.outcomes.add(outcome);
                        s.successes += success as u32;
                        s.score_sum += score;
                        s.score_sq_sum += score * score;
                    }
                    _ => {}
                }
            }
        }
    }
    s
}

/// Generates demonstrations `0..demos` into `out`, skipping complete ones already there.
/// `progress(done_ticks_in_demo, demo_index, stats)` is called every tick. With `live`, every
/// tick also goes to the live view while a client listens.
#[allow(clippy::too_many_arguments)]
pub fn generate(
    scene: &Scene,
    scene_file: &str,
    task: TaskKind,
    view: View,
    demos: usize,
    seed: u64,
    config: &DemoConfig,
    out: &Path,
    live: Option<&Arc<LiveView>>,
    mut progress: impl FnMut(usize, &TaskStats),
) -> Result<DemoSummary, DemoError> {
    std::fs::create_dir_all(out).map_err(|source| DemoError::Io {
        dir: out.to_path_buf(),
        source,
    })?;
    let mut summary = DemoSummary::default();
    let start = Instant::now();
    let cpu0 = crate::util::process_cpu_seconds();
    let mut generated_sim = 0.0;
    let mut score_sum = 0.0;
    for index in 0..demos {
        let path = demo_path(out, index);
        if path.exists() {
            if let Ok((_, frames)) = crate::record::read_episode(&path) {
                let s = stats_from_frames(&frames);
                summary.rounds += s.rounds;
                summary.successes += s.successes;
                summary.attempts += s.attempts;
                score_sum += s.score_sum;
                summary.sim_seconds += frames.len() as f64 * config.sim.control_period;
                summary.files.push(path);
                summary.resumed += 1;
                continue;
            }
        }
        let demo_seed = Rng::derive(seed, &format!("demo-{index}")).next_u64();
        let (stats, seconds, stages) = generate_one(
            scene,
            scene_file,
            task,
            view,
            demo_seed,
            index,
            config,
            &path,
            live,
            &mut progress,
        )?;
        summary.rounds += stats.rounds;
        summary.successes += stats.successes;
        summary.attempts += stats.attempts;
        score_sum += stats.score_sum;
        summary.sim_seconds += seconds;
        summary.stage_seconds.add(&stages);
        generated_sim += seconds;
        summary.files.push(path);
    }
    summary.wall_seconds = start.elapsed().as_secs_f64();
    summary.mean_score = if summary.rounds > 0 {
        score_sum / summary.rounds as f64
    } else {
        0.0
    };
    summary.cpu_seconds = match (cpu0, crate::util::process_cpu_seconds()) {
        (Some(a), Some(b)) => b - a,
        // Without a CPU clock, count the wall time as one core's.
        _ => summary.wall_seconds,
    };
    let generated = summary.files.len() - summary.resumed;
    summary.realtime_per_core =
        (generated > 0 && summary.cpu_seconds > 0.0).then(|| generated_sim / summary.cpu_seconds);
    Ok(summary)
}

/// One demonstration: runs until `config.rounds` successful rounds, recording every tick.
#[allow(clippy::too_many_arguments)]
pub fn generate_one(
    scene: &Scene,
    scene_file: &str,
    task_kind: TaskKind,
    view: View,
    seed: u64,
    index: usize,
    config: &DemoConfig,
    path: &Path,
    live: Option<&Arc<LiveView>>,
    progress: &mut impl FnMut(usize, &TaskStats),
) -> Result<(TaskStats, f64, StageTimes), DemoError> {
    let model = scene.robot_model()?;
    let sim_config = task::sim_config_for(task_kind, &config.sim);
    let sim = Simulator::new(scene, &scene.sample(seed), model.clone(), sim_config)?;
    let task = task::build(task_kind, scene, seed)?;
    let mut ego = SimCamera::egocentric(&sim, config.camera_mode, config.noise.clone(), seed)?;
    if !config.world_cloud_in_ego {
        // Its depth feeds only the egocentric cloud, which keeps depths below 1 m.
        ego = ego.with_depth_limit(CROP_FAR);
    }
    let sensing = RecordSensing {
        ego_camera: ego.name.clone(),
        third_camera: None,
        points: config.points,
        world_points: config.world_points,
        world_cloud_in_ego: config.world_cloud_in_ego,
        rgb_size: config.rgb_size,
    };
    let mut controller = OperatorController::new(
        &sim,
        &model,
        task_kind,
        seed,
        config.operator.clone(),
        config.retarget.clone(),
    )?;
    let mut backend = SimBackend::new(sim).with_camera(ego);
    let sensing = match view {
        View::Third => {
            let third = SimCamera::third_person(
                scene,
                config.camera_mode,
                config.noise.clone(),
                seed ^ 0x0074_6869_7264,
            )?;
            let name = third.name.clone();
            backend = backend.with_camera(third);
            RecordSensing {
                third_camera: Some(name),
                ..sensing
            }
        }
        View::Ego => sensing,
    };
    let state_layout = JointLayout::state32(&model)?;
    let action_layout = JointLayout::action25(&model)?;
    let backend = SafetyLayer::new(
        backend,
        &SafetyConfig {
            period: config.sim.control_period,
            ..SafetyConfig::default()
        },
    )?;
    let meta = EpisodeMeta {
        task: task_kind.name().into(),
        scene: scene.name.clone(),
        scene_file: scene_file.into(),
        seed,
        view: view_name(view).into(),
        control_period: config.sim.control_period,
        config: serde_json::json!({ "demo_index": index, "demo": config }),
        crate_version: env!("CARGO_PKG_VERSION").into(),
        state_names: state_layout.names().iter().map(|s| s.to_string()).collect(),
        action_names: ACTION_CHANNELS.iter().map(|s| s.to_string()).collect(),
    };
    let mut rollout = Rollout::new(backend, config.sim.control_period, &action_layout)
        .with_workspace(workspace_box(scene))
        .with_record_sensing(sensing, Rng::derive(seed, "cloud-sampling"))
        .with_monitor(task)
        .with_recorder(EpisodeRecorder::create(path, &meta)?);
    if let Some(live) = live {
        rollout = rollout.with_live(live.clone(), view_name(view));
    }
    let max_ticks = (config.max_seconds / config.sim.control_period).ceil() as u64;
    let summary = rollout.run(
        &mut controller,
        Until::Successes {
            rounds: config.rounds,
            max_ticks,
        },
        |_, stats| progress(index, stats),
    )?;
    if !summary.completed {
        return Err(DemoError::TooSlow {
            index,
            rounds: summary.stats.successes,
            wanted: config.rounds,
            seconds: config.max_seconds,
        });
    }
    rollout.finish_recording()?;
    Ok((summary.stats, summary.seconds, summary.stages))
}

/// The view's name in recordings and reports.
pub fn view_name(view: View) -> &'static str {
    match view {
        View::Ego => "ego",
        View::Third => "third",
    }
}
