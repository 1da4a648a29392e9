//! Experiments: the paper's tables as typed grids of methods x settings x replicates, run headless
//! on one machine or as a Slurm job array.
//!
//! - this module: the experiment file format (`experiments/*.toml`) and its validation; every
//!   error names the file, the field and the value.
//! - [`plan`]: expands a file and a profile into stages (demonstrations per setting, training per
//!   method and setting) and cells (one evaluation each), keyed by content hashes; seeds derive
//!   from those keys, never from a position in the grid.
//! - [`run`]: runs stages and cells into a sweep directory, each finished exactly once: a stage is
//!   computed under a lock and marked done atomically, so a killed sweep resumes where it stopped.
//! - [`report`]: collects finished cells into `report.md`, `results.csv`, `results.json` and
//!   charts, beside the paper's numbers, with 95% confidence intervals where replicates repeat.
//! - [`slurm`]: the sbatch file for a job array over the planned cells.

pub mod plan;
pub mod report;
pub mod run;
pub mod slurm;

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

pub use crate::policy::dp::PretrainedMode;
use crate::policy::idp3::EncoderKind;
pub use crate::policy::{Method, Profile};
use crate::scene::Scene;
use crate::sensor::View;
use crate::sim::task::TaskKind;

/// The tiny grid the README's main command runs (demonstrations, training, evaluation, report in
/// minutes on two cores), embedded so it needs no files.
pub const QUICK_EXPERIMENT: &str = include_str!("../../experiments/quick.toml");
pub const QUICK_EXPERIMENT_NAME: &str = "experiments/quick.toml (embedded)";

#[derive(Debug, thiserror::Error)]
pub enum ExperimentError {
    #[error("cannot read experiment file {}: {source}", file.display())]
    Io {
        file: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("malformed experiment file {file}: {message}")]
    Parse { file: String, message: String },
    #[error("invalid experiment file {file}: `{field}` = {value}: {reason}")]
    Invalid {
        file: String,
        field: String,
        value: String,
        reason: String,
    },
    #[error("sweep directory {dir}: {message}")]
    Sweep { dir: String, message: String },
    #[error("cannot read or write {}: {source}", file.display())]
    File {
        file: PathBuf,
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    #[error("{0}")]
    Usage(String),
    #[error("cell {cell} ({what}): {message}")]
    Cell {
        cell: String,
        what: String,
        message: String,
    },
}

impl ExperimentError {
    /// A file's read or write failed; the cause is kept as the error's source.
    pub(crate) fn file(
        path: &Path,
        e: impl Into<Box<dyn std::error::Error + Send + Sync>>,
    ) -> Self {
        Self::File {
            file: path.to_path_buf(),
            source: e.into(),
        }
    }
}

/// The budget of one profile.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProfileSpec {
    /// Successful rounds per demonstration (the paper: 20).
    pub demo_rounds: u32,
    /// A demonstration gives up after this much simulated time (s).
    #[serde(default = "default_demo_max_seconds")]
    pub demo_max_seconds: f64,
    /// Held-out demonstrations per setting (recorded beside the training ones, never trained
    /// on): the offline action error of every evaluated checkpoint is measured on them.
    #[serde(default)]
    pub heldout_demos: usize,
    /// Predicted action chunks per evaluated checkpoint for that error.
    #[serde(default = "default_heldout_samples")]
    pub heldout_samples: usize,
    /// Training length in optimizer steps; or give `train_epochs` instead; with neither, each
    /// method trains its reference's epochs ([`crate::policy::factory::reference_epochs`]).
    #[serde(default)]
    pub train_steps: Option<usize>,
    /// Training length in epochs over the setting's training frames (the reference's measure:
    /// iDP3 301 epochs, DP3 3000), so two demonstrations train twice the steps of one.
    #[serde(default)]
    pub train_epochs: Option<f64>,
    /// Steps at which each training's policy is evaluated (one training run, several points of a
    /// learning curve; each at most `train_steps`). Empty: the final policy only.
    #[serde(default)]
    pub checkpoint_steps: Vec<usize>,
    /// Samples per optimizer step; default: each method's reference batch (iDP3 64, DP3 128,
    /// DP 32).
    #[serde(default)]
    pub batch_size: Option<usize>,
    /// Learning-rate warm-up (the reference: 500); default min(500, train_steps / 10).
    #[serde(default)]
    pub warmup_steps: Option<usize>,
    /// Training checkpoints (the resume points of a killed sweep) every this many steps; default
    /// max(1, train_steps / 10).
    #[serde(default)]
    pub checkpoint_every: Option<usize>,
    /// Evaluation episodes per cell and action steps per episode (the paper: 1000).
    pub eval_episodes: usize,
    pub eval_steps: u64,
    /// Independent repetitions (training and evaluation) of every cell.
    #[serde(default = "one")]
    pub replicates: u32,
}

