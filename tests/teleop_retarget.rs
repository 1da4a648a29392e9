//! Teleoperation retargeting: arm IK, head/hand retargeting, One-Euro filtering.

use std::f32::consts::FRAC_PI_6;

use idp3::robot::layout::ACTION_CHANNELS;
use idp3::robot::{JointLayout, RobotModel};
use idp3::sim::initial_pose;
use idp3::teleop::ik::{ArmIk, IkConfig, DEFAULT_TOOL_OFFSET};
use idp3::teleop::one_euro::{OneEuroConfig, OneEuroFilter};
use idp3::teleop::retarget::{
    head_angles, HandRetarget, HandRetargetConfig, HeadRetargetConfig, HumanPose, RetargetConfig,
    Retargeter, UpperBodyRetarget,
};
use idp3::teleop::{Side, TeleopError};
use rapier3d::math::{Pose, Rotation, Vector};

fn model() -> RobotModel {
    RobotModel::default_gr1().expect("embedded URDF")
}

/// The simulator's start pose, joint-id indexed (cart lift and all).
fn start_q(model: &RobotModel) -> Vec<f32> {
    let layout = JointLayout::action25(model).unwrap();
    initial_pose(model, &layout)
}

/// A root pose away from the origin, so that frames are really composed.
fn root() -> Pose {
    Pose::from_parts(Vector::new(0.3, -0.2, 0.0), Rotation::from_rotation_z(0.4))
}

/// Small deterministic generator (xorshift64*), uniform in [0, 1).
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> f32 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        ((self.0.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 40) as f32) / (1u64 << 24) as f32
    }
    fn range(&mut self, lo: f32, hi: f32) -> f32 {
        lo + (hi - lo) * self.next()
    }
}

fn with_arm(q: &[f32], ik: &ArmIk, arm: [f32; 5]) -> Vec<f32> {
    let mut q = q.to_vec();
    for (j, v) in ik.joint_ids().iter().zip(arm) {
        q[*j] = v;
    }
    q
}

fn arm_of(q: &[f32], ik: &ArmIk) -> [f32; 5] {
    std::array::from_fn(|k| q[ik.joint_ids()[k]])
}

/// A random configuration inside the bounds, kept off the bounds by a margin so that solutions
/// from elsewhere are not forced onto a different branch by clamping.
fn random_arm(rng: &mut Rng, ik: &ArmIk) -> [f32; 5] {
    let (lo, hi) = ik.bounds();
    std::array::from_fn(|k| {
        let m = 0.1 * (hi[k] - lo[k]);
        rng.range(lo[k] + m, hi[k] - m)
    })
}

fn within_bounds(ik: &ArmIk, q: &[f32; 5]) -> bool {
    let (lo, hi) = ik.bounds();
    (0..5).all(|k| lo[k] <= q[k] && q[k] <= hi[k])
}

#[test]
fn bounds_are_the_reference_bounds_within_the_urdf() {
    let m = model();
    let left = ArmIk::new(&m, Side::Left, IkConfig::default()).unwrap();
    let right = ArmIk::new(&m, Side::Right, IkConfig::default()).unwrap();
    // The URDF shoulder roll (L [-0.57, 2.53], R [-2.53, 0.57]) cuts iDP3's ±2.90.
    assert_eq!(
        left.bounds(),
        (
            [-2.79, -0.30, -2.00, -2.05, -2.00],
            [0.60, 2.53, 2.00, 0.0, 2.00]
        )
    );
    assert_eq!(
        right.bounds(),
        (
            [-2.79, -2.53, -2.00, -2.05, -2.00],
            [0.60, 0.30, 2.00, 0.0, 2.00]
        )
    );
    let names: Vec<&str> = left
        .joint_ids()
        .iter()
        .map(|&j| m.joints[j].name.as_str())
        .collect();
    assert_eq!(
        names,
        [
            "left_shoulder_pitch_joint",
            "left_shoulder_roll_joint",
            "left_shoulder_yaw_joint",
            "left_elbow_pitch_joint",
            "left_wrist_yaw_joint"
        ]
    );
}

