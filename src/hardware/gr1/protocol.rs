//! The Fourier GR1 robot server's client protocol (fourier-grx 0.2 over zenoh 0.11, reference
//! section 3.2), as pure data: key expressions, payload codecs and the mapping between the
//! robot's 32-joint vector and our named channels.
//!
//! Robot order: 0-11 legs, 12-14 waist yaw/pitch/roll, 15-17 head pitch/roll/yaw, 18-24 left arm
//! (shoulder pitch, roll, yaw, elbow, wrist yaw, roll, pitch), 25-31 right arm. Our state layout
//! starts with the same 20 upper-body joints in the same order, so robot joint `12 + i` is our
//! channel `i` for `i < 20`; hands are not on the server (they are Inspire hands over UDP).
//!
//! Legs are never commanded, by construction: a [`Gr1Command`] is built from [`UpperBody`] targets
//! (20 values, no leg field) plus a [`LegEcho`] that only [`decode_joint_state`] can produce, so the
//! leg slots of the published 32-vector always carry the legs' own measured angles back.
//!
//! Units: state arrives in degrees (deg/s); commands are published in radians, as
//! fourier-grx-client 0.2 does ("all user-facing interfaces default to radians"). The older
//! `robot_rcs` 1.9 that iDP3 ran speaks a different protocol (it subscribes `{ns}/control/joints`,
//! takes degrees and has no `control/modes` service); it is not supported.
//!
//! Sources (FFTAI/fourier-grx-client at 94b14a1, 0.2.0a8, `src/fourier_grx_client/`):
//! - the namespace (`gr/<GRX_ROBOT_ID>` or `~/.fourier/robot_id.yaml`, bare `gr` "not
//!   recommended"): `client.py`, `RobotClient._retrieve_namespace`;
//! - state keys: `RobotClient.__init__` subscribes `{ns}/joint/*` and `_state_callback` files
//!   each sample under its last key segment (`position`, `velocity`); degrees, converted with
//!   `np.deg2rad` in `joint_positions` / `joint_velocities`;
//! - the command key `{ns}/control/joints/position`, radians as given (`control_joints`,
//!   `degrees=False`), a numpy array (so a msgpack-numpy map); publishers REAL_TIME / DROP in
//!   `__init__`;
//! - services: `control/enable` with "ON" / "OFF" (`set_enable`), `control/gains` with the
//!   `pd_control_kp` / `pd_control_kd` map of 32-arrays (`set_gains`), `control/modes` with 32
//!   integers (`set_control_modes`), `robot/info` (`liveness_check`); msgpack after
//!   `msgpack_numpy.patch()` (`utils.py`, `Serde.pack`);
//! - the mode values (`utils.py`, `ControlMode`) and the joint order (`client.py`, the
//!   `move_joints` docstring; `utils.py`, `ControlGroup`).
//!
//! Unverified (no public server source): which unit the server expects on
//! `control/joints/position` beyond what the client sends, whether it accepts plain msgpack
//! lists, and what `robot/info` replies.

use serde::{Deserialize, Serialize};

use super::msgpack::{self, MsgpackError, Value};

/// Joints in the robot's vector.
pub const ROBOT_JOINTS: usize = 32;
/// Index of the first upper-body joint (waist yaw) in the robot's vector.
pub const UPPER_START: usize = 12;
/// Upper-body joints the server drives for us: waist 3, head 3, arms 7 + 7.
pub const UPPER_JOINTS: usize = 20;

/// The robot's names of its 32 joints, in its order.
pub const ROBOT_JOINT_NAMES: [&str; ROBOT_JOINTS] = [
    "left_hip_roll",
    "left_hip_yaw",
    "left_hip_pitch",
    "left_knee_pitch",
    "left_ankle_pitch",
    "left_ankle_roll",
    "right_hip_roll",
    "right_hip_yaw",
    "right_hip_pitch",
    "right_knee_pitch",
    "right_ankle_pitch",
    "right_ankle_roll",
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
];

