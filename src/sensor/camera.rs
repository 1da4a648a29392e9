//! Camera models: the L515 depth modes, pinhole intrinsics (from the field of view by default, or a
//! calibration file), and camera poses in the RealSense optical convention (x right, y down, z forward).

use crate::util::InvalidConfig;
use std::path::Path;

use rapier3d::math::{Pose, Rotation, Vector};
use serde::{Deserialize, Serialize};

use super::SensorError;

/// Pinhole intrinsics for integer pixel coordinates: x = (u - cx) z / fx, y = (v - cy) z / fy.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Intrinsics {
    pub width: u32,
    pub height: u32,
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
}

impl Intrinsics {
    /// From horizontal and vertical fields of view (degrees), centred principal point.
    pub fn from_fov(width: u32, height: u32, hfov_deg: f32, vfov_deg: f32) -> Self {
        let fx = width as f32 / 2.0 / (hfov_deg.to_radians() / 2.0).tan();
        let fy = height as f32 / 2.0 / (vfov_deg.to_radians() / 2.0).tan();
        Self {
            width,
            height,
            fx,
            fy,
            cx: width as f32 / 2.0,
            cy: height as f32 / 2.0,
        }
    }

    /// Reads a calibration file (TOML with `width height fx fy cx cy`, e.g. from `rs-enumerate-devices -c`).
    pub fn load(path: &Path) -> Result<Self, SensorError> {
        read_checked(
            path,
            |bytes| {
                let text = std::str::from_utf8(bytes).map_err(|e| e.to_string())?;
                toml::from_str(text).map_err(|e| e.to_string().trim_end().to_string())
            },
            Intrinsics::validate,
        )
    }

    pub fn validate(&self) -> Result<(), InvalidConfig> {
        for (n, v) in [("width", self.width), ("height", self.height)] {
            if v == 0 {
                return Err(InvalidConfig::new(n, v, "must be positive"));
            }
        }
        for (n, v) in [("fx", self.fx), ("fy", self.fy)] {
            if !(v > 0.0 && v.is_finite()) {
                return Err(InvalidConfig::new(n, v, "must be positive"));
            }
        }
        for (n, v) in [("cx", self.cx), ("cy", self.cy)] {
            if !v.is_finite() {
                return Err(InvalidConfig::new(n, v, "must be finite"));
            }
        }
        Ok(())
    }

    pub fn pixels(&self) -> usize {
        self.width as usize * self.height as usize
    }

    /// Camera-frame ray direction through pixel (u, v), scaled so its z component is 1: the ray
    /// parameter of a hit is then its z-depth.
    #[inline]
    pub fn ray_dir(&self, u: u32, v: u32) -> Vector {
        Vector::new(
            (u as f32 - self.cx) / self.fx,
            (v as f32 - self.cy) / self.fy,
            1.0,
        )
    }
}

/// Reads a camera file with `parse`, then `validate`s it; every error names the file.
fn read_checked<T>(
    path: &Path,
    parse: impl FnOnce(&[u8]) -> Result<T, String>,
    validate: impl FnOnce(&T) -> Result<(), InvalidConfig>,
) -> Result<T, SensorError> {
    let file = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|source| SensorError::Io {
        file: path.to_path_buf(),
        source,
    })?;
    let value = parse(&bytes).map_err(|message| SensorError::Config {
        file: file.clone(),
        message,
    })?;
    validate(&value).map_err(|source| SensorError::Invalid { file, source })?;
    Ok(value)
}

/// L515 depth modes (reference section 4.1): all at 30 Hz, 70 x 55 degree field of view.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum L515Mode {
    /// 1024 x 768 (XGA), the mode iDP3 used.
    Xga,
    /// 640 x 480 (VGA).
    Vga,
    /// 320 x 240 (QVGA).
    Qvga,
}

impl L515Mode {
    pub const HFOV_DEG: f32 = 70.0;
    pub const VFOV_DEG: f32 = 55.0;

    pub fn size(self) -> (u32, u32) {
        match self {
            L515Mode::Xga => (1024, 768),
            L515Mode::Vga => (640, 480),
            L515Mode::Qvga => (320, 240),
        }
    }

    /// Nominal intrinsics derived from the field of view (reference 4.3).
    pub fn intrinsics(self) -> Intrinsics {
        let (w, h) = self.size();
        Intrinsics::from_fov(w, h, Self::HFOV_DEG, Self::VFOV_DEG)
    }
}

