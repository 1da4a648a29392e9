//! One control tick as the messages of a recording: [`FrameEncoder`] turns a [`FrameRecord`]
//! into the encoded payload of each [`Topic`], so the episode file ([`super::writer`]) and the
//! live view ([`crate::live`]) send the same bytes on the same channels.

use serde::{Deserialize, Serialize};

use super::foxglove::{
    self, FrameTransform, FrameTransforms, JointState, JointStates, Message, NumericType,
    PackedElementField, PointCloud, Quaternion, RawImage, Timestamp, Vector3,
};
use super::frame::{FrameRecord, RgbImage, WorldPose};
use crate::sensor::pointcloud::Point;

pub const TOPIC_TICK: &str = "/idp3/tick";
pub const TOPIC_JOINT_STATES: &str = "/joint_states";
pub const TOPIC_ACTION: &str = "/action/joint_targets";
pub const TOPIC_TF: &str = "/tf";
pub const TOPIC_EGO_POINTS: &str = "/camera/ego/points";
pub const TOPIC_THIRD_POINTS: &str = "/camera/third/points";
pub const TOPIC_WORLD_POINTS: &str = "/world/points";
pub const TOPIC_RGB: &str = "/camera/rgb";
pub const TOPIC_EVENTS: &str = "/task/events";

/// Frame ids (tf names) of the clouds and the image.
pub const FRAME_EGO: &str = "head_camera_optical_frame";
pub const FRAME_THIRD: &str = "third_person_optical_frame";
pub const FRAME_WORLD: &str = "world";

/// Byte stride of one point whose colours are all whole numbers 0-255 (every camera cloud): x, y,
/// z as FLOAT32 at offsets 0, 4, 8, then red, green, blue as UINT8 at 12, 13, 14 and a pad byte.
/// Exact, and a third less data than six floats: less to compress, store and read back.
pub const POINT_STRIDE_RGB8: u32 = 16;
/// Byte stride of any other point: x, y, z, red, green, blue, each FLOAT32.
pub const POINT_STRIDE: u32 = 24;
/// Names of the point fields, in memory order.
pub const POINT_FIELDS: [&str; 6] = ["x", "y", "z", "red", "green", "blue"];

const SCHEMA_TICK_NAME: &str = "idp3.Tick";
const SCHEMA_TICK: &str = r#"{"$schema":"https://json-schema.org/draft/2020-12/schema","title":"idp3.Tick","description":"One control tick. time is for display; time_bits and event_f64_bits hold the exact IEEE-754 bits (16 hex digits) that JSON numbers may not round-trip.","type":"object","properties":{"tick":{"type":"integer","minimum":0},"time":{"type":["number","null"],"description":"simulated time (s)"},"time_bits":{"type":"string","description":"bits of time as f64"},"event_f64_bits":{"type":"array","description":"per /task/events message of this tick, the bits of its floating-point numbers in document order","items":{"type":"array","items":{"type":"string"}}}},"required":["tick","time_bits"]}"#;
const SCHEMA_EVENT_NAME: &str = "idp3.TaskEvent";
const SCHEMA_EVENT: &str = r#"{"$schema":"https://json-schema.org/draft/2020-12/schema","title":"idp3.TaskEvent","description":"One task-monitor event (a JSON value, usually an object)."}"#;

/// The JSON payload of a `/idp3/tick` message.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub(crate) struct TickMessage {
    pub tick: u64,
    /// For display only (`null` when not finite); `time_bits` is authoritative.
    #[serde(default)]
    pub time: Option<f64>,
    pub time_bits: String,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub event_f64_bits: Vec<Vec<String>>,
}

/// The channels of a recording (and of the live view). Their order here is irrelevant to a file;
/// its channel ids are assigned on first use, which is deterministic for a given episode.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Topic {
    Tick,
    JointStates,
    Action,
    Tf,
    EgoPoints,
    ThirdPoints,
    WorldPoints,
    Rgb,
    Events,
}