/// The robot index of one of our channel names (`None` for hand channels, which the server does
/// not carry).
pub fn robot_index(channel: &str) -> Option<usize> {
    ROBOT_JOINT_NAMES[UPPER_START..]
        .iter()
        .position(|n| *n == channel)
        .map(|i| UPPER_START + i)
}

/// Whether robot joint `i` is a leg joint (never commanded).
pub fn is_leg(i: usize) -> bool {
    i < UPPER_START
}

/// Key expressions under the server's namespace (`gr` unless `GRX_ROBOT_ID` says otherwise).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Topics {
    pub namespace: String,
}

impl Default for Topics {
    fn default() -> Self {
        Self {
            namespace: "gr".into(),
        }
    }
}

impl Topics {
    fn key(&self, rest: &str) -> String {
        format!("{}/{rest}", self.namespace)
    }
    /// State, 32 values in degrees (subscribe).
    pub fn joint_position(&self) -> String {
        self.key("joint/position")
    }
    /// State, 32 values in degrees per second (subscribe).
    pub fn joint_velocity(&self) -> String {
        self.key("joint/velocity")
    }
    /// Position command, the full 32-vector (publish).
    pub fn command_position(&self) -> String {
        self.key("control/joints/position")
    }
    /// Service: "ON" / "OFF" enables or disables all motors.
    pub fn enable(&self) -> String {
        self.key("control/enable")
    }
    /// Service: get (no value) or set the PD gain arrays.
    pub fn gains(&self) -> String {
        self.key("control/gains")
    }
    /// Service: 32 control-mode integers.
    pub fn modes(&self) -> String {
        self.key("control/modes")
    }
    /// Service: liveness / robot description.
    pub fn info(&self) -> String {
        self.key("robot/info")
    }
}

/// Control modes of the `control/modes` service.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(i64)]
pub enum ControlMode {
    None = 0,
    Current = 1,
    Effort = 2,
    Velocity = 3,
    Position = 4,
    Pd = 9,
    Other = 10,
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum Gr1ProtocolError {
    #[error("topic {topic}: {source}")]
    Payload { topic: String, source: MsgpackError },
    #[error("topic {topic}: {got} values, the robot has {expected} joints")]
    Width {
        topic: String,
        got: usize,
        expected: usize,
    },
    #[error("topic {topic}: joint {joint} ('{name}') is {value}, not finite")]
    NonFinite {
        topic: String,
        joint: usize,
        name: &'static str,
        value: f64,
    },
    #[error("service {service}: unexpected reply {reply}")]
    Reply { service: String, reply: String },
}

/// The measured legs, only obtainable from a decoded state: the one way to fill a command's leg
/// slots, so the legs are told to stay where they are.
#[derive(Clone, Debug, PartialEq)]
pub struct LegEcho([f64; UPPER_START]);

impl LegEcho {
    pub fn degrees(&self) -> &[f64; UPPER_START] {
        &self.0
    }
}

/// A decoded joint-position sample: the 20 upper-body joints in radians, and the legs echo.
#[derive(Clone, Debug, PartialEq)]
pub struct Gr1State {
    pub upper_rad: [f64; UPPER_JOINTS],
    pub legs: LegEcho,
}

/// Decodes a state sample (32 values in degrees; a msgpack array or a msgpack-numpy ndarray).
pub fn decode_joint_vector(topic: &str, payload: &[u8]) -> Result<[f64; 32], Gr1ProtocolError> {
    let wrap = |source| Gr1ProtocolError::Payload {
        topic: topic.into(),
        source,
    };
    let v = msgpack::decode(payload).map_err(wrap)?;
    let values = msgpack::to_f64_vec(&v).map_err(wrap)?;
    let arr: [f64; 32] = values
        .as_slice()
        .try_into()
        .map_err(|_| Gr1ProtocolError::Width {
            topic: topic.into(),
            got: values.len(),
            expected: ROBOT_JOINTS,
        })?;
    if let Some(j) = arr.iter().position(|v| !v.is_finite()) {
        return Err(Gr1ProtocolError::NonFinite {
            topic: topic.into(),
            joint: j,
            name: ROBOT_JOINT_NAMES[j],
            value: arr[j],
        });
    }
    Ok(arr)
}

/// A position state sample, degrees to radians.
pub fn decode_joint_state(topic: &str, payload: &[u8]) -> Result<Gr1State, Gr1ProtocolError> {
    let deg = decode_joint_vector(topic, payload)?;
    let mut upper_rad = [0.0; UPPER_JOINTS];
    for (i, q) in upper_rad.iter_mut().enumerate() {
        *q = deg[UPPER_START + i].to_radians();
    }
    let mut legs = [0.0; UPPER_START];
    legs.copy_from_slice(&deg[..UPPER_START]);
    Ok(Gr1State {
        upper_rad,
        legs: LegEcho(legs),
    })
}

/// Upper-body targets in radians, our channel order 0..20 (= robot joints 12..32).
#[derive(Clone, Debug, PartialEq)]
pub struct UpperBody(pub [f64; UPPER_JOINTS]);

/// A full 32-joint position command whose leg slots are the measured legs.
#[derive(Clone, Debug, PartialEq)]
pub struct Gr1Command {
    values: [f64; ROBOT_JOINTS],
}

impl Gr1Command {
    /// The command in radians: the upper-body targets, and the measured legs (degrees in the
    /// state) converted back.
    pub fn new(upper: &UpperBody, legs: &LegEcho) -> Self {
        let mut values = [0.0; ROBOT_JOINTS];
        for (i, v) in legs.0.iter().enumerate() {
            values[i] = v.to_radians();
        }
        values[UPPER_START..].copy_from_slice(&upper.0);
        Self { values }
    }