#[test]
fn tool_pose_matches_forward_kinematics_of_the_hand_base() {
    let m = model();
    let q = start_q(&m);
    for side in [Side::Left, Side::Right] {
        let ik = ArmIk::new(&m, side, IkConfig::default()).unwrap();
        let poses = m.forward_kinematics(root(), &q);
        let hand = poses[ik.tool_link()];
        let tool = ik.tool_pose(&q, root()).unwrap();
        let expect = hand.transform_point(ik.tool_offset());
        assert!((tool.translation - expect).length() < 1e-5, "{side:?}");
        assert!(tool.rotation.angle_between(hand.rotation) < 1e-4);
        // The palm sign: the tool point lies on the palm side (+y right, −y left).
        let off = ik.tool_offset();
        let sign = if side == Side::Right { 1.0 } else { -1.0 };
        assert_eq!(
            off,
            Vector::new(
                DEFAULT_TOOL_OFFSET[0],
                sign * DEFAULT_TOOL_OFFSET[1],
                DEFAULT_TOOL_OFFSET[2]
            )
        );
    }
}

/// Targets from FK of random in-bounds configurations, solved from other configurations with the
/// smoothness term off: a single solve must land within a millimetre.
#[test]
fn ik_reaches_reachable_targets_in_one_solve_without_smoothness() {
    let m = model();
    let q0 = start_q(&m);
    let mut rng = Rng(0x9E37_79B9_7F4A_7C15);
    let config = IkConfig {
        smoothness_weight: 0.0,
        ..IkConfig::default()
    };
    for side in [Side::Left, Side::Right] {
        let mut ik = ArmIk::new(&m, side, config.clone()).unwrap();
        let mut worst = 0.0f32;
        let trials = 100;
        for _ in 0..trials {
            let goal = random_arm(&mut rng, &ik);
            let target = ik.tool_pose(&with_arm(&q0, &ik, goal), root()).unwrap();
            // Start within ±0.4 rad of the goal in every joint (a teleoperation frame apart is
            // far less; much further and the five-joint arm may settle on another branch).
            let start: [f32; 5] = std::array::from_fn(|k| goal[k] + rng.range(-0.4, 0.4));
            ik.set_previous(Some(start));
            let sol = ik.solve(&q0, root(), &target).unwrap();
            assert!(within_bounds(&ik, &sol.joints));
            // The reported error is the true one.
            let reached = ik
                .tool_pose(&with_arm(&q0, &ik, sol.joints), root())
                .unwrap();
            let err = (reached.translation - target.translation).length();
            assert!((err - sol.position_error).abs() < 1e-4);
            worst = worst.max(err);
            assert!(
                err < 1e-3,
                "{side:?}: position error {err} m from start {start:?} to goal {goal:?} ({sol:?})"
            );
            assert!(sol.rotation_error < 1e-2, "{side:?}: {sol:?}");
        }
        println!("{side:?}: worst position error over {trials} targets {worst:.2e} m");
    }
}

/// A random configuration in the part of the joint space a table-top task uses (hand in front of
/// the body, arm not raised sideways), where the arm is well conditioned.
fn workspace_arm(rng: &mut Rng, side: Side) -> [f32; 5] {
    let roll = match side {
        Side::Left => rng.range(-0.2, 0.9),
        Side::Right => rng.range(-0.9, 0.2),
    };
    [
        rng.range(-1.6, 0.2),
        roll,
        rng.range(-1.0, 1.0),
        rng.range(-1.9, -0.4),
        rng.range(-1.2, 1.2),
    ]
}

/// With iDP3's weights (smoothness on), one solve trades part of the way for smoothness; the
/// teleoperation loop solving again every tick with the target unchanged closes the gap.
#[test]
fn ik_with_reference_weights_converges_over_ticks() {
    let m = model();
    let q0 = start_q(&m);
    let mut rng = Rng(12345);
    for side in [Side::Left, Side::Right] {
        let mut ik = ArmIk::new(&m, side, IkConfig::default()).unwrap();
        let mut ticks_needed = Vec::new();
        for _ in 0..50 {
            let goal = workspace_arm(&mut rng, side);
            let target = ik.tool_pose(&with_arm(&q0, &ik, goal), root()).unwrap();
            let start: [f32; 5] = std::array::from_fn(|k| goal[k] + rng.range(-0.3, 0.3));
            ik.set_previous(Some(start));
            let mut ticks = 1;
            let mut sol = ik.solve(&q0, root(), &target).unwrap();
            while sol.position_error > 2e-3 && ticks < 100 {
                sol = ik.solve(&q0, root(), &target).unwrap();
                ticks += 1;
            }
            assert!(
                sol.position_error < 2e-3,
                "{side:?}: still {} m away after {ticks} ticks (goal {goal:?}, start {start:?})",
                sol.position_error
            );
            assert!(within_bounds(&ik, &sol.joints));
            ticks_needed.push(ticks);
        }
        ticks_needed.sort();
        println!(
            "{side:?}: solves (ticks) to reach 2 mm with reference weights from a 0.3 rad offset: \
             median {}, max {}",
            ticks_needed[ticks_needed.len() / 2],
            ticks_needed.last().unwrap()
        );
    }
}

