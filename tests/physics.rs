//! The simulator: limits, tracking, resting contact, determinism, the cart's lift.

use idp3::bench::sim::reaching_run;
use idp3::hardware::{
    ControlLoop, Controller, ControllerError, JointState, SafetyConfig, SafetyEvent, SafetyLayer,
    SimBackend,
};
use idp3::robot::{JointLayout, RobotModel};
use idp3::scene::Scene;
use idp3::sim::{initial_pose, SimConfig, Simulator};

fn lab_sim(seed: u64) -> Simulator {
    lab_sim_with(seed, SimConfig::default())
}

fn lab_sim_with(seed: u64, config: SimConfig) -> Simulator {
    let scene = Scene::lab();
    Simulator::new(
        &scene,
        &scene.sample(seed),
        RobotModel::default_gr1().unwrap(),
        config,
    )
    .unwrap()
}

#[test]
fn every_link_with_geometry_has_a_collider() {
    let sim = lab_sim(0);
    let m = sim.model();
    let mut per_link = vec![0usize; m.links.len()];
    for (h, _) in sim.world_colliders() {
        if let Some(l) = sim.collider_link(h) {
            per_link[l] += 1;
        }
    }
    for (l, link) in m.links.iter().enumerate() {
        assert_eq!(per_link[l], link.shapes.len(), "link {}", link.name);
    }
    assert!(m.links.iter().filter(|l| !l.shapes.is_empty()).count() >= 40);
}

#[test]
fn reaching_tracks_within_bounds_without_contact() {
    let scene = Scene::lab();
    let (r, _) = reaching_run(
        &scene,
        RobotModel::default_gr1().unwrap(),
        SimConfig::default(),
        1,
        4.0,
        None,
        |_, _| {},
    )
    .unwrap();
    assert!(
        r.tracking_rms_rad < 0.02,
        "arm tracking {}",
        r.tracking_rms_rad
    );
    assert!(
        r.hand_tracking_rms_rad < 0.02,
        "hand tracking {}",
        r.hand_tracking_rms_rad
    );
    assert!(
        r.trunk_tracking_rms_rad < 0.02,
        "trunk tracking {}",
        r.trunk_tracking_rms_rad
    );
    assert_eq!(
        r.mean_robot_contacts, 0.0,
        "the reaching trajectory touches nothing"
    );
    assert_eq!(r.safety_events, 0);
}

/// Holds one channel at a fixed target, the rest at the initial pose.
struct Hold {
    target: Vec<f32>,
}

impl Controller for Hold {
    fn reset(&mut self, _state: &JointState) {}
    fn act(
        &mut self,
        _tick: u64,
        _time: f64,
        _state: &JointState,
    ) -> Result<Vec<f32>, ControllerError> {
        Ok(self.target.clone())
    }
}

#[test]
fn joint_limits_hold_under_commands_beyond_them() {
    let mut sim = lab_sim(0);
    let m = sim.model().clone();
    let elbow = m.require_joint("right_elbow_pitch_joint").unwrap();
    let roll = m.require_joint("left_shoulder_roll_joint").unwrap();
    let head = m.require_joint("head_yaw_joint").unwrap();
    let (elbow_lo, roll_hi, head_hi) = (
        m.joints[elbow].limits.unwrap().lower,
        m.joints[roll].limits.unwrap().upper,
        m.joints[head].limits.unwrap().upper,
    );
    // Physics level: raw targets far past the limits, no safety layer.
    let mut q = sim.joint_reference();
    q[elbow] = -3.5;
    q[roll] = 3.5;
    q[head] = 3.5;
    sim.command_joints(q, 0.5);
    let mut worst = 0.0f32;
    for _ in 0..1500 {
        sim.step().unwrap();
        let qs = sim.joint_positions();
        worst = worst
            .max(elbow_lo - qs[elbow])
            .max(qs[roll] - roll_hi)
            .max(qs[head] - head_hi);
    }
    assert!(worst < 0.01, "limit overshoot {worst} rad");
    let qs = sim.joint_positions();
    assert!(
        qs[elbow] < elbow_lo + 0.05,
        "the elbow was driven to its limit: {}",
        qs[elbow]
    );

    // HAL level: the safety layer clamps what it sends and records it.
    let sim = lab_sim(0);
    let layout = sim.layout().clone();
    let mut target = sim.channel_positions();
    target[layout.index_of("right_elbow_pitch").unwrap()] = -3.5;
    let mut backend = SafetyLayer::new(SimBackend::new(sim), &SafetyConfig::default()).unwrap();
    let mut sent = Vec::new();
    ControlLoop::default()
        .run(&mut backend, &mut Hold { target }, 60, |r| {
            sent.push(r.sent[16])
        })
        .unwrap();
    assert!(
        sent.iter().all(|v| *v >= elbow_lo),
        "never commanded beyond the limit"
    );
    assert!((sent.last().unwrap() - elbow_lo).abs() < 1e-6);
    assert!(backend.events().iter().any(|e| matches!(e, SafetyEvent::PositionClamped { channel, .. } if channel == "right_elbow_pitch")));
    // The per-tick step limit: the first ticks move at most one tick's worth of the speed limit.
    let max_step = layout.channels()[16].max_speed / 15.0;
    assert!(sent
        .windows(2)
        .all(|w| (w[1] - w[0]).abs() <= max_step + 1e-5));
}

