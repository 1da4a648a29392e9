//! The real GR1 as a HAL backend: the body through the Fourier robot server (pub/sub and queries
//! over a [`Gr1Transport`]), the two Inspire hands over UDP ([`HandLink`]).
//!
//! The transport is a small trait so the backend logic (unit conversion, the leg echo, services,
//! a dropped connection) is compiled and tested everywhere against an in-process stand-in; the
//! zenoh 0.11 implementation is behind the `gr1` cargo feature ([`open_zenoh`]).

pub mod hands;
pub mod inspire;
pub mod msgpack;
pub mod protocol;
#[cfg(feature = "gr1")]
pub mod zenoh_transport;

use serde::{Deserialize, Serialize};

pub use self::hands::{HandOrder, HandStats, HandsConfig, InspireHands};
use self::inspire::DOF;
use self::protocol::{ControlMode, Gains, Gr1Command, Gr1State, Topics, UpperBody, UPPER_JOINTS};
use super::{
    Clock, HalError, JointCommander, JointState, JointStateReader, MotorPower, PowerState,
    RobotBackend,
};
use crate::robot::{JointLayout, RobotModel};

/// Transport errors; [`TransportError::Disconnected`] turns into a clean stop.
#[derive(Debug, thiserror::Error, Clone, PartialEq)]
pub enum TransportError {
    #[error("connection to the robot server lost: {0}")]
    Disconnected(String),
    #[error("query {key}: no reply within {timeout_ms} ms")]
    Timeout { key: String, timeout_ms: u64 },
    #[error("{key}: {message}")]
    Other { key: String, message: String },
}

/// What the backend needs from a pub/sub + query transport (zenoh on the robot).
pub trait Gr1Transport: Send {
    /// Starts receiving samples on `key`.
    fn subscribe(&mut self, key: &str) -> Result<(), TransportError>;
    /// The newest sample on a subscribed key since the previous call, if any arrived.
    fn take_latest(&mut self, key: &str) -> Result<Option<Vec<u8>>, TransportError>;
    fn publish(&mut self, key: &str, payload: &[u8]) -> Result<(), TransportError>;
    /// A service call: the first reply's payload.
    fn query(&mut self, key: &str, value: Option<&[u8]>) -> Result<Vec<u8>, TransportError>;
}

/// The robot server side of the configuration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Gr1Config {
    /// The robot PC running `grx run`.
    pub ip: String,
    pub port: u16,
    /// The server's namespace, required (no default: a wrong one silently subscribes to nothing).
    /// fourier-grx-client uses `gr/<robot_id>` (`GRX_ROBOT_ID` or `~/.fourier/robot_id.yaml`)
    /// and calls the bare `gr` not recommended; Fourier's teleoperation uses `gr/daq`.
    pub namespace: String,
    /// The `control/modes` mode set before enabling: `position` (the server's position servo)
    /// or `pd` (its PD law with `gains`). Neither is verified against a robot: no public example
    /// streams positions in either (iDP3 ran `robot_rcs`, which has no modes service).
    pub control_mode: Gr1ControlMode,
    /// PD gains sent before enabling (32 each, robot order), only with `control_mode = "pd"`
    /// (they mean nothing in position mode); iDP3's deploy sets kp 0.2 / kd 0.02 on the arm
    /// joints (0.35 / 0.02 on the wrists).
    pub gains: Option<Gains>,
    /// Query timeout (ms).
    pub query_timeout_ms: u64,
    /// How long to wait for the first joint state at connect (s).
    pub first_state_timeout: f64,
}

impl Default for Gr1Config {
    fn default() -> Self {
        Self {
            ip: "192.168.137.252".into(),
            port: 7447,
            namespace: String::new(),
            control_mode: Gr1ControlMode::Position,
            gains: None,
            query_timeout_ms: 2000,
            first_state_timeout: 2.0,
        }
    }
}

/// The server-side control mode (`control/modes`) the backend sets before enabling.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Gr1ControlMode {
    #[default]
    Position,
    Pd,
}

