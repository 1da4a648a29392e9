//! Reading episodes back: [`read_episode`] for one file, [`Dataset`] for a directory.
//!
//! A recording is validated before anything in it is interpreted: magic bytes at both ends, the
//! data-section and summary-section CRCs (which cover every byte before the footer, metadata and
//! attachments included) and the chunk CRCs. A truncated, cut or bit-flipped file is therefore
//! reported as a [`RecordError::Corrupt`] naming the file and the defect, rather than decoded
//! into subtly wrong training data or a panic deep inside a parser.
//!
//! Frames are rebuilt in file order: each `/idp3/tick` message opens a frame and the messages
//! after it (with the same MCAP sequence number) fill it in. Messages on unknown topics are
//! ignored, so later versions may add channels without breaking older readers.

use std::collections::{BTreeMap, HashMap};
use std::fs;
use std::path::{Path, PathBuf};

use mcap::records::Record;
use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};
use mcap::McapError;
use rayon::prelude::*;
use serde_json::Value;

use super::encode::{
    sequence_of, TickMessage, POINT_FIELDS, TOPIC_ACTION, TOPIC_EGO_POINTS, TOPIC_EVENTS,
    TOPIC_JOINT_STATES, TOPIC_RGB, TOPIC_TF, TOPIC_THIRD_POINTS, TOPIC_TICK, TOPIC_WORLD_POINTS,
};
use super::foxglove::{
    self, FrameTransforms, JointStates, Message, NumericType, PointCloud, RawImage,
};
use super::frame::{EpisodeMeta, FrameRecord, RgbImage, WorldPose};
use super::writer::{FORMAT, METADATA_NAME};
use super::RecordError;
use crate::sensor::pointcloud::Point;

/// The episode recordings (`*.mcap`) in `dir`, in file-name order (the order a [`Dataset`]
/// holds them in); an error when there are none.
pub fn episode_paths(dir: &Path) -> Result<Vec<PathBuf>, RecordError> {
    let list_err = |source| RecordError::Io {
        file: dir.to_path_buf(),
        message: "cannot list the dataset directory".to_owned(),
        source,
    };
    let mut paths = Vec::new();
    for entry in fs::read_dir(dir).map_err(list_err)? {
        let path = entry.map_err(list_err)?.path();
        if path.extension().is_some_and(|e| e == "mcap") && path.is_file() {
            paths.push(path);
        }
    }
    paths.sort_by(|a, b| a.file_name().cmp(&b.file_name()));
    if paths.is_empty() {
        return Err(RecordError::NoRecordings {
            file: dir.to_path_buf(),
            message: "no episode recordings (*.mcap) in this directory".to_owned(),
        });
    }
    Ok(paths)
}

/// One recorded episode.
#[derive(Clone, Debug, PartialEq)]
pub struct Episode {
    /// The file it was read from.
    pub path: PathBuf,
    pub meta: EpisodeMeta,
    pub frames: Vec<FrameRecord>,
}

/// Reads one episode file, reconstructing exactly the [`EpisodeMeta`] and [`FrameRecord`]s that
/// were written.
pub fn read_episode(path: &Path) -> Result<(EpisodeMeta, Vec<FrameRecord>), RecordError> {
    let bytes = fs::read(path).map_err(|source| RecordError::Io {
        file: path.to_path_buf(),
        message: "cannot read the recording".to_owned(),
        source,
    })?;
    decode_episode(path, &bytes)
}

/// [`read_episode`] on bytes already in memory; `path` is only used in error messages.
pub fn decode_episode(
    path: &Path,
    bytes: &[u8],
) -> Result<(EpisodeMeta, Vec<FrameRecord>), RecordError> {
    validate_container(path, bytes)?;
    let mut state = ReadState::default();
    let options = LinearReaderOptions::default().with_validate_chunk_crcs(true);
    drive(path, bytes, options, |opcode, data| {
        state.record(opcode, data).map_err(|e| e.at(path))
    })?;
    state.finish().map_err(|e| e.at(path))
}

fn corrupt(path: &Path, message: impl Into<String>) -> RecordError {
    RecordError::Corrupt {
        file: path.to_path_buf(),
        message: message.into(),
    }
}

