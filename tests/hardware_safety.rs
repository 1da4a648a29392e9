//! The safety stack under injected faults in the simulator, driven through the deployment loop
//! (`deploy::drive`: SafetyLayer -> Watchdog -> backend) by a scripted policy that asks for far
//! more than the limits allow. Each fault ends as documented (stale state, frozen state, stale
//! frames, a frozen clock, a dropped connection, Ctrl-C: hold with the motors on for
//! `hold_ticks`, then the run ends holding, never disabled unless `escalation = "disable"`; a NaN
//! action: rejected, never sent, then the same hold), and a recording decorator
//! in front of the simulator checks that nothing it ever received was beyond the position limits
//! or further than one tick's step from the previous command.

// Joint indices are the robot's; indexing reads closer to the protocol than iterators.
#![allow(clippy::needless_range_loop)]

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use idp3::deploy::{self, BackendKind, DeployConfig, DeployOptions, DeployReport};
use idp3::hardware::decorators::{Recording, Sent};
use idp3::hardware::safety::resolve_limits;
use idp3::hardware::watchdog::{Escalation, WatchdogEvent};
use idp3::hardware::{
    Clock, DepthCamera, HalError, JointCommander, JointState, JointStateReader, MotorPower,
    PowerState, RobotBackend, SimBackend,
};
use idp3::policy::{Observation, Policy, PolicyError};
use idp3::robot::{ChannelUnit, JointLayout, RobotModel};
use idp3::sensor::DepthFrame;

#[derive(Clone, Copy, Debug, PartialEq)]
enum Fault {
    None,
    StaleState,
    FrozenState,
    StaleFrames,
    FrozenClock,
    Dropped,
    CtrlC,
    /// The arm stops following (blocked by an obstacle): live, slightly noisy readings that stay
    /// where they were while the commands move on.
    Blocked,
}

/// The simulator with one fault switched on from control tick `from` (counted in clock waits).
struct FaultySim {
    sim: SimBackend,
    fault: Fault,
    from: u64,
    ticks: u64,
    state: Option<JointState>,
    frame: Option<DepthFrame>,
    ctrl_c: Arc<AtomicBool>,
}

impl FaultySim {
    fn active(&self) -> bool {
        self.ticks >= self.from
    }
}

impl JointStateReader for FaultySim {
    fn read_joint_state(&mut self) -> Result<JointState, HalError> {
        match self.fault {
            Fault::Dropped if self.active() => Err(HalError::Disconnected {
                backend: "sim".into(),
                message: "injected: link down".into(),
            }),
            Fault::StaleState if self.active() && self.state.is_some() => {
                Ok(self.state.clone().unwrap())
            }
            Fault::Blocked if self.active() && self.state.is_some() => {
                let mut s = self.state.clone().unwrap();
                s.stamp = self.sim.now();
                // Encoder noise: never bit-identical, so the frozen-state check stays quiet.
                let bit = (self.ticks % 2) as u32;
                for q in s.positions.iter_mut() {
                    *q = f32::from_bits(q.to_bits() ^ bit);
                }
                Ok(s)
            }
            // A server that keeps publishing the values it last had: stamped as received now.
            Fault::FrozenState if self.active() && self.state.is_some() => {
                let mut s = self.state.clone().unwrap();
                s.stamp = self.sim.now();
                Ok(s)
            }
            _ => {
                let s = self.sim.read_joint_state()?;
                self.state = Some(s.clone());
                Ok(s)
            }
        }
    }
}

impl JointCommander for FaultySim {
    fn command_positions(&mut self, targets: &[f32]) -> Result<(), HalError> {
        self.sim.command_positions(targets)
    }
}

impl Clock for FaultySim {
    fn now(&self) -> f64 {
        self.sim.now()
    }
    fn wait_until(&mut self, t: f64) -> Result<(), HalError> {
        self.ticks += 1;
        if self.fault == Fault::CtrlC && self.active() {
            self.ctrl_c.store(true, Ordering::SeqCst);
        }
        if self.fault == Fault::FrozenClock && self.active() {
            return Ok(());
        }
        self.sim.wait_until(t)
    }
}

/// A faulty backend of the deployment tests: it offers no ground truth, as a real robot.
impl idp3::hardware::GroundTruth for FaultySim {}

impl idp3::hardware::Diagnostics for FaultySim {}

