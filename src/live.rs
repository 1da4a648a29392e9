//! The live view: a Foxglove WebSocket server (Foxglove's SDK, behind the `live` cargo feature)
//! that streams a run's channels while it happens, so Foxglove's app shows the robot, the cloud
//! and the plots of `sim`, `demos`, `eval` or `deploy` live.
//!
//! - The channels are the recording's ([`crate::record::encode::Topic`]), with the same encoding and schemas, encoded by
//!   the same [`FrameEncoder`]; plus `/robot/tf`, the robot's link frames as its URDF's tree (each
//!   link in its parent link's frame), which a recording does not carry.
//! - The robot's URDF is the parameter `/robot_description`, where Foxglove's 3D panel reads it
//!   (a URDF layer with the source "Parameter"), so the robot is drawn, not only its frames.
//! - Nothing is encoded for a channel no client subscribed to: a run with no client connected
//!   pays one atomic load per channel and tick ([`LiveView::wants_frames`]).
//! - The server binds to 127.0.0.1 unless an address is given.
//!
//! A binary built without the feature has the type but cannot start it ([`LiveError::NotBuilt`]),
//! so commands take `--live` either way and say how to get it.

use std::sync::Arc;

use crate::record::encode::FrameEncoder;
use crate::record::{FrameRecord, WorldPose};
use crate::sim::Simulator;

/// Where `--live` binds without an address (Foxglove's default port, loopback only).
pub const DEFAULT_ADDR: &str = "127.0.0.1:8765";
/// The topic of the robot's link frames.
pub const TOPIC_ROBOT_TF: &str = "/robot/tf";
/// The parameter holding the robot's URDF (the name Foxglove's URDF layer looks for).
pub const PARAM_ROBOT_DESCRIPTION: &str = "/robot_description";

#[derive(Debug, thiserror::Error)]
pub enum LiveError {
    /// The binary was built without the `live` feature.
    #[error(
        "--live needs a binary built with the `live` feature \
         (cargo build --release --features live)"
    )]
    NotBuilt,
    /// The address is not `IP:PORT`.
    #[error("live view address '{addr}' is not IP:PORT (for example {DEFAULT_ADDR})")]
    Address {
        addr: String,
        #[source]
        source: std::net::AddrParseError,
    },
    /// The SDK refused to create a channel or to start the server (the port is taken, ...).
    #[error("cannot start the live view on {addr}: {what}")]
    Start {
        addr: String,
        what: String,
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
}

/// A running live-view server; share it between the rollouts of a run (`Arc`), so a client stays
/// connected from one episode to the next.
pub struct LiveView {
    inner: imp::Server,
}

impl std::fmt::Debug for LiveView {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LiveView")
            .field("port", &self.port())
            .finish()
    }
}

impl LiveView {
    /// Starts the server on `addr` (`IP:PORT`; port 0 picks a free one) serving `robot_urdf` as
    /// the robot description. Every channel is advertised from the start. The server runs on the
    /// SDK's own tokio runtime, so call this from synchronous code (the SDK panics when it is
    /// started from inside a tokio runtime); it stops when the view is dropped.
    pub fn start(addr: &str, robot_urdf: String) -> Result<Self, LiveError> {
        let socket: std::net::SocketAddr = addr.parse().map_err(|source| LiveError::Address {
            addr: addr.to_string(),
            source,
        })?;
        Ok(Self {
            inner: imp::Server::start(socket, robot_urdf)?,
        })
    }

    /// The port the server listens on.
    pub fn port(&self) -> u16 {
        self.inner.port()
    }

    /// How many clients are connected.
    pub fn client_count(&self) -> usize {
        self.inner.client_count()
    }

    /// Whether a client subscribed to any channel: a rollout that records nothing builds a
    /// tick's frame only then.
    pub fn wants_frames(&self) -> bool {
        self.inner.wants_frames()
    }

    /// Whether a client subscribed to `/robot/tf`.
    pub fn wants_robot_frames(&self) -> bool {
        self.inner.wants_robot_frames()
    }

    /// Sends tick `frame` on the channels clients subscribed to. A frame the encoder refuses (an
    /// image of the wrong size) is an error; nothing has been sent then.
    pub fn publish(&self, encoder: &FrameEncoder, frame: &FrameRecord) -> Result<(), String> {
        self.inner.publish(encoder, frame)
    }

    /// Sends the robot's link frames (`links`: each link's pose in its parent's frame) at tick
    /// time `time` (s).
    pub fn publish_robot_frames(&self, time: f64, links: &[WorldPose]) {
        self.inner.publish_robot_frames(time, links)
    }
}