/// Checks the container without decoding any record, so that only intact bytes reach the
/// record parsers (which index into records by their length fields).
fn validate_container(path: &Path, bytes: &[u8]) -> Result<(), RecordError> {
    if bytes.is_empty() {
        return Err(corrupt(path, "the file is empty"));
    }
    if !bytes.starts_with(mcap::MAGIC) {
        return Err(corrupt(
            path,
            "bad magic bytes at the start: not an MCAP file",
        ));
    }
    if !bytes.ends_with(mcap::MAGIC) {
        return Err(corrupt(
            path,
            "no MCAP magic bytes at the end: the file is truncated (an interrupted write or an incomplete copy)",
        ));
    }
    let mut saw_footer = false;
    let options = LinearReaderOptions::default()
        .with_emit_chunks(true)
        .with_validate_data_section_crc(true)
        .with_validate_summary_section_crc(true)
        .with_check_finishes_after_end_magic(true)
        .with_record_length_limit(bytes.len());
    drive(path, bytes, options, |opcode, _| {
        if opcode == mcap::records::op::FOOTER {
            saw_footer = true;
        }
        Ok(())
    })?;
    if !saw_footer {
        return Err(corrupt(path, "the file has no footer record"));
    }
    Ok(())
}

/// Feeds `bytes` through mcap's sans-I/O reader, calling `on_record` for each record.
fn drive(
    path: &Path,
    bytes: &[u8],
    options: LinearReaderOptions,
    mut on_record: impl FnMut(u8, &[u8]) -> Result<(), RecordError>,
) -> Result<(), RecordError> {
    let mut reader = LinearReader::new_with_options(options);
    let mut rest = bytes;
    while let Some(event) = reader.next_event() {
        match event.map_err(|e| container_error(path, e))? {
            LinearReadEvent::ReadRequest(need) => {
                let n = need.min(rest.len());
                reader.insert(n).copy_from_slice(&rest[..n]);
                // 0 bytes tells the reader it reached the end of the file.
                reader.notify_read(n);
                rest = &rest[n..];
            }
            LinearReadEvent::Record { opcode, data } => on_record(opcode, data)?,
        }
    }
    Ok(())
}

fn container_error(path: &Path, e: McapError) -> RecordError {
    let message = match &e {
        McapError::BadMagic => "bad magic bytes: not an MCAP file, or a damaged one".to_owned(),
        McapError::UnexpectedEof => {
            "the file ends in the middle of a record: it is truncated (an interrupted write or an incomplete copy)".to_owned()
        }
        McapError::UnexpectedEoc => "a chunk ends in the middle of a record: the file is damaged".to_owned(),
        McapError::BadDataCrc { .. }
        | McapError::BadSummaryCrc { .. }
        | McapError::BadChunkCrc { .. }
        | McapError::BadAttachmentCrc { .. } => format!("checksum mismatch, the bytes were altered: {e}"),
        McapError::BytesAfterEndMagic => "unexpected bytes after the end of the MCAP data".to_owned(),
        other => format!("invalid MCAP structure: {other}"),
    };
    corrupt(path, message)
}

/// An error found while interpreting records, before the file name is attached.
enum Problem {
    Corrupt(String),
    Format(String),
}

impl Problem {
    fn at(self, path: &Path) -> RecordError {
        match self {
            Problem::Corrupt(message) => RecordError::Corrupt {
                file: path.to_path_buf(),
                message,
            },
            Problem::Format(message) => RecordError::Format {
                file: path.to_path_buf(),
                message,
            },
        }
    }
}

struct ChannelInfo {
    topic: String,
    encoding: String,
}

/// Bit flags for the single-message topics of a frame, to reject duplicates.
const SEEN_STATE: u8 = 1;
const SEEN_ACTION: u8 = 2;
const SEEN_TF: u8 = 4;
const SEEN_EGO: u8 = 8;
const SEEN_THIRD: u8 = 16;
const SEEN_WORLD: u8 = 32;
const SEEN_RGB: u8 = 64;

