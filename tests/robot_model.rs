//! The robot description: joints, colliders, and the iDP3 state/action orders.

use idp3::robot::layout::{ACTION_CHANNELS, STATE_CHANNELS};
use idp3::robot::{JointKind, JointLayout, RobotError, RobotModel};

#[test]
fn urdf_has_every_expected_joint() {
    let m = RobotModel::default_gr1().unwrap();
    let mut expected: Vec<String> = [
        "waist_yaw",
        "waist_pitch",
        "waist_roll",
        "head_roll",
        "head_pitch",
        "head_yaw",
    ]
    .iter()
    .map(|n| format!("{n}_joint"))
    .collect();
    for side in ["left", "right"] {
        for j in [
            "shoulder_pitch",
            "shoulder_roll",
            "shoulder_yaw",
            "elbow_pitch",
            "wrist_yaw",
            "wrist_roll",
            "wrist_pitch",
        ] {
            expected.push(format!("{side}_{j}_joint"));
        }
    }
    for p in ["L_", "R_"] {
        for j in [
            "thumb_proximal_yaw",
            "thumb_proximal_pitch",
            "thumb_intermediate",
            "thumb_distal",
            "index_proximal",
            "index_intermediate",
            "middle_proximal",
            "middle_intermediate",
            "ring_proximal",
            "ring_intermediate",
            "pinky_proximal",
            "pinky_intermediate",
        ] {
            expected.push(format!("{p}{j}_joint"));
        }
    }
    for name in &expected {
        let j = m.require_joint(name).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(m.joints[j].kind, JointKind::Revolute, "{name}");
        assert!(m.joints[j].limits.is_some(), "{name} has limits");
    }
    let revolute = m
        .joints
        .iter()
        .filter(|j| j.kind == JointKind::Revolute)
        .count();
    assert_eq!(revolute, expected.len(), "no unexpected revolute joints");
    assert_eq!(
        m.joints[m.require_joint("cart_lift_joint").unwrap()].kind,
        JointKind::Prismatic
    );
    m.require_link("head_camera_optical_frame").unwrap();
    // 12 hand joints per hand, 6 of them coupled to an actuated one.
    let mimics = m.joints.iter().filter(|j| j.mimic.is_some()).count();
    assert_eq!(mimics, 12);
    let thumb_distal = &m.joints[m.require_joint("R_thumb_distal_joint").unwrap()];
    let mimic = thumb_distal.mimic.unwrap();
    assert_eq!(m.joints[mimic.master].name, "R_thumb_proximal_pitch_joint");
    assert!((mimic.multiplier - 2.4).abs() < 1e-6);
}

#[test]
fn urdf_kinematics_match_the_reference_heights() {
    // Reference 1.6: shoulder-roll joint 0.415 m above base_link, y +-0.188, at the zero pose.
    let m = RobotModel::default_gr1().unwrap();
    let q = vec![0.0f32; m.joints.len()];
    let poses = m.forward_kinematics(rapier3d::math::Pose::IDENTITY, &q);
    let base = poses[m.require_link("base_link").unwrap()].translation;
    let roll = poses[m.require_link("left_upper_arm_roll_link").unwrap()].translation - base;
    assert!((roll.z - 0.415).abs() < 0.003, "shoulder roll z {}", roll.z);
    assert!((roll.y - 0.188).abs() < 0.003, "shoulder roll y {}", roll.y);
    let head = poses[m.require_link("head_yaw_link").unwrap()].translation - base;
    assert!((head.z - 0.524).abs() < 0.003, "head z {}", head.z);
    // The hands mirror each other.
    let l = poses[m.require_link("L_index_intermediate").unwrap()].translation;
    let r = poses[m.require_link("R_index_intermediate").unwrap()].translation;
    // (to 0.2 mm: the torso itself sits 0.07 mm off the midline in the URDF)
    assert!(
        (l.x - r.x).abs() < 2e-4 && (l.y + r.y).abs() < 2e-4 && (l.z - r.z).abs() < 2e-4,
        "{l:?} vs {r:?}"
    );
    // The whole hand weighs the datasheet's 0.54 kg.
    let hand = m.subtree_links(m.require_link("R_hand_base_link").unwrap());
    assert!((m.mass_of(&hand) - 0.54).abs() < 1e-3);
}

