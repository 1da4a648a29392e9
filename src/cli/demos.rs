//! `idp3 demos`: synthetic demonstrations from the scripted operator.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;

use idp3::scene::Scene;
use idp3::sensor::View;
use idp3::sim::task::TaskKind;

use super::{progress_bar, LiveArg, OperatorPresetArg};

#[derive(Args)]
pub(crate) struct DemosArgs {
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
    #[command(flatten)]
    live: LiveArg,
}

pub(crate) fn cmd_demos(a: DemosArgs) -> Result<()> {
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
    let live = a.live.start(scene.robot.as_deref())?;
    let pb = progress_bar(a.demos as u64, "{bar:30} demo {pos}/{len} {msg}", a.json);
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
        live.as_ref(),
        |index, stats| {
            ticks += 1;
            if ticks.is_multiple_of(15) {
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
            "{} demonstrations in {}: {} rounds, {} successful / {} attempts, mean round score {:.2}, {:.1} s simulated in {:.1} s ({}){}",
            summary.files.len(),
            a.out.display(),
            summary.rounds,
            summary.successes,
            summary.attempts,
            summary.mean_score,
            summary.sim_seconds,
            summary.wall_seconds,
            match summary.realtime_per_core {
                Some(r) => format!("{r:.2}x real time per core"),
                None => "resumed, nothing generated".into(),
            },
            if summary.resumed > 0 { format!(", {} resumed from disk", summary.resumed) } else { String::new() }
        );
    }
    Ok(())
}
