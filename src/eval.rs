//! Closed-loop evaluation: a policy drives the simulated GR1 through the HAL control loop, the
//! safety layer and the noisy egocentric camera (the same path deployment uses), while the task
//! monitors count what happens. Pick&Place follows the paper's protocol: episodes of
//! [`EvalConfig::steps`] action steps, the cup respawned after every round, and the result
//! reported as successful grasps over grasp attempts ("21/38"); Pour and Wipe report their mean
//! score over rounds.
//!
//! Inference time is measured and reported but never advances simulated time, so an evaluation
//! is deterministic for a seed.

use crate::run_dir::EvalDir;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde::{Deserialize, Serialize};

use crate::control::{
    Agent, Blind, OperatorController, PolicyController, ReplayController, Uncommanded,
};
use crate::hardware::{
    tally_by_channel, ChannelSafety, GroundTruth, SafetyConfig, SafetyLayer, SimBackend,
};
use crate::live::LiveView;
use crate::policy::Policy;
use crate::record::EpisodeMeta;
use crate::robot::JointLayout;
use crate::rollout::{EpisodeRecorder, Rollout, Until};
use crate::scene::Scene;
use crate::sensor::camera::CameraMismatch;
use crate::sensor::snapshot::workspace_box;
use crate::sensor::{CameraSpec, L515Mode, NoiseConfig, SimCamera, View};
use crate::sim::task::{self, OutcomeCounts, TaskKind, TaskStats};
use crate::sim::{SimConfig, Simulator};
use crate::teleop::operator::OperatorConfig;
use crate::teleop::retarget::RetargetConfig;
use crate::util::rng::Rng;
use crate::util::stats::{wilson95, RoundScores};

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
    /// Attempts with a known outcome: the last attempt of a round the episode's end interrupts
    /// is left out (`unresolved_attempts`; see `TaskStats::unresolved_attempts`).
    pub attempts: u32,
    #[serde(default)]
    pub unresolved_attempts: u32,
    pub score_sum: f64,
    #[serde(default)]
    pub score_sq_sum: f64,
    pub sim_seconds: f64,
    pub policy_calls: u64,
    pub policy_ms_mean: f64,
    pub policy_ms_max: f64,
    pub safety_events: usize,
    /// Rounds in which the object was lifted off the table in a hand, the round the episode's end
    /// interrupts included.
    #[serde(default)]
    pub lifts: u32,
    /// Finished rounds by outcome (placed, dropped, knocked over, off the table, timed out).
    #[serde(default)]
    pub outcomes: OutcomeCounts,
    /// The safety layer's events by channel and kind, with how far they moved the commands.
    #[serde(default)]
    pub safety_by_channel: BTreeMap<String, ChannelSafety>,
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
    /// Attempts interrupted by an episode's end, left out of `attempts` (at most one per episode).
    #[serde(default)]
    pub unresolved_attempts: u32,
    /// Rounds in which the object was lifted, over all episodes.
    #[serde(default)]
    pub lifts: u32,
    /// Finished rounds by outcome, over all episodes.
    #[serde(default)]
    pub outcomes: OutcomeCounts,
    /// Pick&Place: successful grasps over grasp attempts as the paper writes it ("21/38").
    pub grasps: String,
    /// Successes over attempts (Pick&Place) or the mean round score (Pour, Wipe).
    pub success_rate: f64,
    /// 95% interval of `success_rate`: Wilson's for Pick&Place's successes over attempts, Student's
    /// t over rounds for a mean score. None without attempts (or with fewer than two rounds).
    pub interval95: Option<(f64, f64)>,
    pub mean_score: f64,
    /// Rounds per episode, the mean (a protocol check: an episode should hold several).
    pub rounds_per_episode: f64,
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
    #[error("cannot write {}: {source}", file.display())]
    Io {
        file: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error(transparent)]
    Record(#[from] crate::record::RecordError),
    #[error(transparent)]
    Rollout(#[from] crate::rollout::RolloutError),
    #[error(transparent)]
    Teleop(#[from] crate::teleop::TeleopError),
    #[error("cannot encode the evaluation summary: {0}")]
    Encode(#[source] serde_json::Error),
    #[error("{0}: set the evaluation's camera_mode to the demonstrations'")]
    Camera(#[source] CameraMismatch),
}

/// What drives the robot in an evaluation: a learned policy, or the scripted operator as the
/// positive control (the same scene sampling, safety layer, monitors and episode length).
// One value per evaluation: the variants' size difference costs nothing.
#[allow(clippy::large_enum_variant)]
pub enum EvalController<'a> {
    Policy(&'a mut dyn Policy),
    /// The negative control: the policy with its camera frozen at the first frame of a decoy
    /// episode (the same scene, its objects placed independently of this episode's; see
    /// [`Blind`]).
    Blind(&'a mut dyn Policy),
    Operator {
        operator: OperatorConfig,
        retarget: RetargetConfig,
        /// The operator with its sight frozen at a decoy episode's first frame (the object's pose
        /// and the goal; touch and its own hand stay live): what a grasp that ignores where the
        /// object is gets, the negative control that needs no training.
        blind: bool,
    },
    /// Open-loop replay of recorded actions (25-d, the action layout), the same every episode.
    Replay(Vec<Vec<f32>>),
}

impl EvalController<'_> {
    /// The scripted operator with the demonstrations' settings.
    pub fn operator() -> Self {
        EvalController::Operator {
            operator: OperatorConfig::default(),
            retarget: crate::demos::demo_retarget(),
            blind: false,
        }
    }

    /// The scripted operator with its sight frozen at a decoy episode's first frame.
    pub fn blind_operator() -> Self {
        EvalController::Operator {
            operator: OperatorConfig::default(),
            retarget: crate::demos::demo_retarget(),
            blind: true,
        }
    }
}

/// One episode's agent, kept typed so its latency counters can be read afterwards.
#[allow(clippy::large_enum_variant)]
enum EpisodeAgent<'p> {
    Policy(PolicyController<'p>),
    Blind(Blind<PolicyController<'p>>),
    Operator(OperatorController),
    Replay(ReplayController),
}

impl EpisodeAgent<'_> {
    fn agent(&mut self) -> &mut dyn Agent {
        match self {
            EpisodeAgent::Policy(p) => p,
            EpisodeAgent::Blind(b) => b,
            EpisodeAgent::Operator(o) => o,
            EpisodeAgent::Replay(r) => r,
        }
    }

    /// Whether its sight is frozen (a blind control).
    fn is_blind(&self) -> bool {
        match self {
            EpisodeAgent::Blind(_) => true,
            EpisodeAgent::Operator(o) => o.is_blind(),
            EpisodeAgent::Policy(_) | EpisodeAgent::Replay(_) => false,
        }
    }

    /// Policy calls, their mean and longest wall time (ms).
    fn latency(&self) -> (u64, f64, f64) {
        match self {
            EpisodeAgent::Policy(p) => (p.calls(), p.ms_mean(), p.ms_max()),
            EpisodeAgent::Blind(b) => (b.inner().calls(), b.inner().ms_mean(), b.inner().ms_max()),
            EpisodeAgent::Operator(_) | EpisodeAgent::Replay(_) => (0, 0.0, 0.0),
        }
    }
}

/// The seed of the decoy episode whose first frame a blind control of episode `ep_seed` sees.
pub fn decoy_seed(ep_seed: u64) -> u64 {
    Rng::derive(ep_seed, "blind-decoy").next_u64()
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
    progress: impl FnMut(usize, u64, &TaskStats),
) -> Result<EvalSummary, EvalError> {
    evaluate_controller(
        EvalController::Policy(policy),
        scene,
        task_kind,
        view,
        seed,
        config,
        out,
        None,
        progress,
    )
}

/// As [`evaluate`], for any [`EvalController`], and with every tick also sent to the live view
/// (`live`) while a client listens.
#[allow(clippy::too_many_arguments)]
pub fn evaluate_controller(
    mut controller: EvalController<'_>,
    scene: &Scene,
    task_kind: TaskKind,
    view: View,
    seed: u64,
    config: &EvalConfig,
    out: &Path,
    live: Option<&Arc<LiveView>>,
    mut progress: impl FnMut(usize, u64, &TaskStats),
) -> Result<EvalSummary, EvalError> {
    let io = |p: &Path, source: std::io::Error| EvalError::Io {
        file: p.to_path_buf(),
        source,
    };
    if let EvalController::Policy(p) | EvalController::Blind(p) = &controller {
        // A policy is evaluated only through the camera it was trained through.
        CameraSpec::check(
            p.camera(),
            &CameraSpec::simulated(config.camera_mode),
            "the evaluation's camera_mode",
            0.0,
        )
        .map_err(EvalError::Camera)?;
    }
    std::fs::create_dir_all(out).map_err(|e| io(out, e))?;
    let records = EvalDir(out).episodes();
    let mut lines = String::new();
    let mut summary = EvalSummary {
        task: task_kind.name().into(),
        scene: scene.name.clone(),
        view: crate::demos::view_name(view).into(),
        ..Default::default()
    };
    let model = scene.robot_model()?;
    let state_layout = JointLayout::state32(&model)?;
    let action_layout = JointLayout::action25(&model)?;
    let sim_config = task::sim_config_for(task_kind, &config.sim);
    let episode_rollout = |ep_seed: u64| -> Result<Rollout<SimBackend>, EvalError> {
        let sim = Simulator::new(
            scene,
            &scene.sample(ep_seed),
            model.clone(),
            sim_config.clone(),
        )?;
        let camera = match view {
            View::Ego => {
                SimCamera::egocentric(&sim, config.camera_mode, config.noise.clone(), ep_seed)?
            }
            View::Third => {
                SimCamera::third_person(scene, config.camera_mode, config.noise.clone(), ep_seed)?
            }
        };
        let camera_name = camera.name.clone();
        let task = task::build(task_kind, scene, ep_seed)?;
        let backend = SafetyLayer::new(
            SimBackend::new(sim).with_camera(camera),
            &SafetyConfig {
                period: config.sim.control_period,
                ..SafetyConfig::default()
            },
        )?;
        Ok(
            Rollout::new(backend, config.sim.control_period, &action_layout)
                .with_agent_camera(&camera_name, view, Rng::derive(ep_seed, "eval-cloud"))
                .with_workspace(workspace_box(scene))
                .with_monitor(task),
        )
    };
    for episode in 0..config.episodes {
        let ep_seed = Rng::derive(seed, &format!("eval-{episode}")).next_u64();
        let mut rollout = episode_rollout(ep_seed)?;
        let mut agent = match &mut controller {
            EvalController::Policy(policy) => EpisodeAgent::Policy(PolicyController::new(
                &mut **policy,
                state_layout.clone(),
                action_layout.clone(),
                Uncommanded::Zero,
            )),
            EvalController::Blind(policy) => {
                EpisodeAgent::Blind(Blind::new(PolicyController::new(
                    &mut **policy,
                    state_layout.clone(),
                    action_layout.clone(),
                    Uncommanded::Zero,
                )))
            }
            EvalController::Replay(actions) => EpisodeAgent::Replay(ReplayController::new(
                actions.clone(),
                state_layout.clone(),
                action_layout.clone(),
            )),
            EvalController::Operator {
                operator,
                retarget,
                blind,
            } => {
                let agent = OperatorController::new(
                    rollout.backend().inner().sim(),
                    &model,
                    task_kind,
                    ep_seed,
                    operator.clone(),
                    retarget.clone(),
                )?;
                EpisodeAgent::Operator(if *blind { agent.blind() } else { agent })
            }
        };
        if agent.is_blind() {
            // The frozen view: the first frame of a decoy episode (see `Blind`).
            episode_rollout(decoy_seed(ep_seed))?.show(agent.agent())?;
        }
        if config.record {
            rollout = rollout.with_recorder(EpisodeRecorder::create(
                &EvalDir(out).recording(episode),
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
                    action_names: action_layout
                        .names()
                        .iter()
                        .map(|s| s.to_string())
                        .collect(),
                },
            )?);
        }
        if let Some(live) = live {
            rollout = rollout.with_live(live.clone(), &summary.view);
        }
        let run = rollout.run(agent.agent(), Until::Ticks(config.steps), |t, stats| {
            progress(episode, t - 1, stats)
        })?;
        rollout.finish_recording()?;
        let st = run.stats;
        let (calls, ms_mean, ms_max) = agent.latency();
        let r = EpisodeResult {
            episode,
            seed: ep_seed,
            rounds: st.rounds,
            successes: st.successes,
            attempts: st.resolved_attempts(),
            unresolved_attempts: st.unresolved_attempts(),
            score_sum: st.score_sum,
            score_sq_sum: st.score_sq_sum,
            sim_seconds: rollout
                .backend()
                .ground_truth()
                .map_or(run.seconds, |s| s.time()),
            policy_calls: calls,
            policy_ms_mean: ms_mean,
            policy_ms_max: ms_max,
            safety_events: rollout.backend().events().len(),
            lifts: st.lifts,
            outcomes: st.outcomes.clone(),
            safety_by_channel: tally_by_channel(rollout.backend().events()),
        };
        lines.push_str(&serde_json::to_string(&r).map_err(EvalError::Encode)?);
        lines.push('\n');
        crate::util::write_atomic(&records, lines.as_bytes()).map_err(|e| io(&records, e))?;
        summary.episodes.push(r);
    }
    let e = &summary.episodes;
    summary.rounds = e.iter().map(|r| r.rounds).sum();
    summary.successes = e.iter().map(|r| r.successes).sum();
    summary.attempts = e.iter().map(|r| r.attempts).sum();
    summary.unresolved_attempts = e.iter().map(|r| r.unresolved_attempts).sum();
    summary.lifts = e.iter().map(|r| r.lifts).sum();
    summary.outcomes = OutcomeCounts::default();
    for r in e {
        summary.outcomes.merge(&r.outcomes);
    }
    summary.grasps = format!("{}/{}", summary.successes, summary.attempts);
    let scores = RoundScores {
        rounds: summary.rounds,
        sum: e.iter().map(|r| r.score_sum).sum(),
        sum_sq: e.iter().map(|r| r.score_sq_sum).sum(),
    };
    summary.mean_score = scores.mean();
    summary.rounds_per_episode = summary.rounds as f64 / e.len().max(1) as f64;
    (summary.success_rate, summary.interval95) = match task_kind {
        TaskKind::PickPlace if summary.attempts > 0 => (
            summary.successes as f64 / summary.attempts as f64,
            wilson95(summary.successes, summary.attempts),
        ),
        TaskKind::PickPlace => (0.0, None),
        _ => (summary.mean_score, scores.ci95()),
    };
    let calls: u64 = e.iter().map(|r| r.policy_calls).sum();
    summary.policy_ms_mean = e
        .iter()
        .map(|r| r.policy_ms_mean * r.policy_calls as f64)
        .sum::<f64>()
        / calls.max(1) as f64;
    let path: PathBuf = EvalDir(out).summary();
    let bytes = serde_json::to_vec_pretty(&summary).map_err(EvalError::Encode)?;
    crate::util::write_atomic(&path, &bytes).map_err(|e| io(&path, e))?;
    Ok(summary)
}
