//! Episodes in memory as training reads them (iDP3's zarr layout), and their construction from
//! recorded demonstrations: the cloud, state, action and image of every frame, selected by what
//! a policy reads ([`PolicyInputs`]).

use serde::{Deserialize, Serialize};

use std::path::{Path, PathBuf};

use crate::record::{Dataset, Episode, FrameRecord};
use crate::sensor::pointcloud::Point;
use crate::sensor::{CameraSpec, L515Mode};

/// What is wrong with training data: the field, and for recorded data the file and frame.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("dataset: {0}")]
    Invalid(String),
    #[error("demonstrations {} frame {frame}: {message}", file.display())]
    Frame {
        file: PathBuf,
        frame: usize,
        message: String,
    },
    #[error("demonstrations {}: no frames", dir.display())]
    Empty { dir: PathBuf },
    #[error(transparent)]
    Record(#[from] crate::record::RecordError),
}

/// Episodes in memory, in the training zarr's layout (`../shared/reference/idp3-reference.md` 3.2).
#[derive(Clone, Debug)]
pub struct EpisodeData {
    /// [frames, points_per_frame, 3] camera-frame xyz.
    pub points: Vec<f32>,
    pub points_per_frame: usize,
    /// [frames, state_dim].
    pub state: Vec<f32>,
    /// [frames, action_dim] absolute joint targets.
    pub action: Vec<f32>,
    /// Cumulative exclusive end index of each episode.
    pub episode_ends: Vec<usize>,
    /// [frames, image_size, image_size, 3] RGB bytes for image policies (DP); `None` otherwise.
    pub images: Option<Vec<u8>>,
    /// Side of the square images (0 without images).
    pub image_size: usize,
    /// The camera the frames were observed through, when the data says (MCAP demonstrations
    /// record it; a zarr store in iDP3's layout does not). Stored with the trained policy.
    pub camera: Option<CameraSpec>,
}

impl EpisodeData {
    pub fn frames(&self) -> usize {
        self.episode_ends.last().copied().unwrap_or(0)
    }

    /// Checks the widths a point-cloud policy needs, naming what is wrong.
    pub fn validate_points(&self, state_dim: usize, action_dim: usize) -> Result<(), DatasetError> {
        self.validate_widths(state_dim, action_dim)?;
        let t = self.frames();
        if self.points.len() != t * self.points_per_frame * 3 || self.points_per_frame == 0 {
            return Err(DatasetError::Invalid(format!(
                "point_cloud has {} values for {t} frames of {} points",
                self.points.len(),
                self.points_per_frame
            )));
        }
        Ok(())
    }

    /// Checks the images an image policy needs.
    pub fn validate_images(&self) -> Result<(), DatasetError> {
        let t = self.frames();
        let s = self.image_size;
        match &self.images {
            None => Err(DatasetError::Invalid(
                "no images (the image policy needs the demonstrations' rgb)".into(),
            )),
            Some(img) if s == 0 || img.len() != t * s * s * 3 => {
                Err(DatasetError::Invalid(format!(
                    "images have {} bytes for {t} frames of {s}x{s}x3",
                    img.len()
                )))
            }
            Some(_) => Ok(()),
        }
    }

    /// Checks frames, episode ends, state and action widths and finiteness.
    pub fn validate_widths(&self, state_dim: usize, action_dim: usize) -> Result<(), DatasetError> {
        let bad = DatasetError::Invalid;
        let t = self.frames();
        if t == 0 {
            return Err(bad("no frames".into()));
        }
        if self.episode_ends.windows(2).any(|w| w[0] >= w[1]) || self.episode_ends[0] == 0 {
            return Err(bad(format!(
                "episode_ends {:?} must strictly increase from above 0",
                self.episode_ends
            )));
        }
        if self.state.len() != t * state_dim {
            return Err(bad(format!(
                "state has {} values for {t} frames: width {state_dim} expected",
                self.state.len(),
            )));
        }
        if self.action.len() != t * action_dim {
            return Err(bad(format!(
                "action has {} values for {t} frames: width {action_dim} expected",
                self.action.len(),
            )));
        }
        if let Some(i) = self
            .action
            .iter()
            .chain(&self.state)
            .position(|v| !v.is_finite())
        {
            return Err(bad(format!(
                "a non-finite action or state value (index {i})"
            )));
        }
        Ok(())
    }
}

/// The frame a policy's point cloud is expressed in.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CloudFrame {
    /// The camera's optical frame, depth-range cropped (iDP3's egocentric cloud).
    Camera,
    /// The world frame, workspace-cropped and farthest-point sampled (DP3).
    World,
}

