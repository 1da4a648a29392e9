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

/// The camera an episode was recorded through (the simulated L515 in the demonstration's
/// `camera_mode`); `None` when the recording does not say: `idp3 demos` stores its `DemoConfig`
/// under `demo`, other recordings (evaluation, deployment) do not say which camera made them.
fn episode_camera(ep: &Episode) -> Result<Option<CameraSpec>, DatasetError> {
    let Some(mode) = ep
        .meta
        .config
        .get("demo")
        .and_then(|d| d.get("camera_mode"))
    else {
        return Ok(None);
    };
    let mode: L515Mode = serde_json::from_value(mode.clone()).map_err(|e| DatasetError::Frame {
        file: ep.path.clone(),
        frame: 0,
        message: format!("camera_mode {mode}: {e}"),
    })?;
    Ok(Some(CameraSpec::simulated(mode)))
}

/// The camera of the episodes so far.
enum SeenCamera {
    /// No episode yet.
    None,
    /// Every episode so far was recorded through this camera; the first came from this file.
    Known(CameraSpec, PathBuf),
    /// An episode did not say: the data's camera is unknown.
    Unknown,
}

/// Training arrays built one episode at a time. Every frame is checked against the first one
/// (cloud size, image size) and every episode's camera against the first's, so the arrays and
/// errors are the same whether the episodes come from one loaded dataset or file by file.
struct EpisodeDataBuilder<'a> {
    inputs: &'a PolicyInputs,
    data: EpisodeData,
    camera: SeenCamera,
}

impl<'a> EpisodeDataBuilder<'a> {
    fn new(inputs: &'a PolicyInputs) -> Self {
        Self {
            inputs,
            data: EpisodeData {
                points: Vec::new(),
                points_per_frame: 0,
                state: Vec::new(),
                action: Vec::new(),
                episode_ends: Vec::new(),
                images: inputs.image.then(Vec::new),
                image_size: 0,
                camera: None,
            },
            camera: SeenCamera::None,
        }
    }

    /// Appends one episode's frames; a frame without what `inputs` needs, or an episode recorded
    /// through another camera than the first, is an error naming the file (and frame).
    fn push(&mut self, ep: &Episode) -> Result<(), DatasetError> {
        // One policy is trained through one camera.
        let seen = std::mem::replace(&mut self.camera, SeenCamera::Unknown);
        self.camera = match (seen, episode_camera(ep)?) {
            (SeenCamera::Unknown, _) | (_, None) => SeenCamera::Unknown,
            (SeenCamera::None, Some(spec)) => SeenCamera::Known(spec, ep.path.clone()),
            (SeenCamera::Known(first, file), Some(spec)) if first != spec => {
                return Err(DatasetError::Invalid(format!(
                    "{} was recorded through a {first} camera, {} through {spec}: \
                     train on one camera",
                    file.display(),
                    ep.path.display()
                )));
            }
            (known, Some(_)) => known,
        };
        let data = &mut self.data;
        let frames_before = data.episode_ends.last().copied().unwrap_or(0);
        for (i, f) in ep.frames.iter().enumerate() {
            let bad = |message: String| DatasetError::Frame {
                file: ep.path.clone(),
                frame: i,
                message,
            };
            let first_frame = frames_before + i == 0;
            data.state.extend_from_slice(&f.state);
            data.action.extend_from_slice(&f.action);
            if let Some(frame) = self.inputs.cloud {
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
        }
        data.episode_ends.push(frames_before + ep.frames.len());
        Ok(())
    }

    fn finish(self, dir: &Path) -> Result<EpisodeData, DatasetError> {
        if self.data.state.is_empty() {
            return Err(DatasetError::Empty {
                dir: dir.to_path_buf(),
            });
        }
        let camera = match self.camera {
            SeenCamera::Known(spec, _) => Some(spec),
            SeenCamera::None | SeenCamera::Unknown => None,
        };
        Ok(EpisodeData {
            camera,
            ..self.data
        })
    }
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
    let mut builder = EpisodeDataBuilder::new(inputs);
    for path in paths {
        let (meta, frames) = crate::record::read_episode(path)?;
        builder.push(&Episode {
            path: path.clone(),
            meta,
            frames,
        })?;
    }
    builder.finish(dir)
}

/// Training data from loaded demonstrations with the cloud and image `inputs` name: the
/// camera-frame cloud of the recorded view (`ego_cloud`, or `third_cloud` for third-person
/// recordings), DP3's `world_cloud`, or the 224 x 224 `rgb`. A frame without what is needed is
/// an error naming the episode file and frame; so is a set of episodes recorded through different
/// cameras. The camera is stored with the trained policy, and unknown when a recording does not
/// say it.
pub fn episode_data_from_dataset(
    ds: &Dataset,
    inputs: &PolicyInputs,
) -> Result<EpisodeData, DatasetError> {
    let mut builder = EpisodeDataBuilder::new(inputs);
    for ep in ds.episodes() {
        builder.push(ep)?;
    }
    builder.finish(ds.dir())
}