/// A camera pose in the optical convention (x right, y down, z forward) looking from `eye` at `target`
/// in a z-up world.
pub fn look_at(eye: Vector, target: Vector) -> Pose {
    let z = (target - eye).normalize();
    let up = if z.cross(Vector::Z).length() < 1e-6 {
        Vector::X
    } else {
        Vector::Z
    };
    let x = z.cross(up).normalize();
    let y = z.cross(x);
    let rot = Rotation::from_mat3(&rapier3d::math::Matrix::from_cols(x, y, z));
    Pose::from_parts(eye, rot)
}

/// Which stream the L515's other stream is resampled to before the cloud is made.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Alignment {
    /// Colour resampled to the depth image (the simulator renders colour at depth resolution; the
    /// RealSense helper aligns colour to depth): the cloud is back-projected with the depth
    /// intrinsics at the depth resolution. iDP3's own deploy aligns depth to colour instead; that
    /// path is not implemented, so a checkpoint that names it is refused rather than guessed.
    ColorToDepth,
}

/// The camera a policy was trained through: what turns a depth frame into its observation. It is
/// stored with the policy (`checkpoint/camera.json`) so that evaluation and deployment can refuse
/// a camera that would show the policy a different cloud than its demonstrations did.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraSpec {
    /// The depth image the cloud is back-projected from.
    pub intrinsics: Intrinsics,
    pub alignment: Alignment,
    /// Depth clip (m): readings are clamped into this range.
    pub depth_clip: [f32; 2],
    /// Depth crop (m): points strictly inside it are kept.
    pub crop: [f32; 2],
    /// Voxel-grid cell (m).
    pub voxel: f32,
}

/// A camera that would show a policy another cloud than the one it was trained through.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("the policy was trained through a {trained} camera; {live} ({why})")]
pub struct CameraMismatch {
    pub trained: String,
    /// Where the run's camera comes from and what it is.
    pub live: String,
    pub why: String,
}

/// How far a live camera's intrinsics may lie from the trained ones and still count as the same
/// camera: 3 % in focal length (a calibrated L515 against its nominal field of view), 3 % of the
/// image size in principal point. The resolution must match exactly.
pub const INTRINSICS_TOLERANCE: f32 = 0.03;

impl CameraSpec {
    /// The simulated L515 in `mode`, with this build's cloud pipeline.
    pub fn simulated(mode: L515Mode) -> Self {
        Self::with_intrinsics(mode.intrinsics())
    }

    /// A camera of `intrinsics` (colour aligned to depth) with this build's cloud pipeline.
    pub fn with_intrinsics(intrinsics: Intrinsics) -> Self {
        use super::pointcloud::{CLIP_MAX, CLIP_MIN, CROP_FAR, CROP_NEAR, VOXEL};
        Self {
            intrinsics,
            alignment: Alignment::ColorToDepth,
            depth_clip: [CLIP_MIN, CLIP_MAX],
            crop: [CROP_NEAR, CROP_FAR],
            voxel: VOXEL,
        }
    }

    /// Why `live` would not show the policy the cloud this camera did (`None` when it would):
    /// the resolution, alignment and cloud pipeline must be equal, the intrinsics within
    /// `tolerance` (a fraction; 0 for an exact match).
    pub fn mismatch(&self, live: &CameraSpec, tolerance: f32) -> Option<String> {
        let (a, b) = (&self.intrinsics, &live.intrinsics);
        let mut why = Vec::new();
        if (a.width, a.height) != (b.width, b.height) {
            why.push(format!(
                "resolution {}x{} against {}x{}",
                a.width, a.height, b.width, b.height
            ));
        } else {
            let off = |x: f32, y: f32, scale: f32| (x - y).abs() > tolerance * scale + 1e-4;
            for (name, x, y, scale) in [
                ("fx", a.fx, b.fx, a.fx),
                ("fy", a.fy, b.fy, a.fy),
                ("cx", a.cx, b.cx, a.width as f32),
                ("cy", a.cy, b.cy, a.height as f32),
            ] {
                if off(x, y, scale) {
                    why.push(format!("{name} {x:.1} against {y:.1}"));
                }
            }
        }
        if self.alignment != live.alignment {
            why.push(format!(
                "alignment {:?} against {:?}",
                self.alignment, live.alignment
            ));
        }
        if (self.depth_clip, self.crop, self.voxel) != (live.depth_clip, live.crop, live.voxel) {
            why.push(format!(
                "cloud pipeline (clip {:?} m, crop {:?} m, voxel {} m) against (clip {:?}, crop {:?}, voxel {})",
                self.depth_clip, self.crop, self.voxel, live.depth_clip, live.crop, live.voxel
            ));
        }
        (!why.is_empty()).then(|| why.join("; "))
    }

