//! `idp3 export zarr`: recorded demonstrations to the reference's zarr layout.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Args, Subcommand};

use idp3::data::RecordedCloud;

#[derive(Subcommand)]
pub(crate) enum ExportCmd {
    /// A directory of MCAP demonstrations to iDP3's zarr layout (Blosc zstd), readable by the
    /// reference Python training code.
    Zarr(ExportZarrArgs),
}

#[derive(Args)]
pub(crate) struct ExportZarrArgs {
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
pub(crate) enum CloudArg {
    Ego,
    Third,
    World,
}

impl From<CloudArg> for RecordedCloud {
    fn from(c: CloudArg) -> Self {
        match c {
            CloudArg::Ego => Self::Ego,
            CloudArg::Third => Self::Third,
            CloudArg::World => Self::World,
        }
    }
}

pub(crate) fn cmd_export_zarr(a: ExportZarrArgs) -> Result<()> {
    let ds = idp3::record::Dataset::load(&a.dir)?;
    let store = idp3::data::replay_store_from_dataset(&ds, a.cloud.into(), !a.no_img)?;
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
