//! Demonstration recordings: one MCAP file per episode with Foxglove's well-known schemas, so a
//! recording opens in Foxglove or Rerun as it is, and a reader that loads a dataset directory for
//! training.
//!
//! - [`frame`]: what one control tick records ([`FrameRecord`]) and the episode header ([`EpisodeMeta`]).
//! - [`encode`]: [`encode::FrameEncoder`], one tick as the encoded message of each topic (the
//!   file and the live view send the same bytes).
//! - [`writer`]: [`EpisodeWriter`], which writes one episode atomically (a complete file or none)
//!   and byte-for-byte deterministically.
//! - [`reader`]: [`read_episode`], which reconstructs exactly what was written, and [`Dataset`],
//!   a directory of episodes with random access to frames.
//! - [`foxglove`]: the Foxglove schemas the recordings use, from Foxglove's SDK (message types,
//!   protobuf encoding, descriptor sets).
//!
//! Topics of an episode file (log time = publish time = simulated time in ns, sequence = tick):
//!
//! | topic | encoding | schema |
//! | --- | --- | --- |
//! | `/idp3/tick` | json | `idp3.Tick` (jsonschema): tick, time, exact bit patterns |
//! | `/joint_states` | protobuf | `foxglove.JointStates` (state channels) |
//! | `/action/joint_targets` | protobuf | `foxglove.JointStates` (action channels) |
//! | `/tf` | protobuf | `foxglove.FrameTransforms` (ground-truth poses) |
//! | `/camera/ego/points` | protobuf | `foxglove.PointCloud`, frame `head_camera_optical_frame` |
//! | `/camera/third/points` | protobuf | `foxglove.PointCloud`, frame `third_person_optical_frame` |
//! | `/world/points` | protobuf | `foxglove.PointCloud`, frame `world` |
//! | `/camera/rgb` | protobuf | `foxglove.RawImage`, `rgb8` |
//! | `/task/events` | json | `idp3.TaskEvent` (jsonschema), one message per event |
//!
//! The episode header is the metadata record `episode` and the attachment `episode_meta.json`.

use std::path::PathBuf;

pub mod encode;
pub mod foxglove;
pub mod frame;
pub mod reader;
pub mod writer;

pub use frame::{EpisodeMeta, FrameRecord, RgbImage, WorldPose};
pub use reader::{episode_paths, read_episode, Dataset, Episode};
pub use writer::EpisodeWriter;

/// Why a recording could not be written or read. Every variant names the file (or directory)
/// concerned, so a failure in a dataset of hundreds of episodes points at the culprit.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    /// The operating system refused an operation (open, write, fsync, rename, list).
    #[error("{}: {message}: {source}", file.display())]
    Io {
        file: PathBuf,
        message: String,
        #[source]
        source: std::io::Error,
    },
    /// The file is not a complete, intact MCAP recording (bad magic, truncated, CRC mismatch,
    /// undecodable message).
    #[error("{}: corrupt or truncated recording: {message}", file.display())]
    Corrupt { file: PathBuf, message: String },
    /// The file is a valid MCAP file but not an episode this crate can read (missing metadata,
    /// unknown format version, unexpected message layout).
    #[error("{}: not a readable episode recording: {message}", file.display())]
    Format { file: PathBuf, message: String },
    /// The frame or header handed to the writer cannot be recorded faithfully.
    #[error("{}: cannot record: {message}", file.display())]
    Invalid { file: PathBuf, message: String },
    /// A dataset directory holds no `*.mcap` recordings.
    #[error("{}: {message}", file.display())]
    NoRecordings { file: PathBuf, message: String },
}

impl RecordError {
    /// The file or directory the error is about.
    pub fn file(&self) -> &std::path::Path {
        match self {
            RecordError::Io { file, .. }
            | RecordError::Corrupt { file, .. }
            | RecordError::Format { file, .. }
            | RecordError::Invalid { file, .. }
            | RecordError::NoRecordings { file, .. } => file,
        }
    }
}
