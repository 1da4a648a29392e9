//! Training: the reference's recipe (AdamW, cosine schedule with warm-up, EMA of the weights) on a
//! dataset of episodes, in a run directory that holds the resolved config, JSON-lines metrics and
//! checkpoints, and resumes from its last checkpoint with the same result as an uninterrupted run.
//!
//! Run directory:
//! - `train_config.json`, `policy/config.json`: the resolved configs.
//! - `metrics.jsonl`: one line per logged step (`step`, `loss`, `lr`, `ema_decay`, `samples`,
//!   `wall_s`: training seconds so far); sweeps append the offline action error of each
//!   evaluated checkpoint (`heldout_action_rmse`).
//! - `snapshots/step_NNNNNN/`: the EMA policy at each of `keep_steps` (a learning curve's points).
//! - `loss_curve.png`: the loss against step (log scale), redrawn when training stops.
//! - `checkpoint/`: the EMA policy (`model.mpk`, `config.json`, `normalizer.json`), the only one
//!   used for evaluation and deployment, and the training state (`train_model.mpk`,
//!   `optimizer.mpk`, `state.json`) for `--resume`. A checkpoint is written into a fresh directory
//!   and renamed into place, so an interrupted write leaves the previous one intact.

use crate::run_dir::{CheckpointDir, RunDir};
use std::io::Write;
use std::path::{Path, PathBuf};

use burn::module::{AutodiffModule, ModuleMapper, Param};
use burn::optim::{AdamWConfig, GradientsAccumulator, GradientsParams, Optimizer};
use burn::record::{BinFileRecorder, FullPrecisionSettings, Recorder};
use burn::tensor::backend::AutodiffBackend;
use burn::tensor::{ElementConversion, Tensor};
use serde::{Deserialize, Serialize};

use super::checkpoint::{io, write_json};
use super::ema::Ema;
use super::scheduler::cosine_with_warmup;
use crate::policy::PolicyError;
use crate::util::rng::Rng;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    pub steps: usize,
    pub batch_size: usize,
    pub lr: f64,
    pub warmup_steps: usize,
    pub beta1: f32,
    pub beta2: f32,
    pub weight_decay: f32,
    pub checkpoint_every: usize,
    pub log_every: usize,
    pub seed: u64,
    /// Data parallelism: each batch is split into this many shards whose losses and gradients are
    /// computed concurrently on the thread pool and summed in a fixed order. The result depends on
    /// the shard count, never on the thread count, so a seed trains the same on 1, 2 or 64 cores;
    /// 1 is the unsplit batch (what a GPU wants).
    pub shards: usize,
    /// Steps at which the EMA policy is also kept in `snapshots/step_NNNNNN/` (a learning curve's
    /// evaluation points from one run). The schedules still run over `steps`, so a snapshot at
    /// step 500 of a 6000-step run is that run's policy at step 500, not a 500-step training.
    pub keep_steps: Vec<usize>,
}

impl TrainConfig {
    /// The directory of the policy kept at `step` (see [`TrainConfig::keep_steps`]).
    pub fn snapshot_dir(run_dir: &Path, step: usize) -> PathBuf {
        RunDir(run_dir).snapshots().join(format!("step_{step:06}"))
    }

    /// The reference's AdamW (eps 1e-8) with this config's betas and weight decay.
    pub fn optimizer(&self) -> AdamWConfig {
        AdamWConfig::new()
            .with_beta_1(self.beta1)
            .with_beta_2(self.beta2)
            .with_epsilon(1e-8)
            .with_weight_decay(self.weight_decay)
    }
}

impl Default for TrainConfig {
    /// The reference's hyper-parameters (batch 64, lr 1e-4, 500 warm-up steps).
    fn default() -> Self {
        Self {
            steps: 1000,
            batch_size: 64,
            lr: 1e-4,
            warmup_steps: 500,
            beta1: 0.95,
            beta2: 0.999,
            weight_decay: 1e-6,
            checkpoint_every: 100,
            log_every: 10,
            seed: 0,
            shards: 2,
            keep_steps: Vec::new(),
        }
    }
}

