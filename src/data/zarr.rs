//! A minimal Zarr v2 store: C-order, little-endian arrays in a directory tree, uncompressed or
//! Blosc-compressed ([`super::blosc`]: zstd, byte shuffle), which Python's `zarr` reads as is. The
//! iDP3 training layout sits on top of it:
//!
//! | key | shape | dtype |
//! |---|---|---|
//! | `data/state` | (T, 32) | float32 |
//! | `data/action` | (T, 25) | float32 |
//! | `data/point_cloud` | (T, N, 6) xyz (m, camera frame) + rgb (0-255) | float32 |
//! | `data/img` (optional) | (T, H, W, 3) | uint8 |
//! | `meta/episode_ends` | (E,) cumulative exclusive ends | int64 |
//!
//! Two writers: [`write_episodes`] (the training path; uncompressed, so a store stays readable by
//! anything) and [`write_replay_store`], the export in the reference's exact form: chunks of 500
//! frames and `Blosc(cname='zstd', clevel=3, shuffle=1)`, as iDP3's `convert_demos.py` writes,
//! built in a temporary sibling directory and renamed into place so a crash never leaves a
//! half-written store. Readers take uncompressed and Blosc/zstd chunks; any other compressor is an
//! error naming the array and the compressor.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use serde::{Deserialize, Serialize};

use super::blosc::{self, BloscOptions};
use crate::data::EpisodeData;

#[derive(Debug, thiserror::Error)]
pub enum ZarrError {
    #[error("cannot read or write {file}: {message}")]
    Io { file: String, message: String },
    #[error("zarr array {array}: {message}")]
    Format { array: String, message: String },
}

fn io(path: &Path, e: impl std::fmt::Display) -> ZarrError {
    ZarrError::Io {
        file: path.display().to_string(),
        message: e.to_string(),
    }
}

#[derive(Clone, Debug, Serialize, Deserialize)]
struct ArrayMeta {
    zarr_format: u32,
    shape: Vec<usize>,
    chunks: Vec<usize>,
    dtype: String,
    compressor: Option<serde_json::Value>,
    fill_value: serde_json::Value,
    order: String,
    filters: Option<serde_json::Value>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    dimension_separator: Option<String>,
}

/// How chunks are stored on disk.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Compression {
    /// Raw little-endian bytes (`"compressor": null`): readable by any Zarr v2 reader, large.
    None,
    /// Blosc with zstd inside (`{"id": "blosc", "cname": "zstd", ...}`), what iDP3 writes.
    Blosc(BloscOptions),
}

impl Default for Compression {
    /// The reference's `zarr.Blosc(cname='zstd', clevel=3, shuffle=1)`.
    fn default() -> Self {
        Compression::Blosc(BloscOptions::default())
    }
}

impl Compression {
    /// The `.zarray` `compressor` entry, in numcodecs' `get_config()` form.
    fn to_json(self) -> Option<serde_json::Value> {
        match self {
            Compression::None => None,
            Compression::Blosc(o) => Some(serde_json::json!({
                "id": "blosc",
                "cname": "zstd",
                "clevel": o.clevel,
                "shuffle": o.shuffle.code(),
                "blocksize": o.blocksize,
            })),
        }
    }
}

/// Element types the store handles.
pub trait Element: Copy + Default + Send + Sync {
    const DTYPE: &'static str;
    const SIZE: usize;
    fn write_le(self, out: &mut Vec<u8>);
    fn read_le(b: &[u8]) -> Self;
    /// The value of a JSON `fill_value` number (cast as numpy would for in-range values).
    fn from_f64(v: f64) -> Self;
}

impl Element for f32 {
    const DTYPE: &'static str = "<f4";
    const SIZE: usize = 4;
    fn write_le(self, out: &mut Vec<u8>) {
        out.extend_from_slice(&self.to_le_bytes());
    }
    fn read_le(b: &[u8]) -> Self {
        f32::from_le_bytes([b[0], b[1], b[2], b[3]])
    }
    fn from_f64(v: f64) -> Self {
        v as f32
    }
}