/// One of the clouds a recorded frame can carry.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RecordedCloud {
    /// The head camera's cloud in its optical frame (iDP3's egocentric cloud).
    Ego,
    /// The third-person camera's cloud in its optical frame.
    Third,
    /// DP3's world-frame, workspace-cropped, farthest-point-sampled cloud.
    World,
}

impl RecordedCloud {
    /// The recorded cloud that holds a policy's `frame`: the camera-frame cloud of the view the
    /// episode was recorded from, or the world-frame one.
    pub fn for_policy(frame: CloudFrame, recorded_view: &str) -> Self {
        match frame {
            CloudFrame::Camera if recorded_view == "third" => Self::Third,
            CloudFrame::Camera => Self::Ego,
            CloudFrame::World => Self::World,
        }
    }

    /// This cloud of a frame, `None` when the frame was recorded without it.
    pub fn of(self, frame: &FrameRecord) -> Option<&[Point]> {
        match self {
            Self::Ego => Some(&frame.ego_cloud),
            Self::Third => frame.third_cloud.as_deref(),
            Self::World => frame.world_cloud.as_deref(),
        }
    }

    /// This cloud of a frame, which must be non-empty and as large as the first frame's:
    /// `points_per_frame` is that size, set by the first call (while it is 0). The error says
    /// what is wrong with the frame.
    pub(super) fn checked<'a>(
        self,
        frame: &'a FrameRecord,
        points_per_frame: &mut usize,
    ) -> Result<&'a [Point], String> {
        let cloud = self.of(frame).ok_or_else(|| self.missing().to_string())?;
        if *points_per_frame == 0 {
            *points_per_frame = cloud.len();
        }
        if cloud.is_empty() || cloud.len() != *points_per_frame {
            return Err(format!(
                "{} points where the first frame has {}",
                cloud.len(),
                *points_per_frame
            ));
        }
        Ok(cloud)
    }

    /// Why a frame lacks this cloud, and how to record it.
    pub fn missing(self) -> &'static str {
        match self {
            Self::Ego => "no egocentric cloud",
            Self::Third => "no third_cloud (record with --view third)",
            Self::World => {
                "no world_cloud (DP3 needs demonstrations recorded with the third-person view)"
            }
        }
    }
}

/// Which observation a policy reads.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct PolicyInputs {
    /// The point cloud and its frame; `None` for image policies.
    pub cloud: Option<CloudFrame>,
    /// Whether the RGB image is read.
    pub image: bool,
    /// Points per frame (0 without a cloud).
    pub num_points: usize,
}

/// The camera every episode of `ds` was recorded through (the simulated L515 in the
/// demonstration's `camera_mode`); `None` when a recording does not say. Episodes recorded through different
/// cameras are an error naming two of them: one policy is trained through one camera.
pub fn recorded_camera(ds: &Dataset) -> Result<Option<CameraSpec>, DatasetError> {
    let mut seen: Option<(CameraSpec, &Path)> = None;
    for ep in ds.episodes() {
        // `idp3 demos` stores its `DemoConfig` under `demo`; other recordings (evaluation,
        // deployment) do not say which camera made them.
        let Some(mode) = ep
            .meta
            .config
            .get("demo")
            .and_then(|d| d.get("camera_mode"))
        else {
            return Ok(None);
        };
        let mode: L515Mode =
            serde_json::from_value(mode.clone()).map_err(|e| DatasetError::Frame {
                file: ep.path.clone(),
                frame: 0,
                message: format!("camera_mode {mode}: {e}"),
            })?;
        let spec = CameraSpec::simulated(mode);
        match &seen {
            Some((first, file)) if *first != spec => {
                return Err(DatasetError::Invalid(format!(
                "{} was recorded through a {first} camera, {} through {spec}: train on one camera",
                file.display(),
                ep.path.display()
            )))
            }
            Some(_) => {}
            None => seen = Some((spec, &ep.path)),
        }
    }
    Ok(seen.map(|(spec, _)| spec))
}