#[test]
fn non_finite_targets_are_rejected_by_name() {
    let sim = lab_sim(0);
    let mut target = sim.channel_positions();
    target[9] = f32::NAN;
    let mut backend = SafetyLayer::new(SimBackend::new(sim), &SafetyConfig::default()).unwrap();
    let err = ControlLoop::default()
        .run(&mut backend, &mut Hold { target }, 3, |_| {})
        .unwrap_err();
    assert!(
        err.to_string().contains("left_elbow_pitch") && err.to_string().contains("NaN"),
        "{err}"
    );
    // Directly at the simulator too.
    let mut sim = lab_sim(0);
    let mut t = sim.channel_positions();
    t[0] = f32::INFINITY;
    assert!(sim
        .command(&t, 0.1)
        .unwrap_err()
        .to_string()
        .contains("waist_yaw"));
    assert!(sim.command(&t[..5], 0.1).is_err());
}

#[test]
fn cup_on_the_table_stays_at_rest_for_ten_seconds() {
    let mut sim = lab_sim(5);
    sim.advance(0.2).unwrap();
    let p0 = sim.object_pose(0);
    sim.advance(10.0).unwrap();
    let p1 = sim.object_pose(0);
    let drift = ((p1.translation.x - p0.translation.x).powi(2)
        + (p1.translation.y - p0.translation.y).powi(2))
    .sqrt();
    let sink = p0.translation.z - p1.translation.z;
    let up = p1.rotation * rapier3d::math::Vector::Z;
    let tilt = up.z.clamp(-1.0, 1.0).acos().to_degrees();
    assert!(drift < 1e-3, "drift {drift}");
    assert!(sink.abs() < 1e-3, "sink {sink}");
    assert!(tilt < 1.0, "tilt {tilt} deg");
    assert!(sim.object_speed(0) < 0.01);
    assert!(
        (p1.translation.z as f64 - Scene::lab().table.height).abs() < 2e-3,
        "on the table top: {}",
        p1.translation.z
    );
}

fn run_commands(seed: u64) -> (u64, Vec<f32>) {
    run_commands_with(seed, SimConfig::default())
}

fn run_commands_with(seed: u64, config: SimConfig) -> (u64, Vec<f32>) {
    let mut sim = lab_sim_with(seed, config);
    let layout = sim.layout().clone();
    let mut t = sim.channel_positions();
    for k in 0..30 {
        t[layout.index_of("right_shoulder_pitch").unwrap()] = -0.3 - 0.02 * k as f32;
        t[layout.index_of("head_yaw").unwrap()] = 0.01 * k as f32;
        t[layout.index_of("right_hand_index").unwrap()] = 1.0 - 0.02 * k as f32;
        sim.command(&t, 1.0 / 15.0).unwrap();
        sim.advance(1.0 / 15.0).unwrap();
    }
    (sim.state_digest(), sim.channel_positions())
}

#[test]
fn same_seed_and_commands_give_bit_identical_states() {
    let (a, qa) = run_commands(11);
    let (b, qb) = run_commands(11);
    assert_eq!(a, b);
    assert_eq!(
        qa.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
        qb.iter().map(|x| x.to_bits()).collect::<Vec<_>>()
    );
    let (c, _) = run_commands(12);
    assert_ne!(a, c, "a different seed moves the cup and cart");
}

/// The state after `run_commands(11)` as the unpatched Rapier 0.36.1 computes it (dense
/// multibody mass matrices). The vendored Rapier restricts the mass-matrix products to each link's
/// ancestor DoFs (`vendor/rapier3d/PATCHES.md`); it must stay bit-identical to the dense version.
const DENSE_RAPIER_DIGEST: u64 = 0x3311_5241_0e03_43c6;

