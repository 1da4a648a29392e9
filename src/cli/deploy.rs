//! `idp3 deploy`: a trained policy on the simulated or real GR1.

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;

use super::LiveArg;

#[derive(Args)]
pub(crate) struct DeployArgs {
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
    #[command(flatten)]
    live: LiveArg,
}

pub(crate) fn cmd_deploy(a: DeployArgs) -> Result<()> {
    let config = match &a.config {
        Some(p) => idp3::deploy::DeployConfig::load(p)?,
        None => idp3::deploy::DeployConfig::embedded()?,
    };
    // The robot drawn live: the simulated scene's, or the GR1's own URDF on the real robot.
    let live = if a.live.wanted() {
        let robot = match (&a.backend, &config.sim.scene) {
            (idp3::deploy::BackendKind::Sim, Some(p)) => idp3::scene::Scene::load(p)?.robot,
            _ => None,
        };
        a.live.start(robot.as_deref())?
    } else {
        None
    };
    let opts = idp3::deploy::DeployOptions {
        backend: a.backend,
        checkpoint: a.checkpoint,
        config,
        steps: a.steps,
        dry_run: a.dry_run,
        record: a.record,
        seed: a.seed,
        live,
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