    pub fn values(&self) -> &[f64; ROBOT_JOINTS] {
        &self.values
    }

    /// The publication payload: a msgpack-numpy float64 array, as the Python client sends it.
    pub fn encode(&self) -> Vec<u8> {
        msgpack::encode(&msgpack::ndarray_f64(&self.values))
    }
}

/// The `control/enable` query value.
pub fn encode_enable(on: bool) -> Vec<u8> {
    msgpack::encode(&Value::from(if on { "ON" } else { "OFF" }))
}

/// PD gains for the `control/gains` set query: a map of 32-arrays.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Gains {
    pub pd_control_kp: Vec<f64>,
    pub pd_control_kd: Vec<f64>,
}

impl Gains {
    pub fn encode(&self) -> Vec<u8> {
        msgpack::encode(&Value::Map(vec![
            (
                Value::from("pd_control_kp"),
                msgpack::ndarray_f64(&self.pd_control_kp),
            ),
            (
                Value::from("pd_control_kd"),
                msgpack::ndarray_f64(&self.pd_control_kd),
            ),
        ]))
    }

    pub fn decode(service: &str, payload: &[u8]) -> Result<Self, Gr1ProtocolError> {
        let wrap = |source| Gr1ProtocolError::Payload {
            topic: service.into(),
            source,
        };
        let v = msgpack::decode(payload).map_err(wrap)?;
        let field = |name: &str| -> Result<Vec<f64>, Gr1ProtocolError> {
            let x = msgpack::get(&v, name).ok_or_else(|| Gr1ProtocolError::Reply {
                service: service.into(),
                reply: format!("no `{name}` in the gains map"),
            })?;
            msgpack::to_f64_vec(x).map_err(wrap)
        };
        Ok(Self {
            pd_control_kp: field("pd_control_kp")?,
            pd_control_kd: field("pd_control_kd")?,
        })
    }
}

/// The `control/modes` set value: one mode per joint; legs are left at NONE.
pub fn encode_modes(upper: ControlMode) -> Vec<u8> {
    let modes = (0..ROBOT_JOINTS)
        .map(|i| {
            Value::from(if is_leg(i) {
                ControlMode::None as i64
            } else {
                upper as i64
            })
        })
        .collect();
    msgpack::encode(&Value::Array(modes))
}
