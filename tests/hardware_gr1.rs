//! The GR1 backend against stand-ins: an in-process robot server behind the `Gr1Transport` trait
//! (state publication in degrees, command capture, the enable / gains / modes services, a dropped
//! connection), a loopback UDP Inspire hand, and, with `--features gr1`, the zenoh 0.11 stand-in
//! server on a loopback TCP port that starts and stops inside the test.

// Joint indices are the robot's; indexing reads closer to the protocol than iterators.
#![allow(clippy::needless_range_loop)]

use std::net::UdpSocket;
use std::sync::atomic::AtomicBool;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use idp3::deploy::{self, BackendKind, DeployConfig, DeployOptions};
use idp3::hardware::decorators::WithCamera;
use idp3::hardware::gr1::inspire::{self, HandLink, UdpHand};
use idp3::hardware::gr1::msgpack::{self, Value};
use idp3::hardware::gr1::protocol::{Gains, Topics};
use idp3::hardware::gr1::{Gr1Backend, Gr1Config, Gr1ControlMode, Gr1Transport, TransportError};
use idp3::hardware::gr1::{HandOrder, HandsConfig, InspireHands};
use idp3::hardware::realsense::{self, RawFrame, StreamCamera};
use idp3::hardware::{
    HalError, JointCommander, JointStateReader, ManualClock, MotorPower, PowerState,
};
use idp3::policy::{Observation, Policy, PolicyError};

#[derive(Default)]
struct Server {
    joints_deg: [f64; 32],
    enabled: bool,
    calls: Vec<(String, Option<Value>)>,
    commands: Vec<Vec<f64>>,
    subscribed: Vec<String>,
    dropped: bool,
    /// Publish a new state sample on every poll (a live server) or not (a frozen one).
    live: bool,
}

#[derive(Clone, Default)]
struct StandIn(Arc<Mutex<Server>>);

fn down() -> TransportError {
    TransportError::Disconnected("stand-in: link down".into())
}

impl Gr1Transport for StandIn {
    fn subscribe(&mut self, key: &str) -> Result<(), TransportError> {
        self.0.lock().unwrap().subscribed.push(key.into());
        Ok(())
    }

    fn take_latest(&mut self, key: &str) -> Result<Option<Vec<u8>>, TransportError> {
        let s = self.0.lock().unwrap();
        if s.dropped {
            return Err(down());
        }
        if key == "gr/joint/position" && s.live {
            return Ok(Some(msgpack::encode(&msgpack::ndarray_f64(&s.joints_deg))));
        }
        Ok(None)
    }

    fn publish(&mut self, key: &str, payload: &[u8]) -> Result<(), TransportError> {
        let mut s = self.0.lock().unwrap();
        if s.dropped {
            return Err(down());
        }
        assert_eq!(key, "gr/control/joints/position");
        let v = msgpack::to_f64_vec(&msgpack::decode(payload).unwrap()).unwrap();
        assert_eq!(v.len(), 32);
        if s.enabled {
            // The server servos the upper body; the legs are not driven (comm disabled).
            for i in 12..32 {
                s.joints_deg[i] = v[i].to_degrees();
            }
        }
        s.commands.push(v);
        Ok(())
    }

    fn query(&mut self, key: &str, value: Option<&[u8]>) -> Result<Vec<u8>, TransportError> {
        let mut s = self.0.lock().unwrap();
        if s.dropped {
            return Err(down());
        }
        if !key.starts_with("gr/robot/") && !key.starts_with("gr/control/") {
            return Err(TransportError::Timeout {
                key: key.into(),
                timeout_ms: 2000,
            });
        }
        let v = value.map(|b| msgpack::decode(b).unwrap());
        if key == "gr/control/enable" {
            s.enabled = v == Some(Value::from("ON"));
        }
        s.calls.push((key.into(), v));
        Ok(msgpack::encode(&Value::from("OK")))
    }
}