/// What `train` reports at the end.
#[derive(Clone, Debug, Serialize)]
pub struct TrainSummary {
    pub steps: usize,
    pub resumed_from: usize,
    pub final_loss: f32,
    /// Wall-clock seconds of training over every resume (checkpoint writes included).
    pub wall_s: f64,
    pub run_dir: PathBuf,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
struct TrainState {
    step: usize,
    rng: Rng,
    loss: f32,
    /// Wall-clock seconds spent training so far, over every resume.
    #[serde(default)]
    wall_s: f64,
}

/// What the shared training loop needs from a method: its model, one batch's loss, and how its
/// deployed (EMA) model is saved and read back. iDP3, DP3 and DP all train through
/// [`run_training`], so the optimizer, schedules, EMA, metrics, checkpoints and `--resume` are
/// one code path.
pub trait TrainTask<B: AutodiffBackend>: Sync {
    type Model: AutodiffModule<B> + Clone + Send + Sync;
    /// A fresh model whose initial weights depend only on `seed`.
    fn init(&self, device: &B::Device, seed: u64) -> Result<Self::Model, PolicyError>;
    /// Re-applies what a weight record does not hold (frozen parameters) after a resume.
    fn prepare(&self, model: Self::Model) -> Self::Model {
        model
    }
    /// The loss of one batch of `size` samples drawn with `rng`.
    fn loss(
        &self,
        model: &Self::Model,
        size: usize,
        rng: &mut Rng,
        device: &B::Device,
    ) -> Tensor<B, 1>;
    /// Writes the deployed model (weights, configs, normalisers) into `dir`.
    fn save(
        &self,
        ema: &<Self::Model as AutodiffModule<B>>::InnerModule,
        dir: &Path,
    ) -> Result<(), PolicyError>;
    /// Reads back what [`TrainTask::save`] wrote, checking it was saved by this configuration.
    fn load(
        &self,
        dir: &Path,
        device: &B::Device,
    ) -> Result<<Self::Model as AutodiffModule<B>>::InnerModule, PolicyError>;
    /// The resolved policy config, written to `policy_config.json`.
    fn config_json(&self) -> serde_json::Value;
}

/// The training loop every method shares (see [`TrainTask`]).
pub fn run_training<B: AutodiffBackend, T: TrainTask<B>>(
    task: &T,
    tc: &TrainConfig,
    run_dir: &Path,
    resume: bool,
    device: &B::Device,
    mut progress: impl FnMut(usize, f32) -> bool,
) -> Result<TrainSummary, PolicyError> {
    if tc.batch_size == 0 || tc.steps == 0 {
        return Err(PolicyError::Config(
            "train: steps and batch_size must be positive".into(),
        ));
    }
    let ckpt = RunDir(run_dir).checkpoint();
    std::fs::create_dir_all(run_dir).map_err(|e| io(run_dir, e))?;
    let recorder = BinFileRecorder::<FullPrecisionSettings>::new();
    let mut optim = tc.optimizer().init::<B, T::Model>();

    let (mut model, mut ema, mut state) = if resume && CheckpointDir(&ckpt).state().exists() {
        let st: TrainState = serde_json::from_slice(
            &std::fs::read(CheckpointDir(&ckpt).state()).map_err(|e| io(&ckpt, e))?,
        )
        .map_err(|e| io(&CheckpointDir(&ckpt).state(), e))?;
        let ema_model = task.load(&ckpt, device)?;
        let model = burn::module::Module::load_file(
            task.init(device, tc.seed)?,
            CheckpointDir(&ckpt).train_model(),
            &recorder,
            device,
        )
        .map_err(|e| {
            io(
                &CheckpointDir(&ckpt).train_model().with_extension("bin"),
                format!("{e:?}"),
            )
        })?;
        let record = recorder
            .load(CheckpointDir(&ckpt).optimizer(), device)
            .map_err(|e| {
                io(
                    &CheckpointDir(&ckpt).optimizer().with_extension("bin"),
                    format!("{e:?}"),
                )
            })?;
        optim = optim.load_record(record);
        (task.prepare(model), Ema::new(ema_model), st)
    } else {
        let model = task.init(device, tc.seed)?;
        let ema = Ema::new(model.valid());
        (
            model,
            ema,
            TrainState {
                step: 0,
                rng: Rng::derive(tc.seed, "train"),
                loss: f32::NAN,
                wall_s: 0.0,
            },
        )
    };
    let resumed_from = state.step;
    write_json(&RunDir(run_dir).train_config(), tc)?;
    write_json(&RunDir(run_dir).policy_config(), &task.config_json())?;
    let metrics_path = RunDir(run_dir).metrics();
    truncate_metrics(&metrics_path, state.step)?;
    let mut metrics = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&metrics_path)
        .map_err(|e| io(&metrics_path, e))?;