fn default_heldout_samples() -> usize {
    64
}

fn default_demo_max_seconds() -> f64 {
    600.0
}

fn one() -> u32 {
    1
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Profiles {
    pub cpu: ProfileSpec,
    pub paper: ProfileSpec,
}

/// A user-supplied ResNet18 weight file for the image baseline (the paper's R3M variants).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PretrainedSpec {
    /// A safetensors file path, or the name of an environment variable holding one (`env`); with
    /// neither present at plan time, the method's cells are skipped with a note saying which.
    #[serde(default)]
    pub path: Option<PathBuf>,
    #[serde(default)]
    pub env: Option<String>,
    /// `frozen` or `fine_tuned`.
    pub mode: PretrainedMode,
    /// Prepended to every key (e.g. `module.convnet.` for R3M's files).
    #[serde(default)]
    pub prefix: String,
}

/// One row of a table: a policy and the values it changes from its family's profile.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MethodSpec {
    /// The row's name in the report (e.g. "iDP3", "Linear (DP3)").
    pub name: String,
    pub policy: Method,
    /// iDP3 variants: the point encoder of the encoder ablation.
    #[serde(default)]
    pub encoder: Option<EncoderKind>,
    /// Points per observation frame (the point-count ablation).
    #[serde(default)]
    pub points: Option<usize>,
    /// Prediction horizon (the horizon ablation); executed actions follow as horizon - 1.
    #[serde(default)]
    pub horizon: Option<usize>,
    #[serde(default)]
    pub pretrained: Option<PretrainedSpec>,
    /// The paper's result per setting name ("21/38" for Pick&Place, "9/10" for success counts),
    /// shown beside ours in the report.
    #[serde(default)]
    pub paper: BTreeMap<String, String>,
}

/// One column of a table: what the demonstrations are and where the policy is evaluated.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SettingSpec {
    /// The column's name (e.g. "1st-1").
    pub name: String,
    /// Report tables group settings by this (e.g. "New Object"); empty: one table.
    #[serde(default)]
    pub group: String,
    pub task: TaskKind,
    /// The camera of the demonstrations and of evaluation.
    pub view: View,
    /// Demonstrations to train on (one demonstration = `demo_rounds` successful rounds).
    pub demos: usize,
    /// The training scene: a shipped name (`lab`) or a path relative to the experiment file.
    #[serde(default = "default_scene")]
    pub scene: String,
    /// The evaluation scene (a generalization setting); default: the training scene.
    #[serde(default)]
    pub eval_scene: Option<String>,
    /// This setting's demonstrations give up after this much simulated time (s); default: the
    /// profile's `demo_max_seconds`. For tasks whose rounds take longer (the operator pours or
    /// wipes for about 31-33 s a round, so 20 rounds do not fit in the default 600 s). Unset, it leaves the
    /// setting's stage keys as they were.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub demo_max_seconds: Option<f64>,
}

fn default_scene() -> String {
    "lab".into()
}

/// A control row: what calibrates a table. Its rows stand above the methods in the report.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Control {
    /// The scripted operator through the evaluation path: what a competent controller gets (the
    /// positive control; a table whose operator row is low measures the task, not the policies).
    Operator,
    /// The table's first method with its camera frozen at a decoy episode's first frame (the
    /// same scene, the object placed independently): what the task gives away without vision
    /// (the negative control).
    Blind,
    /// Open-loop replay of the setting's first demonstration on the evaluation's scene draws: how
    /// much closed-loop feedback matters.
    Replay,
}

impl Control {
    /// The row's name in the report. `method`: the blind row's policy.
    pub fn row_name(self, method: &str) -> String {
        match self {
            Control::Operator => "Operator (control)".into(),
            Control::Blind => format!("Blind {method} (control)"),
            Control::Replay => "Replay (control)".into(),
        }
    }
}

fn default_controls() -> Vec<Control> {
    vec![Control::Operator, Control::Blind]
}