/// [`episode_data_from_dataset`] of the recordings `paths` (in `dir`), read one at a time: each
/// file's frames (its clouds and images, gigabytes for a 20-round demonstration) are dropped as
/// soon as its training arrays are taken, so the memory peak is one recording's, not the whole
/// dataset's. The same arrays as loading the files together in this order.
pub fn episode_data_from_files(
    dir: &Path,
    paths: &[PathBuf],
    inputs: &PolicyInputs,
) -> Result<EpisodeData, DatasetError> {
    let mut all: Option<EpisodeData> = None;
    for path in paths {
        let (meta, frames) = crate::record::read_episode(path)?;
        let one = Dataset::from_episodes(
            dir.to_path_buf(),
            vec![Episode {
                path: path.clone(),
                meta,
                frames,
            }],
        );
        let data = episode_data_from_dataset(&one, inputs)?;
        drop(one);
        match &mut all {
            None => all = Some(data),
            Some(acc) => acc.append(data, path)?,
        }
    }
    all.ok_or_else(|| DatasetError::Empty {
        dir: dir.to_path_buf(),
    })
}

impl EpisodeData {
    /// Appends the episodes of `next` (read from `file`), which must have this data's cloud size,
    /// image size and camera; a recording that does not say its camera makes the whole camera
    /// unknown, as in [`recorded_camera`].
    fn append(&mut self, next: EpisodeData, file: &Path) -> Result<(), DatasetError> {
        let mismatch = |message: String| DatasetError::Frame {
            file: file.to_path_buf(),
            frame: 0,
            message,
        };
        if next.points_per_frame != self.points_per_frame {
            return Err(mismatch(format!(
                "{} points where the first frame has {}",
                next.points_per_frame, self.points_per_frame
            )));
        }
        if next.images.is_some() && next.image_size != self.image_size {
            return Err(mismatch(format!(
                "rgb {0}x{0}: square {1}x{1} expected",
                next.image_size, self.image_size
            )));
        }
        self.camera = match (self.camera.take(), next.camera) {
            (Some(first), Some(spec)) if first != spec => {
                return Err(DatasetError::Invalid(format!(
                    "an earlier recording was recorded through a {first} camera, {} through \
                     {spec}: train on one camera",
                    file.display()
                )))
            }
            (Some(first), Some(_)) => Some(first),
            _ => None,
        };
        let offset = self.frames();
        self.episode_ends
            .extend(next.episode_ends.iter().map(|e| e + offset));
        self.points.extend_from_slice(&next.points);
        self.state.extend_from_slice(&next.state);
        self.action.extend_from_slice(&next.action);
        if let (Some(images), Some(more)) = (&mut self.images, &next.images) {
            images.extend_from_slice(more);
        }
        Ok(())
    }
}

/// Training data from loaded demonstrations with the cloud and image `inputs` name: the
/// camera-frame cloud of the recorded view (`ego_cloud`, or `third_cloud` for third-person
/// recordings), DP3's `world_cloud`, or the 224 x 224 `rgb`. A frame without what is needed is
/// an error naming the episode file and frame.
pub fn episode_data_from_dataset(
    ds: &Dataset,
    inputs: &PolicyInputs,
) -> Result<EpisodeData, DatasetError> {
    let mut data = EpisodeData {
        points: Vec::new(),
        points_per_frame: 0,
        state: Vec::new(),
        action: Vec::new(),
        episode_ends: ds.episode_ends(),
        images: inputs.image.then(Vec::new),
        image_size: 0,
        camera: recorded_camera(ds)?,
    };
    let mut first_frame = true;
    for ep in ds.episodes() {
        for (i, f) in ep.frames.iter().enumerate() {
            let bad = |message: String| DatasetError::Frame {
                file: ep.path.clone(),
                frame: i,
                message,
            };
            data.state.extend_from_slice(&f.state);
            data.action.extend_from_slice(&f.action);
            if let Some(frame) = inputs.cloud {
                let cloud = RecordedCloud::for_policy(frame, &ep.meta.view)
                    .checked(f, &mut data.points_per_frame)
                    .map_err(bad)?;
                data.points
                    .extend(cloud.iter().flat_map(|p| [p[0], p[1], p[2]]));
            }
            if let Some(images) = &mut data.images {
                let img = f
                    .rgb
                    .as_ref()
                    .ok_or_else(|| bad("no rgb image (the image policy needs it)".into()))?;
                if first_frame {
                    data.image_size = img.width as usize;
                }
                if img.width != img.height
                    || img.width as usize != data.image_size
                    || img.pixels.len() != (img.width * img.height) as usize
                {
                    return Err(bad(format!(
                        "rgb {}x{} ({} pixels): square {}x{} expected",
                        img.width,
                        img.height,
                        img.pixels.len(),
                        data.image_size,
                        data.image_size
                    )));
                }
                images.extend(img.pixels.iter().flatten());
            }
            first_frame = false;
        }
    }
    if data.state.is_empty() {
        return Err(DatasetError::Empty {
            dir: ds.dir().to_path_buf(),
        });
    }
    Ok(data)
}