#[test]
fn ik_stays_in_bounds_and_moves_toward_unreachable_targets() {
    let m = model();
    let q0 = start_q(&m);
    for side in [Side::Left, Side::Right] {
        let mut ik = ArmIk::new(&m, side, IkConfig::default()).unwrap();
        let start = ik.tool_pose(&q0, root()).unwrap();
        // Far ahead, far behind, far up, far across, far down.
        let base = root();
        for dir in [
            Vector::new(2.0, 0.0, 0.3),
            Vector::new(-1.5, 0.0, 0.0),
            Vector::new(0.0, 0.0, 2.0),
            Vector::new(0.0, if side == Side::Left { -2.0 } else { 2.0 }, 0.0),
            Vector::new(0.2, 0.0, -2.0),
        ] {
            ik.reset();
            let target = Pose::from_parts(start.translation + base.rotation * dir, start.rotation);
            let before = (start.translation - target.translation).length();
            let mut sol = ik.solve(&q0, root(), &target).unwrap();
            for _ in 0..20 {
                sol = ik.solve(&q0, root(), &target).unwrap();
                assert!(within_bounds(&ik, &sol.joints), "{side:?} {dir:?}: {sol:?}");
            }
            assert!(
                sol.position_error < before - 0.1,
                "{side:?} {dir:?}: error {} m, was {before} m",
                sol.position_error
            );
        }
    }
}

#[test]
fn smoothness_keeps_the_solution_near_the_previous_one() {
    let m = model();
    let q0 = start_q(&m);
    let mut ik = ArmIk::new(&m, Side::Right, IkConfig::default()).unwrap();
    let goal = [-0.6, -0.3, 0.4, -1.2, 0.3];
    let target = ik.tool_pose(&with_arm(&q0, &ik, goal), root()).unwrap();
    let mut sol = ik.solve(&q0, root(), &target).unwrap();
    for _ in 0..60 {
        sol = ik.solve(&q0, root(), &target).unwrap();
    }
    assert!(sol.position_error < 1e-3, "{sol:?}");
    // An unchanged target leaves the solution where it is.
    for _ in 0..10 {
        let again = ik.solve(&q0, root(), &target).unwrap();
        let moved = (0..5)
            .map(|k| (again.joints[k] - sol.joints[k]).abs())
            .fold(0.0f32, f32::max);
        assert!(moved < 1e-4, "moved {moved} rad");
        sol = again;
    }

    // A jump of the target: with smoothness the first solve moves the joints less than without.
    let far = ik
        .tool_pose(&with_arm(&q0, &ik, [-1.2, -0.6, 0.0, -0.6, -0.4]), root())
        .unwrap();
    let prev = sol.joints;
    let step = |config: IkConfig| {
        let mut ik = ArmIk::new(&m, Side::Right, config).unwrap();
        ik.set_previous(Some(prev));
        let s = ik.solve(&q0, root(), &far).unwrap();
        let w = [2.0, 2.0, 2.0, 1.0, 1.0];
        (0..5)
            .map(|k| (w[k] * (s.joints[k] - prev[k])).powi(2))
            .sum::<f32>()
            .sqrt()
    };
    let smooth = step(IkConfig::default());
    let free = step(IkConfig {
        smoothness_weight: 0.0,
        ..IkConfig::default()
    });
    assert!(
        smooth < 0.9 * free,
        "step with smoothness {smooth}, without {free}"
    );
}