fn server() -> StandIn {
    let s = StandIn::default();
    {
        let mut g = s.0.lock().unwrap();
        g.live = true;
        for (i, q) in g.joints_deg.iter_mut().enumerate() {
            *q = i as f64 - 16.0;
        }
        // The upper body at iDP3's start pose-ish: elbows bent.
        g.joints_deg[21] = -90.0;
        g.joints_deg[28] = -90.0;
        g.joints_deg[19] = 5.0;
        g.joints_deg[26] = -5.0;
        g.joints_deg[13] = 0.0;
        g.joints_deg[12] = 0.0;
        g.joints_deg[14] = 0.0;
    }
    s
}

/// The robot server config of these tests: the stand-in's namespace `gr`.
fn robot_config() -> Gr1Config {
    Gr1Config {
        namespace: "gr".into(),
        ..Gr1Config::default()
    }
}

fn connect(s: &StandIn, gains: Option<Gains>) -> Gr1Backend<StandIn, ManualClock> {
    let cfg = Gr1Config {
        control_mode: match gains {
            Some(_) => Gr1ControlMode::Pd,
            None => Gr1ControlMode::Position,
        },
        gains,
        ..robot_config()
    };
    Gr1Backend::connect(s.clone(), cfg, InspireHands::none(), ManualClock::default()).unwrap()
}

#[test]
fn the_namespace_is_required_and_named_when_the_server_does_not_answer_under_it() {
    let s = server();
    let err = |cfg: Gr1Config| match Gr1Backend::connect(
        s.clone(),
        cfg,
        InspireHands::none(),
        ManualClock::default(),
    ) {
        Err(e) => e.to_string(),
        Ok(_) => panic!("connected"),
    };
    let e = err(Gr1Config::default());
    assert!(e.contains("`robot.namespace` is not set"), "{e}");
    assert!(e.contains("gr/daq"), "{e}");
    let e = err(Gr1Config {
        namespace: "gr/".into(),
        ..Gr1Config::default()
    });
    assert!(e.contains("no leading or trailing"), "{e}");
    // The stand-in serves `gr` only: under another namespace nothing answers.
    let e = err(Gr1Config {
        namespace: "gr/daq".into(),
        ..Gr1Config::default()
    });
    assert!(
        e.contains("gr/daq/robot/info did not answer") && e.contains("robot.namespace"),
        "{e}"
    );
}

#[test]
fn gains_and_the_control_mode_must_agree() {
    let gains = Gains {
        pd_control_kp: vec![0.2; 32],
        pd_control_kd: vec![0.02; 32],
    };
    let position_with_gains = Gr1Config {
        gains: Some(gains),
        ..robot_config()
    };
    let e = position_with_gains
        .check_for_robot()
        .unwrap_err()
        .to_string();
    assert!(e.contains("PD gains act only in PD mode"), "{e}");
    let pd_without = Gr1Config {
        control_mode: Gr1ControlMode::Pd,
        ..robot_config()
    };
    let e = pd_without.check_for_robot().unwrap_err().to_string();
    assert!(e.contains("needs `robot.gains`"), "{e}");
    assert!(robot_config().check_for_robot().is_ok());
}

#[test]
fn state_arrives_in_degrees_and_reads_in_radians() {
    let s = server();
    let mut b = connect(&s, None);
    {
        let g = s.0.lock().unwrap();
        assert_eq!(g.calls[0].0, "gr/robot/info");
        assert_eq!(g.subscribed, vec!["gr/joint/position", "gr/joint/velocity"]);
    }
    let st = b.read_joint_state().unwrap();
    assert_eq!(st.positions.len(), 32);
    assert!((st.positions[9] - (-90.0f64).to_radians() as f32).abs() < 1e-6);
    assert!((st.positions[7] - (5.0f64).to_radians() as f32).abs() < 1e-6);
    // No hands configured: the hand channels read open.
    assert!(st.positions[20..].iter().all(|u| *u == 1.0));
}