#[test]
fn the_patched_multibody_solver_is_bit_identical_to_rapiers_dense_one() {
    let (digest, _) = run_commands(11);
    assert_eq!(
        digest, DENSE_RAPIER_DIGEST,
        "the simulated state differs from unpatched Rapier's (digest {digest:#x})"
    );
}

#[test]
fn the_lift_sets_the_pelvis_height_and_the_cart_pose_places_the_robot() {
    let scene = Scene::lab();
    let mut inst = scene.nominal();
    inst.lift = 1.1;
    inst.cart_x = 0.1;
    inst.cart_yaw = 0.3;
    let sim = Simulator::new(
        &scene,
        &inst,
        RobotModel::default_gr1().unwrap(),
        SimConfig::default(),
    )
    .unwrap();
    let base = sim.link_pose(sim.model().require_link("base_link").unwrap());
    assert!((base.translation.z - 1.1).abs() < 1e-5);
    assert!((base.translation.x - 0.1).abs() < 1e-5);
    let fwd = base.rotation * rapier3d::math::Vector::X;
    assert!((fwd.y.atan2(fwd.x) - 0.3).abs() < 1e-4);
}

#[test]
fn initial_pose_is_the_deploy_start_pose_with_open_hands() {
    let m = RobotModel::default_gr1().unwrap();
    let layout = JointLayout::state32(&m).unwrap();
    let q = initial_pose(&m, &layout);
    assert!((q[m.require_joint("left_elbow_pitch_joint").unwrap()] + 1.6).abs() < 1e-6);
    assert_eq!(
        q[m.require_joint("R_index_proximal_joint").unwrap()],
        0.0,
        "open fingers are at the joint's lower limit"
    );
    let sim = lab_sim(0);
    let s = sim.channel_positions();
    assert!(
        (s[layout.index_of("right_hand_index").unwrap()] - 1.0).abs() < 1e-4,
        "state reports the hand open"
    );
}

/// Reusing the arms' mass matrices for a step (`mass_matrix_period = 2`) is an approximation: the
/// state must differ from the exact one (the reuse happens) and the joints must still end within
/// a hundredth of a milliradian of it; the default stays exact (the digest test above).
#[test]
fn reused_mass_matrices_approximate_the_exact_step_closely() {
    let reuse = SimConfig {
        mass_matrix_period: 2,
        ..SimConfig::default()
    };
    let (exact, q_exact) = run_commands(11);
    let (reused, q_reused) = run_commands_with(11, reuse.clone());
    assert_ne!(exact, reused, "period 2 must reuse a matrix");
    let worst = q_exact
        .iter()
        .zip(&q_reused)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(worst < 1e-5, "joints {worst} rad from the exact step");
    let (again, _) = run_commands_with(11, reuse);
    assert_eq!(reused, again, "the approximation is deterministic too");
}

#[test]
fn bad_sim_config_is_named() {
    let scene = Scene::lab();
    let cfg = SimConfig {
        substeps: 0,
        ..SimConfig::default()
    };
    let e = Simulator::new(
        &scene,
        &scene.nominal(),
        RobotModel::default_gr1().unwrap(),
        cfg,
    )
    .err()
    .unwrap();
    assert!(e.to_string().contains("substeps"), "{e}");
    let e = Simulator::new(
        &scene,
        &scene.nominal(),
        RobotModel::default_gr1().unwrap(),
        SimConfig {
            mass_matrix_period: 0,
            ..SimConfig::default()
        },
    )
    .err()
    .unwrap();
    assert!(e.to_string().contains("mass_matrix_period"), "{e}");
}

/// Regression: trunk links hanging from a welded link (the head from the torso, welded to the waist)
/// took their parent's pose as the origin after the first step, dropping the head to the floor.
#[test]
fn trunk_links_keep_their_forward_kinematics_pose_while_stepping() {
    let mut sim = lab_sim(0);
    let m = sim.model().clone();
    let cam = m.require_link("head_camera_optical_frame").unwrap();
    let base = m.require_link("base_link").unwrap();
    let before = sim.link_pose(cam);
    sim.advance(0.5).unwrap();
    let after = sim.link_pose(cam);
    assert!(
        (after.translation - before.translation).length() < 0.005,
        "{before:?} -> {after:?}"
    );
    // And it agrees with the model's kinematics at the measured joint positions.
    let fk = m.forward_kinematics(sim.link_pose(m.root), sim.joint_positions());
    assert!((fk[cam].translation - after.translation).length() < 1e-3);
    assert!((fk[base].translation - sim.link_pose(base).translation).length() < 1e-4);
}
