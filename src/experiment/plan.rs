//! Expanding an experiment into stages and cells.
//!
//! Three kinds of work, each identified by a content key (a hash of everything that determines its
//! result, plus the crate version):
//! - a demonstration stage per distinct (task, training scene, view, demonstrations, budget);
//! - a training stage per (demonstrations, resolved policy config, training config, replicate);
//! - a cell per (method, setting, replicate): the evaluation of one trained policy in one setting.
//!
//! Cells sharing a stage share its result: the baseline and ablation tables train iDP3 on 1st-1
//! once. Seeds are derived from the keys, so adding a method or reordering the grid never changes
//! another cell's seeds, and the same work gets the same seed in every experiment.

use serde::{Deserialize, Serialize};

use super::{Experiment, ExperimentError, MethodSpec, Profile, SettingSpec};
use crate::demos::DemoConfig;
use std::path::PathBuf;

use crate::policy::dp::PretrainedEncoder;
use crate::policy::TrainConfig;
use crate::policy::{CloudFrame, Method, PolicyConfig};
use crate::scene::Scene;
use crate::sensor::View;
use crate::sim::task::TaskKind;

/// Demonstrations of one setting.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DemoStage {
    pub key: String,
    pub task: TaskKind,
    pub view: View,
    /// Demonstrations trained on: the first `demos` recorded.
    pub demos: usize,
    /// Held-out demonstrations recorded after them (the offline action error's data).
    #[serde(default)]
    pub heldout: usize,
    /// The scene as the experiment named it, and its resolved content (what the key covers).
    pub scene_ref: String,
    pub scene: Scene,
    pub seed: u64,
    pub config: DemoConfig,
}

/// One policy trained on one demonstration stage.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainStage {
    pub key: String,
    pub demo_key: String,
    pub policy: PolicyConfig,
    /// The training configuration, its seed derived from the key. With `epochs`, the step count
    /// depends on the training frames, known only once the demonstrations exist: `steps` is 0
    /// in the plan and the stage trains on [`TrainStage::resolved`].
    pub train: TrainConfig,
    #[serde(default)]
    pub epochs: Option<EpochLength>,
    /// Predicted chunks per evaluated checkpoint for the offline action error.
    #[serde(default = "default_heldout_samples")]
    pub heldout_samples: usize,
    pub replicate: u32,
}

fn default_heldout_samples() -> usize {
    64
}

/// A training length given in epochs over the training frames, and the profile's schedule
/// overrides that depend on the resolved step count.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpochLength {
    pub epochs: f64,
    pub warmup_steps: Option<usize>,
    pub checkpoint_every: Option<usize>,
}

impl TrainStage {
    /// The training configuration for `frames` training frames: steps = ceil(epochs x frames /
    /// batch) for an epoch-based length, the planned configuration otherwise.
    pub fn resolved(&self, frames: usize) -> TrainConfig {
        let mut tc = self.train.clone();
        if let Some(e) = &self.epochs {
            let steps = ((e.epochs * frames as f64) / tc.batch_size.max(1) as f64).ceil() as usize;
            set_lengths(&mut tc, steps.max(1), e.warmup_steps, e.checkpoint_every);
        }
        tc
    }

    /// Epochs that `steps` steps of this stage's batch make over `frames` frames.
    pub fn epochs_of(&self, steps: usize, frames: usize) -> f64 {
        (steps * self.train.batch_size) as f64 / frames.max(1) as f64
    }
}

/// Fills the step-dependent fields: warm-up min(500, steps / 10), checkpoints every tenth of the
/// run, a metrics line every min(10, steps / 50) steps, unless the profile says otherwise.
fn set_lengths(
    tc: &mut TrainConfig,
    steps: usize,
    warmup: Option<usize>,
    checkpoint_every: Option<usize>,
) {
    tc.steps = steps;
    tc.warmup_steps = warmup.unwrap_or((steps / 10).min(500));
    tc.checkpoint_every = checkpoint_every.unwrap_or((steps / 10).max(1));
    tc.log_every = (steps / 50).clamp(1, 10);
}