impl Gr1Config {
    /// What connecting to a robot needs beyond a parseable config: a namespace, and gains exactly
    /// when the mode uses them.
    pub fn check_for_robot(&self) -> Result<(), HalError> {
        let bad = |message: String| HalError::Backend {
            backend: "gr1".into(),
            message,
        };
        let ns = self.namespace.trim();
        if ns.is_empty() {
            return Err(bad(
                "`robot.namespace` is not set: give the robot server's namespace, \
                 e.g. \"gr/<robot_id>\" (fourier-grx-client: GRX_ROBOT_ID or \
                 ~/.fourier/robot_id.yaml) or \"gr/daq\" (Fourier's teleoperation)"
                    .into(),
            ));
        }
        if ns.starts_with('/') || ns.ends_with('/') || ns != self.namespace {
            return Err(bad(format!(
                "`robot.namespace` = \"{}\": no leading or trailing '/' or spaces",
                self.namespace
            )));
        }
        match (self.control_mode, &self.gains) {
            (Gr1ControlMode::Position, Some(_)) => Err(bad(
                "`robot.gains` given with `robot.control_mode = \"position\"`: PD gains act only \
                 in PD mode; set control_mode = \"pd\" or remove the gains"
                    .into(),
            )),
            (Gr1ControlMode::Pd, None) => Err(bad(
                "`robot.control_mode = \"pd\"` needs `robot.gains` (pd_control_kp and \
                 pd_control_kd, 32 each)"
                    .into(),
            )),
            _ => Ok(()),
        }
    }

    /// The zenoh endpoint `tcp/<ip>:<port>`.
    pub fn endpoint(&self) -> String {
        format!("tcp/{}:{}", self.ip, self.port)
    }
}

/// The GR1 backend. `C` is the clock: [`super::WallClock`] on the robot, a manual clock in tests.
pub struct Gr1Backend<T, C> {
    transport: T,
    topics: Topics,
    config: Gr1Config,
    hands: InspireHands,
    clock: C,
    layout: JointLayout,
    state: Option<Gr1State>,
    velocity_rad: [f64; UPPER_JOINTS],
    stamp: f64,
    power: PowerState,
}

fn hal(e: TransportError) -> HalError {
    match e {
        TransportError::Disconnected(message) => HalError::Disconnected {
            backend: "gr1".into(),
            message,
        },
        other => HalError::Backend {
            backend: "gr1".into(),
            message: other.to_string(),
        },
    }
}

fn protocol_err(e: protocol::Gr1ProtocolError) -> HalError {
    HalError::Backend {
        backend: "gr1".into(),
        message: e.to_string(),
    }
}

impl<T: Gr1Transport, C: Clock> Gr1Backend<T, C> {
    /// Connects: checks the server is alive (`robot/info`), subscribes to the joint state and
    /// waits for the first sample. Motors are not touched until [`MotorPower::enable`].
    pub fn connect(
        mut transport: T,
        config: Gr1Config,
        mut hands: InspireHands,
        clock: C,
    ) -> Result<Self, HalError> {
        config.check_for_robot()?;
        let topics = Topics {
            namespace: config.namespace.clone(),
        };
        transport
            .query(&topics.info(), None)
            .map_err(|e| HalError::Disconnected {
                backend: "gr1".into(),
                message: format!(
                    "{} did not answer ({e}): is `robot.namespace` = \"{}\" the server's namespace?",
                    topics.info(),
                    config.namespace
                ),
            })?;
        transport.subscribe(&topics.joint_position()).map_err(hal)?;
        transport.subscribe(&topics.joint_velocity()).map_err(hal)?;
        hands.start()?;
        let model = RobotModel::default_gr1().map_err(|e| HalError::Backend {
            backend: "gr1".into(),
            message: e.to_string(),
        })?;
        let layout = JointLayout::state32(&model).map_err(|e| HalError::Backend {
            backend: "gr1".into(),
            message: e.to_string(),
        })?;
        let mut b = Self {
            transport,
            topics,
            config,
            hands,
            clock,
            layout,
            state: None,
            velocity_rad: [0.0; UPPER_JOINTS],
            stamp: 0.0,
            power: PowerState::Disabled,
        };
        let deadline = b.clock.now() + b.config.first_state_timeout;
        while b.state.is_none() {
            b.poll()?;
            if b.state.is_some() {
                break;
            }
            if b.clock.now() >= deadline {
                return Err(HalError::Disconnected {
                    backend: "gr1".into(),
                    message: format!(
                        "no joint state on {} within {} s",
                        b.topics.joint_position(),
                        b.config.first_state_timeout
                    ),
                });
            }
            let next = b.clock.now() + 0.01;
            b.clock.wait_until(next)?;
        }
        Ok(b)
    }

