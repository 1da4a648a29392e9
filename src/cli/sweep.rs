//! The binary's `idp3 sweep` commands (the logic lives in `idp3::experiment`).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use idp3::experiment::plan::{plan, Plan};
use idp3::experiment::report::{collect, write_report};
use idp3::experiment::run::{self, SweepDirs};
use idp3::experiment::slurm::{script, SlurmOptions};
use idp3::experiment::{Experiment, Profile, QUICK_EXPERIMENT_NAME};
use idp3::policy::ComputeDevice;
use indicatif::ProgressBar;

#[derive(Args)]
#[command(args_conflicts_with_subcommands = true)]
pub struct SweepArgs {
    #[command(subcommand)]
    cmd: Option<SweepCmd>,
    #[command(flatten)]
    run: SweepRunArgs,
}

#[derive(Args)]
struct SweepRunArgs {
    /// Experiment file (`experiments/*.toml`); default: the embedded quick grid.
    file: Option<PathBuf>,
    #[arg(long, value_enum, default_value_t = Profile::Cpu)]
    profile: Profile,
    /// Sweep directory (default: runs/NAME-PROFILE).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Stage cache shared between sweeps (default: OUT/cache).
    #[arg(long)]
    cache: Option<PathBuf>,
    /// Cells run at once.
    #[arg(long, default_value_t = 1)]
    jobs: usize,
    /// Where cells train and evaluate: `cpu`, or `cuda` / `wgpu` in builds with those features.
    #[arg(long, value_enum, default_value_t = ComputeDevice::Cpu)]
    device: ComputeDevice,
    /// Print the collected results as JSON.
    #[arg(long)]
    json: bool,
}

#[derive(Subcommand)]
enum SweepCmd {
    /// Resolve an experiment into DIR/plan.json and DIR/cells.jsonl and print the array size.
    Plan(PlanArgs),
    /// Run one cell of a planned sweep (the index from --index or SLURM_ARRAY_TASK_ID).
    RunCell(RunCellArgs),
    /// Write DIR/sweep.sbatch: a Slurm job array over the planned cells.
    SlurmScript(SlurmArgs),
    /// Aggregate the finished cells into DIR/report.md, results.csv, results.json and charts.
    Collect(CollectArgs),
}

#[derive(Args)]
struct PlanArgs {
    file: PathBuf,
    #[arg(long, value_enum, default_value_t = Profile::Cpu)]
    profile: Profile,
    #[arg(long)]
    out: PathBuf,
}

#[derive(Args)]
struct RunCellArgs {
    dir: PathBuf,
    #[arg(long)]
    index: Option<usize>,
    #[arg(long)]
    cache: Option<PathBuf>,
    /// Where the cell trains and evaluates: `cpu`, or `cuda` / `wgpu` in builds with those
    /// features.
    #[arg(long, value_enum, default_value_t = ComputeDevice::Cpu)]
    device: ComputeDevice,
}

#[derive(Args)]
struct SlurmArgs {
    dir: PathBuf,
    #[arg(long)]
    partition: Option<String>,
    /// Wall-clock limit per cell.
    #[arg(long, default_value = "08:00:00")]
    time: String,
    #[arg(long, default_value_t = 4)]
    cpus: u32,
    #[arg(long, default_value = "16G")]
    mem: String,
    #[arg(long, default_value_t = 0)]
    gpus: u32,
    /// The device every task uses (default: `cuda` when `--gpus` asks for GPUs, else `cpu`).
    #[arg(long, value_enum)]
    device: Option<ComputeDevice>,
    /// At most this many cells at once.
    #[arg(long)]
    concurrency: Option<u32>,
}

#[derive(Args)]
struct CollectArgs {
    dir: PathBuf,
    #[arg(long)]
    cache: Option<PathBuf>,
    #[arg(long)]
    json: bool,
}

fn load(file: Option<&Path>, profile: Profile) -> Result<Plan> {
    Ok(match file {
        Some(f) => {
            let (e, base) = Experiment::load(f)?;
            plan(&e, profile, &base, &f.display().to_string())?
        }
        None => plan(
            &Experiment::quick(),
            profile,
            Path::new("."),
            QUICK_EXPERIMENT_NAME,
        )?,
    })
}

fn bar(len: u64) -> ProgressBar {
    super::progress_bar(len, "{bar:25} {pos}/{len} cells {msg}", false)
}

