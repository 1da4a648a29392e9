//! The one episode recorder: demonstrations, evaluation and deployment all write their MCAP
//! episodes through it (the same meta, the same frame layout, a closing frame for events that
//! came after the last tick).

use std::path::{Path, PathBuf};

use crate::record::{EpisodeMeta, EpisodeWriter, FrameRecord, RecordError, WorldPose};
use crate::sim::Simulator;

/// The last frame's time line, for the closing frame.
struct Last {
    tick: u64,
    time: f64,
    state: Vec<f32>,
    action: Vec<f32>,
}

pub struct EpisodeRecorder {
    writer: EpisodeWriter,
    last: Option<Last>,
}

impl EpisodeRecorder {
    /// Starts `path` (written as `path.partial`, renamed on [`Self::finish`]).
    pub fn create(path: &Path, meta: &EpisodeMeta) -> Result<Self, RecordError> {
        Ok(Self {
            writer: EpisodeWriter::create(path, meta)?,
            last: None,
        })
    }

    pub fn write(&mut self, frame: &FrameRecord) -> Result<(), RecordError> {
        self.writer.write_frame(frame)?;
        self.last = Some(Last {
            tick: frame.tick,
            time: frame.time,
            state: frame.state.clone(),
            action: frame.action.clone(),
        });
        Ok(())
    }

    /// Completes the file. `events` that came after the last tick (a deployment's hold and
    /// disable) go into one closing frame, one period later, so a stopped run shows why.
    pub fn finish(
        mut self,
        events: Vec<serde_json::Value>,
        period: f64,
    ) -> Result<PathBuf, RecordError> {
        if !events.is_empty() {
            if let Some(last) = self.last.take() {
                self.writer.write_frame(&FrameRecord {
                    state: last.state,
                    action: last.action,
                    events,
                    ..FrameRecord::empty(last.tick + 1, last.time + period)
                })?;
            }
        }
        self.writer.finish()
    }
}

/// Ground-truth poses recorded each tick: the given camera optical frames, the robot's base,
/// torso and hand base links, and the objects.
pub fn world_poses(sim: &Simulator, cameras: &[(&str, rapier3d::math::Pose)]) -> Vec<WorldPose> {
    let wp = |name: &str, p: rapier3d::math::Pose| WorldPose {
        name: name.to_string(),
        parent: "world".into(),
        translation: [p.translation.x, p.translation.y, p.translation.z],
        rotation: [p.rotation.x, p.rotation.y, p.rotation.z, p.rotation.w],
    };
    let mut out: Vec<WorldPose> = cameras.iter().map(|(n, p)| wp(n, *p)).collect();
    let m = sim.model();
    for name in [
        "base_link",
        "torso_link",
        "L_hand_base_link",
        "R_hand_base_link",
    ] {
        if let Some(l) = m.link_id(name) {
            out.push(wp(name, sim.link_pose(l)));
        }
    }
    for (i, o) in sim.objects().iter().enumerate() {
        out.push(wp(&o.name, sim.object_pose(i)));
    }
    out
}