/// An experiment file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Experiment {
    pub name: String,
    #[serde(default)]
    pub description: String,
    /// The table's title in the report.
    #[serde(default)]
    pub title: String,
    pub profile: Profiles,
    /// The control rows of every table (default: operator and blind; `[]` for none).
    #[serde(default = "default_controls")]
    pub controls: Vec<Control>,
    #[serde(rename = "method")]
    pub methods: Vec<MethodSpec>,
    #[serde(rename = "setting")]
    pub settings: Vec<SettingSpec>,
}

impl Experiment {
    /// Reads and validates an experiment file; scene paths resolve against its directory.
    pub fn load(path: &Path) -> Result<(Self, PathBuf), ExperimentError> {
        let text = std::fs::read_to_string(path).map_err(|source| ExperimentError::Io {
            file: path.to_path_buf(),
            source,
        })?;
        let base = path
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(Path::new("."))
            .to_path_buf();
        Ok((
            Self::parse(&text, &path.display().to_string(), &base)?,
            base,
        ))
    }

    /// The embedded quick grid.
    pub fn quick() -> Self {
        Self::parse(QUICK_EXPERIMENT, QUICK_EXPERIMENT_NAME, Path::new("."))
            .expect("the embedded quick experiment is valid")
    }

    pub fn parse(text: &str, file: &str, base: &Path) -> Result<Self, ExperimentError> {
        let e: Experiment = toml::from_str(text).map_err(|e| ExperimentError::Parse {
            file: file.to_string(),
            message: e.to_string().trim_end().to_string(),
        })?;
        e.validate(file, base)?;
        Ok(e)
    }

    pub fn profile(&self, p: Profile) -> &ProfileSpec {
        match p {
            Profile::Cpu => &self.profile.cpu,
            Profile::Paper => &self.profile.paper,
        }
    }

