//! Deployment: a trained policy drives the simulated or the real GR1 through the same control
//! loop, safety layer and camera-to-cloud path as evaluation (`idp3 deploy --backend sim|gr1`).
//!
//! The stack, outermost first: `SafetyLayer` (position, step, velocity and acceleration limits,
//! NaN rejection) -> `Watchdog` (stale state or frames, frozen state, a frozen clock, tracking
//! error, Ctrl-C: hold with the motors on, then the configured escalation) -> `DryRun` (only
//! with `--dry-run`: prints commands instead of sending) -> the backend.
//!
//! A run: enable the motors at the measured pose, move to the initial pose slowly along iDP3's
//! start-up path ([`startup_path`]: linear ramps through its reset waypoints over
//! [`DeployConfig::startup_seconds`], through the same loop and limits), then run the policy for
//! `steps` control ticks. A normal end holds the last pose with the motors on (disabling would
//! drop the arms); so does every fault, reported in [`DeployReport::stopped`].

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use serde::{Deserialize, Serialize};

use crate::control::{PolicyController, Uncommanded};
use crate::hardware::decorators::{DryRun, WithCamera};
use crate::hardware::gr1::{self, Gr1Config, HandsConfig};
use crate::hardware::realsense::{self, RealSenseConfig};
use crate::hardware::watchdog::{TripReason, WatchdogEvent};
use crate::hardware::{
    ControlLoop, Controller, ControllerError, DepthCamera, Diagnostics, GroundTruth, HalError,
    JointState, MotorPower, RobotBackend, SafetyConfig, SafetyLayer, SimBackend, WallClock,
    Watchdog, WatchdogConfig,
};
use crate::live::LiveView;
use crate::policy::Policy;
use crate::record::EpisodeMeta;
use crate::robot::{JointLayout, RobotModel};
use crate::rollout::{EpisodeRecorder, EventHook, Rollout, RolloutError, Until};
use crate::scene::Scene;
use crate::sensor::camera::CameraMismatch;
use crate::sensor::{CameraSpec, L515Mode, NoiseConfig, SimCamera, View};
use crate::sim::{SimConfig, Simulator};
use crate::util::rng::Rng;
use crate::util::InvalidConfig;

/// The embedded default configuration (`idp3 deploy` without `--config`), documented field by
/// field; a `--config` file overrides any subset.
pub const DEFAULT_CONFIG: &str = r#"# idp3 deploy configuration
# Control period (s): 15 Hz as in the paper.
control_period = 0.06666666666666667
# Seconds of the slow start-up ramp from the measured pose to the initial pose.
startup_seconds = 3.0
# The camera the policy sees through.
camera = "ego"

[robot]            # the Fourier robot server (fourier-grx, zenoh 0.11)
ip = "192.168.137.252"
port = 7447
namespace = ""     # REQUIRED for --backend gr1: "gr/<robot_id>" (GRX_ROBOT_ID) or "gr/daq"
control_mode = "position"   # or "pd" with [robot.gains]; neither verified on a robot (README)
query_timeout_ms = 2000
first_state_timeout = 2.0

[hands]            # Inspire hands behind the GR1's UDP bridges
left = "192.168.137.19:2333"
right = "192.168.137.39:2333"
id = 1
timeout_ms = 5                 # one try of a request; a lost reply is retried once in the tick
retries = 1
tick_budget_ms = 24            # both hands' reads and writes in one tick
max_consecutive_failures = 5   # failed exchanges in a row before the run ends (the arms hold)
startup_timeout_ms = 100       # clear errors, presets, error/status read
# speed = [1000, 1000, 1000, 1000, 1000, 1000]   # written at start-up when given (0..=1000)
# force = [500, 500, 500, 500, 500, 500]
health_every_ticks = 15        # ERROR and STATUS re-read in turn (0: at start-up only)
command_order = "by-side"      # "idp3": the command's first hand block to `right`, as iDP3 sends

[realsense]        # the L515 through the pyrealsense2 helper
python = "python3"
width = 640
height = 480
fps = 30
first_frame_timeout = 3.0   # s; the first frame's intrinsics must match the policy's camera

[watchdog]
state_max_age = 0.2
frame_max_age = 0.5
hold_ticks = 8
escalation = "hold"   # after the hold the run ends with the motors on ("disable": torque off)
tracking_tolerance = 0.5   # rad from the target, waist/head/arms, for tracking_reads reads: hold
tracking_reads = 10
clock_tolerance = 1e-6
frozen_state_reads = 6
frozen_command_change = 0.01

