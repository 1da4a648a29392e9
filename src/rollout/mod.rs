//! The one rollout engine: demonstrations, evaluation and deployment are configurations of it.
//!
//! Each control tick is one pass of sense -> controller -> safety -> backend -> monitors ->
//! record, at the control rate:
//! - **sense**: every camera frame is read through the HAL's [`DepthCamera`] (one snapshot for
//!   all cameras of a tick), turned into the agent's observation (the cloud or image its
//!   [`Agent::wants`] names) and, for demonstrations, into the full record ([`RecordSensing`]:
//!   coloured clouds of every view, DP3's world cloud, the RGB image);
//! - **controller**: any [`Agent`] (a learned policy, the scripted operator, a replay), which
//!   reads ground truth only through the HAL's [`GroundTruth`], and only in simulation;
//! - **safety -> backend**: the [`ControlLoop`] tick through the [`SafetyLayer`];
//! - **monitors**: the task monitor ([`Task`]) on the simulator's ground truth, when set;
//! - **record**: one [`EpisodeRecorder`] for all three, with an optional event hook (deployment
//!   adds the safety layer's and the watchdog's events), and the live view ([`LiveFeed`]): the
//!   same frame on the same channels, built only while a client listens.

pub mod recorder;

use std::time::Instant;

use serde::{Deserialize, Serialize};

use crate::control::Agent;
use crate::hardware::{
    Clock, ControlLoop, ControllerError, DepthCamera, GroundTruth, HalError, RobotBackend,
    SafetyLayer,
};
use crate::live::{LiveFeed, LiveView};
use crate::policy::{CloudFrame, PolicyInputs};
use crate::record::encode::FrameEncoder;
use crate::record::{FrameRecord, RecordError, RgbImage};
use crate::robot::JointLayout;
use crate::sensor::pointcloud::{egocentric_cloud, world_cloud, Point};
use crate::sensor::{resize_rgb, DepthFrame, View};
use crate::sim::task::{Task, TaskStats};
use crate::util::rng::Rng;

pub use recorder::{world_poses, EpisodeRecorder};

/// Side of the RGB image image policies see, as the demonstrations record it.
pub const POLICY_RGB_SIZE: u32 = 224;

/// The pose names of the recorded camera optical frames.
pub const EGO_FRAME: &str = "head_camera_optical_frame";
pub const THIRD_FRAME: &str = "third_person_optical_frame";

/// Wall seconds per stage of a tick.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct StageTimes {
    /// Scene geometry, depth render, noise and point-cloud pipelines of every camera.
    pub sensing: f64,
    /// The RGB image.
    pub rgb: f64,
    /// Controller (operator, retargeting, policy), safety layer and the physics steps of the tick.
    pub control_and_physics: f64,
    /// Task monitors.
    pub monitors: f64,
    /// Encoding and writing the MCAP frame.
    pub recording: f64,
}

impl StageTimes {
    pub fn add(&mut self, o: &StageTimes) {
        self.sensing += o.sensing;
        self.rgb += o.rgb;
        self.control_and_physics += o.control_and_physics;
        self.monitors += o.monitors;
        self.recording += o.recording;
    }
}

/// What demonstrations record every tick besides what the agent saw: iDP3's coloured egocentric
/// cloud, the third-person view's cloud and DP3's world-frame cloud when that view is recorded,
/// and the recorded view's RGB image.
#[derive(Clone, Debug)]
pub struct RecordSensing {
    /// The head camera's name on the backend.
    pub ego_camera: String,
    /// The third-person camera's name, when that view is recorded.
    pub third_camera: Option<String>,
    /// Points per recorded egocentric / third-person cloud.
    pub points: usize,
    /// Points of DP3's world-frame cloud.
    pub world_points: usize,
    /// Also DP3's world-frame cloud from the head camera when no third-person view is recorded.
    pub world_cloud_in_ego: bool,
    /// Side of the recorded RGB image.
    pub rgb_size: u32,
}