    /// Each hand's exchange counters and I/O time (None for an absent hand).
    pub fn hand_stats(&self) -> [Option<HandStats>; 2] {
        self.hands.stats()
    }

    /// Takes the newest samples; a new position sample is stamped with the backend clock.
    fn poll(&mut self) -> Result<(), HalError> {
        let pos_key = self.topics.joint_position();
        if let Some(p) = self.transport.take_latest(&pos_key).map_err(hal)? {
            self.state = Some(protocol::decode_joint_state(&pos_key, &p).map_err(protocol_err)?);
            self.stamp = self.clock.now();
        }
        let vel_key = self.topics.joint_velocity();
        if let Some(p) = self.transport.take_latest(&vel_key).map_err(hal)? {
            let deg = protocol::decode_joint_vector(&vel_key, &p).map_err(protocol_err)?;
            for (i, v) in self.velocity_rad.iter_mut().enumerate() {
                *v = deg[protocol::UPPER_START + i].to_radians();
            }
        }
        self.hands.read()
    }

    fn query(&mut self, key: String, value: &[u8]) -> Result<Vec<u8>, HalError> {
        tracing::info!(service = %key, "gr1 service call");
        self.transport.query(&key, Some(value)).map_err(hal)
    }

    /// Publishes the measured positions as targets (what Fourier's `abort()` does).
    fn publish_measured(&mut self) -> Result<(), HalError> {
        let state = self.state.clone().ok_or_else(|| HalError::Disconnected {
            backend: "gr1".into(),
            message: "no joint state to hold".into(),
        })?;
        let cmd = Gr1Command::new(&UpperBody(state.upper_rad), &state.legs);
        self.transport
            .publish(&self.topics.command_position(), &cmd.encode())
            .map_err(hal)
    }
}

impl<T: Gr1Transport, C: Clock> JointStateReader for Gr1Backend<T, C> {
    fn read_joint_state(&mut self) -> Result<JointState, HalError> {
        self.poll()?;
        let state = self.state.as_ref().ok_or_else(|| HalError::Disconnected {
            backend: "gr1".into(),
            message: "no joint state received".into(),
        })?;
        let mut positions = Vec::with_capacity(32);
        positions.extend(state.upper_rad.iter().map(|v| *v as f32));
        positions.extend(self.hands.openings().iter().flatten());
        let mut velocities: Vec<f32> = self.velocity_rad.iter().map(|v| *v as f32).collect();
        velocities.resize(32, 0.0);
        Ok(JointState {
            positions,
            velocities,
            stamp: self.stamp,
        })
    }
}

impl<T: Gr1Transport, C: Clock> JointCommander for Gr1Backend<T, C> {
    fn command_positions(&mut self, targets: &[f32]) -> Result<(), HalError> {
        if targets.len() != self.layout.len() {
            return Err(HalError::WidthMismatch {
                expected: self.layout.len(),
                got: targets.len(),
            });
        }
        if let Some(i) = targets.iter().position(|v| !v.is_finite()) {
            return Err(HalError::NonFiniteTarget {
                channel: self.layout.names()[i].into(),
                value: targets[i],
            });
        }
        if self.power == PowerState::Disabled {
            return Err(HalError::MotorsDisabled {
                backend: "gr1".into(),
            });
        }
        let legs =
            self.state
                .as_ref()
                .map(|s| s.legs.clone())
                .ok_or_else(|| HalError::Disconnected {
                    backend: "gr1".into(),
                    message: "no joint state yet: cannot fill the leg echo".into(),
                })?;
        let upper = UpperBody(std::array::from_fn(|i| targets[i] as f64));
        let cmd = Gr1Command::new(&upper, &legs);
        self.transport
            .publish(&self.topics.command_position(), &cmd.encode())
            .map_err(hal)?;
        self.hands.command(std::array::from_fn(|side| {
            std::array::from_fn(|k| targets[UPPER_JOINTS + side * DOF + k])
        }))?;
        self.power = PowerState::Enabled;
        Ok(())
    }
}

impl<T: Gr1Transport, C: Clock> Clock for Gr1Backend<T, C> {
    fn now(&self) -> f64 {
        self.clock.now()
    }
    fn wait_until(&mut self, t: f64) -> Result<(), HalError> {
        self.clock.wait_until(t)
    }
}