impl Element for i64 {
    const DTYPE: &'static str = "<i8";
    const SIZE: usize = 8;
    fn write_le(self, out: &mut Vec<u8>) {
        out.extend_from_slice(&self.to_le_bytes());
    }
    fn read_le(b: &[u8]) -> Self {
        i64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]])
    }
    fn from_f64(v: f64) -> Self {
        v as i64
    }
}

impl Element for u8 {
    // `|` : byte order does not apply to single bytes (numpy's spelling, which zarr keeps).
    const DTYPE: &'static str = "|u1";
    const SIZE: usize = 1;
    fn write_le(self, out: &mut Vec<u8>) {
        out.push(self);
    }
    fn read_le(b: &[u8]) -> Self {
        b[0]
    }
    fn from_f64(v: f64) -> Self {
        v as u8
    }
}

/// The value a missing chunk holds: zarr omits chunks equal to the fill value (zarr-python 3
/// does so by default), so it must be honoured rather than assumed zero.
fn fill_value<T: Element>(v: &serde_json::Value) -> Option<T> {
    match v {
        serde_json::Value::Null => Some(T::default()),
        serde_json::Value::Number(n) => n.as_f64().map(T::from_f64),
        serde_json::Value::String(s) => match s.as_str() {
            "NaN" => Some(T::from_f64(f64::NAN)),
            "Infinity" => Some(T::from_f64(f64::INFINITY)),
            "-Infinity" => Some(T::from_f64(f64::NEG_INFINITY)),
            _ => None,
        },
        _ => None,
    }
}

