//! Recorded demonstrations to iDP3's `ReplayBuffer` ([`ReplayStore`]): every frame's state,
//! action, one recorded cloud (xyz + rgb) and, optionally, its image, as the reference's Python
//! training code loads them.

use super::episodes::{DatasetError, RecordedCloud};
use super::zarr::{ReplayImages, ReplayStore};
use crate::record::Dataset;

/// The replay buffer of a loaded dataset with the `cloud` every frame carries and, when `images`
/// is set, the frames' RGB. A frame without them, or whose cloud or image differs in size from
/// the first frame's, is an error naming the episode file and frame.
pub fn replay_store_from_dataset(
    ds: &Dataset,
    cloud: RecordedCloud,
    images: bool,
) -> Result<ReplayStore, DatasetError> {
    let mut store = ReplayStore {
        episode_ends: ds.episode_ends(),
        ..ReplayStore::default()
    };
    let mut img: Option<ReplayImages> = None;
    for ep in ds.episodes() {
        for (i, f) in ep.frames.iter().enumerate() {
            let bad = |message: String| DatasetError::Frame {
                file: ep.path.clone(),
                frame: i,
                message,
            };
            let points = cloud.checked(f, &mut store.points_per_frame).map_err(bad)?;
            store.state.extend_from_slice(&f.state);
            store.action.extend_from_slice(&f.action);
            store.point_cloud.extend(points.iter().flatten());
            if images {
                let rgb = f
                    .rgb
                    .as_ref()
                    .ok_or_else(|| bad("no rgb image (export with --no-img)".into()))?;
                let (height, width) = (rgb.height as usize, rgb.width as usize);
                let im = img.get_or_insert_with(|| ReplayImages {
                    height,
                    width,
                    rgb: Vec::new(),
                });
                if (im.height, im.width) != (height, width) || rgb.pixels.len() != height * width {
                    return Err(bad(format!(
                        "rgb {width}x{height} ({} pixels) where the first frame is {}x{}",
                        rgb.pixels.len(),
                        im.width,
                        im.height
                    )));
                }
                im.rgb.extend(rgb.pixels.iter().flatten());
            }
        }
    }
    if store.state.is_empty() {
        return Err(DatasetError::Empty {
            dir: ds.dir().to_path_buf(),
        });
    }
    store.img = img;
    Ok(store)
}
