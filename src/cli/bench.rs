//! `idp3 bench sim|render|policy`: the library's benchmarks (`idp3::bench`), printed as JSON or text.

use std::path::PathBuf;

use anyhow::Result;
use clap::{Args, Subcommand};
use serde_json::Value;

use idp3::policy::{ComputeDevice, Method};
use idp3::sim::SimConfig;

use super::{load_scene, policy_config, sim_config, ProfileArg};

#[derive(Subcommand)]
pub(crate) enum BenchCmd {
    /// Physics speed and tracking on the lab scene; with Python's `mujoco`, MuJoCo on the same work.
    Sim(BenchSimArgs),
    /// Ray-casting and point-cloud speed; with Python's `open3d` or `embreex`, Embree on the same rays.
    Render(BenchRenderArgs),
    /// iDP3 training and inference speed on CPU; with Python's `torch`, PyTorch on the same network.
    Policy(BenchPolicyArgs),
}

#[derive(Args)]
pub(crate) struct BenchSimArgs {
    #[arg(long)]
    scene: Option<PathBuf>,
    /// Simulated seconds per repetition.
    #[arg(long, default_value_t = 10.0)]
    seconds: f64,
    /// Repetitions; the median speed is reported.
    #[arg(long, default_value_t = 3)]
    reps: usize,
    /// Physics steps per 1/15 s control period (default 16: a 4.17 ms step).
    #[arg(long)]
    substeps: Option<u32>,
    /// Reassemble the arms' mass matrices every N physics steps (default 1: every step, exact;
    /// larger reuses them in between, an approximation).
    #[arg(long, default_value_t = 1)]
    mass_matrix_period: u32,
    /// Skip the MuJoCo peer.
    #[arg(long)]
    no_peer: bool,
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
pub(crate) struct BenchRenderArgs {
    #[arg(long)]
    scene: Option<PathBuf>,
    /// Repetitions; the best is reported.
    #[arg(long, default_value_t = 5)]
    reps: usize,
    /// Skip the Embree peer.
    #[arg(long)]
    no_peer: bool,
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
pub(crate) struct BenchPolicyArgs {
    /// The policy to measure.
    #[arg(long, value_enum, default_value_t = Method::Idp3)]
    method: Method,
    /// The published sizes or the CPU profile (`dp3`: DP3's published sizes).
    #[arg(long, value_enum, default_value_t = ProfileArg::Cpu)]
    profile: ProfileArg,
    /// Training batch size.
    #[arg(long, default_value_t = 32)]
    batch: usize,
    /// Timed iterations (the median is reported).
    #[arg(long, default_value_t = 3)]
    iters: usize,
    /// The compute device: `cpu`, or `cuda` / `wgpu` in a build with that feature (the PyTorch
    /// peer runs on the same kind: CUDA for either GPU backend).
    #[arg(long, value_enum, default_value_t = ComputeDevice::Cpu)]
    device: ComputeDevice,
    #[arg(long)]
    no_peer: bool,
    #[arg(long)]
    json: bool,
}

/// A number of a report, NaN when it is missing.
fn num(v: &Value, key: &str) -> f64 {
    v.get(key).and_then(Value::as_f64).unwrap_or(f64::NAN)
}

/// Why a peer did not run, as its report entry says.
fn reason<'a>(out: &'a Value, peer: &str) -> &'a str {
    out[peer]["reason"].as_str().unwrap_or("--no-peer")
}

pub(crate) fn cmd_bench_sim(a: BenchSimArgs) -> Result<()> {
    let (scene, model) = load_scene(a.scene.as_deref())?;
    let config = SimConfig {
        mass_matrix_period: a.mass_matrix_period,
        ..sim_config(a.substeps)
    };
    let json = a.json;
    let out = idp3::bench::sim::benchmark(
        &scene,
        &model,
        &config,
        a.reps,
        a.seconds,
        !a.no_peer,
        |line| {
            if !json {
                eprintln!("{line}");
            }
        },
    )?;
    if json {
        println!("{}", serde_json::to_string_pretty(&out)?);
        return Ok(());
    }
    println!(
        "rapier  {:>8.0} steps/s  {:>5.1}x real time  arm tracking {:.5} rad",
        num(&out, "steps_per_s"),
        num(&out, "realtime_factor"),
        num(&out, "tracking_rms_rad")
    );
    match out.get("mujoco_steps_per_s").and_then(Value::as_f64) {
        Some(mj) => println!(
            "mujoco  {:>8.0} steps/s  {:>5.1}x real time  arm tracking {:.5} rad  at {:.3} ms  (rapier/mujoco real-time {:.2})",
            mj,
            num(&out, "mujoco_realtime_factor"),
            num(&out, "mujoco_tracking_rms_rad"),
            num(&out, "mujoco_dt_s") * 1e3,
            num(&out, "mujoco_realtime_ratio")
        ),
        None => println!("mujoco  not run: {}", reason(&out, "mujoco")),
    }
    Ok(())
}

