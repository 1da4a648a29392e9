//! Foxglove's well-known protobuf schemas: the messages the recordings use, their wire encoders
//! and decoders, and the `google.protobuf.FileDescriptorSet` that an MCAP schema record carries
//! so that Foxglove, Rerun or `mcap-protobuf-support` can decode the messages without our code.
//!
//! Field numbers and types follow the published `.proto` files of
//! `foxglove/foxglove-sdk` (`schemas/proto/foxglove/*.proto`):
//!
//! | message | fields |
//! | --- | --- |
//! | `PointCloud` | timestamp=1 Timestamp, frame_id=2 string, pose=3 Pose, point_stride=4 fixed32, fields=5 repeated PackedElementField, data=6 bytes |
//! | `PackedElementField` | name=1 string, offset=2 fixed32, type=3 NumericType (UNKNOWN 0, UINT8 1, INT8 2, UINT16 3, INT16 4, UINT32 5, INT32 6, FLOAT32 7, FLOAT64 8) |
//! | `Pose` | position=1 Vector3, orientation=2 Quaternion |
//! | `Vector3` | x=1, y=2, z=3 double |
//! | `Quaternion` | x=1, y=2, z=3, w=4 double |
//! | `RawImage` | timestamp=1, frame_id=7 string, width=2, height=3 fixed32, encoding=4 string, step=5 fixed32, data=6 bytes |
//! | `FrameTransform` | timestamp=1, parent_frame_id=2, child_frame_id=3 string, translation=4 Vector3, rotation=5 Quaternion |
//! | `FrameTransforms` | transforms=1 repeated FrameTransform |
//! | `JointState` | name=1 string, optional double position=2, velocity=3, acceleration=4, effort=5 |
//! | `JointStates` | timestamp=1 Timestamp, joints=2 repeated JointState |
//! | `google.protobuf.Timestamp` | seconds=1 int64, nanos=2 int32 |
//!
//! `JointStates`/`JointState` are the 2026 per-joint form (one `JointState` per joint, proto3
//! `optional` values), not the older ROS-like parallel-array `JointState`.
//!
//! Development versions of the SDK add provenance fields numbered 100 and up (`uuid` or
//! `message_id`, `lineage`) to some of these messages; their names changed between commits and we
//! never set them, so the descriptors here omit them. A descriptor with a subset of the fields
//! decodes the same bytes, and readers built from the full `.proto` read our messages unchanged.

use super::protobuf::{DecodeError, Decoder, Encoder};

/// MCAP schema encoding for protobuf schemas (<https://mcap.dev/spec/registry>).
pub const SCHEMA_ENCODING: &str = "protobuf";
/// MCAP message encoding for protobuf messages.
pub const MESSAGE_ENCODING: &str = "protobuf";

// ---------------------------------------------------------------------------------------------
// Messages
// ---------------------------------------------------------------------------------------------

/// `google.protobuf.Timestamp`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Timestamp {
    pub seconds: i64,
    pub nanos: i32,
}

impl Timestamp {
    /// From nanoseconds since the start of the episode (the MCAP log time).
    pub fn from_nanos(ns: u64) -> Self {
        Self {
            seconds: (ns / 1_000_000_000) as i64,
            nanos: (ns % 1_000_000_000) as i32,
        }
    }

    fn encode(&self, e: &mut Encoder) {
        e.int64(1, self.seconds);
        e.int32(2, self.nanos);
    }

    fn decode(data: &[u8]) -> Result<Self, DecodeError> {
        let mut t = Self::default();
        for item in Decoder::new(data) {
            match item? {
                (1, v) => t.seconds = v.as_i64(1)?,
                (2, v) => t.nanos = v.as_i32(2)?,
                _ => {}
            }
        }
        Ok(t)
    }
}

/// `foxglove.Vector3`.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Vector3 {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

impl Vector3 {
    fn encode(&self, e: &mut Encoder) {
        e.double(1, self.x);
        e.double(2, self.y);
        e.double(3, self.z);
    }

