//! [`EpisodeWriter`]: one demonstration episode into one MCAP file.
//!
//! Two guarantees shape the design:
//!
//! - **Atomic**: the episode is written to `NAME.mcap.partial` next to the target and renamed onto
//!   it only after the summary is written and the data fsynced. A crash, a `^C` or an error leaves
//!   either the previous complete file or nothing under the target name, and dropping an
//!   unfinished writer deletes the partial file, so a dataset directory never holds half an
//!   episode that a training run would trip over.
//! - **Deterministic**: the same episode gives a byte-identical file. No wall-clock time is
//!   written (attachment times are 0, message times are simulated time), the library string is
//!   fixed, channels are registered in first-use order, zstd runs single-threaded at a fixed
//!   level, and every serializer used here is order-stable.
//!
//! Exactness: `f32` values go through protobuf `double`/`FLOAT32` fields bit for bit. JSON is
//! used only where Foxglove expects it (events) or for human-readable extras; because
//! `serde_json` does not round-trip every `f64` exactly without its `float_roundtrip` feature,
//! the bit pattern of every `f64` that travels as JSON (tick time, floats inside events and the
//! config) is stored alongside as a hex string, and the reader restores the exact values from it.

use std::collections::BTreeMap;
use std::fs::{self, File};
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use mcap::records::MessageHeader;
use mcap::{Attachment, Compression, McapError, WriteOptions};
use serde::{Deserialize, Serialize};

use super::foxglove::{
    self, FrameTransform, FrameTransforms, JointState, JointStates, Message, NumericType,
    PackedElementField, PointCloud, Quaternion, RawImage, Timestamp, Vector3,
};
use super::frame::{EpisodeMeta, FrameRecord, RgbImage, WorldPose};
use super::RecordError;
use crate::sensor::pointcloud::Point;

/// Value of the `format` key in the `episode` metadata record. The reader refuses other values,
/// so a future layout change cannot be misread silently.
pub const FORMAT: &str = "idp3-episode/1";
/// The MCAP header's `library` field: fixed (not the mcap crate's version) so that upgrading a
/// dependency does not change the bytes of a recording.
pub const LIBRARY: &str = "idp3-record/1";
/// Name of the metadata record holding the episode header.
pub const METADATA_NAME: &str = "episode";
/// Name of the attachment holding the full [`EpisodeMeta`] as JSON.
pub const ATTACHMENT_NAME: &str = "episode_meta.json";
/// Extension appended to the target file name while the episode is being written.
pub const PARTIAL_SUFFIX: &str = ".partial";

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

/// Byte stride of one point: x, y, z, red, green, blue, each FLOAT32.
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

/// The channels of an episode file. Their order here is irrelevant; ids are assigned on first
/// use, which is deterministic for a given episode.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Topic {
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

const NUM_TOPICS: usize = 9;

enum SchemaKind {
    Proto(foxglove::Schema),
    Json {
        name: &'static str,
        schema: &'static str,
    },
}

impl Topic {
    fn name(self) -> &'static str {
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

