//! The content of a recording, independent of the file format.

use serde::{Deserialize, Serialize};

use crate::sensor::pointcloud::Point;
pub use crate::sensor::RgbImage;

/// A named ground-truth pose in the world frame (a robot link, an object, a camera).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct WorldPose {
    pub name: String,
    /// The parent frame's name ("world" for world poses).
    pub parent: String,
    pub translation: [f32; 3],
    /// Unit quaternion x, y, z, w.
    pub rotation: [f32; 4],
}

/// Everything one control tick records: what iDP3 records, plus the simulator's ground truth.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FrameRecord {
    /// Control tick index within the episode (0, 1, ...).
    pub tick: u64,
    /// Simulated time of the observation (s).
    pub time: f64,
    /// The 32-d state (`robot::layout::STATE_CHANNELS`).
    pub state: Vec<f32>,
    /// The 25-d action: absolute joint targets (`robot::layout::ACTION_CHANNELS`).
    pub action: Vec<f32>,
    /// The egocentric cloud in the head camera's optical frame (iDP3), xyz (m) + rgb (0-255).
    pub ego_cloud: Vec<Point>,
    /// The third-person camera's cloud in its optical frame, when that view is recorded.
    pub third_cloud: Option<Vec<Point>>,
    /// DP3's world-frame, workspace-cropped, farthest-point-sampled cloud of the recorded view.
    pub world_cloud: Option<Vec<Point>>,
    /// The 224 x 224 RGB image of the recorded view (the image baseline's input).
    pub rgb: Option<RgbImage>,
    /// Task-monitor events that happened during this tick (JSON objects, one per event).
    pub events: Vec<serde_json::Value>,
    /// Ground-truth poses: camera optical frames, robot links and objects.
    pub poses: Vec<WorldPose>,
}

impl FrameRecord {
    /// A tick with nothing recorded yet, filled in field by field.
    pub fn empty(tick: u64, time: f64) -> Self {
        Self {
            tick,
            time,
            state: Vec::new(),
            action: Vec::new(),
            ego_cloud: Vec::new(),
            third_cloud: None,
            world_cloud: None,
            rgb: None,
            events: Vec::new(),
            poses: Vec::new(),
        }
    }
}

/// The header of one episode file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeMeta {
    /// Task name (`pick_place`, `pour`, `wipe`).
    pub task: String,
    /// Scene name and the file it came from.
    pub scene: String,
    pub scene_file: String,
    /// The seed of this episode.
    pub seed: u64,
    /// Recorded view (`ego` or `third`).
    pub view: String,
    /// Control period (s).
    pub control_period: f64,
    /// The resolved configuration that produced the episode, as JSON.
    pub config: serde_json::Value,
    /// `CARGO_PKG_VERSION` of the crate that wrote the file.
    pub crate_version: String,
    /// Names of the 32 state and 25 action channels, in order.
    pub state_names: Vec<String>,
    pub action_names: Vec<String>,
}
