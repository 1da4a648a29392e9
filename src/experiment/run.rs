//! Running a plan: stages computed once under a lock and marked done atomically, cells evaluated
//! once, all resumable after any interruption (`kill -9` included).
//!
//! A sweep directory holds:
//! - `plan.json` (the resolved plan) and `cells.jsonl` (one cell per line, the array index order);
//! - `cache/demos/<key>/` and `cache/train/<key>/`: stages, each with a `DONE.json` written last;
//! - `cells/<index>_<id>/`: `cell.json`, `eval/` (per-episode records as they finish) and
//!   `result.json`, written last: a cell with it is finished and never run again.
//!
//! A stage being computed holds `<dir>.lock` (host and pid, its modification time refreshed while
//! it works). Another worker waits for it; a lock whose process is gone (same host) or that has
//! not been refreshed for [`STALE_LOCK_SECS`] is taken over, and the work resumes from what was
//! written: demonstrations from their complete files, training from its last checkpoint.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant, SystemTime};

use serde::{Deserialize, Serialize};

use super::plan::{Cell, CellController, DemoStage, Plan, TrainStage};
use super::ExperimentError;
use crate::policy::ComputeDevice;

/// A lock not refreshed for this long belongs to a dead worker.
pub const STALE_LOCK_SECS: u64 = 300;
const HEARTBEAT: Duration = Duration::from_secs(20);

/// Progress messages from the running stages.
pub type Status<'a> = &'a (dyn Fn(&str) + Sync);

/// The directories of a sweep.
#[derive(Clone, Debug)]
pub struct SweepDirs {
    pub root: PathBuf,
    /// Stage cache, shareable between sweeps (content-keyed).
    pub cache: PathBuf,
}

impl SweepDirs {
    /// The plan the directory holds (a rerun with another plan is refused).
    pub const PLAN: &'static str = "plan.json";
    /// One line per planned cell, for a reader of the directory.
    pub const CELLS_INDEX: &'static str = "cells.jsonl";
    /// What a cell is (in its directory).
    pub const CELL: &'static str = "cell.json";
    /// What a finished cell measured (in its directory; [`CellResult`]).
    pub const RESULT: &'static str = "result.json";
    /// A cell's evaluation directory ([`crate::run_dir::EvalDir`]).
    pub const CELL_EVAL: &'static str = "eval";
    /// The marker of a finished cache stage, holding its summary.
    pub const STAGE_DONE: &'static str = "DONE.json";
    /// A demonstration stage's MCAP files.
    pub const STAGE_DEMOS: &'static str = "demos";

    pub fn new(root: &Path, cache: Option<&Path>) -> Self {
        Self {
            root: root.to_path_buf(),
            cache: cache
                .map(Path::to_path_buf)
                .unwrap_or_else(|| root.join("cache")),
        }
    }

    pub fn demos(&self, key: &str) -> PathBuf {
        self.cache.join("demos").join(key)
    }

    pub fn train(&self, key: &str) -> PathBuf {
        self.cache.join("train").join(key)
    }

    pub fn cell(&self, cell: &Cell) -> PathBuf {
        self.root
            .join("cells")
            .join(format!("{:04}_{}", cell.index, &cell.id[..12]))
    }
}

