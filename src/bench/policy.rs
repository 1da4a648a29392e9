//! `idp3 bench policy`: training throughput and inference latency of iDP3, DP3 or the image
//! Diffusion Policy on any compute device this build has (burn's CPU backend, or CUDA / wgpu
//! behind their features), and PyTorch (`bench/torch_peer.py`) on the same network, shapes and
//! device kind in the same run.

use std::path::Path;
use std::time::Instant;

use burn::backend::{Autodiff, Flex};
use burn::module::AutodiffModule;
use burn::optim::Optimizer;
use burn::tensor::backend::{AutodiffBackend, Backend};
use burn::tensor::{Tensor, TensorData};
use serde::Serialize;

use crate::policy::common::diffusion::{diffusion_loss, sample_chunk};
use crate::policy::dp::{DpConfig, DpModel, DpPolicy};
use crate::policy::flops::{self, SampleFlops};
use crate::policy::idp3::Idp3Policy;
use crate::policy::idp3::{Idp3Config, Idp3Model};
use crate::policy::Normalizer;
use crate::policy::PolicyConfig;
use crate::policy::TrainConfig;
use crate::policy::{ComputeDevice, Observation, Policy};
use crate::util::machine::CpuPeak;
use crate::util::rng::Rng;

use super::{median, peer_f64, peer_unavailable, BenchError, PeerDir};

/// The PyTorch peer, embedded so the benchmark works from any directory.
pub const TORCH_PEER: &str = include_str!("../../bench/torch_peer.py");

#[derive(Clone, Debug, Serialize)]
pub struct PolicyBench {
    pub profile: String,
    /// The compute device the figures ran on (`cpu`, `cuda`, `wgpu`).
    pub device: ComputeDevice,
    pub params: usize,
    pub train_batch: usize,
    /// Worker threads the training and inference figures ran on (`--threads`, default every core;
    /// on a GPU the host threads that launch its kernels).
    pub threads: usize,
    /// Shards each training batch is split into (`TrainConfig::shards`, what `idp3 train` runs).
    pub train_shards: usize,
    /// Training samples per second (median step), AdamW step included, on `threads` threads.
    pub train_samples_per_s: f64,
    /// The same on one thread: `train_samples_per_s` over this is what the extra cores give (CPU
    /// only: on a GPU the host threads do not do the arithmetic).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub train_samples_per_s_1_thread: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub train_thread_scaling: Option<f64>,
    pub train_s_per_batch: f64,
    /// One action chunk at batch 1: two frames encoded plus the denoising steps (the peer's work).
    pub infer_ms: f64,
    /// The same through the policy as evaluation and deployment run it (with the previous
    /// frame's features cached where the method allows: not DP under the reference's
    /// augmentation, which draws and encodes every frame again).
    pub infer_cached_ms: f64,
    pub inference_steps: usize,
    /// FLOPs of one training sample, counted from the network's layers (`policy::flops`).
    pub flops: SampleFlops,
    /// Training arithmetic rate: `flops.train_flops` x samples per second, GFLOP/s.
    pub train_gflops: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub train_gflops_1_thread: Option<f64>,
    /// The machine's estimated FP32 peak (`util::machine`; CPU only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub cpu: Option<CpuPeak>,
    /// `train_gflops` over the peak of `threads` cores (CPU only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub train_peak_fraction: Option<f64>,
    /// `train_gflops_1_thread` over one core's peak (CPU only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub train_peak_fraction_1_thread: Option<f64>,
}

fn random(n: usize, lo: f64, hi: f64, rng: &mut Rng) -> Vec<f32> {
    (0..n).map(|_| rng.range(lo, hi) as f32).collect()
}