impl RobotBackend for FaultySim {
    fn name(&self) -> &str {
        "faulty-sim"
    }
    fn layout(&self) -> &JointLayout {
        self.sim.layout()
    }
}

impl DepthCamera for FaultySim {
    fn camera_names(&self) -> Vec<String> {
        self.sim.camera_names()
    }
    fn capture(&mut self, camera: &str) -> Result<DepthFrame, HalError> {
        if self.fault == Fault::StaleFrames && self.active() {
            if let Some(f) = &self.frame {
                return Ok(f.clone());
            }
        }
        let f = self.sim.capture(camera)?;
        self.frame = Some(f.clone());
        Ok(f)
    }
}

impl MotorPower for FaultySim {
    fn enable(&mut self) -> Result<(), HalError> {
        self.sim.enable()
    }
    fn hold(&mut self) -> Result<(), HalError> {
        self.sim.hold()
    }
    fn disable(&mut self) -> Result<(), HalError> {
        self.sim.disable()
    }
    fn power(&self) -> PowerState {
        self.sim.power()
    }
}

/// Asks for +-4 rad on every channel, alternating per action, and a NaN on call `nan_call`.
struct Wild {
    calls: u64,
    nan_call: Option<u64>,
    /// Always ask for +4 (the targets walk to the upper limits) instead of alternating.
    drift: bool,
}

impl Policy for Wild {
    fn reset(&mut self) {}
    fn observe(&mut self, obs: &Observation) -> Result<(), PolicyError> {
        assert_eq!(obs.points.len(), 64);
        Ok(())
    }
    fn n_obs_steps(&self) -> usize {
        2
    }
    fn num_points(&self) -> usize {
        64
    }
    fn act(&mut self, obs: &Observation) -> Result<Vec<Vec<f32>>, PolicyError> {
        assert_eq!(obs.state.len(), 32);
        self.calls += 1;
        let mut chunk: Vec<Vec<f32>> = (0..4)
            .map(|k| vec![if self.drift || k % 2 == 0 { 4.0 } else { -4.0 }; 25])
            .collect();
        if self.nan_call == Some(self.calls) {
            chunk[1][3] = f32::NAN;
        }
        Ok(chunk)
    }
}

fn config() -> DeployConfig {
    let mut c = DeployConfig::embedded().unwrap();
    c.startup_seconds = 0.2;
    c
}

fn run(fault: Fault, from: u64, nan_call: Option<u64>, steps: u64) -> (DeployReport, Vec<Sent>) {
    run_recorded(fault, from, nan_call, steps, None, Escalation::Hold)
}

fn run_recorded(
    fault: Fault,
    from: u64,
    nan_call: Option<u64>,
    steps: u64,
    record: Option<std::path::PathBuf>,
    escalation: Escalation,
) -> (DeployReport, Vec<Sent>) {
    let mut cfg = config();
    cfg.watchdog.escalation = escalation;
    let ctrl_c = Arc::new(AtomicBool::new(false));
    let sim = deploy::sim_backend(&cfg).unwrap();
    let faulty = FaultySim {
        sim,
        fault,
        from,
        ticks: 0,
        state: None,
        frame: None,
        ctrl_c: ctrl_c.clone(),
    };
    let rec = Recording::new(faulty);
    let log = rec.log();
    let opts = DeployOptions {
        backend: BackendKind::Sim,
        checkpoint: "unused".into(),
        config: cfg.clone(),
        steps,
        dry_run: false,
        record,
        seed: 0,
        live: None,
    };
    let mut policy = Wild {
        calls: 0,
        nan_call,
        // A blocked arm shows only while the commands move away from it.
        drift: fault == Fault::Blocked,
    };
    let report = deploy::drive(rec, &mut policy, &opts, ctrl_c).unwrap();
    let sent = log.lock().unwrap().clone();
    check_limits(&cfg, &sent);
    (report, sent)
}