/// What a finished cell records (`result.json`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CellResult {
    pub index: usize,
    pub id: String,
    pub method: String,
    pub setting: String,
    pub group: String,
    pub task: crate::sim::task::TaskKind,
    pub replicate: u32,
    /// Why the cell did not run, for skipped cells (no metrics then).
    pub skipped: Option<String>,
    pub rounds: u32,
    pub successes: u32,
    pub attempts: u32,
    /// Attempts the episodes' ends interrupted, left out of `attempts`.
    #[serde(default)]
    pub unresolved_attempts: u32,
    /// Rounds in which the object was lifted, and the finished rounds by outcome (none in the
    /// results of cells evaluated before these were counted).
    #[serde(default)]
    pub lifts: u32,
    #[serde(default)]
    pub outcomes: crate::sim::task::OutcomeCounts,
    pub mean_score: f64,
    /// Sum of the squared round scores (with `rounds` and `mean_score`, a mean score's interval).
    #[serde(default)]
    pub score_sq_sum: f64,
    /// Pick&Place: successes / attempts; Pour and Wipe: the mean round score.
    pub success_rate: f64,
    /// Its 95% interval (Wilson for Pick&Place, Student's t over rounds for a score).
    #[serde(default)]
    pub interval95: Option<(f64, f64)>,
    /// Evaluation episodes (rounds / episodes: how many rounds an episode held).
    #[serde(default)]
    pub episodes: usize,
    pub policy_ms_mean: f64,
    pub train_seed: u64,
    pub eval_seed: u64,
    pub final_loss: Option<f32>,
    /// The evaluated policy's training: optimizer steps, samples (steps x batch), epochs over the
    /// setting's training frames and training wall time up to that step.
    #[serde(default)]
    pub train_steps: Option<usize>,
    #[serde(default)]
    pub train_samples: Option<usize>,
    #[serde(default)]
    pub train_epochs: Option<f64>,
    #[serde(default)]
    pub train_wall_s: Option<f64>,
    /// Its offline action error on the held-out demonstrations (see `policy::offline`), and
    /// what holding still would score there.
    #[serde(default)]
    pub heldout_action_rmse: Option<f64>,
    #[serde(default)]
    pub heldout_hold_rmse: Option<f64>,
}

/// One evaluated checkpoint of a training stage (in its `DONE.json`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainedCheckpoint {
    pub step: usize,
    pub samples: usize,
    pub epochs: f64,
    pub wall_s: Option<f64>,
    pub heldout: Option<crate::policy::offline::ActionError>,
}

/// What a finished training stage gives its cells.
struct Trained {
    run_dir: PathBuf,
    final_loss: f32,
    checkpoints: Vec<TrainedCheckpoint>,
}

/// Writes `plan.json` and `cells.jsonl` into a new sweep directory, or checks that an existing one
/// holds the same plan (so a rerun resumes and a different grid is never mixed in).
pub fn prepare(dir: &Path, plan: &Plan) -> Result<(), ExperimentError> {
    let path = dir.join(SweepDirs::PLAN);
    let json = serde_json::to_vec_pretty(plan).map_err(|e| ExperimentError::file(&path, e))?;
    if path.exists() {
        let old = read_plan(dir)?;
        if &old != plan {
            return Err(ExperimentError::Sweep {
                dir: dir.display().to_string(),
                message: format!(
                    "it holds a different plan ({} {}, {} cells) than {} {} ({} cells); choose another --out or remove it",
                    old.experiment.name,
                    old.profile.name(),
                    old.cells.len(),
                    plan.experiment.name,
                    plan.profile.name(),
                    plan.cells.len()
                ),
            });
        }
        return Ok(());
    }
    std::fs::create_dir_all(dir).map_err(|e| ExperimentError::file(dir, e))?;
    let mut lines = String::new();
    for c in &plan.cells {
        lines.push_str(&serde_json::to_string(c).map_err(|e| ExperimentError::file(&path, e))?);
        lines.push('\n');
    }
    let cells = dir.join(SweepDirs::CELLS_INDEX);
    crate::util::write_atomic(&cells, lines.as_bytes())
        .map_err(|e| ExperimentError::file(&cells, e))?;
    crate::util::write_atomic(&path, &json).map_err(|e| ExperimentError::file(&path, e))
}

/// The plan of a sweep directory.
pub fn read_plan(dir: &Path) -> Result<Plan, ExperimentError> {
    let path = dir.join(SweepDirs::PLAN);
    let text = std::fs::read_to_string(&path).map_err(|e| ExperimentError::Sweep {
        dir: dir.display().to_string(),
        message: format!(
            "cannot read {}: {e} (write it with `idp3 sweep plan FILE --out DIR`)",
            path.display()
        ),
    })?;
    serde_json::from_str(&text).map_err(|e| ExperimentError::Sweep {
        dir: dir.display().to_string(),
        message: format!("{} is not a plan: {e}", path.display()),
    })
}

fn hostname() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|s| s.trim().to_string())
        .unwrap_or_else(|_| std::env::var("HOSTNAME").unwrap_or_default())
}

