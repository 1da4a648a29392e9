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

pub use foxglove::messages::packed_element_field::NumericType;
pub use foxglove::messages::{
    FrameTransform, FrameTransforms, JointState, JointStates, PackedElementField, PointCloud, Pose,
    Quaternion, RawImage, Timestamp, Vector3,
};
use foxglove::Encode;
pub use prost::Message;

/// MCAP message encoding for protobuf messages (<https://mcap.dev/spec/registry>).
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
    /// The MCAP schema record as the SDK ships it: the fully-qualified message name, the
    /// `protobuf` encoding and the serialized `FileDescriptorSet` of the message and its
    /// dependencies (`None` only if the SDK stopped providing one, which a test rules out).
    pub fn sdk_schema(self) -> Option<foxglove::Schema> {
        match self {
            Schema::PointCloud => PointCloud::get_schema(),
            Schema::RawImage => RawImage::get_schema(),
            Schema::FrameTransforms => FrameTransforms::get_schema(),
            Schema::JointStates => JointStates::get_schema(),
        }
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
            let schema = s.sdk_schema().unwrap();
            assert_eq!(schema.encoding, "protobuf");
            let set = prost_types::FileDescriptorSet::decode(&*schema.data).unwrap();
            let (package, message) = schema.name.split_once('.').unwrap();
            assert!(
                set.file.iter().any(|f| f.package() == package
                    && f.message_type.iter().any(|m| m.name() == message)),
                "{} is not in its descriptor set",
                schema.name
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