fn write_group(dir: &Path) -> Result<(), ZarrError> {
    std::fs::create_dir_all(dir).map_err(|e| io(dir, e))?;
    let p = dir.join(".zgroup");
    crate::util::write_atomic(&p, br#"{"zarr_format": 2}"#).map_err(|e| io(&p, e))
}

/// Writes an uncompressed C-order array chunked along its first axis (`rows_per_chunk` rows per
/// chunk); see [`write_array_with`] for compressed chunks.
pub fn write_array<T: Element>(
    root: &Path,
    key: &str,
    shape: &[usize],
    rows_per_chunk: usize,
    data: &[T],
) -> Result<(), ZarrError> {
    write_array_with(root, key, shape, rows_per_chunk, data, Compression::None)
}

/// Writes a C-order array chunked along its first axis, each chunk stored as `compression` says.
pub fn write_array_with<T: Element>(
    root: &Path,
    key: &str,
    shape: &[usize],
    rows_per_chunk: usize,
    data: &[T],
    compression: Compression,
) -> Result<(), ZarrError> {
    let n: usize = shape.iter().product();
    if data.len() != n {
        return Err(ZarrError::Format {
            array: key.into(),
            message: format!("{} values for shape {shape:?}", data.len()),
        });
    }
    let dir = root.join(key);
    std::fs::create_dir_all(&dir).map_err(|e| io(&dir, e))?;
    let rows = rows_per_chunk.max(1);
    let mut chunks = shape.to_vec();
    if let Some(c) = chunks.first_mut() {
        *c = rows;
    }
    let meta = ArrayMeta {
        zarr_format: 2,
        shape: shape.to_vec(),
        chunks,
        dtype: T::DTYPE.into(),
        compressor: compression.to_json(),
        fill_value: serde_json::json!(0),
        order: "C".into(),
        filters: None,
        dimension_separator: Some(".".into()),
    };
    let row_len: usize = shape.get(1..).unwrap_or(&[]).iter().product();
    let total_rows = shape.first().copied().unwrap_or(1);
    for (ci, start) in (0..total_rows.max(1)).step_by(rows).enumerate() {
        let mut bytes = Vec::with_capacity(rows * row_len * T::SIZE);
        let end = (start + rows).min(total_rows);
        for v in data.get(start * row_len..end * row_len).unwrap_or(&[]) {
            v.write_le(&mut bytes);
        }
        // Edge chunks are padded to the full chunk shape, as zarr requires.
        bytes.resize(rows * row_len * T::SIZE, 0);
        if let Compression::Blosc(opts) = compression {
            bytes = blosc::compress(&bytes, T::SIZE, &opts).map_err(|e| ZarrError::Format {
                array: key.into(),
                message: format!("chunk {ci}: {e}"),
            })?;
        }
        let name = std::iter::once(ci.to_string())
            .chain(std::iter::repeat_n(
                "0".to_string(),
                shape.len().saturating_sub(1),
            ))
            .collect::<Vec<_>>()
            .join(".");
        let p = dir.join(name);
        crate::util::write_atomic(&p, &bytes).map_err(|e| io(&p, e))?;
    }
    let p = dir.join(".zarray");
    let json = serde_json::to_vec_pretty(&meta).map_err(|e| io(&p, e))?;
    crate::util::write_atomic(&p, &json).map_err(|e| io(&p, e))
}

/// Reads a Zarr v2 array stored uncompressed or with Blosc/zstd (any writer: this crate,
/// zarr-python, zarrs); returns (shape, values).
pub fn read_array<T: Element>(root: &Path, key: &str) -> Result<(Vec<usize>, Vec<T>), ZarrError> {
    let dir = root.join(key);
    let mp = dir.join(".zarray");
    let fmt = |message: String| ZarrError::Format {
        array: format!("{} ({})", key, root.display()),
        message,
    };
    let meta: ArrayMeta = serde_json::from_slice(&std::fs::read(&mp).map_err(|e| io(&mp, e))?)
        .map_err(|e| fmt(format!(".zarray is malformed: {e}")))?;
    if meta.zarr_format != 2 {
        return Err(fmt(format!(
            "zarr_format {} is not supported (2 is)",
            meta.zarr_format
        )));
    }
    let blosc = match &meta.compressor {
        None => false,
        Some(c) if c.get("id").and_then(|v| v.as_str()) == Some("blosc") => true,
        Some(c) => {
            return Err(fmt(format!(
                "compressor {c} is not supported (blosc and none are): rewrite the store with one of those"
            )))
        }
    };
    if meta.dtype != T::DTYPE {
        return Err(fmt(format!(
            "dtype {} where {} was expected",
            meta.dtype,
            T::DTYPE
        )));
    }
    if meta.order != "C" || meta.filters.is_some() || meta.chunks.len() != meta.shape.len() {
        return Err(fmt(
            "only C order, no filters, and chunks matching the shape's rank are supported".into(),
        ));
    }
    if meta.chunks.contains(&0) {
        return Err(fmt(format!("chunks {:?} contain a zero", meta.chunks)));
    }
    let fill: T = fill_value(&meta.fill_value)
        .ok_or_else(|| fmt(format!("fill_value {} is not a number", meta.fill_value)))?;
    let sep = meta
        .dimension_separator
        .clone()
        .unwrap_or_else(|| ".".into());
    let (shape, chunks) = (meta.shape.clone(), meta.chunks.clone());
    let n = shape
        .iter()
        .try_fold(1usize, |a, &d| a.checked_mul(d))
        .ok_or_else(|| fmt(format!("shape {shape:?} overflows")))?;
    let chunk_len = chunks
        .iter()
        .try_fold(1usize, |a, &d| a.checked_mul(d))
        .and_then(|c| c.checked_mul(T::SIZE).map(|_| c))
        .ok_or_else(|| fmt(format!("chunks {chunks:?} overflow")))?;
    let mut out = vec![fill; n];
    let rank = shape.len();
    let grid: Vec<usize> = shape
        .iter()
        .zip(&chunks)
        .map(|(s, c)| s.div_ceil(*c))
        .collect();
    // Chunked along the first axis only (every writer of this layout): a chunk is a run of whole
    // rows, copied straight across instead of index by index.
    let rows_only = rank >= 1 && chunks[1..] == shape[1..];
    let row_len: usize = shape.get(1..).unwrap_or(&[]).iter().product();
    if grid.contains(&0) {
        return Ok((shape, out));
    }
    let mut idx = vec![0usize; rank];
    loop {
        let name: Vec<String> = idx.iter().map(|i| i.to_string()).collect();
        let p = dir.join(if rank == 0 {
            "0".to_string()
        } else {
            name.join(&sep)
        });
        match std::fs::read(&p) {
            Ok(stored) => {
                let bytes = if blosc {
                    blosc::decompress_expecting(&stored, chunk_len * T::SIZE)
                        .map_err(|e| fmt(format!("blosc chunk {}: {e}", p.display())))?
                } else {
                    stored
                };
                if bytes.len() != chunk_len * T::SIZE {
                    return Err(fmt(format!(
                        "chunk {} has {} bytes, {} expected (truncated?)",
                        p.display(),
                        bytes.len(),
                        chunk_len * T::SIZE
                    )));
                }
                if rows_only {
                    let start = idx[0] * chunks[0] * row_len;
                    let end = ((idx[0] + 1) * chunks[0]).min(shape[0]) * row_len;
                    for (o, b) in out[start..end].iter_mut().zip(bytes.chunks_exact(T::SIZE)) {
                        *o = T::read_le(b);
                    }
                } else {
                    // Scatter the chunk into the array.
                    let mut local = vec![0usize; rank];
                    for k in 0..chunk_len {
                        let mut rem = k;
                        for d in (0..rank).rev() {
                            local[d] = rem % chunks[d];
                            rem /= chunks[d];
                        }
                        let mut flat = 0usize;
                        let mut inside = true;
                        for d in 0..rank {
                            let g = idx[d] * chunks[d] + local[d];
                            if g >= shape[d] {
                                inside = false;
                                break;
                            }
                            flat = flat * shape[d] + g;
                        }
                        if inside {
                            out[flat] = T::read_le(&bytes[k * T::SIZE..(k + 1) * T::SIZE]);
                        }
                    }
                }
            }
            // A missing chunk holds the fill value.
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => return Err(io(&p, e)),
        }
        // Next chunk index.
        let mut d = rank;
        loop {
            if d == 0 {
                return Ok((shape, out));
            }
            d -= 1;
            idx[d] += 1;
            if idx[d] < grid[d] {
                break;
            }
            idx[d] = 0;
        }
    }
}

/// Width of `data/state` in iDP3's GR1 layout (`convert_demos.py`).
pub const STATE_DIM: usize = 32;
/// Width of `data/action` in iDP3's GR1 layout.
pub const ACTION_DIM: usize = 25;
/// Channels per point in `data/point_cloud`: xyz (m, camera frame) then rgb (0-255).
pub const POINT_CHANNELS: usize = 6;
/// Frames per chunk along time, as iDP3's converter writes (DP3's generators use 100).
pub const REPLAY_CHUNK_FRAMES: usize = 500;

/// Camera images stored with a replay store (`data/img`).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ReplayImages {
    pub height: usize,
    pub width: usize,
    /// (T, H, W, 3) RGB bytes, C order.
    pub rgb: Vec<u8>,
}