/// Whether the lock at `path` belongs to a worker that is gone.
fn is_stale(path: &Path) -> bool {
    let Ok(text) = std::fs::read_to_string(path) else {
        return false;
    };
    let mut it = text.split_whitespace();
    let (host, pid) = (it.next().unwrap_or(""), it.next().unwrap_or(""));
    if host == hostname() && cfg!(target_os = "linux") && !Path::new("/proc").join(pid).exists() {
        return true;
    }
    std::fs::metadata(path)
        .and_then(|m| m.modified())
        .ok()
        .and_then(|t| SystemTime::now().duration_since(t).ok())
        .is_some_and(|age| age.as_secs() > STALE_LOCK_SECS)
}

/// Runs `compute` in `dir` unless `dir/DONE.json` exists, under `dir.lock`; stores what it
/// returns as `DONE.json` (written last, atomically) and returns it.
fn run_stage(
    dir: &Path,
    what: &str,
    status: Status<'_>,
    compute: impl FnOnce(&Path) -> Result<serde_json::Value, ExperimentError>,
) -> Result<serde_json::Value, ExperimentError> {
    let done = dir.join(SweepDirs::STAGE_DONE);
    let read_done = || -> Result<serde_json::Value, ExperimentError> {
        let text = std::fs::read_to_string(&done).map_err(|e| ExperimentError::file(&done, e))?;
        serde_json::from_str(&text).map_err(|e| ExperimentError::file(&done, e))
    };
    if done.exists() {
        return read_done();
    }
    let parent = dir.parent().unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent).map_err(|e| ExperimentError::file(parent, e))?;
    let lock = dir.with_extension("lock");
    let mut waited = false;
    loop {
        match std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&lock)
        {
            Ok(mut f) => {
                use std::io::Write;
                writeln!(f, "{} {}", hostname(), std::process::id())
                    .map_err(|e| ExperimentError::file(&lock, e))?;
                break;
            }
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
                if done.exists() {
                    return read_done();
                }
                if is_stale(&lock) {
                    tracing::warn!(lock = %lock.display(), "taking over a stale stage lock");
                    let _ = std::fs::remove_file(&lock);
                    continue;
                }
                if !waited {
                    status(&format!("waiting for another worker: {what}"));
                    waited = true;
                }
                std::thread::sleep(Duration::from_millis(500));
            }
            Err(e) => return Err(ExperimentError::file(&lock, e)),
        }
    }
    if done.exists() {
        let _ = std::fs::remove_file(&lock);
        return read_done();
    }
    let stop = AtomicBool::new(false);
    let result = std::thread::scope(|s| {
        s.spawn(|| {
            let mut last = Instant::now();
            while !stop.load(Ordering::Relaxed) {
                std::thread::sleep(Duration::from_millis(200));
                if last.elapsed() >= HEARTBEAT {
                    last = Instant::now();
                    if let Ok(f) = std::fs::OpenOptions::new().append(true).open(&lock) {
                        let _ = f.set_modified(SystemTime::now());
                    }
                }
            }
        });
        let r = std::fs::create_dir_all(dir)
            .map_err(|e| ExperimentError::file(dir, e))
            .and_then(|_| compute(dir));
        stop.store(true, Ordering::Relaxed);
        r
    });
    let out = result.and_then(|value| {
        let bytes =
            serde_json::to_vec_pretty(&value).map_err(|e| ExperimentError::file(&done, e))?;
        crate::util::write_atomic(&done, &bytes).map_err(|e| ExperimentError::file(&done, e))?;
        Ok(value)
    });
    let _ = std::fs::remove_file(&lock);
    out
}

fn demos_stage(
    stage: &DemoStage,
    dirs: &SweepDirs,
    status: Status<'_>,
) -> Result<PathBuf, ExperimentError> {
    let dir = dirs.demos(&stage.key);
    let what = format!(
        "{} (+{} held-out) demos x {} rounds of {} in {} ({:?})",
        stage.demos,
        stage.heldout,
        stage.config.rounds,
        stage.task.name(),
        stage.scene_ref,
        stage.view
    );
    run_stage(&dir, &what, status, |dir| {
        let mut ticks = 0u64;
        let summary = crate::demos::generate(
            &stage.scene,
            &stage.scene_ref,
            stage.task,
            stage.view,
            stage.demos + stage.heldout,
            stage.seed,
            &stage.config,
            &dir.join(SweepDirs::STAGE_DEMOS),
            None,
            |index, stats| {
                ticks += 1;
                if ticks.is_multiple_of(30) {
                    status(&format!(
                        "demos: demo {}/{}, {}/{} rounds",
                        index + 1,
                        stage.demos,
                        stats.successes,
                        stage.config.rounds
                    ));
                }
            },
        )
        .map_err(|e| ExperimentError::Cell {
            cell: stage.key[..12].to_string(),
            what: what.clone(),
            message: e.to_string(),
        })?;
        serde_json::to_value(&summary).map_err(|e| ExperimentError::file(dir, e))
    })?;
    Ok(dir.join(SweepDirs::STAGE_DEMOS))
}

