//! `idp3 render`: one frame of a scene written as files for a person to look at.

use std::path::{Path, PathBuf};

use super::output::{depth_to_false_color, project_cloud, turbo, write_ply, write_rgb_png};
use super::pointcloud::{egocentric_cloud, world_cloud};
use super::{
    render_rgb, Intrinsics, L515Mode, NoiseConfig, SceneGeometry, SensorError, SimCamera, View,
};
use crate::robot::RobotModel;
use crate::scene::Scene;
use crate::sim::{SimConfig, Simulator};
use crate::util::rng::Rng;

/// The DP3 workspace crop for a scene: the table top and 0.5 m above it.
pub fn workspace_box(scene: &Scene) -> ([f32; 3], [f32; 3]) {
    let t = &scene.table;
    let r = 0.5 * (t.size[0] * t.size[0] + t.size[1] * t.size[1]).sqrt();
    let (x, y, z) = (t.position[0] as f32, t.position[1] as f32, t.height as f32);
    (
        [x - r as f32, y - r as f32, z - 0.01],
        [x + r as f32, y + r as f32, z + 0.5],
    )
}

/// What `idp3 render` renders.
#[derive(Clone, Debug)]
pub struct Snapshot {
    pub view: View,
    pub mode: L515Mode,
    /// Calibrated intrinsics replacing the mode's nominal ones.
    pub intrinsics: Option<Intrinsics>,
    pub noise: NoiseConfig,
    pub seed: u64,
}

/// Renders the scene after the robot settled for half a second, writes the files, returns their paths.
pub fn render_snapshot(
    scene: &Scene,
    model: RobotModel,
    shot: &Snapshot,
    out: &Path,
) -> Result<Vec<PathBuf>, SensorError> {
    let (view, mode, intrinsics, noise, seed) = (
        shot.view,
        shot.mode,
        shot.intrinsics,
        shot.noise.clone(),
        shot.seed,
    );
    let mut sim = Simulator::new(scene, &scene.sample(seed), model, SimConfig::default())?;
    sim.advance(0.5)?;
    let mut cam = match view {
        View::Ego => SimCamera::egocentric(&sim, mode, noise, seed)?,
        View::Third => SimCamera::third_person(scene, mode, noise, seed)?,
    };
    if let Some(i) = intrinsics {
        cam.intrinsics = i;
    }
    let geo = SceneGeometry::from_sim(&sim);
    let pose = cam.pose(&sim);
    let frame = cam.capture_geometry(&geo, pose);
    let intr = frame.intrinsics;
    std::fs::create_dir_all(out).map_err(|source| SensorError::Io {
        file: out.to_path_buf(),
        source,
    })?;
    let mut files = Vec::new();
    let mut save = |name: &str, w: u32, h: u32, img: &[[u8; 3]]| -> Result<(), SensorError> {
        let p = out.join(name);
        write_rgb_png(&p, w, h, img)?;
        files.push(p);
        Ok(())
    };
    let valid: Vec<f32> = frame.depth.iter().copied().filter(|z| *z > 0.0).collect();
    let far = valid.iter().copied().fold(0.0f32, f32::max).clamp(0.5, 4.0);
    save(
        "depth.png",
        intr.width,
        intr.height,
        &depth_to_false_color(&frame.depth, 0.0, far),
    )?;
    save("rgb_sensor.png", intr.width, intr.height, &frame.color)?;
    save(
        "rgb_224.png",
        224,
        224,
        &render_rgb(&geo, &pose, &intr, 224, 224),
    )?;
    let n_labels = frame.labels.len().max(1) as f32;
    let labels: Vec<[u8; 3]> = frame
        .label
        .iter()
        .map(|&l| {
            if l == super::render::NO_HIT {
                [0, 0, 0]
            } else {
                turbo(((l as f32 * 0.618_034) % 1.0 + 0.5 / n_labels).fract())
            }
        })
        .collect();
    save("labels.png", intr.width, intr.height, &labels)?;
    let mut rng = Rng::derive(seed, "render-cloud");
    let cloud = egocentric_cloud(&frame.depth, Some(&frame.color), &intr, 10_000, &mut rng);
    save(
        "cloud.png",
        intr.width,
        intr.height,
        &project_cloud(&cloud, intr.width, intr.height, intr.fx, intr.fy),
    )?;
    let ply = out.join("cloud_camera_frame.ply");
    write_ply(&ply, &cloud)?;
    files.push(ply);
    let world = world_cloud(
        &frame.depth,
        Some(&frame.color),
        &intr,
        &frame.pose,
        workspace_box(scene),
        1024,
    );
    let ply = out.join("cloud_world_frame_fps1024.ply");
    write_ply(&ply, &world)?;
    files.push(ply);
    Ok(files)
}