    fn decode(data: &[u8]) -> Result<Self, DecodeError> {
        let mut v = Self::default();
        for item in Decoder::new(data) {
            match item? {
                (1, w) => v.x = w.as_double(1)?,
                (2, w) => v.y = w.as_double(2)?,
                (3, w) => v.z = w.as_double(3)?,
                _ => {}
            }
        }
        Ok(v)
    }
}

/// `foxglove.Quaternion` (x, y, z, w).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Quaternion {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub w: f64,
}

impl Quaternion {
    pub const IDENTITY: Self = Self {
        x: 0.0,
        y: 0.0,
        z: 0.0,
        w: 1.0,
    };

    fn encode(&self, e: &mut Encoder) {
        e.double(1, self.x);
        e.double(2, self.y);
        e.double(3, self.z);
        e.double(4, self.w);
    }

    /// Proto3 semantics: an absent field is 0, so an empty message is the all-zero quaternion.
    fn decode(data: &[u8]) -> Result<Self, DecodeError> {
        let mut q = Self::default();
        for item in Decoder::new(data) {
            match item? {
                (1, v) => q.x = v.as_double(1)?,
                (2, v) => q.y = v.as_double(2)?,
                (3, v) => q.z = v.as_double(3)?,
                (4, v) => q.w = v.as_double(4)?,
                _ => {}
            }
        }
        Ok(q)
    }
}

/// `foxglove.Pose`.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Pose {
    pub position: Vector3,
    pub orientation: Quaternion,
}

impl Pose {
    pub const IDENTITY: Self = Self {
        position: Vector3 {
            x: 0.0,
            y: 0.0,
            z: 0.0,
        },
        orientation: Quaternion::IDENTITY,
    };

    fn encode(&self, e: &mut Encoder) {
        e.message(1, |m| self.position.encode(m));
        e.message(2, |m| self.orientation.encode(m));
    }

    fn decode(data: &[u8]) -> Result<Self, DecodeError> {
        let mut p = Self::default();
        for item in Decoder::new(data) {
            match item? {
                (1, v) => p.position = Vector3::decode(v.as_bytes(1)?)?,
                (2, v) => p.orientation = Quaternion::decode(v.as_bytes(2)?)?,
                _ => {}
            }
        }
        Ok(p)
    }
}

/// `foxglove.PackedElementField.NumericType`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NumericType {
    Unknown = 0,
    Uint8 = 1,
    Int8 = 2,
    Uint16 = 3,
    Int16 = 4,
    Uint32 = 5,
    Int32 = 6,
    Float32 = 7,
    Float64 = 8,
}

impl NumericType {
    const ALL: [NumericType; 9] = [
        NumericType::Unknown,
        NumericType::Uint8,
        NumericType::Int8,
        NumericType::Uint16,
        NumericType::Int16,
        NumericType::Uint32,
        NumericType::Int32,
        NumericType::Float32,
        NumericType::Float64,
    ];

    /// Unknown enum values map to `Unknown`, as proto3 open enums allow values we do not know.
    pub fn from_i32(v: i32) -> Self {
        Self::ALL
            .iter()
            .copied()
            .find(|t| *t as i32 == v)
            .unwrap_or(NumericType::Unknown)
    }

    /// Size of one element in bytes (0 for `Unknown`).
    pub fn size(self) -> usize {
        match self {
            NumericType::Unknown => 0,
            NumericType::Uint8 | NumericType::Int8 => 1,
            NumericType::Uint16 | NumericType::Int16 => 2,
            NumericType::Uint32 | NumericType::Int32 | NumericType::Float32 => 4,
            NumericType::Float64 => 8,
        }
    }
}

/// `foxglove.PackedElementField`.
#[derive(Clone, Debug, PartialEq)]
pub struct PackedElementField {
    pub name: String,
    pub offset: u32,
    pub numeric_type: NumericType,
}