fn train_stage(
    stage: &TrainStage,
    demo: &DemoStage,
    demos_dir: &Path,
    dirs: &SweepDirs,
    device: ComputeDevice,
    status: Status<'_>,
) -> Result<Trained, ExperimentError> {
    let dir = dirs.train(&stage.key);
    let what = match &stage.epochs {
        Some(e) => format!("training {} epochs", e.epochs),
        None => format!("training {} steps", stage.train.steps),
    };
    let cell_err = |message: String| ExperimentError::Cell {
        cell: stage.key[..12].to_string(),
        what: what.clone(),
        message,
    };
    let done = run_stage(&dir, &what, status, |dir| {
        let paths = crate::record::episode_paths(demos_dir).map_err(|e| cell_err(e.to_string()))?;
        // The first `demos` recordings train; the ones after them are held out.
        let (train_paths, heldout_paths): (Vec<_>, Vec<_>) = paths
            .into_iter()
            .partition(|p| (0..demo.demos).any(|i| *p == crate::demos::demo_path(demos_dir, i)));
        if train_paths.len() != demo.demos {
            return Err(cell_err(format!(
                "{} holds {} of the {} training demonstrations",
                demos_dir.display(),
                train_paths.len(),
                demo.demos
            )));
        }
        // One recording at a time: a recorded frame holds its clouds and images, so a
        // demonstration is gigabytes; only the training arrays are kept.
        let inputs = stage.policy.inputs();
        let load = |paths: &[std::path::PathBuf]| {
            crate::data::episode_data_from_files(demos_dir, paths, &inputs)
                .map_err(|e| cell_err(e.to_string()))
        };
        let heldout = if heldout_paths.is_empty() {
            None
        } else {
            Some(load(&heldout_paths)?)
        };
        let data = load(&train_paths)?;
        crate::util::release_free_memory();
        let tc = stage.resolved(data.frames());
        let steps = tc.steps;
        let summary = crate::policy::train_policy_with(
            device,
            &stage.policy,
            &tc,
            &data,
            dir,
            true,
            |step, loss| {
                if step % 5 == 0 {
                    status(&format!("training: step {step}/{steps}, loss {loss:.4}"));
                }
                true
            },
        )
        .map_err(|e| cell_err(e.to_string()))?;
        let evaluated: Vec<usize> = if tc.keep_steps.is_empty() {
            vec![steps]
        } else {
            tc.keep_steps.clone()
        };
        let metrics = crate::run_dir::RunDir(dir).metrics();
        let logged = read_metrics(&metrics);
        let mut checkpoints = Vec::new();
        let mut lines = Vec::new();
        for &step in &evaluated {
            let heldout = match &heldout {
                None => None,
                Some(data) => {
                    status(&format!("offline action error at step {step}"));
                    let policy_dir = if tc.keep_steps.is_empty() {
                        dir.to_path_buf()
                    } else {
                        crate::policy::TrainConfig::snapshot_dir(dir, step)
                    };
                    let mut policy = crate::policy::load_policy_with(device, &policy_dir, tc.seed)
                        .map_err(|e| cell_err(e.to_string()))?;
                    let e = crate::policy::offline::action_error(
                        policy.as_mut(),
                        data,
                        stage.heldout_samples,
                        tc.seed,
                    )
                    .map_err(|e| cell_err(e.to_string()))?;
                    lines.push(serde_json::json!({
                        "step": step, "heldout_action_rmse": e.rmse, "heldout_action_mae": e.mae,
                        "heldout_hold_rmse": e.hold_rmse, "heldout_samples": e.samples,
                    }));
                    Some(e)
                }
            };
            checkpoints.push(TrainedCheckpoint {
                step,
                samples: step * tc.batch_size,
                epochs: stage.epochs_of(step, data.frames()),
                wall_s: logged
                    .iter()
                    .find(|v| v["step"].as_u64() == Some(step as u64))
                    .and_then(|v| v["wall_s"].as_f64()),
                heldout,
            });
        }
        append_heldout_metrics(&metrics, &lines).map_err(|e| ExperimentError::file(&metrics, e))?;
        let mut value =
            serde_json::to_value(&summary).map_err(|e| ExperimentError::file(dir, e))?;
        value["train_frames"] = data.frames().into();
        value["checkpoints"] =
            serde_json::to_value(&checkpoints).map_err(|e| ExperimentError::file(dir, e))?;
        Ok(value)
    })?;
    let loss = done["final_loss"].as_f64().unwrap_or(f64::NAN) as f32;
    let checkpoints = done
        .get("checkpoints")
        .cloned()
        .and_then(|v| serde_json::from_value(v).ok())
        .unwrap_or_default();
    Ok(Trained {
        run_dir: dir,
        final_loss: loss,
        checkpoints,
    })
}

