//! Zarr v2 stores in iDP3's `ReplayBuffer` layout, read and written with the `zarrs` library
//! (its Blosc codec is c-blosc 1.x, the library numcodecs wraps, so chunks are byte-identical to
//! what Python's zarr writes):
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
//! half-written store. What this module adds to the library is that layout, the shape checks by
//! key, and the atomic replace. Readers take any store zarrs can decode: Zarr v2 or v3,
//! uncompressed or Blosc (any of its inner codecs and shuffles); another compressor is an error
//! naming the array and the codec.

use std::num::NonZeroU64;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use rayon::prelude::*;

use zarrs::array::{Array, ArrayMetadataOptions, ArrayMetadataV2, CodecOptions};
use zarrs::filesystem::FilesystemStore;
use zarrs::group::{Group, GroupMetadataOptions};
use zarrs::metadata::v2::{FillValueMetadataV2, GroupMetadataV2, MetadataV2};

use crate::data::EpisodeData;

#[derive(Debug, thiserror::Error)]
pub enum ZarrError {
    #[error("cannot read or write {file}: {message}")]
    Io { file: String, message: String },
    #[error("zarr array {array}: {message}")]
    Format { array: String, message: String },
    /// What the zarr library reported (a missing or malformed `.zarray`, a codec it does not
    /// have, a chunk that does not decode), with the array it happened in.
    #[error("zarr array {array}: {source}")]
    Store {
        array: String,
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
}

fn io(path: &Path, e: impl std::fmt::Display) -> ZarrError {
    ZarrError::Io {
        file: path.display().to_string(),
        message: e.to_string(),
    }
}

fn store_err(
    array: impl std::fmt::Display,
    e: impl std::error::Error + Send + Sync + 'static,
) -> ZarrError {
    ZarrError::Store {
        array: array.to_string(),
        source: Box::new(e),
    }
}

/// The shuffle filter Blosc applies inside a chunk before compressing it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Shuffle {
    /// Bytes as they are.
    None,
    /// Byte planes: all first bytes of the block's elements, then all second bytes, ... Floats
    /// whose exponents vary slowly compress far better this way (numcodecs' `SHUFFLE`).
    #[default]
    Byte,
    /// Bit planes (numcodecs' `BITSHUFFLE`).
    Bit,
}

impl Shuffle {
    /// The numcodecs / zarr `.zarray` code: 0 no shuffle, 1 byte shuffle, 2 bit shuffle.
    pub fn code(self) -> u8 {
        match self {
            Shuffle::None => 0,
            Shuffle::Byte => 1,
            Shuffle::Bit => 2,
        }
    }
}

/// Blosc settings, numcodecs' `Blosc(cname='zstd', clevel, shuffle, blocksize)`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct BloscOptions {
    /// 0 (plain copy) to 9; c-blosc maps it to a zstd level (clevel 3 is zstd level 5).
    pub clevel: u8,
    pub shuffle: Shuffle,
    /// Bytes per block; 0 lets c-blosc choose (128 KiB for zstd at clevel 3).
    pub blocksize: usize,
}

impl Default for BloscOptions {
    /// iDP3's setting: zstd, clevel 3, byte shuffle, automatic blocks.
    fn default() -> Self {
        BloscOptions {
            clevel: 3,
            shuffle: Shuffle::Byte,
            blocksize: 0,
        }
    }
}

/// Largest chunk c-blosc 1.x compresses (`INT_MAX - BLOSC_MAX_OVERHEAD`: sizes are stored as i32).
pub const BLOSC_MAX_BUFFER_SIZE: usize = i32::MAX as usize - 16;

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
    /// The `.zarray` `compressor` entry, in numcodecs' `get_config()` form (the library builds
    /// it only from JSON).
    fn to_metadata(self) -> Result<Option<MetadataV2>, serde_json::Error> {
        match self {
            Compression::None => Ok(None),
            Compression::Blosc(o) => serde_json::from_value(serde_json::json!({
                "id": "blosc",
                "cname": "zstd",
                "clevel": o.clevel,
                "shuffle": o.shuffle.code(),
                "blocksize": o.blocksize,
            }))
            .map(Some),
        }
    }
}

/// Element types the store handles, with their numpy spelling in `.zarray`.
pub trait Element:
    zarrs::array::Element + zarrs::array::ElementOwned + Copy + Default + Send + Sync + 'static
{
    const DTYPE: &'static str;
    /// The fill value in the `.zarray` (zero, which edge chunks are padded with).
    fn zero_fill() -> FillValueMetadataV2;
}

impl Element for f32 {
    const DTYPE: &'static str = "<f4";
    fn zero_fill() -> FillValueMetadataV2 {
        FillValueMetadataV2::from(0.0f32)
    }
}

impl Element for i64 {
    const DTYPE: &'static str = "<i8";
    fn zero_fill() -> FillValueMetadataV2 {
        FillValueMetadataV2::from(0i64)
    }
}

impl Element for u8 {
    // `|` : byte order does not apply to single bytes (numpy's spelling, which zarr keeps).
    const DTYPE: &'static str = "|u1";
    fn zero_fill() -> FillValueMetadataV2 {
        FillValueMetadataV2::from(0u8)
    }
}

/// The store rooted at `root` (created if missing) as the library addresses it.
fn open_store(root: &Path) -> Result<Arc<FilesystemStore>, ZarrError> {
    FilesystemStore::new(root)
        .map(Arc::new)
        .map_err(|e| io(root, e))
}

/// A key as a node path of the store (`data/state` -> `/data/state`).
fn node_path(key: &str) -> String {
    format!("/{}", key.trim_matches('/'))
}

