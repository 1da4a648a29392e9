//! The `idp3` command-line tool. A thin layer: it parses arguments, calls the library and prints.

mod sweep_cli;

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::{Args, Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};

use idp3::bench::sim::{reaching_run, run_mujoco_peer, SimReport};
use idp3::policy::{ComputeDevice, Method, PolicyConfig, Profile};
use idp3::robot::RobotModel;
use idp3::scene::Scene;
use idp3::sensor::{L515Mode, NoiseConfig, View};
use idp3::sim::task::TaskKind;
use idp3::sim::SimConfig;

#[derive(Parser)]
#[command(
    name = "idp3",
    version,
    about = "Simulation-first harness for generalizable humanoid manipulation with 3D diffusion policies"
)]
struct Cli {
    /// Worker threads for training, inference and sweeps (default: one per available core).
    #[arg(long, global = true)]
    threads: Option<usize>,
    #[command(subcommand)]
    command: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Run a scene headless with the robot following a contact-free reaching trajectory.
    Sim(SimArgs),
    /// Render one frame of a scene: depth, RGB, labels and point clouds as PNG and PLY files.
    Render(RenderArgs),
    /// Benchmarks that print JSON.
    #[command(subcommand)]
    Bench(BenchCmd),
    /// Policy tools.
    #[command(subcommand)]
    Policy(PolicyCmd),
    /// Train a policy (iDP3, DP3 or DP) on a zarr store or MCAP demonstrations into a run directory.
    Train(TrainArgs),
    /// Generate synthetic demonstrations with the scripted teleoperator, one MCAP file each.
    Demos(DemosArgs),
    /// Evaluate a trained policy closed-loop in the simulator (the paper's protocol).
    Eval(EvalArgs),
    /// Convert recordings to other formats.
    #[command(subcommand)]
    Export(ExportCmd),
    /// Run an experiment grid (demonstrations, training, evaluation, the paper's table), locally
    /// or as a Slurm job array; default: the embedded quick grid.
    Sweep(sweep_cli::SweepArgs),
    /// Run a trained policy on the simulated or the real GR1 through the safety layer and
    /// watchdog (`--dry-run`: read state and print the commands instead of sending them).
    Deploy(DeployArgs),
}