/// iDP3 or DP3 (one network family, [`Idp3Model`]) on backend `B`: a training step on a random
/// batch of clouds and states (encoder, U-Net, epsilon loss, AdamW), then batch-1 inference with
/// two frames encoded (`infer_ms`, the peer's work) and through `Idp3Policy` as evaluation runs it
/// (`infer_cached_ms`).
pub fn run<B: AutodiffBackend>(
    profile: &str,
    cfg: &Idp3Config,
    train_batch: usize,
    iters: usize,
    on: Device<B>,
) -> Result<PolicyBench, BenchError> {
    cfg.validate()?;
    let device = on.device.clone();
    let mut rng = Rng::new(0);
    let b = train_batch.max(1);
    let points = Tensor::<B, 4>::from_data(
        TensorData::new(
            random(
                b * cfg.n_obs_steps * cfg.num_points * 3,
                -0.5,
                0.5,
                &mut rng,
            ),
            [b, cfg.n_obs_steps, cfg.num_points, 3],
        ),
        &device,
    );
    let state = Tensor::<B, 3>::from_data(
        TensorData::new(
            random(b * cfg.n_obs_steps * cfg.state_dim, -1.0, 1.0, &mut rng),
            [b, cfg.n_obs_steps, cfg.state_dim],
        ),
        &device,
    );
    let actions = Tensor::<B, 3>::from_data(
        TensorData::new(
            random(b * cfg.horizon * cfg.action_dim, -1.0, 1.0, &mut rng),
            [b, cfg.horizon, cfg.action_dim],
        ),
        &device,
    );
    let params = burn::module::Module::num_params(&Idp3Model::<B>::new(cfg, &device));
    let sched = cfg.scheduler();
    let train_s = train_step_s_by_threads(&on, &mut rng, |rng| {
        median_training_step_s(
            Idp3Model::<B>::new(cfg, &device),
            &device,
            b,
            iters,
            rng,
            |model, s, rng| {
                let n = s.len();
                let cond = model.global_cond(
                    points.clone().narrow(0, s.start, n),
                    state.clone().narrow(0, s.start, n),
                );
                diffusion_loss(
                    &model.unet,
                    &sched,
                    cond,
                    actions.clone().narrow(0, s.start, n),
                    rng,
                )
            },
        )
    })?;

    let infer_model = Idp3Model::<B::InnerBackend>::new(cfg, &device);
    let mut policy = Idp3Policy::new(
        infer_model,
        cfg.clone(),
        Normalizer::identity(cfg.action_dim),
        device.clone(),
        0,
    )?;
    let frames: Vec<Observation> = (0..iters.max(1) + 2)
        .map(|_| Observation::random(cfg.num_points, cfg.state_dim, &mut rng))
        .collect();
    let cached = cached_chunk_ms(&mut policy, &frames, cfg.n_obs_steps)?;
    let mut uncached = Vec::new();
    // Two frames encoded and the denoising loop, as the peer does.
    for f in frames.iter().skip(1) {
        let t = Instant::now();
        let n = f.points.len();
        let two: Vec<f32> = f
            .points
            .iter()
            .flatten()
            .copied()
            .chain(f.points.iter().flatten().copied())
            .collect();
        let pts =
            Tensor::<B::InnerBackend, 4>::from_data(TensorData::new(two, [1, 2, n, 3]), &device);
        let st = Tensor::<B::InnerBackend, 3>::from_data(
            TensorData::new(
                [f.state.clone(), f.state.clone()].concat(),
                [1, 2, cfg.state_dim],
            ),
            &device,
        );
        let cond = policy.model.global_cond(pts, st);
        let x = sample_chunk(
            &policy.model.unet,
            &sched,
            cfg.inference_steps,
            cond,
            cfg.horizon,
            cfg.action_dim,
            &mut rng,
        );
        std::hint::black_box(x.into_data());
        uncached.push(t.elapsed().as_secs_f64() * 1e3);
    }
    Ok(PolicyBench::new(
        profile,
        on.kind,
        params,
        b,
        train_s,
        InferenceMs {
            uncached,
            cached,
            steps: cfg.inference_steps,
        },
        flops::idp3(cfg),
    ))
}

