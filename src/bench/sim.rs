//! The reaching run behind `idp3 sim`, and `idp3 bench sim`: Rapier on the lab scene with the robot
//! moving, optionally against MuJoCo on the same URDF and joint-target sequence.

use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use serde::Serialize;

use crate::control::ReachingTrajectory;
use crate::hardware::{ControlLoop, SafetyConfig, SafetyLayer, SimBackend};
use crate::live::{LiveFeed, LiveView};
use crate::record::encode::FrameEncoder;
use crate::record::FrameRecord;
use crate::robot::{JointKind, RobotModel};
use crate::rollout::world_poses;
use crate::scene::Scene;
use crate::sim::{joint_targets_from_channels, SimConfig, SimError, Simulator};

use super::{median, peer_f64, peer_unavailable, BenchError, PeerDir};

/// The MuJoCo peer, embedded so the benchmark works from any directory.
pub const MUJOCO_PEER: &str = include_str!("../../bench/mujoco_peer.py");

/// Tracking is pooled from this time on, after the start transient.
pub const TRACKING_FROM_S: f64 = 1.0;

#[derive(Clone, Debug, Serialize)]
pub struct SimReport {
    pub scene: String,
    pub seed: u64,
    pub sim_seconds: f64,
    pub wall_seconds: f64,
    pub realtime_factor: f64,
    pub physics_step_s: f64,
    pub steps: u64,
    pub steps_per_s: f64,
    pub control_period_s: f64,
    pub solver_iterations: usize,
    /// Mean active contact pairs, sampled once per control tick.
    pub mean_contacts: f64,
    /// Of those, pairs that involve a robot link (zero on a contact-free trajectory).
    pub mean_robot_contacts: f64,
    /// RMS joint tracking error of the 14 arm joints against the servo reference, t >= 1 s.
    pub tracking_rms_rad: f64,
    pub tracking_worst_joint: String,
    pub tracking_worst_rms_rad: f64,
    /// RMS tracking of the 24 hand joints (6 actuated and 6 coupled per hand).
    pub hand_tracking_rms_rad: f64,
    /// RMS tracking of the waist and head joints.
    pub trunk_tracking_rms_rad: f64,
    /// How far each loose object moved from where it started (m).
    pub object_displacement_m: Vec<(String, f64)>,
    pub safety_events: usize,
}

/// What the MuJoCo peer needs to replay the run.
pub struct PeerTrace {
    pub joints: Vec<usize>,
    /// Servo gains (kp, kd) per joint, as the simulator uses them.
    pub gains: Vec<(f32, f32)>,
    pub q0: Vec<f32>,
    pub targets: Vec<Vec<f32>>,
}