struct PendingFrame {
    frame: FrameRecord,
    sequence: u32,
    event_f64_bits: Vec<Vec<String>>,
    seen: u8,
}

#[derive(Default)]
struct ReadState {
    channels: HashMap<u16, ChannelInfo>,
    meta: Option<BTreeMap<String, String>>,
    frames: Vec<FrameRecord>,
    current: Option<PendingFrame>,
    /// Past the data end record: the summary only repeats what was read.
    in_summary: bool,
}

impl ReadState {
    fn record(&mut self, opcode: u8, data: &[u8]) -> Result<(), Problem> {
        if self.in_summary {
            return Ok(());
        }
        let record = mcap::parse_record(opcode, data).map_err(|e| {
            Problem::Corrupt(format!("unparsable record (opcode {opcode:#04x}): {e}"))
        })?;
        match record {
            Record::Channel(ch) => {
                self.channels.insert(
                    ch.id,
                    ChannelInfo {
                        topic: ch.topic,
                        encoding: ch.message_encoding,
                    },
                );
            }
            Record::Metadata(m) if m.name == METADATA_NAME => {
                if self.meta.is_some() {
                    return Err(Problem::Format(format!(
                        "more than one `{METADATA_NAME}` metadata record"
                    )));
                }
                self.meta = Some(m.metadata);
            }
            Record::Message { header, data } => {
                let Some(ch) = self.channels.get(&header.channel_id) else {
                    return Err(Problem::Corrupt(format!(
                        "message on unknown channel {}",
                        header.channel_id
                    )));
                };
                let topic = ch.topic.clone();
                let encoding = ch.encoding.clone();
                self.message(&topic, &encoding, header.sequence, &data)?;
            }
            Record::DataEnd(_) => self.in_summary = true,
            _ => {}
        }
        Ok(())
    }

    fn message(
        &mut self,
        topic: &str,
        encoding: &str,
        sequence: u32,
        data: &[u8],
    ) -> Result<(), Problem> {
        let expected_encoding = match topic {
            TOPIC_TICK | TOPIC_EVENTS => "json",
            TOPIC_JOINT_STATES | TOPIC_ACTION | TOPIC_TF | TOPIC_EGO_POINTS
            | TOPIC_THIRD_POINTS | TOPIC_WORLD_POINTS | TOPIC_RGB => "protobuf",
            // Unknown channels are someone else's extension.
            _ => return Ok(()),
        };
        if encoding != expected_encoding {
            return Err(Problem::Format(format!(
                "{topic} has message encoding `{encoding}`, expected `{expected_encoding}`"
            )));
        }
        if topic == TOPIC_TICK {
            return self.tick(data);
        }
        let Some(cur) = self.current.as_mut() else {
            return Err(Problem::Format(format!(
                "a {topic} message comes before the first {TOPIC_TICK} message"
            )));
        };
        if sequence != cur.sequence {
            return Err(Problem::Format(format!(
                "a {topic} message with sequence {sequence} follows tick {} (sequence {})",
                cur.frame.tick, cur.sequence
            )));
        }
        let tick = cur.frame.tick;
        let bad = |what: &str, e: &dyn std::fmt::Display| {
            Problem::Corrupt(format!(
                "tick {tick}: undecodable {topic} message ({what}): {e}"
            ))
        };
        let flag = match topic {
            TOPIC_JOINT_STATES => SEEN_STATE,
            TOPIC_ACTION => SEEN_ACTION,
            TOPIC_TF => SEEN_TF,
            TOPIC_EGO_POINTS => SEEN_EGO,
            TOPIC_THIRD_POINTS => SEEN_THIRD,
            TOPIC_WORLD_POINTS => SEEN_WORLD,
            TOPIC_RGB => SEEN_RGB,
            _ => 0,
        };
        if cur.seen & flag != 0 {
            return Err(Problem::Format(format!(
                "tick {tick}: more than one {topic} message"
            )));
        }
        cur.seen |= flag;
        let f = &mut cur.frame;
        match topic {
            TOPIC_JOINT_STATES | TOPIC_ACTION => {
                let js = JointStates::decode(data).map_err(|e| bad("foxglove.JointStates", &e))?;
                let values = js
                    .joints
                    .iter()
                    // Foxglove's convention: NaN marks a missing value.
                    .map(|j| j.position.map_or(f32::NAN, |p| p as f32))
                    .collect();
                if topic == TOPIC_ACTION {
                    f.action = values;
                } else {
                    f.state = values;
                }
            }
            TOPIC_TF => {
                let tf = FrameTransforms::decode(data)
                    .map_err(|e| bad("foxglove.FrameTransforms", &e))?;
                f.poses = tf
                    .transforms
                    .into_iter()
                    .map(|t| {
                        // Absent sub-messages read as proto3 defaults (zeros).
                        let v = t.translation.unwrap_or_default();
                        let q = t.rotation.unwrap_or_default();
                        WorldPose {
                            name: t.child_frame_id,
                            parent: t.parent_frame_id,
                            translation: [v.x as f32, v.y as f32, v.z as f32],
                            rotation: [q.x as f32, q.y as f32, q.z as f32, q.w as f32],
                        }
                    })
                    .collect();
            }
            TOPIC_EGO_POINTS | TOPIC_THIRD_POINTS | TOPIC_WORLD_POINTS => {
                let pc = PointCloud::decode(data).map_err(|e| bad("foxglove.PointCloud", &e))?;
                let points = decode_points(&pc).map_err(|e| bad("point layout", &e))?;
                match topic {
                    TOPIC_EGO_POINTS => f.ego_cloud = points,
                    TOPIC_THIRD_POINTS => f.third_cloud = Some(points),
                    _ => f.world_cloud = Some(points),
                }
            }
            TOPIC_RGB => {
                let img = RawImage::decode(data).map_err(|e| bad("foxglove.RawImage", &e))?;
                f.rgb = Some(decode_image(&img).map_err(|e| bad("image layout", &e))?);
            }
            TOPIC_EVENTS => {
                let v: Value = serde_json::from_slice(data).map_err(|e| bad("JSON", &e))?;
                f.events.push(v);
            }
            _ => {}
        }
        Ok(())
    }