[limits]
# Fourier's narrower GR1T2 teleoperation limits on top of the URDF (reference 1.7).
practical = true
speed_fraction = 0.5
position_overrides = []   # [["left_elbow_pitch", -2.0, 0.0], ...]
velocity_overrides = []   # [["head_yaw", 0.5], ...]
max_acceleration = 8.0    # rad/s^2, joint angles speed up at most this fast (braking is free)

[sim]              # --backend sim
seed = 0
camera_mode = "qvga"
"#;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LimitsConfig {
    pub practical: bool,
    pub speed_fraction: f32,
    pub position_overrides: Vec<(String, f32, f32)>,
    pub velocity_overrides: Vec<(String, f32)>,
    /// Largest speed-up of a joint angle (rad/s^2); 0 = unlimited.
    pub max_acceleration: f32,
}

impl Default for LimitsConfig {
    fn default() -> Self {
        Self {
            practical: true,
            speed_fraction: 0.5,
            position_overrides: Vec::new(),
            velocity_overrides: Vec::new(),
            max_acceleration: 8.0,
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimDeployConfig {
    /// Scene file; the embedded lab scene when absent.
    pub scene: Option<PathBuf>,
    pub seed: u64,
    pub camera_mode: L515Mode,
}

impl Default for SimDeployConfig {
    fn default() -> Self {
        Self {
            scene: None,
            seed: 0,
            camera_mode: L515Mode::Qvga,
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DeployConfig {
    pub control_period: f64,
    pub startup_seconds: f64,
    pub camera: String,
    pub robot: Gr1Config,
    pub hands: HandsConfig,
    pub realsense: RealSenseConfig,
    pub watchdog: WatchdogConfig,
    pub limits: LimitsConfig,
    pub sim: SimDeployConfig,
}

impl Default for DeployConfig {
    fn default() -> Self {
        Self {
            control_period: 1.0 / 15.0,
            startup_seconds: 3.0,
            camera: "ego".into(),
            robot: Gr1Config::default(),
            hands: HandsConfig::default(),
            realsense: RealSenseConfig::default(),
            watchdog: WatchdogConfig::default(),
            limits: LimitsConfig::default(),
            sim: SimDeployConfig::default(),
        }
    }
}

/// The underlying error of a failed step, kept as the source (a sentence where the failure is a
/// check of ours rather than another error).
pub type Cause = Box<dyn std::error::Error + Send + Sync>;

#[derive(Debug, thiserror::Error)]
pub enum DeployError {
    #[error("deploy config {file}: {message}")]
    Config { file: String, message: String },
    #[error("deploy config {file}: {source}")]
    Invalid {
        file: String,
        #[source]
        source: InvalidConfig,
    },
    #[error("cannot load the policy from {}: {source}", dir.display())]
    Policy {
        dir: PathBuf,
        #[source]
        source: Cause,
    },
    #[error(transparent)]
    Hal(#[from] HalError),
    #[error("{context}: {source}")]
    Setup {
        context: String,
        #[source]
        source: Cause,
    },
    #[error("recording {file}: {source}")]
    Record {
        file: String,
        #[source]
        source: Cause,
    },
    #[error("{0}: the policy would see another cloud than its demonstrations showed")]
    Camera(#[from] CameraMismatch),
}

impl DeployConfig {
    /// The embedded default.
    pub fn embedded() -> Result<Self, DeployError> {
        Self::parse(DEFAULT_CONFIG, "<embedded default>")
    }

    pub fn parse(text: &str, file: &str) -> Result<Self, DeployError> {
        let c: DeployConfig = toml::from_str(text).map_err(|e| DeployError::Config {
            file: file.into(),
            message: e.to_string().trim_end().to_string(),
        })?;
        c.validate().map_err(|source| DeployError::Invalid {
            file: file.into(),
            source,
        })?;
        Ok(c)
    }

    pub fn load(path: &Path) -> Result<Self, DeployError> {
        let file = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|e| DeployError::Config {
            file: file.clone(),
            message: e.to_string(),
        })?;
        Self::parse(&text, &file)
    }

    pub fn validate(&self) -> Result<(), InvalidConfig> {
        if !(self.control_period > 0.0 && self.control_period.is_finite()) {
            return Err(InvalidConfig::new(
                "control_period",
                self.control_period,
                "must be positive",
            ));
        }
        if !(self.startup_seconds >= 0.0 && self.startup_seconds.is_finite()) {
            return Err(InvalidConfig::new(
                "startup_seconds",
                self.startup_seconds,
                "must be >= 0",
            ));
        }
        if self.robot.ip.parse::<std::net::IpAddr>().is_err() {
            return Err(InvalidConfig::new(
                "robot.ip",
                format!("\"{}\"", self.robot.ip),
                "not an IP address",
            ));
        }
        self.hands.validate()?;
        if let Some(g) = &self.robot.gains {
            for (field, v) in [
                ("pd_control_kp", &g.pd_control_kp),
                ("pd_control_kd", &g.pd_control_kd),
            ] {
                if v.len() != 32 {
                    return Err(InvalidConfig::new(
                        format!("robot.gains.{field}"),
                        format!("{v:?}"),
                        format!("has {} values; the robot has 32 joints", v.len()),
                    ));
                }
                if let Some(i) = v.iter().position(|x| !(*x >= 0.0 && x.is_finite())) {
                    return Err(InvalidConfig::new(
                        format!("robot.gains.{field}[{i}]"),
                        v[i],
                        "gains are finite and >= 0",
                    ));
                }
            }
        }
        self.watchdog.validate().map_err(|e| e.within("watchdog"))?;
        let limits = |e: &dyn std::fmt::Display| {
            InvalidConfig::new("limits", "the GR1's joint limits", e.to_string())
        };
        let model = RobotModel::default_gr1().map_err(|e| limits(&e))?;
        let layout = JointLayout::state32(&model).map_err(|e| limits(&e))?;
        crate::hardware::safety::resolve_limits(&layout, &self.safety(), "deploy")
            .map(|_| ())
            .map_err(|e| limits(&e))
    }

    /// The safety-layer configuration these limits give.
    pub fn safety(&self) -> SafetyConfig {
        let mut s = if self.limits.practical {
            SafetyConfig::gr1_practical(self.control_period)
        } else {
            SafetyConfig {
                period: self.control_period,
                ..SafetyConfig::default()
            }
        };
        s.speed_fraction = self.limits.speed_fraction;
        s.max_acceleration = self.limits.max_acceleration;
        s.position_overrides
            .extend(self.limits.position_overrides.iter().cloned());
        s.velocity_overrides
            .extend(self.limits.velocity_overrides.iter().cloned());
        s
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum BackendKind {
    Sim,
    Gr1,
}

pub struct DeployOptions {
    pub backend: BackendKind,
    pub checkpoint: PathBuf,
    pub config: DeployConfig,
    pub steps: u64,
    pub dry_run: bool,
    pub record: Option<PathBuf>,
    pub seed: u64,
    /// Stream every tick to the live view while a client listens.
    pub live: Option<Arc<LiveView>>,
}

#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct DeployReport {
    pub backend: String,
    pub dry_run: bool,
    pub startup_ticks: u64,
    pub policy_ticks: u64,
    pub policy_calls: u64,
    pub safety_events: usize,
    pub watchdog_events: Vec<WatchdogEvent>,
    /// Why the run stopped early (a trip: held, then escalated as configured), if it did.
    pub stopped: Option<String>,
    pub record: Option<PathBuf>,
    /// The backend's link counters over the run (the GR1: each hand's requests, retries,
    /// failures, stale datagrams, I/O time per tick, last ERROR and STATUS registers).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub links: Option<serde_json::Value>,
}

/// Loads the policy of a run directory (its `checkpoint/`) or a checkpoint directory. One small
/// function so the loader can be swapped for a generic one.
pub fn load_policy(run_dir: &Path, seed: u64) -> Result<Box<dyn Policy>, DeployError> {
    let bad = |source: Cause| DeployError::Policy {
        dir: run_dir.to_path_buf(),
        source,
    };
    let bad_msg = |message: String| bad(message.into());
    let cfg = crate::policy::stored_config(run_dir).map_err(|e| bad(e.into()))?;
    let (_, _, _, action_dim, state_dim) = cfg.shape();
    if state_dim != 32 || action_dim != 25 {
        return Err(bad_msg(format!(
            "the policy has state_dim {state_dim} and action_dim {action_dim}; the robot needs 32 and 25"
        )));
    }
    // The robot's camera path gives camera-frame clouds (iDP3's input); DP3 needs a calibrated
    // world frame and DP images, which deployment does not produce.
    if cfg.inputs().cloud != Some(crate::policy::CloudFrame::Camera) || cfg.inputs().image {
        return Err(bad_msg(format!(
            "deploy runs camera-frame point-cloud policies (iDP3); this is a {} policy",
            cfg.method().name()
        )));
    }
    let policy = crate::policy::load_policy(run_dir, seed).map_err(|e| bad(e.into()))?;
    if policy.camera().is_none() {
        return Err(bad_msg(format!(
            "the checkpoint records no camera ({}): it was trained from a zarr store or before \
             cameras were stored, so nothing says the robot's camera shows it what it was trained \
             on; train from MCAP demonstrations, or write that file for the camera its data came \
             from",
            crate::run_dir::CheckpointDir(&crate::policy::factory::checkpoint_dir(run_dir))
                .camera()
                .display()
        )));
    }
    Ok(policy)
}

/// Linear ramps from the measured pose through `waypoints`, the ticks shared equally.
struct StartupRamp {
    from: Vec<f32>,
    waypoints: Vec<Vec<f32>>,
    ticks: u64,
}

impl Controller for StartupRamp {
    fn reset(&mut self, state: &JointState) {
        self.from = state.positions.clone();
    }

    fn act(
        &mut self,
        tick: u64,
        _time: f64,
        _state: &JointState,
    ) -> Result<Vec<f32>, ControllerError> {
        let legs = self.waypoints.len().max(1) as f32;
        // Progress along the whole path, in legs: leg k runs from waypoint k-1 (or the measured
        // pose) to waypoint k.
        let p = ((tick + 1) as f32 / self.ticks.max(1) as f32).min(1.0) * legs;
        let k = (p.ceil() as usize).clamp(1, self.waypoints.len().max(1)) - 1;
        let Some(to) = self.waypoints.get(k) else {
            return Ok(self.from.clone());
        };
        let start = if k == 0 {
            &self.from
        } else {
            &self.waypoints[k - 1]
        };
        let s = (p - k as f32).clamp(0.0, 1.0);
        Ok(start.iter().zip(to).map(|(a, b)| a + (b - a) * s).collect())
    }
}

/// The start-up path of iDP3's deployment reset (`deploy.py`, `init_set_pos`; reference 5):
/// the arms first to `[-pi/12, 0, +-1.5, -1.6, 0, 0, 0]` (upper arms turned out, so the forearms
/// come up beside the body rather than through the table), the hands open, then to
/// `[-pi/12, 0, 0, -1.6, 0, 0, 0]`, then to `initial` (the simulator's start pose, where the
/// demonstrations began; iDP3 reaches its own by IK). Waist and head stay at 0 on the way.
pub fn startup_path(layout: &JointLayout, initial: &[f32]) -> Vec<Vec<f32>> {
    let pose = |yaw: f32| -> Vec<f32> {
        let mut q = initial.to_vec();
        for (i, c) in layout.channels().iter().enumerate() {
            let name = c.name;
            let side = if name.starts_with("left_") {
                1.0
            } else if name.starts_with("right_") {
                -1.0
            } else {
                0.0
            };
            q[i] = match name.split_once('_').map(|(_, j)| j) {
                _ if name.starts_with("waist_") || name.starts_with("head_") => 0.0,
                Some("shoulder_pitch") => -std::f32::consts::PI / 12.0,
                Some("shoulder_roll")
                | Some("wrist_yaw")
                | Some("wrist_roll")
                | Some("wrist_pitch") => 0.0,
                Some("shoulder_yaw") => side * yaw,
                Some("elbow_pitch") => -1.6,
                // Hand channels: open.
                _ if !matches!(c.unit, crate::robot::ChannelUnit::Radians) => 1.0,
                _ => q[i],
            };
        }
        q
    };
    vec![pose(1.5), pose(0.0), initial.to_vec()]
}

/// The initial pose in channel units: iDP3's deployment start pose (the simulator's).
pub fn initial_pose(model: &RobotModel, layout: &JointLayout) -> Vec<f32> {
    let q = crate::sim::initial_pose(model, layout);
    layout
        .channels()
        .iter()
        .map(|c| c.unit.from_joint(q[c.joint]))
        .collect()
}

fn setup(context: &str, e: impl Into<Cause>) -> DeployError {
    DeployError::Setup {
        context: context.into(),
        source: e.into(),
    }
}

/// Runs a deployment. `out` receives the dry-run lines; `stop` is the Ctrl-C flag.
pub fn deploy(
    opts: &DeployOptions,
    out: Box<dyn Write + Send>,
    stop: Arc<AtomicBool>,
) -> Result<DeployReport, DeployError> {
    let cfg = &opts.config;
    match opts.backend {
        BackendKind::Gr1 => {
            // Feature checks first: a build without them fails before touching the network.
            let transport = gr1::open_zenoh(&cfg.robot)?;
            let mut out = out;
            if opts.dry_run {
                writeln!(
                    out,
                    "dry-run: robot server {} namespace \"{}\", mode {:?}",
                    cfg.robot.endpoint(),
                    cfg.robot.namespace,
                    cfg.robot.control_mode
                )
                .map_err(|e| setup("dry-run output", e))?;
            }
            // The policy and its camera before the camera, hands and body are opened.
            let mut policy = load_policy(&opts.checkpoint, opts.seed)?;
            let rs = &cfg.realsense;
            if let Some(trained) = policy.camera() {
                let i = &trained.intrinsics;
                if (i.width, i.height) != (rs.width, rs.height) {
                    return Err(DeployError::Camera(CameraMismatch {
                        trained: trained.to_string(),
                        live: format!("[realsense] width = {}, height = {}", rs.width, rs.height),
                        why: format!("set [realsense] width = {}, height = {}", i.width, i.height),
                    }));
                }
            }
            let camera = realsense::open_l515(&cfg.camera, rs)?;
            let header = camera
                .first_header(std::time::Duration::from_secs_f64(
                    rs.first_frame_timeout.max(0.0),
                ))
                .map_err(|e| setup("camera", e))?;
            // A calibrated L515 within the intrinsics tolerance.
            CameraSpec::check(
                policy.camera(),
                &CameraSpec::with_intrinsics(header.intrinsics()),
                "the L515's first frame",
                crate::sensor::camera::INTRINSICS_TOLERANCE,
            )?;
            let hands = gr1::InspireHands::open(&cfg.hands)?;
            let body = gr1::Gr1Backend::connect(
                transport,
                cfg.robot.clone(),
                hands,
                WallClock::default(),
            )?;
            let backend = WithCamera {
                inner: body,
                camera,
            };
            if opts.dry_run {
                drive(DryRun::new(backend, out), policy.as_mut(), opts, stop)
            } else {
                drive(backend, policy.as_mut(), opts, stop)
            }
        }
        BackendKind::Sim => {
            let mut policy = load_policy(&opts.checkpoint, opts.seed)?;
            // The simulated camera exactly.
            CameraSpec::check(
                policy.camera(),
                &CameraSpec::simulated(cfg.sim.camera_mode),
                "[sim] camera_mode",
                0.0,
            )?;
            let backend = sim_backend(cfg)?;
            if opts.dry_run {
                drive(DryRun::new(backend, out), policy.as_mut(), opts, stop)
            } else {
                drive(backend, policy.as_mut(), opts, stop)
            }
        }
    }
}

/// The simulated GR1 with its noisy head camera, as evaluation builds it.
pub fn sim_backend(cfg: &DeployConfig) -> Result<SimBackend, DeployError> {
    let scene = match &cfg.sim.scene {
        Some(p) => Scene::load(p).map_err(|e| setup("scene", e))?,
        None => Scene::lab(),
    };
    let model = scene.robot_model().map_err(|e| setup("robot model", e))?;
    let sim_cfg = SimConfig {
        control_period: cfg.control_period,
        ..SimConfig::default()
    };
    let sim = Simulator::new(&scene, &scene.sample(cfg.sim.seed), model, sim_cfg)
        .map_err(|e| setup("simulator", e))?;
    let mut camera = SimCamera::egocentric(
        &sim,
        cfg.sim.camera_mode,
        NoiseConfig::default(),
        cfg.sim.seed,
    )
    .map_err(|e| setup("camera", e))?;
    camera.name = cfg.camera.clone();
    Ok(SimBackend::new(sim).with_camera(camera))
}

/// The deployment loop on any backend with a camera and motor power: the start-up ramp through
/// the control loop, then the policy through the rollout engine (the same sensing, safety layer
/// and recorder as evaluation).
pub fn drive<B: RobotBackend + DepthCamera + MotorPower + GroundTruth + Diagnostics>(
    backend: B,
    policy: &mut dyn Policy,
    opts: &DeployOptions,
    stop: Arc<AtomicBool>,
) -> Result<DeployReport, DeployError> {
    let cfg = &opts.config;
    let mut report = DeployReport {
        backend: backend.name().into(),
        dry_run: opts.dry_run,
        ..Default::default()
    };
    let mut watchdog = cfg.watchdog.clone();
    if opts.dry_run {
        // Nothing reaches the motors in a dry run, so the robot never follows the targets: the
        // tracking check would trip on every moving command.
        watchdog.tracking_tolerance = 0.0;
    }
    let mut wd = Watchdog::new(backend, watchdog)?;
    wd.set_stop_flag(stop);
    let mut safe = SafetyLayer::new(wd, &cfg.safety())?;
    let model = robot_model(opts)?;
    let state_layout = JointLayout::state32(&model).map_err(|e| setup("layout", e))?;
    let action_layout = JointLayout::action25(&model).map_err(|e| setup("layout", e))?;
    if !safe.camera_names().contains(&cfg.camera) {
        return Err(setup(
            "camera",
            format!(
                "`camera` = \"{}\": the backend has {:?}",
                cfg.camera,
                safe.camera_names()
            ),
        ));
    }
    let recorder = match &opts.record {
        Some(path) => Some(open_recording(path, opts, &state_layout, &action_layout)?),
        None => None,
    };

    safe.enable()?;
    let control = ControlLoop::new(cfg.control_period);
    // Start-up: the measured pose to the initial pose, slowly, through the same loop and limits.
    let startup_ticks = (cfg.startup_seconds / cfg.control_period).ceil() as u64;
    let mut ramp = StartupRamp {
        from: Vec::new(),
        waypoints: startup_path(&state_layout, &initial_pose(&model, &state_layout)),
        ticks: startup_ticks,
    };
    if let Err(e) = control.run(&mut safe, &mut ramp, startup_ticks, |_| {}) {
        report.stopped = Some(stop_on_fault(&mut safe, &RolloutError::Hal(e)));
        return Ok(finish_report(report, &safe, None));
    }
    report.startup_ticks = startup_ticks;

    // The policy phase; its recording starts here, with the events that come after the ramp.
    let mut seen = (safe.events().len(), safe.inner().events().len());
    // Device health (the hands' ERROR and STATUS registers) is recorded when it changes.
    let mut last_health: Option<serde_json::Value> = None;
    let events: EventHook<Watchdog<B>> = Box::new(move |s: &SafetyLayer<Watchdog<B>>| {
        let mut out: Vec<serde_json::Value> = s.events()[seen.0.min(s.events().len())..]
            .iter()
            .map(encode_event)
            .collect();
        out.extend(s.inner().events_since(seen.1).iter().map(encode_event));
        seen = (s.events().len(), s.inner().events().len());
        let health = s.health();
        if health.is_some() && health != last_health {
            out.push(serde_json::json!({ "event": "device_health", "health": health }));
            last_health = health;
        }
        out
    });
    let mut rollout = Rollout::new(safe, cfg.control_period, &action_layout)
        .with_agent_camera(
            &cfg.camera,
            View::Ego,
            Rng::derive(opts.seed, "deploy-cloud"),
        )
        .with_event_hook(events);
    if let Some(r) = recorder {
        rollout = rollout.with_recorder(r);
    }
    if let Some(live) = &opts.live {
        rollout = rollout.with_live(live.clone(), "ego");
    }
    let mut controller =
        PolicyController::new(policy, state_layout, action_layout, Uncommanded::HoldStart);
    let mut ticks = 0u64;
    let outcome = rollout.run(&mut controller, Until::Ticks(opts.steps), |t, _| ticks = t);
    report.policy_calls = controller.calls();
    match outcome {
        Ok(_) => {
            report.policy_ticks = ticks;
            // A normal end keeps the motors on, holding the last target.
            rollout.backend_mut().hold()?;
        }
        Err(e) => {
            // The failed tick counts: it was started.
            report.policy_ticks = (ticks + 1).min(opts.steps);
            report.stopped = Some(stop_on_fault(rollout.backend_mut(), &e));
        }
    }
    let record = rollout
        .finish_recording()
        .map_err(|e| DeployError::Record {
            file: opts
                .record
                .as_ref()
                .map(|p| p.display().to_string())
                .unwrap_or_default(),
            source: e.into(),
        })?;
    Ok(finish_report(report, rollout.backend(), record))
}

/// The robot the deployment drives: the sim scene's robot, or the GR1.
fn robot_model(opts: &DeployOptions) -> Result<RobotModel, DeployError> {
    match (opts.backend, &opts.config.sim.scene) {
        (BackendKind::Sim, Some(p)) => Scene::load(p)
            .map_err(|e| setup("scene", e))?
            .robot_model()
            .map_err(|e| setup("robot model", e)),
        _ => RobotModel::default_gr1().map_err(|e| setup("robot model", e)),
    }
}

fn encode_event<T: Serialize>(e: &T) -> serde_json::Value {
    serde_json::to_value(e).unwrap_or_else(
        |err| serde_json::json!({ "event": "unencodable", "error": err.to_string() }),
    )
}

/// Every fault ends the same way: hold with the motors on, then the configured escalation
/// (idempotent: a watchdog trip already did). Returns why the run stopped.
fn stop_on_fault<B: RobotBackend + MotorPower>(
    safe: &mut SafetyLayer<Watchdog<B>>,
    e: &RolloutError,
) -> String {
    let reason = match e {
        RolloutError::Hal(HalError::SafetyStop { reason }) => TripReason::Error {
            message: reason.clone(),
        },
        RolloutError::Hal(HalError::Disconnected { message, .. }) => TripReason::ConnectionLost {
            message: message.clone(),
        },
        other => TripReason::Error {
            message: other.to_string(),
        },
    };
    let stop_result = safe.inner_mut().stop(reason);
    let why = safe
        .inner()
        .tripped()
        .map(|r| r.to_string())
        .unwrap_or_else(|| e.to_string());
    tracing::warn!(reason = %why, "deployment stopped");
    match stop_result {
        Ok(()) => why,
        Err(s) => format!("{why}; the stop itself failed: {s}"),
    }
}

/// The report's counts from the backend stack once the run is over.
fn finish_report<B: RobotBackend + MotorPower + Diagnostics>(
    mut report: DeployReport,
    safe: &SafetyLayer<Watchdog<B>>,
    record: Option<PathBuf>,
) -> DeployReport {
    report.links = safe.link_stats();
    report.safety_events = safe.events().len();
    report.watchdog_events = safe.inner().events().to_vec();
    report.record = record;
    report
}

fn open_recording(
    path: &Path,
    opts: &DeployOptions,
    state: &JointLayout,
    action: &JointLayout,
) -> Result<EpisodeRecorder, DeployError> {
    let meta = EpisodeMeta {
        task: "deploy".into(),
        scene: match opts.backend {
            BackendKind::Sim => "sim".into(),
            BackendKind::Gr1 => "gr1".into(),
        },
        scene_file: String::new(),
        seed: opts.seed,
        view: "ego".into(),
        control_period: opts.config.control_period,
        config: serde_json::to_value(&opts.config).unwrap_or_default(),
        crate_version: env!("CARGO_PKG_VERSION").into(),
        state_names: state.names().iter().map(|s| s.to_string()).collect(),
        action_names: action.names().iter().map(|s| s.to_string()).collect(),
    };
    EpisodeRecorder::create(path, &meta).map_err(|e| DeployError::Record {
        file: path.display().to_string(),
        source: e.into(),
    })
}

/// A flag set by the first Ctrl-C (the run then holds and ends as the watchdog's escalation
/// says); a second Ctrl-C exits at once.
pub fn ctrl_c_flag() -> Result<Arc<AtomicBool>, DeployError> {
    let flag = Arc::new(AtomicBool::new(false));
    #[cfg(unix)]
    {
        let f = flag.clone();
        // SAFETY: the handler only touches an atomic and calls `_exit`, both async-signal-safe.
        unsafe {
            signal_hook_registry::register(libc::SIGINT, move || {
                if f.swap(true, std::sync::atomic::Ordering::SeqCst) {
                    libc::_exit(130);
                }
            })
        }
        .map_err(|e| setup("Ctrl-C handler", e))?;
    }
    Ok(flag)
}