    fn validate(&self, file: &str, base: &Path) -> Result<(), ExperimentError> {
        let bad = |field: String, value: String, reason: &str| ExperimentError::Invalid {
            file: file.to_string(),
            field,
            value,
            reason: reason.to_string(),
        };
        if self.name.trim().is_empty() || self.name.contains('/') {
            return Err(bad(
                "name".into(),
                format!("'{}'", self.name),
                "must be a non-empty name without '/'",
            ));
        }
        for (pname, p) in [("cpu", &self.profile.cpu), ("paper", &self.profile.paper)] {
            let f = |k: &str| format!("profile.{pname}.{k}");
            match (p.train_steps, p.train_epochs) {
                (Some(_), Some(_)) => {
                    return Err(bad(
                        f("train_steps"),
                        format!("{:?}", p.train_steps),
                        "give at most one of `train_steps` and `train_epochs`",
                    ))
                }
                (Some(0), _) => {
                    return Err(bad(f("train_steps"), "0".into(), "must be at least 1"))
                }
                (_, Some(e)) if !(e.is_finite() && e > 0.0) => {
                    return Err(bad(
                        f("train_epochs"),
                        e.to_string(),
                        "must be a positive number of epochs",
                    ))
                }
                _ => {}
            }
            if !p.checkpoint_steps.is_empty() {
                let Some(total) = p.train_steps else {
                    return Err(bad(
                        f("checkpoint_steps"),
                        format!("{:?}", p.checkpoint_steps),
                        "needs `train_steps` (the steps of an epoch-based length are known only after the demonstrations)",
                    ));
                };
                if p.checkpoint_steps.windows(2).any(|w| w[0] >= w[1])
                    || p.checkpoint_steps[0] == 0
                    || p.checkpoint_steps.last().is_some_and(|&s| s > total)
                {
                    return Err(bad(
                        f("checkpoint_steps"),
                        format!("{:?}", p.checkpoint_steps),
                        &format!("must increase strictly, from 1 to at most train_steps = {total}"),
                    ));
                }
            }
            for (k, v) in [
                ("demo_rounds", p.demo_rounds as u64),
                ("batch_size", p.batch_size.unwrap_or(1) as u64),
                ("heldout_samples", p.heldout_samples as u64),
                ("eval_episodes", p.eval_episodes as u64),
                ("eval_steps", p.eval_steps),
                ("replicates", p.replicates as u64),
            ] {
                if v == 0 {
                    return Err(bad(f(k), "0".into(), "must be at least 1"));
                }
            }
            if !(p.demo_max_seconds.is_finite() && p.demo_max_seconds > 0.0) {
                return Err(bad(
                    f("demo_max_seconds"),
                    p.demo_max_seconds.to_string(),
                    "must be a positive number of seconds",
                ));
            }
            if p.checkpoint_every == Some(0) {
                return Err(bad(f("checkpoint_every"), "0".into(), "must be at least 1"));
            }
        }
        if self.methods.is_empty() {
            return Err(bad(
                "method".into(),
                "[]".into(),
                "needs at least one method",
            ));
        }
        if self.settings.is_empty() {
            return Err(bad(
                "setting".into(),
                "[]".into(),
                "needs at least one setting",
            ));
        }
        let mut names = BTreeSet::new();
        for (i, c) in self.controls.iter().enumerate() {
            if self.controls[..i].contains(c) {
                return Err(bad(
                    format!("controls[{i}]"),
                    format!("{c:?}").to_lowercase(),
                    "each control is listed once",
                ));
            }
            names.insert(
                c.row_name(
                    &self
                        .methods
                        .first()
                        .map_or(String::new(), |m| m.name.clone()),
                ),
            );
        }
        for (i, m) in self.methods.iter().enumerate() {
            let f = |k: &str| format!("method[{i}].{k}");
            if m.name.trim().is_empty() || !names.insert(m.name.clone()) {
                return Err(bad(
                    f("name"),
                    format!("'{}'", m.name),
                    "method names must be non-empty, unique and not a control row's",
                ));
            }
            if let Some(h) = m.horizon {
                if h < 4 || h % 4 != 0 {
                    return Err(bad(
                        f("horizon"),
                        h.to_string(),
                        "the U-Net needs a horizon of at least 4 that is divisible by 4",
                    ));
                }
            }
            if let Some(n) = m.points {
                if n == 0 || n > 10_000 {
                    return Err(bad(
                        f("points"),
                        n.to_string(),
                        "must be between 1 and the 10000 recorded points",
                    ));
                }
            }
            if m.policy != Method::Idp3 && m.encoder.is_some() {
                return Err(bad(
                    f("encoder"),
                    format!("{:?}", m.encoder),
                    "only iDP3 variants choose a point encoder",
                ));
            }
            if m.policy == Method::Dp && m.points.is_some() {
                return Err(bad(
                    f("points"),
                    format!("{:?}", m.points),
                    "the image baseline takes no points",
                ));
            }
            if let Some(p) = &m.pretrained {
                if m.policy != Method::Dp {
                    return Err(bad(
                        f("pretrained"),
                        "{..}".into(),
                        "only the image baseline (policy = \"dp\") loads a pretrained encoder",
                    ));
                }
                if p.path.is_some() == p.env.is_some() {
                    return Err(bad(
                        f("pretrained"),
                        "{..}".into(),
                        "give exactly one of `path` and `env`",
                    ));
                }
            }
        }
        for (i, m) in self.methods.iter().enumerate() {
            if let Some(k) = m
                .paper
                .keys()
                .find(|k| !self.settings.iter().any(|s| &s.name == *k))
            {
                return Err(bad(
                    format!("method[{i}].paper"),
                    format!("'{k}'"),
                    "names no setting of this experiment",
                ));
            }
        }
        let mut names = BTreeSet::new();
        for (i, s) in self.settings.iter().enumerate() {
            let f = |k: &str| format!("setting[{i}].{k}");
            if s.name.trim().is_empty() || !names.insert(s.name.clone()) {
                return Err(bad(
                    f("name"),
                    format!("'{}'", s.name),
                    "setting names must be non-empty and unique",
                ));
            }
            if s.demos == 0 {
                return Err(bad(f("demos"), "0".into(), "must be at least 1"));
            }
            if let Some(t) = s.demo_max_seconds {
                if !(t.is_finite() && t > 0.0) {
                    return Err(bad(
                        f("demo_max_seconds"),
                        t.to_string(),
                        "must be a positive number of seconds",
                    ));
                }
            }
            for (k, r) in [
                ("scene", Some(&s.scene)),
                ("eval_scene", s.eval_scene.as_ref()),
            ] {
                if let Some(r) = r {
                    Scene::resolve(r, base).map_err(|e| {
                        bad(f(k), format!("'{r}'"), &format!("cannot load it: {e}"))
                    })?;
                }
            }
        }
        Ok(())
    }
}
