//! `idp3 train` and `idp3 policy describe`.

use std::path::PathBuf;

use anyhow::Result;
use clap::{Args, Subcommand};

use idp3::policy::{ComputeDevice, Method};

use super::{policy_config, progress_bar, ProfileArg};

#[derive(Args)]
pub(crate) struct TrainArgs {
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
pub(crate) enum PolicyCmd {
    /// Parameter count of each module of a policy (any method).
    Describe(DescribeArgs),
    /// A trained policy's offline action error on recorded demonstrations (the reference's
    /// metric, no simulation), beside holding still, in total and per body part and channel.
    ActionError(ActionErrorArgs),
}

#[derive(Args)]
pub(crate) struct ActionErrorArgs {
    /// Run directory of any method (its EMA checkpoint), or one of its step snapshots.
    #[arg(long)]
    checkpoint: PathBuf,
    /// MCAP demonstrations to score on (ones the policy was not trained on, for the held-out
    /// error).
    #[arg(long, required = true, num_args = 1..)]
    demos: Vec<PathBuf>,
    /// Predicted chunks compared (frames drawn with `--seed`).
    #[arg(long, default_value_t = 256)]
    samples: usize,
    /// Seed of the frames, point subsets and the diffusion's noise (a sweep uses its training
    /// seed: `train_config.json`'s `seed` with 64 samples reproduces `metrics.jsonl`).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
pub(crate) struct DescribeArgs {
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

pub(crate) fn cmd_train(a: TrainArgs) -> Result<()> {
    use idp3::policy::TrainConfig;
    let cfg = policy_config(a.config.as_deref(), a.method, a.profile)?;
    a.device.check()?;
    let data = match (&a.data, &a.demos) {
        (Some(zarr), _) => idp3::data::read_episodes(zarr)?,
        (None, Some(dir)) => {
            let paths = idp3::record::episode_paths(dir)?;
            let data = idp3::data::episode_data_from_files(dir, &paths, &cfg.inputs())?;
            idp3::util::release_free_memory();
            data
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
    let pb = progress_bar(
        tc.steps as u64,
        "{bar:40} {pos}/{len} steps {per_sec} {msg}",
        false,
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

pub(crate) fn cmd_policy_describe(a: DescribeArgs) -> Result<()> {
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

pub(crate) fn cmd_policy_action_error(a: ActionErrorArgs) -> Result<()> {
    use anyhow::Context;
    use idp3::policy::offline::{action_error, action_group};
    let mut policy = idp3::policy::load_policy(&a.checkpoint, a.seed)
        .with_context(|| format!("loading the policy of {}", a.checkpoint.display()))?;
    let dir = a.demos[0]
        .parent()
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("."));
    let data = idp3::data::episode_data_from_files(&dir, &a.demos, &policy.inputs())?;
    idp3::util::release_free_memory();
    let e = action_error(policy.as_mut(), &data, a.samples, a.seed)?;
    let names = idp3::robot::layout::ACTION_CHANNELS;
    if e.channels.len() != names.len() {
        anyhow::bail!(
            "the policy predicts {} action channels; the robot has {}",
            e.channels.len(),
            names.len()
        );
    }
    let groups = e.by_group(&names, action_group);
    if a.json {
        let channels: Vec<_> = names
            .iter()
            .zip(&e.channels)
            .map(|(n, c)| serde_json::json!({"channel": n, "rmse": c.rmse, "hold_rmse": c.hold_rmse}))
            .collect();
        println!(
            "{}",
            serde_json::to_string_pretty(&serde_json::json!({
                "checkpoint": a.checkpoint, "samples": e.samples, "seed": a.seed,
                "rmse": e.rmse, "mae": e.mae, "hold_rmse": e.hold_rmse,
                "groups": groups, "channels": channels,
            }))?
        );
        return Ok(());
    }
    println!(
        "{} chunks from {} frames: RMSE {:.4} (holding still {:.4}), MAE {:.4}",
        e.samples,
        data.frames(),
        e.rmse,
        e.hold_rmse,
        e.mae
    );
    println!(
        "{:<16} {:>8} {:>8} {:>7}",
        "part", "policy", "hold", "ratio"
    );
    for g in &groups {
        // A part the demonstration never moves (the idle hand) has no ratio to holding still.
        let ratio = if g.hold_rmse > 1e-6 {
            format!("{:.2}", g.rmse / g.hold_rmse)
        } else {
            "-".to_string()
        };
        println!(
            "{:<16} {:>8.4} {:>8.4} {:>7}",
            g.group, g.rmse, g.hold_rmse, ratio
        );
    }
    Ok(())
}