/// Writes the groups of iDP3's layout (the root, `data`, `meta`) as Zarr v2 `.zgroup`s.
fn write_layout_groups(root: &Path) -> Result<(), ZarrError> {
    let store = open_store(root)?;
    for key in ["", "data", "meta"] {
        let named = || format!("group /{key} ({})", root.display());
        let group = Group::new_with_metadata(
            store.clone(),
            &node_path(key),
            GroupMetadataV2::new().into(),
        )
        .map_err(|e| store_err(named(), e))?;
        group
            .store_metadata_opt(&GroupMetadataOptions::default())
            .map_err(|e| store_err(named(), e))?;
    }
    Ok(())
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
/// Every chunk is written, all-zero ones included (the reference's stores have them all), and
/// edge chunks are padded with zeros to the full chunk shape, as Zarr v2 requires.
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
    let named = || format!("{key} ({})", root.display());
    let dims = |v: &[usize]| v.iter().map(|&d| d as u64).collect::<Vec<u64>>();
    let rows = rows_per_chunk.max(1);
    let mut chunks = shape.to_vec();
    if let Some(c) = chunks.first_mut() {
        *c = rows;
    }
    // Zarr has no zero-length chunk; an empty dimension keeps a chunk of one.
    let chunks: Vec<NonZeroU64> = chunks
        .iter()
        .map(|&c| NonZeroU64::new(c as u64).unwrap_or(NonZeroU64::MIN))
        .collect();
    let meta = ArrayMetadataV2::new(
        dims(shape),
        chunks,
        T::DTYPE.into(),
        T::zero_fill(),
        compression
            .to_metadata()
            .map_err(|e| store_err(named(), e))?,
        None,
    );
    let store = open_store(root)?;
    let array = Array::new_with_metadata(store, &node_path(key), meta.into())
        .map_err(|e| store_err(named(), e))?;
    array
        .store_metadata_opt(&ArrayMetadataOptions::default().with_include_zarrs_metadata(false))
        .map_err(|e| store_err(named(), e))?;
    // Whole chunks, each padded with zeros, written independently (in parallel): storing a
    // subset would read back any chunk file already there to merge into it, which fails on a
    // chunk an earlier array at this key wrote with another codec.
    let options = CodecOptions::default().with_store_empty_chunks(true);
    // Elements per chunk and the chunks along the first axis (a scalar array is one chunk).
    let (chunk_len, grid) = match shape.split_first() {
        Some((&total, rest)) => (rows * rest.iter().product::<usize>(), total.div_ceil(rows)),
        None => (1, 1),
    };
    (0..grid).into_par_iter().try_for_each(|ci| {
        let mut index = vec![0u64; shape.len()];
        if let Some(first) = index.first_mut() {
            *first = ci as u64;
        }
        let start = ci * chunk_len;
        let mut chunk = data[start..(start + chunk_len).min(data.len())].to_vec();
        chunk.resize(chunk_len, T::default());
        array
            .store_chunk_opt(&index, chunk.as_slice(), &options)
            .map_err(|e| store_err(format!("{} chunk {ci}", named()), e))
    })
}

/// Whether `key` holds an array (Zarr v2 `.zarray` or v3 `zarr.json`).
fn has_array(root: &Path, key: &str) -> bool {
    let dir = root.join(key);
    dir.join(".zarray").is_file() || dir.join("zarr.json").is_file()
}

/// The `compressor` id a Zarr v2 `.zarray` names, if it can be read.
fn compressor_id(root: &Path, key: &str) -> Option<String> {
    let text = std::fs::read(root.join(key).join(".zarray")).ok()?;
    let meta: serde_json::Value = serde_json::from_slice(&text).ok()?;
    meta.get("compressor")?
        .get("id")?
        .as_str()
        .map(str::to_owned)
}

/// Reads a Zarr array (v2 or v3; uncompressed, Blosc, any writer: this crate, zarr-python,
/// zarrs); returns (shape, values). Missing chunks read as the fill value.
pub fn read_array<T: Element>(root: &Path, key: &str) -> Result<(Vec<usize>, Vec<T>), ZarrError> {
    let named = || format!("{key} ({})", root.display());
    if !has_array(root, key) {
        return Err(io(
            &root.join(key).join(".zarray"),
            "no such file (not a zarr array)",
        ));
    }
    let store = open_store(root)?;
    let array =
        Array::open(store, &node_path(key)).map_err(|e| match compressor_id(root, key) {
            // The library's message does not always name the codec it could not build.
            Some(id) => store_err(format!("{} (compressor {id})", named()), e),
            None => store_err(named(), e),
        })?;
    if let zarrs::array::ArrayMetadata::V2(m) = array.metadata() {
        let dtype = m.dtype.to_string();
        if dtype != T::DTYPE {
            return Err(ZarrError::Format {
                array: named(),
                message: format!("dtype {dtype} where {} was expected", T::DTYPE),
            });
        }
    }
    let shape: Vec<usize> = array.shape().iter().map(|&d| d as usize).collect();
    let values: Vec<T> = array
        .retrieve_array_subset(&array.subset_all())
        .map_err(|e| store_err(named(), e))?;
    Ok((shape, values))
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
    REPLAY_CHUNK_FRAMES.min((BLOSC_MAX_BUFFER_SIZE / row_bytes.max(1)).max(1))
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
    write_layout_groups(dir)?;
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
    let img = if has_array(root, "data/img") {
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
    write_layout_groups(root)?;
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
    let (images, image_size) = if has_array(root, "data/img") {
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
