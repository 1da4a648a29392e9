//! Datasets on disk. `zarr`: the training store in iDP3's zarr layout (`data/state`,
//! `data/action`, `data/point_cloud`, `meta/episode_ends`; reference section 3.2).

pub mod zarr;

pub use zarr::{read_episodes, write_episodes};