/// A diffusion_policy / iDP3 `ReplayBuffer` in memory: all episodes concatenated along time.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ReplayStore {
    /// (T, 32) robot state.
    pub state: Vec<f32>,
    /// (T, 25) commanded action.
    pub action: Vec<f32>,
    /// (T, N, 6) xyz + rgb per point.
    pub point_cloud: Vec<f32>,
    /// N, the points in every frame's cloud.
    pub points_per_frame: usize,
    pub img: Option<ReplayImages>,
    /// Cumulative exclusive end frame of each episode; the last one is T.
    pub episode_ends: Vec<usize>,
}

impl ReplayStore {
    /// T, the frame count the episode ends imply.
    pub fn frames(&self) -> usize {
        self.episode_ends.last().copied().unwrap_or(0)
    }

    /// Checks every array against T; an error names the key that does not fit.
    pub fn validate(&self) -> Result<usize, ZarrError> {
        let t = self.frames();
        let bad = |array: &str, message: String| ZarrError::Format {
            array: array.into(),
            message,
        };
        if self.episode_ends.first() == Some(&0)
            || self.episode_ends.windows(2).any(|w| w[1] <= w[0])
        {
            return Err(bad(
                "meta/episode_ends",
                format!(
                    "{:?} must be positive and strictly increasing",
                    self.episode_ends
                ),
            ));
        }
        let want = |array: &str, len: usize, dims: &[usize]| {
            let n: usize = dims.iter().product();
            if len == n {
                Ok(())
            } else {
                Err(bad(
                    array,
                    format!("{len} values where shape {dims:?} needs {n} (T = {t} from meta/episode_ends)"),
                ))
            }
        };
        want("data/state", self.state.len(), &[t, STATE_DIM])?;
        want("data/action", self.action.len(), &[t, ACTION_DIM])?;
        if self.points_per_frame == 0 {
            return Err(bad("data/point_cloud", "points_per_frame is 0".into()));
        }
        want(
            "data/point_cloud",
            self.point_cloud.len(),
            &[t, self.points_per_frame, POINT_CHANNELS],
        )?;
        if let Some(img) = &self.img {
            if img.height == 0 || img.width == 0 {
                return Err(bad(
                    "data/img",
                    format!("image size {}x{}", img.height, img.width),
                ));
            }
            want("data/img", img.rgb.len(), &[t, img.height, img.width, 3])?;
        }
        Ok(t)
    }
}