    fn tick(&mut self, data: &[u8]) -> Result<(), Problem> {
        self.close_frame()?;
        let msg: TickMessage = serde_json::from_slice(data)
            .map_err(|e| Problem::Corrupt(format!("undecodable {TOPIC_TICK} message: {e}")))?;
        let time = parse_bits(&msg.time_bits)
            .map_err(|e| Problem::Corrupt(format!("tick {}: time_bits: {e}", msg.tick)))?;
        self.current = Some(PendingFrame {
            sequence: sequence_of(msg.tick),
            frame: FrameRecord::empty(msg.tick, time),
            event_f64_bits: msg.event_f64_bits,
            seen: 0,
        });
        Ok(())
    }

    /// Completes the open frame: restores the exact floats of its events.
    fn close_frame(&mut self) -> Result<(), Problem> {
        let Some(mut cur) = self.current.take() else {
            return Ok(());
        };
        let tick = cur.frame.tick;
        if !cur.event_f64_bits.is_empty() {
            if cur.event_f64_bits.len() != cur.frame.events.len() {
                return Err(Problem::Corrupt(format!(
                    "tick {tick}: {} {TOPIC_EVENTS} messages but float bits for {}",
                    cur.frame.events.len(),
                    cur.event_f64_bits.len()
                )));
            }
            for (event, bits) in cur.frame.events.iter_mut().zip(&cur.event_f64_bits) {
                restore_f64(event, bits)
                    .map_err(|e| Problem::Corrupt(format!("tick {tick}: event floats: {e}")))?;
            }
        }
        self.frames.push(cur.frame);
        Ok(())
    }

    fn finish(mut self) -> Result<(EpisodeMeta, Vec<FrameRecord>), Problem> {
        self.close_frame()?;
        let Some(map) = self.meta.take() else {
            return Err(Problem::Format(format!(
                "no `{METADATA_NAME}` metadata record"
            )));
        };
        let meta = meta_from_map(&map).map_err(Problem::Format)?;
        Ok((meta, self.frames))
    }
}

