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
use std::time::Instant;

use rapier3d::math::{Pose, Vector};
use serde::{Deserialize, Serialize};

use crate::hardware::{ControlLoop, Controller, JointState, SafetyConfig, SafetyLayer, SimBackend};
use crate::record::{EpisodeMeta, EpisodeWriter, FrameRecord, RgbImage, WorldPose};
use crate::robot::layout::ACTION_CHANNELS;
use crate::robot::{JointLayout, RobotModel, Side};
use crate::scene::Scene;
use crate::sensor::pointcloud::{egocentric_cloud, world_cloud, CROP_FAR};
use crate::sensor::snapshot::workspace_box;
use crate::sensor::{resize_rgb, L515Mode, NoiseConfig, SceneGeometry, SimCamera, View};
use crate::sim::task::{self, Task, TaskEvent, TaskKind, TaskStats};
use crate::sim::{SimConfig, Simulator};
use crate::teleop::operator::{OperatorConfig, Perception, ScriptedOperator};
use crate::teleop::retarget::{RetargetConfig, Retargeter};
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

/// Wall seconds per stage of a tick.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct StageTimes {
    /// Scene geometry, depth render, noise and point-cloud pipelines of every camera.
    pub sensing: f64,
    /// The RGB image.
    pub rgb: f64,
    /// Operator, retargeting (IK, filter), safety layer and the physics steps of the tick.
    pub control_and_physics: f64,
    /// Task monitors.
    pub monitors: f64,
    /// Encoding and writing the MCAP frame.
    pub recording: f64,
}

impl StageTimes {
    fn add(&mut self, o: &StageTimes) {
        self.sensing += o.sensing;
        self.rgb += o.rgb;
        self.control_and_physics += o.control_and_physics;
        self.monitors += o.monitors;
        self.recording += o.recording;
    }
}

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
    /// Simulated seconds of demonstration per CPU second: real-time factor per core.
    pub realtime_per_core: f64,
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
    #[error("cannot create output directory {dir}: {message}")]
    Io { dir: String, message: String },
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
                    TaskEvent::RoundEnd { success, score, .. } => {
                        s.rounds += 1;
                        s.successes += success as u32;
                        s.score_sum += score;
                    }
                    _ => {}
                }
            }
        }
    }
    s
}

/// Sign of the wrist-yaw command that tips a right-hand side grasp toward its palm.
const TWIST_SIGN: f32 = 1.0;

/// The operator plus retargeting as a HAL [`Controller`]. The operator's perception is set by the
/// generator before each tick (it reads the simulator's ground truth, with its own delay).
struct TeleopController {
    operator: ScriptedOperator,
    retarget: Retargeter,
    state_layout: JointLayout,
    action_layout: JointLayout,
    perception: Option<Perception>,
    q_full: Vec<f32>,
    root: Pose,
}

impl Controller for TeleopController {
    fn reset(&mut self, _state: &JointState) {
        self.retarget.reset();
    }

    fn act(&mut self, _tick: u64, time: f64, _state: &JointState) -> Result<Vec<f32>, String> {
        let p = self
            .perception
            .take()
            .ok_or("no perception for this tick")?;
        let human = self.operator.act(p);
        let out = self
            .retarget
            .step(time, &human, &self.q_full, self.root)
            .map_err(|e| e.to_string())?;
        let mut action = out.action;
        let (side, twist) = self.operator.twist();
        if twist != 0.0 {
            let name = format!("{}_wrist_yaw", side.name());
            if let Some(i) = self.action_layout.index_of(&name) {
                let c = &self.action_layout.channels()[i];
                action[i] = (action[i] + TWIST_SIGN * twist).clamp(c.lower, c.upper);
            }
        }
        tracing::trace!(
            time,
            position_error = out.right_ik.position_error,
            rotation_error = out.right_ik.rotation_error,
            "right arm IK"
        );
        // Channels the action does not command (waist yaw and roll, head roll, wrist roll and
        // pitch) are held at zero, as iDP3's deployment does.
        let mut targets = vec![0.0f32; self.state_layout.len()];
        self.action_layout
            .scatter_into(&action, &self.state_layout, &mut targets);
        Ok(targets)
    }
}