#[test]
fn ik_uses_the_trunk_from_q_full() {
    // Leaning the waist forward moves the shoulder: the solver must place the hand with the trunk
    // as given, not as in the zero pose.
    let m = model();
    let upright = start_q(&m);
    let mut leaned = upright.clone();
    leaned[m.joint_id("waist_pitch_joint").unwrap()] = 0.3;
    leaned[m.joint_id("cart_lift_joint").unwrap()] = 1.1;
    let mut ik = ArmIk::new(&m, Side::Left, IkConfig::default()).unwrap();
    let goal = [-0.9, 0.3, 0.2, -1.2, 0.4];
    let target = ik.tool_pose(&with_arm(&leaned, &ik, goal), root()).unwrap();
    let solve_with = |ik: &mut ArmIk, q: &[f32]| {
        ik.set_previous(Some(arm_of(&upright, ik)));
        let mut sol = ik.solve(q, root(), &target).unwrap();
        for _ in 0..60 {
            sol = ik.solve(q, root(), &target).unwrap();
        }
        sol
    };
    let sol = solve_with(&mut ik, &leaned);
    assert!(sol.position_error < 1e-3, "{sol:?}");
    let wrong = solve_with(&mut ik, &upright);
    let differ = (0..5)
        .map(|k| (sol.joints[k] - wrong.joints[k]).abs())
        .fold(0.0f32, f32::max);
    assert!(differ > 0.05, "the trunk made no difference: {differ}");
}

/// Five joints cannot meet every 6-D pose: iDP3's weights then give up some position for
/// orientation (a centimetre of position costs as much as 0.1 rad of rotation), and a lower
/// rotation weight buys the position back.
#[test]
fn infeasible_orientation_trades_position_by_the_weights() {
    let m = model();
    let q0 = start_q(&m);
    let probe = ArmIk::new(&m, Side::Right, IkConfig::default()).unwrap();
    let reachable = probe
        .tool_pose(&with_arm(&q0, &probe, [-0.8, -0.2, 0.1, -1.3, 0.2]), root())
        .unwrap();
    // Roll the target 0.3 rad about the tool x axis: wrist roll is held, so this is infeasible.
    let target = Pose::from_parts(
        reachable.translation,
        reachable.rotation * Rotation::from_rotation_x(0.3),
    );
    let settle = |config: IkConfig| {
        let mut ik = ArmIk::new(&m, Side::Right, config).unwrap();
        let mut sol = ik.solve(&q0, root(), &target).unwrap();
        for _ in 0..100 {
            sol = ik.solve(&q0, root(), &target).unwrap();
        }
        sol
    };
    let reference = settle(IkConfig::default());
    let position_first = settle(IkConfig {
        rotation_weight: 0.6,
        ..IkConfig::default()
    });
    println!(
        "infeasible 0.3 rad roll: reference weights {:.1} mm / {:.3} rad, rotation weight 0.6 \
         {:.1} mm / {:.3} rad",
        reference.position_error * 1e3,
        reference.rotation_error,
        position_first.position_error * 1e3,
        position_first.rotation_error
    );
    assert!(position_first.position_error < reference.position_error);
    assert!(position_first.rotation_error >= reference.rotation_error);
}

#[test]
fn ik_solve_time() {
    let m = model();
    let q0 = start_q(&m);
    let mut ik = ArmIk::new(&m, Side::Right, IkConfig::default()).unwrap();
    let centre = ik.tool_pose(&q0, root()).unwrap();
    // A target circling 10 cm around the start at teleoperation pace (15 Hz, 0.5 Hz circle).
    let n = 2000;
    let mut iterations = 0u64;
    let mut worst = 0.0f32;
    let t0 = std::time::Instant::now();
    for i in 0..n {
        let a = i as f32 * std::f32::consts::TAU * 0.5 / 15.0;
        let target = Pose::from_parts(
            centre.translation + Vector::new(0.1 * a.cos() - 0.1, 0.1 * a.sin(), 0.05 * a.sin()),
            centre.rotation,
        );
        let sol = ik.solve(&q0, root(), &target).unwrap();
        iterations += u64::from(sol.iterations);
        if i > 15 {
            worst = worst.max(sol.position_error);
        }
    }
    let per = t0.elapsed().as_secs_f64() / n as f64;
    println!(
        "IK solve: {:.1} us mean over {n} tracking solves (build profile of this test), {:.1} \
         iterations, worst tracking lag {:.1} mm with reference weights",
        per * 1e6,
        iterations as f64 / n as f64,
        worst * 1e3
    );
    assert!(per < 5e-3, "IK solve takes {per} s");
}

