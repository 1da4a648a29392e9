//! Named joint layouts. iDP3 observes a 32-d state and commands a 25-d action (reference section 3);
//! both are lists of channel names here, resolved against the URDF by name, never by index arithmetic.
//!
//! A channel is one value of those vectors. Body channels are joint angles in radians. Hand channels
//! are Inspire opening values in [0, 1] (1 = fully open, 0 = closed: the `ANGLE_ACT / 1000` that iDP3
//! records); they map linearly onto the hand's actuated URDF joint, `q = upper - u (upper - lower)`,
//! as Fourier's teleoperation remaps radians to hand units.

use super::{JointId, RobotError, RobotModel};

/// How a channel value relates to its URDF joint position.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum ChannelUnit {
    /// The channel is the joint angle (rad).
    Radians,
    /// The channel is the Inspire opening u in [0, 1]: q = upper - u (upper - lower).
    HandOpening { lower: f32, upper: f32 },
}

impl ChannelUnit {
    pub fn to_joint(self, value: f32) -> f32 {
        match self {
            ChannelUnit::Radians => value,
            ChannelUnit::HandOpening { lower, upper } => upper - value * (upper - lower),
        }
    }

    pub fn from_joint(self, q: f32) -> f32 {
        match self {
            ChannelUnit::Radians => q,
            ChannelUnit::HandOpening { lower, upper } => (upper - q) / (upper - lower),
        }
    }

    /// Converts a joint speed (rad/s) into channel units per second.
    pub fn speed_from_joint(self, qd: f32) -> f32 {
        match self {
            ChannelUnit::Radians => qd,
            ChannelUnit::HandOpening { lower, upper } => -qd / (upper - lower),
        }
    }
}

/// One resolved channel.
#[derive(Clone, Debug)]
pub struct Channel {
    pub name: &'static str,
    pub joint: JointId,
    pub unit: ChannelUnit,
    /// Position limits in channel units (ordered low, high).
    pub lower: f32,
    pub upper: f32,
    /// Speed limit in channel units per second.
    pub max_speed: f32,
    pub effort: f32,
}

/// The 32 channels of the iDP3 state vector, in its order (reference 3.3): waist yaw, pitch, roll;
/// head pitch, roll, yaw; left arm 7; right arm 7; left hand 6; right hand 6. Within a hand the
/// Inspire register order: little, ring, middle, index, thumb bend, thumb rotation.
pub const STATE_CHANNELS: [&str; 32] = [
    "waist_yaw",
    "waist_pitch",
    "waist_roll",
    "head_pitch",
    "head_roll",
    "head_yaw",
    "left_shoulder_pitch",
    "left_shoulder_roll",
    "left_shoulder_yaw",
    "left_elbow_pitch",
    "left_wrist_yaw",
    "left_wrist_roll",
    "left_wrist_pitch",
    "right_shoulder_pitch",
    "right_shoulder_roll",
    "right_shoulder_yaw",
    "right_elbow_pitch",
    "right_wrist_yaw",
    "right_wrist_roll",
    "right_wrist_pitch",
    "left_hand_little",
    "left_hand_ring",
    "left_hand_middle",
    "left_hand_index",
    "left_hand_thumb_bend",
    "left_hand_thumb_rotation",
    "right_hand_little",
    "right_hand_ring",
    "right_hand_middle",
    "right_hand_index",
    "right_hand_thumb_bend",
    "right_hand_thumb_rotation",
];

/// The 25 channels of the iDP3 action vector (reference 3.4): waist pitch, head pitch, head yaw,
/// 5 joints per arm (shoulder pitch, roll, yaw, elbow, wrist yaw), 6 per hand.
pub const ACTION_CHANNELS: [&str; 25] = [
    "waist_pitch",
    "head_pitch",
    "head_yaw",
    "left_shoulder_pitch",
    "left_shoulder_roll",
    "left_shoulder_yaw",
    "left_elbow_pitch",
    "left_wrist_yaw",
    "right_shoulder_pitch",
    "right_shoulder_roll",
    "right_shoulder_yaw",
    "right_elbow_pitch",
    "right_wrist_yaw",
    "left_hand_little",
    "left_hand_ring",
    "left_hand_middle",
    "left_hand_index",
    "left_hand_thumb_bend",
    "left_hand_thumb_rotation",
    "right_hand_little",
    "right_hand_ring",
    "right_hand_middle",
    "right_hand_index",
    "right_hand_thumb_bend",
    "right_hand_thumb_rotation",
];

