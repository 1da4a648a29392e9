//! The grasp model's capture rules (see `sim::grasp`), one test each: no capture without the
//! thumb and a finger touching the object, none by a hand that closed before it arrived, never a
//! pour particle, a held cup pressed onto the table does not pass through it, successes never
//! exceed attempts, and a held object slips out only under a load beyond the grip.

use idp3::robot::{JointLayout, RobotModel, Side};
use idp3::scene::Scene;
use idp3::sim::task::{self, TaskKind};
use idp3::sim::{SimConfig, Simulator};

fn sim_in(scene: &Scene, config: SimConfig) -> Simulator {
    Simulator::new(
        scene,
        &scene.sample(0),
        RobotModel::default_gr1().unwrap(),
        config,
    )
    .unwrap()
}

/// Commands the right hand closed or open over `ramp` seconds, the rest at the current pose.
fn set_right_hand(sim: &mut Simulator, closed: bool, ramp: f64) {
    let layout = JointLayout::state32(sim.model()).unwrap();
    let mut ch = sim.channel_positions();
    for (i, c) in layout.channels().iter().enumerate() {
        if c.name.starts_with("right_hand_") {
            ch[i] = if closed { 0.0 } else { 1.0 };
        }
    }
    sim.command(&ch, ramp).unwrap();
}

/// Where the cup's base goes so that the open right hand's grasp point is at the cup's centre
/// height: the pose of a power grasp about to close.
fn cup_in_hand(sim: &Simulator) -> [f64; 3] {
    let g = sim.grasp_point(Side::Right);
    [g.x as f64, g.y as f64, g.z as f64 - 0.045]
}

/// Steps `seconds` and returns whether the right hand held `object` at any step.
fn held_at_any_step(sim: &mut Simulator, object: usize, seconds: f64) -> bool {
    let n = (seconds / sim.dt()).round() as usize;
    let mut held = false;
    for _ in 0..n {
        sim.step().unwrap();
        held |= sim.held(Side::Right).map(|h| h.object) == Some(object);
    }
    held
}

fn with_grasp(f: impl FnOnce(&mut idp3::sim::GraspConfig)) -> SimConfig {
    let mut c = SimConfig::default();
    f(&mut c.grasp);
    c
}

#[test]
fn no_capture_without_the_thumb_and_a_finger_touching() {
    let scene = Scene::lab();
    // The cup just below the open hand: within the capture distance of the grasp point, but not
    // between the fingers.
    let run = |config: SimConfig| {
        let mut sim = sim_in(&scene, config);
        sim.advance(0.2).unwrap();
        let g = sim.grasp_point(Side::Right);
        let height = scene.objects[0].shape.height();
        sim.place_object(
            0,
            [g.x as f64, g.y as f64, g.z as f64 - height - 0.012],
            0.0,
        );
        assert!(sim.distance_to_object(0, g) <= sim.config().grasp.capture_distance);
        set_right_hand(&mut sim, true, 0.0);
        held_at_any_step(&mut sim, 0, 0.5)
    };
    // Control: the distance-only rule of the old weld takes it.
    assert!(run(with_grasp(|g| g.require_contact = false)));
    assert!(!run(SimConfig::default()));
}

#[test]
fn a_hand_that_closed_before_it_arrived_takes_nothing() {
    let scene = Scene::lab();
    let run = |config: SimConfig, wait: f64| {
        let mut sim = sim_in(&scene, config);
        sim.advance(0.2).unwrap();
        set_right_hand(&mut sim, true, 0.0);
        sim.advance(wait).unwrap();
        // The cup pushed into the closed hand: its fingers and thumb touch it.
        let p = cup_in_hand(&sim);
        sim.place_object(0, p, 0.0);
        held_at_any_step(&mut sim, 0, 0.3)
    };
    // Control: with an endless closing window the same touch is a grasp.
    assert!(run(with_grasp(|g| g.close_window = 100.0), 1.5));
    assert!(!run(SimConfig::default(), 1.5));
}

#[test]
fn a_pour_particle_is_never_captured() {
    let scene = Scene::lab();
    let particle = idp3::scene::Object {
        name: "particle".into(),
        kind: "particle".into(),
        shape: idp3::scene::Shape::Ball { radius: 0.012 },
        mass: 0.002,
        ..scene.objects[0].clone()
    };
    for require_contact in [true, false] {
        let mut sim = sim_in(&scene, with_grasp(|g| g.require_contact = require_contact));
        sim.advance(0.2).unwrap();
        let g = sim.grasp_point(Side::Right);
        let i = sim.add_object(&particle, [g.x, g.y, g.z - 0.012]);
        set_right_hand(&mut sim, true, 0.0);
        assert!(
            !held_at_any_step(&mut sim, i, 0.3),
            "require_contact {require_contact}"
        );
    }
    // Control: a cup in the same place is taken by the distance rule.
    let mut sim = sim_in(&scene, with_grasp(|g| g.require_contact = false));
    sim.advance(0.2).unwrap();
    let p = cup_in_hand(&sim);
    sim.place_object(0, p, 0.0);
    set_right_hand(&mut sim, true, 0.0);
    assert!(held_at_any_step(&mut sim, 0, 0.1));
}

