//! `idp3 bench render`: ray-casting speed on the lab scene, the egocentric cloud rate through the whole
//! pipeline, and Embree (Open3D or embreex) casting the same rays at the same scene as triangles.

use std::path::Path;
use std::time::Instant;

use serde::Serialize;

use crate::robot::RobotModel;
use crate::scene::Scene;
use crate::sensor::pointcloud::egocentric_cloud;
use crate::sensor::render::{render, RenderOptions};
use crate::sensor::{L515Mode, NoiseConfig, SceneGeometry, SimCamera};
use crate::sim::{SimConfig, SimError, Simulator};
use crate::util::rng::Rng;

use super::{peer_f64, peer_unavailable, BenchError, PeerDir};

/// The Embree peer, embedded so the benchmark works from any directory.
pub const EMBREE_PEER: &str = include_str!("../../bench/embree_peer.py");

#[derive(Clone, Debug, Serialize)]
pub struct RenderBench {
    pub scene: String,
    pub width: u32,
    pub height: u32,
    pub primitives: usize,
    /// Primary rays (closest hit, depth only) per second on one thread.
    pub rays_per_s_per_core: f64,
    /// The same with every available thread.
    pub rays_per_s_all_threads: f64,
    pub threads: usize,
    /// Egocentric 4096-point clouds per second on one thread, whole pipeline (geometry from the
    /// simulator, render with colour, noise, clip, back-projection, crop, voxel grid, sampling), in
    /// `cloud_mode`; `cloud_hz_per_core_by_mode` has every L515 mode.
    pub cloud_hz_per_core: f64,
    pub cloud_mode: String,
    pub cloud_hz_per_core_by_mode: Vec<(String, f64)>,
    /// DP3's world-frame 1024-point cloud from the third-person camera at 320 x 240, whole pipeline,
    /// on one thread; and the farthest-point sampling alone (ms) with its input size.
    pub world_cloud_hz_per_core: f64,
    pub fps_ms: f64,
    pub fps_input_points: usize,
    /// A demonstration's egocentric sensing, stage by stage, at 320 x 240 on one thread.
    pub ego_stages_ms: EgoStages,
}

/// Milliseconds per frame of each stage of a demonstration's egocentric sensing: the render
/// with colour, the noise model (returns up to the 1 m crop), and the 10,000-point cloud
/// (back-projection, crop, voxel grid, sampling).
#[derive(Clone, Debug, Serialize)]
pub struct EgoStages {
    pub render: f64,
    pub noise: f64,
    pub cloud: f64,
    /// Points the crop kept and voxels the grid kept.
    pub cropped_points: usize,
    pub voxels: usize,
}

/// [`EgoStages`] for the head camera on `sim`, best of `reps` on the calling thread's pool.
fn ego_stages(sim: &Simulator, reps: usize) -> Result<EgoStages, SimError> {
    use crate::sensor::pointcloud::{camera_voxel_points, depth_to_camera_points, CROP_FAR, VOXEL};
    let cam = SimCamera::egocentric(sim, L515Mode::Qvga, NoiseConfig::idp3(), 0)
        .map_err(|e| SimError::Model(e.to_string()))?;
    let (geo, pose, intr) = (SceneGeometry::from_sim(sim), cam.pose(sim), cam.intrinsics);
    let opts = RenderOptions {
        max_depth: cam.noise.max_distance * 1.5 + 1.0,
        shade: true,
    };
    let (t_render, out) = best_of(reps, || render(&geo, &pose, &intr, &opts));
    let reflectivity: Vec<f32> = geo.materials.iter().map(|m| m.reflectivity).collect();
    let (t_noise, depth) = best_of(reps, || {
        crate::sensor::noise::apply_noise_within(&out, &reflectivity, &cam.noise, 0, 0, CROP_FAR)
    });
    let mut rng = Rng::new(0);
    let (t_cloud, _) = best_of(reps, || {
        egocentric_cloud(&depth, Some(&out.color), &intr, 10_000, &mut rng)
    });
    Ok(EgoStages {
        render: t_render * 1e3,
        noise: t_noise * 1e3,
        cloud: t_cloud * 1e3,
        cropped_points: depth_to_camera_points(&depth, None, &intr).len(),
        voxels: camera_voxel_points(&depth, None, &intr, VOXEL).len(),
    })
}

fn best_of<T>(reps: usize, mut f: impl FnMut() -> T) -> (f64, T) {
    let mut best = f64::INFINITY;
    let mut last = None;
    for _ in 0..reps.max(1) {
        let t = Instant::now();
        let out = f();
        best = best.min(t.elapsed().as_secs_f64());
        last = Some(out);
    }
    (best, last.expect("at least one repetition"))
}