/// Runs the contact-free reaching trajectory for `seconds` on `scene`. With `live`, each tick's
/// joint states and targets (the servoed joints by URDF name), poses and link frames go to the
/// live view while a client listens.
pub fn reaching_run(
    scene: &Scene,
    model: RobotModel,
    config: SimConfig,
    seed: u64,
    seconds: f64,
    live: Option<&Arc<LiveView>>,
    mut progress: impl FnMut(u64, u64),
) -> Result<(SimReport, PeerTrace), SimError> {
    let instance = scene.sample(seed);
    let sim = Simulator::new(scene, &instance, model, config.clone())?;
    let layout = sim.layout().clone();
    let start_objects: Vec<_> = (0..sim.objects().len())
        .map(|i| sim.object_pose(i).translation)
        .collect();
    let model = sim.model().clone();
    let servoed: Vec<usize> = (0..model.joints.len())
        .filter(|&j| model.joints[j].kind == JointKind::Revolute)
        .collect();
    let q0: Vec<f32> = servoed.iter().map(|&j| sim.joint_positions()[j]).collect();
    let gains: Vec<(f32, f32)> = servoed
        .iter()
        .map(|&j| sim.joint_gains(j).unwrap_or((0.0, 0.0)))
        .collect();
    let period = config.control_period;
    let mut backend = SafetyLayer::new(
        SimBackend::new(sim),
        &SafetyConfig {
            period,
            ..SafetyConfig::default()
        },
    )
    .map_err(|e| SimError::Model(e.to_string()))?;
    let mut controller = ReachingTrajectory::new(layout.clone(), seed, period);
    let ticks = (seconds / period).round() as u64;
    let loop_ = ControlLoop::new(period);
    let mut targets = Vec::with_capacity(ticks as usize);
    let warmup_ticks = (TRACKING_FROM_S / period).round() as u64;

    // The first second is a warm-up outside the statistics.
    let wall = Instant::now();
    let err = |e: crate::hardware::HalError| SimError::Model(e.to_string());
    let start = loop_.begin(&mut backend, &mut controller).map_err(err)?;
    let names: Vec<String> = servoed
        .iter()
        .map(|&j| model.joints[j].name.clone())
        .collect();
    let live =
        live.map(|v| LiveFeed::new(v.clone(), FrameEncoder::new(names.clone(), names, "ego")));
    for tick in 0..ticks {
        let mut record = |r: &crate::hardware::TickRecord<'_>| {
            let q = joint_targets_from_channels(&model, &layout, r.sent);
            targets.push(servoed.iter().map(|&j| q[j]).collect::<Vec<f32>>());
        };
        loop_
            .tick(&mut backend, &mut controller, start, tick, &mut record)
            .map_err(err)?;
        if let Some(live) = live.as_ref().filter(|l| l.wants_frames()) {
            let sim = &backend.inner().sim;
            let frame = FrameRecord {
                state: servoed.iter().map(|&j| sim.joint_positions()[j]).collect(),
                action: targets.last().cloned().unwrap_or_default(),
                poses: world_poses(sim, &[]),
                ..FrameRecord::empty(tick, sim.time())
            };
            live.send(&frame, Some(sim));
        }
        if tick + 1 == warmup_ticks {
            backend.inner_mut().sim.reset_stats();
        }
        progress(tick + 1, ticks);
    }
    let wall_seconds = wall.elapsed().as_secs_f64();
    let events = backend.events().len();
    let sim = &backend.inner().sim;
    let arm: Vec<usize> = servoed
        .iter()
        .copied()
        .filter(|&j| is_arm_joint(&model.joints[j].name))
        .collect();
    let hand: Vec<usize> = servoed
        .iter()
        .copied()
        .filter(|&j| is_hand_joint(&model.joints[j].name))
        .collect();
    let trunk: Vec<usize> = servoed
        .iter()
        .copied()
        .filter(|&j| !is_arm_joint(&model.joints[j].name) && !is_hand_joint(&model.joints[j].name))
        .collect();
    let tr = sim.tracking();
    let (worst, worst_rms) = arm
        .iter()
        .map(|&j| (j, tr.joint_rms(j)))
        .fold((0, -1.0), |a, b| if b.1 > a.1 { b } else { a });
    let (mean_contacts, mean_robot_contacts) = sim.mean_contacts();
    let sim_seconds = sim.time();
    let report = SimReport {
        scene: scene.name.clone(),
        seed,
        sim_seconds,
        wall_seconds,
        realtime_factor: sim_seconds / wall_seconds.max(1e-9),
        physics_step_s: sim.dt(),
        steps: sim.steps(),
        steps_per_s: sim.steps() as f64 / wall_seconds.max(1e-9),
        control_period_s: period,
        solver_iterations: config.solver_iterations,
        mean_contacts,
        mean_robot_contacts,
        tracking_rms_rad: tr.rms(&arm),
        tracking_worst_joint: model.joints[worst].name.clone(),
        tracking_worst_rms_rad: worst_rms.max(0.0),
        hand_tracking_rms_rad: tr.rms(&hand),
        trunk_tracking_rms_rad: tr.rms(&trunk),
        object_displacement_m: sim
            .objects()
            .iter()
            .enumerate()
            .map(|(i, o)| {
                (
                    o.name.clone(),
                    (sim.object_pose(i).translation - start_objects[i]).length() as f64,
                )
            })
            .collect(),
        safety_events: events,
    };
    Ok((
        report,
        PeerTrace {
            joints: servoed,
            gains,
            q0,
            targets,
        },
    ))
}