impl PackedElementField {
    fn encode(&self, e: &mut Encoder) {
        e.string(1, &self.name);
        e.fixed32(2, self.offset);
        e.int32(3, self.numeric_type as i32);
    }

    fn decode(data: &[u8]) -> Result<Self, DecodeError> {
        let mut f = Self {
            name: String::new(),
            offset: 0,
            numeric_type: NumericType::Unknown,
        };
        for item in Decoder::new(data) {
            match item? {
                (1, v) => f.name = v.as_str(1)?.to_owned(),
                (2, v) => f.offset = v.as_fixed32(2)?,
                (3, v) => f.numeric_type = NumericType::from_i32(v.as_i32(3)?),
                _ => {}
            }
        }
        Ok(f)
    }
}

/// `foxglove.PointCloud`.
#[derive(Clone, Debug, PartialEq)]
pub struct PointCloud {
    pub timestamp: Timestamp,
    pub frame_id: String,
    pub pose: Pose,
    pub point_stride: u32,
    pub fields: Vec<PackedElementField>,
    pub data: Vec<u8>,
}

impl PointCloud {
    pub fn encode(&self) -> Vec<u8> {
        let mut e = Encoder::new();
        e.message(1, |m| self.timestamp.encode(m));
        e.string(2, &self.frame_id);
        e.message(3, |m| self.pose.encode(m));
        e.fixed32(4, self.point_stride);
        for f in &self.fields {
            e.message(5, |m| f.encode(m));
        }
        e.bytes(6, &self.data);
        e.into_bytes()
    }

    pub fn decode(data: &[u8]) -> Result<Self, DecodeError> {
        let mut pc = Self {
            timestamp: Timestamp::default(),
            frame_id: String::new(),
            pose: Pose::default(),
            point_stride: 0,
            fields: Vec::new(),
            data: Vec::new(),
        };
        for item in Decoder::new(data) {
            match item? {
                (1, v) => pc.timestamp = Timestamp::decode(v.as_bytes(1)?)?,
                (2, v) => pc.frame_id = v.as_str(2)?.to_owned(),
                (3, v) => pc.pose = Pose::decode(v.as_bytes(3)?)?,
                (4, v) => pc.point_stride = v.as_fixed32(4)?,
                (5, v) => pc.fields.push(PackedElementField::decode(v.as_bytes(5)?)?),
                (6, v) => pc.data = v.as_bytes(6)?.to_vec(),
                _ => {}
            }
        }
        Ok(pc)
    }
}

/// `foxglove.RawImage`.
#[derive(Clone, Debug, PartialEq)]
pub struct RawImage {
    pub timestamp: Timestamp,
    pub frame_id: String,
    pub width: u32,
    pub height: u32,
    pub encoding: String,
    pub step: u32,
    pub data: Vec<u8>,
}

impl RawImage {
    pub fn encode(&self) -> Vec<u8> {
        let mut e = Encoder::new();
        e.message(1, |m| self.timestamp.encode(m));
        e.string(7, &self.frame_id);
        e.fixed32(2, self.width);
        e.fixed32(3, self.height);
        e.string(4, &self.encoding);
        e.fixed32(5, self.step);
        e.bytes(6, &self.data);
        e.into_bytes()
    }

    pub fn decode(data: &[u8]) -> Result<Self, DecodeError> {
        let mut img = Self {
            timestamp: Timestamp::default(),
            frame_id: String::new(),
            width: 0,
            height: 0,
            encoding: String::new(),
            step: 0,
            data: Vec::new(),
        };
        for item in Decoder::new(data) {
            match item? {
                (1, v) => img.timestamp = Timestamp::decode(v.as_bytes(1)?)?,
                (7, v) => img.frame_id = v.as_str(7)?.to_owned(),
                (2, v) => img.width = v.as_fixed32(2)?,
                (3, v) => img.height = v.as_fixed32(3)?,
                (4, v) => img.encoding = v.as_str(4)?.to_owned(),
                (5, v) => img.step = v.as_fixed32(5)?,
                (6, v) => img.data = v.as_bytes(6)?.to_vec(),
                _ => {}
            }
        }
        Ok(img)
    }
}