/// Ground-truth poses recorded each tick: cameras, the hands' base links and the objects.
pub(crate) fn world_poses(sim: &Simulator, cameras: &[(&str, Pose)]) -> Vec<WorldPose> {
    let wp = |name: &str, p: Pose| WorldPose {
        name: name.to_string(),
        parent: "world".into(),
        translation: [p.translation.x, p.translation.y, p.translation.z],
        rotation: [p.rotation.x, p.rotation.y, p.rotation.z, p.rotation.w],
    };
    let mut out: Vec<WorldPose> = cameras.iter().map(|(n, p)| wp(n, *p)).collect();
    let m = sim.model();
    for name in [
        "base_link",
        "torso_link",
        "L_hand_base_link",
        "R_hand_base_link",
    ] {
        if let Some(l) = m.link_id(name) {
            out.push(wp(name, sim.link_pose(l)));
        }
    }
    for (i, o) in sim.objects().iter().enumerate() {
        out.push(wp(&o.name, sim.object_pose(i)));
    }
    out
}

/// Generates demonstrations `0..demos` into `out`, skipping complete ones already there.
/// `progress(done_ticks_in_demo, demo_index, stats)` is called every tick.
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
    mut progress: impl FnMut(usize, &TaskStats),
) -> Result<DemoSummary, DemoError> {
    std::fs::create_dir_all(out).map_err(|e| DemoError::Io {
        dir: out.display().to_string(),
        message: e.to_string(),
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
    summary.realtime_per_core = if summary.cpu_seconds > 0.0 {
        generated_sim / summary.cpu_seconds
    } else {
        0.0
    };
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
    progress: &mut impl FnMut(usize, &TaskStats),
) -> Result<(TaskStats, f64, StageTimes), DemoError> {
    let model = RobotModel::default_gr1()?;
    let mut sim_config = config.sim.clone();
    sim_config.grasp.follow_rotation |= task_kind == TaskKind::Pour;
    let sim = Simulator::new(scene, &scene.sample(seed), model.clone(), sim_config)?;
    let mut task: Box<dyn Task> = task::build(task_kind, scene, seed)?;
    let mut ego = SimCamera::egocentric(&sim, config.camera_mode, config.noise.clone(), seed)?;
    if !config.world_cloud_in_ego {
        // Its depth feeds only the egocentric cloud, which keeps depths below 1 m.
        ego = ego.with_depth_limit(CROP_FAR);
    }
    let mut third = match view {
        View::Third => Some(SimCamera::third_person(
            scene,
            config.camera_mode,
            config.noise.clone(),
            seed ^ 0x0074_6869_7264,
        )?),
        View::Ego => None,
    };
    let state_layout = JointLayout::state32(&model)?;
    let action_layout = JointLayout::action25(&model)?;
    let retarget = Retargeter::new(&model, config.retarget.clone())?;

    // The operator's home: tool poses at the start pose; its head straight above the waist pivot.
    let q0 = sim.joint_positions().to_vec();
    let root0 = sim.link_pose(model.root);
    let home = [
        retarget.arm(Side::Left).tool_pose(&q0, root0)?,
        retarget.arm(Side::Right).tool_pose(&q0, root0)?,
    ];
    let head_home =
        Pose::from_translation(retarget.upper_body().pivot() + Vector::new(0.0, 0.0, 0.5));
    let operator =
        ScriptedOperator::new(config.operator.clone(), task_kind, seed, home, head_home)?;
    let mut controller = TeleopController {
        operator,
        retarget,
        state_layout: state_layout.clone(),
        action_layout: action_layout.clone(),
        perception: None,
        q_full: q0,
        root: root0,
    };
    let mut backend = SafetyLayer::new(
        SimBackend::new(sim),
        &SafetyConfig {
            period: config.sim.control_period,
            ..SafetyConfig::default()
        },
    )?;
    let control = ControlLoop::new(config.sim.control_period);
    let meta = EpisodeMeta {
        task: task_kind.name().into(),
        scene: scene.name.clone(),
        scene_file: scene_file.into(),
        seed,
        view: match view {
            View::Ego => "ego".into(),
            View::Third => "third".into(),
        },
        control_period: config.sim.control_period,
        config: serde_json::json!({ "demo_index": index, "demo": config }),
        crate_version: env!("CARGO_PKG_VERSION").into(),
        state_names: state_layout.names().iter().map(|s| s.to_string()).collect(),
        action_names: ACTION_CHANNELS.iter().map(|s| s.to_string()).collect(),
    };
    let mut writer = EpisodeWriter::create(path, &meta)?;
    let workspace = workspace_box(scene);
    let mut cloud_rng = Rng::derive(seed, "cloud-sampling");
    let start = control.begin(&mut backend, &mut controller)?;
    let max_ticks = (config.max_seconds / config.sim.control_period).ceil() as u64;
    let mut tick = 0u64;
    let mut stages = StageTimes::default();
    let to_action = state_layout.mapping_into(&action_layout);
    while task.stats().successes < config.rounds {
        if tick >= max_ticks {
            return Err(DemoError::TooSlow {
                index,
                rounds: task.stats().successes,
                wanted: config.rounds,
                seconds: config.max_seconds,
            });
        }
        // Observe: cameras and ground truth at the tick's time.
        let t_sense = Instant::now();
        let sim = &backend.inner().sim;
        let geo = SceneGeometry::from_sim(sim);
        let ego_pose = ego.pose(sim);
        let ego_frame = ego.capture_geometry(&geo, ego_pose);
        let ego_cloud = egocentric_cloud(
            &ego_frame.depth,
            Some(&ego_frame.color),
            &ego_frame.intrinsics,
            config.points,
            &mut cloud_rng,
        );
        let mut cams = vec![("head_camera_optical_frame", ego_pose)];
        let (third_cloud, world, rgb_frame) = match third.as_mut() {
            Some(cam) => {
                let pose = cam.pose(sim);
                let f = cam.capture_geometry(&geo, pose);
                cams.push(("third_person_optical_frame", pose));
                let c = egocentric_cloud(
                    &f.depth,
                    Some(&f.color),
                    &f.intrinsics,
                    config.points,
                    &mut cloud_rng,
                );
                let w = world_cloud(
                    &f.depth,
                    Some(&f.color),
                    &f.intrinsics,
                    &pose,
                    workspace,
                    config.world_points,
                );
                (Some(c), Some(w), f)
            }
            None => {
                let w = config.world_cloud_in_ego.then(|| {
                    world_cloud(
                        &ego_frame.depth,
                        Some(&ego_frame.color),
                        &ego_frame.intrinsics,
                        &ego_pose,
                        workspace,
                        config.world_points,
                    )
                });
                (None, w, ego_frame)
            }
        };
        let t_rgb = Instant::now();
        stages.sensing += (t_rgb - t_sense).as_secs_f64();
        let rgb = resize_rgb(
            &rgb_frame.color,
            rgb_frame.intrinsics.width,
            rgb_frame.intrinsics.height,
            config.rgb_size,
            config.rgb_size,
        );
        let t_control = Instant::now();
        stages.rgb += (t_control - t_rgb).as_secs_f64();
        let poses = world_poses(sim, &cams);
        let scene_now = task.scene(sim);
        let object = scene_now.object;
        controller.perception = Some(Perception {
            time: sim.time(),
            object: sim.object_pose(object),
            object_height: sim.objects()[object].shape.height() as f32,
            tool: [sim.grasp_point(Side::Left), sim.grasp_point(Side::Right)],
            holding: [
                task::holder(sim, object) == Some(Side::Left),
                task::holder(sim, object) == Some(Side::Right),
            ],
            scene: scene_now,
            eyes: ego_pose.translation,
        });
        controller.q_full = sim.joint_positions().to_vec();
        controller.root = sim.link_pose(model.root);
        let time = sim.time();
        let mut record: Option<(Vec<f32>, Vec<f32>)> = None;
        control.tick(&mut backend, &mut controller, start, tick, &mut |r| {
            let mut action = vec![0.0f32; ACTION_CHANNELS.len()];
            for (i, m) in to_action.iter().enumerate() {
                if let Some(a) = m {
                    action[*a] = r.sent[i];
                }
            }
            record = Some((r.state.positions.clone(), action));
        })?;
        let t_monitor = Instant::now();
        stages.control_and_physics += (t_monitor - t_control).as_secs_f64();
        let events = task.update(&mut backend.inner_mut().sim);
        let t_record = Instant::now();
        stages.monitors += (t_record - t_monitor).as_secs_f64();
        for e in &events {
            tracing::debug!(time, event = ?e, "task");
        }
        let (state, action) = record.unwrap_or_default();
        writer.write_frame(&FrameRecord {
            tick,
            time,
            state,
            action,
            ego_cloud,
            third_cloud,
            world_cloud: world,
            rgb: Some(RgbImage {
                width: config.rgb_size,
                height: config.rgb_size,
                pixels: rgb,
            }),
            events: events
                .iter()
                .filter_map(|e| serde_json::to_value(e).ok())
                .collect(),
            poses,
        })?;
        stages.recording += t_record.elapsed().as_secs_f64();
        tick += 1;
        progress(index, task.stats());
    }
    writer.finish()?;
    Ok((
        task.stats().clone(),
        tick as f64 * config.sim.control_period,
        stages,
    ))
}
