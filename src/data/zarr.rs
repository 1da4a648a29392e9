//! A minimal Zarr v2 store: uncompressed, C-order, little-endian arrays in a directory tree, which
//! Python's `zarr` reads as is. The iDP3 training layout sits on top of it:
//!
//! | key | shape | dtype |
//! |---|---|---|
//! | `data/state` | (T, 32) | float32 |
//! | `data/action` | (T, 25) | float32 |
//! | `data/point_cloud` | (T, N, 6) xyz (m, camera frame) + rgb (0-255) | float32 |
//! | `meta/episode_ends` | (E,) cumulative exclusive ends | int64 |
//!
//! The reference compresses with Blosc; stores written here use no compressor, and reading a
//! compressed store fails with an error naming the array and its compressor.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::policy::train::EpisodeData;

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

/// Element types the store handles.
pub trait Element: Copy + Default {
    const DTYPE: &'static str;
    const SIZE: usize;
    fn write_le(self, out: &mut Vec<u8>);
    fn read_le(b: &[u8]) -> Self;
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
}

fn write_group(dir: &Path) -> Result<(), ZarrError> {
    std::fs::create_dir_all(dir).map_err(|e| io(dir, e))?;
    let p = dir.join(".zgroup");
    crate::util::write_atomic(&p, br#"{"zarr_format": 2}"#).map_err(|e| io(&p, e))
}

/// Writes a C-order array chunked along its first axis (`rows_per_chunk` rows per chunk).
pub fn write_array<T: Element>(
    root: &Path,
    key: &str,
    shape: &[usize],
    rows_per_chunk: usize,
    data: &[T],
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
        compressor: None,
        fill_value: serde_json::json!(0),
        order: "C".into(),
        filters: None,
        dimension_separator: Some(".".into()),
    };
    let row_len: usize = shape[1..].iter().product();
    let total_rows = shape.first().copied().unwrap_or(1);
    for (ci, start) in (0..total_rows.max(1)).step_by(rows).enumerate() {
        let mut bytes = Vec::with_capacity(rows * row_len * T::SIZE);
        for r in start..start + rows {
            for k in 0..row_len {
                // Edge chunks are padded to the full chunk shape, as zarr requires.
                let v = if r < total_rows {
                    data[r * row_len + k]
                } else {
                    T::default()
                };
                v.write_le(&mut bytes);
            }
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

/// Reads an array written by any Zarr v2 writer without compression; returns (shape, values).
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
    if let Some(c) = &meta.compressor {
        return Err(fmt(format!(
            "compressor {c} is not supported: rewrite the store without compression"
        )));
    }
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
    let sep = meta
        .dimension_separator
        .clone()
        .unwrap_or_else(|| ".".into());
    let (shape, chunks) = (meta.shape.clone(), meta.chunks.clone());
    let n: usize = shape.iter().product();
    let mut out = vec![T::default(); n];
    let rank = shape.len();
    let grid: Vec<usize> = shape
        .iter()
        .zip(&chunks)
        .map(|(s, c)| s.div_ceil(*c.max(&1)))
        .collect();
    let chunk_len: usize = chunks.iter().product();
    let mut idx = vec![0usize; rank];
    loop {
        let name: Vec<String> = idx.iter().map(|i| i.to_string()).collect();
        let p = dir.join(name.join(&sep));
        match std::fs::read(&p) {
            Ok(bytes) => {
                if bytes.len() != chunk_len * T::SIZE {
                    return Err(fmt(format!(
                        "chunk {} has {} bytes, {} expected (truncated?)",
                        p.display(),
                        bytes.len(),
                        chunk_len * T::SIZE
                    )));
                }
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
            // A missing chunk holds the fill value (zero here).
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
        if rank == 0 {
            return Ok((shape, out));
        }
    }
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
    Ok(EpisodeData {
        points,
        points_per_frame: n,
        state,
        action,
        episode_ends: ends.into_iter().map(|e| e as usize).collect(),
    })
}