/// `foxglove.FrameTransform`: the pose of `child_frame_id` in `parent_frame_id`.
#[derive(Clone, Debug, PartialEq)]
pub struct FrameTransform {
    pub timestamp: Timestamp,
    pub parent_frame_id: String,
    pub child_frame_id: String,
    pub translation: Vector3,
    pub rotation: Quaternion,
}

impl FrameTransform {
    fn encode(&self, e: &mut Encoder) {
        e.message(1, |m| self.timestamp.encode(m));
        e.string(2, &self.parent_frame_id);
        e.string(3, &self.child_frame_id);
        e.message(4, |m| self.translation.encode(m));
        e.message(5, |m| self.rotation.encode(m));
    }

    fn decode(data: &[u8]) -> Result<Self, DecodeError> {
        let mut t = Self {
            timestamp: Timestamp::default(),
            parent_frame_id: String::new(),
            child_frame_id: String::new(),
            translation: Vector3::default(),
            rotation: Quaternion::default(),
        };
        for item in Decoder::new(data) {
            match item? {
                (1, v) => t.timestamp = Timestamp::decode(v.as_bytes(1)?)?,
                (2, v) => t.parent_frame_id = v.as_str(2)?.to_owned(),
                (3, v) => t.child_frame_id = v.as_str(3)?.to_owned(),
                (4, v) => t.translation = Vector3::decode(v.as_bytes(4)?)?,
                (5, v) => t.rotation = Quaternion::decode(v.as_bytes(5)?)?,
                _ => {}
            }
        }
        Ok(t)
    }
}

/// `foxglove.FrameTransforms`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct FrameTransforms {
    pub transforms: Vec<FrameTransform>,
}

impl FrameTransforms {
    pub fn encode(&self) -> Vec<u8> {
        let mut e = Encoder::new();
        for t in &self.transforms {
            e.message(1, |m| t.encode(m));
        }
        e.into_bytes()
    }

    pub fn decode(data: &[u8]) -> Result<Self, DecodeError> {
        let mut out = Self::default();
        for item in Decoder::new(data) {
            if let (1, v) = item? {
                out.transforms.push(FrameTransform::decode(v.as_bytes(1)?)?);
            }
        }
        Ok(out)
    }
}

/// `foxglove.JointState`: one joint. Absent values are `None`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct JointState {
    pub name: String,
    pub position: Option<f64>,
    pub velocity: Option<f64>,
    pub acceleration: Option<f64>,
    pub effort: Option<f64>,
}

impl JointState {
    fn encode(&self, e: &mut Encoder) {
        e.string(1, &self.name);
        for (field, v) in [
            (2, self.position),
            (3, self.velocity),
            (4, self.acceleration),
            (5, self.effort),
        ] {
            if let Some(v) = v {
                e.double(field, v);
            }
        }
    }

    fn decode(data: &[u8]) -> Result<Self, DecodeError> {
        let mut j = Self::default();
        for item in Decoder::new(data) {
            match item? {
                (1, v) => j.name = v.as_str(1)?.to_owned(),
                (2, v) => j.position = Some(v.as_double(2)?),
                (3, v) => j.velocity = Some(v.as_double(3)?),
                (4, v) => j.acceleration = Some(v.as_double(4)?),
                (5, v) => j.effort = Some(v.as_double(5)?),
                _ => {}
            }
        }
        Ok(j)
    }
}

/// `foxglove.JointStates`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct JointStates {
    pub timestamp: Timestamp,
    pub joints: Vec<JointState>,
}

impl JointStates {
    pub fn encode(&self) -> Vec<u8> {
        let mut e = Encoder::new();
        e.message(1, |m| self.timestamp.encode(m));
        for j in &self.joints {
            e.message(2, |m| j.encode(m));
        }
        e.into_bytes()
    }