/// Rows per chunk: the reference's 500, fewer only where 500 rows would pass Blosc's 2 GiB
/// buffer limit (large images).
fn chunk_rows(row_bytes: usize) -> usize {
    REPLAY_CHUNK_FRAMES.min((blosc::MAX_BUFFER_SIZE / row_bytes.max(1)).max(1))
}

/// Writes `store` at `root` in iDP3's layout, compressed as the reference does (Blosc, zstd,
/// clevel 3, byte shuffle, 500-frame chunks). Shapes are checked before anything is written.
pub fn write_replay_store(root: &Path, store: &ReplayStore) -> Result<(), ZarrError> {
    write_replay_store_with(root, store, Compression::default())
}

static TEMP_SEQ: AtomicU64 = AtomicU64::new(0);

fn sibling(root: &Path, tag: &str) -> Result<PathBuf, ZarrError> {
    let name = root
        .file_name()
        .ok_or_else(|| io(root, "the store path has no final component"))?;
    let parent = root
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    Ok(parent.join(format!(
        ".{}.{tag}-{}-{}",
        name.to_string_lossy(),
        std::process::id(),
        TEMP_SEQ.fetch_add(1, Ordering::Relaxed)
    )))
}

/// [`write_replay_store`] with a chosen compression ([`Compression::None`] for raw chunks).
///
/// The store is built in a hidden sibling directory and renamed onto `root` only once complete,
/// so a failure (disk full, bad data, crash) leaves any earlier store at `root` intact. An existing
/// `root` is replaced only if it is a zarr group (has `.zgroup`) or an empty directory, so a
/// mistyped path cannot delete unrelated files.
pub fn write_replay_store_with(
    root: &Path,
    store: &ReplayStore,
    compression: Compression,
) -> Result<(), ZarrError> {
    let t = store.validate()?;
    let existing = match std::fs::symlink_metadata(root) {
        Ok(m) => {
            let empty = m.is_dir()
                && std::fs::read_dir(root)
                    .map_err(|e| io(root, e))?
                    .next()
                    .is_none();
            if !m.is_dir() || !(empty || root.join(".zgroup").is_file()) {
                return Err(io(root, "exists and is not a zarr store; not replacing it"));
            }
            true
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => false,
        Err(e) => return Err(io(root, e)),
    };
    let tmp = sibling(root, "partial")?;
    let built = write_replay_tree(&tmp, store, t, compression);
    if let Err(e) = built {
        let _ = std::fs::remove_dir_all(&tmp);
        return Err(e);
    }
    if existing {
        // Directories cannot be renamed over non-empty ones: move the old store aside first and
        // put it back if the new one cannot take its place.
        let old = sibling(root, "replaced")?;
        if let Err(e) = std::fs::rename(root, &old) {
            let _ = std::fs::remove_dir_all(&tmp);
            return Err(io(root, e));
        }
        if let Err(e) = std::fs::rename(&tmp, root) {
            let _ = std::fs::rename(&old, root);
            let _ = std::fs::remove_dir_all(&tmp);
            return Err(io(root, e));
        }
        // The new store is in place; a leftover hidden copy of the old one is only clutter.
        let _ = std::fs::remove_dir_all(&old);
    } else if let Err(e) = std::fs::rename(&tmp, root) {
        let _ = std::fs::remove_dir_all(&tmp);
        return Err(io(root, e));
    }
    if let Some(parent) = root.parent().filter(|p| !p.as_os_str().is_empty()) {
        // Make the rename durable where the platform allows syncing a directory.
        let _ = std::fs::File::open(parent).and_then(|f| f.sync_all());
    }
    Ok(())
}

fn write_replay_tree(
    dir: &Path,
    store: &ReplayStore,
    t: usize,
    c: Compression,
) -> Result<(), ZarrError> {
    write_group(dir)?;
    write_group(&dir.join("data"))?;
    write_group(&dir.join("meta"))?;
    let n = store.points_per_frame;
    write_array_with(
        dir,
        "data/state",
        &[t, STATE_DIM],
        chunk_rows(STATE_DIM * 4),
        &store.state,
        c,
    )?;
    write_array_with(
        dir,
        "data/action",
        &[t, ACTION_DIM],
        chunk_rows(ACTION_DIM * 4),
        &store.action,
        c,
    )?;
    write_array_with(
        dir,
        "data/point_cloud",
        &[t, n, POINT_CHANNELS],
        chunk_rows(n * POINT_CHANNELS * 4),
        &store.point_cloud,
        c,
    )?;
    if let Some(img) = &store.img {
        let (h, w) = (img.height, img.width);
        write_array_with(
            dir,
            "data/img",
            &[t, h, w, 3],
            chunk_rows(h * w * 3),
            &img.rgb,
            c,
        )?;
    }
    let ends: Vec<i64> = store.episode_ends.iter().map(|&e| e as i64).collect();
    write_array_with(
        dir,
        "meta/episode_ends",
        &[ends.len()],
        REPLAY_CHUNK_FRAMES,
        &ends,
        c,
    )
}

/// Reads a replay store in iDP3's layout (from [`write_replay_store`], iDP3's converter or any
/// zarr writer using Blosc/zstd or no compression), checking each array's shape by key.
pub fn read_replay_store(root: &Path) -> Result<ReplayStore, ZarrError> {
    let bad = |array: &str, message: String| ZarrError::Format {
        array: format!("{array} ({})", root.display()),
        message,
    };
    let (s_shape, state) = read_array::<f32>(root, "data/state")?;
    let (a_shape, action) = read_array::<f32>(root, "data/action")?;
    let (p_shape, point_cloud) = read_array::<f32>(root, "data/point_cloud")?;
    let (_, ends) = read_array::<i64>(root, "meta/episode_ends")?;
    let t = s_shape.first().copied().unwrap_or(0);
    let check = |key: &str, got: &[usize], want: &[Option<usize>]| {
        let fits =
            got.len() == want.len() && got.iter().zip(want).all(|(g, w)| w.is_none_or(|w| w == *g));
        if fits {
            Ok(())
        } else {
            let spelled: Vec<String> = want
                .iter()
                .map(|w| w.map_or("_".to_string(), |w| w.to_string()))
                .collect();
            Err(bad(
                key,
                format!("shape {got:?}, expected ({})", spelled.join(", ")),
            ))
        }
    };
    check("data/state", &s_shape, &[Some(t), Some(STATE_DIM)])?;
    check("data/action", &a_shape, &[Some(t), Some(ACTION_DIM)])?;
    check(
        "data/point_cloud",
        &p_shape,
        &[Some(t), None, Some(POINT_CHANNELS)],
    )?;
    let img = if root.join("data/img/.zarray").exists() {
        let (i_shape, rgb) = read_array::<u8>(root, "data/img")?;
        check("data/img", &i_shape, &[Some(t), None, None, Some(3)])?;
        Some(ReplayImages {
            height: i_shape[1],
            width: i_shape[2],
            rgb,
        })
    } else {
        None
    };
    let episode_ends = ends
        .iter()
        .map(|&e| usize::try_from(e))
        .collect::<Result<Vec<_>, _>>()
        .map_err(|_| bad("meta/episode_ends", format!("{ends:?} has a negative end")))?;
    let store = ReplayStore {
        state,
        action,
        point_cloud,
        points_per_frame: p_shape[1],
        img,
        episode_ends,
    };
    store.validate().map_err(|e| match e {
        ZarrError::Format { array, message } => bad(&array, message),
        other => other,
    })?;
    Ok(store)
}

/// Writes episodes in the iDP3 training layout (`point_cloud` carries xyz plus zero rgb when
/// `rgb` is not given).
pub fn write_episodes(
    root: &Path,
    data: &EpisodeData,
    state_dim: usize,
    action_dim: usize,
    rgb: Option<&[f32]>,
) -> Result<PathBuf, ZarrError> {
    let t = data.frames();
    write_group(root)?;
    write_group(&root.join("data"))?;
    write_group(&root.join("meta"))?;
    write_array(root, "data/state", &[t, state_dim], 500, &data.state)?;
    write_array(root, "data/action", &[t, action_dim], 500, &data.action)?;
    let n = data.points_per_frame;
    let mut pc = Vec::with_capacity(t * n * 6);
    for i in 0..t * n {
        pc.extend_from_slice(&data.points[i * 3..i * 3 + 3]);
        match rgb {
            Some(c) => pc.extend_from_slice(&c[i * 3..i * 3 + 3]),
            None => pc.extend_from_slice(&[0.0; 3]),
        }
    }
    write_array(root, "data/point_cloud", &[t, n, 6], 500, &pc)?;
    let ends: Vec<i64> = data.episode_ends.iter().map(|&e| e as i64).collect();
    write_array(root, "meta/episode_ends", &[ends.len()], 500, &ends)?;
    Ok(root.to_path_buf())
}

/// Reads a training store into memory (xyz of the clouds; colours are dropped, as the policy does).
pub fn read_episodes(root: &Path) -> Result<EpisodeData, ZarrError> {
    let (s_shape, state) = read_array::<f32>(root, "data/state")?;
    let (a_shape, action) = read_array::<f32>(root, "data/action")?;
    let (p_shape, pc) = read_array::<f32>(root, "data/point_cloud")?;
    let (_, ends) = read_array::<i64>(root, "meta/episode_ends")?;
    let fmt = |array: &str, message: String| ZarrError::Format {
        array: format!("{array} ({})", root.display()),
        message,
    };
    if s_shape.len() != 2 || a_shape.len() != 2 || p_shape.len() != 3 || p_shape[2] < 3 {
        return Err(fmt("data", format!("shapes state {s_shape:?}, action {a_shape:?}, point_cloud {p_shape:?}: expected (T, D), (T, D), (T, N, 6)")));
    }
    let t = s_shape[0];
    if a_shape[0] != t || p_shape[0] != t {
        return Err(fmt(
            "data",
            format!(
                "{} state frames, {} action frames, {} point-cloud frames",
                t, a_shape[0], p_shape[0]
            ),
        ));
    }
    if ends.last().copied().unwrap_or(0) as usize != t || ends.iter().any(|e| *e <= 0) {
        return Err(fmt(
            "meta/episode_ends",
            format!("{ends:?} must end at the frame count {t}"),
        ));
    }
    let (n, c) = (p_shape[1], p_shape[2]);
    let mut points = Vec::with_capacity(t * n * 3);
    for i in 0..t * n {
        points.extend_from_slice(&pc[i * c..i * c + 3]);
    }
    // Square images (`data/img`, written by `idp3 export-zarr` from the 224 x 224 rgb) feed the
    // image policy; other sizes are left out rather than guessed at.
    let (images, image_size) = if root.join("data/img").exists() {
        let (i_shape, img) = read_array::<u8>(root, "data/img")?;
        if i_shape.len() != 4 || i_shape[0] != t || i_shape[3] != 3 {
            return Err(fmt(
                "data/img",
                format!("shape {i_shape:?}: expected ({t}, H, W, 3)"),
            ));
        }
        if i_shape[1] == i_shape[2] {
            (Some(img), i_shape[1])
        } else {
            (None, 0)
        }
    } else {
        (None, 0)
    };
    Ok(EpisodeData {
        points,
        points_per_frame: n,
        state,
        action,
        episode_ends: ends.into_iter().map(|e| e as usize).collect(),
        images,
        image_size,
        // iDP3's layout has no camera; a policy trained on it records none.
        camera: None,
    })
}
