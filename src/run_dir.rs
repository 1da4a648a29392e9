//! The files the harness writes into its directories, named in one place, so that the trainer,
//! the policy loaders, evaluation and the sweep runner (and a reader of the directory) agree on
//! them. Each type borrows a directory and gives its files' paths; the names are constants.

use std::path::{Path, PathBuf};

/// A training run directory (`idp3 train --out`, a sweep's cached training stage).
#[derive(Clone, Copy, Debug)]
pub struct RunDir<'a>(pub &'a Path);

impl<'a> RunDir<'a> {
    /// The `TrainConfig` the run trained with.
    pub const TRAIN_CONFIG: &'static str = "train_config.json";
    /// The policy config (tagged by method).
    pub const POLICY_CONFIG: &'static str = "policy_config.json";
    /// One JSON line per logged step and per held-out evaluation.
    pub const METRICS: &'static str = "metrics.jsonl";
    /// The latest checkpoint ([`CheckpointDir`]).
    pub const CHECKPOINT: &'static str = "checkpoint";
    /// Checkpoints kept at listed steps, one [`CheckpointDir`] per step.
    pub const SNAPSHOTS: &'static str = "snapshots";
    /// The training loss against steps.
    pub const LOSS_CURVE: &'static str = "loss_curve.png";

    pub fn train_config(self) -> PathBuf {
        self.0.join(Self::TRAIN_CONFIG)
    }

    pub fn policy_config(self) -> PathBuf {
        self.0.join(Self::POLICY_CONFIG)
    }

    pub fn metrics(self) -> PathBuf {
        self.0.join(Self::METRICS)
    }

    pub fn checkpoint(self) -> PathBuf {
        self.0.join(Self::CHECKPOINT)
    }

    pub fn snapshots(self) -> PathBuf {
        self.0.join(Self::SNAPSHOTS)
    }

    pub fn loss_curve(self) -> PathBuf {
        self.0.join(Self::LOSS_CURVE)
    }
}

/// A checkpoint directory: what a policy loads (weights, configs, normalisers) and what training
/// resumes from (the training model, the optimiser, the loop state).
#[derive(Clone, Copy, Debug)]
pub struct CheckpointDir<'a>(pub &'a Path);

impl<'a> CheckpointDir<'a> {
    /// The method-tagged policy config (`type = "idp3" | "dp3" | "dp"`).
    pub const POLICY: &'static str = "policy.json";
    /// iDP3's plain network config (checkpoints from before the tag read as iDP3).
    pub const CONFIG: &'static str = "config.json";
    /// The EMA weights evaluation runs.
    pub const WEIGHTS: &'static str = "model.mpk";
    /// The action (and state) normaliser.
    pub const NORMALIZER: &'static str = "normalizer.json";
    /// The observation normaliser of methods that normalise their inputs.
    pub const OBS_NORMALIZER: &'static str = "obs_normalizer.json";
    /// The training weights, without the extension burn's recorder adds (`.bin`).
    pub const TRAIN_MODEL: &'static str = "train_model";
    /// The optimiser state, without the extension burn's recorder adds (`.bin`).
    pub const OPTIMIZER: &'static str = "optimizer";
    /// The training loop's step, RNG and wall time.
    pub const STATE: &'static str = "state.json";
    /// The camera the policy was trained through ([`crate::sensor::CameraSpec`]).
    pub const CAMERA: &'static str = "camera.json";

    pub fn policy(self) -> PathBuf {
        self.0.join(Self::POLICY)
    }

    pub fn config(self) -> PathBuf {
        self.0.join(Self::CONFIG)
    }

    pub fn weights(self) -> PathBuf {
        self.0.join(Self::WEIGHTS)
    }

    pub fn normalizer(self) -> PathBuf {
        self.0.join(Self::NORMALIZER)
    }

    pub fn obs_normalizer(self) -> PathBuf {
        self.0.join(Self::OBS_NORMALIZER)
    }

    pub fn train_model(self) -> PathBuf {
        self.0.join(Self::TRAIN_MODEL)
    }

    pub fn optimizer(self) -> PathBuf {
        self.0.join(Self::OPTIMIZER)
    }

    pub fn camera(self) -> PathBuf {
        self.0.join(Self::CAMERA)
    }

    pub fn state(self) -> PathBuf {
        self.0.join(Self::STATE)
    }
}

/// An evaluation directory (`idp3 eval --out`, a sweep cell's `eval/`).
#[derive(Clone, Copy, Debug)]
pub struct EvalDir<'a>(pub &'a Path);

impl<'a> EvalDir<'a> {
    /// One JSON line per episode.
    pub const EPISODES: &'static str = "episodes.jsonl";
    /// The summary over all episodes.
    pub const SUMMARY: &'static str = "eval.json";

    pub fn episodes(self) -> PathBuf {
        self.0.join(Self::EPISODES)
    }

    pub fn summary(self) -> PathBuf {
        self.0.join(Self::SUMMARY)
    }

    /// The recording of episode `index` (with `--record`).
    pub fn recording(self, index: usize) -> PathBuf {
        self.0.join(format!("episode_{index:03}.mcap"))
    }
}
