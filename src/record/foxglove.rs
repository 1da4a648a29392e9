//! Foxglove's well-known protobuf schemas, from Foxglove's own SDK (the `foxglove` crate, MIT,
//! without its WebSocket and TLS stack): the message types, their protobuf encoding and the
//! `google.protobuf.FileDescriptorSet` an MCAP schema record carries, so that Foxglove, Rerun or
//! `mcap-protobuf-support` decode the recordings without our code. This module names the messages
//! the recordings use and adds what the writer and the reader share on top of them.
//!
//! `JointStates` / `JointState` are the per-joint form (one `JointState` per joint, proto3
//! `optional` values), not the older ROS-like parallel-array `JointState`.
//!
//! Exactness: every `f32` the recordings hold travels as a protobuf `double` (or a `FLOAT32` point
//! field) and comes back bit for bit.

use std::borrow::Cow;

pub use foxglove::messages::packed_element_field::NumericType;
pub use foxglove::messages::{
    FrameTransform, FrameTransforms, JointState, JointStates, PackedElementField, PointCloud, Pose,
    Quaternion, RawImage, Timestamp, Vector3,
};
use foxglove::Encode;
pub use prost::Message;

/// MCAP schema encoding for protobuf schemas (<https://mcap.dev/spec/registry>).
pub const SCHEMA_ENCODING: &str = "protobuf";
/// MCAP message encoding for protobuf messages.
pub const MESSAGE_ENCODING: &str = "protobuf";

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

    /// The serialized `FileDescriptorSet` of the message and its dependencies, as the SDK ships
    /// it (empty only if the SDK stopped providing one, which a test rules out).
    pub fn file_descriptor_set(self) -> Cow<'static, [u8]> {
        let schema = match self {
            Schema::PointCloud => PointCloud::get_schema(),
            Schema::RawImage => RawImage::get_schema(),
            Schema::FrameTransforms => FrameTransforms::get_schema(),
            Schema::JointStates => JointStates::get_schema(),
        };
        schema.map_or(Cow::Borrowed(&[]), |s| s.data)
    }
}

/// A message time from nanoseconds since the start of the episode (the MCAP log time).
pub fn timestamp_from_nanos(ns: u64) -> Timestamp {
    let sec = u32::try_from(ns / 1_000_000_000).unwrap_or(u32::MAX);
    Timestamp::new(sec, (ns % 1_000_000_000) as u32)
}

/// The identity pose (a cloud recorded in its own frame).
pub fn identity_pose() -> Pose {
    Pose {
        position: Some(Vector3::default()),
        orientation: Some(Quaternion {
            w: 1.0,
            ..Quaternion::default()
        }),
    }
}

/// Size of one point-field element in bytes (0 for `Unknown`).
pub fn element_size(ty: NumericType) -> usize {
    match ty {
        NumericType::Unknown => 0,
        NumericType::Uint8 | NumericType::Int8 => 1,
        NumericType::Uint16 | NumericType::Int16 => 2,
        NumericType::Uint32 | NumericType::Int32 | NumericType::Float32 => 4,
        NumericType::Float64 => 8,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_schema_ships_a_descriptor_set_naming_its_message() {
        for s in [
            Schema::PointCloud,
            Schema::RawImage,
            Schema::FrameTransforms,
            Schema::JointStates,
        ] {
            let set = prost_types::FileDescriptorSet::decode(&*s.file_descriptor_set()).unwrap();
            let (package, message) = s.name().split_once('.').unwrap();
            assert!(
                set.file.iter().any(|f| f.package() == package
                    && f.message_type.iter().any(|m| m.name() == message)),
                "{} is not in its descriptor set",
                s.name()
            );
        }
    }

    #[test]
    fn values_round_trip_bit_for_bit() {
        let v = 0.1f32 + f32::EPSILON;
        let msg = JointStates {
            timestamp: Some(timestamp_from_nanos(1_500_000_001)),
            joints: vec![JointState {
                name: "j".into(),
                position: Some(f64::from(v)),
                ..JointState::default()
            }],
        };
        let back = JointStates::decode(&*msg.encode_to_vec()).unwrap();
        assert_eq!(back, msg);
        assert_eq!(
            (back.joints[0].position.unwrap() as f32).to_bits(),
            v.to_bits()
        );
        let t = back.timestamp.unwrap();
        assert_eq!((t.sec(), t.nsec()), (1, 500_000_001));
        assert!(
            JointStates::decode(&[0x12, 0x05, 0x0a][..]).is_err(),
            "truncated"
        );
    }
}
