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
        let file = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|e| SensorError::Io {
            file: file.clone(),
            message: e.to_string(),
        })?;
        let i: Intrinsics = toml::from_str(&text).map_err(|e| SensorError::Config {
            file: file.clone(),
            message: e.to_string().trim_end().to_string(),
        })?;
        i.validate()
            .map_err(|source| SensorError::Invalid { file, source })?;
        Ok(i)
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