    pub fn decode(data: &[u8]) -> Result<Self, DecodeError> {
        let mut out = Self::default();
        for item in Decoder::new(data) {
            match item? {
                (1, v) => out.timestamp = Timestamp::decode(v.as_bytes(1)?)?,
                (2, v) => out.joints.push(JointState::decode(v.as_bytes(2)?)?),
                _ => {}
            }
        }
        Ok(out)
    }
}

// ---------------------------------------------------------------------------------------------
// Schema descriptors (descriptor.proto, hand-encoded)
// ---------------------------------------------------------------------------------------------

/// `FieldDescriptorProto.Type` values used here.
#[derive(Clone, Copy)]
enum FieldType {
    Double = 1,
    Int64 = 3,
    Int32 = 5,
    Fixed32 = 7,
    String = 9,
    Message = 11,
    Bytes = 12,
    Enum = 14,
}

/// How a field is declared.
#[derive(Clone, Copy, PartialEq)]
enum Card {
    /// Proto3 singular (`LABEL_OPTIONAL`, no presence).
    Singular,
    /// `repeated` (`LABEL_REPEATED`).
    Repeated,
    /// Proto3 `optional`: `LABEL_OPTIONAL` + `proto3_optional` + a synthetic oneof `_name`.
    Optional,
}

struct FieldDef {
    name: &'static str,
    number: i32,
    card: Card,
    ty: FieldType,
    /// Fully-qualified type name (leading dot) for message and enum fields.
    type_name: Option<&'static str>,
}

const fn field(name: &'static str, number: i32, ty: FieldType) -> FieldDef {
    FieldDef {
        name,
        number,
        card: Card::Singular,
        ty,
        type_name: None,
    }
}

const fn typed(
    name: &'static str,
    number: i32,
    ty: FieldType,
    type_name: &'static str,
) -> FieldDef {
    FieldDef {
        name,
        number,
        card: Card::Singular,
        ty,
        type_name: Some(type_name),
    }
}

const fn repeated(mut f: FieldDef) -> FieldDef {
    f.card = Card::Repeated;
    f
}

const fn optional(mut f: FieldDef) -> FieldDef {
    f.card = Card::Optional;
    f
}

struct EnumDef {
    name: &'static str,
    values: &'static [(&'static str, i32)],
}

struct MessageDef {
    name: &'static str,
    fields: &'static [FieldDef],
    enums: &'static [EnumDef],
}

struct FileDef {
    name: &'static str,
    package: &'static str,
    dependencies: &'static [&'static str],
    messages: &'static [MessageDef],
}

use FieldType as T;

const TIMESTAMP_FILE: FileDef = FileDef {
    name: "google/protobuf/timestamp.proto",
    package: "google.protobuf",
    dependencies: &[],
    messages: &[MessageDef {
        name: "Timestamp",
        fields: &[field("seconds", 1, T::Int64), field("nanos", 2, T::Int32)],
        enums: &[],
    }],
};

const VECTOR3_FILE: FileDef = FileDef {
    name: "foxglove/Vector3.proto",
    package: "foxglove",
    dependencies: &[],
    messages: &[MessageDef {
        name: "Vector3",
        fields: &[
            field("x", 1, T::Double),
            field("y", 2, T::Double),
            field("z", 3, T::Double),
        ],
        enums: &[],
    }],
};

const QUATERNION_FILE: FileDef = FileDef {
    name: "foxglove/Quaternion.proto",
    package: "foxglove",
    dependencies: &[],
    messages: &[MessageDef {
        name: "Quaternion",
        fields: &[
            field("x", 1, T::Double),
            field("y", 2, T::Double),
            field("z", 3, T::Double),
            field("w", 4, T::Double),
        ],
        enums: &[],
    }],
};