/// Where and how long a cell evaluates.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvalStage {
    pub scene_ref: String,
    pub scene: Scene,
    pub view: View,
    pub episodes: usize,
    pub steps: u64,
    pub seed: u64,
}

/// What drives the robot in a cell's evaluation.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CellController {
    /// The row's trained policy.
    #[default]
    Policy,
    /// The scripted operator (no training).
    Operator,
    /// The trained policy of `train_key`, camera frozen at a decoy episode's first frame.
    Blind,
    /// The actions of the setting's first demonstration, open loop (no training).
    Replay,
}

/// One evaluation: a row (method), a column (setting) and a replicate.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Cell {
    pub index: usize,
    /// The cell's content key (the evaluation's identity, covering its training and demos).
    pub id: String,
    pub method: String,
    pub setting: String,
    pub group: String,
    pub task: TaskKind,
    pub replicate: u32,
    pub demo_key: String,
    /// Absent when the cell is skipped.
    pub train_key: Option<String>,
    pub eval: Option<EvalStage>,
    /// Why the cell does not run (e.g. no pretrained weights were given).
    pub skip: Option<String>,
    #[serde(default)]
    pub controller: CellController,
    /// The training step whose policy is evaluated (a checkpoint of a learning curve); `None`:
    /// the final policy.
    #[serde(default)]
    pub train_step: Option<usize>,
}

/// A resolved experiment: everything `run-cell` needs, so workers never re-expand the file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Plan {
    pub experiment: Experiment,
    /// The file it came from, for the report.
    pub source: String,
    pub profile: Profile,
    pub version: String,
    pub demos: Vec<DemoStage>,
    pub trains: Vec<TrainStage>,
    pub cells: Vec<Cell>,
    /// The tables' rows in report order: the control rows, then the methods.
    #[serde(default)]
    pub rows: Vec<String>,
}

impl Plan {
    pub fn demo(&self, key: &str) -> Option<&DemoStage> {
        self.demos.iter().find(|d| d.key == key)
    }

    pub fn train(&self, key: &str) -> Option<&TrainStage> {
        self.trains.iter().find(|t| t.key == key)
    }
}

/// FNV-1a over `bytes` from two offsets: a 128-bit key as 32 hex digits.
fn fnv128(bytes: &[u8]) -> String {
    let mut out = String::with_capacity(32);
    for basis in [0xcbf2_9ce4_8422_2325u64, 0x6c62_272e_07bb_0142] {
        let mut h = basis;
        for &b in bytes {
            h ^= b as u64;
            h = h.wrapping_mul(0x0100_0000_01b3);
        }
        out.push_str(&format!("{h:016x}"));
    }
    out
}

/// The content key of a stage: its kind, the crate version and its inputs as canonical JSON.
pub fn content_key(kind: &str, inputs: &impl Serialize) -> String {
    let json = serde_json::to_string(inputs).unwrap_or_default();
    fnv128(format!("{kind}\n{}\n{json}", env!("CARGO_PKG_VERSION")).as_bytes())
}

/// A seed from a content key.
pub fn seed_of(key: &str) -> u64 {
    u64::from_str_radix(&key[..16.min(key.len())], 16).unwrap_or(0) ^ 0x1d93_5eed
}

