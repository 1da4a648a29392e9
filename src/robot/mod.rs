//! The robot: its URDF model, the named joint layouts iDP3 uses (32-d state, 25-d action), and the
//! conversion between those channels and URDF joints.

pub mod layout;
pub mod model;

pub use layout::{Channel, ChannelUnit, JointLayout};
pub use model::{Geometry, JointId, JointKind, JointLimits, JointSpec, LinkId, RobotModel};

/// Which arm or hand.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Side {
    Left,
    Right,
}

impl Side {
    pub const BOTH: [Side; 2] = [Side::Left, Side::Right];

    pub fn name(self) -> &'static str {
        match self {
            Side::Left => "left",
            Side::Right => "right",
        }
    }

    /// 0 for left, 1 for right.
    pub fn index(self) -> usize {
        match self {
            Side::Left => 0,
            Side::Right => 1,
        }
    }
}

/// Errors from reading or querying a robot description.
#[derive(Debug, thiserror::Error)]
pub enum RobotError {
    #[error("cannot read robot description {}: {source}", file.display())]
    Io {
        file: std::path::PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("malformed URDF {file}: {source}")]
    Urdf {
        file: String,
        #[source]
        source: urdf_rs::UrdfError,
    },
    #[error("invalid URDF {file}: {item}: {message}")]
    Invalid {
        file: String,
        item: String,
        message: String,
    },
    #[error("robot '{robot}' has no link named '{link}'")]
    MissingLink { robot: String, link: String },
    #[error("robot '{robot}' has no joint named '{joint}'")]
    MissingJoint { robot: String, joint: String },
    #[error("layout channel '{channel}': {message}")]
    Layout { channel: String, message: String },
}