/// A 7-joint arm joint (not a hand joint).
pub fn is_arm_joint(name: &str) -> bool {
    (name.starts_with("left_") || name.starts_with("right_"))
        && (name.contains("shoulder") || name.contains("elbow") || name.contains("wrist"))
}

pub fn is_hand_joint(name: &str) -> bool {
    name.starts_with("L_") || name.starts_with("R_")
}

/// Runs the MuJoCo peer on the same model and targets. `Ok(None)` when Python or MuJoCo is missing.
pub fn run_mujoco_peer(
    scene: &Scene,
    model: &RobotModel,
    urdf_path: &Path,
    trace: &PeerTrace,
    config: &SimConfig,
    dt: f64,
    work_dir: &Path,
) -> Result<Option<serde_json::Value>, String> {
    let seconds = trace.targets.len() as f64 * config.control_period;
    let instance = scene.sample(0);
    let table = &scene.table;
    let objects: Vec<serde_json::Value> = scene
        .objects
        .iter()
        .zip(&instance.object_poses)
        .filter_map(|(o, (p, _))| match o.shape {
            crate::scene::Shape::Cup { radius, height, .. } | crate::scene::Shape::Mug { radius, height, .. } | crate::scene::Shape::Bowl { radius, height, .. } => {
                Some(serde_json::json!({"name": o.name, "pos": [p[0], p[1], p[2] + height / 2.0], "radius": radius, "half_height": height / 2.0, "mass": o.mass}))
            }
            _ => None,
        })
        .collect();
    let joints: Vec<serde_json::Value> = trace
        .joints
        .iter()
        .zip(&trace.q0)
        .zip(&trace.gains)
        .map(|((&j, q0), &(kp, kd))| {
            let effort = model.joints[j].limits.map(|l| l.effort).unwrap_or(0.0);
            serde_json::json!({"name": model.joints[j].name, "kp": kp, "kd": kd, "effort": effort, "q0": q0})
        })
        .collect();
    let tracked: Vec<&str> = trace
        .joints
        .iter()
        .map(|&j| model.joints[j].name.as_str())
        .filter(|n| is_arm_joint(n))
        .collect();
    let spec = serde_json::json!({
        "urdf": urdf_path,
        "dt": dt,
        "control_dt": config.control_period,
        "seconds": seconds,
        "cart": {"x": instance.cart_x, "y": instance.cart_y, "yaw": instance.cart_yaw, "lift": instance.lift},
        "scene": {"friction": table.friction, "table": {"center": [table.position[0], table.position[1], table.height - table.size[2] / 2.0], "half_extents": [table.size[0] / 2.0, table.size[1] / 2.0, table.size[2] / 2.0]}, "objects": objects},
        "joints": joints,
        "targets": trace.targets,
        "tracked": tracked,
        "rms_from": TRACKING_FROM_S,
    });
    std::fs::create_dir_all(work_dir)
        .map_err(|e| format!("cannot create {}: {e}", work_dir.display()))?;
    let spec_path = work_dir.join("mujoco_spec.json");
    let script = work_dir.join("mujoco_peer.py");
    std::fs::write(
        &spec_path,
        serde_json::to_vec(&spec).map_err(|e| e.to_string())?,
    )
    .map_err(|e| format!("cannot write {}: {e}", spec_path.display()))?;
    std::fs::write(&script, MUJOCO_PEER)
        .map_err(|e| format!("cannot write {}: {e}", script.display()))?;
    super::run_python_peer(
        &script,
        &["--spec".as_ref(), spec_path.as_os_str()],
        "MuJoCo",
    )
}

/// Whether a peer result shows a diverged simulation (non-finite or radian-scale tracking error).
pub fn peer_diverged(v: &serde_json::Value) -> bool {
    !matches!(v.get("tracking_rms_rad").and_then(|x| x.as_f64()), Some(e) if e.is_finite() && e < 0.5)
}