#[test]
fn bad_config_and_inputs_are_named_errors() {
    let m = model();
    let named = |r: Result<ArmIk, TeleopError>, field: &str| match r {
        Err(TeleopError::Config { field: f, .. }) => assert!(f.contains(field), "{f}"),
        other => panic!("expected a config error on {field}, got {other:?}"),
    };
    named(
        ArmIk::new(
            &m,
            Side::Left,
            IkConfig {
                rotation_weight: -1.0,
                ..IkConfig::default()
            },
        ),
        "rotation_weight",
    );
    named(
        ArmIk::new(
            &m,
            Side::Left,
            IkConfig {
                position_weight: f32::NAN,
                ..IkConfig::default()
            },
        ),
        "position_weight",
    );
    named(
        ArmIk::new(
            &m,
            Side::Right,
            IkConfig {
                groove_width: 0.0,
                ..IkConfig::default()
            },
        ),
        "groove_width",
    );
    named(
        ArmIk::new(
            &m,
            Side::Right,
            IkConfig {
                lower: Some([3.0, -0.1, -0.1, -0.1, -0.1]),
                ..IkConfig::default()
            },
        ),
        "lower",
    );
    named(
        ArmIk::new(
            &m,
            Side::Right,
            IkConfig {
                fixed_wrist: [2.0, 0.0],
                ..IkConfig::default()
            },
        ),
        "fixed_wrist",
    );
    // Unknown config keys are rejected.
    assert!(toml::from_str::<IkConfig>("position_weigth = 3.0").is_err());
    let parsed: IkConfig = toml::from_str("position_weight = 30.0").unwrap();
    assert_eq!(parsed.position_weight, 30.0);
    assert_eq!(parsed.rotation_weight, 6.0);

    let q0 = start_q(&m);
    let mut ik = ArmIk::new(&m, Side::Left, IkConfig::default()).unwrap();
    let good = ik.tool_pose(&q0, root()).unwrap();
    let nan = Pose::from_parts(Vector::new(f32::NAN, 0.0, 0.0), Rotation::IDENTITY);
    match ik.solve(&q0, root(), &nan) {
        Err(TeleopError::Input { input, .. }) => assert!(input.contains("target"), "{input}"),
        other => panic!("{other:?}"),
    }
    assert!(
        ik.previous().is_none(),
        "a failed solve must not change the state"
    );
    assert!(matches!(
        ik.solve(&q0[..10], root(), &good),
        Err(TeleopError::Input { .. })
    ));
    let mut bad_q = q0.clone();
    bad_q[m.joint_id("waist_pitch_joint").unwrap()] = f32::INFINITY;
    assert!(matches!(
        ik.solve(&bad_q, root(), &good),
        Err(TeleopError::Input { .. })
    ));

    assert!(matches!(
        OneEuroFilter::new(
            OneEuroConfig {
                min_cutoff: -1.0,
                ..OneEuroConfig::default()
            },
            3
        ),
        Err(TeleopError::Config { .. })
    ));
    assert!(matches!(
        HandRetarget::new(HandRetargetConfig {
            thumb_rotation_lead: 2.0,
            ..HandRetargetConfig::default()
        }),
        Err(TeleopError::Config { .. })
    ));
    assert!(matches!(
        UpperBodyRetarget::new(
            &m,
            HeadRetargetConfig {
                clip: f32::NAN,
                ..HeadRetargetConfig::default()
            }
        ),
        Err(TeleopError::Config { .. })
    ));
}

fn head_pose(pivot: Vector, lean: Vector, pitch: f32, yaw: f32) -> Pose {
    Pose::from_parts(
        pivot + lean,
        Rotation::from_rotation_z(yaw) * Rotation::from_rotation_y(pitch),
    )
}

#[test]
fn head_angles_split_pitch_roll_yaw() {
    let r = Rotation::from_rotation_z(0.2)
        * Rotation::from_rotation_x(0.1)
        * Rotation::from_rotation_y(0.3);
    let (p, ro, y) = head_angles(r);
    assert!((p - 0.3).abs() < 1e-5 && (ro - 0.1).abs() < 1e-5 && (y - 0.2).abs() < 1e-5);
}