#[test]
fn enable_sets_modes_and_gains_then_holds_the_measured_pose() {
    let s = server();
    let gains = Gains {
        pd_control_kp: vec![0.2; 32],
        pd_control_kd: vec![0.02; 32],
    };
    let mut b = connect(&s, Some(gains.clone()));
    let targets = b.read_joint_state().unwrap().positions;
    // Nothing can be commanded before enabling.
    assert!(matches!(
        b.command_positions(&targets),
        Err(HalError::MotorsDisabled { .. })
    ));
    b.enable().unwrap();
    assert_eq!(b.power(), PowerState::Enabled);
    let g = s.0.lock().unwrap();
    let keys: Vec<&str> = g.calls.iter().map(|(k, _)| k.as_str()).collect();
    assert_eq!(
        keys,
        [
            "gr/robot/info",
            "gr/control/modes",
            "gr/control/gains",
            "gr/control/enable"
        ]
    );
    let modes = msgpack::to_f64_vec(g.calls[1].1.as_ref().unwrap()).unwrap();
    assert_eq!(&modes[..12], &[0.0; 12]);
    // PD mode (9): the gains act only there.
    assert_eq!(&modes[12..], &[9.0; 20]);
    let sent = Gains::decode("gains", &msgpack::encode(g.calls[2].1.as_ref().unwrap())).unwrap();
    assert_eq!(sent, gains);
    assert_eq!(g.calls[3].1, Some(Value::from("ON")));
    // Before enabling, the measured pose was published as the target: enabling moves nothing.
    assert_eq!(g.commands.len(), 1);
    for i in 12..32 {
        assert!((g.commands[0][i].to_degrees() - g.joints_deg[i]).abs() < 1e-9);
    }
}

#[test]
fn commands_are_radians_with_the_legs_echoed() {
    let s = server();
    let mut b = connect(&s, None);
    b.enable().unwrap();
    let mut t = b.read_joint_state().unwrap().positions;
    t[9] = -1.2; // left elbow
    t[0] = 0.1; // waist yaw
    b.command_positions(&t).unwrap();
    {
        let g = s.0.lock().unwrap();
        let c = g.commands.last().unwrap();
        assert!((c[21] - -1.2f64).abs() < 1e-6);
        assert!((c[12] - 0.1f64).abs() < 1e-6);
        // The legs carry their measured angles back (radians), never anything else.
        for (i, v) in c[..12].iter().enumerate() {
            assert!((v - (i as f64 - 16.0).to_radians()).abs() < 1e-12);
        }
    }
    let st = b.read_joint_state().unwrap();
    assert!((st.positions[9] - -1.2).abs() < 1e-6);
    b.disable().unwrap();
    assert_eq!(
        s.0.lock().unwrap().calls.last().unwrap().1,
        Some(Value::from("OFF"))
    );
    assert!(matches!(
        b.command_positions(&t),
        Err(HalError::MotorsDisabled { .. })
    ));
}

#[test]
fn a_dropped_connection_is_a_disconnect() {
    let s = server();
    let mut b = connect(&s, None);
    b.read_joint_state().unwrap();
    s.0.lock().unwrap().dropped = true;
    assert!(matches!(
        b.read_joint_state(),
        Err(HalError::Disconnected { .. })
    ));
}

#[test]
fn no_state_at_connect_times_out_cleanly() {
    let s = server();
    s.0.lock().unwrap().live = false;
    let cfg = robot_config();
    let e = Gr1Backend::connect(s, cfg, InspireHands::none(), ManualClock::default())
        .err()
        .unwrap();
    assert!(
        e.to_string()
            .contains("no joint state on gr/joint/position"),
        "{e}"
    );
}

/// How the loopback hand misbehaves.
#[derive(Clone, Copy, Default)]
struct HandFaults {
    /// Ignore every `n`-th request (a lost datagram); 0 = none.
    drop_every: usize,
    /// Answer this long after the request (ms).
    delay_ms: u64,
    /// Answer writes this long after the request (ms).
    write_delay_ms: u64,
}

/// What the loopback hand saw: every request datagram, and how many it ignored.
#[derive(Default)]
struct HandLog {
    requests: Vec<Vec<u8>>,
    dropped: usize,
}

