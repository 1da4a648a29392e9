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
use serde::Serialize;

use super::encode::{collect_f64_bits, sorted_keys, FrameEncoder, Topic};
use super::frame::{EpisodeMeta, FrameRecord};
use super::RecordError;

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

/// The `episode` metadata record: every [`EpisodeMeta`] field as a string, readable with
/// `mcap info`/Foxglove, and exact (floats in Rust's shortest round-trip form, config floats with
/// their bits). `meta.config` comes with its keys sorted ([`sorted_keys`]), as the file stores it.
fn meta_to_map(meta: &EpisodeMeta) -> Result<BTreeMap<String, String>, String> {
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
    channels: [Option<u16>; Topic::ALL.len()],
    encoder: FrameEncoder,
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
            channels: [None; Topic::ALL.len()],
            encoder: FrameEncoder::new(
                meta.state_names.clone(),
                meta.action_names.clone(),
                &meta.view,
            ),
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
        let meta = &EpisodeMeta {
            config: sorted_keys(&meta.config),
            ..meta.clone()
        };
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
        let (schema, encoding) = topic.schema().ok_or_else(|| {
            self.invalid(format!(
                "the Foxglove SDK ships no schema for {}",
                topic.name()
            ))
        })?;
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
        let messages = self
            .encoder
            .encode(f, |_| true)
            .map_err(|e| self.invalid(e))?;
        for m in &messages {
            self.message(m.topic, m.sequence, m.log_time, &m.data)?;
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