#[test]
fn head_retarget_maps_lean_pitch_and_yaw() {
    let m = model();
    let up = UpperBodyRetarget::new(&m, HeadRetargetConfig::default()).unwrap();
    // The pivot is the waist-pitch joint: 0.0869 m above base_link in the URDF.
    assert!((up.pivot() - Vector::new(0.0, 0.0, 0.0869)).length() < 1e-6);
    assert_eq!(m.links[up.base_link()].name, "base_link");

    // Upright, looking level: all zero.
    let c = up
        .solve(&head_pose(up.pivot(), Vector::new(0.0, 0.0, 0.5), 0.0, 0.0))
        .unwrap();
    assert!(c.waist_pitch.abs() < 1e-6 && c.head_pitch.abs() < 1e-6 && c.head_yaw.abs() < 1e-6);

    // Head 0.1 m forward of and 0.5 m above the pivot, looking down 0.3 rad, turned left 0.2:
    // waist = atan2(0.1, 0.5) = 0.197396, head pitch = 0.3 − 0.197396 = 0.102604, yaw = 0.2.
    let c = up
        .solve(&head_pose(up.pivot(), Vector::new(0.1, 0.0, 0.5), 0.3, 0.2))
        .unwrap();
    assert!((c.waist_pitch - 0.197_396).abs() < 1e-5, "{c:?}");
    assert!((c.head_pitch - 0.102_604).abs() < 1e-5, "{c:?}");
    assert!((c.head_yaw - 0.2).abs() < 1e-5, "{c:?}");

    // Sideways offset does not lean the waist (only x and z count).
    let c = up
        .solve(&head_pose(up.pivot(), Vector::new(0.1, 0.2, 0.5), 0.3, 0.2))
        .unwrap();
    assert!((c.waist_pitch - 0.197_396).abs() < 1e-5, "{c:?}");
}

#[test]
fn head_retarget_clips_to_a_sixth_of_pi_and_the_urdf() {
    let m = model();
    let up = UpperBodyRetarget::new(&m, HeadRetargetConfig::default()).unwrap();
    // Lean 45° forward: waist clips to π/6; head pitch uses the unclipped waist, 0.5 − π/4.
    let c = up
        .solve(&head_pose(up.pivot(), Vector::new(0.5, 0.0, 0.5), 0.5, 1.0))
        .unwrap();
    assert!((c.waist_pitch - FRAC_PI_6).abs() < 1e-6, "{c:?}");
    assert!(
        (c.head_pitch - (0.5 - std::f32::consts::FRAC_PI_4)).abs() < 1e-5,
        "{c:?}"
    );
    assert!((c.head_yaw - FRAC_PI_6).abs() < 1e-6, "{c:?}");
    // Lean 45° back: −π/6 = −0.5236 is beyond the URDF's −0.52.
    let c = up
        .solve(&head_pose(
            up.pivot(),
            Vector::new(-0.5, 0.0, 0.5),
            -1.5,
            -1.0,
        ))
        .unwrap();
    assert!((c.waist_pitch + 0.52).abs() < 1e-6, "{c:?}");
    assert!((c.head_pitch + FRAC_PI_6).abs() < 1e-6, "{c:?}");
    assert!((c.head_yaw + FRAC_PI_6).abs() < 1e-6, "{c:?}");
}

#[test]
fn hand_mapping_endpoints() {
    let h = HandRetarget::new(HandRetargetConfig::default()).unwrap();
    assert_eq!(h.opening(0.0, false).unwrap(), [1.0; 6]);
    assert_eq!(h.opening(0.0, true).unwrap(), [1.0; 6]);
    assert_eq!(h.opening(1.0, false).unwrap(), [0.0; 6]);
    let pinch = h.opening(1.0, true).unwrap();
    for (v, e) in pinch.iter().zip([1.0, 1.0, 1.0, 0.5, 0.5, 0.15]) {
        assert!((v - e).abs() < 1e-6, "{pinch:?}");
    }
    // Out-of-range closure clamps; NaN is an error.
    assert_eq!(h.opening(1.7, false).unwrap(), [0.0; 6]);
    assert_eq!(h.opening(-0.5, false).unwrap(), [1.0; 6]);
    assert!(matches!(
        h.opening(f32::NAN, false),
        Err(TeleopError::Input { .. })
    ));
    // Half closed: fingers and bend halfway, thumb rotation already in opposition (lead 0.25).
    let half = h.opening(0.5, false).unwrap();
    for v in &half[..5] {
        assert!((v - 0.5).abs() < 1e-6);
    }
    assert_eq!(half[5], 0.0);
    // The thumb rotates ahead of the fingers, monotonically.
    let q = h.opening(0.125, false).unwrap();
    assert!((q[5] - 0.5).abs() < 1e-6 && (q[0] - 0.875).abs() < 1e-6);
}