/// A loopback Inspire hand as the RH56 behaves: answers ANGLE_ACT reads with its angles, ERROR
/// and STATUS reads with six bytes, and every write with the write reply (command and register
/// echoed, one status byte), applying ANGLE_SET writes; `faults` drops or delays datagrams.
fn spawn_hand_with(faults: HandFaults) -> (std::net::SocketAddr, Arc<Mutex<HandLog>>) {
    let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
    let addr = sock.local_addr().unwrap();
    let log: Arc<Mutex<HandLog>> = Arc::default();
    let log2 = log.clone();
    std::thread::spawn(move || {
        let mut units: [i16; 6] = [1000, 900, 800, 700, 600, 500];
        let mut buf = [0u8; 256];
        loop {
            let Ok((n, from)) = sock.recv_from(&mut buf) else {
                return;
            };
            let frame = buf[..n].to_vec();
            let count = {
                let mut l = log2.lock().unwrap();
                l.requests.push(frame.clone());
                l.requests.len()
            };
            if faults.drop_every > 0 && count % faults.drop_every == 0 {
                log2.lock().unwrap().dropped += 1;
                continue;
            }
            let Ok(f) = inspire::parse_frame(&frame, inspire::REQUEST_HEADER) else {
                continue;
            };
            let delay = match f.cmd {
                inspire::CMD_WRITE => faults.delay_ms + faults.write_delay_ms,
                _ => faults.delay_ms,
            };
            let reply = match (f.cmd, f.register) {
                (inspire::CMD_READ, inspire::ANGLE_ACT) => {
                    let data: Vec<u8> = units.iter().flat_map(|v| v.to_le_bytes()).collect();
                    inspire::reply_frame(f.id, inspire::CMD_READ, inspire::ANGLE_ACT, &data)
                }
                (inspire::CMD_READ, r @ (inspire::ERROR | inspire::STATUS)) => {
                    inspire::reply_frame(f.id, inspire::CMD_READ, r, &[0; 6])
                }
                (inspire::CMD_WRITE, r) => {
                    if r == inspire::ANGLE_SET {
                        for (k, c) in f.payload.chunks_exact(2).enumerate() {
                            units[k] = i16::from_le_bytes([c[0], c[1]]);
                        }
                    }
                    inspire::write_reply_frame(f.id, r)
                }
                _ => continue,
            };
            if delay > 0 {
                std::thread::sleep(Duration::from_millis(delay));
            }
            let _ = sock.send_to(&reply, from);
        }
    });
    (addr, log)
}

fn hand_link(addr: std::net::SocketAddr) -> Box<dyn HandLink> {
    Box::new(UdpHand::connect(addr).unwrap())
}

/// Generous timing for loopback on a loaded 2-core machine.
fn loopback_hands() -> HandsConfig {
    HandsConfig {
        timeout_ms: 200,
        tick_budget_ms: 2000,
        ..HandsConfig::default()
    }
}

#[test]
fn hands_over_loopback_udp() {
    let (addr, log) = spawn_hand_with(HandFaults::default());
    let hands = InspireHands::new(loopback_hands(), [Some(hand_link(addr)), None]);
    let s = server();
    let mut b = Gr1Backend::connect(s, robot_config(), hands, ManualClock::default()).unwrap();
    // Start-up: errors cleared, then the ERROR and STATUS registers read.
    {
        let l = log.lock().unwrap();
        assert_eq!(
            l.requests[0],
            inspire::write_frame(1, inspire::CLEAR_ERROR, &[1]).unwrap()
        );
        assert_eq!(l.requests[1], inspire::read_frame(1, inspire::ERROR, 6));
        assert_eq!(l.requests[2], inspire::read_frame(1, inspire::STATUS, 6));
    }
    let st = b.read_joint_state().unwrap();
    assert_eq!(&st.positions[20..26], &[1.0, 0.9, 0.8, 0.7, 0.6, 0.5]);
    assert_eq!(&st.positions[26..], &[1.0; 6]);
    b.enable().unwrap();
    let mut t = st.positions.clone();
    t[20..26].copy_from_slice(&[0.0, 0.25, 0.5, 0.75, 1.0, 0.123]);
    b.command_positions(&t).unwrap();
    // The write's reply was read with the write, so the next read gets the angles, not it.
    let st = b.read_joint_state().unwrap();
    assert_eq!(&st.positions[20..26], &[0.0, 0.25, 0.5, 0.75, 1.0, 0.123]);
    let stats = b.hand_stats()[0].clone().unwrap();
    assert_eq!(
        (stats.failures, stats.retries, stats.stale),
        (0, 0, 0),
        "{stats:?}"
    );
    assert_eq!(stats.errors, vec![0; 6]);
    let l = log.lock().unwrap();
    let write = l
        .requests
        .iter()
        .find(|f| f[4] == inspire::CMD_WRITE && f[5..7] == inspire::ANGLE_SET.to_le_bytes())
        .expect("an ANGLE_SET write");
    assert_eq!(
        write,
        &inspire::angle_set_frame(1, &[0.0, 0.25, 0.5, 0.75, 1.0, 0.123]).unwrap()
    );
}