/// The policy a method trains under a profile, with the method's overrides, or why its cells
/// cannot run (e.g. no pretrained weights were given).
pub fn resolve_policy(m: &MethodSpec, profile: Profile) -> Result<PolicyConfig, String> {
    let mut cfg = PolicyConfig::profile(m.policy, profile);
    let horizon = |h: usize, n_obs: usize| (h, h + 1 - n_obs);
    match &mut cfg {
        PolicyConfig::Idp3(c) | PolicyConfig::Dp3(c) => {
            if let Some(e) = m.encoder {
                c.encoder = e;
            }
            if let Some(n) = m.points {
                c.num_points = n;
            }
            if let Some(h) = m.horizon {
                (c.horizon, c.n_action_steps) = horizon(h, c.n_obs_steps);
            }
        }
        PolicyConfig::Dp(c) => {
            if let Some(h) = m.horizon {
                (c.horizon, c.n_action_steps) = horizon(h, c.n_obs_steps);
            }
            if let Some(p) = &m.pretrained {
                let path = match (&p.path, &p.env) {
                    (Some(path), _) => path.clone(),
                    (None, Some(var)) => {
                        std::env::var_os(var).map(PathBuf::from).ok_or_else(|| {
                            format!(
                                "no pretrained weights: set {var} to a ResNet18 safetensors file"
                            )
                        })?
                    }
                    (None, None) => return Err("no pretrained weights given".into()),
                };
                c.pretrained = Some(PretrainedEncoder {
                    path,
                    mode: p.mode,
                    prefix: p.prefix.clone(),
                });
            }
        }
    }
    cfg.validate()
        .map_err(|e| format!("method '{}': {e}", m.name))?;
    Ok(cfg)
}

/// A method's training under a profile: the profile's batch and length, or the method's
/// reference batch and epochs where the profile names none.
fn train_config(p: &super::ProfileSpec, method: Method) -> (TrainConfig, Option<EpochLength>) {
    let reference = crate::policy::factory::reference_train_config(method);
    let mut tc = TrainConfig {
        batch_size: p.batch_size.unwrap_or(reference.batch_size),
        seed: 0,
        keep_steps: p.checkpoint_steps.clone(),
        ..TrainConfig::default()
    };
    // An epoch-based length has no step count until the stage runs (see `TrainStage::train`).
    set_lengths(
        &mut tc,
        p.train_steps.unwrap_or(0),
        p.warmup_steps,
        p.checkpoint_every,
    );
    let epochs = match (p.train_steps, p.train_epochs) {
        (None, None) => Some(crate::policy::factory::reference_epochs(method)),
        (_, e) => e,
    };
    let epochs = epochs.map(|epochs| EpochLength {
        epochs,
        warmup_steps: p.warmup_steps,
        checkpoint_every: p.checkpoint_every,
    });
    (tc, epochs)
}

/// A row's name: the method's, with the evaluated training step when the profile evaluates
/// several checkpoints of one run.
pub fn row_label(method: &str, step: Option<usize>) -> String {
    match step {
        Some(s) => format!("{method} @ {s} steps"),
        None => method.to_string(),
    }
}

/// The scene a setting is evaluated in (its `eval_scene`, else its training scene), with the
/// reference as written; one place for the method cells and the control cells.
fn resolve_eval_scene(
    s: &SettingSpec,
    base: &std::path::Path,
    source: &str,
) -> Result<(String, Scene), ExperimentError> {
    let eval_ref = s.eval_scene.clone().unwrap_or_else(|| s.scene.clone());
    let scene = Scene::resolve(&eval_ref, base).map_err(|e| ExperimentError::Invalid {
        file: source.to_string(),
        field: format!("setting '{}'.eval_scene", s.name),
        value: format!("'{eval_ref}'"),
        reason: e.to_string(),
    })?;
    Ok((eval_ref, scene))
}

fn demo_stage(
    s: &SettingSpec,
    p: &super::ProfileSpec,
    world_cloud_in_ego: bool,
    base: &std::path::Path,
    file: &str,
) -> Result<DemoStage, ExperimentError> {
    let scene = Scene::resolve(&s.scene, base).map_err(|e| ExperimentError::Invalid {
        file: file.to_string(),
        field: format!("setting '{}'.scene", s.name),
        value: format!("'{}'", s.scene),
        reason: e.to_string(),
    })?;
    let config = DemoConfig {
        rounds: p.demo_rounds,
        max_seconds: s.demo_max_seconds.unwrap_or(p.demo_max_seconds),
        world_cloud_in_ego: world_cloud_in_ego && s.view == View::Ego,
        ..DemoConfig::default()
    };
    let key = content_key(
        "demos",
        &(&s.task, &s.view, s.demos, p.heldout_demos, &scene, &config),
    );
    Ok(DemoStage {
        seed: seed_of(&key),
        key,
        task: s.task,
        view: s.view,
        demos: s.demos,
        heldout: p.heldout_demos,
        scene_ref: s.scene.clone(),
        scene,
        config,
    })
}