#[test]
fn one_euro_constant_step_and_speed() {
    let cfg = OneEuroConfig::default();
    let dt = 1.0 / 15.0;

    // Constant input stays constant, and the first sample passes through.
    let mut f = OneEuroFilter::new(cfg, 2).unwrap();
    for i in 0..50 {
        let mut x = [0.7f32, -1.2];
        f.apply(i as f64 * dt, &mut x).unwrap();
        assert_eq!(x, [0.7, -1.2]);
    }

    // A step is smoothed: it moves toward the new value monotonically, without overshoot.
    let mut f = OneEuroFilter::new(cfg, 1).unwrap();
    let mut x = [0.0f32];
    f.apply(0.0, &mut x).unwrap();
    let mut prev = 0.0;
    let mut outputs = Vec::new();
    for i in 1..30 {
        let mut x = [1.0f32];
        f.apply(i as f64 * dt, &mut x).unwrap();
        assert!(x[0] > prev - 1e-7 && x[0] < 1.0, "step {i}: {}", x[0]);
        prev = x[0];
        outputs.push(x[0]);
    }
    assert!(
        outputs[0] < 0.9,
        "the step passed unsmoothed: {}",
        outputs[0]
    );
    assert!(outputs[0] > 0.0);

    // Larger beta (more speed adaptation) lowers the lag on a ramp.
    let lag = |beta: f64| {
        let mut f = OneEuroFilter::new(
            OneEuroConfig {
                beta,
                ..OneEuroConfig::default()
            },
            1,
        )
        .unwrap();
        let mut last = 0.0;
        for i in 0..45 {
            let t = i as f64 * dt;
            let mut x = [(0.5 * t) as f32];
            f.apply(t, &mut x).unwrap();
            last = 0.5 * t as f32 - x[0];
        }
        last
    };
    let (slow, fast) = (lag(0.0), lag(5.0));
    assert!(fast < 0.5 * slow, "lag with beta 5: {fast}, beta 0: {slow}");
    assert!(lag(1.5) < slow);

    // Faster motion also gets through with relatively less lag (the cutoff rises with speed).
    let rel_lag = |speed: f32| {
        let mut f = OneEuroFilter::new(cfg, 1).unwrap();
        let mut out = 0.0;
        for i in 0..30 {
            let t = i as f64 * dt;
            let mut x = [speed * t as f32];
            f.apply(t, &mut x).unwrap();
            out = (speed * t as f32 - x[0]) / speed;
        }
        out
    };
    assert!(rel_lag(2.0) < rel_lag(0.2));

    // Deterministic, resettable, and dt = 0 holds the last output.
    let run = |f: &mut OneEuroFilter| {
        (0..20)
            .map(|i| {
                let mut x = [((i * 7) % 5) as f32 * 0.1];
                f.apply(i as f64 * dt, &mut x).unwrap();
                x[0]
            })
            .collect::<Vec<_>>()
    };
    let mut a = OneEuroFilter::new(cfg, 1).unwrap();
    let mut b = OneEuroFilter::new(cfg, 1).unwrap();
    let ra = run(&mut a);
    assert_eq!(ra, run(&mut b));
    a.reset();
    assert_eq!(ra, run(&mut a));
    let mut held = [5.0f32];
    a.apply(19.0 * dt, &mut held).unwrap();
    assert_eq!(held[0], ra[19]);

    // Bad input is a named error and changes nothing.
    assert!(matches!(
        a.apply(0.0, &mut [1.0]),
        Err(TeleopError::Input { .. })
    ));
    assert!(matches!(
        a.apply(100.0, &mut [f32::NAN]),
        Err(TeleopError::Input { .. })
    ));
    assert!(matches!(
        a.apply(100.0, &mut [1.0, 2.0]),
        Err(TeleopError::Input { .. })
    ));
}

fn human_at(rt: &Retargeter, q: &[f32], closure: f32) -> HumanPose {
    let pivot = rt.upper_body().pivot();
    HumanPose {
        head: head_pose(pivot, Vector::new(0.05, 0.0, 0.5), 0.35, 0.1),
        left_wrist: rt.arm(Side::Left).tool_pose(q, root()).unwrap(),
        right_wrist: rt.arm(Side::Right).tool_pose(q, root()).unwrap(),
        left_closure: closure,
        right_closure: closure,
        left_pinch: false,
        right_pinch: true,
    }
}