#[cfg(feature = "live")]
mod imp {
    use std::net::SocketAddr;
    use std::sync::Arc;

    use foxglove::websocket::{
        AnyClient, GetParametersResponder, Parameter, ParameterHandler, SetParametersResponder,
    };
    use foxglove::{Context, PartialMetadata, RawChannel, WebSocketServerHandle};

    use super::{LiveError, PARAM_ROBOT_DESCRIPTION, TOPIC_ROBOT_TF};
    use crate::record::encode::{frame_transforms, time_to_nanos, FrameEncoder, Topic};
    use crate::record::foxglove::{self as schemas, Message};
    use crate::record::{FrameRecord, WorldPose};

    pub(super) struct Server {
        /// `None` only while dropping: the server stops with the view.
        handle: Option<WebSocketServerHandle>,
        /// One channel per [`Topic`], indexed by `Topic as usize`.
        channels: Vec<Arc<RawChannel>>,
        robot: Arc<RawChannel>,
        /// Keeps the channels' context alive as long as the server.
        _context: Arc<Context>,
    }

    impl Drop for Server {
        /// A dropped handle would leave the SDK's server running (and its port bound) until the
        /// process ends; stop it and wait for its tasks.
        fn drop(&mut self) {
            if let Some(handle) = self.handle.take() {
                handle.stop().wait_blocking();
            }
        }
    }

    /// Serves the robot description; read-only.
    struct RobotDescription(String);

    impl ParameterHandler for RobotDescription {
        fn get(
            &self,
            _client: AnyClient,
            names: Vec<String>,
            _request_id: Option<String>,
            responder: GetParametersResponder,
        ) {
            let wanted = names.is_empty() || names.iter().any(|n| n == PARAM_ROBOT_DESCRIPTION);
            responder.respond(if wanted {
                vec![Parameter::string(PARAM_ROBOT_DESCRIPTION, self.0.clone())]
            } else {
                Vec::new()
            });
        }

        fn set(
            &self,
            _client: AnyClient,
            _parameters: Vec<Parameter>,
            _request_id: Option<String>,
            responder: SetParametersResponder,
        ) {
            responder.respond(Vec::new());
        }
    }

    impl Server {
        pub(super) fn start(addr: SocketAddr, robot_urdf: String) -> Result<Self, LiveError> {
            let fail =
                |what: &str, source: Box<dyn std::error::Error + Send + Sync>| LiveError::Start {
                    addr: addr.to_string(),
                    what: what.to_string(),
                    source,
                };
            let context = Context::new();
            let channel = |topic: &str, schema: foxglove::Schema, encoding: &str| {
                context
                    .channel_builder(topic)
                    .message_encoding(encoding)
                    .schema(schema)
                    .build_raw()
                    .map_err(|e| fail(&format!("channel {topic}"), Box::new(e)))
            };
            let mut channels = Vec::with_capacity(Topic::ALL.len());
            for topic in Topic::ALL {
                let (schema, encoding) = topic.schema().ok_or_else(|| {
                    fail(
                        &format!("channel {}", topic.name()),
                        "the Foxglove SDK ships no schema for it".into(),
                    )
                })?;
                channels.push(channel(topic.name(), schema, encoding)?);
            }
            let tf = schemas::Schema::FrameTransforms
                .sdk_schema()
                .ok_or_else(|| {
                    fail(
                        TOPIC_ROBOT_TF,
                        "the Foxglove SDK ships no FrameTransforms schema".into(),
                    )
                })?;
            let robot = channel(TOPIC_ROBOT_TF, tf, schemas::MESSAGE_ENCODING)?;
            let handle = context
                .websocket_server()
                .name("idp3")
                .bind(addr.ip().to_string(), addr.port())
                .parameter_handler(Arc::new(RobotDescription(robot_urdf)))
                .start_blocking()
                .map_err(|e| fail("the WebSocket server", Box::new(e)))?;
            Ok(Self {
                handle: Some(handle),
                channels,
                robot,
                _context: context,
            })
        }

        pub(super) fn port(&self) -> u16 {
            self.handle.as_ref().map_or(0, |h| h.port())
        }

        pub(super) fn client_count(&self) -> usize {
            self.handle.as_ref().map_or(0, |h| h.client_count())
        }

        pub(super) fn wants_frames(&self) -> bool {
            self.channels.iter().any(|c| c.has_sinks()) || self.robot.has_sinks()
        }

        pub(super) fn wants_robot_frames(&self) -> bool {
            self.robot.has_sinks()
        }