/// The JSON lines of a metrics file (unreadable lines skipped).
fn read_metrics(path: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(path)
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect()
}

/// Rewrites `metrics.jsonl` with the offline action errors `lines` after the training lines
/// (replacing any from an interrupted earlier pass), atomically.
fn append_heldout_metrics(path: &Path, lines: &[serde_json::Value]) -> std::io::Result<()> {
    if lines.is_empty() {
        return Ok(());
    }
    let mut text: String = std::fs::read_to_string(path)
        .unwrap_or_default()
        .lines()
        .filter(|l| !l.contains("\"heldout_action_rmse\""))
        .map(|l| format!("{l}\n"))
        .collect();
    for l in lines {
        text.push_str(&format!("{l}\n"));
    }
    crate::util::write_atomic(path, text.as_bytes())
}

/// Runs one cell with the stages it needs; returns its result (read back if it had finished).
pub fn run_cell(
    plan: &Plan,
    dirs: &SweepDirs,
    device: ComputeDevice,
    index: usize,
    status: Status<'_>,
) -> Result<CellResult, ExperimentError> {
    let cell = plan
        .cells
        .get(index)
        .ok_or_else(|| ExperimentError::Sweep {
            dir: dirs.root.display().to_string(),
            message: format!(
                "cell index {index} is out of range: the plan has {} cells (0..={})",
                plan.cells.len(),
                plan.cells.len().saturating_sub(1)
            ),
        })?;
    let dir = dirs.cell(cell);
    let result_path = dir.join(SweepDirs::RESULT);
    if let Ok(text) = std::fs::read_to_string(&result_path) {
        if let Ok(r) = serde_json::from_str::<CellResult>(&text) {
            return Ok(r);
        }
    }
    std::fs::create_dir_all(&dir).map_err(|e| ExperimentError::file(&dir, e))?;
    let cell_json = serde_json::to_vec_pretty(cell).map_err(|e| ExperimentError::file(&dir, e))?;
    crate::util::write_atomic(&dir.join(SweepDirs::CELL), &cell_json)
        .map_err(|e| ExperimentError::file(&dir, e))?;
    let mut result = CellResult {
        index,
        id: cell.id.clone(),
        method: cell.method.clone(),
        setting: cell.setting.clone(),
        group: cell.group.clone(),
        task: cell.task,
        replicate: cell.replicate,
        skipped: cell.skip.clone(),
        rounds: 0,
        successes: 0,
        attempts: 0,
        unresolved_attempts: 0,
        lifts: 0,
        outcomes: Default::default(),
        mean_score: 0.0,
        score_sq_sum: 0.0,
        success_rate: 0.0,
        interval95: None,
        episodes: 0,
        policy_ms_mean: 0.0,
        train_seed: 0,
        eval_seed: 0,
        final_loss: None,
        train_steps: None,
        train_samples: None,
        train_epochs: None,
        train_wall_s: None,
        heldout_action_rmse: None,
        heldout_hold_rmse: None,
    };
    if let Some(eval) = &cell.eval {
        let missing = |what: &str, key: &str| ExperimentError::Sweep {
            dir: dirs.root.display().to_string(),
            message: format!("plan.json: cell {index} names {what} {key}, which the plan lacks"),
        };
        let cell_err = |what: &str, e: &dyn std::fmt::Display| ExperimentError::Cell {
            cell: cell.id[..12].to_string(),
            what: what.into(),
            message: e.to_string(),
        };
        let label = format!("cell {index} {} / {}", cell.method, cell.setting);
        let tagged = |m: &str| status(&format!("{label}: {m}"));
        let demo = plan
            .demo(&cell.demo_key)
            .ok_or_else(|| missing("demonstrations", &cell.demo_key))?;
        let demos_dir = match cell.controller {
            CellController::Operator => None,
            _ => Some(demos_stage(demo, dirs, &tagged)?),
        };
        let trained = match (&cell.train_key, &demos_dir) {
            (Some(train_key), Some(demos_dir)) => {
                let train = plan
                    .train(train_key)
                    .ok_or_else(|| missing("training", train_key))?;
                let t = train_stage(train, demo, demos_dir, dirs, device, &tagged)?;
                result.train_seed = train.train.seed;
                result.final_loss = Some(t.final_loss);
                // The evaluated checkpoint: the cell's step, else the last one (the final policy).
                let point = match cell.train_step {
                    Some(step) => t.checkpoints.iter().find(|c| c.step == step),
                    None => t.checkpoints.last(),
                };
                if let Some(c) = point {
                    result.train_steps = Some(c.step);
                    result.train_samples = Some(c.samples);
                    result.train_epochs = Some(c.epochs);
                    result.train_wall_s = c.wall_s;
                    result.heldout_action_rmse = c.heldout.as_ref().map(|e| e.rmse);
                    result.heldout_hold_rmse = c.heldout.as_ref().map(|e| e.hold_rmse);
                }
                Some(match cell.train_step {
                    Some(step) => crate::policy::TrainConfig::snapshot_dir(&t.run_dir, step),
                    None => t.run_dir,
                })
            }
            _ => None,
        };
        tagged("evaluating");
        let mut policy = match &trained {
            Some(run_dir) => Some(
                crate::policy::load_policy_with(device, run_dir, eval.seed)
                    .map_err(|e| cell_err("loading the trained policy", &e))?,
            ),
            None => None,
        };
        let controller = match (cell.controller, policy.as_mut()) {
            (CellController::Policy, Some(p)) => crate::eval::EvalController::Policy(p.as_mut()),
            (CellController::Blind, Some(p)) => crate::eval::EvalController::Blind(p.as_mut()),
            (CellController::Operator, _) => crate::eval::EvalController::operator(),
            (CellController::Replay, _) => {
                let demo =
                    crate::demos::demo_path(demos_dir.as_deref().unwrap_or(Path::new(".")), 0);
                let model = eval
                    .scene
                    .robot_model()
                    .map_err(|e| cell_err("the replay's robot model", &e))?;
                let layout = crate::robot::JointLayout::action25(&model)
                    .map_err(|e| cell_err("the replay's action layout", &e))?;
                crate::eval::EvalController::Replay(
                    crate::control::ReplayController::load_actions(&demo, &layout)
                        .map_err(|e| cell_err("reading the demonstration to replay", &e))?,
                )
            }
            (c, None) => {
                return Err(cell_err(
                    "planning",
                    &format!("a {c:?} cell needs a trained policy and names none"),
                ))
            }
        };
        let config = crate::eval::EvalConfig {
            episodes: eval.episodes,
            steps: eval.steps,
            ..Default::default()
        };
        let steps = eval.steps;
        let s = crate::eval::evaluate_controller(
            controller,
            &eval.scene,
            cell.task,
            eval.view,
            eval.seed,
            &config,
            &dir.join(SweepDirs::CELL_EVAL),
            None,
            |episode, tick, stats| {
                if tick % 50 == 0 {
                    tagged(&format!(
                        "evaluating: episode {}, step {tick}/{steps}, {}/{} grasps",
                        episode + 1,
                        stats.successes,
                        stats.attempts
                    ));
                }
            },
        )
        .map_err(|e| cell_err("evaluation", &e))?;
        result.rounds = s.rounds;
        result.successes = s.successes;
        result.attempts = s.attempts;
        result.unresolved_attempts = s.unresolved_attempts;
        result.lifts = s.lifts;
        result.outcomes = s.outcomes.clone();
        result.mean_score = s.mean_score;
        result.score_sq_sum = s.episodes.iter().map(|e| e.score_sq_sum).sum();
        result.success_rate = s.success_rate;
        result.interval95 = s.interval95;
        result.episodes = s.episodes.len();
        result.policy_ms_mean = s.policy_ms_mean;
        result.eval_seed = eval.seed;
    }
    let bytes =
        serde_json::to_vec_pretty(&result).map_err(|e| ExperimentError::file(&result_path, e))?;
    crate::util::write_atomic(&result_path, &bytes)
        .map_err(|e| ExperimentError::file(&result_path, e))?;
    Ok(result)
}