/// The URDF joint behind a channel name and whether it is a hand opening.
fn channel_joint(name: &str) -> Option<(String, bool)> {
    for (side, prefix) in [("left_hand_", "L_"), ("right_hand_", "R_")] {
        if let Some(dof) = name.strip_prefix(side) {
            let joint = match dof {
                "little" => "pinky_proximal",
                "ring" => "ring_proximal",
                "middle" => "middle_proximal",
                "index" => "index_proximal",
                "thumb_bend" => "thumb_proximal_pitch",
                "thumb_rotation" => "thumb_proximal_yaw",
                _ => return None,
            };
            return Some((format!("{prefix}{joint}_joint"), true));
        }
    }
    Some((format!("{name}_joint"), false))
}

/// An ordered list of resolved channels.
#[derive(Clone, Debug)]
pub struct JointLayout {
    channels: Vec<Channel>,
}

impl JointLayout {
    /// Resolves `names` against `model`.
    pub fn new(model: &RobotModel, names: &[&'static str]) -> Result<Self, RobotError> {
        let mut channels = Vec::with_capacity(names.len());
        for &name in names {
            let err = |message: String| RobotError::Layout {
                channel: name.to_string(),
                message,
            };
            let (joint_name, is_hand) =
                channel_joint(name).ok_or_else(|| err("unknown hand channel".into()))?;
            let joint = model
                .joint_id(&joint_name)
                .ok_or_else(|| err(format!("URDF has no joint '{joint_name}'")))?;
            let limits = model.joints[joint]
                .limits
                .ok_or_else(|| err(format!("joint '{joint_name}' is not actuated")))?;
            let unit = if is_hand {
                ChannelUnit::HandOpening {
                    lower: limits.lower,
                    upper: limits.upper,
                }
            } else {
                ChannelUnit::Radians
            };
            let (a, b) = (unit.from_joint(limits.lower), unit.from_joint(limits.upper));
            channels.push(Channel {
                name,
                joint,
                unit,
                lower: a.min(b),
                upper: a.max(b),
                max_speed: unit.speed_from_joint(limits.velocity).abs(),
                effort: limits.effort,
            });
        }
        Ok(Self { channels })
    }

    /// The 32-d iDP3 state layout; also the layout of every command sent through the HAL.
    pub fn state32(model: &RobotModel) -> Result<Self, RobotError> {
        Self::new(model, &STATE_CHANNELS)
    }

    /// The 25-d iDP3 action layout.
    pub fn action25(model: &RobotModel) -> Result<Self, RobotError> {
        Self::new(model, &ACTION_CHANNELS)
    }

    pub fn len(&self) -> usize {
        self.channels.len()
    }

    pub fn is_empty(&self) -> bool {
        self.channels.is_empty()
    }

    pub fn channels(&self) -> &[Channel] {
        &self.channels
    }

    pub fn names(&self) -> Vec<&'static str> {
        self.channels.iter().map(|c| c.name).collect()
    }

    pub fn index_of(&self, name: &str) -> Option<usize> {
        self.channels.iter().position(|c| c.name == name)
    }

    /// For every channel of `self`, its index in `other` (None where `other` lacks it).
    pub fn mapping_into(&self, other: &JointLayout) -> Vec<Option<usize>> {
        self.channels
            .iter()
            .map(|c| other.index_of(c.name))
            .collect()
    }

    /// Copies the channels `values` (in `self` order) into `dst` (in `other` order), by name.
    /// Channels of `other` that `self` lacks keep their value in `dst`.
    pub fn scatter_into(&self, values: &[f32], other: &JointLayout, dst: &mut [f32]) {
        for (c, v) in self.channels.iter().zip(values) {
            if let Some(i) = other.index_of(c.name) {
                dst[i] = *v;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hand_opening_round_trips_and_is_open_at_one() {
        let u = ChannelUnit::HandOpening {
            lower: 0.0,
            upper: 1.7,
        };
        assert_eq!(u.to_joint(1.0), 0.0);
        assert!((u.to_joint(0.0) - 1.7).abs() < 1e-6);
        for x in [0.0f32, 0.25, 0.8, 1.0] {
            assert!((u.from_joint(u.to_joint(x)) - x).abs() < 1e-6);
        }
    }
}