    let mut last = std::time::Instant::now();
    while state.step < tc.steps {
        let (value, grads) = sharded_step(
            &model,
            tc.batch_size,
            tc.shards,
            &mut state.rng,
            |m, samples, rng| task.loss(m, samples.len(), rng, device),
        );
        if !value.is_finite() {
            return Err(PolicyError::Config(format!(
                "train: the loss is {value} at step {}",
                state.step + 1
            )));
        }
        let lr = tc.lr * cosine_with_warmup(state.step, tc.warmup_steps, tc.steps);
        model = optim.step(lr, model, grads);
        state.step += 1;
        state.loss = value;
        let decay = ema.update(&model.valid(), state.step);
        state.wall_s += last.elapsed().as_secs_f64();
        last = std::time::Instant::now();
        if state.step % tc.log_every.max(1) == 0
            || state.step == tc.steps
            || tc.keep_steps.contains(&state.step)
        {
            writeln!(
                metrics,
                "{}",
                serde_json::json!({
                    "step": state.step, "loss": value, "lr": lr, "ema_decay": decay,
                    "samples": state.step * tc.batch_size, "wall_s": state.wall_s,
                })
            )
            .map_err(|e| io(&metrics_path, e))?;
            metrics.flush().map_err(|e| io(&metrics_path, e))?;
        }
        if tc.keep_steps.contains(&state.step) {
            let snap = TrainConfig::snapshot_dir(run_dir, state.step);
            let tmp = snap.with_extension("partial");
            let _ = std::fs::remove_dir_all(&tmp);
            let parent = RunDir(run_dir).snapshots();
            std::fs::create_dir_all(&parent).map_err(|e| io(&parent, e))?;
            task.save(&ema.model, &tmp)?;
            let _ = std::fs::remove_dir_all(&snap);
            std::fs::rename(&tmp, &snap).map_err(|e| io(&snap, e))?;
        }
        if state.step % tc.checkpoint_every.max(1) == 0 || state.step == tc.steps {
            write_checkpoint(task, &ckpt, &model, &ema.model, &optim, &state, &recorder)?;
        }
        if !progress(state.step, value) {
            break;
        }
    }
    write_loss_curve(&metrics_path, &RunDir(run_dir).loss_curve())?;
    Ok(TrainSummary {
        steps: state.step,
        resumed_from,
        final_loss: state.loss,
        wall_s: state.wall_s,
        run_dir: run_dir.to_path_buf(),
    })
}

/// A module's trainable parameters as new autodiff leaves (same parameter ids, values and frozen
/// flags), so each shard records its own graph: two shards never share a node.
struct FreshLeaves;

impl<B: AutodiffBackend> ModuleMapper<B> for FreshLeaves {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<B, D>>) -> Param<Tensor<B, D>> {
        let (id, tensor, mapper) = param.consume();
        let trainable = tensor.is_require_grad();
        let leaf = tensor.detach();
        Param::from_mapped_value(
            id,
            if trainable { leaf.require_grad() } else { leaf },
            mapper,
        )
    }
}