pub(crate) fn cmd_bench_render(a: BenchRenderArgs) -> Result<()> {
    let (scene, model) = load_scene(a.scene.as_deref())?;
    let out = idp3::bench::render::benchmark(&scene, model, a.reps, !a.no_peer)?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&out)?);
        return Ok(());
    }
    let ours = num(&out, "rays_per_s_per_core");
    println!(
        "ray casting  {:.2} Mrays/s per core ({:.2} on {} threads), {}x{}, {} primitives",
        ours / 1e6,
        num(&out, "rays_per_s_all_threads") / 1e6,
        out["threads"],
        out["width"],
        out["height"],
        out["primitives"]
    );
    // Pairs of (mode, clouds per second per core).
    for pair in out["cloud_hz_per_core_by_mode"]
        .as_array()
        .into_iter()
        .flatten()
    {
        println!(
            "ego cloud    {:.1} clouds/s per core at {} (4096 points, whole pipeline)",
            pair[1].as_f64().unwrap_or(f64::NAN),
            pair[0].as_str().unwrap_or("?")
        );
    }
    println!(
        "world cloud  {:.1} clouds/s per core (DP3: third person, qvga, crop, FPS to 1024; FPS {:.2} ms from {} points)",
        num(&out, "world_cloud_hz_per_core"),
        num(&out, "fps_ms"),
        out["fps_input_points"]
    );
    match out
        .get("embree_rays_per_s_per_core")
        .and_then(Value::as_f64)
    {
        Some(e) => println!(
            "embree       {:.2} Mrays/s per core ({}), ratio {:.2}",
            e / 1e6,
            out["embree"]["backend"].as_str().unwrap_or("?"),
            ours / e
        ),
        None => println!("embree       not run: {}", reason(&out, "embree")),
    }
    Ok(())
}

pub(crate) fn cmd_bench_policy(a: BenchPolicyArgs) -> Result<()> {
    let cfg = policy_config(None, a.method, a.profile)?;
    let name = match a.profile {
        ProfileArg::Paper => "paper",
        ProfileArg::Cpu => "cpu",
        ProfileArg::Dp3 => "dp3",
    };
    let json = a.json;
    if !json {
        eprintln!(
            "burn ({}): {} training batch {} and inference, {name} profile",
            a.device.name(),
            cfg.method().name(),
            a.batch
        );
    }
    let out = idp3::bench::policy::benchmark(
        &cfg,
        name,
        a.device,
        a.batch,
        a.iters,
        !a.no_peer,
        |line| {
            if !json {
                eprintln!("{line}");
            }
        },
    )?;
    if json {
        println!("{}", serde_json::to_string_pretty(&out)?);
        return Ok(());
    }
    let (train, infer) = (num(&out, "train_samples_per_s"), num(&out, "infer_ms"));
    let on = if a.device == ComputeDevice::Cpu {
        format!(
            "on {} threads; {:.2} train samples/s on 1 ({:.2}x)",
            out["threads"],
            num(&out, "train_samples_per_s_1_thread"),
            num(&out, "train_thread_scaling")
        )
    } else {
        format!("on {}", a.device.name())
    };
    println!(
        "burn    {train:>8.2} train samples/s   {infer:>8.1} ms inference ({:.1} ms with the frame cache) {on}",
        num(&out, "infer_cached_ms"),
    );
    match (
        out.get("torch_train_samples_per_s").and_then(Value::as_f64),
        out.get("torch_infer_ms").and_then(Value::as_f64),
    ) {
        (Some(tt), Some(ti)) => println!(
            "torch   {tt:>8.2} train samples/s   {ti:>8.1} ms inference   (burn/torch: training {:.2}, inference speed {:.2})",
            train / tt,
            ti / infer
        ),
        _ => println!("torch   not run: {}", reason(&out, "torch")),
    }
    let flops = &out["flops"];
    let cpu = &out["cpu"];
    if cpu.is_null() {
        println!(
            "flops   {:.0} MFLOP per training sample: {:.1} GFLOP/s",
            num(flops, "train_flops") / 1e6,
            num(&out, "train_gflops")
        );
        return Ok(());
    }
    println!(
        "flops   {:.0} MFLOP per training sample (encoder {:.0} M MACs, U-Net {:.0} M MACs per sample): {:.1} GFLOP/s, {:.1} % of the {:.0} GFLOP/s peak of {} cores ({}; {})",
        num(flops, "train_flops") / 1e6,
        num(flops, "encoder_macs") / 1e6,
        num(flops, "unet_macs") / 1e6,
        num(&out, "train_gflops"),
        100.0 * num(&out, "train_peak_fraction"),
        num(&out, "train_gflops") / num(&out, "train_peak_fraction"),
        out["threads"],
        cpu["model"].as_str().unwrap_or("?"),
        cpu["basis"].as_str().unwrap_or("?")
    );
    Ok(())
}