/// Expands `experiment` under `profile`. `base` resolves relative scene paths; `source` names the
/// file in the report. The result depends only on the file's content and the profile.
pub fn plan(
    experiment: &Experiment,
    profile: Profile,
    base: &std::path::Path,
    source: &str,
) -> Result<Plan, ExperimentError> {
    let p = experiment.profile(profile);
    let mut plan = Plan {
        experiment: experiment.clone(),
        source: source.to_string(),
        profile,
        version: env!("CARGO_PKG_VERSION").to_string(),
        demos: Vec::new(),
        trains: Vec::new(),
        cells: Vec::new(),
        rows: Vec::new(),
    };
    let policies: Vec<Result<PolicyConfig, String>> = experiment
        .methods
        .iter()
        .map(|m| resolve_policy(m, profile))
        .collect();
    // Every method of a setting trains on the same demonstrations: recorded with DP3's
    // world-frame cloud when any method needs it.
    let world = policies
        .iter()
        .flatten()
        .any(|c| c.inputs().cloud == Some(CloudFrame::World));
    // A learning curve evaluates each listed step of one training run; a table the final policy.
    let steps: Vec<Option<usize>> = if p.checkpoint_steps.is_empty() {
        vec![None]
    } else {
        p.checkpoint_steps.iter().copied().map(Some).collect()
    };
    for (m, policy) in experiment.methods.iter().zip(&policies) {
        for &step in &steps {
            plan.rows.push(row_label(&m.name, step));
        }
        for s in &experiment.settings {
            let demo = demo_stage(s, p, world, base, source)?;
            let demo_key = demo.key.clone();
            if plan.demo(&demo_key).is_none() {
                plan.demos.push(demo);
            }
            let (eval_ref, eval_scene) = resolve_eval_scene(s, base, source)?;
            // Replicate by replicate, so a learning curve's first seed is complete first.
            for replicate in 0..p.replicates {
                for &step in &steps {
                    let mut cell = Cell {
                        index: plan.cells.len(),
                        id: String::new(),
                        method: row_label(&m.name, step),
                        setting: s.name.clone(),
                        group: s.group.clone(),
                        task: s.task,
                        replicate,
                        demo_key: demo_key.clone(),
                        train_key: None,
                        eval: None,
                        skip: None,
                        controller: CellController::Policy,
                        train_step: step,
                    };
                    match policy {
                        Err(why) => {
                            cell.id =
                                content_key("skipped", &(&m.name, &s.name, replicate, why, step));
                            cell.skip = Some(why.clone());
                        }
                        Ok(policy) => {
                            let (mut train, epochs) = train_config(p, policy.method());
                            let train_key = content_key(
                                "train",
                                &(&demo_key, policy, &train, &epochs, replicate),
                            );
                            train.seed = seed_of(&train_key);
                            if plan.train(&train_key).is_none() {
                                plan.trains.push(TrainStage {
                                    key: train_key.clone(),
                                    demo_key: demo_key.clone(),
                                    policy: policy.clone(),
                                    train,
                                    epochs,
                                    heldout_samples: p.heldout_samples,
                                    replicate,
                                });
                            }
                            // The final policy's cell keeps the key it had before learning
                            // curves existed.
                            let id = match step {
                                None => content_key(
                                    "eval",
                                    &(
                                        &train_key,
                                        &s.task,
                                        &eval_scene,
                                        &s.view,
                                        p.eval_episodes,
                                        p.eval_steps,
                                    ),
                                ),
                                Some(step) => content_key(
                                    "eval-step",
                                    &(
                                        &train_key,
                                        step,
                                        &s.task,
                                        &eval_scene,
                                        &s.view,
                                        p.eval_episodes,
                                        p.eval_steps,
                                    ),
                                ),
                            };
                            cell.eval = Some(EvalStage {
                                scene_ref: eval_ref.clone(),
                                scene: eval_scene.clone(),
                                view: s.view,
                                episodes: p.eval_episodes,
                                steps: p.eval_steps,
                                seed: seed_of(&id),
                            });
                            cell.id = id;
                            cell.train_key = Some(train_key);
                        }
                    }
                    plan.cells.push(cell);
                }
            }
        }
    }
    add_controls(&mut plan, experiment, p, base, source)?;
    Ok(plan)
}