/// `idp3 bench sim`: `reps` reaching runs of `seconds` on `scene` (the median speed is reported)
/// and, with `peer`, MuJoCo on the same URDF, scene and joint targets: at the same step first,
/// then at half the step while it diverges with these servo gains (three tries).
/// `log` hears what is running.
pub fn benchmark(
    scene: &Scene,
    model: &RobotModel,
    config: &SimConfig,
    reps: usize,
    seconds: f64,
    peer: bool,
    mut log: impl FnMut(&str),
) -> Result<serde_json::Value, BenchError> {
    let reps = reps.max(1);
    let mut reports = Vec::new();
    let mut trace = None;
    for rep in 0..reps {
        log(&format!("rapier repetition {}/{reps}", rep + 1));
        let (r, t) = reaching_run(
            scene,
            model.clone(),
            config.clone(),
            0,
            seconds,
            None,
            |_, _| {},
        )?;
        reports.push(r);
        trace = Some(t);
    }
    let (Some(trace), Some(last)) = (trace, reports.last().cloned()) else {
        unreachable!("at least one repetition ran");
    };
    let steps_per_s = median(reports.iter().map(|r| r.steps_per_s).collect());
    let mut out = serde_json::json!({
        "benchmark": "sim",
        "scene": scene.name,
        "physics_step_s": last.physics_step_s,
        "mass_matrix_period": config.mass_matrix_period,
        "sim_seconds": last.sim_seconds,
        "reps": reps,
        "steps_per_s": steps_per_s,
        "steps_per_s_all": reports.iter().map(|r| r.steps_per_s).collect::<Vec<_>>(),
        "realtime_factor": steps_per_s * last.physics_step_s,
        "tracking_rms_rad": last.tracking_rms_rad,
        "tracking_worst_joint": last.tracking_worst_joint,
        "hand_tracking_rms_rad": last.hand_tracking_rms_rad,
        "mean_contacts": last.mean_contacts,
        "mean_robot_contacts": last.mean_robot_contacts,
    });
    if !peer {
        return Ok(out);
    }
    let dir = PeerDir::new("sim")?;
    let urdf_path = match &scene.robot {
        Some(p) => p.canonicalize().map_err(|source| BenchError::Io {
            path: p.clone(),
            source,
        })?,
        None => {
            let p = dir.path().join("gr1t2_cart.urdf");
            std::fs::write(&p, crate::robot::model::DEFAULT_URDF).map_err(|source| {
                BenchError::Io {
                    path: p.clone(),
                    source,
                }
            })?;
            p
        }
    };
    log("running the MuJoCo peer");
    let mut dt = config.dt();
    let mut diverged_at = Vec::new();
    const TRIES: usize = 3;
    let mut result = Err("MuJoCo diverged at every step tried".to_string());
    for _ in 0..TRIES {
        match run_mujoco_peer(scene, model, &urdf_path, &trace, config, dt, dir.path()) {
            Ok(Some(v)) if peer_diverged(&v) => {
                diverged_at.push(dt);
                dt /= 2.0;
            }
            Ok(Some(v)) => {
                result = Ok(v);
                break;
            }
            Ok(None) => {
                result = Err(
                    "python3 with the mujoco package was not found (pip install mujoco)".into(),
                );
                break;
            }
            Err(e) => {
                result = Err(e);
                break;
            }
        }
    }
    out["mujoco_diverged_at_dt_s"] = serde_json::json!(diverged_at);
    match result {
        Ok(v) => {
            let mj = peer_f64(&v, "mujoco_steps_per_s");
            let mj_rtf = mj * dt;
            out["mujoco_dt_s"] = serde_json::json!(dt);
            out["mujoco_steps_per_s"] = serde_json::json!(mj);
            out["mujoco_realtime_factor"] = serde_json::json!(mj_rtf);
            // Steps per second compare only at the same step; real-time factors always.
            out["mujoco_ratio"] = if diverged_at.is_empty() {
                serde_json::json!(steps_per_s / mj)
            } else {
                serde_json::Value::Null
            };
            out["mujoco_realtime_ratio"] =
                serde_json::json!(steps_per_s * last.physics_step_s / mj_rtf);
            out["mujoco_tracking_rms_rad"] = v.get("tracking_rms_rad").cloned().unwrap_or_default();
            out["mujoco"] = v;
        }
        Err(reason) if diverged_at.len() == TRIES => {
            out["mujoco"] =
                serde_json::json!({"available": true, "diverged": true, "reason": reason})
        }
        Err(reason) => out["mujoco"] = peer_unavailable(&reason),
    }
    Ok(out)
}