#[derive(Args)]
struct DeployArgs {
    #[arg(long, value_enum)]
    backend: idp3::deploy::BackendKind,
    /// A run directory from `idp3 train` (its `checkpoint/`) or a checkpoint directory.
    #[arg(long)]
    checkpoint: PathBuf,
    /// Deploy configuration (TOML); default: the embedded one (`idp3::deploy::DEFAULT_CONFIG`).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Policy control ticks after the start-up ramp.
    #[arg(long, default_value_t = 1000)]
    steps: u64,
    /// Connect and read, print the commands, send nothing.
    #[arg(long)]
    dry_run: bool,
    /// Record the run as an MCAP episode (the format `idp3 demos` writes).
    #[arg(long)]
    record: Option<PathBuf>,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct EvalArgs {
    /// A run directory from `idp3 train` (its `checkpoint/`) or a checkpoint directory; needed by
    /// `--controller policy` and `blind`.
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    /// What drives the robot: `policy` (the trained one), `operator` (the scripted operator: the
    /// positive control, with the same scene sampling, safety layer, monitors and episode
    /// length), `blind` (the policy with its camera frozen at each episode's first frame: the
    /// negative control), or `replay=FILE.mcap` (open-loop replay of a recording's actions).
    #[arg(long, default_value = "policy", value_parser = parse_eval_controller)]
    controller: EvalControllerArg,
    #[arg(long, value_enum, default_value_t = TaskKind::PickPlace)]
    task: TaskKind,
    /// Scene file (TOML); default: the embedded lab scene.
    #[arg(long)]
    scene: Option<PathBuf>,
    /// The camera the policy sees through.
    #[arg(long, value_enum, default_value_t = View::Ego)]
    view: View,
    #[arg(long, default_value_t = 3)]
    episodes: usize,
    /// Action steps per episode (the paper: 1000).
    #[arg(long, default_value_t = 1000)]
    steps: u64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Evaluation settings as TOML (an `EvalConfig`: camera mode, noise, `[sim]` physics and
    /// `[sim.grasp]`, e.g. `enabled = false` for friction-only grasps); the flags above override
    /// episodes and steps.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Output directory (default: RUN_DIR/eval-TASK-SCENE-sSEED).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Also record every episode as OUT/episode_NNN.mcap (opens in Foxglove or Rerun).
    #[arg(long)]
    record: bool,
    /// Inference device: `cpu` (burn flex); `cuda` and `wgpu` need builds with those features.
    #[arg(long = "device", alias = "backend", value_enum, default_value_t = ComputeDevice::Cpu)]
    device: ComputeDevice,
    /// With `--controller operator`: the person it plays, `human` (the demonstrations' default)
    /// or `clean`.
    #[arg(long, value_enum)]
    operator: Option<OperatorPresetArg>,
    #[arg(long)]
    json: bool,
}

/// The scripted operator's preset (see `idp3::teleop::operator::OperatorPreset`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
enum OperatorPresetArg {
    Human,
    Clean,
}

impl From<OperatorPresetArg> for idp3::teleop::operator::OperatorPreset {
    fn from(p: OperatorPresetArg) -> Self {
        match p {
            OperatorPresetArg::Human => Self::Human,
            OperatorPresetArg::Clean => Self::Clean,
        }
    }
}

#[derive(Clone, Debug, PartialEq, Eq)]
enum EvalControllerArg {
    Policy,
    Operator,
    Blind,
    Replay(PathBuf),
}

fn parse_eval_controller(s: &str) -> Result<EvalControllerArg, String> {
    match s {
        "policy" => Ok(EvalControllerArg::Policy),
        "operator" => Ok(EvalControllerArg::Operator),
        "blind" => Ok(EvalControllerArg::Blind),
        _ => match s.strip_prefix("replay=") {
            Some(f) if !f.is_empty() => Ok(EvalControllerArg::Replay(PathBuf::from(f))),
            _ => Err(format!(
                "`{s}`: expected policy, operator, blind or replay=FILE.mcap"
            )),
        },
    }
}

#[derive(Subcommand)]
enum ExportCmd {
    /// A directory of MCAP demonstrations to iDP3's zarr layout (Blosc zstd), readable by the
    /// reference Python training code.
    Zarr(ExportZarrArgs),
}

#[derive(Args)]
struct ExportZarrArgs {
    /// Directory of `*.mcap` demonstrations.
    dir: PathBuf,
    #[arg(long)]
    out: PathBuf,
    /// Which recorded cloud becomes `data/point_cloud`: the egocentric one (iDP3), the
    /// third-person camera's, or DP3's world-frame one.
    #[arg(long, value_enum, default_value_t = CloudArg::Ego)]
    cloud: CloudArg,
    /// Leave out `data/img`.
    #[arg(long)]
    no_img: bool,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum CloudArg {
    Ego,
    Third,
    World,
}

#[derive(Args)]
struct DemosArgs {
    #[arg(long, value_enum, default_value_t = TaskKind::PickPlace)]
    task: TaskKind,
    /// Scene file (TOML); default: the embedded lab scene.
    #[arg(long)]
    scene: Option<PathBuf>,
    /// Which view is recorded besides the egocentric cloud (third adds the third-person clouds).
    #[arg(long, value_enum, default_value_t = View::Ego)]
    view: View,
    /// Number of demonstrations (each 20 successful rounds unless --rounds says otherwise).
    #[arg(long, default_value_t = 1)]
    demos: usize,
    /// Successful rounds per demonstration (the paper: 20).
    #[arg(long, default_value_t = 20)]
    rounds: u32,
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Configuration file (TOML, the `DemoConfig` fields) overriding the defaults.
    #[arg(long)]
    config: Option<PathBuf>,
    /// The person the scripted operator plays: `human` (the default: varied pace and approach,
    /// depth misjudged by centimetres and corrected from the delayed view, hesitations,
    /// hand-tracking noise) or `clean` (one fixed script, for debugging); replaces the config
    /// file's `[operator]`.
    #[arg(long, value_enum)]
    operator: Option<OperatorPresetArg>,
    /// Print a JSON summary.
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct SimArgs {
    /// Scene file (TOML); default: the embedded lab scene.
    #[arg(long)]
    scene: Option<PathBuf>,
    /// Simulated seconds.
    #[arg(long, default_value_t = 10.0)]
    seconds: f64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Physics steps per 1/15 s control period (default 16: a 4.17 ms step).
    #[arg(long)]
    substeps: Option<u32>,
    /// Print JSON instead of text.
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct RenderArgs {
    #[arg(long)]
    scene: Option<PathBuf>,
    /// Which camera: the robot's head camera or the scene's third-person camera.
    #[arg(long, value_enum, default_value_t = View::Ego)]
    view: View,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// L515 depth mode.
    #[arg(long, value_enum, default_value_t = ModeArg::Vga)]
    mode: ModeArg,
    /// Noise model: the L515 defaults, iDP3's settings (0.05 m minimum distance), or none.
    #[arg(long, value_enum, default_value_t = NoiseArg::Idp3)]
    noise: NoiseArg,
    /// Intrinsics calibration file (TOML: width height fx fy cx cy) overriding the mode's nominal ones.
    #[arg(long)]
    calibration: Option<PathBuf>,
    /// Output directory.
    #[arg(long)]
    out: PathBuf,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum ModeArg {
    Xga,
    Vga,
    Qvga,
}

impl From<ModeArg> for L515Mode {
    fn from(m: ModeArg) -> Self {
        match m {
            ModeArg::Xga => L515Mode::Xga,
            ModeArg::Vga => L515Mode::Vga,
            ModeArg::Qvga => L515Mode::Qvga,
        }
    }
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum NoiseArg {
    L515,
    Idp3,
    None,
}

impl From<NoiseArg> for NoiseConfig {
    fn from(n: NoiseArg) -> Self {
        match n {
            NoiseArg::L515 => NoiseConfig::default(),
            NoiseArg::Idp3 => NoiseConfig::idp3(),
            NoiseArg::None => NoiseConfig::zero(),
        }
    }
}

#[derive(Subcommand)]
enum BenchCmd {
    /// Physics speed and tracking on the lab scene; with Python's `mujoco`, MuJoCo on the same work.
    Sim(BenchSimArgs),
    /// Ray-casting and point-cloud speed; with Python's `open3d` or `embreex`, Embree on the same rays.
    Render(BenchRenderArgs),
    /// iDP3 training and inference speed on CPU; with Python's `torch`, PyTorch on the same network.
    Policy(BenchPolicyArgs),
}

#[derive(Args)]
struct BenchSimArgs {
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
    /// Skip the MuJoCo peer.
    #[arg(long)]
    no_peer: bool,
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct TrainArgs {
    /// Policy config (TOML, or JSON when it ends in `.json`): a tagged `PolicyConfig`
    /// (`type = "idp3" | "dp3" | "dp"` and that method's fields) or a plain `Idp3Config`;
    /// default: `--method` at `--profile`.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Method when no config is given.
    #[arg(long, value_enum, default_value_t = Method::Idp3)]
    method: Method,
    #[arg(long, value_enum, default_value_t = ProfileArg::Cpu)]
    profile: ProfileArg,
    /// Training store in the iDP3 zarr layout (data/state, data/action, data/point_cloud,
    /// meta/episode_ends; data/img for the image policy).
    #[arg(long, required_unless_present = "demos", conflicts_with = "demos")]
    data: Option<PathBuf>,
    /// A directory of MCAP demonstrations instead of a zarr store (the method picks the cloud
    /// or image it needs).
    #[arg(long)]
    demos: Option<PathBuf>,
    /// Run directory (configs, metrics.jsonl, checkpoint/).
    #[arg(long)]
    out: PathBuf,
    /// Optimizer steps (default: the training config's).
    #[arg(long)]
    steps: Option<usize>,
    #[arg(long)]
    batch_size: Option<usize>,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Continue from the run directory's last checkpoint.
    #[arg(long)]
    resume: bool,
    /// Device: `cpu` (burn flex); `cuda` and `wgpu` need builds with those features.
    #[arg(long = "device", alias = "backend", value_enum, default_value_t = ComputeDevice::Cpu)]
    device: ComputeDevice,
}

#[derive(Subcommand)]
enum PolicyCmd {
    /// Parameter count of each module of a policy (any method).
    Describe(DescribeArgs),
}

#[derive(Args)]
struct DescribeArgs {
    /// A policy config (tagged `PolicyConfig` or plain `Idp3Config`, TOML or JSON); default:
    /// `--method` at `--profile`.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Method when no config is given.
    #[arg(long, value_enum, default_value_t = Method::Idp3)]
    method: Method,
    /// Built-in profile when no config is given: the published sizes or the CPU profile.
    #[arg(long, value_enum, default_value_t = ProfileArg::Paper)]
    profile: ProfileArg,
    #[arg(long)]
    json: bool,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum ProfileArg {
    /// The published sizes.
    Paper,
    /// Scaled down to train in minutes on two cores.
    Cpu,
    /// DP3's network (MLP encoder, U-Net [512, 1024, 2048], horizon 4); for `train` and
    /// `describe` the same as `--method dp3 --profile paper`.
    Dp3,
}

#[derive(Args)]
struct BenchPolicyArgs {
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
    #[arg(long)]
    no_peer: bool,
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct BenchRenderArgs {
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

/// The policy of a run directory on the chosen inference device.
fn load_eval_policy(
    run_dir: &Path,
    device: ComputeDevice,
    seed: u64,
) -> Result<Box<dyn idp3::policy::Policy>> {
    let ckpt = idp3::policy::factory::checkpoint_dir(run_dir);
    idp3::policy::load_policy_with(device, &ckpt, seed)
        .with_context(|| format!("cannot load the policy from {}", ckpt.display()))
}

fn load_scene(path: Option<&Path>) -> Result<(Scene, RobotModel)> {
    let scene = match path {
        Some(p) => Scene::load(p)?,
        None => Scene::lab(),
    };
    let model = scene.robot_model()?;
    Ok((scene, model))
}

fn sim_config(substeps: Option<u32>) -> SimConfig {
    let mut c = SimConfig::default();
    if let Some(n) = substeps {
        c.substeps = n;
    }
    c
}

fn progress_bar(total: u64, quiet: bool) -> ProgressBar {
    if quiet {
        return ProgressBar::hidden();
    }
    let pb = ProgressBar::new(total);
    pb.set_style(
        ProgressStyle::with_template(
            "{spinner} [{elapsed_precise}] {bar:40} {pos}/{len} ticks {msg}",
        )
        .expect("valid template"),
    );
    pb
}

fn print_sim_report(r: &SimReport) {
    println!("scene               {}", r.scene);
    println!("sim seconds         {:.2}", r.sim_seconds);
    println!("wall seconds        {:.3}", r.wall_seconds);
    println!("real-time factor    {:.1}x", r.realtime_factor);
    println!(
        "physics step        {:.3} ms ({} steps, {:.0} steps/s, {} solver iteration)",
        r.physics_step_s * 1e3,
        r.steps,
        r.steps_per_s,
        r.solver_iterations
    );
    println!(
        "mean contacts       {:.2} (robot-environment {:.2})",
        r.mean_contacts, r.mean_robot_contacts
    );
    println!(
        "tracking RMS (arms) {:.5} rad (worst {} {:.5})",
        r.tracking_rms_rad, r.tracking_worst_joint, r.tracking_worst_rms_rad
    );
    println!(
        "tracking RMS hands  {:.5} rad, waist/head {:.5} rad",
        r.hand_tracking_rms_rad, r.trunk_tracking_rms_rad
    );
    for (name, d) in &r.object_displacement_m {
        println!("{name:<19} moved {:.2} mm", d * 1e3);
    }
}

fn cmd_sim(a: SimArgs) -> Result<()> {
    let (scene, model) = load_scene(a.scene.as_deref())?;
    if !(a.seconds > 0.0 && a.seconds.is_finite()) {
        anyhow::bail!("--seconds must be a positive number, got {}", a.seconds);
    }
    let config = sim_config(a.substeps);
    let ticks = (a.seconds / config.control_period).round() as u64;
    let pb = progress_bar(ticks, a.json);
    let (report, _) = reaching_run(&scene, model, config, a.seed, a.seconds, |i, _| {
        pb.set_position(i)
    })?;
    pb.finish_and_clear();
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print_sim_report(&report);
    }
    Ok(())
}

fn cmd_render(a: RenderArgs) -> Result<()> {
    let (scene, model) = load_scene(a.scene.as_deref())?;
    let intrinsics = match &a.calibration {
        Some(p) => Some(idp3::sensor::Intrinsics::load(p)?),
        None => None,
    };
    let shot = idp3::sensor::snapshot::Snapshot {
        view: a.view,
        mode: a.mode.into(),
        intrinsics,
        noise: a.noise.into(),
        seed: a.seed,
    };
    let files = idp3::sensor::snapshot::render_snapshot(&scene, model, &shot, &a.out)?;
    for f in files {
        println!("{}", f.display());
    }
    Ok(())
}

fn cmd_bench_render(a: BenchRenderArgs) -> Result<()> {
    let (scene, model) = load_scene(a.scene.as_deref())?;
    let (bench, sim) = idp3::bench::render::run(&scene, model, a.reps)?;
    let mut out = serde_json::to_value(&bench)?;
    out["benchmark"] = serde_json::json!("render");
    if !a.no_peer {
        let dir = std::env::temp_dir().join(format!("idp3-bench-render-{}", std::process::id()));
        match idp3::bench::render::run_embree_peer(&sim, &dir, a.reps) {
            Ok(Some(peer)) => {
                let theirs = peer
                    .get("rays_per_s_per_core")
                    .and_then(|v| v.as_f64())
                    .unwrap_or(f64::NAN);
                out["embree_rays_per_s_per_core"] = serde_json::json!(theirs);
                out["embree_ratio"] = serde_json::json!(bench.rays_per_s_per_core / theirs);
                out["embree"] = peer;
            }
            Ok(None) => {
                out["embree"] = serde_json::json!({"available": false, "reason": "python3 with open3d or embreex was not found (pip install open3d embreex)"})
            }
            Err(e) => out["embree"] = serde_json::json!({"available": false, "reason": e}),
        }
        if std::env::var_os("IDP3_KEEP_BENCH_DIR").is_none() {
            let _ = std::fs::remove_dir_all(&dir);
        }
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        println!(
            "ray casting  {:.2} Mrays/s per core ({:.2} on {} threads), {}x{}, {} primitives",
            bench.rays_per_s_per_core / 1e6,
            bench.rays_per_s_all_threads / 1e6,
            bench.threads,
            bench.width,
            bench.height,
            bench.primitives
        );
        for (mode, hz) in &bench.cloud_hz_per_core_by_mode {
            println!(
                "ego cloud    {hz:.1} clouds/s per core at {mode} (4096 points, whole pipeline)"
            );
        }
        println!(
            "world cloud  {:.1} clouds/s per core (DP3: third person, qvga, crop, FPS to 1024; FPS {:.2} ms from {} points)",
            bench.world_cloud_hz_per_core, bench.fps_ms, bench.fps_input_points
        );
        match out
            .get("embree_rays_per_s_per_core")
            .and_then(|v| v.as_f64())
        {
            Some(e) => println!(
                "embree       {:.2} Mrays/s per core ({}), ratio {:.2}",
                e / 1e6,
                out["embree"]["backend"].as_str().unwrap_or("?"),
                bench.rays_per_s_per_core / e
            ),
            None => println!(
                "embree       not run: {}",
                out["embree"]["reason"].as_str().unwrap_or("--no-peer")
            ),
        }
    }
    Ok(())
}

fn cmd_bench_policy(a: BenchPolicyArgs) -> Result<()> {
    let cfg = policy_config(None, a.method, a.profile)?;
    let name = match a.profile {
        ProfileArg::Paper => "paper",
        ProfileArg::Cpu => "cpu",
        ProfileArg::Dp3 => "dp3",
    };
    if !a.json {
        eprintln!(
            "burn (flex): {} training batch {} and inference, {name} profile",
            cfg.method().name(),
            a.batch
        );
    }
    let bench = match &cfg {
        PolicyConfig::Idp3(c) | PolicyConfig::Dp3(c) => {
            idp3::bench::policy::run(name, c, a.batch, a.iters)
        }
        PolicyConfig::Dp(c) => idp3::bench::policy::run_dp(name, c, a.batch, a.iters),
    }
    .map_err(|e| anyhow::anyhow!(e))?;
    let mut out = serde_json::to_value(&bench)?;
    out["benchmark"] = serde_json::json!("policy");
    out["method"] = serde_json::json!(cfg.method().name());
    if !a.no_peer {
        if !a.json {
            eprintln!("running the PyTorch peer");
        }
        let dir = std::env::temp_dir().join(format!("idp3-bench-policy-{}", std::process::id()));
        match idp3::bench::policy::run_torch_peer(&cfg, a.batch, a.iters, &dir) {
            Ok(Some(peer)) => {
                let tt = peer
                    .get("torch_train_samples_per_s")
                    .and_then(|v| v.as_f64())
                    .unwrap_or(f64::NAN);
                let ti = peer
                    .get("torch_infer_ms")
                    .and_then(|v| v.as_f64())
                    .unwrap_or(f64::NAN);
                // The peer builds the same network: its parameter count must equal ours.
                let peer_params: Option<u64> =
                    ["params_encoder", "params_state_mlp", "params_unet"]
                        .iter()
                        .map(|k| peer.get(*k).and_then(|v| v.as_u64()))
                        .sum();
                out["params_match_peer"] =
                    serde_json::json!(peer_params == Some(bench.params as u64));
                out["torch_train_samples_per_s"] = serde_json::json!(tt);
                out["torch_infer_ms"] = serde_json::json!(ti);
                // Above 1 means burn is faster.
                out["train_ratio"] = serde_json::json!(bench.train_samples_per_s / tt);
                out["infer_ratio"] = serde_json::json!(ti / bench.infer_ms);
                // The peer's rate on the same counted FLOPs and the same peak.
                let torch_gflops = tt * bench.flops.train_flops as f64 / 1e9;
                out["torch_train_gflops"] = serde_json::json!(torch_gflops);
                out["torch_train_peak_fraction"] =
                    serde_json::json!(torch_gflops / bench.cpu.peak_gflops(bench.threads));
                out["torch"] = peer;
            }
            Ok(None) => {
                out["torch"] = serde_json::json!({"available": false, "reason": "python3 with torch was not found (pip install torch)"})
            }
            Err(e) => out["torch"] = serde_json::json!({"available": false, "reason": e}),
        }
        let _ = std::fs::remove_dir_all(&dir);
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        println!("burn    {:>8.2} train samples/s   {:>8.1} ms inference ({:.1} ms with the frame cache) on {} threads; {:.2} train samples/s on 1 ({:.2}x)", bench.train_samples_per_s, bench.infer_ms, bench.infer_cached_ms, bench.threads, bench.train_samples_per_s_1_thread, bench.train_thread_scaling);
        match (out.get("torch_train_samples_per_s").and_then(|v| v.as_f64()), out.get("torch_infer_ms").and_then(|v| v.as_f64())) {
            (Some(tt), Some(ti)) => println!("torch   {tt:>8.2} train samples/s   {ti:>8.1} ms inference   (burn/torch: training {:.2}, inference speed {:.2})", bench.train_samples_per_s / tt, ti / bench.infer_ms),
            _ => println!("torch   not run: {}", out["torch"]["reason"].as_str().unwrap_or("--no-peer")),
        }
        println!("flops   {:.0} MFLOP per training sample (encoder {:.0} M MACs, U-Net {:.0} M MACs per sample): {:.1} GFLOP/s, {:.1} % of the {:.0} GFLOP/s peak of {} cores ({}; {})", bench.flops.train_flops as f64 / 1e6, bench.flops.encoder_macs as f64 / 1e6, bench.flops.unet_macs as f64 / 1e6, bench.train_gflops, 100.0 * bench.train_peak_fraction, bench.cpu.peak_gflops(bench.threads), bench.threads, bench.cpu.model, bench.cpu.basis);
    }
    Ok(())
}

/// The tagged config from a file, or the method at the profile (`--profile dp3` is DP3's paper
/// sizes, whatever the method).
fn policy_config(
    config: Option<&Path>,
    method: Method,
    profile: ProfileArg,
) -> Result<PolicyConfig> {
    let cfg = match config {
        Some(p) => PolicyConfig::load(p)?,
        None => match profile {
            ProfileArg::Paper => PolicyConfig::profile(method, Profile::Paper),
            ProfileArg::Cpu => PolicyConfig::profile(method, Profile::Cpu),
            ProfileArg::Dp3 => PolicyConfig::profile(Method::Dp3, Profile::Paper),
        },
    };
    cfg.validate()?;
    Ok(cfg)
}

fn cmd_train(a: TrainArgs) -> Result<()> {
    use idp3::policy::TrainConfig;
    let cfg = policy_config(a.config.as_deref(), a.method, a.profile)?;
    a.device.check()?;
    let data = match (&a.data, &a.demos) {
        (Some(zarr), _) => idp3::data::read_episodes(zarr)?,
        (None, Some(dir)) => {
            let ds = idp3::record::Dataset::load(dir)?;
            idp3::data::episode_data_from_dataset(&ds, &cfg.inputs())?
        }
        (None, None) => anyhow::bail!("give --data ZARR or --demos DIR"),
    };
    let mut tc = TrainConfig {
        seed: a.seed,
        ..TrainConfig::default()
    };
    if let Some(s) = a.steps {
        tc.steps = s;
    }
    if let Some(b) = a.batch_size {
        tc.batch_size = b;
    }
    let pb = ProgressBar::new(tc.steps as u64);
    pb.set_style(
        ProgressStyle::with_template(
            "{spinner} [{elapsed_precise}] {bar:40} {pos}/{len} steps {per_sec} {msg}",
        )
        .expect("valid template"),
    );
    let progress = |step: usize, loss: f32| {
        pb.set_position(step as u64);
        pb.set_message(format!("loss {loss:.4}"));
        true
    };
    let summary =
        idp3::policy::train_policy_with(a.device, &cfg, &tc, &data, &a.out, a.resume, progress)?;
    pb.finish_and_clear();
    println!("{}", serde_json::to_string_pretty(&summary)?);
    Ok(())
}

fn cmd_policy_describe(a: DescribeArgs) -> Result<()> {
    let cfg = policy_config(a.config.as_deref(), a.method, a.profile)?;
    let out = cfg.describe();
    if a.json {
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        println!("policy         {:>12}", cfg.method().name());
        for (key, label) in [
            ("point_encoder", "point encoder"),
            ("state_mlp", "state MLP"),
            ("image_encoder", "image encoder"),
            ("encoder", "encoder"),
            ("unet", "U-Net"),
            ("total", "total"),
        ] {
            if let Some(n) = out.get(key).and_then(|v| v.as_u64()) {
                println!("{label:<14} {n:>12}");
            }
        }
    }
    Ok(())
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).expect("finite"));
    v[v.len() / 2]
}

fn cmd_bench_sim(a: BenchSimArgs) -> Result<()> {
    let (scene, model) = load_scene(a.scene.as_deref())?;
    let config = sim_config(a.substeps);
    let reps = a.reps.max(1);
    let mut reports = Vec::new();
    let mut trace = None;
    for rep in 0..reps {
        if !a.json {
            eprintln!("rapier repetition {}/{reps}", rep + 1);
        }
        let (r, t) = reaching_run(
            &scene,
            model.clone(),
            config.clone(),
            0,
            a.seconds,
            |_, _| {},
        )?;
        reports.push(r);
        trace = Some(t);
    }
    let trace = trace.expect("at least one repetition");
    let steps_per_s = median(reports.iter().map(|r| r.steps_per_s).collect());
    let last = reports.last().expect("one report").clone();
    let mut out = serde_json::json!({
        "benchmark": "sim",
        "scene": scene.name,
        "physics_step_s": last.physics_step_s,
        "sim_seconds": last.sim_seconds,
        "reps": reps,
        "steps_per_s": steps_per_s,
        "steps_per_s_all": reports.iter().map(|r| r.steps_per_s).collect::<Vec<_>>(),
        "realtime_factor": steps_per_s * last.physics_step_s,
        "tracking_rms_rad": last.tracking_rms_rad,
        "tracking_worst_joint": last.tracking_worst_joint,
        "hand_tracking_rms_rad": last.hand_tracking_rms_rad,
        "mean_contacts": last.mean_contacts,
        "mean_robot_contacts": last.mean_robot_contacts,
    });
    if !a.no_peer {
        let dir = std::env::temp_dir().join(format!("idp3-bench-sim-{}", std::process::id()));
        std::fs::create_dir_all(&dir)?;
        let urdf_path = match &scene.robot {
            Some(p) => p
                .canonicalize()
                .with_context(|| format!("cannot resolve {}", p.display()))?,
            None => {
                let p = dir.join("gr1t2_cart.urdf");
                std::fs::write(&p, idp3::robot::model::DEFAULT_URDF)?;
                p
            }
        };
        if !a.json {
            eprintln!("running the MuJoCo peer");
        }
        // MuJoCo at the same step first; if it diverges with these servo gains, at half the step.
        let mut dt = config.dt();
        let mut diverged_at = Vec::new();
        let mut peer = None;
        for _ in 0..3 {
            match run_mujoco_peer(&scene, &model, &urdf_path, &trace, &config, dt, &dir) {
                Ok(Some(v)) if idp3::bench::sim::peer_diverged(&v) => {
                    diverged_at.push(dt);
                    dt /= 2.0;
                }
                Ok(Some(v)) => {
                    peer = Some(Ok(v));
                    break;
                }
                Ok(None) => {
                    peer = Some(Err(
                        "python3 with the mujoco package was not found (pip install mujoco)"
                            .to_string(),
                    ));
                    break;
                }
                Err(e) => {
                    peer = Some(Err(e));
                    break;
                }
            }
        }
        out["mujoco_diverged_at_dt_s"] = serde_json::json!(diverged_at);
        match peer {
            Some(Ok(v)) => {
                let mj = v
                    .get("mujoco_steps_per_s")
                    .and_then(|x| x.as_f64())
                    .unwrap_or(f64::NAN);
                let mj_rtf = mj * dt;
                out["mujoco_dt_s"] = serde_json::json!(dt);
                out["mujoco_steps_per_s"] = serde_json::json!(mj);
                out["mujoco_realtime_factor"] = serde_json::json!(mj_rtf);
                // Steps per second compare only at the same step; real-time factors always.
                out["mujoco_ratio"] = if diverged_at.is_empty() {
                    serde_json::json!(steps_per_s / mj)
                } else {
                    serde_json::Value::Null
                };
                out["mujoco_realtime_ratio"] =
                    serde_json::json!(steps_per_s * last.physics_step_s / mj_rtf);
                out["mujoco_tracking_rms_rad"] =
                    v.get("tracking_rms_rad").cloned().unwrap_or_default();
                out["mujoco"] = v;
            }
            Some(Err(reason)) => {
                out["mujoco"] = serde_json::json!({"available": false, "reason": reason})
            }
            None => {
                out["mujoco"] = serde_json::json!({"available": true, "diverged": true, "reason": "MuJoCo diverged at every step tried"})
            }
        }
        let _ = std::fs::remove_dir_all(&dir);
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        println!(
            "rapier  {:>8.0} steps/s  {:>5.1}x real time  arm tracking {:.5} rad",
            steps_per_s,
            steps_per_s * last.physics_step_s,
            last.tracking_rms_rad
        );
        match out.get("mujoco_steps_per_s").and_then(|v| v.as_f64()) {
            Some(mj) => println!(
                "mujoco  {:>8.0} steps/s  {:>5.1}x real time  arm tracking {:.5} rad  at {:.3} ms  (rapier/mujoco real-time {:.2})",
                mj,
                out["mujoco_realtime_factor"].as_f64().unwrap_or(f64::NAN),
                out["mujoco_tracking_rms_rad"].as_f64().unwrap_or(f64::NAN),
                out["mujoco_dt_s"].as_f64().unwrap_or(f64::NAN) * 1e3,
                out["mujoco_realtime_ratio"].as_f64().unwrap_or(f64::NAN)
            ),
            None => println!("mujoco  not run: {}", out["mujoco"]["reason"].as_str().unwrap_or("--no-peer")),
        }
    }
    Ok(())
}

fn cmd_demos(a: DemosArgs) -> Result<()> {
    let (scene, scene_file) = match &a.scene {
        Some(p) => (Scene::load(p)?, p.display().to_string()),
        None => (Scene::lab(), "scenes/lab.toml (embedded)".to_string()),
    };
    let mut config: idp3::demos::DemoConfig = match &a.config {
        Some(p) => {
            let text = std::fs::read_to_string(p)
                .with_context(|| format!("cannot read demo config {}", p.display()))?;
            toml::from_str(&text).with_context(|| format!("invalid demo config {}", p.display()))?
        }
        None => Default::default(),
    };
    config.rounds = a.rounds;
    if let Some(p) = a.operator {
        config.operator = idp3::teleop::operator::OperatorConfig::preset(p.into());
    }
    let pb = ProgressBar::new(a.demos as u64);
    pb.set_style(
        ProgressStyle::with_template(
            "{spinner} [{elapsed_precise}] {bar:30} demo {pos}/{len} {msg}",
        )
        .expect("valid template"),
    );
    if a.json {
        pb.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    let mut ticks = 0u64;
    let summary = idp3::demos::generate(
        &scene,
        &scene_file,
        a.task,
        a.view,
        a.demos,
        a.seed,
        &config,
        &a.out,
        |index, stats| {
            ticks += 1;
            if ticks % 15 == 0 {
                pb.set_position(index as u64);
                pb.set_message(format!(
                    "{}/{} rounds ok, {} attempts, {:.0} s simulated",
                    stats.successes,
                    config.rounds,
                    stats.attempts,
                    ticks as f64 * config.sim.control_period
                ));
            }
        },
    )?;
    pb.finish_and_clear();
    if a.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        println!(
            "{} demonstrations in {}: {} rounds, {} successful / {} attempts, mean round score {:.2}, {:.1} s simulated in {:.1} s ({:.2}x real time per core){}",
            summary.files.len(),
            a.out.display(),
            summary.rounds,
            summary.successes,
            summary.attempts,
            summary.mean_score,
            summary.sim_seconds,
            summary.wall_seconds,
            summary.realtime_per_core,
            if summary.resumed > 0 { format!(", {} resumed from disk", summary.resumed) } else { String::new() }
        );
    }
    Ok(())
}

fn cmd_eval(a: EvalArgs) -> Result<()> {
    let scene = match &a.scene {
        Some(p) => Scene::load(p)?,
        None => Scene::lab(),
    };
    let needs_policy = matches!(
        a.controller,
        EvalControllerArg::Policy | EvalControllerArg::Blind
    );
    let mut policy = match (needs_policy, &a.checkpoint) {
        (true, Some(dir)) => Some(load_eval_policy(dir, a.device, a.seed)?),
        (true, None) => anyhow::bail!("`--controller policy|blind` needs `--checkpoint RUN_DIR`"),
        (false, _) => None,
    };
    let base = a
        .checkpoint
        .clone()
        .unwrap_or_else(|| PathBuf::from("runs"));
    let who = match &a.controller {
        EvalControllerArg::Policy => "",
        EvalControllerArg::Operator => "operator-",
        EvalControllerArg::Blind => "blind-",
        EvalControllerArg::Replay(_) => "replay-",
    };
    let out = a.out.clone().unwrap_or_else(|| {
        base.join(format!(
            "eval-{who}{}-{}-s{}",
            a.task.name(),
            scene.name,
            a.seed
        ))
    });
    let base_config: idp3::eval::EvalConfig = match &a.config {
        Some(p) => {
            let text = std::fs::read_to_string(p)
                .with_context(|| format!("cannot read evaluation config {}", p.display()))?;
            toml::from_str(&text)
                .with_context(|| format!("invalid evaluation config {}", p.display()))?
        }
        None => Default::default(),
    };
    let config = idp3::eval::EvalConfig {
        episodes: a.episodes,
        steps: a.steps,
        record: a.record || base_config.record,
        ..base_config
    };
    let pb = ProgressBar::new(a.episodes as u64 * a.steps);
    pb.set_style(
        ProgressStyle::with_template(
            "{spinner} [{elapsed_precise}] {bar:30} {pos}/{len} steps {msg}",
        )
        .expect("valid template"),
    );
    if a.json {
        pb.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    let steps = a.steps;
    let controller = match (&a.controller, policy.as_mut()) {
        (EvalControllerArg::Blind, Some(p)) => idp3::eval::EvalController::Blind(p.as_mut()),
        (_, Some(p)) => idp3::eval::EvalController::Policy(p.as_mut()),
        (EvalControllerArg::Replay(file), None) => {
            let model = scene.robot_model()?;
            let layout = idp3::robot::JointLayout::action25(&model)?;
            idp3::eval::EvalController::Replay(
                idp3::control::ReplayController::load_actions(file, &layout)
                    .with_context(|| format!("--controller replay={}", file.display()))?,
            )
        }
        (_, None) => idp3::eval::EvalController::Operator {
            operator: idp3::teleop::operator::OperatorConfig::preset(
                a.operator.unwrap_or(OperatorPresetArg::Human).into(),
            ),
            retarget: idp3::demos::demo_retarget(),
            blind: false,
        },
    };
    let s = idp3::eval::evaluate_controller(
        controller,
        &scene,
        a.task,
        a.view,
        a.seed,
        &config,
        &out,
        |episode, tick, stats| {
            pb.set_position(episode as u64 * steps + tick + 1);
            if tick % 15 == 0 {
                pb.set_message(format!(
                    "episode {episode}: {}/{} grasps",
                    stats.successes, stats.attempts
                ));
            }
        },
    )?;
    pb.finish_and_clear();
    if a.json {
        println!("{}", serde_json::to_string_pretty(&s)?);
    } else {
        println!(
            "{} on {} ({}): {} successful grasps / attempts over {} episodes ({} rounds, mean score {:.2}); policy {:.0} ms per chunk; results in {}",
            s.task,
            s.scene,
            s.view,
            s.grasps,
            s.episodes.len(),
            s.rounds,
            s.mean_score,
            s.policy_ms_mean,
            out.display()
        );
    }
    Ok(())
}

fn cmd_deploy(a: DeployArgs) -> Result<()> {
    let config = match &a.config {
        Some(p) => idp3::deploy::DeployConfig::load(p)?,
        None => idp3::deploy::DeployConfig::embedded()?,
    };
    let opts = idp3::deploy::DeployOptions {
        backend: a.backend,
        checkpoint: a.checkpoint,
        config,
        steps: a.steps,
        dry_run: a.dry_run,
        record: a.record,
        seed: a.seed,
    };
    let stop = idp3::deploy::ctrl_c_flag()?;
    let r = idp3::deploy::deploy(&opts, Box::new(std::io::stdout()), stop)?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&r)?);
    } else {
        println!(
            "deploy on {}{}: {} start-up ticks, {} policy ticks, {} policy calls, {} safety events{}{}",
            r.backend,
            if r.dry_run { " (dry run)" } else { "" },
            r.startup_ticks,
            r.policy_ticks,
            r.policy_calls,
            r.safety_events,
            r.stopped
                .as_ref()
                .map(|s| format!("; stopped: {s}"))
                .unwrap_or_default(),
            r.record
                .as_ref()
                .map(|p| format!("; recorded to {}", p.display()))
                .unwrap_or_default(),
        );
    }
    if let Some(s) = &r.stopped {
        anyhow::bail!("the deployment stopped early: {s}");
    }
    Ok(())
}

fn cmd_export_zarr(a: ExportZarrArgs) -> Result<()> {
    let ds = idp3::record::Dataset::load(&a.dir)?;
    let mut store = idp3::data::ReplayStore {
        state: Vec::new(),
        action: Vec::new(),
        point_cloud: Vec::new(),
        points_per_frame: 0,
        img: None,
        episode_ends: ds.episode_ends(),
    };
    let mut img: Option<idp3::data::ReplayImages> = None;
    for ep in ds.episodes() {
        for f in &ep.frames {
            let cloud = match a.cloud {
                CloudArg::Ego => Some(&f.ego_cloud),
                CloudArg::Third => f.third_cloud.as_ref(),
                CloudArg::World => f.world_cloud.as_ref(),
            }
            .with_context(|| {
                format!(
                    "{}: tick {} has no {} cloud (record with --view third)",
                    ep.path.display(),
                    f.tick,
                    match a.cloud {
                        CloudArg::Ego => "egocentric",
                        CloudArg::Third => "third-person",
                        CloudArg::World => "world-frame",
                    }
                )
            })?;
            if store.points_per_frame == 0 {
                store.points_per_frame = cloud.len();
            }
            anyhow::ensure!(
                cloud.len() == store.points_per_frame,
                "{}: tick {} has {} points, earlier frames {}",
                ep.path.display(),
                f.tick,
                cloud.len(),
                store.points_per_frame
            );
            store.state.extend_from_slice(&f.state);
            store.action.extend_from_slice(&f.action);
            store.point_cloud.extend(cloud.iter().flatten());
            if !a.no_img {
                let rgb = f.rgb.as_ref().with_context(|| {
                    format!(
                        "{}: tick {} has no RGB image (use --no-img)",
                        ep.path.display(),
                        f.tick
                    )
                })?;
                let im = img.get_or_insert_with(|| idp3::data::ReplayImages {
                    height: rgb.height as usize,
                    width: rgb.width as usize,
                    rgb: Vec::new(),
                });
                anyhow::ensure!(
                    im.height == rgb.height as usize && im.width == rgb.width as usize,
                    "{}: tick {} image is {}x{}, earlier frames {}x{}",
                    ep.path.display(),
                    f.tick,
                    rgb.width,
                    rgb.height,
                    im.width,
                    im.height
                );
                im.rgb.extend(rgb.pixels.iter().flatten());
            }
        }
    }
    store.img = img;
    idp3::data::write_replay_store(&a.out, &store)
        .with_context(|| format!("cannot write {}", a.out.display()))?;
    println!(
        "{} frames from {} episodes written to {}",
        ds.num_frames(),
        ds.num_episodes(),
        a.out.display()
    );
    Ok(())
}

fn main() -> Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::from_default_env())
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    idp3::util::keep_freed_memory();
    idp3::util::init_threads(cli.threads).map_err(|e| anyhow::anyhow!(e))?;
    match cli.command {
        Cmd::Sim(a) => cmd_sim(a),
        Cmd::Render(a) => cmd_render(a),
        Cmd::Policy(PolicyCmd::Describe(a)) => cmd_policy_describe(a),
        Cmd::Train(a) => cmd_train(a),
        Cmd::Demos(a) => cmd_demos(a),
        Cmd::Export(ExportCmd::Zarr(a)) => cmd_export_zarr(a),
        Cmd::Eval(a) => cmd_eval(a),
        Cmd::Sweep(a) => sweep_cli::cmd_sweep(a),
        Cmd::Deploy(a) => cmd_deploy(a),
        Cmd::Bench(BenchCmd::Sim(a)) => cmd_bench_sim(a),
        Cmd::Bench(BenchCmd::Render(a)) => cmd_bench_render(a),
        Cmd::Bench(BenchCmd::Policy(a)) => cmd_bench_policy(a),
    }
}
