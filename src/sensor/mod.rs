//! The GPU-free synthetic L515: ray-cast depth with a per-pixel label, shaded RGB, the L515 noise
//! model, and the iDP3 / DP3 point-cloud pipelines.
//!
//! - [`camera`]: L515 modes, intrinsics (from the field of view or a calibration file), optical poses.
//! - [`geometry`]: the simulator's colliders as analytic primitives for one frame.
//! - [`render`]: the tiled CPU ray caster (depth, incidence, material label, colour).
//! - [`shade`]: its shading model, a tile's pixels at a time as vector lanes.
//! - [`noise`]: range noise, dropout, flying pixels, quantisation, range limits; seeded.
//! - [`pointcloud`]: the pipeline stages as plain functions.
//! - [`output`]: PNG and PLY files. [`image`]: the RGB image type every later stage reads.
//! - [`SimCamera`]: an egocentric (head link) or third-person camera on the simulator.

pub mod camera;
pub mod geometry;
pub mod image;
pub mod noise;
pub mod output;
pub mod pointcloud;
pub mod render;
pub mod shade;
pub mod snapshot;

use rapier3d::math::{Pose, Vector};
use serde::{Deserialize, Serialize};

pub use camera::{CameraSpec, Intrinsics, L515Mode};
pub use geometry::SceneGeometry;
pub use image::RgbImage;
pub use noise::NoiseConfig;
pub use render::{RenderOptions, RenderOutput};

use crate::robot::LinkId;
use crate::sim::Simulator;

#[derive(Debug, thiserror::Error)]
pub enum SensorError {
    #[error("cannot write or read {}: {source}", file.display())]
    Io {
        file: std::path::PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("invalid camera configuration {file}: {message}")]
    Config { file: String, message: String },
    #[error("invalid camera configuration {file}: {source}")]
    Invalid {
        file: String,
        #[source]
        source: crate::util::InvalidConfig,
    },
    #[error("camera '{camera}': {source}")]
    InvalidCamera {
        camera: String,
        #[source]
        source: crate::util::InvalidConfig,
    },
    #[error("camera '{camera}': {message}")]
    Camera { camera: String, message: String },
    #[error(transparent)]
    Sim(#[from] crate::sim::SimError),
}

/// Where a camera is.
#[derive(Clone, Debug, PartialEq)]
pub enum CameraMount {
    /// Rigidly on a robot link (the L515 on the head: moves with waist and head joints).
    Link(LinkId),
    /// Fixed in the world (optical frame pose).
    Fixed(Pose),
}

/// Which view a command renders.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum View {
    /// The robot's head camera (1st person).
    Ego,
    /// The scene's third-person camera.
    Third,
}

/// One captured frame.
#[derive(Clone, Debug)]
pub struct DepthFrame {
    pub intrinsics: Intrinsics,
    /// Measured depth (m), 0 = no return.
    pub depth: Vec<f32>,
    /// Colour at depth resolution (what the cloud's rgb comes from).
    pub color: Vec<[u8; 3]>,
    /// Material/instance label per pixel (index into `labels`), `render::NO_HIT` for none.
    pub label: Vec<u16>,
    pub labels: Vec<String>,
    /// Optical-frame pose of the camera when the frame was taken.
    pub pose: Pose,
    pub stamp: f64,
}

/// A simulated L515.
#[derive(Clone, Debug)]
pub struct SimCamera {
    pub name: String,
    pub mount: CameraMount,
    pub intrinsics: Intrinsics,
    pub noise: NoiseConfig,
    pub seed: u64,
    /// Returns that cannot read below this depth (m) read 0 (see [`noise::apply_noise_within`]);
    /// infinite (the default) for a full depth image.
    pub depth_limit: f32,
    frames: u64,
}

impl SimCamera {
    pub fn new(
        name: &str,
        mount: CameraMount,
        intrinsics: Intrinsics,
        noise: NoiseConfig,
        seed: u64,
    ) -> Result<Self, SensorError> {
        let bad = |source| SensorError::InvalidCamera {
            camera: name.to_string(),
            source,
        };
        intrinsics.validate().map_err(bad)?;
        noise.validate().map_err(bad)?;
        Ok(Self {
            name: name.to_string(),
            mount,
            intrinsics,
            noise,
            seed,
            depth_limit: f32::INFINITY,
            frames: 0,
        })
    }

    /// Depth only where it can read below `limit` (m): for a camera whose depth feeds only the
    /// egocentric cloud, which crops at 1 m; skips the noise draws of the returns beyond it.
    pub fn with_depth_limit(self, limit: f32) -> Self {
        Self {
            depth_limit: limit,
            ..self
        }
    }

    /// The robot's head camera (`head_camera_optical_frame`).
    pub fn egocentric(
        sim: &Simulator,
        mode: L515Mode,
        noise: NoiseConfig,
        seed: u64,
    ) -> Result<Self, SensorError> {
        let link = sim
            .model()
            .require_link("head_camera_optical_frame")
            .map_err(|e| SensorError::Camera {
                camera: "ego".into(),
                message: e.to_string(),
            })?;
        Self::new(
            "ego",
            CameraMount::Link(link),
            mode.intrinsics(),
            noise,
            seed,
        )
    }