impl Topic {
    /// Every topic, in the order of [`Topic`] (`ALL[t as usize] == t`).
    pub const ALL: [Topic; 9] = [
        Topic::Tick,
        Topic::JointStates,
        Topic::Action,
        Topic::Tf,
        Topic::EgoPoints,
        Topic::ThirdPoints,
        Topic::WorldPoints,
        Topic::Rgb,
        Topic::Events,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Topic::Tick => TOPIC_TICK,
            Topic::JointStates => TOPIC_JOINT_STATES,
            Topic::Action => TOPIC_ACTION,
            Topic::Tf => TOPIC_TF,
            Topic::EgoPoints => TOPIC_EGO_POINTS,
            Topic::ThirdPoints => TOPIC_THIRD_POINTS,
            Topic::WorldPoints => TOPIC_WORLD_POINTS,
            Topic::Rgb => TOPIC_RGB,
            Topic::Events => TOPIC_EVENTS,
        }
    }

    /// The topic's schema record (Foxglove's from the SDK, or our JSON schema) and its message
    /// encoding. `None` only if the SDK stopped shipping a schema, which a test rules out.
    pub fn schema(self) -> Option<(::foxglove::Schema, &'static str)> {
        let json = |name: &str, schema: &str| {
            Some((
                ::foxglove::Schema::new(name, "jsonschema", schema.as_bytes().to_vec()),
                "json",
            ))
        };
        let proto = |s: foxglove::Schema| Some((s.sdk_schema()?, foxglove::MESSAGE_ENCODING));
        match self {
            Topic::Tick => json(SCHEMA_TICK_NAME, SCHEMA_TICK),
            Topic::Events => json(SCHEMA_EVENT_NAME, SCHEMA_EVENT),
            Topic::JointStates | Topic::Action => proto(foxglove::Schema::JointStates),
            Topic::Tf => proto(foxglove::Schema::FrameTransforms),
            Topic::EgoPoints | Topic::ThirdPoints | Topic::WorldPoints => {
                proto(foxglove::Schema::PointCloud)
            }
            Topic::Rgb => proto(foxglove::Schema::RawImage),
        }
    }
}

/// The MCAP message sequence number of a tick. MCAP sequences are 32-bit; episodes are far
/// shorter than 2^32 ticks, and the exact tick travels in `/idp3/tick` anyway.
pub(crate) fn sequence_of(tick: u64) -> u32 {
    u32::try_from(tick).unwrap_or(u32::MAX)
}

/// Simulated time (s) as MCAP log time (ns). Negative or non-finite times clamp to 0 (MCAP
/// times are unsigned); the exact time is kept in `/idp3/tick`.
pub(crate) fn time_to_nanos(t: f64) -> u64 {
    if t.is_finite() && t > 0.0 {
        // `as` saturates, so absurdly large times cannot overflow.
        (t * 1e9).round() as u64
    } else {
        0
    }
}

/// The bit pattern of an `f64` as 16 hex digits: exact, and a string so that JSON tools that
/// hold numbers as doubles (JavaScript, hence Foxglove) do not round it.
pub(crate) fn f64_bits_hex(v: f64) -> String {
    format!("{:016x}", v.to_bits())
}

/// `v` with every object's keys in sorted order, as recordings store JSON: `serde_json` keeps
/// insertion order when a dependency turns on its `preserve_order` feature (zarrs does), and a
/// recording's bytes must not depend on the order a config or event was built in.
pub(crate) fn sorted_keys(v: &serde_json::Value) -> serde_json::Value {
    match v {
        serde_json::Value::Array(items) => {
            serde_json::Value::Array(items.iter().map(sorted_keys).collect())
        }
        serde_json::Value::Object(map) => {
            let mut entries: Vec<(&String, &serde_json::Value)> = map.iter().collect();
            entries.sort_by(|a, b| a.0.cmp(b.0));
            serde_json::Value::Object(
                entries
                    .into_iter()
                    .map(|(k, v)| (k.clone(), sorted_keys(v)))
                    .collect(),
            )
        }
        other => other.clone(),
    }
}

/// The bits of every floating-point number in `v`, in the order `serde_json` serializes them
/// (and parses them back), which is the order [`super::reader`] patches them in.
pub(crate) fn collect_f64_bits(v: &serde_json::Value, out: &mut Vec<String>) {
    match v {
        serde_json::Value::Number(n) if n.is_f64() => {
            if let Some(x) = n.as_f64() {
                out.push(f64_bits_hex(x));
            }
        }
        serde_json::Value::Array(items) => {
            for item in items {
                collect_f64_bits(item, out);
            }
        }
        serde_json::Value::Object(map) => {
            for item in map.values() {
                collect_f64_bits(item, out);
            }
        }
        _ => {}
    }
}