/// Parses the 16-hex-digit bit pattern written by the writer.
fn parse_bits(s: &str) -> Result<f64, String> {
    if s.len() != 16 {
        return Err(format!("`{s}` is not 16 hex digits"));
    }
    u64::from_str_radix(s, 16)
        .map(f64::from_bits)
        .map_err(|e| format!("`{s}`: {e}"))
}

/// Replaces every float in `v` (in serialization order) with the exact value from `bits`.
/// Each replacement must be within a few ulps of what JSON parsing gave, which catches bits that
/// do not belong to this value.
fn restore_f64(v: &mut Value, bits: &[String]) -> Result<(), String> {
    let mut it = bits.iter();
    restore_walk(v, &mut it)?;
    if it.next().is_some() {
        return Err("more float bit patterns than floats".to_owned());
    }
    Ok(())
}

fn restore_walk(v: &mut Value, bits: &mut std::slice::Iter<'_, String>) -> Result<(), String> {
    match v {
        Value::Number(n) if n.is_f64() => {
            let parsed = n.as_f64().unwrap_or(f64::NAN);
            let Some(b) = bits.next() else {
                return Err("fewer float bit patterns than floats".to_owned());
            };
            let exact = parse_bits(b)?;
            let tolerance = 8.0 * f64::EPSILON * exact.abs() + f64::MIN_POSITIVE;
            if !((exact - parsed).abs() <= tolerance) {
                return Err(format!(
                    "bit pattern {b} ({exact:e}) does not match the JSON value {parsed:e}"
                ));
            }
            *n = serde_json::Number::from_f64(exact)
                .ok_or_else(|| format!("bit pattern {b} is not a finite number"))?;
        }
        Value::Array(items) => {
            for item in items {
                restore_walk(item, bits)?;
            }
        }
        Value::Object(map) => {
            for item in map.values_mut() {
                restore_walk(item, bits)?;
            }
        }
        _ => {}
    }
    Ok(())
}

fn meta_from_map(m: &BTreeMap<String, String>) -> Result<EpisodeMeta, String> {
    let get = |k: &str| {
        m.get(k)
            .map(String::as_str)
            .ok_or_else(|| format!("the `{METADATA_NAME}` metadata has no `{k}` key"))
    };
    let format = get("format")?;
    if format != FORMAT {
        return Err(format!("format `{format}` is not the supported `{FORMAT}`"));
    }
    let json_err = |k: &str, e: serde_json::Error| format!("metadata `{k}`: {e}");
    let mut config: Value =
        serde_json::from_str(get("config")?).map_err(|e| json_err("config", e))?;
    let config_bits: Vec<String> = serde_json::from_str(get("config_f64_bits")?)
        .map_err(|e| json_err("config_f64_bits", e))?;
    restore_f64(&mut config, &config_bits).map_err(|e| format!("metadata `config`: {e}"))?;
    Ok(EpisodeMeta {
        task: get("task")?.to_owned(),
        scene: get("scene")?.to_owned(),
        scene_file: get("scene_file")?.to_owned(),
        seed: get("seed")?
            .parse()
            .map_err(|e| format!("metadata `seed`: {e}"))?,
        view: get("view")?.to_owned(),
        control_period: get("control_period")?
            .parse()
            .map_err(|e| format!("metadata `control_period`: {e}"))?,
        config,
        crate_version: get("crate_version")?.to_owned(),
        state_names: serde_json::from_str(get("state_names")?)
            .map_err(|e| json_err("state_names", e))?,
        action_names: serde_json::from_str(get("action_names")?)
            .map_err(|e| json_err("action_names", e))?,
    })
}