const POSE_FILE: FileDef = FileDef {
    name: "foxglove/Pose.proto",
    package: "foxglove",
    dependencies: &["foxglove/Quaternion.proto", "foxglove/Vector3.proto"],
    messages: &[MessageDef {
        name: "Pose",
        fields: &[
            typed("position", 1, T::Message, ".foxglove.Vector3"),
            typed("orientation", 2, T::Message, ".foxglove.Quaternion"),
        ],
        enums: &[],
    }],
};

const PACKED_ELEMENT_FIELD_FILE: FileDef = FileDef {
    name: "foxglove/PackedElementField.proto",
    package: "foxglove",
    dependencies: &[],
    messages: &[MessageDef {
        name: "PackedElementField",
        fields: &[
            field("name", 1, T::String),
            field("offset", 2, T::Fixed32),
            typed(
                "type",
                3,
                T::Enum,
                ".foxglove.PackedElementField.NumericType",
            ),
        ],
        enums: &[EnumDef {
            name: "NumericType",
            values: &[
                ("UNKNOWN", 0),
                ("UINT8", 1),
                ("INT8", 2),
                ("UINT16", 3),
                ("INT16", 4),
                ("UINT32", 5),
                ("INT32", 6),
                ("FLOAT32", 7),
                ("FLOAT64", 8),
            ],
        }],
    }],
};

const POINT_CLOUD_FILE: FileDef = FileDef {
    name: "foxglove/PointCloud.proto",
    package: "foxglove",
    dependencies: &[
        "foxglove/PackedElementField.proto",
        "foxglove/Pose.proto",
        "google/protobuf/timestamp.proto",
    ],
    messages: &[MessageDef {
        name: "PointCloud",
        fields: &[
            typed("timestamp", 1, T::Message, ".google.protobuf.Timestamp"),
            field("frame_id", 2, T::String),
            typed("pose", 3, T::Message, ".foxglove.Pose"),
            field("point_stride", 4, T::Fixed32),
            repeated(typed(
                "fields",
                5,
                T::Message,
                ".foxglove.PackedElementField",
            )),
            field("data", 6, T::Bytes),
        ],
        enums: &[],
    }],
};

const RAW_IMAGE_FILE: FileDef = FileDef {
    name: "foxglove/RawImage.proto",
    package: "foxglove",
    dependencies: &["google/protobuf/timestamp.proto"],
    messages: &[MessageDef {
        name: "RawImage",
        fields: &[
            typed("timestamp", 1, T::Message, ".google.protobuf.Timestamp"),
            field("frame_id", 7, T::String),
            field("width", 2, T::Fixed32),
            field("height", 3, T::Fixed32),
            field("encoding", 4, T::String),
            field("step", 5, T::Fixed32),
            field("data", 6, T::Bytes),
        ],
        enums: &[],
    }],
};

const FRAME_TRANSFORM_FILE: FileDef = FileDef {
    name: "foxglove/FrameTransform.proto",
    package: "foxglove",
    dependencies: &[
        "foxglove/Quaternion.proto",
        "foxglove/Vector3.proto",
        "google/protobuf/timestamp.proto",
    ],
    messages: &[MessageDef {
        name: "FrameTransform",
        fields: &[
            typed("timestamp", 1, T::Message, ".google.protobuf.Timestamp"),
            field("parent_frame_id", 2, T::String),
            field("child_frame_id", 3, T::String),
            typed("translation", 4, T::Message, ".foxglove.Vector3"),
            typed("rotation", 5, T::Message, ".foxglove.Quaternion"),
        ],
        enums: &[],
    }],
};

const FRAME_TRANSFORMS_FILE: FileDef = FileDef {
    name: "foxglove/FrameTransforms.proto",
    package: "foxglove",
    dependencies: &["foxglove/FrameTransform.proto"],
    messages: &[MessageDef {
        name: "FrameTransforms",
        fields: &[repeated(typed(
            "transforms",
            1,
            T::Message,
            ".foxglove.FrameTransform",
        ))],
        enums: &[],
    }],
};

