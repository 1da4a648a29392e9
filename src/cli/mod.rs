//! The `idp3` command line: one module per command, each parsing its arguments, calling the
//! library and printing. What a command computes lives in the library (`idp3::bench`,
//! `idp3::data`, `idp3::eval`, ...); this layer holds only arguments, progress bars and text.

mod bench;
mod demos;
mod deploy;
mod eval;
mod export;
mod policy;
mod sim;
mod sweep;

use std::path::Path;
use std::sync::Arc;

use anyhow::{Context, Result};
use clap::{Args, Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};

use idp3::live::LiveView;
use idp3::policy::{Method, PolicyConfig, Profile};
use idp3::robot::RobotModel;
use idp3::scene::Scene;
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
    Sim(sim::SimArgs),
    /// Render one frame of a scene: depth, RGB, labels and point clouds as PNG and PLY files.
    Render(sim::RenderArgs),
    /// Benchmarks that print JSON.
    #[command(subcommand)]
    Bench(bench::BenchCmd),
    /// Policy tools.
    #[command(subcommand)]
    Policy(policy::PolicyCmd),
    /// Train a policy (iDP3, DP3 or DP) on a zarr store or MCAP demonstrations into a run directory.
    Train(policy::TrainArgs),
    /// Generate synthetic demonstrations with the scripted teleoperator, one MCAP file each.
    Demos(demos::DemosArgs),
    /// Evaluate a trained policy closed-loop in the simulator (the paper's protocol).
    Eval(eval::EvalArgs),
    /// Convert recordings to other formats.
    #[command(subcommand)]
    Export(export::ExportCmd),
    /// Run an experiment grid (demonstrations, training, evaluation, the paper's table), locally
    /// or as a Slurm job array; default: the embedded quick grid.
    Sweep(sweep::SweepArgs),
    /// Run a trained policy on the simulated or the real GR1 through the safety layer and
    /// watchdog (`--dry-run`: read state and print the commands instead of sending them).
    Deploy(deploy::DeployArgs),
}

/// The scripted operator's preset (see `idp3::teleop::operator::OperatorPreset`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub(crate) enum OperatorPresetArg {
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

/// A built-in policy size.
#[derive(Clone, Copy, clap::ValueEnum)]
pub(crate) enum ProfileArg {
    /// The published sizes.
    Paper,
    /// Scaled down to train in minutes on two cores.
    Cpu,
    /// DP3's network (MLP encoder, U-Net [512, 1024, 2048], horizon 4); for `train` and
    /// `describe` the same as `--method dp3 --profile paper`.
    Dp3,
}

/// The tagged config from a file, or the method at the profile (`--profile dp3` is DP3's paper
/// sizes, whatever the method).
pub(crate) fn policy_config(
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

/// `--live[=ADDR]`, shared by `sim`, `demos`, `eval` and `deploy`.
#[derive(Args)]
pub(crate) struct LiveArg {
    /// Stream the run to Foxglove while it happens (in Foxglove: Open connection, Foxglove
    /// WebSocket, ws://ADDR; the layout tools/foxglove-layout.json). ADDR is IP:PORT, default
    /// 127.0.0.1:8765 (this machine only). Needs a binary built with `--features live`.
    #[arg(
        long,
        value_name = "ADDR",
        num_args = 0..=1,
        require_equals = true,
        default_missing_value = idp3::live::DEFAULT_ADDR
    )]
    live: Option<String>,
}

impl LiveArg {
    /// Whether `--live` was given.
    pub(crate) fn wanted(&self) -> bool {
        self.live.is_some()
    }

    /// Starts the live view when asked for, serving the URDF of `robot` (a file; `None`: the
    /// embedded GR1).
    pub(crate) fn start(&self, robot: Option<&Path>) -> Result<Option<Arc<LiveView>>> {
        let Some(addr) = &self.live else {
            return Ok(None);
        };
        let urdf = match robot {
            Some(p) => std::fs::read_to_string(p)
                .with_context(|| format!("cannot read the robot URDF {}", p.display()))?,
            None => idp3::robot::model::DEFAULT_URDF.to_string(),
        };
        let view = LiveView::start(addr, urdf)?;
        let host = addr.rsplit_once(':').map_or(addr.as_str(), |(h, _)| h);
        eprintln!(
            "live view on ws://{host}:{} (Foxglove: Open connection > Foxglove WebSocket)",
            view.port()
        );
        Ok(Some(Arc::new(view)))
    }
}

/// The scene file (default: the embedded lab) and the robot model it names.
pub(crate) fn load_scene(path: Option<&Path>) -> Result<(Scene, RobotModel)> {
    let scene = match path {
        Some(p) => Scene::load(p)?,
        None => Scene::lab(),
    };
    let model = scene.robot_model()?;
    Ok((scene, model))
}

/// The default physics with `substeps` per control period when given.
pub(crate) fn sim_config(substeps: Option<u32>) -> SimConfig {
    let mut c = SimConfig::default();
    if let Some(n) = substeps {
        c.substeps = n;
    }
    c
}

/// A bar of `total` steps drawn as `layout` (an indicatif template after the spinner and the
/// elapsed time), hidden when the output is JSON (`quiet`).
pub(crate) fn progress_bar(total: u64, layout: &str, quiet: bool) -> ProgressBar {
    let pb = ProgressBar::new(total);
    pb.set_style(
        ProgressStyle::with_template(&format!("{{spinner}} [{{elapsed_precise}}] {layout}"))
            .expect("valid template"),
    );
    if quiet {
        pb.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    pb
}

/// Parses the command line and runs the command.
pub fn main() -> Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::from_default_env())
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    // Before any thread starts: the allocator's settings are process-wide.
    for refused in idp3::util::keep_freed_memory() {
        tracing::debug!("glibc refused the allocator setting {refused}");
    }
    idp3::util::init_threads(cli.threads)?;
    match cli.command {
        Cmd::Sim(a) => sim::cmd_sim(a),
        Cmd::Render(a) => sim::cmd_render(a),
        Cmd::Policy(policy::PolicyCmd::Describe(a)) => policy::cmd_policy_describe(a),
        Cmd::Policy(policy::PolicyCmd::ActionError(a)) => policy::cmd_policy_action_error(a),
        Cmd::Train(a) => policy::cmd_train(a),
        Cmd::Demos(a) => demos::cmd_demos(a),
        Cmd::Export(export::ExportCmd::Zarr(a)) => export::cmd_export_zarr(a),
        Cmd::Eval(a) => eval::cmd_eval(a),
        Cmd::Sweep(a) => sweep::cmd_sweep(a),
        Cmd::Deploy(a) => deploy::cmd_deploy(a),
        Cmd::Bench(bench::BenchCmd::Sim(a)) => bench::cmd_bench_sim(a),
        Cmd::Bench(bench::BenchCmd::Render(a)) => bench::cmd_bench_render(a),
        Cmd::Bench(bench::BenchCmd::Policy(a)) => bench::cmd_bench_policy(a),
    }
}
