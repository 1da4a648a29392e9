//! Where recordings become training data, so data flows one way: record -> data -> policy.
//!
//! - `episodes`: [`EpisodeData`], episodes in memory as training reads them, built from recorded
//!   demonstrations by what a policy reads ([`PolicyInputs`]: which cloud, whether the image).
//! - `export`: recorded demonstrations to the reference's replay buffer
//!   ([`replay_store_from_dataset`]), for `idp3 export zarr`.
//! - `zarr`: Zarr v2 stores in iDP3's `ReplayBuffer` layout (`data/state`, `data/action`,
//!   `data/point_cloud`, optional `data/img`, `meta/episode_ends`; reference section 2c).
//!   [`write_episodes`]/[`read_episodes`] feed `idp3 train`; [`write_replay_store`]/
//!   [`read_replay_store`] export and import the reference's exact form (500-frame chunks,
//!   Blosc zstd clevel 3 byte shuffle) that iDP3's Python training code loads, through the
//!   `zarrs` library (c-blosc inside, so chunks are byte-identical to numcodecs').

pub mod episodes;
pub mod export;
pub mod zarr;

pub use episodes::{
    episode_data_from_dataset, episode_data_from_files, CloudFrame, DatasetError, EpisodeData,
    PolicyInputs, RecordedCloud,
};
pub use export::replay_store_from_dataset;
pub use zarr::{
    read_episodes, read_replay_store, write_episodes, write_replay_store, write_replay_store_with,
    BloscOptions, Compression, ReplayImages, ReplayStore, Shuffle, ZarrError,
};