#[test]
fn the_idp3_command_order_sends_the_first_hand_block_to_the_right_hand() {
    // iDP3's deploy calls send_hand_cmd(hand[6:], hand[:6]) with the signature (left, right):
    // the action's first hand block drives the right endpoint. Reads stay left, then right.
    let (left, _) = spawn_hand_with(HandFaults::default());
    let (right, _) = spawn_hand_with(HandFaults::default());
    for (order, expect_left, expect_right) in [
        (HandOrder::BySide, [0.1; 6], [0.9; 6]),
        (HandOrder::Idp3, [0.9; 6], [0.1; 6]),
    ] {
        let config = HandsConfig {
            command_order: order,
            ..loopback_hands()
        };
        let mut hands = InspireHands::new(config, [Some(hand_link(left)), Some(hand_link(right))]);
        hands.command([[0.1; 6], [0.9; 6]]).unwrap();
        hands.read().unwrap();
        assert_eq!(hands.openings(), [expect_left, expect_right], "{order:?}");
    }
}

#[test]
fn the_hands_start_with_the_configured_speed_and_force() {
    let (addr, log) = spawn_hand_with(HandFaults::default());
    let config = HandsConfig {
        speed: Some([1000, 900, 800, 700, 600, 500]),
        force: Some([500; 6]),
        ..loopback_hands()
    };
    let mut hands = InspireHands::new(config, [None, Some(hand_link(addr))]);
    hands.start().unwrap();
    let l = log.lock().unwrap();
    let speed: Vec<u8> = [1000u16, 900, 800, 700, 600, 500]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    assert_eq!(
        l.requests[1],
        inspire::write_frame(1, inspire::SPEED_SET, &speed).unwrap()
    );
    let force: Vec<u8> = [500u16; 6].iter().flat_map(|v| v.to_le_bytes()).collect();
    assert_eq!(
        l.requests[2],
        inspire::write_frame(1, inspire::FORCE_SET, &force).unwrap()
    );
}

#[test]
fn a_lost_datagram_is_retried_within_the_tick() {
    // Every third request is lost: each is sent again at once, and nothing fails.
    let (addr, log) = spawn_hand_with(HandFaults {
        drop_every: 3,
        ..HandFaults::default()
    });
    let config = HandsConfig {
        timeout_ms: 50,
        ..loopback_hands()
    };
    let mut hands = InspireHands::new(config, [Some(hand_link(addr)), None]);
    hands.start().unwrap();
    for k in 0..20 {
        hands.read().unwrap();
        let u = 0.05 * k as f32;
        hands.command([[u; 6], [1.0; 6]]).unwrap();
    }
    hands.read().unwrap();
    assert_eq!(hands.openings()[0], [0.95; 6]);
    let stats = hands.stats()[0].clone().unwrap();
    println!(
        "loopback hand, every third datagram lost: {:.3} ms mean, {:.3} ms max I/O per tick",
        stats.io_ms_total / stats.ticks as f64,
        stats.io_ms_max
    );
    let dropped = log.lock().unwrap().dropped as u64;
    assert!(dropped >= 10, "{dropped}");
    assert_eq!(stats.failures, 0, "{stats:?}");
    // A lost health read (ERROR / STATUS, every 15 ticks) is counted, not retried.
    assert_eq!(stats.health_reads, 1, "{stats:?}");
    assert_eq!(stats.retries + stats.health_misses, dropped, "{stats:?}");
}