const JOINT_STATE_FILE: FileDef = FileDef {
    name: "foxglove/JointState.proto",
    package: "foxglove",
    dependencies: &[],
    messages: &[MessageDef {
        name: "JointState",
        fields: &[
            field("name", 1, T::String),
            optional(field("position", 2, T::Double)),
            optional(field("velocity", 3, T::Double)),
            optional(field("acceleration", 4, T::Double)),
            optional(field("effort", 5, T::Double)),
        ],
        enums: &[],
    }],
};

const JOINT_STATES_FILE: FileDef = FileDef {
    name: "foxglove/JointStates.proto",
    package: "foxglove",
    dependencies: &[
        "foxglove/JointState.proto",
        "google/protobuf/timestamp.proto",
    ],
    messages: &[MessageDef {
        name: "JointStates",
        fields: &[
            typed("timestamp", 1, T::Message, ".google.protobuf.Timestamp"),
            repeated(typed("joints", 2, T::Message, ".foxglove.JointState")),
        ],
        enums: &[],
    }],
};

/// Every file a schema may need, for dependency lookup.
const ALL_FILES: [&FileDef; 11] = [
    &TIMESTAMP_FILE,
    &VECTOR3_FILE,
    &QUATERNION_FILE,
    &POSE_FILE,
    &PACKED_ELEMENT_FIELD_FILE,
    &POINT_CLOUD_FILE,
    &RAW_IMAGE_FILE,
    &FRAME_TRANSFORM_FILE,
    &FRAME_TRANSFORMS_FILE,
    &JOINT_STATE_FILE,
    &JOINT_STATES_FILE,
];

/// The Foxglove schemas the recordings use.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Schema {
    PointCloud,
    RawImage,
    FrameTransforms,
    JointStates,
}

impl Schema {
    /// The fully-qualified message name, which is also the MCAP schema name.
    pub fn name(self) -> &'static str {
        match self {
            Schema::PointCloud => "foxglove.PointCloud",
            Schema::RawImage => "foxglove.RawImage",
            Schema::FrameTransforms => "foxglove.FrameTransforms",
            Schema::JointStates => "foxglove.JointStates",
        }
    }

    fn file(self) -> &'static FileDef {
        match self {
            Schema::PointCloud => &POINT_CLOUD_FILE,
            Schema::RawImage => &RAW_IMAGE_FILE,
            Schema::FrameTransforms => &FRAME_TRANSFORMS_FILE,
            Schema::JointStates => &JOINT_STATES_FILE,
        }
    }

    /// A serialized `google.protobuf.FileDescriptorSet` holding the message's file and all its
    /// transitive dependencies, dependencies first (the order `protoc --include_imports` uses,
    /// so that descriptor pools that resolve imports eagerly can load the files in sequence).
    pub fn file_descriptor_set(self) -> Vec<u8> {
        let mut ordered: Vec<&'static FileDef> = Vec::new();
        push_with_dependencies(self.file(), &mut ordered);
        let mut set = Encoder::new();
        for file in ordered {
            // FileDescriptorSet.file = 1
            set.message(1, |m| encode_file(file, m));
        }
        set.into_bytes()
    }
}

fn push_with_dependencies(file: &'static FileDef, out: &mut Vec<&'static FileDef>) {
    if out.iter().any(|f| f.name == file.name) {
        return;
    }
    for dep in file.dependencies {
        if let Some(d) = ALL_FILES.iter().find(|f| f.name == *dep) {
            push_with_dependencies(d, out);
        }
    }
    out.push(file);
}

/// `FileDescriptorProto`: name=1, package=2, dependency=3, message_type=4, syntax=12.
fn encode_file(file: &FileDef, e: &mut Encoder) {
    e.string(1, file.name);
    e.string(2, file.package);
    for dep in file.dependencies {
        e.string(3, dep);
    }
    for msg in file.messages {
        e.message(4, |m| encode_message(msg, m));
    }
    e.string(12, "proto3");
}