/// One message of a tick: its topic, MCAP sequence and log time, and encoded payload.
#[derive(Clone, Debug, PartialEq)]
pub struct EncodedMessage {
    pub topic: Topic,
    pub sequence: u32,
    /// Simulated time (ns).
    pub log_time: u64,
    pub data: Vec<u8>,
}

/// Encodes ticks for one episode's channel layout: the state and action channel names and the
/// optical frame of the recorded image.
#[derive(Clone, Debug)]
pub struct FrameEncoder {
    state_names: Vec<String>,
    action_names: Vec<String>,
    image_frame: &'static str,
}

impl FrameEncoder {
    /// `view` is the recorded view (`"ego"` or `"third"`), whose optical frame the image is in.
    pub fn new(state_names: Vec<String>, action_names: Vec<String>, view: &str) -> Self {
        Self {
            state_names,
            action_names,
            image_frame: if view == "third" {
                FRAME_THIRD
            } else {
                FRAME_EGO
            },
        }
    }

    /// The messages of tick `f`, in the order a recording writes them, for the topics `wanted`
    /// selects (a recording wants all; the live view only what a client subscribed to).
    pub fn encode(
        &self,
        f: &FrameRecord,
        wanted: impl Fn(Topic) -> bool,
    ) -> Result<Vec<EncodedMessage>, String> {
        if let Some(img) = &f.rgb {
            check_image(img).map_err(|e| format!("tick {}: {e}", f.tick))?;
        }
        let sequence = sequence_of(f.tick);
        let log_time = time_to_nanos(f.time);
        let timestamp = foxglove::timestamp_from_nanos(log_time);
        let mut out = Vec::new();
        let mut push = |topic: Topic, data: Vec<u8>| {
            out.push(EncodedMessage {
                topic,
                sequence,
                log_time,
                data,
            })
        };

        // The tick message carries the exact bits of the events' floats, so it is built
        // whenever either is wanted.
        let mut event_payloads = Vec::new();
        if wanted(Topic::Tick) || wanted(Topic::Events) {
            let mut event_f64_bits = Vec::with_capacity(f.events.len());
            for e in &f.events {
                let e = &sorted_keys(e);
                let mut bits = Vec::new();
                collect_f64_bits(e, &mut bits);
                event_f64_bits.push(bits);
                event_payloads.push(
                    serde_json::to_vec(e)
                        .map_err(|err| format!("tick {}: event as JSON: {err}", f.tick))?,
                );
            }
            if event_f64_bits.iter().all(Vec::is_empty) {
                event_f64_bits.clear();
            }
            let tick = TickMessage {
                tick: f.tick,
                time: f.time.is_finite().then_some(f.time),
                time_bits: f64_bits_hex(f.time),
                event_f64_bits,
            };
            if wanted(Topic::Tick) {
                let tick = serde_json::to_vec(&tick)
                    .map_err(|e| format!("tick {}: tick message: {e}", f.tick))?;
                push(Topic::Tick, tick);
            }
        }
        if wanted(Topic::JointStates) {
            push(
                Topic::JointStates,
                joint_states(&self.state_names, "state", &f.state, timestamp).encode_to_vec(),
            );
        }
        if wanted(Topic::Action) {
            push(
                Topic::Action,
                joint_states(&self.action_names, "action", &f.action, timestamp).encode_to_vec(),
            );
        }
        if !f.poses.is_empty() && wanted(Topic::Tf) {
            push(
                Topic::Tf,
                frame_transforms(&f.poses, timestamp).encode_to_vec(),
            );
        }
        let clouds = [
            (Topic::EgoPoints, Some(&f.ego_cloud), FRAME_EGO),
            (Topic::ThirdPoints, f.third_cloud.as_ref(), FRAME_THIRD),
            (Topic::WorldPoints, f.world_cloud.as_ref(), FRAME_WORLD),
        ];
        for (topic, cloud, frame_id) in clouds {
            if let Some(c) = cloud.filter(|_| wanted(topic)) {
                push(topic, point_cloud(c, frame_id, timestamp).encode_to_vec());
            }
        }
        if let Some(img) = f.rgb.as_ref().filter(|_| wanted(Topic::Rgb)) {
            push(
                Topic::Rgb,
                raw_image(img, self.image_frame, timestamp).encode_to_vec(),
            );
        }
        if wanted(Topic::Events) {
            for payload in event_payloads {
                push(Topic::Events, payload);
            }
        }
        Ok(out)
    }
}