#[test]
fn a_slow_hand_costs_at_most_the_tick_budget_and_ends_the_run_only_after_repeated_failures() {
    // The hand answers 60 ms late. One try waits 30 ms and a request may be tried twice, so
    // unbounded each exchange would take 60 ms and a tick 120; the tick allows 10 ms for each
    // direction instead. Every exchange fails, the openings hold their last value.
    let (addr, _log) = spawn_hand_with(HandFaults {
        delay_ms: 60,
        ..HandFaults::default()
    });
    let config = HandsConfig {
        timeout_ms: 30,
        retries: 1,
        tick_budget_ms: 20,
        max_consecutive_failures: 4,
        ..HandsConfig::default()
    };
    let mut hands = InspireHands::new(config, [Some(hand_link(addr)), None]);
    let t0 = std::time::Instant::now();
    hands.read().unwrap();
    hands.command([[0.3; 6], [1.0; 6]]).unwrap();
    hands.read().unwrap();
    let e = hands.command([[0.3; 6], [1.0; 6]]).unwrap_err();
    let wall = t0.elapsed().as_secs_f64() * 1e3;
    assert!(e.to_string().contains("left hand"), "{e}");
    assert!(e.to_string().contains("4 exchanges in a row"), "{e}");
    assert_eq!(hands.openings()[0], [1.0; 6], "the last openings hold");
    let stats = hands.stats()[0].clone().unwrap();
    assert_eq!(stats.failures, 4);
    // About 20 ms per tick (the margin is for a loaded machine's scheduling), never 120.
    assert!(stats.io_ms_max < 60.0, "{stats:?}");
    assert!(wall < 160.0, "{wall} ms");
}

#[test]
fn a_late_write_reply_is_dropped_not_read_as_the_angles() {
    // The write's reply comes after its try gave up; the next read sees it first and must skip
    // it (wrong command) and take the angle reply that follows.
    let (addr, _log) = spawn_hand_with(HandFaults {
        write_delay_ms: 40,
        ..HandFaults::default()
    });
    let config = HandsConfig {
        timeout_ms: 10,
        retries: 0,
        tick_budget_ms: 2000,
        ..HandsConfig::default()
    };
    let mut hands = InspireHands::new(config, [Some(hand_link(addr)), None]);
    hands.command([[0.5; 6], [1.0; 6]]).unwrap();
    std::thread::sleep(Duration::from_millis(80));
    hands.read().unwrap();
    // The write did arrive: the angles read back are the commanded ones.
    assert_eq!(hands.openings()[0], [0.5; 6]);
    let stats = hands.stats()[0].clone().unwrap();
    assert_eq!(stats.failures, 1, "{stats:?}");
    assert_eq!(stats.stale, 1, "{stats:?}");
}

/// Plays the measured pose back, slightly moved.
struct Nudge;

impl Policy for Nudge {
    fn reset(&mut self) {}
    fn observe(&mut self, _obs: &Observation) -> Result<(), PolicyError> {
        Ok(())
    }
    fn n_obs_steps(&self) -> usize {
        2
    }
    fn num_points(&self) -> usize {
        16
    }
    fn act(&mut self, obs: &Observation) -> Result<Vec<Vec<f32>>, PolicyError> {
        let mut a = vec![0.0f32; 25];
        a[6] = obs.state[9] + 0.01; // left elbow
        a[13..].fill(1.0);
        Ok(vec![a; 4])
    }
}

/// A recorded camera stream of `n` identical flat frames.
fn recorded_stream(n: usize) -> Vec<u8> {
    let intr = idp3::sensor::L515Mode::Qvga.intrinsics();
    let px = intr.pixels();
    let frame = RawFrame {
        header: realsense::FrameHeader {
            width: intr.width,
            height: intr.height,
            fx: intr.fx,
            fy: intr.fy,
            cx: intr.cx,
            cy: intr.cy,
            depth_scale: realsense::L515_DEPTH_SCALE,
            has_color: false,
        },
        depth: vec![2400; px],
        color: None,
    };
    let mut out = Vec::new();
    for _ in 0..n {
        realsense::write_frame(&mut out, &frame).unwrap();
    }
    out
}

/// A camera that plays `n` recorded frames, all read at once (then the latest stays).
fn recorded_camera(n: usize) -> StreamCamera {
    let mut camera = StreamCamera::from_reader("ego", std::io::Cursor::new(recorded_stream(n)));
    camera.join_reader();
    camera
}