/// When a rollout ends.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Until {
    /// After this many ticks (evaluation's episode length, a deployment's steps).
    Ticks(u64),
    /// Once the monitor counts this many successful rounds, or at `max_ticks` (a demonstration).
    Successes { rounds: u32, max_ticks: u64 },
}

/// What a rollout did.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RolloutSummary {
    pub ticks: u64,
    /// Backend time the rollout covered (s).
    pub seconds: f64,
    /// The monitor's counts (empty without a monitor).
    pub stats: TaskStats,
    /// Whether the end condition was met (false: a demonstration ran out of ticks).
    pub completed: bool,
    pub stages: StageTimes,
}

#[derive(Debug, thiserror::Error)]
pub enum RolloutError {
    #[error(transparent)]
    Hal(#[from] HalError),
    #[error(transparent)]
    Record(#[from] RecordError),
    #[error("{what} needs the simulator's ground truth; backend '{backend}' has none")]
    NoGroundTruth { what: &'static str, backend: String },
    #[error("the agent asked for a world-frame cloud, but this rollout has no workspace box")]
    NoWorkspace,
    #[error("cannot encode a task event: {0}")]
    Event(#[source] serde_json::Error),
}

/// Events a backend stack adds to each recorded tick (deployment: safety and watchdog events).
pub type EventHook<B> = Box<dyn FnMut(&SafetyLayer<B>) -> Vec<serde_json::Value>>;

/// The engine: a backend behind its safety layer, plus what this rollout senses, monitors and
/// records. Build with [`Rollout::new`] and the `with_*` methods, then [`Rollout::run`] an agent.
pub struct Rollout<B: RobotBackend> {
    backend: SafetyLayer<B>,
    control: ControlLoop,
    /// The camera the agent sees through, which view it is, and the rng of its cloud sampling.
    agent_camera: Option<String>,
    agent_view: View,
    agent_rng: Rng,
    /// DP3's workspace crop for world-frame clouds (from the scene; none on a real robot).
    workspace: Option<([f32; 3], [f32; 3])>,
    record_sensing: Option<(RecordSensing, Rng)>,
    monitor: Option<Box<dyn Task>>,
    recorder: Option<EpisodeRecorder>,
    live: Option<LiveFeed>,
    events: Option<EventHook<B>>,
    state_to_action: Vec<Option<usize>>,
    action_names: Vec<String>,
    stages: StageTimes,
}

impl<B: RobotBackend + DepthCamera + GroundTruth> Rollout<B> {
    /// A rollout at the control period `period` that senses nothing, monitors nothing and records
    /// nothing yet. `action_layout` is how recorded actions are laid out (the 25-d iDP3 action).
    pub fn new(backend: SafetyLayer<B>, period: f64, action_layout: &JointLayout) -> Self {
        let state_to_action = backend.layout().mapping_into(action_layout);
        Self {
            backend,
            control: ControlLoop::new(period),
            agent_camera: None,
            agent_view: View::Ego,
            agent_rng: Rng::new(0),
            workspace: None,
            record_sensing: None,
            monitor: None,
            recorder: None,
            live: None,
            events: None,
            state_to_action,
            action_names: action_layout
                .names()
                .iter()
                .map(|s| s.to_string())
                .collect(),
            stages: StageTimes::default(),
        }
    }

    /// The camera whose frames become the agent's observations, and the rng of their sampling.
    pub fn with_agent_camera(mut self, camera: &str, view: View, rng: Rng) -> Self {
        self.agent_camera = Some(camera.to_string());
        self.agent_view = view;
        self.agent_rng = rng;
        self
    }

    /// DP3's workspace box for world-frame clouds.
    pub fn with_workspace(mut self, workspace: ([f32; 3], [f32; 3])) -> Self {
        self.workspace = Some(workspace);
        self
    }

    /// Record the demonstrations' full sensing every tick, sampled with `rng`.
    pub fn with_record_sensing(mut self, sensing: RecordSensing, rng: Rng) -> Self {
        self.record_sensing = Some((sensing, rng));
        self
    }

    /// The task monitor (needs ground truth).
    pub fn with_monitor(mut self, task: Box<dyn Task>) -> Self {
        self.monitor = Some(task);
        self
    }

    pub fn with_recorder(mut self, recorder: EpisodeRecorder) -> Self {
        self.recorder = Some(recorder);
        self
    }

    /// Streams every tick to the live view while a client listens; `view` is the recorded or
    /// observed view (`"ego"` or `"third"`), whose optical frame the image is in.
    pub fn with_live(mut self, live: std::sync::Arc<LiveView>, view: &str) -> Self {
        let state_names = self.backend.layout().names();
        let encoder = FrameEncoder::new(
            state_names.iter().map(|s| s.to_string()).collect(),
            self.action_names.clone(),
            view,
        );
        self.live = Some(LiveFeed::new(live, encoder));
        self
    }

    /// Extra events per recorded tick.
    pub fn with_event_hook(mut self, hook: EventHook<B>) -> Self {
        self.events = Some(hook);
        self
    }

    pub fn backend(&self) -> &SafetyLayer<B> {
        &self.backend
    }

    pub fn backend_mut(&mut self) -> &mut SafetyLayer<B> {
        &mut self.backend
    }

    /// Completes the recording (if any) with the hook's remaining events in a closing frame.
    pub fn finish_recording(&mut self) -> Result<Option<std::path::PathBuf>, RolloutError> {
        let Some(recorder) = self.recorder.take() else {
            return Ok(None);
        };
        let events = match self.events.as_mut() {
            Some(hook) => hook(&self.backend),
            None => Vec::new(),
        };
        Ok(Some(recorder.finish(events, self.control.period)?))
    }

    /// Runs `agent` until `until`. `progress(tick, stats)` is called after every tick. A failed
    /// tick still records what it observed before the error is returned.
    pub fn run(
        &mut self,
        agent: &mut dyn Agent,
        until: Until,
        mut progress: impl FnMut(u64, &TaskStats),
    ) -> Result<RolloutSummary, RolloutError> {
        let needs_truth = agent.wants_ground_truth() || self.monitor.is_some();
        if needs_truth && self.backend.ground_truth().is_none() {
            return Err(RolloutError::NoGroundTruth {
                what: if self.monitor.is_some() {
                    "a task monitor"
                } else {
                    "this controller"
                },
                backend: self.backend.name().to_string(),
            });
        }
        let start = self.control.begin(&mut self.backend, agent)?;
        let mut tick = 0u64;
        let completed = loop {
            let stats = self.monitor.as_ref().map(|m| m.stats());
            match until {
                Until::Ticks(n) if tick >= n => break true,
                Until::Successes { rounds, .. } if stats.is_some_and(|s| s.successes >= rounds) => {
                    break true
                }
                Until::Successes { max_ticks, .. } if tick >= max_ticks => break false,
                _ => {}
            }
            self.tick(agent, start, tick)?;
            tick += 1;
            let empty = TaskStats::default();
            progress(tick, self.monitor.as_ref().map_or(&empty, |m| m.stats()));
        };
        Ok(RolloutSummary {
            ticks: tick,
            seconds: tick as f64 * self.control.period,
            stats: self
                .monitor
                .as_ref()
                .map(|m| m.stats().clone())
                .unwrap_or_default(),
            completed,
            stages: self.stages.clone(),
        })
    }

    /// One tick: sense, act, command, monitor, record.
    fn tick(&mut self, agent: &mut dyn Agent, start: f64, tick: u64) -> Result<(), RolloutError> {
        let t_sense = Instant::now();
        let wants = agent.wants();
        // Every camera this tick reads, captured from one snapshot.
        let mut names: Vec<&str> = Vec::new();
        if let Some((rs, _)) = &self.record_sensing {
            names.push(&rs.ego_camera);
            if let Some(t) = &rs.third_camera {
                names.push(t);
            }
        }
        let agent_index = match (&wants, &self.agent_camera) {
            (Some(_), Some(cam)) => Some(match names.iter().position(|n| n == cam) {
                Some(i) => i,
                None => {
                    names.push(cam);
                    names.len() - 1
                }
            }),
            (Some(_), None) => {
                return Err(HalError::Controller {
                    tick,
                    source: ControllerError::Missing(
                        "the controller asked for a camera frame; this rollout has no camera",
                    ),
                }
                .into())
            }
            (None, _) => None,
        };
        let frames = if names.is_empty() {
            Vec::new()
        } else {
            self.backend.capture_set(&names)?
        };

        // A frame is built for the recording and, while a client listens, the live view.
        let live_wants = self.live.as_ref().is_some_and(LiveFeed::wants_frames);
        let record = self.recorder.is_some() || live_wants;
        let mut frame = FrameRecord::empty(tick, self.backend.now());
        let mut cameras: Vec<(&str, rapier3d::math::Pose)> = Vec::new();
        if let Some((rs, rng)) = self.record_sensing.as_mut() {
            let ego = &frames[0];
            frame.ego_cloud = egocentric_cloud(
                &ego.depth,
                Some(&ego.color),
                &ego.intrinsics,
                rs.points,
                rng,
            );
            cameras.push((EGO_FRAME, ego.pose));
            // The recorded view: its RGB image and, where recorded, DP3's world cloud.
            let view = match rs.third_camera {
                Some(_) => {
                    let f = &frames[1];
                    cameras.push((THIRD_FRAME, f.pose));
                    frame.third_cloud = Some(egocentric_cloud(
                        &f.depth,
                        Some(&f.color),
                        &f.intrinsics,
                        rs.points,
                        rng,
                    ));
                    f
                }
                None => ego,
            };
            if rs.third_camera.is_some() || rs.world_cloud_in_ego {
                let ws = self.workspace.ok_or(RolloutError::NoWorkspace)?;
                frame.world_cloud = Some(world_cloud(
                    &view.depth,
                    Some(&view.color),
                    &view.intrinsics,
                    &view.pose,
                    ws,
                    rs.world_points,
                ));
            }
            let t_rgb = Instant::now();
            self.stages.sensing += (t_rgb - t_sense).as_secs_f64();
            frame.rgb = Some(RgbImage {
                width: rs.rgb_size,
                height: rs.rgb_size,
                pixels: resize_rgb(
                    &view.color,
                    view.intrinsics.width,
                    view.intrinsics.height,
                    rs.rgb_size,
                    rs.rgb_size,
                ),
            });
            self.stages.rgb += t_rgb.elapsed().as_secs_f64();
        }
        if let (Some(inputs), Some(i)) = (&wants, agent_index) {
            let t_agent = Instant::now();
            let f = &frames[i];
            let (cloud, image) = self.agent_observation(inputs, f)?;
            agent.see(
                cloud.iter().map(|p| [p[0], p[1], p[2]]).collect(),
                image.clone(),
            );
            if self.record_sensing.is_none() && record {
                // Without the full record, a tick's record shows what the agent saw.
                let is_third = self.agent_view == View::Third;
                cameras.push((if is_third { THIRD_FRAME } else { EGO_FRAME }, f.pose));
                match inputs.cloud {
                    Some(CloudFrame::World) => frame.world_cloud = Some(cloud),
                    _ if is_third => frame.third_cloud = Some(cloud),
                    _ => frame.ego_cloud = cloud,
                }
                frame.rgb = image;
            }
            self.stages.sensing += t_agent.elapsed().as_secs_f64();
        }

        let t_control = Instant::now();
        if let Some(sim) = self.backend.ground_truth() {
            if record {
                frame.poses = world_poses(sim, &cameras);
            }
            if agent.wants_ground_truth() {
                agent
                    .perceive(sim, self.monitor.as_deref())
                    .map_err(|source| HalError::Controller { tick, source })?;
            }
        }
        let mut sent: Option<(Vec<f32>, Vec<f32>)> = None;
        let (map, action_len) = (&self.state_to_action, self.action_names.len());
        let result = self
            .control
            .tick(&mut self.backend, agent, start, tick, &mut |r| {
                if record {
                    let mut action = vec![0.0f32; action_len];
                    for (i, m) in map.iter().enumerate() {
                        if let (Some(a), Some(v)) = (m, r.sent.get(i)) {
                            action[*a] = *v;
                        }
                    }
                    sent = Some((r.state.positions.clone(), action));
                }
            });
        let t_monitor = Instant::now();
        self.stages.control_and_physics += (t_monitor - t_control).as_secs_f64();
        if result.is_ok() {
            if let (Some(task), Some(sim)) =
                (self.monitor.as_mut(), self.backend.ground_truth_mut())
            {
                let events = task.update(sim);
                for e in &events {
                    tracing::debug!(time = frame.time, event = ?e, "task");
                }
                frame.events = events
                    .iter()
                    .map(serde_json::to_value)
                    .collect::<Result<_, _>>()
                    .map_err(RolloutError::Event)?;
            }
        }
        let t_record = Instant::now();
        self.stages.monitors += (t_record - t_monitor).as_secs_f64();
        if let Some((state, action)) = sent {
            frame.state = state;
            frame.action = action;
            // Without a recorder the hook runs only while a live client listens, so the first
            // tick a client sees carries the events since the hook's previous call.
            if let Some(hook) = self.events.as_mut() {
                frame.events.extend(hook(&self.backend));
            }
            if let Some(rec) = self.recorder.as_mut() {
                rec.write(&frame)?;
            }
            if let Some(live) = self.live.as_ref().filter(|_| live_wants) {
                live.send(&frame, self.backend.ground_truth());
            }
        }
        self.stages.recording += t_record.elapsed().as_secs_f64();
        Ok(result?)
    }

    /// Shows `agent` what it would sense before a first tick (its camera observation, the ground
    /// truth), without acting or stepping. The blind controls take their frozen view this way
    /// from another episode's rollout (see [`crate::control::Blind`]).
    pub fn show(&mut self, agent: &mut dyn Agent) -> Result<(), RolloutError> {
        if let (Some(inputs), Some(camera)) = (agent.wants(), self.agent_camera.clone()) {
            let frame = self.backend.capture(&camera)?;
            let (cloud, image) = self.agent_observation(&inputs, &frame)?;
            agent.see(cloud.iter().map(|p| [p[0], p[1], p[2]]).collect(), image);
        }
        if agent.wants_ground_truth() {
            if let Some(sim) = self.backend.ground_truth() {
                agent
                    .perceive(sim, self.monitor.as_deref())
                    .map_err(|source| HalError::Controller { tick: 0, source })?;
            }
        }
        Ok(())
    }

    /// The agent's observation from `f`: its cloud and, if it reads one, its RGB image.
    fn agent_observation(
        &mut self,
        inputs: &PolicyInputs,
        f: &DepthFrame,
    ) -> Result<(Vec<Point>, Option<RgbImage>), RolloutError> {
        let cloud = self.agent_cloud(inputs, f)?;
        let image = inputs.image.then(|| RgbImage {
            width: POLICY_RGB_SIZE,
            height: POLICY_RGB_SIZE,
            pixels: resize_rgb(
                &f.color,
                f.intrinsics.width,
                f.intrinsics.height,
                POLICY_RGB_SIZE,
                POLICY_RGB_SIZE,
            ),
        });
        Ok((cloud, image))
    }

    /// The agent's cloud from `f`, as the demonstrations recorded it for its method (without
    /// colour: policies read xyz).
    fn agent_cloud(
        &mut self,
        inputs: &PolicyInputs,
        f: &DepthFrame,
    ) -> Result<Vec<Point>, RolloutError> {
        let n = inputs.num_points;
        Ok(match inputs.cloud {
            Some(CloudFrame::Camera) => {
                egocentric_cloud(&f.depth, None, &f.intrinsics, n, &mut self.agent_rng)
            }
            Some(CloudFrame::World) => {
                let ws = self.workspace.ok_or(RolloutError::NoWorkspace)?;
                world_cloud(&f.depth, None, &f.intrinsics, &f.pose, ws, n)
            }
            None => Vec::new(),
        })
    }
}