/// The device a benchmark runs on: its kind (for the report and the peer) and burn's handle.
pub struct Device<B: Backend> {
    pub kind: ComputeDevice,
    pub device: B::Device,
}

/// Median training-step seconds on the whole pool and, on the CPU, on one thread: `measure` runs
/// once inside a one-worker pool, then on the caller's pool, each from the same random stream.
/// On a GPU the host threads only launch kernels, so there is no one-thread figure.
fn train_step_s_by_threads<B: Backend>(
    on: &Device<B>,
    rng: &mut Rng,
    measure: impl Fn(&mut Rng) -> Result<f64, BenchError> + Sync,
) -> Result<TrainSeconds, BenchError> {
    let threads = rayon::current_num_threads();
    let cpu = on.kind == ComputeDevice::Cpu;
    let mut one_rng = rng.clone();
    let one = match cpu && threads > 1 {
        true => Some(crate::util::with_threads(1, || measure(&mut one_rng))??),
        false => None,
    };
    let all = measure(rng)?;
    // One thread is the whole pool when the pool has one.
    let one = cpu.then(|| one.unwrap_or(all));
    Ok(TrainSeconds { threads, all, one })
}

/// Milliseconds per action chunk without and with the frame cache, over `steps` denoising steps.
struct InferenceMs {
    uncached: Vec<f64>,
    cached: Vec<f64>,
    steps: usize,
}

/// Median seconds per training step on `threads` workers and (CPU only) on one.
struct TrainSeconds {
    threads: usize,
    all: f64,
    one: Option<f64>,
}

/// Median seconds of one training step (loss and backward in the training's shards, then AdamW)
/// over `iters` timed steps after an untimed warm-up step: the step `idp3 train` runs
/// ([`crate::policy::common::trainer::sharded_step`] with the default shard count). Each step
/// ends with the device drained, so a GPU's queued kernels are inside the time they belong to.
fn median_training_step_s<B: AutodiffBackend, M: AutodiffModule<B> + Clone + Send + Sync>(
    mut model: M,
    device: &B::Device,
    batch: usize,
    iters: usize,
    rng: &mut Rng,
    loss: impl Fn(&M, std::ops::Range<usize>, &mut Rng) -> Tensor<B, 1> + Sync,
) -> Result<f64, BenchError> {
    let tc = TrainConfig::default();
    let mut optim = tc.optimizer().init();
    let mut times = Vec::new();
    for i in 0..=iters.max(1) {
        let t = Instant::now();
        let (_, grads) =
            crate::policy::common::trainer::sharded_step(&model, batch, tc.shards, rng, &loss);
        model = optim.step(1e-4, model, grads);
        B::sync(device).map_err(|source| BenchError::Device {
            device: B::name(device),
            source,
        })?;
        if i > 0 {
            times.push(t.elapsed().as_secs_f64());
        }
    }
    Ok(median(times))
}