/// Adds the control rows' cells (see [`super::Control`]); the report prints their rows first. The blind row
/// evaluates the first runnable method's trained policy, so it costs no training of its own.
fn add_controls(
    plan: &mut Plan,
    experiment: &Experiment,
    p: &super::ProfileSpec,
    base: &std::path::Path,
    source: &str,
) -> Result<(), ExperimentError> {
    let first = experiment.methods.first().map_or("", |m| m.name.as_str());
    // The blind row evaluates the first method's last evaluated policy.
    let first_row = row_label(first, p.checkpoint_steps.last().copied());
    let mut cells = Vec::new();
    let mut rows = Vec::new();
    for &control in &experiment.controls {
        let row = control.row_name(first);
        for s in &experiment.settings {
            let policy_cells: Vec<&Cell> = plan
                .cells
                .iter()
                .filter(|c| c.method == first_row && c.setting == s.name)
                .collect();
            for replicate in 0..p.replicates {
                // The methods' cells of this setting hold its demonstrations and evaluation stage.
                let Some(twin) = policy_cells
                    .iter()
                    .find(|c| c.replicate == replicate)
                    .copied()
                else {
                    continue;
                };
                let (eval_ref, eval_scene) = resolve_eval_scene(s, base, source)?;
                let (controller, train_key, skip) = match control {
                    super::Control::Operator => (CellController::Operator, None, None),
                    super::Control::Replay => (CellController::Replay, None, None),
                    super::Control::Blind => match &twin.train_key {
                        Some(k) => (CellController::Blind, Some(k.clone()), None),
                        None => (
                            CellController::Blind,
                            None,
                            Some(format!(
                                "the blind control evaluates '{first}', which is skipped"
                            )),
                        ),
                    },
                };
                let train_step = match controller {
                    CellController::Blind => twin.train_step,
                    _ => None,
                };
                let inputs = (
                    control,
                    &twin.demo_key,
                    &train_key,
                    &s.task,
                    &eval_scene,
                    &s.view,
                    p.eval_episodes,
                    p.eval_steps,
                    replicate,
                );
                let id = match train_step {
                    None => content_key("eval-control", &inputs),
                    Some(step) => content_key("eval-control-step", &(inputs, step)),
                };
                cells.push(Cell {
                    index: 0,
                    id: id.clone(),
                    method: row.clone(),
                    setting: s.name.clone(),
                    group: s.group.clone(),
                    task: s.task,
                    replicate,
                    demo_key: twin.demo_key.clone(),
                    train_key,
                    eval: skip.is_none().then(|| EvalStage {
                        scene_ref: eval_ref.clone(),
                        scene: eval_scene.clone(),
                        view: s.view,
                        episodes: p.eval_episodes,
                        steps: p.eval_steps,
                        seed: seed_of(&id),
                    }),
                    skip,
                    controller,
                    train_step,
                });
            }
        }
        rows.push(row);
    }
    // The control rows stand above the methods'.
    rows.append(&mut plan.rows);
    plan.rows = rows;
    // After the methods' cells: adding or removing a control never renumbers a method's cell.
    let first_index = plan.cells.len();
    for (i, c) in cells.iter_mut().enumerate() {
        c.index = first_index + i;
    }
    plan.cells.append(&mut cells);
    Ok(())
}