#[test]
fn a_held_cup_pressed_onto_the_table_does_not_pass_through_it() {
    let scene = Scene::lab();
    let table = scene.table_top() as f32;
    // The cup taken hanging 8 cm below the grasp point, so that lowering the hand until its
    // fingers meet the table would push a welded cup several centimetres into it.
    let mut sim = sim_in(
        &scene,
        with_grasp(|g| {
            g.require_contact = false;
            g.capture_distance = 0.15;
        }),
    );
    sim.advance(0.2).unwrap();
    let g = sim.grasp_point(Side::Right);
    let height = scene.objects[0].shape.height();
    sim.place_object(0, [g.x as f64, g.y as f64, g.z as f64 - height - 0.08], 0.0);
    set_right_hand(&mut sim, true, 0.0);
    sim.step().unwrap();
    assert_eq!(sim.held(Side::Right).map(|h| h.object), Some(0));
    let below = sim.grasp_point(Side::Right).z - sim.object_pose(0).translation.z;
    // Drive the hand down onto the table top: the shoulder pitch that lowers it, far.
    let layout = JointLayout::state32(sim.model()).unwrap();
    let pitch = layout.index_of("right_shoulder_pitch").unwrap();
    let lowered = |sim: &Simulator, delta: f32| {
        let mut ch = sim.channel_positions();
        ch[pitch] += delta;
        ch
    };
    let z0 = sim.grasp_point(Side::Right).z;
    let probe = lowered(&sim, 0.1);
    sim.command(&probe, 0.3).unwrap();
    sim.advance(0.4).unwrap();
    let sign = if sim.grasp_point(Side::Right).z < z0 {
        1.0
    } else {
        -1.0
    };
    let target = lowered(&sim, sign * 1.2);
    sim.command(&target, 1.5).unwrap();
    let (mut lowest, mut welded_lowest) = (f32::INFINITY, f32::INFINITY);
    for _ in 0..(2.5 / sim.dt()) as usize {
        sim.step().unwrap();
        lowest = lowest.min(sim.object_pose(0).translation.z);
        welded_lowest = welded_lowest.min(sim.grasp_point(Side::Right).z - below);
    }
    // A weld would have pushed the cup's base well below the table top; the cup's base did not
    // go below it (a few mm of contact slop).
    assert!(
        welded_lowest < table - 0.02,
        "a welded cup would reach {welded_lowest}, table {table}"
    );
    assert!(
        lowest > table - 0.006,
        "the cup's base reached {lowest}, table {table}"
    );
}

/// Successes can never exceed attempts: every capture of the cup is an attempt, also one made by
/// a hand that stayed closed while a respawn took the cup from it.
#[test]
fn every_capture_is_an_attempt() {
    let scene = Scene::lab();
    let mut sim = sim_in(&scene, with_grasp(|g| g.require_contact = false));
    let mut t = task::build(TaskKind::PickPlace, &scene, 0).unwrap();
    sim.advance(0.2).unwrap();
    t.update(&mut sim);
    for round in 0..3 {
        // The hand stays closed; the cup is put into it anew (no closing edge).
        if round == 0 {
            set_right_hand(&mut sim, true, 0.0);
        }
        let p = cup_in_hand(&sim);
        sim.place_object(0, p, 0.0);
        sim.step().unwrap();
        sim.advance(0.1).unwrap();
        t.update(&mut sim);
        assert!(sim.held(Side::Right).is_some(), "round {round}");
        assert_eq!(t.stats().attempts, round + 1, "round {round}");
    }
}

/// Slip under load: the grasp holds what the Inspire RH56's grip holds (`hold_force`, 25 N) and
/// no more. The 80 g cup and a 2 kg one (20 N) stay in the hand; a 3 kg one (29 N) slides down
/// through the fingers and out.
#[test]
fn a_held_object_slips_out_only_under_a_load_beyond_the_grip() {
    for (mass, stays) in [(0.08, true), (2.0, true), (3.0, false)] {
        let mut scene = Scene::lab();
        scene.objects[0].mass = mass;
        let mut sim = sim_in(&scene, with_grasp(|g| g.require_contact = false));
        sim.advance(0.2).unwrap();
        set_right_hand(&mut sim, true, 0.0);
        let p = cup_in_hand(&sim);
        sim.place_object(0, p, 0.0);
        sim.step().unwrap();
        assert!(sim.held(Side::Right).is_some(), "{mass} kg not taken");
        sim.advance(1.5).unwrap();
        let held = sim.held(Side::Right).map(|h| h.object) == Some(0);
        assert_eq!(held, stays, "{mass} kg held: {held}");
        if !stays {
            let drop = p[2] as f32 - sim.object_pose(0).translation.z;
            assert!(drop > 0.05, "{mass} kg fell only {drop} m");
        }
    }
}