/// `DescriptorProto`: name=1, field=2, enum_type=4, oneof_decl=8.
fn encode_message(msg: &MessageDef, e: &mut Encoder) {
    e.string(1, msg.name);
    let mut synthetic_oneofs: Vec<String> = Vec::new();
    for f in msg.fields {
        let oneof_index = if f.card == Card::Optional {
            synthetic_oneofs.push(format!("_{}", f.name));
            Some(synthetic_oneofs.len() as i32 - 1)
        } else {
            None
        };
        e.message(2, |m| encode_field(f, oneof_index, m));
    }
    for en in msg.enums {
        e.message(4, |m| encode_enum(en, m));
    }
    for name in &synthetic_oneofs {
        // OneofDescriptorProto.name = 1
        e.message(8, |m| m.string(1, name));
    }
}

/// `FieldDescriptorProto`: name=1, number=3, label=4, type=5, type_name=6, oneof_index=9,
/// json_name=10, proto3_optional=17. Labels: OPTIONAL=1, REPEATED=3.
fn encode_field(f: &FieldDef, oneof_index: Option<i32>, e: &mut Encoder) {
    e.string(1, f.name);
    e.int32(3, f.number);
    e.int32(4, if f.card == Card::Repeated { 3 } else { 1 });
    e.int32(5, f.ty as i32);
    if let Some(t) = f.type_name {
        e.string(6, t);
    }
    if let Some(i) = oneof_index {
        e.int32(9, i);
    }
    e.string(10, &json_name(f.name));
    if f.card == Card::Optional {
        e.bool(17, true);
    }
}

/// `EnumDescriptorProto`: name=1, value=2 (`EnumValueDescriptorProto`: name=1, number=2).
fn encode_enum(en: &EnumDef, e: &mut Encoder) {
    e.string(1, en.name);
    for (name, number) in en.values {
        e.message(2, |m| {
            m.string(1, name);
            m.int32(2, *number);
        });
    }
}

/// protoc's default JSON name: lowerCamelCase of the field name.
fn json_name(name: &str) -> String {
    let mut out = String::with_capacity(name.len());
    let mut upper = false;
    for c in name.chars() {
        if c == '_' {
            upper = true;
        } else if upper {
            out.extend(c.to_uppercase());
            upper = false;
        } else {
            out.push(c);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn descriptor_sets_list_dependencies_first() {
        let set = Schema::PointCloud.file_descriptor_set();
        let mut names = Vec::new();
        for item in Decoder::new(&set) {
            let (_, v) = item.unwrap();
            for inner in Decoder::new(v.as_bytes(1).unwrap()) {
                if let (1, n) = inner.unwrap() {
                    names.push(n.as_str(1).unwrap().to_owned());
                }
            }
        }
        assert_eq!(
            names,
            [
                "foxglove/PackedElementField.proto",
                "foxglove/Quaternion.proto",
                "foxglove/Vector3.proto",
                "foxglove/Pose.proto",
                "google/protobuf/timestamp.proto",
                "foxglove/PointCloud.proto",
            ]
        );
        assert_eq!(json_name("point_stride"), "pointStride");
    }

    #[test]
    fn messages_round_trip() {
        let js = JointStates {
            timestamp: Timestamp::from_nanos(1_500_000_000),
            joints: vec![JointState {
                name: "a".into(),
                position: Some(0.25),
                ..Default::default()
            }],
        };
        assert_eq!(JointStates::decode(&js.encode()).unwrap(), js);
        let pc = PointCloud {
            timestamp: Timestamp::from_nanos(7),
            frame_id: "f".into(),
            pose: Pose::IDENTITY,
            point_stride: 4,
            fields: vec![PackedElementField {
                name: "x".into(),
                offset: 0,
                numeric_type: NumericType::Float32,
            }],
            data: 1.0f32.to_le_bytes().to_vec(),
        };
        assert_eq!(PointCloud::decode(&pc.encode()).unwrap(), pc);
    }
}