impl<T: Gr1Transport, C: Clock> RobotBackend for Gr1Backend<T, C> {
    fn name(&self) -> &str {
        "gr1"
    }
    fn layout(&self) -> &JointLayout {
        &self.layout
    }
}

impl<T: Gr1Transport, C: Clock> MotorPower for Gr1Backend<T, C> {
    /// Position mode for the upper body (legs NONE), the configured gains, then `control/enable
    /// ON`; the first published target is the measured pose, so enabling moves nothing.
    fn enable(&mut self) -> Result<(), HalError> {
        let modes = self.topics.modes();
        let mode = match self.config.control_mode {
            Gr1ControlMode::Position => ControlMode::Position,
            Gr1ControlMode::Pd => ControlMode::Pd,
        };
        self.query(modes, &protocol::encode_modes(mode))?;
        if let Some(g) = self.config.gains.clone() {
            let key = self.topics.gains();
            self.query(key, &g.encode())?;
        }
        self.publish_measured()?;
        let key = self.topics.enable();
        self.query(key, &protocol::encode_enable(true))?;
        self.power = PowerState::Enabled;
        Ok(())
    }

    fn hold(&mut self) -> Result<(), HalError> {
        self.publish_measured()?;
        self.power = PowerState::Holding;
        Ok(())
    }

    fn disable(&mut self) -> Result<(), HalError> {
        let key = self.topics.enable();
        let r = self.query(key, &protocol::encode_enable(false));
        self.power = PowerState::Disabled;
        r.map(|_| ())
    }

    fn power(&self) -> PowerState {
        self.power
    }
}

/// The zenoh 0.11 transport to `tcp/<ip>:<port>`; needs the `gr1` feature.
#[cfg(not(feature = "gr1"))]
pub fn open_zenoh(_config: &Gr1Config) -> Result<Box<dyn Gr1Transport>, HalError> {
    Err(HalError::FeatureMissing {
        feature: "gr1",
        what: "the GR1 backend (zenoh transport to the robot server)",
    })
}

#[cfg(feature = "gr1")]
pub fn open_zenoh(config: &Gr1Config) -> Result<Box<dyn Gr1Transport>, HalError> {
    config.check_for_robot()?;
    zenoh_transport::ZenohTransport::open(config).map(|t| Box::new(t) as Box<dyn Gr1Transport>)
}

impl Gr1Transport for Box<dyn Gr1Transport> {
    fn subscribe(&mut self, key: &str) -> Result<(), TransportError> {
        (**self).subscribe(key)
    }
    fn take_latest(&mut self, key: &str) -> Result<Option<Vec<u8>>, TransportError> {
        (**self).take_latest(key)
    }
    fn publish(&mut self, key: &str, payload: &[u8]) -> Result<(), TransportError> {
        (**self).publish(key, payload)
    }
    fn query(&mut self, key: &str, value: Option<&[u8]>) -> Result<Vec<u8>, TransportError> {
        (**self).query(key, value)
    }
}

/// At the end of a run, what the hands' exchanges met and cost goes to the log.
impl<T, C> Drop for Gr1Backend<T, C> {
    fn drop(&mut self) {
        for (side, stats) in ["left", "right"].iter().zip(self.hands.stats()) {
            if let Some(s) = stats {
                tracing::info!(
                    hand = side,
                    requests = s.requests,
                    retries = s.retries,
                    failures = s.failures,
                    stale = s.stale,
                    io_ms_mean = s.io_ms_total / s.ticks.max(1) as f64,
                    io_ms_max = s.io_ms_max,
                    "inspire hand exchanges over the run"
                );
            }
        }
    }
}

/// The real robot has no ground truth.
impl<T: Gr1Transport, C: Clock> super::GroundTruth for Gr1Backend<T, C> {}

/// The hands' ERROR and STATUS registers as last read, and their exchange counters.
impl<T: Gr1Transport, C: Clock> super::Diagnostics for Gr1Backend<T, C> {
    fn health(&self) -> Option<serde_json::Value> {
        let [l, r] = self.hands.stats();
        let regs = |s: Option<HandStats>| {
            s.map(|s| serde_json::json!({ "errors": s.errors, "status": s.status }))
        };
        Some(serde_json::json!({ "left_hand": regs(l), "right_hand": regs(r) }))
    }
    fn link_stats(&self) -> Option<serde_json::Value> {
        let [l, r] = self.hands.stats();
        Some(serde_json::json!({ "left_hand": l, "right_hand": r }))
    }
}