/// Milliseconds per action chunk with the previous frame's features cached (what evaluation and
/// deployment run), one per frame after the first (which includes one-time set-up). Each frame
/// starts a fresh episode: the untimed calls fill the history, the timed one encodes only its new
/// frame.
fn cached_chunk_ms(
    policy: &mut dyn Policy,
    frames: &[Observation],
    n_obs_steps: usize,
) -> Result<Vec<f64>, crate::policy::PolicyError> {
    let mut ms = Vec::new();
    for (i, f) in frames.iter().enumerate() {
        policy.reset();
        for _ in 1..n_obs_steps {
            std::hint::black_box(policy.act(f)?);
        }
        let t = Instant::now();
        std::hint::black_box(policy.act(f)?);
        if i > 0 {
            ms.push(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    Ok(ms)
}

impl PolicyBench {
    fn new(
        profile: &str,
        device: ComputeDevice,
        params: usize,
        batch: usize,
        train_s: TrainSeconds,
        infer: InferenceMs,
        flops: SampleFlops,
    ) -> Self {
        // The CPU's peak is the yardstick only where the CPU does the arithmetic.
        let cpu = (device == ComputeDevice::Cpu).then(CpuPeak::detect);
        let rate = batch as f64 / train_s.all;
        let rate_1 = train_s.one.map(|one| batch as f64 / one);
        let gflops = |samples_per_s: f64| samples_per_s * flops.train_flops as f64 / 1e9;
        Self {
            profile: profile.to_string(),
            device,
            params,
            train_batch: batch,
            threads: train_s.threads,
            train_shards: TrainConfig::default().shards,
            train_samples_per_s: rate,
            train_samples_per_s_1_thread: rate_1,
            train_thread_scaling: train_s.one.map(|one| one / train_s.all),
            train_s_per_batch: train_s.all,
            infer_ms: median(infer.uncached),
            infer_cached_ms: median(infer.cached),
            inference_steps: infer.steps,
            flops,
            train_gflops: gflops(rate),
            train_gflops_1_thread: rate_1.map(gflops),
            train_peak_fraction: cpu
                .as_ref()
                .map(|c| gflops(rate) / c.peak_gflops(train_s.threads)),
            train_peak_fraction_1_thread: cpu
                .as_ref()
                .zip(rate_1)
                .map(|(c, r)| gflops(r) / c.peak_gflops(1)),
            cpu,
        }
    }
}

/// Runs the PyTorch peer on the same config and device kind (`cuda` for either GPU backend: the
/// peer has no wgpu). `Ok(None)` when Python or torch is missing.
pub fn run_torch_peer(
    cfg: &PolicyConfig,
    device: ComputeDevice,
    train_batch: usize,
    iters: usize,
    work_dir: &Path,
) -> Result<Option<serde_json::Value>, String> {
    std::fs::create_dir_all(work_dir)
        .map_err(|e| format!("cannot create {}: {e}", work_dir.display()))?;
    let config = work_dir.join("policy_config.json");
    // The method's own config; the peer tells the image policy apart by `"policy": "dp"`.
    let mut json = match cfg {
        PolicyConfig::Idp3(c) | PolicyConfig::Dp3(c) => serde_json::to_value(c),
        PolicyConfig::Dp(c) => serde_json::to_value(c),
    }
    .map_err(|e| e.to_string())?;
    json["policy"] = serde_json::json!(match cfg {
        PolicyConfig::Dp(_) => "dp",
        _ => "idp3",
    });
    std::fs::write(
        &config,
        serde_json::to_vec(&json).map_err(|e| e.to_string())?,
    )
    .map_err(|e| format!("cannot write {}: {e}", config.display()))?;
    let script = work_dir.join("torch_peer.py");
    std::fs::write(&script, TORCH_PEER)
        .map_err(|e| format!("cannot write {}: {e}", script.display()))?;
    let (batch, iters) = (train_batch.to_string(), iters.max(1).to_string());
    // The peer gets as many threads as burn's pool has.
    let threads = rayon::current_num_threads().to_string();
    let torch_device = match device {
        ComputeDevice::Cpu => "cpu",
        ComputeDevice::Cuda | ComputeDevice::Wgpu => "cuda",
    };
    let args: [&std::ffi::OsStr; 12] = [
        "--config".as_ref(),
        config.as_os_str(),
        "--device".as_ref(),
        torch_device.as_ref(),
        "--threads".as_ref(),
        threads.as_ref(),
        "--train-batch".as_ref(),
        batch.as_ref(),
        "--train-iters".as_ref(),
        iters.as_ref(),
        "--infer-iters".as_ref(),
        iters.as_ref(),
    ];
    super::run_python_peer(&script, &args, "PyTorch")
}

/// The image Diffusion Policy on the same protocol as [`run`]: a training step on a batch of
/// random crops and states (ResNet18-GN encoder, U-Net, epsilon loss, AdamW), then batch-1
/// inference with two frames encoded (`infer_ms`, the peer's work) and through `DpPolicy` as
/// evaluation runs it (`infer_cached_ms`).
pub fn run_dp<B: AutodiffBackend>(
    profile: &str,
    cfg: &DpConfig,
    train_batch: usize,
    iters: usize,
    on: Device<B>,
) -> Result<PolicyBench, BenchError> {
    cfg.validate()?;
    let device = on.device.clone();
    let mut rng = Rng::new(0);
    let b = train_batch.max(1);
    let (frames, crop) = (b * cfg.n_obs_steps, cfg.input_size());
    let images = |n: usize, rng: &mut Rng| {
        TensorData::new(
            random(n * 3 * crop * crop, -2.0, 2.0, rng),
            [n, 3, crop, crop],
        )
    };
    let states = |n: usize, rng: &mut Rng| {
        TensorData::new(
            random(n * cfg.state_dim, -1.0, 1.0, rng),
            [n, cfg.state_dim],
        )
    };
    let train_images = Tensor::<B, 4>::from_data(images(frames, &mut rng), &device);
    let train_state = Tensor::<B, 2>::from_data(states(frames, &mut rng), &device);
    let actions = Tensor::<B, 3>::from_data(
        TensorData::new(
            random(b * cfg.horizon * cfg.action_dim, -1.0, 1.0, &mut rng),
            [b, cfg.horizon, cfg.action_dim],
        ),
        &device,
    );
    let params = burn::module::Module::num_params(&DpModel::<B>::new_seeded(cfg, &device, 0));
    let sched = cfg.scheduler();
    let train_s = train_step_s_by_threads(&on, &mut rng, |rng| {
        let model = DpModel::<B>::new_seeded(cfg, &device, 0);
        median_training_step_s(model, &device, b, iters, rng, |model, s, rng| {
            let (n, obs) = (s.len(), cfg.n_obs_steps);
            let cond = model
                .encode_frames(
                    train_images.clone().narrow(0, s.start * obs, n * obs),
                    train_state.clone().narrow(0, s.start * obs, n * obs),
                )
                .reshape([n, cfg.global_cond_dim()]);
            diffusion_loss(
                &model.unet,
                &sched,
                cond,
                actions.clone().narrow(0, s.start, n),
                rng,
            )
        })
    })?;

    let infer_model = DpModel::<B::InnerBackend>::new_seeded(cfg, &device, 0);
    let mut uncached = Vec::new();
    for _ in 0..iters.max(1) + 1 {
        // The random frames are drawn before the clock starts: only the policy's work is timed.
        let (frame_images, frame_states) = (
            images(cfg.n_obs_steps, &mut rng),
            states(cfg.n_obs_steps, &mut rng),
        );
        let t = Instant::now();
        let cond = infer_model
            .encode_frames(
                Tensor::from_data(frame_images, &device),
                Tensor::from_data(frame_states, &device),
            )
            .reshape([1, cfg.global_cond_dim()]);
        let x = sample_chunk(
            &infer_model.unet,
            &sched,
            cfg.inference_steps,
            cond,
            cfg.horizon,
            cfg.action_dim,
            &mut rng,
        );
        std::hint::black_box(x.into_data());
        uncached.push(t.elapsed().as_secs_f64() * 1e3);
    }
    uncached.remove(0); // the first call includes one-time set-up
    let mut policy = DpPolicy::new(
        infer_model,
        cfg.clone(),
        Normalizer::identity(cfg.action_dim),
        Normalizer::identity(cfg.state_dim),
        device.clone(),
        0,
    )?;
    let frames: Vec<Observation> = (0..iters.max(1) + 1)
        .map(|_| Observation::random_image(cfg.image_size as u32, cfg.state_dim, &mut rng))
        .collect();
    let cached = cached_chunk_ms(&mut policy, &frames, cfg.n_obs_steps)?;
    Ok(PolicyBench::new(
        profile,
        on.kind,
        params,
        b,
        train_s,
        InferenceMs {
            uncached,
            cached,
            steps: cfg.inference_steps,
        },
        flops::dp(cfg),
    ))
}

/// [`run`] or [`run_dp`] for `cfg` on backend `B`'s default device of kind `kind`.
fn bench_on<B: AutodiffBackend>(
    cfg: &PolicyConfig,
    profile: &str,
    kind: ComputeDevice,
    train_batch: usize,
    iters: usize,
) -> Result<PolicyBench, BenchError> {
    let on = Device::<B> {
        kind,
        device: Default::default(),
    };
    match cfg {
        PolicyConfig::Idp3(c) | PolicyConfig::Dp3(c) => run(profile, c, train_batch, iters, on),
        PolicyConfig::Dp(c) => run_dp(profile, c, train_batch, iters, on),
    }
}

/// `idp3 bench policy`: [`run`] (or [`run_dp`]) for `cfg` on `device` and, with `peer`, PyTorch on the same
/// network and shapes: its rates, whether its parameter count equals ours, and the ratios
/// (above 1: burn is faster). `profile` names the sizes in the report; `log` hears what runs.
pub fn benchmark(
    cfg: &PolicyConfig,
    profile: &str,
    device: ComputeDevice,
    train_batch: usize,
    iters: usize,
    peer: bool,
    mut log: impl FnMut(&str),
) -> Result<serde_json::Value, BenchError> {
    device.check()?;
    let bench = match device {
        #[cfg(feature = "cuda")]
        ComputeDevice::Cuda => {
            bench_on::<Autodiff<burn::backend::Cuda>>(cfg, profile, device, train_batch, iters)
        }
        #[cfg(feature = "wgpu")]
        ComputeDevice::Wgpu => {
            bench_on::<Autodiff<burn::backend::Wgpu>>(cfg, profile, device, train_batch, iters)
        }
        // `check` refused the devices this build lacks.
        _ => bench_on::<Autodiff<Flex>>(cfg, profile, ComputeDevice::Cpu, train_batch, iters),
    }?;
    let mut out = serde_json::to_value(&bench)?;
    out["benchmark"] = serde_json::json!("policy");
    out["method"] = serde_json::json!(cfg.method().name());
    if !peer {
        return Ok(out);
    }
    log("running the PyTorch peer");
    let dir = PeerDir::new("policy")?;
    match run_torch_peer(cfg, device, train_batch, iters, dir.path()) {
        Ok(Some(peer)) => {
            let tt = peer_f64(&peer, "torch_train_samples_per_s");
            let ti = peer_f64(&peer, "torch_infer_ms");
            // The peer builds the same network: its parameter count must equal ours.
            let peer_params: Option<u64> = ["params_encoder", "params_state_mlp", "params_unet"]
                .iter()
                .map(|k| peer.get(*k).and_then(|v| v.as_u64()))
                .sum();
            out["params_match_peer"] = serde_json::json!(peer_params == Some(bench.params as u64));
            out["torch_train_samples_per_s"] = serde_json::json!(tt);
            out["torch_infer_ms"] = serde_json::json!(ti);
            out["train_ratio"] = serde_json::json!(bench.train_samples_per_s / tt);
            out["infer_ratio"] = serde_json::json!(ti / bench.infer_ms);
            // The peer's rate on the same counted FLOPs and the same peak.
            let torch_gflops = tt * bench.flops.train_flops as f64 / 1e9;
            out["torch_train_gflops"] = serde_json::json!(torch_gflops);
            if let Some(cpu) = &bench.cpu {
                out["torch_train_peak_fraction"] =
                    serde_json::json!(torch_gflops / cpu.peak_gflops(bench.threads));
            }
            out["torch"] = peer;
        }
        Ok(None) => {
            out["torch"] = peer_unavailable("python3 with torch was not found (pip install torch)")
        }
        Err(e) => out["torch"] = peer_unavailable(&e),
    }
    Ok(out)
}