/// Deployment options for the stand-in server: a short start-up, and a frame age limit that the
/// recorded frame (read once; on the manual clock its age is real time, small) never reaches.
fn stand_in_options(steps: u64) -> DeployOptions {
    let mut cfg = DeployConfig::embedded().unwrap();
    cfg.startup_seconds = 0.2;
    cfg.watchdog.frame_max_age = 60.0;
    DeployOptions {
        backend: BackendKind::Gr1,
        checkpoint: "unused".into(),
        config: cfg,
        steps,
        dry_run: false,
        record: None,
        seed: 0,
        live: None,
    }
}

#[test]
fn deploy_on_the_stand_in_then_the_link_drops() {
    let s = server();
    let body = connect(&s, None);
    let backend = WithCamera {
        inner: body,
        camera: recorded_camera(2),
    };
    let opts = stand_in_options(6);
    let report =
        deploy::drive(backend, &mut Nudge, &opts, Arc::new(AtomicBool::new(false))).unwrap();
    assert_eq!(report.stopped, None, "{report:?}");
    assert_eq!(report.policy_ticks, 6);
    let before = s.0.lock().unwrap().commands.len();
    assert!(before >= 1 + 3 + 6);

    // Again, with the link dropping mid-run: hold, then disable (both fail on a dead link, and
    // the report says so), and nothing more is published.
    let s2 = server();
    let body = connect(&s2, None);
    let backend = WithCamera {
        camera: recorded_camera(1),
        inner: DropAfter {
            inner: body,
            server: s2.clone(),
            after: 5,
            reads: 0,
        },
    };
    let report =
        deploy::drive(backend, &mut Nudge, &opts, Arc::new(AtomicBool::new(false))).unwrap();
    let stopped = report.stopped.unwrap();
    assert!(stopped.contains("connection lost"), "{stopped}");
    let g = s2.0.lock().unwrap();
    assert!(g.dropped);
    assert!(g.enabled, "the stand-in never got OFF: its link was down");
}

/// The deploy loop on the stand-in server with two stand-in hands that answer every write, for
/// 300 ticks.
fn deploy_with_hands(faults: HandFaults) -> (deploy::DeployReport, usize) {
    let (left, left_log) = spawn_hand_with(faults);
    let (right, right_log) = spawn_hand_with(faults);
    let hands = InspireHands::new(
        loopback_hands(),
        [Some(hand_link(left)), Some(hand_link(right))],
    );
    let s = server();
    let body = Gr1Backend::connect(s, robot_config(), hands, ManualClock::default()).unwrap();
    let backend = WithCamera {
        inner: body,
        camera: recorded_camera(2),
    };
    let opts = stand_in_options(300);
    let report =
        deploy::drive(backend, &mut Nudge, &opts, Arc::new(AtomicBool::new(false))).unwrap();
    let dropped = left_log.lock().unwrap().dropped + right_log.lock().unwrap().dropped;
    (report, dropped)
}

#[test]
fn the_deploy_loop_with_answering_hands_runs_300_ticks_without_a_trip() {
    let (report, _) = deploy_with_hands(HandFaults::default());
    assert_eq!(report.stopped, None, "{report:?}");
    assert_eq!(report.policy_ticks, 300);
    assert!(report.watchdog_events.is_empty(), "{report:?}");
    // The report carries each hand's link counters, and the health registers were read again
    // about every 15 ticks during the run, all answered.
    let links = report.links.as_ref().expect("the GR1 reports its hands");
    for hand in ["left_hand", "right_hand"] {
        let h = &links[hand];
        assert_eq!(h["failures"], 0, "{links}");
        let reads = h["health_reads"].as_u64().unwrap();
        assert!((18..=25).contains(&reads), "{hand}: {reads} health reads");
        assert_eq!(h["health_misses"], 0, "{links}");
        assert_eq!(h["errors"].as_array().unwrap().len(), 6, "{links}");
    }
}