        pub(super) fn publish(
            &self,
            encoder: &FrameEncoder,
            frame: &FrameRecord,
        ) -> Result<(), String> {
            let messages = encoder.encode(frame, |t| self.channels[t as usize].has_sinks())?;
            for m in messages {
                self.channels[m.topic as usize]
                    .log_with_meta(&m.data, PartialMetadata::with_log_time(m.log_time));
            }
            Ok(())
        }

        pub(super) fn publish_robot_frames(&self, time: f64, links: &[WorldPose]) {
            if !self.robot.has_sinks() {
                return;
            }
            let ns = time_to_nanos(time);
            let msg = frame_transforms(links, schemas::timestamp_from_nanos(ns)).encode_to_vec();
            self.robot
                .log_with_meta(&msg, PartialMetadata::with_log_time(ns));
        }
    }
}

#[cfg(not(feature = "live"))]
mod imp {
    use std::net::SocketAddr;

    use super::LiveError;
    use crate::record::encode::FrameEncoder;
    use crate::record::{FrameRecord, WorldPose};

    /// Cannot exist without the feature: every method is unreachable.
    pub(super) enum Server {}

    impl Server {
        pub(super) fn start(_addr: SocketAddr, _robot_urdf: String) -> Result<Self, LiveError> {
            Err(LiveError::NotBuilt)
        }
        pub(super) fn port(&self) -> u16 {
            match *self {}
        }
        pub(super) fn client_count(&self) -> usize {
            match *self {}
        }
        pub(super) fn wants_frames(&self) -> bool {
            match *self {}
        }
        pub(super) fn wants_robot_frames(&self) -> bool {
            match *self {}
        }
        pub(super) fn publish(&self, _: &FrameEncoder, _: &FrameRecord) -> Result<(), String> {
            match *self {}
        }
        pub(super) fn publish_robot_frames(&self, _: f64, _: &[WorldPose]) {
            match *self {}
        }
    }
}

/// A run's connection to the live view: the shared server and the encoder of this run's channel
/// layout.
pub struct LiveFeed {
    view: Arc<LiveView>,
    encoder: FrameEncoder,
}

impl LiveFeed {
    pub fn new(view: Arc<LiveView>, encoder: FrameEncoder) -> Self {
        Self { view, encoder }
    }

    /// Whether a client listens: a run that records nothing builds a tick's frame only then.
    pub fn wants_frames(&self) -> bool {
        self.view.wants_frames()
    }

    /// Sends tick `frame` and, with the simulator's ground truth and a subscriber, the robot's
    /// link frames. A frame the encoder refuses is logged, never a failure of the run.
    pub fn send(&self, frame: &FrameRecord, sim: Option<&Simulator>) {
        if let Err(e) = self.view.publish(&self.encoder, frame) {
            tracing::warn!("live view: tick {} not sent: {e}", frame.tick);
        }
        if let Some(sim) = sim.filter(|_| self.view.wants_robot_frames()) {
            self.view
                .publish_robot_frames(frame.time, &robot_link_frames(sim, &frame.poses));
        }
    }
}

/// The robot's link frames as its URDF's tree, for the live view's `/robot/tf`: each link's pose
/// in its parent link's frame, and the root's in the world. Links `recorded` already places (the
/// recording's `/tf` gives the base, torso and hand base links in the world) are left out, so
/// every frame keeps one parent; their children hang from them.
pub fn robot_link_frames(sim: &Simulator, recorded: &[WorldPose]) -> Vec<WorldPose> {
    let m = sim.model();
    let placed = |name: &str| recorded.iter().any(|p| p.name == name);
    let entry = |name: &str, parent: &str, p: rapier3d::math::Pose| WorldPose {
        name: name.to_string(),
        parent: parent.to_string(),
        translation: [p.translation.x, p.translation.y, p.translation.z],
        rotation: [p.rotation.x, p.rotation.y, p.rotation.z, p.rotation.w],
    };
    let mut out = Vec::with_capacity(m.links.len());
    let root = &m.links[m.root];
    // A URDF whose root is itself called `world` needs no root transform (it would be its own
    // parent).
    if !placed(&root.name) && root.name != "world" {
        out.push(entry(&root.name, "world", sim.link_pose(m.root)));
    }
    for j in &m.joints {
        let child = &m.links[j.child].name;
        if placed(child) {
            continue;
        }
        let relative = sim.link_pose(j.parent).inverse() * sim.link_pose(j.child);
        out.push(entry(child, &m.links[j.parent].name, relative));
    }
    out
}
