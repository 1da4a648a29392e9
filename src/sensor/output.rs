//! Files for people to look at: false-colour depth, RGB and point-cloud projection PNGs, and PLY clouds.

use std::io::Write;
use std::path::Path;

use super::pointcloud::Point;
use super::SensorError;

/// A failed write of `path`; encoder errors travel as the I/O error's source.
fn io_err(path: &Path, e: impl Into<Box<dyn std::error::Error + Send + Sync>>) -> SensorError {
    let boxed = e.into();
    SensorError::Io {
        file: path.to_path_buf(),
        source: match boxed.downcast::<std::io::Error>() {
            Ok(io) => *io,
            Err(other) => std::io::Error::other(other),
        },
    }
}

/// Writes an 8-bit RGB PNG atomically.
pub fn write_rgb_png(
    path: &Path,
    width: u32,
    height: u32,
    rgb: &[[u8; 3]],
) -> Result<(), SensorError> {
    let mut buf = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut buf, width, height);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut w = enc.write_header().map_err(|e| io_err(path, e))?;
        let flat: Vec<u8> = rgb.iter().flat_map(|c| c.iter().copied()).collect();
        w.write_image_data(&flat).map_err(|e| io_err(path, e))?;
    }
    crate::util::write_atomic(path, &buf).map_err(|e| io_err(path, e))
}

/// A perceptual rainbow-like colour map (polynomial fit of "turbo"), t in [0, 1].
pub fn turbo(t: f32) -> [u8; 3] {
    let t = t.clamp(0.0, 1.0);
    let r = 0.1357 + t * (4.5974 - t * (42.3277 - t * (130.5887 - t * (150.5666 - t * 58.1375))));
    let g = 0.0914 + t * (2.1856 + t * (4.8052 - t * (14.0195 - t * (4.2109 + t * 2.7747))));
    let b = 0.1067 + t * (12.5925 - t * (60.1097 - t * (109.0745 - t * (88.5066 - t * 26.8183))));
    let q = |x: f32| (x.clamp(0.0, 1.0) * 255.0) as u8;
    [q(r), q(g), q(b)]
}

/// Depth (m) as false colour between `near` and `far`; no return is black.
pub fn depth_to_false_color(depth: &[f32], near: f32, far: f32) -> Vec<[u8; 3]> {
    depth
        .iter()
        .map(|&z| {
            if z > 0.0 {
                turbo((z - near) / (far - near))
            } else {
                [0, 0, 0]
            }
        })
        .collect()
}

/// A cloud seen from its own camera (camera-frame points: x right, y down), coloured by the points'
/// colour, on a dark background. Zero-padding points are skipped.
pub fn project_cloud(points: &[Point], width: u32, height: u32, fx: f32, fy: f32) -> Vec<[u8; 3]> {
    let (w, h) = (width as usize, height as usize);
    let mut img = vec![[18u8, 18, 22]; w * h];
    let mut zbuf = vec![f32::INFINITY; w * h];
    for p in points {
        if p[2] <= 0.0 {
            continue;
        }
        let u = (fx * p[0] / p[2] + w as f32 / 2.0) as i64;
        let v = (fy * p[1] / p[2] + h as f32 / 2.0) as i64;
        for (du, dv) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
            let (x, y) = (u + du, v + dv);
            if x >= 0 && y >= 0 && (x as usize) < w && (y as usize) < h {
                let i = y as usize * w + x as usize;
                if p[2] < zbuf[i] {
                    zbuf[i] = p[2];
                    img[i] = [p[3] as u8, p[4] as u8, p[5] as u8];
                }
            }
        }
    }
    img
}

/// Writes an ASCII PLY with positions and colours atomically.
pub fn write_ply(path: &Path, points: &[Point]) -> Result<(), SensorError> {
    let mut s = Vec::new();
    writeln!(s, "ply\nformat ascii 1.0\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nend_header", points.len()).map_err(|e| io_err(path, e))?;
    for p in points {
        writeln!(
            s,
            "{} {} {} {} {} {}",
            p[0], p[1], p[2], p[3] as u8, p[4] as u8, p[5] as u8
        )
        .map_err(|e| io_err(path, e))?;
    }
    crate::util::write_atomic(path, &s).map_err(|e| io_err(path, e))
}
