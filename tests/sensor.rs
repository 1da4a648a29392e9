//! The synthetic L515: analytic ray-casting checks, noise statistics, the point-cloud pipeline.

use idp3::robot::RobotModel;
use idp3::scene::Scene;
use idp3::sensor::camera::look_at;
use idp3::sensor::geometry::{Material, PrimShape, Primitive};
use idp3::sensor::noise::apply_noise;
use idp3::sensor::pointcloud::*;
use idp3::sensor::render::{render, RenderOptions, NO_HIT};
use idp3::sensor::{Intrinsics, L515Mode, NoiseConfig, SceneGeometry, SimCamera};
use idp3::sim::{SimConfig, Simulator};
use idp3::util::rng::Rng;
use rapier3d::math::{Pose, Rotation, Vector};

fn mat(label: &str, reflectivity: f32) -> Material {
    Material {
        label: label.into(),
        color: [0.5, 0.5, 0.5],
        reflectivity,
        checker: false,
    }
}

fn intr() -> Intrinsics {
    L515Mode::Qvga.intrinsics()
}

/// A camera at the origin looking along +x (optical z = world x).
fn cam() -> Pose {
    look_at(Vector::ZERO, Vector::X)
}

#[test]
fn intrinsics_come_from_the_field_of_view() {
    let v = L515Mode::Vga.intrinsics();
    assert!(
        (v.fx - 457.0).abs() < 0.5 && (v.fy - 461.0).abs() < 0.5,
        "{v:?}"
    );
    let x = L515Mode::Xga.intrinsics();
    assert!(
        (x.fx - 731.2).abs() < 0.5 && (x.fy - 737.6).abs() < 0.5,
        "{x:?}"
    );
    assert_eq!((x.cx, x.cy), (512.0, 384.0));
    let dir = std::env::temp_dir().join(format!("idp3-calib-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let good = dir.join("calib.toml");
    std::fs::write(
        &good,
        "width = 640\nheight = 480\nfx = 460.5\nfy = 460.1\ncx = 318.2\ncy = 241.0\n",
    )
    .unwrap();
    assert_eq!(Intrinsics::load(&good).unwrap().cx, 318.2);
    let bad = dir.join("bad.toml");
    std::fs::write(
        &bad,
        "width = 640\nheight = 480\nfx = -1\nfy = 460.1\ncx = 318.2\ncy = 241.0\n",
    )
    .unwrap();
    let e = Intrinsics::load(&bad).unwrap_err().to_string();
    assert!(e.contains("bad.toml") && e.contains("fx"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn depth_of_a_plane_at_a_known_distance_and_angle() {
    // A plane through (1, 0, 0) tilted 30 degrees about the world z axis.
    let tilt = 30f32.to_radians();
    let plane = Primitive::new(
        PrimShape::Cuboid {
            half: Vector::new(0.001, 5.0, 5.0),
        },
        Pose::from_parts(
            Vector::new(1.001, 0.0, 0.0),
            Rotation::from_rotation_z(tilt),
        ),
        0,
    );
    // Shift so the front face passes through x = 1 on the optical axis.
    let n = Rotation::from_rotation_z(tilt) * Vector::X;
    let plane = Primitive::new(
        plane.shape,
        Pose::from_parts(Vector::new(1.0, 0.0, 0.0) + n * 0.001, plane.pose.rotation),
        0,
    );
    let geo = SceneGeometry {
        prims: vec![plane],
        materials: vec![mat("plane", 0.9)],
    };
    let i = intr();
    let out = render(&geo, &cam(), &i, &RenderOptions::default());
    for (u, v) in [(160u32, 120u32), (10, 10), (300, 200), (40, 220)] {
        let d = i.ray_dir(u, v);
        // Camera frame d = (x right, y down, z fwd) -> world (z fwd = world x, x right = world -y, y down = world -z).
        let dw = Vector::new(d.z, -d.x, -d.y);
        let t = n.dot(Vector::new(1.0, 0.0, 0.0)) / n.dot(dw);
        let z = out.depth[(v * i.width + u) as usize];
        assert!((z - t).abs() < 1e-4, "pixel ({u},{v}): {z} vs analytic {t}");
        let cos = (n.dot(dw) / dw.length()).abs();
        assert!((out.cos_incidence[(v * i.width + u) as usize] - cos).abs() < 1e-4);
    }
}

#[test]
fn silhouette_of_a_sphere() {
    let (dist, r) = (2.0f32, 0.3f32);
    let geo = SceneGeometry {
        prims: vec![Primitive::new(
            PrimShape::Ball { radius: r },
            Pose::from_translation(Vector::new(dist, 0.0, 0.0)),
            0,
        )],
        materials: vec![mat("ball", 0.9)],
    };
    let i = intr();
    let out = render(&geo, &cam(), &i, &RenderOptions::default());
    let half_angle = (r / dist).asin();
    let mut hits = 0;
    for v in 0..i.height {
        for u in 0..i.width {
            let d = i.ray_dir(u, v);
            let angle = (d.z / d.length()).acos();
            let hit = out.depth[(v * i.width + u) as usize] > 0.0;
            hits += hit as usize;
            // Away from the rim (a quarter pixel of angle), hit exactly inside the cone.
            let margin = 0.25 / i.fx;
            if angle < half_angle - margin {
                assert!(hit, "({u},{v}) inside the silhouette");
            } else if angle > half_angle + margin {
                assert!(!hit, "({u},{v}) outside the silhouette");
            }
        }
    }
    // Hit count close to the projected disc area (pinhole, small angle).
    let expected = std::f32::consts::PI * (i.fx * half_angle.tan()) * (i.fy * half_angle.tan());
    assert!(
        (hits as f32 - expected).abs() / expected < 0.03,
        "{hits} vs {expected}"
    );
    // Depth at the centre is dist - r.
    assert!((out.depth[(120 * i.width + 160) as usize] - (dist - r)).abs() < 1e-4);
}

#[test]
fn a_box_occludes_another() {
    let near = Primitive::new(
        PrimShape::Cuboid {
            half: Vector::new(0.05, 0.1, 0.1),
        },
        Pose::from_translation(Vector::new(1.0, 0.0, 0.0)),
        0,
    );
    let far = Primitive::new(
        PrimShape::Cuboid {
            half: Vector::new(0.05, 1.0, 1.0),
        },
        Pose::from_translation(Vector::new(3.0, 0.0, 0.0)),
        1,
    );
    // Listed far first: the order of primitives must not matter.
    let geo = SceneGeometry {
        prims: vec![far, near],
        materials: vec![mat("near", 0.9), mat("far", 0.9)],
    };
    let i = intr();
    let out = render(&geo, &cam(), &i, &RenderOptions::default());
    let centre = (120 * i.width + 160) as usize;
    assert!((out.depth[centre] - 0.95).abs() < 1e-4 && out.material[centre] == 0);
    let edge = (120 * i.width + 220) as usize;
    assert!(
        (out.depth[edge] - 2.95).abs() < 1e-3 && out.material[edge] == 1,
        "{} {}",
        out.depth[edge],
        out.material[edge]
    );
    let corner = 0usize;
    assert_eq!(out.material[corner], NO_HIT);
    assert_eq!(out.depth[corner], 0.0);
}

/// Regression test: pixels of tiles that no primitive covers were left black, while misses in
/// covered tiles got the background; every miss now shows the background.
#[test]
fn every_miss_shows_the_background_colour() {
    let geo = SceneGeometry {
        prims: vec![Primitive::new(
            PrimShape::Ball { radius: 0.05 },
            Pose::from_translation(Vector::new(2.0, 0.0, 0.0)),
            0,
        )],
        materials: vec![mat("ball", 0.9)],
    };
    let out = render(&geo, &cam(), &intr(), &RenderOptions::default());
    let misses: Vec<usize> = (0..out.material.len())
        .filter(|&p| out.material[p] == NO_HIT)
        .collect();
    assert!(misses.len() > 70_000 && misses.len() < out.material.len());
    for p in misses {
        assert!(
            out.color[p].iter().all(|&c| c > 100),
            "pixel {p}: {:?}",
            out.color[p]
        );
    }
}

/// Every ray against every primitive, nearest hit kept: what the tiled caster must reproduce.
fn brute_force_depth(
    geo: &SceneGeometry,
    cam_pose: &Pose,
    intr: &Intrinsics,
    max_depth: f32,
) -> (Vec<f32>, Vec<u16>) {
    let cam_rot = rapier3d::math::Matrix::from_quat(cam_pose.rotation);
    let (w, h) = (intr.width as usize, intr.height as usize);
    let mut depth = vec![0.0f32; w * h];
    let mut material = vec![NO_HIT; w * h];
    for v in 0..h {
        for u in 0..w {
            let d = Vector::new(
                (u as f32 - intr.cx) / intr.fx,
                (v as f32 - intr.cy) / intr.fy,
                1.0,
            );
            let mut best = max_depth;
            for p in &geo.prims {
                let origin = p.inv_rot * (cam_pose.translation - p.pose.translation);
                let dl = (p.inv_rot * cam_rot) * d;
                if let Some((t, _)) = p.intersect_local(origin, dl, 1e-3, best) {
                    best = t;
                    depth[v * w + u] = t;
                    material[v * w + u] = p.material;
                }
            }
        }
    }
    (depth, material)
}

/// Regression test for the per-tile depth bounds and culling: a cluttered random scene (a floor,
/// a room around the camera, boxes, spheres, capsules and cylinders at random poses, some cut by
/// the near plane) renders exactly as the brute-force caster does, from several viewpoints.
#[test]
fn tiled_casting_finds_the_nearest_hit_of_every_ray() {
    let mut rng = Rng::new(7);
    let mut u = |lo: f32, hi: f32| lo + (hi - lo) * rng.uniform() as f32;
    let mut prims = vec![
        Primitive::new(
            PrimShape::Cuboid {
                half: Vector::new(10.0, 10.0, 0.05),
            },
            Pose::from_translation(Vector::new(0.0, 0.0, -0.05)),
            0,
        ),
        // A room the camera stands inside: seen as the exit of its box.
        Primitive::new(
            PrimShape::Cuboid {
                half: Vector::new(4.0, 4.0, 3.0),
            },
            Pose::from_translation(Vector::new(0.0, 0.0, 2.0)),
            1,
        ),
    ];
    for k in 0..60 {
        let shape = match k % 4 {
            0 => PrimShape::Cuboid {
                half: Vector::new(u(0.01, 0.4), u(0.01, 0.4), u(0.01, 0.4)),
            },
            1 => PrimShape::Ball {
                radius: u(0.02, 0.3),
            },
            2 => PrimShape::Capsule {
                half_height: u(0.02, 0.3),
                radius: u(0.01, 0.1),
            },
            _ => PrimShape::Cylinder {
                half_height: u(0.02, 0.3),
                radius: u(0.02, 0.2),
            },
        };
        let axis = Vector::new(u(-1.0, 1.0), u(-1.0, 1.0), u(-1.0, 1.0) + 0.01).normalize();
        let rotation = Rotation::from_axis_angle(axis, u(-3.1, 3.1));
        let pose = Pose::from_parts(
            Vector::new(u(0.0, 2.5), u(-1.2, 1.2), u(0.0, 2.0)),
            rotation,
        );
        prims.push(Primitive::new(shape, pose, (k % 7 + 2) as u16));
    }
    let geo = SceneGeometry {
        prims,
        materials: (0..9).map(|k| mat(&format!("m{k}"), 0.5)).collect(),
    };
    let i = intr();
    let opts = RenderOptions {
        max_depth: 20.0,
        shade: false,
    };
    for (eye, target) in [
        (Vector::new(-0.2, 0.0, 1.4), Vector::new(1.0, 0.0, 0.6)),
        (Vector::new(0.8, 0.3, 1.0), Vector::new(1.5, -0.5, 0.9)),
        (Vector::new(-1.0, -1.0, 0.3), Vector::new(2.0, 1.0, 0.1)),
    ] {
        let pose = look_at(eye, target);
        let out = render(&geo, &pose, &i, &opts);
        let (depth, material) = brute_force_depth(&geo, &pose, &i, opts.max_depth);
        let hits = material.iter().filter(|&&m| m >= 2).count();
        assert!(hits > 5_000, "the clutter is in view ({hits} pixels)");
        for p in 0..depth.len() {
            assert_eq!(
                (out.depth[p].to_bits(), out.material[p]),
                (depth[p].to_bits(), material[p]),
                "pixel {p} from {eye:?}: {} vs brute force {}",
                out.depth[p],
                depth[p]
            );
        }
    }
}

fn wall(dist: f32, reflectivity: f32) -> (SceneGeometry, idp3::sensor::RenderOutput) {
    let geo = SceneGeometry {
        prims: vec![Primitive::new(
            PrimShape::Cuboid {
                half: Vector::new(0.01, 20.0, 20.0),
            },
            Pose::from_translation(Vector::new(dist + 0.01, 0.0, 0.0)),
            0,
        )],
        materials: vec![mat("wall", reflectivity)],
    };
    let out = render(&geo, &cam(), &intr(), &RenderOptions::default());
    (geo, out)
}

fn central_stats(depth: &[f32], i: &Intrinsics) -> (f64, f64, usize, usize) {
    // The central 80 x 60 pixels (near-normal incidence).
    let mut v = Vec::new();
    let mut zeros = 0;
    for y in 90..150 {
        for x in 120..200 {
            let z = depth[(y * i.width + x) as usize];
            if z > 0.0 {
                v.push(z as f64);
            } else {
                zeros += 1;
            }
        }
    }
    let n = v.len();
    let mean = v.iter().sum::<f64>() / n as f64;
    let var = v.iter().map(|z| (z - mean) * (z - mean)).sum::<f64>() / n as f64;
    (mean, var.sqrt(), n, zeros)
}

#[test]
fn noise_statistics_match_the_configuration() {
    let i = intr();
    let cfg = NoiseConfig {
        flying_prob: 0.0,
        dropout_signal: 0.0,
        ..NoiseConfig::default()
    };
    for (dist, rho) in [(1.0f32, 0.95f32), (2.0, 0.95), (1.0, 0.3)] {
        let (_, out) = wall(dist, rho);
        let depth = apply_noise(&out, &[rho], &cfg, 7, 0);
        let (mean, std, _, _) = central_stats(&depth, &i);
        // The exact depth varies slightly over the patch; compare with the noise-free patch.
        let (mean0, std0, _, _) = central_stats(&out.depth, &i);
        let expected = cfg.sigma(dist, rho) as f64;
        let measured = (std * std - std0 * std0).max(0.0).sqrt();
        assert!(
            (measured - expected).abs() / expected < 0.08,
            "d={dist} rho={rho}: sigma {measured} vs {expected}"
        );
        assert!((mean - mean0).abs() < 3e-4, "unbiased: {mean} vs {mean0}");
        // Quantised to 0.25 mm.
        assert!(depth
            .iter()
            .filter(|z| **z > 0.0)
            .all(|z| ((z / 0.00025) - (z / 0.00025).round()).abs() < 1e-2));
    }
    // The datasheet figure: 2.5 mm at 1 m on a 95 percent target.
    assert!((NoiseConfig::default().sigma(1.0, 0.95) - 0.0025).abs() < 1e-6);
    // Dropout: a black target at 1 m loses about the modelled fraction of its returns.
    let cfg = NoiseConfig {
        flying_prob: 0.0,
        ..NoiseConfig::default()
    };
    let (_, out) = wall(1.0, 0.04);
    let depth = apply_noise(&out, &[0.04], &cfg, 3, 0);
    let (_, _, valid, zeros) = central_stats(&depth, &i);
    let p = cfg.dropout_probability(1.0, 1.0, 0.04) as f64;
    let measured = zeros as f64 / (valid + zeros) as f64;
    assert!(
        (measured - p).abs() < 0.04 && p > 0.3,
        "dropout {measured} vs {p}"
    );
    // A bright target at 1 m keeps all of them; range limits hold.
    let (_, out) = wall(1.0, 0.9);
    assert!(apply_noise(&out, &[0.9], &cfg, 3, 0)
        .iter()
        .all(|z| *z > 0.0));
    let (_, out) = wall(0.2, 0.9);
    assert!(
        apply_noise(&out, &[0.9], &NoiseConfig::default(), 3, 0)
            .iter()
            .all(|z| *z == 0.0),
        "closer than the 0.25 m minimum"
    );
    assert!(
        apply_noise(&out, &[0.9], &NoiseConfig::idp3(), 3, 0)
            .iter()
            .any(|z| *z > 0.0),
        "iDP3's 0.05 m minimum sees it"
    );
}

#[test]
fn flying_pixels_appear_only_at_discontinuities() {
    let near = Primitive::new(
        PrimShape::Cuboid {
            half: Vector::new(0.05, 0.2, 0.2),
        },
        Pose::from_translation(Vector::new(1.0, 0.0, 0.0)),
        0,
    );
    let far = Primitive::new(
        PrimShape::Cuboid {
            half: Vector::new(0.05, 5.0, 5.0),
        },
        Pose::from_translation(Vector::new(2.0, 0.0, 0.0)),
        0,
    );
    let geo = SceneGeometry {
        prims: vec![near, far],
        materials: vec![mat("m", 0.9)],
    };
    let i = intr();
    let out = render(&geo, &cam(), &i, &RenderOptions::default());
    let cfg = NoiseConfig {
        sigma_1m: 0.0,
        dropout_signal: 0.0,
        depth_unit: 0.0,
        flying_prob: 1.0,
        ..NoiseConfig::default()
    };
    let depth = apply_noise(&out, &[0.9], &cfg, 1, 0);
    let mut mixed = 0;
    for (k, (z, z0)) in depth.iter().zip(&out.depth).enumerate() {
        if (z - z0).abs() > 1e-6 {
            mixed += 1;
            let (u, v) = (k as u32 % i.width, k as u32 / i.width);
            // Every changed pixel lies between the two surfaces and next to the silhouette.
            assert!(*z > 0.94 && *z < 1.96, "{z}");
            let neighbours = [
                (u + 1, v),
                (u.wrapping_sub(1), v),
                (u, v + 1),
                (u, v.wrapping_sub(1)),
            ];
            assert!(neighbours.iter().any(|&(a, b)| a < i.width
                && b < i.height
                && (out.depth[(b * i.width + a) as usize] - z0).abs() > 0.5));
        }
    }
    assert!(mixed > 100, "{mixed} flying pixels");
}

#[test]
fn zero_noise_is_exact() {
    let (_, out) = wall(1.3, 0.5);
    let depth = apply_noise(&out, &[0.5], &NoiseConfig::zero(), 9, 0);
    assert_eq!(depth, out.depth);
}

#[test]
fn voxel_grid_keeps_the_first_point_per_voxel_in_key_order() {
    let mut rng = Rng::new(5);
    let pts: Vec<Point> = (0..5000)
        .map(|k| {
            [
                rng.range(-0.05, 0.05) as f32,
                rng.range(-0.05, 0.05) as f32,
                rng.range(0.2, 0.25) as f32,
                k as f32,
                0.0,
                0.0,
            ]
        })
        .collect();
    let vox = voxel_grid_first(&pts, VOXEL);
    let keys: Vec<i64> = vox.iter().map(|p| voxel_key(p, VOXEL)).collect();
    assert!(
        keys.windows(2).all(|w| w[0] < w[1]),
        "ascending, one point per voxel"
    );
    let mut all: Vec<i64> = pts.iter().map(|p| voxel_key(p, VOXEL)).collect();
    all.sort();
    all.dedup();
    assert_eq!(keys, all, "every occupied voxel is represented");
    for p in &vox {
        let k = voxel_key(p, VOXEL);
        let first = pts.iter().position(|q| voxel_key(q, VOXEL) == k).unwrap();
        assert_eq!(p[3] as usize, first, "the first point of its voxel");
    }
    // The unordered variant finds the same points.
    let mut a: Vec<usize> = voxel_grid_first_unordered(&pts, VOXEL)
        .iter()
        .map(|p| p[3] as usize)
        .collect();
    let mut b: Vec<usize> = vox.iter().map(|p| p[3] as usize).collect();
    a.sort();
    b.sort();
    assert_eq!(a, b);
    // Also when the points spread too far for the dense grid (the hash-set path).
    let mut spread = pts.clone();
    spread.push([400.0, -300.0, 900.0, 5000.0, 0.0, 0.0]);
    let mut a: Vec<usize> = voxel_grid_first_unordered(&spread, VOXEL)
        .iter()
        .map(|p| p[3] as usize)
        .collect();
    let mut b: Vec<usize> = voxel_grid_first(&spread, VOXEL)
        .iter()
        .map(|p| p[3] as usize)
        .collect();
    a.sort();
    b.sort();
    assert_eq!(a, b);
    // iDP3's key formula.
    assert_eq!(
        voxel_key(&[0.0126, -0.0051, 0.5, 0.0, 0.0, 0.0], 0.005),
        2 + (-2) * 10_000 + 100 * 100_000_000
    );
}

/// The fused egocentric pipeline against its stages in a row, bit for bit and in order: on a
/// rendered lab frame, on random depth images whose width is no multiple of the lane width (with
/// zeros, NaN, negative and far depths, depths at the crop's bounds, with and without colour),
/// on intrinsics so extreme that the voxel box is too large for the grid, and twice in a row on
/// one thread (the reused grid must be clear again).
#[test]
fn the_fused_voxel_pipeline_is_the_stages_in_a_row() {
    let bits = |pts: &[Point]| pts.iter().map(|p| p.map(f32::to_bits)).collect::<Vec<_>>();
    let stages = |depth: &[f32], color: Option<&[[u8; 3]]>, i: &Intrinsics| {
        voxel_grid_first_unordered(&depth_to_camera_points(depth, color, i), VOXEL)
    };
    let check = |depth: &[f32], color: Option<&[[u8; 3]]>, i: &Intrinsics, what: &str| {
        let (fused, reference) = (
            camera_voxel_points(depth, color, i, VOXEL),
            stages(depth, color, i),
        );
        assert_eq!(bits(&fused), bits(&reference), "{what}");
        fused.len()
    };
    let (_, sim) = lab();
    let mut cam = SimCamera::egocentric(&sim, L515Mode::Qvga, NoiseConfig::idp3(), 1).unwrap();
    let f = cam.capture(&sim);
    let n = check(&f.depth, Some(&f.color), &f.intrinsics, "lab frame");
    assert!(n > 5_000, "the lab frame keeps {n} voxels");
    check(&f.depth, None, &f.intrinsics, "lab frame without colour");

    let mut rng = Rng::new(3);
    for (w, h) in [(37u32, 23u32), (8, 5), (1, 9), (64, 48)] {
        let i = Intrinsics::from_fov(w, h, 70.0, 55.0);
        let depth: Vec<f32> = (0..w * h)
            .map(|_| match rng.below(10) {
                0 => 0.0,
                1 => f32::NAN,
                2 => -0.3,
                3 => 2.5,
                4 => CROP_NEAR,
                5 => CROP_FAR,
                _ => 0.1 + 0.9 * rng.uniform() as f32,
            })
            .collect();
        let color: Vec<[u8; 3]> = (0..w * h)
            .map(|k| [k as u8, (k / 7) as u8, 255 - k as u8])
            .collect();
        check(&depth, Some(&color), &i, &format!("random {w} x {h}"));
        check(
            &depth,
            None,
            &i,
            &format!("random {w} x {h} without colour"),
        );
    }
    // A focal length of a thousandth of a pixel: the box exceeds any dense grid.
    let i = Intrinsics {
        fx: 1e-3,
        fy: 1e-3,
        ..Intrinsics::from_fov(16, 8, 70.0, 55.0)
    };
    let depth: Vec<f32> = (0..128).map(|k| 0.2 + 0.005 * k as f32).collect();
    check(&depth, None, &i, "extreme intrinsics");
}

#[test]
fn uniform_sampling_pads_and_draws_with_replacement() {
    let pts: Vec<Point> = (0..100)
        .map(|k| [1.0 + k as f32, 0.0, 0.5, 0.0, 0.0, 0.0])
        .collect();
    let mut rng = Rng::new(1);
    let short = sample_uniform(&pts, 150, &mut rng);
    assert_eq!(short.len(), 150);
    assert_eq!(
        short.iter().filter(|p| p[0] == 0.0).count(),
        50,
        "zero-padded"
    );
    let mut xs: Vec<f32> = short.iter().map(|p| p[0]).filter(|x| *x > 0.0).collect();
    xs.sort_by(|a, b| a.total_cmp(b));
    assert_eq!(xs.len(), 100, "every point kept once when short");
    assert!(
        short[..100].iter().any(|p| p[0] == 0.0),
        "shuffled after padding"
    );
    let long = sample_uniform(&pts, 64, &mut rng);
    assert_eq!(long.len(), 64);
    assert!(
        long.iter().all(|p| p[0] >= 1.0),
        "drawn from the input, no padding"
    );
    let distinct: std::collections::HashSet<u32> = long.iter().map(|p| p[0].to_bits()).collect();
    assert!(
        distinct.len() < 64,
        "with replacement: 64 draws from 100 repeat some point"
    );
    let (mut r1, mut r2) = (Rng::new(9), Rng::new(9));
    assert_eq!(
        sample_uniform(&pts, 64, &mut r1),
        sample_uniform(&pts, 64, &mut r2)
    );
}

#[test]
fn farthest_point_sampling_is_well_spread() {
    let mut rng = Rng::new(2);
    let pts: Vec<Point> = (0..4000)
        .map(|_| {
            [
                rng.range(0.0, 1.0) as f32,
                rng.range(0.0, 1.0) as f32,
                rng.range(0.0, 0.1) as f32,
                0.0,
                0.0,
                0.0,
            ]
        })
        .collect();
    let fps = farthest_point_sample(&pts, 64);
    assert_eq!(fps.len(), 64);
    assert_eq!(fps[0], pts[0]);
    let min_dist = |s: &[Point]| {
        let mut m = f32::MAX;
        for a in 0..s.len() {
            for b in a + 1..s.len() {
                let d = ((s[a][0] - s[b][0]).powi(2)
                    + (s[a][1] - s[b][1]).powi(2)
                    + (s[a][2] - s[b][2]).powi(2))
                .sqrt();
                m = m.min(d);
            }
        }
        m
    };
    let random: Vec<Point> = pts[..64].to_vec();
    assert!(
        min_dist(&fps) > 2.0 * min_dist(&random),
        "{} vs {}",
        min_dist(&fps),
        min_dist(&random)
    );
    // Covering: every input point is within the greedy covering radius of the sample.
    let cover = pts
        .iter()
        .map(|p| {
            fps.iter()
                .map(|q| ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)).sqrt())
                .fold(f32::MAX, f32::min)
        })
        .fold(0.0f32, f32::max);
    assert!(cover < 0.12, "covering radius {cover}");
    assert_eq!(
        farthest_point_sample(&pts[..10], 16).len(),
        16,
        "padded when short"
    );
}

fn lab() -> (Scene, Simulator) {
    let scene = Scene::lab();
    let mut sim = Simulator::new(
        &scene,
        &scene.sample(0),
        RobotModel::default_gr1().unwrap(),
        SimConfig::default(),
    )
    .unwrap();
    sim.advance(0.3).unwrap();
    (scene, sim)
}

#[test]
fn camera_and_world_frame_clouds_agree_under_the_camera_pose() {
    let (scene, sim) = lab();
    let mut cam = SimCamera::egocentric(&sim, L515Mode::Qvga, NoiseConfig::zero(), 0).unwrap();
    let f = cam.capture(&sim);
    let mut cam_pts = back_project(&f.depth, Some(&f.color), &f.intrinsics);
    cam_pts.retain(|p| p[2] > 0.0);
    let mut world = cam_pts.clone();
    transform_points(&mut world, &f.pose);
    let inv = f.pose.inverse();
    for (a, b) in cam_pts.iter().zip(&world).step_by(97) {
        let back = inv.transform_point(Vector::new(b[0], b[1], b[2]));
        assert!((back - Vector::new(a[0], a[1], a[2])).length() < 1e-4);
    }
    // The table top in the world frame is at the scene's table height.
    let table = f.labels.iter().position(|l| l == "table").unwrap() as u16;
    let mut heights = Vec::new();
    for (k, z) in f.depth.iter().enumerate() {
        if *z > 0.0 && f.label[k] == table {
            let (u, v) = (
                (k % f.intrinsics.width as usize) as u32,
                (k / f.intrinsics.width as usize) as u32,
            );
            let p = f.pose.transform_point(f.intrinsics.ray_dir(u, v) * *z);
            heights.push(p.z);
        }
    }
    assert!(heights.len() > 1000);
    assert!(
        heights
            .iter()
            .all(|h| (h - scene.table.height as f32).abs() < 2e-3),
        "table points at the table height"
    );
    let wc = world_cloud(
        &f.depth,
        Some(&f.color),
        &f.intrinsics,
        &f.pose,
        idp3::sensor::snapshot::workspace_box(&scene),
        1024,
    );
    assert_eq!(wc.len(), 1024);
}

#[test]
fn the_egocentric_camera_moves_with_head_and_waist_joints() {
    let (_, mut sim) = lab();
    let cam = SimCamera::egocentric(&sim, L515Mode::Qvga, NoiseConfig::zero(), 0).unwrap();
    let p0 = cam.pose(&sim);
    let layout = sim.layout().clone();
    let mut t = sim.channel_positions();
    t[layout.index_of("head_yaw").unwrap()] += 0.3;
    t[layout.index_of("waist_pitch").unwrap()] += 0.2;
    sim.command(&t, 0.5).unwrap();
    sim.advance(1.5).unwrap();
    let p1 = cam.pose(&sim);
    let angle = (p0.rotation.inverse() * p1.rotation).to_axis_angle().1;
    assert!(angle > 0.3, "the camera turned {angle} rad");
    assert!(
        (p1.translation - p0.translation).length() > 0.05,
        "the waist moved the head"
    );
}

#[test]
fn the_robot_sees_its_own_hands_and_the_cup() {
    let (_, sim) = lab();
    let mut cam = SimCamera::egocentric(&sim, L515Mode::Qvga, NoiseConfig::zero(), 0).unwrap();
    let f = cam.capture(&sim);
    let seen: std::collections::HashSet<&str> = f
        .label
        .iter()
        .filter(|l| **l != NO_HIT)
        .map(|l| f.labels[*l as usize].as_str())
        .collect();
    assert!(seen.contains("cup") && seen.contains("table"), "{seen:?}");
    assert!(
        seen.iter()
            .any(|l| l.starts_with("R_") || l.starts_with("right_")),
        "own right hand visible: {seen:?}"
    );
    let mut rng = Rng::new(0);
    let cloud = egocentric_cloud(&f.depth, Some(&f.color), &f.intrinsics, 4096, &mut rng);
    assert_eq!(cloud.len(), 4096);
    assert!(cloud
        .iter()
        .all(|p| p[2] == 0.0 || (p[2] > CROP_NEAR && p[2] < CROP_FAR)));
}

#[test]
fn the_same_seed_gives_the_same_cloud() {
    let (_, sim) = lab();
    let cloud = |seed: u64| {
        let mut cam =
            SimCamera::egocentric(&sim, L515Mode::Qvga, NoiseConfig::idp3(), seed).unwrap();
        let f = cam.capture(&sim);
        let mut rng = Rng::new(seed);
        egocentric_cloud(&f.depth, Some(&f.color), &f.intrinsics, 4096, &mut rng)
    };
    let a = cloud(4);
    assert_eq!(
        a.iter().map(|p| p.map(f32::to_bits)).collect::<Vec<_>>(),
        cloud(4)
            .iter()
            .map(|p| p.map(f32::to_bits))
            .collect::<Vec<_>>()
    );
    assert_ne!(a, cloud(5));
}

#[test]
fn a_depth_limit_keeps_every_return_below_it() {
    let (_, sim) = lab();
    let frame = |limit: Option<f32>| {
        let mut cam =
            SimCamera::egocentric(&sim, L515Mode::Qvga, NoiseConfig::default(), 3).unwrap();
        if let Some(l) = limit {
            cam = cam.with_depth_limit(l);
        }
        cam.capture(&sim)
    };
    let (full, limited) = (frame(None), frame(Some(CROP_FAR)));
    let mut skipped = 0;
    for (a, b) in full.depth.iter().zip(&limited.depth) {
        if *a < CROP_FAR {
            assert_eq!(a.to_bits(), b.to_bits(), "a return below the limit changed");
        } else if *b == 0.0 {
            skipped += 1;
        } else {
            assert_eq!(a.to_bits(), b.to_bits());
        }
    }
    assert!(
        skipped > 1000,
        "only {skipped} returns beyond the limit skipped"
    );
    let cloud = |f: &idp3::sensor::DepthFrame| {
        let mut rng = Rng::new(3);
        egocentric_cloud(&f.depth, Some(&f.color), &f.intrinsics, 4096, &mut rng)
            .iter()
            .map(|p| p.map(f32::to_bits))
            .collect::<Vec<_>>()
    };
    assert_eq!(cloud(&full), cloud(&limited));
}

#[test]
fn cameras_are_read_through_the_hal() {
    use idp3::hardware::{DepthCamera, SafetyConfig, SafetyLayer, SimBackend};
    let (scene, sim) = lab();
    let ego = SimCamera::egocentric(&sim, L515Mode::Qvga, NoiseConfig::idp3(), 1).unwrap();
    let third = SimCamera::third_person(&scene, L515Mode::Qvga, NoiseConfig::idp3(), 1).unwrap();
    let mut backend = SafetyLayer::new(
        SimBackend::new(sim).with_camera(ego).with_camera(third),
        &SafetyConfig::default(),
    )
    .unwrap();
    assert_eq!(
        backend.camera_names(),
        vec!["ego".to_string(), "third_person".to_string()]
    );
    let f = backend.capture("ego").unwrap();
    assert_eq!(f.depth.len(), 320 * 240);
    assert!(f.depth.iter().filter(|z| **z > 0.0).count() > 10_000);
    let e = backend.capture("wrist").unwrap_err().to_string();
    assert!(e.contains("wrist") && e.contains("ego"), "{e}");
}