    /// The one check evaluation and deployment make: `live` (from `source`, named in the error)
    /// must be `trained`'s camera within `tolerance`; a policy that records no camera passes
    /// (deployment refuses those before it gets here).
    pub fn check(
        trained: Option<&Self>,
        live: &Self,
        source: &str,
        tolerance: f32,
    ) -> Result<(), CameraMismatch> {
        let Some(trained) = trained else {
            return Ok(());
        };
        match trained.mismatch(live, tolerance) {
            Some(why) => Err(CameraMismatch {
                trained: trained.to_string(),
                live: format!("{source} gives {live}"),
                why,
            }),
            None => Ok(()),
        }
    }

    /// Reads `camera.json` from a checkpoint directory; `None` when the checkpoint has none (one
    /// trained from a zarr store, or before cameras were stored).
    pub fn load(path: &Path) -> Result<Option<Self>, SensorError> {
        if !path.exists() {
            return Ok(None);
        }
        read_checked(
            path,
            |bytes| serde_json::from_slice(bytes).map_err(|e| e.to_string()),
            |spec: &CameraSpec| spec.intrinsics.validate(),
        )
        .map(Some)
    }

    /// Writes `camera.json` atomically.
    pub fn save(&self, path: &Path) -> Result<(), SensorError> {
        let io = |source| SensorError::Io {
            file: path.to_path_buf(),
            source,
        };
        let bytes = serde_json::to_vec_pretty(self).map_err(|e| io(std::io::Error::other(e)))?;
        crate::util::write_atomic(path, &bytes).map_err(io)
    }
}

impl std::fmt::Display for CameraSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let i = &self.intrinsics;
        write!(
            f,
            "{}x{} depth (fx {:.1}, fy {:.1}, cx {:.1}, cy {:.1})",
            i.width, i.height, i.fx, i.fy, i.cx, i.cy
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The depth intrinsics a calibrated L515 reports at 640 x 480 (its optics differ from the
    /// nominal 70 x 55 degree field of view by about a percent).
    fn calibrated_vga() -> Intrinsics {
        Intrinsics {
            width: 640,
            height: 480,
            fx: 460.2,
            fy: 460.4,
            cx: 322.6,
            cy: 244.9,
        }
    }

    #[test]
    fn a_calibrated_camera_of_the_trained_mode_matches_and_another_mode_does_not() {
        let trained = CameraSpec::simulated(L515Mode::Vga);
        let live = CameraSpec::with_intrinsics(calibrated_vga());
        assert_eq!(trained.mismatch(&live, INTRINSICS_TOLERANCE), None);
        // Exactly only when asked for exactness.
        assert!(trained.mismatch(&live, 0.0).is_some());
        assert_eq!(
            trained.mismatch(&CameraSpec::simulated(L515Mode::Vga), 0.0),
            None
        );
        let qvga = CameraSpec::simulated(L515Mode::Qvga);
        let why = trained.mismatch(&qvga, INTRINSICS_TOLERANCE).unwrap();
        assert!(why.contains("640x480 against 320x240"), "{why}");
    }

    #[test]
    fn a_lens_or_pipeline_change_is_named() {
        let trained = CameraSpec::simulated(L515Mode::Vga);
        // A wider lens at the same resolution: 10 % shorter focal length.
        let mut wide = calibrated_vga();
        wide.fx *= 0.9;
        let why = trained
            .mismatch(&CameraSpec::with_intrinsics(wide), INTRINSICS_TOLERANCE)
            .unwrap();
        assert!(why.starts_with("fx "), "{why}");
        // A principal point 10 % of the width off centre.
        let mut shifted = calibrated_vga();
        shifted.cx += 64.0;
        let why = trained
            .mismatch(&CameraSpec::with_intrinsics(shifted), INTRINSICS_TOLERANCE)
            .unwrap();
        assert!(why.starts_with("cx "), "{why}");
        let mut cropped = CameraSpec::simulated(L515Mode::Vga);
        cropped.crop = [0.1, 1.5];
        let why = trained.mismatch(&cropped, INTRINSICS_TOLERANCE).unwrap();
        assert!(why.contains("cloud pipeline"), "{why}");
    }

    #[test]
    fn the_spec_round_trips_through_its_file_and_a_bad_file_is_named() {
        let dir = std::env::temp_dir().join(format!("idp3-camera-spec-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("camera.json");
        assert_eq!(CameraSpec::load(&path).unwrap(), None);
        let spec = CameraSpec::simulated(L515Mode::Xga);
        spec.save(&path).unwrap();
        assert_eq!(CameraSpec::load(&path).unwrap(), Some(spec));
        std::fs::write(&path, br#"{"intrinsics": 3}"#).unwrap();
        let err = CameraSpec::load(&path).unwrap_err().to_string();
        assert!(err.contains("camera.json"), "{err}");
        std::fs::remove_dir_all(&dir).ok();
    }
}