    /// The scene's first third-person camera.
    pub fn third_person(
        scene: &crate::scene::Scene,
        mode: L515Mode,
        noise: NoiseConfig,
        seed: u64,
    ) -> Result<Self, SensorError> {
        let c = scene.cameras.first().ok_or_else(|| SensorError::Camera {
            camera: "third".into(),
            message: format!("scene '{}' defines no [[cameras]]", scene.name),
        })?;
        let v = |a: [f64; 3]| Vector::new(a[0] as f32, a[1] as f32, a[2] as f32);
        Self::new(
            &c.name,
            CameraMount::Fixed(camera::look_at(v(c.position), v(c.look_at))),
            mode.intrinsics(),
            noise,
            seed,
        )
    }

    /// Optical-frame pose now.
    pub fn pose(&self, sim: &Simulator) -> Pose {
        match &self.mount {
            CameraMount::Link(l) => sim.link_pose(*l),
            CameraMount::Fixed(p) => *p,
        }
    }

    /// Renders and applies the noise model. Each call is a new frame with fresh noise.
    pub fn capture(&mut self, sim: &Simulator) -> DepthFrame {
        let geo = SceneGeometry::from_sim(sim);
        let frame = self.capture_geometry(&geo, self.pose(sim));
        DepthFrame {
            stamp: sim.time(),
            ..frame
        }
    }

    /// As [`Self::capture`] on prepared geometry.
    pub fn capture_geometry(&mut self, geo: &SceneGeometry, pose: Pose) -> DepthFrame {
        let out = render::render(
            geo,
            &pose,
            &self.intrinsics,
            &RenderOptions {
                max_depth: self.noise.max_distance * 1.5 + 1.0,
                shade: true,
            },
        );
        let reflectivity: Vec<f32> = geo.materials.iter().map(|m| m.reflectivity).collect();
        let depth = noise::apply_noise_within(
            &out,
            &reflectivity,
            &self.noise,
            self.seed,
            self.frames,
            self.depth_limit,
        );
        self.frames += 1;
        DepthFrame {
            intrinsics: self.intrinsics,
            depth,
            color: out.color,
            label: out.material,
            labels: geo.materials.iter().map(|m| m.label.clone()).collect(),
            pose,
            stamp: 0.0,
        }
    }

    pub fn frames_taken(&self) -> u64 {
        self.frames
    }
}

/// An RGB image at any size with the camera's field of view (224 x 224 for the image baseline).
pub fn render_rgb(
    geo: &SceneGeometry,
    pose: &Pose,
    base: &Intrinsics,
    width: u32,
    height: u32,
) -> Vec<[u8; 3]> {
    let intr = Intrinsics {
        width,
        height,
        fx: base.fx * width as f32 / base.width as f32,
        fy: base.fy * height as f32 / base.height as f32,
        cx: width as f32 / 2.0,
        cy: height as f32 / 2.0,
    };
    render::render(
        geo,
        pose,
        &intr,
        &RenderOptions {
            max_depth: 30.0,
            shade: true,
        },
    )
    .color
}

/// Resizes a colour image (row-major, `width` x `height`) to `out_w` x `out_h` by bilinear
/// interpolation, as the image baseline's preprocessing resizes the camera frame to 224 x 224
/// (the whole frame, aspect ratio not kept). Demonstrations take their RGB image this way from
/// the depth-aligned colour the sensor already rendered instead of casting a second set of rays.
pub fn resize_rgb(
    color: &[[u8; 3]],
    width: u32,
    height: u32,
    out_w: u32,
    out_h: u32,
) -> Vec<[u8; 3]> {
    let (w, h) = (width as usize, height as usize);
    let mut out = Vec::with_capacity(out_w as usize * out_h as usize);
    if w == 0 || h == 0 || color.len() < w * h {
        out.resize(out_w as usize * out_h as usize, [0, 0, 0]);
        return out;
    }
    // Source taps and weights depend on the column or the row only, so they are computed once
    // per axis. The blend is separable and fixed point (weights in 1/256, one rounding at the end):
    // each output row blends its two source rows into `line` (which vectorises), then each output
    // pixel blends two entries of it. Exact on flat colours, within one level of a float blend.
    let cols = bilinear_taps(w, out_w);
    let rows = bilinear_taps(h, out_h);
    let flat = color.as_flattened();
    let mut line = vec![0u16; w * 3];
    for &(y0, y1, wy) in &rows {
        let (r0, r1) = (&flat[y0 * w * 3..][..w * 3], &flat[y1 * w * 3..][..w * 3]);
        let (k0, k1) = ((256 - wy) as u16, wy as u16);
        for ((l, &a), &b) in line.iter_mut().zip(r0).zip(r1) {
            *l = a as u16 * k0 + b as u16 * k1;
        }
        for &(x0, x1, wx) in &cols {
            let (p, q) = (&line[x0 * 3..][..3], &line[x1 * 3..][..3]);
            out.push(std::array::from_fn(|k| {
                ((p[k] as u32 * (256 - wx) + q[k] as u32 * wx + (1 << 15)) >> 16) as u8
            }));
        }
    }
    out
}

/// Bilinear taps of `n_out` samples over `n_in` (pixel centres aligned): for each output index the
/// two source indices and the second one's weight in 1/256.
fn bilinear_taps(n_in: usize, n_out: u32) -> Vec<(usize, usize, u32)> {
    let s = n_in as f32 / n_out as f32;
    (0..n_out)
        .map(|o| {
            let f = ((o as f32 + 0.5) * s - 0.5).clamp(0.0, (n_in - 1) as f32);
            let i0 = f as usize;
            let i1 = (i0 + 1).min(n_in - 1);
            (i0, i1, ((f - i0 as f32) * 256.0 + 0.5) as u32)
        })
        .collect()
}