#[test]
fn retargeter_produces_the_action_in_channel_order() {
    let m = model();
    let q = start_q(&m);
    let mut rt = Retargeter::new(&m, RetargetConfig::default()).unwrap();
    let human = human_at(&rt, &q, 1.0);
    let out = rt.step(0.0, &human, &q, root()).unwrap();
    // First tick: the filter passes the command through.
    assert_eq!(out.action, out.raw);
    // The head frame is base_link, as forward kinematics places it.
    let base = rt.base_pose(&m, &q, root()).unwrap();
    let fk = m.forward_kinematics(root(), &q)[m.link_id("base_link").unwrap()];
    assert!((base.translation - fk.translation).length() < 1e-6);
    assert!(rt.base_pose(&m, &q[..3], root()).is_err());

    let at = |name: &str| ACTION_CHANNELS.iter().position(|c| *c == name).unwrap();
    let waist = (0.05f32).atan2(0.5);
    assert!((out.action[at("waist_pitch")] - waist).abs() < 1e-5);
    assert!((out.action[at("head_pitch")] - (0.35 - waist)).abs() < 1e-5);
    assert!((out.action[at("head_yaw")] - 0.1).abs() < 1e-5);
    // Hands: left power grasp closed, right pinch closed.
    for d in [
        "little",
        "ring",
        "middle",
        "index",
        "thumb_bend",
        "thumb_rotation",
    ] {
        assert_eq!(out.action[at(&format!("left_hand_{d}"))], 0.0);
    }
    assert_eq!(out.action[at("right_hand_index")], 0.5);
    assert!((out.action[at("right_hand_thumb_rotation")] - 0.15).abs() < 1e-6);
    // The arm targets are the current tool poses but the waist now leans: the IK compensates,
    // so the arm joints are in bounds and the hands end up where they were asked to be.
    for (side, sol) in [(Side::Left, out.left_ik), (Side::Right, out.right_ik)] {
        let ik = rt.arm(side);
        assert!(within_bounds(ik, &sol.joints));
        let names: Vec<usize> = [
            "shoulder_pitch",
            "shoulder_roll",
            "shoulder_yaw",
            "elbow_pitch",
            "wrist_yaw",
        ]
        .iter()
        .map(|j| at(&format!("{}_{j}", side.name())))
        .collect();
        for (k, i) in names.iter().enumerate() {
            assert_eq!(out.action[*i], sol.joints[k]);
        }
    }
}

#[test]
fn retargeter_filters_the_body_but_not_the_hands_and_is_deterministic() {
    let m = model();
    let q = start_q(&m);
    let run = || {
        let mut rt = Retargeter::new(&m, RetargetConfig::default()).unwrap();
        let mut human = human_at(&rt, &q, 0.0);
        let mut outs = vec![rt.step(0.0, &human, &q, root()).unwrap()];
        // The operator turns the head and closes the hands at once.
        human.head = head_pose(
            rt.upper_body().pivot(),
            Vector::new(0.05, 0.0, 0.5),
            0.35,
            0.4,
        );
        human.left_closure = 1.0;
        human.right_closure = 1.0;
        for i in 1..10 {
            outs.push(rt.step(i as f64 / 15.0, &human, &q, root()).unwrap());
        }
        outs
    };
    let a = run();
    assert_eq!(a, run(), "retargeting is not deterministic");
    let yaw = ACTION_CHANNELS
        .iter()
        .position(|c| *c == "head_yaw")
        .unwrap();
    let little = ACTION_CHANNELS
        .iter()
        .position(|c| *c == "left_hand_little")
        .unwrap();
    // Head yaw approaches 0.4 gradually; the hand closes at once.
    assert!(
        a[1].action[yaw] > 0.1 && a[1].action[yaw] < 0.35,
        "{}",
        a[1].action[yaw]
    );
    assert!(a[9].action[yaw] > a[1].action[yaw]);
    assert!((a[1].raw[yaw] - 0.4).abs() < 1e-5);
    assert_eq!(a[1].action[little], 0.0);

    // A bad input is an error and does not disturb the state.
    let mut rt = Retargeter::new(&m, RetargetConfig::default()).unwrap();
    let human = human_at(&rt, &q, 0.0);
    let first = rt.step(0.0, &human, &q, root()).unwrap();
    let mut bad = human;
    bad.right_wrist.translation.x = f32::NAN;
    assert!(rt.step(0.1, &bad, &q, root()).is_err());
    let mut bad = human;
    bad.left_closure = f32::NAN;
    assert!(rt.step(0.1, &bad, &q, root()).is_err());
    assert!(rt.step(-1.0, &human, &q, root()).is_err());
    let again = rt.step(0.0, &human, &q, root()).unwrap();
    assert_eq!(first.action, again.action);
}