/// The lab scene with the robot at its start pose, settled for half a second.
pub fn lab_sim(scene: &Scene, model: RobotModel) -> Result<Simulator, SimError> {
    let mut sim = Simulator::new(scene, &scene.sample(0), model, SimConfig::default())?;
    sim.advance(0.5)?;
    Ok(sim)
}

pub fn run(
    scene: &Scene,
    model: RobotModel,
    reps: usize,
) -> Result<(RenderBench, Simulator), SimError> {
    let sim = lab_sim(scene, model)?;
    let one = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .map_err(|e| SimError::Model(e.to_string()))?;
    let cam = SimCamera::egocentric(&sim, L515Mode::Vga, NoiseConfig::idp3(), 0)
        .map_err(|e| SimError::Model(e.to_string()))?;
    let geo = SceneGeometry::from_sim(&sim);
    let pose = cam.pose(&sim);
    let intr = cam.intrinsics;
    let opts = RenderOptions {
        max_depth: 20.0,
        shade: false,
    };
    let (t1, _) = one.install(|| best_of(reps, || render(&geo, &pose, &intr, &opts)));
    let (tn, _) = best_of(reps, || render(&geo, &pose, &intr, &opts));
    let rays = intr.pixels() as f64;

    let mut by_mode = Vec::new();
    for (name, mode) in [
        ("xga", L515Mode::Xga),
        ("vga", L515Mode::Vga),
        ("qvga", L515Mode::Qvga),
    ] {
        let mut cam = SimCamera::egocentric(&sim, mode, NoiseConfig::idp3(), 0)
            .map_err(|e| SimError::Model(e.to_string()))?;
        let mut rng = Rng::new(0);
        let frames = 10;
        let (t, _) = one.install(|| {
            best_of(reps, || {
                for _ in 0..frames {
                    let f = cam.capture(&sim);
                    std::hint::black_box(egocentric_cloud(
                        &f.depth,
                        Some(&f.color),
                        &f.intrinsics,
                        4096,
                        &mut rng,
                    ));
                }
            })
        });
        by_mode.push((name.to_string(), frames as f64 / t));
    }
    let mut third = SimCamera::third_person(scene, L515Mode::Qvga, NoiseConfig::idp3(), 0)
        .map_err(|e| SimError::Model(e.to_string()))?;
    let workspace = crate::sensor::snapshot::workspace_box(scene);
    let frames = 10;
    let (t_world, _) = one.install(|| {
        best_of(reps, || {
            for _ in 0..frames {
                let f = third.capture(&sim);
                std::hint::black_box(crate::sensor::pointcloud::world_cloud(
                    &f.depth,
                    Some(&f.color),
                    &f.intrinsics,
                    &f.pose,
                    workspace,
                    1024,
                ));
            }
        })
    });
    let f = third.capture(&sim);
    let mut pts = crate::sensor::pointcloud::back_project(&f.depth, Some(&f.color), &f.intrinsics);
    pts.retain(|p| p[2] > 0.0);
    crate::sensor::pointcloud::transform_points(&mut pts, &f.pose);
    crate::sensor::pointcloud::crop_box(&mut pts, workspace.0, workspace.1);
    let (t_fps, _) = one.install(|| {
        best_of(reps, || {
            crate::sensor::pointcloud::farthest_point_sample(&pts, 1024)
        })
    });
    let ego_stages_ms = one.install(|| ego_stages(&sim, reps))?;
    let cloud_mode = "qvga".to_string();
    let cloud_hz_per_core = by_mode
        .iter()
        .find(|(n, _)| *n == cloud_mode)
        .map(|m| m.1)
        .unwrap_or(0.0);
    Ok((
        RenderBench {
            scene: scene.name.clone(),
            width: intr.width,
            height: intr.height,
            primitives: geo.prims.len(),
            rays_per_s_per_core: rays / t1,
            rays_per_s_all_threads: rays / tn,
            threads: rayon::current_num_threads(),
            cloud_hz_per_core,
            cloud_mode,
            cloud_hz_per_core_by_mode: by_mode,
            world_cloud_hz_per_core: frames as f64 / t_world,
            fps_ms: t_fps * 1e3,
            fps_input_points: pts.len(),
            ego_stages_ms,
        },
        sim,
    ))
}