    fn schema(self) -> SchemaKind {
        match self {
            Topic::Tick => SchemaKind::Json {
                name: SCHEMA_TICK_NAME,
                schema: SCHEMA_TICK,
            },
            Topic::Events => SchemaKind::Json {
                name: SCHEMA_EVENT_NAME,
                schema: SCHEMA_EVENT,
            },
            Topic::JointStates | Topic::Action => SchemaKind::Proto(foxglove::Schema::JointStates),
            Topic::Tf => SchemaKind::Proto(foxglove::Schema::FrameTransforms),
            Topic::EgoPoints | Topic::ThirdPoints | Topic::WorldPoints => {
                SchemaKind::Proto(foxglove::Schema::PointCloud)
            }
            Topic::Rgb => SchemaKind::Proto(foxglove::Schema::RawImage),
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

/// The `episode` metadata record: every [`EpisodeMeta`] field as a string, readable with
/// `mcap info`/Foxglove, and exact (floats in Rust's shortest round-trip form, config floats with
/// their bits).
pub(crate) fn meta_to_map(meta: &EpisodeMeta) -> Result<BTreeMap<String, String>, String> {
    let mut config_bits = Vec::new();
    collect_f64_bits(&meta.config, &mut config_bits);
    let mut m = BTreeMap::new();
    m.insert("format".to_owned(), FORMAT.to_owned());
    m.insert("task".to_owned(), meta.task.clone());
    m.insert("scene".to_owned(), meta.scene.clone());
    m.insert("scene_file".to_owned(), meta.scene_file.clone());
    m.insert("seed".to_owned(), meta.seed.to_string());
    m.insert("view".to_owned(), meta.view.clone());
    // `{:?}` prints the shortest string that parses back to the same f64 (also NaN and inf).
    m.insert(
        "control_period".to_owned(),
        format!("{:?}", meta.control_period),
    );
    m.insert("config".to_owned(), to_json(&meta.config)?);
    m.insert("config_f64_bits".to_owned(), to_json(&config_bits)?);
    m.insert("crate_version".to_owned(), meta.crate_version.clone());
    m.insert("state_names".to_owned(), to_json(&meta.state_names)?);
    m.insert("action_names".to_owned(), to_json(&meta.action_names)?);
    Ok(m)
}

fn to_json<T: Serialize + ?Sized>(v: &T) -> Result<String, String> {
    serde_json::to_string(v).map_err(|e| e.to_string())
}

/// Writes one episode; see the module docs for the atomicity and determinism guarantees.
pub struct EpisodeWriter {
    path: PathBuf,
    partial: PathBuf,
    /// `None` only transiently inside `finish`/`drop`.
    mcap: Option<mcap::Writer<BufWriter<File>>>,
    channels: [Option<u16>; NUM_TOPICS],
    state_names: Vec<String>,
    action_names: Vec<String>,
    /// Frame id of the RGB image: the optical frame of the recorded view.
    image_frame: &'static str,
    finished: bool,
}

impl EpisodeWriter {
    /// Starts an episode that will appear at `path` when [`finish`](Self::finish) succeeds.
    /// Writes the header (metadata record and `episode_meta.json` attachment) right away, so a
    /// header that cannot be serialized fails here rather than after the episode was simulated.
    pub fn create(path: &Path, meta: &EpisodeMeta) -> Result<EpisodeWriter, RecordError> {
        let Some(file_name) = path.file_name() else {
            return Err(RecordError::Invalid {
                file: path.to_path_buf(),
                message: "the output path has no file name".to_owned(),
            });
        };
        let mut partial_name = file_name.to_os_string();
        partial_name.push(PARTIAL_SUFFIX);
        let partial = path.with_file_name(partial_name);
        let file = File::create(&partial).map_err(|source| RecordError::Io {
            file: partial.clone(),
            message: "cannot create the temporary recording file".to_owned(),
            source,
        })?;
        let options = WriteOptions::new()
            .compression(Some(Compression::Zstd))
            // Level 2, measured on a 4-round Pick&Place recording (98 MB at level 3): 4 percent
            // larger files for a fifth less recording time; level 1 saves little more for 21 percent.
            .compression_level(2)
            // Multithreaded zstd is not byte-deterministic and the machine is shared anyway.
            .compression_threads(0)
            .library(LIBRARY)
            .profile("");
        let mcap = match options.create(BufWriter::new(file)) {
            Ok(m) => m,
            Err(e) => {
                let _ = fs::remove_file(&partial);
                return Err(mcap_error(&partial, "cannot start the MCAP file", e));
            }
        };
        // From here on `Drop` removes the partial file on any early return.
        let mut w = EpisodeWriter {
            path: path.to_path_buf(),
            partial,
            mcap: Some(mcap),
            channels: [None; NUM_TOPICS],
            state_names: meta.state_names.clone(),
            action_names: meta.action_names.clone(),
            image_frame: if meta.view == "third" {
                FRAME_THIRD
            } else {
                FRAME_EGO
            },
            finished: false,
        };
        w.write_header(meta)?;
        Ok(w)
    }

    /// The final path of the recording.
    pub fn path(&self) -> &Path {
        &self.path
    }

    fn invalid(&self, message: String) -> RecordError {
        RecordError::Invalid {
            file: self.path.clone(),
            message,
        }
    }

    fn mcap(&mut self) -> Result<&mut mcap::Writer<BufWriter<File>>, RecordError> {
        match self.mcap.as_mut() {
            Some(m) => Ok(m),
            None => Err(RecordError::Invalid {
                file: self.path.clone(),
                message: "the writer was already finished".to_owned(),
            }),
        }
    }

    fn write_header(&mut self, meta: &EpisodeMeta) -> Result<(), RecordError> {
        let map = meta_to_map(meta).map_err(|e| self.invalid(format!("episode header: {e}")))?;
        let json = serde_json::to_vec_pretty(meta)
            .map_err(|e| self.invalid(format!("episode header as JSON: {e}")))?;
        let partial = self.partial.clone();
        let m = self.mcap()?;
        m.write_metadata(&mcap::records::Metadata {
            name: METADATA_NAME.to_owned(),
            metadata: map,
        })
        .map_err(|e| mcap_error(&partial, "cannot write the episode metadata", e))?;
        m.attach(&Attachment {
            log_time: 0,
            create_time: 0,
            name: ATTACHMENT_NAME.to_owned(),
            media_type: "application/json".to_owned(),
            data: json.into(),
        })
        .map_err(|e| mcap_error(&partial, "cannot write the episode attachment", e))
    }

    /// The channel id of `topic`, registering its schema and channel on first use.
    fn channel(&mut self, topic: Topic) -> Result<u16, RecordError> {
        if let Some(id) = self.channels[topic as usize] {
            return Ok(id);
        }
        let partial = self.partial.clone();
        let (schema, encoding) = match topic.schema() {
            SchemaKind::Proto(s) => (
                s.sdk_schema().ok_or_else(|| {
                    self.invalid(format!("the Foxglove SDK ships no schema for {s:?}"))
                })?,
                foxglove::MESSAGE_ENCODING,
            ),
            SchemaKind::Json { name, schema } => (
                ::foxglove::Schema::new(name, "jsonschema", schema.as_bytes()),
                "json",
            ),
        };
        let m = self.mcap()?;
        let schema_id = m
            .add_schema(&schema.name, &schema.encoding, &schema.data)
            .map_err(|e| mcap_error(&partial, "cannot add a schema", e))?;
        let id = m
            .add_channel(schema_id, topic.name(), encoding, &BTreeMap::new())
            .map_err(|e| mcap_error(&partial, "cannot add a channel", e))?;
        self.channels[topic as usize] = Some(id);
        Ok(id)
    }

    fn message(
        &mut self,
        topic: Topic,
        sequence: u32,
        time_ns: u64,
        data: &[u8],
    ) -> Result<(), RecordError> {
        let channel_id = self.channel(topic)?;
        let partial = self.partial.clone();
        self.mcap()?
            .write_to_known_channel(
                &MessageHeader {
                    channel_id,
                    sequence,
                    log_time: time_ns,
                    publish_time: time_ns,
                },
                data,
            )
            .map_err(|e| {
                mcap_error(
                    &partial,
                    &format!("cannot write a {} message", topic.name()),
                    e,
                )
            })
    }

    /// Appends one control tick. Frames are read back in the order they were written.
    pub fn write_frame(&mut self, f: &FrameRecord) -> Result<(), RecordError> {
        if let Some(img) = &f.rgb {
            check_image(img).map_err(|e| self.invalid(format!("tick {}: {e}", f.tick)))?;
        }
        let seq = sequence_of(f.tick);
        let ns = time_to_nanos(f.time);
        let timestamp = foxglove::timestamp_from_nanos(ns);

        let mut event_f64_bits = Vec::with_capacity(f.events.len());
        let mut event_payloads = Vec::with_capacity(f.events.len());
        for e in &f.events {
            let mut bits = Vec::new();
            collect_f64_bits(e, &mut bits);
            event_f64_bits.push(bits);
            event_payloads.push(
                serde_json::to_vec(e).map_err(|err| {
                    self.invalid(format!("tick {}: event as JSON: {err}", f.tick))
                })?,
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
        let tick = serde_json::to_vec(&tick)
            .map_err(|e| self.invalid(format!("tick {}: tick message: {e}", f.tick)))?;
        self.message(Topic::Tick, seq, ns, &tick)?;

        let state = joint_states(&self.state_names, "state", &f.state, timestamp).encode_to_vec();
        self.message(Topic::JointStates, seq, ns, &state)?;
        let action =
            joint_states(&self.action_names, "action", &f.action, timestamp).encode_to_vec();
        self.message(Topic::Action, seq, ns, &action)?;
        if !f.poses.is_empty() {
            let tf = frame_transforms(&f.poses, timestamp).encode_to_vec();
            self.message(Topic::Tf, seq, ns, &tf)?;
        }
        let ego = point_cloud(&f.ego_cloud, FRAME_EGO, timestamp).encode_to_vec();
        self.message(Topic::EgoPoints, seq, ns, &ego)?;
        if let Some(c) = &f.third_cloud {
            let msg = point_cloud(c, FRAME_THIRD, timestamp).encode_to_vec();
            self.message(Topic::ThirdPoints, seq, ns, &msg)?;
        }
        if let Some(c) = &f.world_cloud {
            let msg = point_cloud(c, FRAME_WORLD, timestamp).encode_to_vec();
            self.message(Topic::WorldPoints, seq, ns, &msg)?;
        }
        if let Some(img) = &f.rgb {
            let msg = raw_image(img, self.image_frame, timestamp).encode_to_vec();
            self.message(Topic::Rgb, seq, ns, &msg)?;
        }
        for payload in &event_payloads {
            self.message(Topic::Events, seq, ns, payload)?;
        }
        Ok(())
    }

    /// Completes the file (summary, footer), fsyncs it and renames it onto the target path,
    /// replacing any previous recording there. Returns the target path.
    pub fn finish(mut self) -> Result<PathBuf, RecordError> {
        let partial = self.partial.clone();
        let Some(mut mcap) = self.mcap.take() else {
            return Err(self.invalid("the writer was already finished".to_owned()));
        };
        mcap.finish()
            .map_err(|e| mcap_error(&partial, "cannot finish the MCAP file", e))?;
        let file = mcap
            .into_inner()
            .into_inner()
            .map_err(|e| RecordError::Io {
                file: partial.clone(),
                message: "cannot flush the recording".to_owned(),
                source: e.into_error(),
            })?;
        file.sync_all().map_err(|source| RecordError::Io {
            file: partial.clone(),
            message: "cannot fsync the recording".to_owned(),
            source,
        })?;
        drop(file);
        fs::rename(&partial, &self.path).map_err(|source| RecordError::Io {
            file: self.path.clone(),
            message: format!("cannot rename {} onto the target", partial.display()),
            source,
        })?;
        self.finished = true;
        sync_parent_dir(&self.path);
        Ok(self.path.clone())
    }
}

impl Drop for EpisodeWriter {
    /// An unfinished episode is discarded: the partial file is closed without a summary and
    /// deleted, so no incomplete recording is left behind.
    fn drop(&mut self) {
        if self.finished {
            return;
        }
        if let Some(m) = self.mcap.take() {
            // `into_inner` skips the summary that `mcap::Writer`'s own `Drop` would write.
            drop(m.into_inner());
        }
        let _ = fs::remove_file(&self.partial);
    }
}

/// Makes the rename durable (the directory entry), where the platform allows opening a
/// directory; failure only weakens crash-durability, not correctness, so it is ignored.
fn sync_parent_dir(path: &Path) {
    #[cfg(unix)]
    {
        let dir = match path.parent() {
            Some(p) if !p.as_os_str().is_empty() => p,
            _ => Path::new("."),
        };
        if let Ok(d) = File::open(dir) {
            let _ = d.sync_all();
        }
    }
    #[cfg(not(unix))]
    let _ = path;
}

fn mcap_error(file: &Path, what: &str, e: McapError) -> RecordError {
    match e {
        McapError::Io(source) => RecordError::Io {
            file: file.to_path_buf(),
            message: what.to_owned(),
            source,
        },
        other => RecordError::Invalid {
            file: file.to_path_buf(),
            message: format!("{what}: {other}"),
        },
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

fn frame_transforms(poses: &[WorldPose], ts: Timestamp) -> FrameTransforms {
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

fn point_cloud(points: &[Point], frame_id: &str, ts: Timestamp) -> PointCloud {
    // Filled in place rather than extended four bytes at a time (a frame has 60,000 floats).
    let mut data = vec![0u8; points.len() * POINT_STRIDE as usize];
    for (bytes, c) in data.chunks_exact_mut(4).zip(points.as_flattened()) {
        bytes.copy_from_slice(&c.to_le_bytes());
    }
    PointCloud {
        timestamp: Some(ts),
        frame_id: frame_id.to_owned(),
        pose: Some(foxglove::identity_pose()),
        point_stride: POINT_STRIDE,
        fields: POINT_FIELDS
            .iter()
            .zip(0u32..)
            .map(|(name, i)| PackedElementField {
                name: (*name).to_owned(),
                offset: 4 * i,
                r#type: NumericType::Float32 as i32,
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