#[test]
fn state_vector_order_is_pinned() {
    let m = RobotModel::default_gr1().unwrap();
    let s = JointLayout::state32(&m).unwrap();
    assert_eq!(s.len(), 32);
    let joints: Vec<&str> = s
        .channels()
        .iter()
        .map(|c| m.joints[c.joint].name.as_str())
        .collect();
    assert_eq!(
        joints,
        [
            "waist_yaw_joint",
            "waist_pitch_joint",
            "waist_roll_joint",
            "head_pitch_joint",
            "head_roll_joint",
            "head_yaw_joint",
            "left_shoulder_pitch_joint",
            "left_shoulder_roll_joint",
            "left_shoulder_yaw_joint",
            "left_elbow_pitch_joint",
            "left_wrist_yaw_joint",
            "left_wrist_roll_joint",
            "left_wrist_pitch_joint",
            "right_shoulder_pitch_joint",
            "right_shoulder_roll_joint",
            "right_shoulder_yaw_joint",
            "right_elbow_pitch_joint",
            "right_wrist_yaw_joint",
            "right_wrist_roll_joint",
            "right_wrist_pitch_joint",
            "L_pinky_proximal_joint",
            "L_ring_proximal_joint",
            "L_middle_proximal_joint",
            "L_index_proximal_joint",
            "L_thumb_proximal_pitch_joint",
            "L_thumb_proximal_yaw_joint",
            "R_pinky_proximal_joint",
            "R_ring_proximal_joint",
            "R_middle_proximal_joint",
            "R_index_proximal_joint",
            "R_thumb_proximal_pitch_joint",
            "R_thumb_proximal_yaw_joint",
        ]
    );
    assert_eq!(s.names(), STATE_CHANNELS.to_vec());
}

#[test]
fn action_vector_order_is_pinned_and_maps_into_the_state() {
    let m = RobotModel::default_gr1().unwrap();
    let s = JointLayout::state32(&m).unwrap();
    let a = JointLayout::action25(&m).unwrap();
    assert_eq!(a.len(), 25);
    assert_eq!(a.names(), ACTION_CHANNELS.to_vec());
    // The reference's joint32_to_joint25 index map (idp3-reference section 3.4).
    let expected: Vec<usize> = [1, 3, 5]
        .into_iter()
        .chain(6..11)
        .chain(13..18)
        .chain(20..32)
        .collect();
    let got: Vec<usize> = a.mapping_into(&s).into_iter().map(|i| i.unwrap()).collect();
    assert_eq!(got, expected);
    // Scattering an action into a zero state holds the uncommanded joints at zero.
    let action: Vec<f32> = (0..25).map(|i| 1.0 + i as f32).collect();
    let mut state = vec![0.0f32; 32];
    a.scatter_into(&action, &s, &mut state);
    for (i, v) in state.iter().enumerate() {
        match expected.iter().position(|&k| k == i) {
            Some(k) => assert_eq!(*v, action[k]),
            None => assert_eq!(*v, 0.0, "channel {} stays zero", s.channels()[i].name),
        }
    }
}

#[test]
fn malformed_urdf_gives_named_errors() {
    let e = RobotModel::from_urdf_str("<robot name='x'><link name='a'/><joint name='j' type='revolute'><parent link='a'/><child link='b'/><axis xyz='0 0 1'/><limit lower='0' upper='1' effort='1' velocity='1'/></joint></robot>", "bad.urdf").unwrap_err();
    assert!(matches!(e, RobotError::Invalid { .. }), "{e}");
    let msg = e.to_string();
    assert!(
        msg.contains("bad.urdf") && msg.contains("joint 'j'") && msg.contains("'b'"),
        "{msg}"
    );
    let e = RobotModel::from_urdf_str("<robot", "trunc.urdf").unwrap_err();
    assert!(e.to_string().contains("trunc.urdf"), "{e}");
    assert!(
        matches!(e, RobotError::Urdf { .. }) && std::error::Error::source(&e).is_some(),
        "the parser's error is kept as the source: {e:?}"
    );
    let e = RobotModel::from_file(std::path::Path::new("/nonexistent/robot.urdf")).unwrap_err();
    assert!(e.to_string().contains("/nonexistent/robot.urdf"), "{e}");
    let mesh = "<robot name='x'><link name='a'><collision><geometry><mesh filename='a.stl'/></geometry></collision></link></robot>";
    let e = RobotModel::from_urdf_str(mesh, "mesh.urdf").unwrap_err();
    assert!(e.to_string().contains("mesh 'a.stl'"), "{e}");
}