/// Exports the benchmark's frame as triangles and rays, runs the Embree peer on one thread, and
/// compares its depths with ours. `Ok(None)` when Python, Open3D and embreex are all missing.
pub fn run_embree_peer(
    sim: &Simulator,
    work_dir: &Path,
    reps: usize,
) -> Result<Option<serde_json::Value>, String> {
    let cam = SimCamera::egocentric(sim, L515Mode::Vga, NoiseConfig::idp3(), 0)
        .map_err(|e| e.to_string())?;
    let geo = SceneGeometry::from_sim(sim);
    let pose = cam.pose(sim);
    let intr = cam.intrinsics;
    let ours = render(
        &geo,
        &pose,
        &intr,
        &RenderOptions {
            max_depth: 1e6,
            shade: false,
        },
    );
    let tris = geo.triangles();
    std::fs::create_dir_all(work_dir)
        .map_err(|e| format!("cannot create {}: {e}", work_dir.display()))?;
    let mut tri_bytes = Vec::with_capacity(tris.len() * 36);
    for t in &tris {
        for v in t {
            for c in [v.x, v.y, v.z] {
                tri_bytes.extend_from_slice(&c.to_le_bytes());
            }
        }
    }
    let mut ray_bytes = Vec::with_capacity(intr.pixels() * 24);
    // Rays start where ours do, at the 1 mm near plane (the camera's own housing ends at its optical
    // origin, and Open3D has no ray t_min); the peer's t is then shorter by `NEAR`.
    const NEAR: f32 = 1e-3;
    for v in 0..intr.height {
        for u in 0..intr.width {
            let d = pose.rotation * intr.ray_dir(u, v);
            let o = pose.translation + d * NEAR;
            for c in [o.x, o.y, o.z, d.x, d.y, d.z] {
                ray_bytes.extend_from_slice(&c.to_le_bytes());
            }
        }
    }
    let write = |name: &str, bytes: &[u8]| {
        std::fs::write(work_dir.join(name), bytes).map_err(|e| format!("cannot write {name}: {e}"))
    };
    write("triangles.f32", &tri_bytes)?;
    write("rays.f32", &ray_bytes)?;
    write("meta.json", serde_json::json!({"triangles": tris.len(), "rays": intr.pixels(), "width": intr.width, "height": intr.height}).to_string().as_bytes())?;
    write("embree_peer.py", EMBREE_PEER.as_bytes())?;
    let reps = reps.max(1).to_string();
    let args: [&std::ffi::OsStr; 6] = [
        "--dir".as_ref(),
        work_dir.as_os_str(),
        "--reps".as_ref(),
        reps.as_ref(),
        "--threads".as_ref(),
        "1".as_ref(),
    ];
    let Some(mut v) = super::run_python_peer(&work_dir.join("embree_peer.py"), &args, "Embree")?
    else {
        return Ok(None);
    };
    // Agreement of the two depth images (the peer sees tessellated curved shapes).
    let bytes = std::fs::read(work_dir.join("t_hit.f32"))
        .map_err(|e| format!("cannot read the peer's t_hit.f32: {e}"))?;
    let theirs: Vec<f32> = bytes
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    if theirs.len() == ours.depth.len() {
        let mut both = 0usize;
        let mut same_hit = 0usize;
        let mut within_2mm = 0usize;
        for (a, b) in ours.depth.iter().zip(&theirs) {
            let (ha, hb) = (*a > 0.0, b.is_finite());
            if ha == hb {
                same_hit += 1;
            }
            if ha && hb {
                both += 1;
                if (a - b).abs() < 0.002 {
                    within_2mm += 1;
                }
            }
        }
        v["agreement_hit_miss"] = serde_json::json!(same_hit as f64 / theirs.len() as f64);
        v["agreement_depth_within_2mm"] = serde_json::json!(within_2mm as f64 / both.max(1) as f64);
    }
    Ok(Some(v))
}

/// `idp3 bench render`: [`run`] on `scene` and, with `peer`, Embree on the same rays, with the
/// per-core ratio (above 1: ours is faster).
pub fn benchmark(
    scene: &Scene,
    model: RobotModel,
    reps: usize,
    peer: bool,
) -> Result<serde_json::Value, BenchError> {
    let (bench, sim) = run(scene, model, reps)?;
    let mut out = serde_json::to_value(&bench)?;
    out["benchmark"] = serde_json::json!("render");
    if !peer {
        return Ok(out);
    }
    let dir = PeerDir::new("render")?;
    match run_embree_peer(&sim, dir.path(), reps) {
        Ok(Some(peer)) => {
            let theirs = peer_f64(&peer, "rays_per_s_per_core");
            out["embree_rays_per_s_per_core"] = serde_json::json!(theirs);
            out["embree_ratio"] = serde_json::json!(bench.rays_per_s_per_core / theirs);
            out["embree"] = peer;
        }
        Ok(None) => {
            out["embree"] = peer_unavailable(
                "python3 with open3d or embreex was not found (pip install open3d embreex)",
            )
        }
        Err(e) => out["embree"] = peer_unavailable(&e),
    }
    Ok(out)
}