fn check_image(img: &RgbImage) -> Result<(), String> {
    let expected = u64::from(img.width) * u64::from(img.height);
    if img.pixels.len() as u64 != expected {
        return Err(format!(
            "RGB image is {}x{} but has {} pixels",
            img.width,
            img.height,
            img.pixels.len()
        ));
    }
    if u64::from(img.width) * 3 > u64::from(u32::MAX) {
        return Err(format!("RGB image width {} is too large", img.width));
    }
    Ok(())
}

fn joint_states(names: &[String], prefix: &str, values: &[f32], ts: Timestamp) -> JointStates {
    JointStates {
        timestamp: Some(ts),
        joints: values
            .iter()
            .enumerate()
            .map(|(i, &v)| JointState {
                name: names
                    .get(i)
                    .cloned()
                    .unwrap_or_else(|| format!("{prefix}_{i}")),
                position: Some(f64::from(v)),
                ..JointState::default()
            })
            .collect(),
    }
}

pub(crate) fn frame_transforms(poses: &[WorldPose], ts: Timestamp) -> FrameTransforms {
    FrameTransforms {
        transforms: poses
            .iter()
            .map(|p| FrameTransform {
                timestamp: Some(ts),
                parent_frame_id: p.parent.clone(),
                child_frame_id: p.name.clone(),
                translation: Some(Vector3 {
                    x: f64::from(p.translation[0]),
                    y: f64::from(p.translation[1]),
                    z: f64::from(p.translation[2]),
                }),
                rotation: Some(Quaternion {
                    x: f64::from(p.rotation[0]),
                    y: f64::from(p.rotation[1]),
                    z: f64::from(p.rotation[2]),
                    w: f64::from(p.rotation[3]),
                }),
            })
            .collect(),
    }
}

/// Whether every colour of `points` is a whole number 0-255, so that UINT8 holds it exactly
/// (compared by bits: -0.0 is not 0).
fn colours_are_bytes(points: &[Point]) -> bool {
    points.iter().all(|p| {
        p[3..]
            .iter()
            .all(|&c| c.to_bits() == f32::from(c as u8).to_bits())
    })
}

fn point_cloud(points: &[Point], frame_id: &str, ts: Timestamp) -> PointCloud {
    // Filled in place rather than extended a few bytes at a time (a frame has 10,000 points).
    let rgb8 = colours_are_bytes(points);
    let (stride, fields) = if rgb8 {
        (
            POINT_STRIDE_RGB8,
            [0u32, 4, 8, 12, 13, 14].map(|o| {
                let ty = if o < 12 {
                    NumericType::Float32
                } else {
                    NumericType::Uint8
                };
                (o, ty)
            }),
        )
    } else {
        (
            POINT_STRIDE,
            [0u32, 4, 8, 12, 16, 20].map(|o| (o, NumericType::Float32)),
        )
    };
    let mut data = vec![0u8; points.len() * stride as usize];
    for (bytes, p) in data.chunks_exact_mut(stride as usize).zip(points) {
        for (k, c) in p[..3].iter().enumerate() {
            bytes[4 * k..4 * k + 4].copy_from_slice(&c.to_le_bytes());
        }
        if rgb8 {
            for k in 0..3 {
                bytes[12 + k] = p[3 + k] as u8;
            }
        } else {
            for k in 0..3 {
                bytes[12 + 4 * k..16 + 4 * k].copy_from_slice(&p[3 + k].to_le_bytes());
            }
        }
    }
    PointCloud {
        timestamp: Some(ts),
        frame_id: frame_id.to_owned(),
        pose: Some(foxglove::identity_pose()),
        point_stride: stride,
        fields: POINT_FIELDS
            .iter()
            .zip(fields)
            .map(|(name, (offset, ty))| PackedElementField {
                name: (*name).to_owned(),
                offset,
                r#type: ty as i32,
            })
            .collect(),
        data: data.into(),
    }
}

fn raw_image(img: &RgbImage, frame_id: &str, ts: Timestamp) -> RawImage {
    let data = img.pixels.as_flattened().to_vec();
    RawImage {
        timestamp: Some(ts),
        frame_id: frame_id.to_owned(),
        width: img.width,
        height: img.height,
        encoding: "rgb8".to_owned(),
        step: img.width.saturating_mul(3),
        data: data.into(),
    }
}
