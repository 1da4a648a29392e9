//! `idp3 eval`: closed-loop evaluation of a policy or a control in the simulator.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::Args;

use idp3::policy::ComputeDevice;
use idp3::scene::Scene;
use idp3::sensor::View;
use idp3::sim::task::TaskKind;

use super::{progress_bar, LiveArg, OperatorPresetArg};

#[derive(Args)]
pub(crate) struct EvalArgs {
    /// A run directory from `idp3 train` (its `checkpoint/`) or a checkpoint directory; needed by
    /// `--controller policy` and `blind`.
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    /// What drives the robot: `policy` (the trained one), `operator` (the scripted operator: the
    /// positive control, with the same scene sampling, safety layer, monitors and episode
    /// length), `blind` (the policy with its camera frozen at the first frame of a decoy episode,
    /// the same scene with the object placed independently: the negative control),
    /// `blind-operator` (the scripted operator with its sight frozen the same way: a negative
    /// control that needs no training), or `replay=FILE.mcap`
    /// (open-loop replay of a recording's actions).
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
    #[command(flatten)]
    live: LiveArg,
}

#[derive(Clone, Debug, PartialEq, Eq)]
pub(crate) enum EvalControllerArg {
    Policy,
    Operator,
    Blind,
    BlindOperator,
    Replay(PathBuf),
}

pub(crate) fn parse_eval_controller(s: &str) -> Result<EvalControllerArg, String> {
    match s {
        "policy" => Ok(EvalControllerArg::Policy),
        "operator" => Ok(EvalControllerArg::Operator),
        "blind" => Ok(EvalControllerArg::Blind),
        "blind-operator" => Ok(EvalControllerArg::BlindOperator),
        _ => match s.strip_prefix("replay=") {
            Some(f) if !f.is_empty() => Ok(EvalControllerArg::Replay(PathBuf::from(f))),
            _ => Err(format!(
                "`{s}`: expected policy, operator, blind, blind-operator or replay=FILE.mcap"
            )),
        },
    }
}

/// The policy of a run directory on the chosen inference device.
pub(crate) fn load_eval_policy(
    run_dir: &Path,
    device: ComputeDevice,
    seed: u64,
) -> Result<Box<dyn idp3::policy::Policy>> {
    let ckpt = idp3::policy::factory::checkpoint_dir(run_dir);
    idp3::policy::load_policy_with(device, &ckpt, seed)
        .with_context(|| format!("cannot load the policy from {}", ckpt.display()))
}

pub(crate) fn cmd_eval(a: EvalArgs) -> Result<()> {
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
        EvalControllerArg::BlindOperator => "blind-operator-",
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
    let live = a.live.start(scene.robot.as_deref())?;
    let pb = progress_bar(
        a.episodes as u64 * a.steps,
        "{bar:30} {pos}/{len} steps {msg}",
        a.json,
    );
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
            blind: a.controller == EvalControllerArg::BlindOperator,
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
        live.as_ref(),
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
            "{} on {} ({}): {} successful grasps / attempts over {} episodes ({} rounds{}; mean score {:.2}); policy {:.0} ms per chunk; results in {}",
            s.task,
            s.scene,
            s.view,
            s.grasps,
            s.episodes.len(),
            s.rounds,
            s.outcomes.describe(),
            s.mean_score,
            s.policy_ms_mean,
            out.display()
        );
    }
    Ok(())
}