/// Every position command within the limits and within one step of the previous one.
fn check_limits(cfg: &DeployConfig, sent: &[Sent]) {
    let model = RobotModel::default_gr1().unwrap();
    let layout = JointLayout::state32(&model).unwrap();
    let lim = resolve_limits(&layout, &cfg.safety(), "sim").unwrap();
    let names = layout.names();
    let safety = cfg.safety();
    let dv = safety.max_acceleration * (safety.period * safety.period) as f32;
    let mut prev: Option<&Vec<f32>> = None;
    // The step of the previous command (unknown for the first: the layer measured it from the
    // state it anchored to).
    let mut last_step: Option<Vec<f32>> = None;
    let mut n = 0;
    for s in sent {
        let Sent::Positions { targets, time } = s else {
            continue;
        };
        n += 1;
        if let Some(p) = prev {
            let steps: Vec<f32> = targets.iter().zip(p).map(|(a, b)| a - b).collect();
            // Joint angles speed up by at most max_acceleration (stops are free).
            for (i, c) in layout.channels().iter().enumerate() {
                let Some(last) = last_step.as_ref().map(|l| l[i]) else {
                    break;
                };
                if c.unit != ChannelUnit::Radians {
                    continue;
                }
                let step = steps[i];
                let along = if last == 0.0 {
                    step.abs()
                } else {
                    step * last.signum()
                };
                assert!(
                    along <= last.abs() + dv + 1e-5 && along >= -dv - 1e-5,
                    "t={time}: {} stepped {step} after {last} (speed-up limit {dv})",
                    names[i],
                );
            }
            last_step = Some(steps);
        }
        for i in 0..targets.len() {
            let v = targets[i];
            assert!(v.is_finite(), "t={time}: {} is {v}", names[i]);
            assert!(
                v >= lim.lower[i] - 1e-6 && v <= lim.upper[i] + 1e-6,
                "t={time}: {} = {v} outside [{}, {}]",
                names[i],
                lim.lower[i],
                lim.upper[i]
            );
            if let Some(p) = prev {
                assert!(
                    (v - p[i]).abs() <= lim.max_step[i] + 1e-5,
                    "t={time}: {} stepped {} (max {})",
                    names[i],
                    v - p[i],
                    lim.max_step[i]
                );
            }
        }
        prev = Some(targets);
    }
    assert!(n > 0, "nothing was commanded");
}

/// The trip held, then the run ended as `escalation` says: holding with the motors on (never a
/// disable sent), or with torque off as the last thing sent.
fn ended_after_a_hold(report: &DeployReport, sent: &[Sent], what: &str, escalation: Escalation) {
    let e = &report.watchdog_events;
    assert!(
        matches!(e.first(), Some(WatchdogEvent::Hold { .. })),
        "{what}: {e:?}"
    );
    assert_eq!(e.len(), 2, "{what}: {e:?}");
    let disabled = sent.iter().any(|s| matches!(s, Sent::Disable { .. }));
    match escalation {
        Escalation::Hold => {
            assert!(
                matches!(e.last(), Some(WatchdogEvent::Held { .. })),
                "{what}: {e:?}"
            );
            assert!(!disabled, "{what}: the motors were disabled");
        }
        Escalation::Disable => {
            assert!(
                matches!(e.last(), Some(WatchdogEvent::Disable { .. })),
                "{what}: {e:?}"
            );
            assert!(
                matches!(sent.last(), Some(Sent::Disable { .. })),
                "{what}: the last thing the backend got was {:?}",
                sent.last()
            );
        }
    }
    let stopped = report.stopped.as_deref().unwrap_or("");
    assert!(stopped.contains(what), "expected '{what}' in '{stopped}'");
}

/// The default escalation: the run ended holding.
fn held_to_the_end(report: &DeployReport, sent: &[Sent], what: &str) {
    ended_after_a_hold(report, sent, what, Escalation::Hold);
}

/// After the trip every position command is the held target.
fn held_after_trip(sent: &[Sent]) {
    let positions: Vec<&Vec<f32>> = sent
        .iter()
        .filter_map(|s| match s {
            Sent::Positions { targets, .. } => Some(targets),
            _ => None,
        })
        .collect();
    let last = positions.last().unwrap();
    let k = positions
        .iter()
        .rposition(|p| p != last)
        .map_or(0, |i| i + 1);
    assert!(
        positions.len() - k >= 2,
        "the hold target was sent {} times",
        positions.len() - k
    );
}