/// Unpacks a point cloud into xyz + rgb points. Our files store xyz as FLOAT32 and the colours as
/// UINT8 (or FLOAT32 when a colour is not a whole number 0-255; files before 2026-12-18 always);
/// other numeric types are converted so that clouds from other tools load too. Missing colour
/// fields read 0.
fn decode_points(pc: &PointCloud) -> Result<Vec<Point>, String> {
    if pc.data.is_empty() {
        return Ok(Vec::new());
    }
    let stride = pc.point_stride as usize;
    if stride == 0 {
        return Err("point_stride is 0 but there is point data".to_owned());
    }
    if !pc.data.len().is_multiple_of(stride) {
        return Err(format!(
            "{} bytes of point data is not a multiple of the stride {stride}",
            pc.data.len()
        ));
    }
    let mut layout: [Option<(usize, NumericType)>; 6] = [None; 6];
    for (slot, name) in layout.iter_mut().zip(POINT_FIELDS) {
        if let Some(f) = pc.fields.iter().find(|f| f.name == name) {
            let size = foxglove::element_size(f.r#type());
            if size == 0 {
                return Err(format!("field `{name}` has an unknown numeric type"));
            }
            let offset = f.offset as usize;
            if offset + size > stride {
                return Err(format!(
                    "field `{name}` at offset {offset} does not fit in the stride {stride}"
                ));
            }
            *slot = Some((offset, f.r#type()));
        } else if matches!(name, "x" | "y" | "z") {
            return Err(format!("no `{name}` field"));
        }
    }
    let f32_at = |c: &[u8], o: usize| f32::from_le_bytes([c[o], c[o + 1], c[o + 2], c[o + 3]]);
    let is = |slot: Option<(usize, NumericType)>, offset: usize, ty: NumericType| {
        slot == Some((offset, ty))
    };
    let xyz_first = (0..3).all(|k| is(layout[k], 4 * k, NumericType::Float32));
    // Our two layouts without the per-field dispatch (a recording holds millions of points).
    if xyz_first && (3..6).all(|k| is(layout[k], 9 + k, NumericType::Uint8)) {
        return Ok(pc
            .data
            .chunks_exact(stride)
            .map(|c| {
                let (r, g, b) = (c[12], c[13], c[14]);
                [
                    f32_at(c, 0),
                    f32_at(c, 4),
                    f32_at(c, 8),
                    r.into(),
                    g.into(),
                    b.into(),
                ]
            })
            .collect());
    }
    if xyz_first && (3..6).all(|k| is(layout[k], 4 * k, NumericType::Float32)) {
        return Ok(pc
            .data
            .chunks_exact(stride)
            .map(|c| std::array::from_fn(|k| f32_at(c, 4 * k)))
            .collect());
    }
    Ok(pc
        .data
        .chunks_exact(stride)
        .map(|chunk| {
            let mut p = [0.0f32; 6];
            for (v, slot) in p.iter_mut().zip(&layout) {
                if let Some((offset, ty)) = *slot {
                    *v = read_element(&chunk[offset..], ty);
                }
            }
            p
        })
        .collect())
}

/// One little-endian element; `bytes` holds at least `element_size(ty)` bytes (checked by the
/// caller).
fn read_element(bytes: &[u8], ty: NumericType) -> f32 {
    let mut b = [0u8; 8];
    let n = foxglove::element_size(ty).min(bytes.len());
    b[..n].copy_from_slice(&bytes[..n]);
    match ty {
        NumericType::Unknown => 0.0,
        NumericType::Uint8 => f32::from(b[0]),
        NumericType::Int8 => f32::from(b[0] as i8),
        NumericType::Uint16 => f32::from(u16::from_le_bytes([b[0], b[1]])),
        NumericType::Int16 => f32::from(i16::from_le_bytes([b[0], b[1]])),
        NumericType::Uint32 => u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f32,
        NumericType::Int32 => i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f32,
        NumericType::Float32 => f32::from_le_bytes([b[0], b[1], b[2], b[3]]),
        NumericType::Float64 => f64::from_le_bytes(b) as f32,
    }
}

fn decode_image(img: &RawImage) -> Result<RgbImage, String> {
    if img.encoding != "rgb8" {
        return Err(format!("encoding `{}`, expected `rgb8`", img.encoding));
    }
    let (w, h, step) = (img.width as usize, img.height as usize, img.step as usize);
    let row = w
        .checked_mul(3)
        .ok_or_else(|| format!("width {w} is too large"))?;
    if step < row {
        return Err(format!("step {step} is less than 3 x width {w}"));
    }
    let needed = match h {
        0 => 0,
        _ => step
            .checked_mul(h - 1)
            .and_then(|v| v.checked_add(row))
            .ok_or_else(|| format!("{w}x{h} image with step {step} is too large"))?,
    };
    if img.data.len() < needed {
        return Err(format!(
            "{w}x{h} image with step {step} needs {needed} bytes, has {}",
            img.data.len()
        ));
    }
    let mut pixels = Vec::with_capacity(w * h);
    for y in 0..h {
        let start = y * step;
        for px in img.data[start..start + row].chunks_exact(3) {
            pixels.push([px[0], px[1], px[2]]);
        }
    }
    Ok(RgbImage {
        width: img.width,
        height: img.height,
        pixels,
    })
}

/// A directory of episodes, loaded into memory, with random access by episode or by global
/// frame index (the order a training sampler needs).
#[derive(Clone, Debug)]
pub struct Dataset {
    dir: PathBuf,
    episodes: Vec<Episode>,
    /// Cumulative frame counts: episode `i` holds global frames `ends[i-1]..ends[i]`.
    ends: Vec<usize>,
}

impl Dataset {
    /// Loads every `*.mcap` file in `dir` (not recursively), sorted by file name so that episode
    /// indices are stable across machines. `*.mcap.partial` files of episodes still being
    /// written (or abandoned) are ignored. A directory with no recordings is an error, since a
    /// training run on nothing is always a mistake (usually a wrong path).
    pub fn load(dir: &Path) -> Result<Dataset, RecordError> {
        let paths = episode_paths(dir)?;
        // Decode in parallel, but report the first failure in file-name order.
        let loaded: Vec<Result<Episode, RecordError>> = paths
            .par_iter()
            .map(|p| {
                read_episode(p).map(|(meta, frames)| Episode {
                    path: p.clone(),
                    meta,
                    frames,
                })
            })
            .collect();
        let episodes = loaded.into_iter().collect::<Result<Vec<_>, _>>()?;
        Ok(Self::from_episodes(dir.to_path_buf(), episodes))
    }

    /// A dataset from episodes already in memory (`dir` is informational).
    pub fn from_episodes(dir: PathBuf, episodes: Vec<Episode>) -> Dataset {
        let ends = episodes
            .iter()
            .scan(0usize, |total, e| {
                *total += e.frames.len();
                Some(*total)
            })
            .collect();
        Dataset {
            dir,
            episodes,
            ends,
        }
    }

    /// The directory the dataset was loaded from.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    pub fn num_episodes(&self) -> usize {
        self.episodes.len()
    }

    /// Total number of frames over all episodes.
    pub fn num_frames(&self) -> usize {
        self.ends.last().copied().unwrap_or(0)
    }

    pub fn episodes(&self) -> &[Episode] {
        &self.episodes
    }

    /// Episode `i`, or `None` past the end.
    pub fn episode(&self, i: usize) -> Option<&Episode> {
        self.episodes.get(i)
    }

    /// Frame `index` of episode `episode`, or `None` when either is out of range.
    pub fn frame(&self, episode: usize, index: usize) -> Option<&FrameRecord> {
        self.episodes.get(episode)?.frames.get(index)
    }

    /// The `(episode, index within the episode)` of global frame `i`.
    pub fn locate(&self, i: usize) -> Option<(usize, usize)> {
        let episode = self.ends.partition_point(|&end| end <= i);
        if episode >= self.ends.len() {
            return None;
        }
        let start = if episode == 0 {
            0
        } else {
            self.ends[episode - 1]
        };
        Some((episode, i - start))
    }

    /// Global frame `i` (episodes concatenated in order), or `None` past the end.
    pub fn frame_global(&self, i: usize) -> Option<&FrameRecord> {
        let (e, k) = self.locate(i)?;
        self.frame(e, k)
    }

    /// Cumulative, exclusive frame counts per episode (the zarr `episode_ends` convention of
    /// DP3): episode `i` spans global frames `ends[i-1]..ends[i]`.
    pub fn episode_ends(&self) -> Vec<usize> {
        self.ends.clone()
    }
}