/// Runs every unfinished cell on `jobs` workers (cells sharing a stage wait for it). A failing
/// cell does not stop the others; its error is returned beside the finished results. The cores of
/// the process-wide pool are split between the jobs: each cell's training and inference run on a
/// pool of `threads / jobs` workers (at least one), so one job uses every core and two jobs on two
/// cores use one each instead of four threads fighting for two.
pub fn run_all(
    plan: &Plan,
    dirs: &SweepDirs,
    device: ComputeDevice,
    jobs: usize,
    status: Status<'_>,
    on_done: &(dyn Fn(&CellResult) + Sync),
) -> Result<Vec<Result<CellResult, ExperimentError>>, ExperimentError> {
    // `jobs` OS threads take cells in index order; each cell's work runs on its own pool of
    // `threads / jobs` workers. (Not a rayon pool of `jobs` workers: a rayon worker that waits
    // for another pool runs its own pool's queued jobs meanwhile, so one job would start cells
    // while its first is still training.)
    let jobs = jobs.max(1);
    let per_job = (rayon::current_num_threads() / jobs).max(1);
    let next = std::sync::atomic::AtomicUsize::new(0);
    let results: Vec<std::sync::Mutex<Option<Result<CellResult, ExperimentError>>>> =
        (0..plan.cells.len())
            .map(|_| std::sync::Mutex::new(None))
            .collect();
    std::thread::scope(|scope| {
        for _ in 0..jobs.min(plan.cells.len().max(1)) {
            scope.spawn(|| loop {
                let i = next.fetch_add(1, Ordering::Relaxed);
                if i >= plan.cells.len() {
                    break;
                }
                let r =
                    crate::util::with_threads(per_job, || run_cell(plan, dirs, device, i, status))
                        .map_err(|e| ExperimentError::Sweep {
                            dir: dirs.root.display().to_string(),
                            message: e.to_string(),
                        })
                        .and_then(|r| r);
                match &r {
                    Ok(c) => on_done(c),
                    Err(e) => tracing::error!(cell = i, "{e}"),
                }
                *results[i].lock().unwrap_or_else(|e| e.into_inner()) = Some(r);
            });
        }
    });
    Ok(results
        .into_iter()
        .map(|m| {
            m.into_inner()
                .unwrap_or_else(|e| e.into_inner())
                .expect("every cell index is taken by one worker")
        })
        .collect())
}

/// The cell index of an array task: `--index`, else the scheduler's variables in order.
pub fn array_index(explicit: Option<usize>) -> Result<usize, ExperimentError> {
    if let Some(i) = explicit {
        return Ok(i);
    }
    for var in [
        "SLURM_ARRAY_TASK_ID",
        "JOB_COMPLETION_INDEX",
        "AWS_BATCH_JOB_ARRAY_INDEX",
        "BATCH_TASK_INDEX",
    ] {
        if let Ok(v) = std::env::var(var) {
            return v
                .trim()
                .parse()
                .map_err(|_| ExperimentError::Usage(format!("{var}='{v}' is not a cell index")));
        }
    }
    Err(ExperimentError::Usage(
        "no cell index: give --index or run as an array task (SLURM_ARRAY_TASK_ID, JOB_COMPLETION_INDEX, AWS_BATCH_JOB_ARRAY_INDEX or BATCH_TASK_INDEX)".into(),
    ))
}