/// The loss value and gradients of one training step on a batch of `batch` samples, split into
/// `shards` shards run concurrently on the current thread pool (see [`TrainConfig::shards`]).
/// `loss(model, samples, rng)` is the mean loss of the batch's samples `samples`; each shard's is
/// weighted by its share of the batch, so the summed gradient is the whole batch's. Shard `k`
/// draws from its own generator derived from one draw of `rng`, and the gradients are summed in
/// shard order: the result depends on `shards`, never on the thread count. With one shard this
/// is exactly the unsplit step, drawing from `rng` directly.
pub fn sharded_step<B, M>(
    model: &M,
    batch: usize,
    shards: usize,
    rng: &mut Rng,
    loss: impl Fn(&M, std::ops::Range<usize>, &mut Rng) -> Tensor<B, 1> + Sync,
) -> (f32, GradientsParams)
where
    B: AutodiffBackend,
    M: AutodiffModule<B> + Clone + Send + Sync,
{
    let shards = shards.clamp(1, batch.max(1));
    if shards == 1 {
        let l = loss(model, 0..batch, rng);
        let value: f32 = l.clone().into_scalar().elem();
        return (value, GradientsParams::from_grads(l.backward(), model));
    }
    let seed = rng.next_u64();
    let (base, extra) = (batch / shards, batch % shards);
    let start = |k: usize| k * base + k.min(extra);
    let shard = |k: usize| {
        let samples = start(k)..start(k + 1);
        let weight = samples.len() as f64 / batch as f64;
        let shard_model = model.clone().map(&mut FreshLeaves);
        let mut shard_rng = Rng::derive(seed, &format!("shard-{k}"));
        let l = loss(&shard_model, samples, &mut shard_rng);
        let value: f32 = l.clone().into_scalar().elem();
        let grads = GradientsParams::from_grads(l.mul_scalar(weight).backward(), &shard_model);
        (value * weight as f32, grads)
    };
    // Shards are never tasks of one shared rayon pool: a rayon worker waiting inside a backend
    // kernel may run another queued task on its stack, and burn's autodiff holds its graph locks
    // across kernels, so a stolen shard could wait on a lock its own thread holds. Each shard is
    // started from its own OS thread into its own pool (`shard_pool`), whose workers only ever
    // hold that shard's kernels. With one worker in the caller's pool (`--threads 1`, or a sweep
    // job's share), the shards run one after another.
    let threads = rayon::current_num_threads();
    let parts: Vec<(f32, GradientsParams)> = if threads <= 1 {
        (0..shards).map(shard).collect()
    } else {
        // Each shard's kernels run on its own share of the workers: shards that all fan their
        // GEMMs out over the whole pool would put shards x threads threads on the cores.
        let share = (threads / shards).max(1);
        let in_share = move |k: usize| match shard_pool(k, share) {
            Some(pool) => pool.install(|| shard(k)),
            None => shard(k),
        };
        std::thread::scope(|scope| {
            let handles: Vec<_> = (1..shards)
                .map(|k| scope.spawn(move || in_share(k)))
                .collect();
            let mut parts = vec![in_share(0)];
            parts.extend(
                handles
                    .into_iter()
                    .map(|h| h.join().unwrap_or_else(|e| std::panic::resume_unwind(e))),
            );
            parts
        })
    };
    let mut sum = GradientsAccumulator::<M>::new();
    let mut value = 0.0f32;
    for (v, g) in parts {
        value += v;
        sum.accumulate(model, g);
    }
    (value, sum.grads())
}