#[test]
fn one_lost_hand_datagram_in_fifty_holds_nothing() {
    let (report, dropped) = deploy_with_hands(HandFaults {
        drop_every: 50,
        ..HandFaults::default()
    });
    assert!(dropped >= 20, "{dropped}");
    assert_eq!(report.stopped, None, "{report:?}");
    assert_eq!(report.policy_ticks, 300);
    assert!(report.watchdog_events.is_empty(), "{report:?}");
    // Each lost datagram shows in the report as a retry (or, past the tick's share, a failure).
    let links = report.links.as_ref().expect("the GR1 reports its hands");
    let counted: u64 = ["left_hand", "right_hand"]
        .iter()
        .map(|h| {
            links[h]["retries"].as_u64().unwrap() + links[h]["health_misses"].as_u64().unwrap()
        })
        .sum();
    assert!(
        counted >= dropped as u64 / 2,
        "{counted} retries for {dropped} drops: {links}"
    );
}

/// Drops the stand-in's link after `after` state reads.
struct DropAfter {
    inner: Gr1Backend<StandIn, ManualClock>,
    server: StandIn,
    after: u32,
    reads: u32,
}

impl JointStateReader for DropAfter {
    fn read_joint_state(&mut self) -> Result<idp3::hardware::JointState, HalError> {
        self.reads += 1;
        if self.reads > self.after {
            self.server.0.lock().unwrap().dropped = true;
        }
        self.inner.read_joint_state()
    }
}

impl JointCommander for DropAfter {
    fn command_positions(&mut self, targets: &[f32]) -> Result<(), HalError> {
        self.inner.command_positions(targets)
    }
}

impl idp3::hardware::Clock for DropAfter {
    fn now(&self) -> f64 {
        self.inner.now()
    }
    fn wait_until(&mut self, t: f64) -> Result<(), HalError> {
        self.inner.wait_until(t)
    }
}

impl idp3::hardware::GroundTruth for DropAfter {}

impl idp3::hardware::Diagnostics for DropAfter {}

impl idp3::hardware::RobotBackend for DropAfter {
    fn name(&self) -> &str {
        "gr1"
    }
    fn layout(&self) -> &idp3::robot::JointLayout {
        self.inner.layout()
    }
}

impl MotorPower for DropAfter {
    fn enable(&mut self) -> Result<(), HalError> {
        self.inner.enable()
    }
    fn hold(&mut self) -> Result<(), HalError> {
        self.inner.hold()
    }
    fn disable(&mut self) -> Result<(), HalError> {
        self.inner.disable()
    }
    fn power(&self) -> PowerState {
        self.inner.power()
    }
}

#[test]
fn topics_follow_the_namespace() {
    let t = Topics {
        namespace: "gr/robot7".into(),
    };
    assert_eq!(t.joint_position(), "gr/robot7/joint/position");
}

/// The zenoh 0.11 path on loopback: a stand-in server listening on 127.0.0.1, the real
/// transport connecting to it. Run with `cargo test --release --features gr1 --test hardware_gr1`.
#[cfg(feature = "gr1")]
#[test]
fn zenoh_loopback_stand_in_server() {
    use idp3::hardware::gr1::zenoh_transport::{StandInServer, ZenohTransport};
    use idp3::hardware::WallClock;

    let port = {
        let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        l.local_addr().unwrap().port()
    };
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let mut deg = [0.0f64; 32];
    deg[21] = -90.0;
    let mut server = StandInServer::start(&endpoint, &Topics::default(), deg).unwrap();
    let transport = ZenohTransport::connect(&endpoint, Duration::from_secs(5)).unwrap();
    let cfg = Gr1Config {
        first_state_timeout: 30.0,
        ..robot_config()
    };
    let mut b =
        Gr1Backend::connect(transport, cfg, InspireHands::none(), WallClock::default()).unwrap();
    let st = b.read_joint_state().unwrap();
    assert!((st.positions[9] - (-90.0f64).to_radians() as f32).abs() < 1e-6);
    b.enable().unwrap();
    let mut t = st.positions.clone();
    t[9] = -1.0;
    b.command_positions(&t).unwrap();
    b.disable().unwrap();
    let log = server.log.lock().unwrap().clone();
    let keys: Vec<&str> = log.calls.iter().map(|(k, _)| k.as_str()).collect();
    assert_eq!(
        keys,
        [
            "gr/robot/info",
            "gr/control/modes",
            "gr/control/enable",
            "gr/control/enable"
        ]
    );
    assert!(!log.enabled);
    server.stop();
}