#[test]
fn no_fault_runs_to_the_end_clamped_and_holding() {
    let (report, sent) = run(Fault::None, u64::MAX, None, 12);
    assert_eq!(report.stopped, None);
    assert_eq!(report.policy_ticks, 12);
    assert_eq!(report.startup_ticks, 3);
    assert!(report.policy_calls >= 3);
    assert!(
        report.safety_events > 0,
        "the wild actions must have been limited"
    );
    assert!(report.watchdog_events.is_empty());
    assert!(matches!(sent.first(), Some(Sent::Enable { .. })));
    // The normal end re-commands the last target and leaves the motors on.
    match &sent[sent.len() - 2..] {
        [Sent::Positions { targets: a, .. }, Sent::Positions { targets: b, .. }] => {
            assert_eq!(a, b)
        }
        other => panic!("the run ended with {other:?}"),
    }
}

#[test]
fn stale_state_holds_with_the_motors_on() {
    let (report, sent) = run(Fault::StaleState, 6, None, 40);
    held_to_the_end(&report, &sent, "joint state");
    held_after_trip(&sent);
    assert!(report.policy_ticks < 40);
}

#[test]
fn a_frozen_state_holds_with_the_motors_on() {
    // Fresh stamps on frozen values: the age check cannot see it; the frozen-state check does.
    let (report, sent) = run(Fault::FrozenState, 6, None, 60);
    held_to_the_end(&report, &sent, "frozen joint state");
    held_after_trip(&sent);
    assert!(report.policy_ticks < 60);
}

#[test]
fn stale_frames_hold_with_the_motors_on() {
    let (report, sent) = run(Fault::StaleFrames, 6, None, 60);
    held_to_the_end(&report, &sent, "camera 'ego' frame");
    held_after_trip(&sent);
}

#[test]
fn a_frozen_clock_holds_with_the_motors_on() {
    let (report, sent) = run(Fault::FrozenClock, 6, None, 40);
    held_to_the_end(&report, &sent, "clock stands");
    held_after_trip(&sent);
}

#[test]
fn a_dropped_connection_holds_and_never_disables() {
    let (report, sent) = run(Fault::Dropped, 6, None, 40);
    held_to_the_end(&report, &sent, "connection lost");
}

#[test]
fn ctrl_c_holds_with_the_motors_on() {
    let (report, sent) = run(Fault::CtrlC, 6, None, 40);
    held_to_the_end(&report, &sent, "interrupted");
    held_after_trip(&sent);
}

#[test]
fn a_blocked_arm_trips_the_tracking_error_and_holds() {
    let (report, sent) = run(Fault::Blocked, 6, None, 80);
    held_to_the_end(&report, &sent, "tracking error");
    held_after_trip(&sent);
    assert!(report.policy_ticks < 80);
}

#[test]
fn the_disable_escalation_cuts_torque_after_the_hold() {
    let (report, sent) = run_recorded(Fault::StaleState, 6, None, 40, None, Escalation::Disable);
    ended_after_a_hold(&report, &sent, "joint state", Escalation::Disable);
    held_after_trip(&sent);
    let (report, sent) = run_recorded(Fault::CtrlC, 6, None, 40, None, Escalation::Disable);
    ended_after_a_hold(&report, &sent, "interrupted", Escalation::Disable);
}

#[test]
fn a_nan_action_is_never_sent_and_stops_the_run() {
    let (report, sent) = run(Fault::None, u64::MAX, Some(2), 40);
    held_to_the_end(&report, &sent, "not a finite number");
    assert!(report.safety_events > 0);
}

#[test]
fn a_recorded_stopped_run_shows_why_it_stopped() {
    let dir = std::env::temp_dir().join(format!("idp3-safety-rec-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("stale.mcap");
    let (report, _) = run_recorded(
        Fault::StaleState,
        6,
        None,
        40,
        Some(path.clone()),
        Escalation::Hold,
    );
    assert_eq!(report.record.as_deref(), Some(path.as_path()));
    let (meta, frames) = idp3::record::read_episode(&path).unwrap();
    assert_eq!(meta.task, "deploy");
    let events: Vec<String> = frames
        .iter()
        .flat_map(|f| f.events.iter().map(|e| e.to_string()))
        .collect();
    let hold = events
        .iter()
        .position(|e| e.contains("\"hold\""))
        .expect("a hold event");
    let held = events
        .iter()
        .position(|e| e.contains("\"held\"") && e.contains("stale_state"))
        .expect("a held event");
    assert!(hold < held);
    assert!(!events.iter().any(|e| e.contains("\"disable\"")));
    assert!(events
        .iter()
        .any(|e| e.contains("StepLimited") || e.contains("PositionClamped")));
}