/// The worker pool of shard `k` when each shard gets `workers` workers, built once and kept: a
/// pool built per step starts fresh threads, whose new allocator arenas page-fault the step's
/// buffers in again every time (measured: DP3's step 13 % slower). `None` if the OS refuses threads.
fn shard_pool(k: usize, workers: usize) -> Option<std::sync::Arc<rayon::ThreadPool>> {
    type Pools = std::collections::HashMap<(usize, usize), std::sync::Arc<rayon::ThreadPool>>;
    static POOLS: std::sync::OnceLock<std::sync::Mutex<Pools>> = std::sync::OnceLock::new();
    let mut pools = POOLS
        .get_or_init(Default::default)
        .lock()
        .unwrap_or_else(|e| e.into_inner());
    if let Some(pool) = pools.get(&(k, workers)) {
        return Some(pool.clone());
    }
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(workers)
        .thread_name(move |i| format!("shard-{k}-{i}"))
        .build()
        .ok()?;
    let pool = std::sync::Arc::new(pool);
    pools.insert((k, workers), pool.clone());
    Some(pool)
}

/// Draws `loss_curve.png` (log-scale loss against step) from the metrics file, so a run shows
/// its training at a glance.
pub fn write_loss_curve(metrics: &Path, png: &Path) -> Result<(), PolicyError> {
    let text = std::fs::read_to_string(metrics).map_err(|e| io(metrics, e))?;
    let points: Vec<(f64, f64)> = text
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter_map(|v| Some((v["step"].as_f64()?, v["loss"].as_f64()?)))
        .collect();
    use crate::util::chart::{line_chart, Axes, Series};
    let axes = Axes {
        title: "training loss",
        x: "optimizer step",
        y: "loss (log scale)",
        log_y: true,
    };
    let series = [Series {
        points: &points,
        color: [200, 40, 40],
        label: None,
    }];
    let img = line_chart(640, 400, &axes, &series).map_err(|e| io(png, e))?;
    crate::sensor::output::write_rgb_png(png, 640, 400, &img).map_err(|e| io(png, e))
}

/// Drops metric lines past `step` (a resumed run rewrites them), atomically.
fn truncate_metrics(path: &Path, step: usize) -> Result<(), PolicyError> {
    let Ok(text) = std::fs::read_to_string(path) else {
        return Ok(());
    };
    let kept: String = text
        .lines()
        .filter(|l| {
            serde_json::from_str::<serde_json::Value>(l)
                .ok()
                .and_then(|v| v["step"].as_u64())
                .is_some_and(|s| s as usize <= step)
        })
        .map(|l| format!("{l}\n"))
        .collect();
    crate::util::write_atomic(path, kept.as_bytes()).map_err(|e| io(path, e))
}

fn write_checkpoint<B: AutodiffBackend, T: TrainTask<B>, O: Optimizer<T::Model, B>>(
    task: &T,
    dir: &Path,
    model: &T::Model,
    ema: &<T::Model as AutodiffModule<B>>::InnerModule,
    optim: &O,
    state: &TrainState,
    recorder: &BinFileRecorder<FullPrecisionSettings>,
) -> Result<(), PolicyError> {
    let parent = dir.parent().unwrap_or(Path::new("."));
    let tmp = parent.join(".checkpoint-partial");
    let _ = std::fs::remove_dir_all(&tmp);
    task.save(ema, &tmp)?;
    burn::module::Module::save_file(model.clone(), CheckpointDir(&tmp).train_model(), recorder)
        .map_err(|e| io(&tmp, e))?;
    recorder
        .record(optim.to_record(), CheckpointDir(&tmp).optimizer())
        .map_err(|e| io(&tmp, e))?;
    write_json(&CheckpointDir(&tmp).state(), state)?;
    let old = parent.join(".checkpoint-old");
    let _ = std::fs::remove_dir_all(&old);
    if dir.exists() {
        std::fs::rename(dir, &old).map_err(|e| io(dir, e))?;
    }
    std::fs::rename(&tmp, dir).map_err(|e| io(dir, e))?;
    let _ = std::fs::remove_dir_all(&old);
    Ok(())
}