fn print_summary(dirs: &SweepDirs, p: &Plan, json: bool) -> Result<usize> {
    let c = collect(p, dirs)?;
    let files = write_report(p, dirs, &c)?;
    if json {
        println!("{}", serde_json::to_string_pretty(&c)?);
    } else {
        for e in &c.entries {
            println!(
                "{:<28} {:<12} {}{}",
                e.method,
                e.setting,
                e.display(),
                e.paper
                    .as_deref()
                    .map(|p| format!("   (paper {p})"))
                    .unwrap_or_default()
            );
        }
        println!(
            "{} of {} cells finished; report: {}",
            c.cells_finished,
            c.cells_planned,
            files
                .iter()
                .find(|f| f.ends_with("report.md"))
                .map(|f| f.display().to_string())
                .unwrap_or_default()
        );
    }
    Ok(c.missing.len())
}

pub fn cmd_sweep(a: SweepArgs) -> Result<()> {
    match a.cmd {
        None => run_sweep(a.run),
        Some(SweepCmd::Plan(a)) => {
            let p = load(Some(&a.file), a.profile)?;
            run::prepare(&a.out, &p)?;
            println!(
                "{} cells ({} demonstration stages, {} training stages) planned in {}; array indices 0..={}",
                p.cells.len(),
                p.demos.len(),
                p.trains.len(),
                a.out.display(),
                p.cells.len().saturating_sub(1)
            );
            Ok(())
        }
        Some(SweepCmd::RunCell(a)) => {
            let p = run::read_plan(&a.dir)?;
            let index = run::array_index(a.index)?;
            let dirs = SweepDirs::new(&a.dir, a.cache.as_deref());
            a.device.check()?;
            let r = run::run_cell(&p, &dirs, a.device, index, &|m: &str| {
                tracing::info!("{m}");
            })?;
            println!("{}", serde_json::to_string_pretty(&r)?);
            Ok(())
        }
        Some(SweepCmd::SlurmScript(a)) => {
            let p = run::read_plan(&a.dir)?;
            let exe = std::env::current_exe()
                .map(|e| e.display().to_string())
                .unwrap_or_else(|_| "idp3".into());
            let text = script(
                &p,
                &a.dir,
                &SlurmOptions {
                    partition: a.partition,
                    time: a.time,
                    cpus_per_task: a.cpus,
                    mem: a.mem,
                    gpus: a.gpus,
                    device: a.device.unwrap_or(if a.gpus > 0 {
                        ComputeDevice::Cuda
                    } else {
                        ComputeDevice::Cpu
                    }),
                    concurrency: a.concurrency,
                    exe,
                },
            );
            std::fs::create_dir_all(a.dir.join("logs"))
                .with_context(|| format!("cannot create {}/logs", a.dir.display()))?;
            let path = a.dir.join("sweep.sbatch");
            idp3::util::write_atomic(&path, text.as_bytes())
                .with_context(|| format!("cannot write {}", path.display()))?;
            println!(
                "{} ({} array tasks): sbatch {}",
                path.display(),
                p.cells.len(),
                path.display()
            );
            Ok(())
        }
        Some(SweepCmd::Collect(a)) => {
            let p = run::read_plan(&a.dir)?;
            let dirs = SweepDirs::new(&a.dir, a.cache.as_deref());
            print_summary(&dirs, &p, a.json)?;
            Ok(())
        }
    }
}

fn run_sweep(a: SweepRunArgs) -> Result<()> {
    a.device.check()?;
    let p = load(a.file.as_deref(), a.profile)?;
    let out = a.out.clone().unwrap_or_else(|| {
        PathBuf::from("runs").join(format!("{}-{}", p.experiment.name, p.profile.name()))
    });
    run::prepare(&out, &p)?;
    let dirs = SweepDirs::new(&out, a.cache.as_deref());
    let pb = bar(p.cells.len() as u64);
    if a.json {
        pb.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    let finished = std::sync::atomic::AtomicU64::new(0);
    let results = run::run_all(
        &p,
        &dirs,
        a.device,
        a.jobs,
        &|m: &str| pb.set_message(m.to_string()),
        &|_| {
            let n = finished.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
            pb.set_position(n);
            // The report is rewritten as cells finish, so an interrupted sweep still has one.
            if let Ok(c) = collect(&p, &dirs) {
                let _ = write_report(&p, &dirs, &c);
            }
        },
    )?;
    pb.finish_and_clear();
    let failed: Vec<String> = results
        .iter()
        .filter_map(|r| r.as_ref().err().map(|e| e.to_string()))
        .collect();
    print_summary(&dirs, &p, a.json)?;
    if !failed.is_empty() {
        anyhow::bail!("{} cells failed:\n{}", failed.len(), failed.join("\n"));
    }
    Ok(())
}
