//! A contact-free reaching trajectory: minimum-jerk segments in joint space between seeded poses
//! with both hands well above the table, the head looking around and the hands opening and closing.
//! `idp3 sim` and `idp3 bench sim` use it to measure speed and servo tracking without contact.

use crate::hardware::{Controller, ControllerError, JointState};
use crate::robot::JointLayout;
use crate::util::rng::Rng;

/// Waypoint channel values (name, low, high): each waypoint draws uniformly in these ranges.
/// Shoulder pitch forward and elbow partly bent keep the hands 0.3 m or more above a 0.72 m table
/// for any lift in the default range.
const WAYPOINT_RANGES: &[(&str, f32, f32)] = &[
    ("waist_pitch", 0.0, 0.15),
    ("head_pitch", 0.2, 0.5),
    ("head_yaw", -0.35, 0.35),
    ("left_shoulder_pitch", -1.1, -0.7),
    ("left_shoulder_roll", 0.05, 0.4),
    ("left_shoulder_yaw", -0.3, 0.3),
    ("left_elbow_pitch", -0.9, -0.4),
    ("left_wrist_yaw", -0.5, 0.5),
    ("left_wrist_roll", -0.3, 0.3),
    ("left_wrist_pitch", -0.3, 0.3),
    ("right_shoulder_pitch", -1.1, -0.7),
    ("right_shoulder_roll", -0.4, -0.05),
    ("right_shoulder_yaw", -0.3, 0.3),
    ("right_elbow_pitch", -0.9, -0.4),
    ("right_wrist_yaw", -0.5, 0.5),
    ("right_wrist_roll", -0.3, 0.3),
    ("right_wrist_pitch", -0.3, 0.3),
];

pub struct ReachingTrajectory {
    layout: JointLayout,
    seed: u64,
    segment_seconds: f64,
    period: f64,
    start: Vec<f32>,
    waypoints: Vec<Vec<f32>>,
}

fn min_jerk(s: f64) -> f64 {
    let s = s.clamp(0.0, 1.0);
    s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)
}

impl ReachingTrajectory {
    /// A trajectory over `layout` commanded once per `period` seconds.
    pub fn new(layout: JointLayout, seed: u64, period: f64) -> Self {
        Self {
            layout,
            seed,
            segment_seconds: 1.6,
            period,
            start: Vec::new(),
            waypoints: Vec::new(),
        }
    }

    fn waypoint(&self, k: usize) -> Vec<f32> {
        let mut rng = Rng::derive(self.seed.wrapping_add(k as u64), "reaching-waypoint");
        let mut w = self.start.clone();
        for &(name, lo, hi) in WAYPOINT_RANGES {
            if let Some(i) = self.layout.index_of(name) {
                w[i] = rng.range(lo as f64, hi as f64) as f32;
            }
        }
        let grip = rng.range(0.2, 1.0) as f32;
        for (i, c) in self.layout.channels().iter().enumerate() {
            if c.name.contains("_hand_") {
                w[i] = if k.is_multiple_of(2) { grip } else { 1.0 };
            }
        }
        w
    }

    /// Channel targets at time `t` (s) after the start.
    pub fn at(&mut self, t: f64) -> Vec<f32> {
        let seg = (t / self.segment_seconds).floor().max(0.0) as usize;
        while self.waypoints.len() <= seg + 1 {
            let k = self.waypoints.len();
            let w = if k == 0 {
                self.start.clone()
            } else {
                self.waypoint(k)
            };
            self.waypoints.push(w);
        }
        let s = min_jerk(t / self.segment_seconds - seg as f64) as f32;
        let (a, b) = (&self.waypoints[seg], &self.waypoints[seg + 1]);
        a.iter().zip(b).map(|(x, y)| x + (y - x) * s).collect()
    }
}

impl Controller for ReachingTrajectory {
    fn reset(&mut self, state: &JointState) {
        self.start = state.positions.clone();
        self.waypoints.clear();
    }

    fn act(
        &mut self,
        tick: u64,
        _time: f64,
        _state: &JointState,
    ) -> Result<Vec<f32>, ControllerError> {
        // Targets for the end of this tick: the servo ramps towards them over the period.
        Ok(self.at((tick + 1) as f64 * self.period))
    }
}
