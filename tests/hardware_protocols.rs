//! Golden byte tests of the robot protocols: MessagePack and msgpack-numpy as the Fourier robot
//! server speaks them, the GR1 joint mapping, and the Inspire hand frames with their checksums.
//! The byte strings are written out by hand from the specs (the msgpack spec, msgpack-numpy's
//! ndarray map, the Inspire frame layout of reference section 3.7); a cross-check against Python's
//! `msgpack` + `msgpack_numpy` runs where those are installed and says it skipped otherwise.

use idp3::hardware::gr1::inspire::{self, InspireError};
use idp3::hardware::gr1::msgpack::{self, MsgpackError, Value};
use idp3::hardware::gr1::protocol::{self, ControlMode, Gains, Gr1Command, Topics, UpperBody};
use idp3::robot::layout::STATE_CHANNELS;

fn hex(s: &str) -> Vec<u8> {
    let s: String = s.chars().filter(|c| !c.is_whitespace()).collect();
    (0..s.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap())
        .collect()
}

#[test]
fn msgpack_scalars_use_the_smallest_encoding() {
    let cases: &[(Value, &str)] = &[
        (Value::Nil, "c0"),
        (Value::Boolean(false), "c2"),
        (Value::Boolean(true), "c3"),
        (Value::from(0), "00"),
        (Value::from(127), "7f"),
        (Value::from(128), "cc 80"),
        (Value::from(300), "cd 01 2c"),
        (Value::from(70000), "ce 00 01 11 70"),
        (Value::from(-1), "ff"),
        (Value::from(-32), "e0"),
        (Value::from(-33), "d0 df"),
        (Value::from(-40), "d0 d8"),
        (Value::from(-200), "d1 ff 38"),
        (Value::F64(0.5), "cb 3f e0 00 00 00 00 00 00"),
        (Value::F32(1.5), "ca 3f c0 00 00"),
        (Value::from("ON"), "a2 4f 4e"),
        (Value::from("OFF"), "a3 4f 46 46"),
        (Value::Binary(vec![]), "c4 00"),
        (Value::Binary(vec![1, 2]), "c4 02 01 02"),
    ];
    for (v, h) in cases {
        assert_eq!(msgpack::encode(v), hex(h), "{v:?}");
        assert_eq!(&msgpack::decode(&hex(h)).unwrap(), v, "{h}");
    }
    // str8 from 32 bytes on.
    let long = "x".repeat(32);
    let enc = msgpack::encode(&Value::from(long.as_str()));
    assert_eq!(&enc[..2], &[0xd9, 32]);
    assert_eq!(msgpack::decode(&enc).unwrap(), Value::from(long.as_str()));
}

#[test]
fn msgpack_map_and_array_golden() {
    // {"position": [0.5, 1, -1, 300, -40, true, nil]} as msgpack.packb writes it.
    let v = Value::Map(vec![(
        Value::from("position"),
        Value::Array(vec![
            Value::F64(0.5),
            Value::from(1),
            Value::from(-1),
            Value::from(300),
            Value::from(-40),
            Value::Boolean(true),
            Value::Nil,
        ]),
    )]);
    let golden = hex("81 a8 706f736974696f6e 97 cb3fe0000000000000 01 ff cd012c d0d8 c3 c0");
    assert_eq!(msgpack::encode(&v), golden);
    assert_eq!(msgpack::decode(&golden).unwrap(), v);
    // array16 from 16 elements on.
    let a = Value::Array(vec![Value::Nil; 16]);
    assert_eq!(&msgpack::encode(&a)[..3], &[0xdc, 0x00, 0x10]);
}

#[test]
fn msgpack_errors_name_the_byte() {
    use std::error::Error as _;
    // A float64 cut after two of its eight bytes: the decoder stops at the end of the input.
    let e = msgpack::decode(&hex("cb 3f e0")).unwrap_err();
    assert!(matches!(e, MsgpackError::Decode { at: 3, .. }), "{e:?}");
    assert!(e.to_string().contains("byte 3"), "{e}");
    assert!(e.source().is_some(), "the decoder's reason is kept");
    // 0xc1, the one reserved type byte, reads as nil (as rmpv decodes it); a joint vector
    // holding it is refused by the number check, naming the element.
    let v = msgpack::decode(&hex("92 01 c1")).unwrap();
    let e = msgpack::to_f64_vec(&v).unwrap_err();
    assert!(e.to_string().contains("element 1 is nil"), "{e}");
    assert_eq!(
        msgpack::decode(&hex("01 02")),
        Err(MsgpackError::Trailing { at: 1, extra: 1 })
    );
    assert_eq!(
        msgpack::decode(&hex("a2 ff fe")),
        Err(MsgpackError::BadUtf8 { bytes: 2 })
    );
    // Nesting beyond the limit is refused, not recursed into.
    let deep = vec![0x91u8; 100];
    let e = msgpack::decode(&deep).unwrap_err();
    assert!(matches!(
        e,
        MsgpackError::Decode {
            source: rmpv::decode::Error::DepthLimitExceeded,
            ..
        }
    ));
    // Well beyond the server's two levels is still fine.
    let ok = [vec![0x91u8; 8], vec![0xc0]].concat();
    assert!(msgpack::decode(&ok).is_ok());
}

/// `msgpack.packb(np.array([1.5, -2.0]))` after `msgpack_numpy.patch()`: bin keys, "<f8" as str,
/// kind as empty bin, shape as an array, data as bin.
const ND_1_5_M2: &str = "85 c402 6e64 c3 c404 74797065 a3 3c6638 c404 6b696e64 c400 \
     c405 7368617065 91 02 c404 64617461 c410 000000000000f83f 00000000000000c0";

#[test]
fn msgpack_numpy_ndarray_golden() {
    let enc = msgpack::encode(&msgpack::ndarray_f64(&[1.5, -2.0]));
    assert_eq!(enc, hex(ND_1_5_M2));
    let back = msgpack::to_f64_vec(&msgpack::decode(&enc).unwrap()).unwrap();
    assert_eq!(back, vec![1.5, -2.0]);
    // A float32 ndarray and a plain list decode to the same numbers.
    let f4 = hex(
        "85 c402 6e64 c3 c404 74797065 a3 3c6634 c404 6b696e64 c400 \
         c405 7368617065 91 02 c404 64617461 c408 0000c03f 000000c0",
    );
    assert_eq!(
        msgpack::to_f64_vec(&msgpack::decode(&f4).unwrap()).unwrap(),
        vec![1.5, -2.0]
    );
    assert_eq!(
        msgpack::to_f64_vec(&msgpack::decode(&hex("92 cb3ff8000000000000 fe")).unwrap()).unwrap(),
        vec![1.5, -2.0]
    );
    // A data length that disagrees with the shape is named.
    let mut bad = hex(ND_1_5_M2);
    bad.truncate(bad.len() - 8);
    let n = bad.len();
    bad[n - 9] = 0x08;
    let err = msgpack::to_f64_vec(&msgpack::decode(&bad).unwrap()).unwrap_err();
    assert!(err.to_string().contains("8 bytes"), "{err}");
}

#[test]
fn a_32_joint_command_is_an_ndarray_with_bin16_data() {
    let legs_deg: Vec<f64> = (0..12).map(|i| i as f64 * 10.0).collect();
    let mut state = legs_deg.clone();
    state.extend((0..20).map(|i| -(i as f64)));
    let payload = msgpack::encode(&msgpack::ndarray_f64(&state));
    let decoded = protocol::decode_joint_state("gr/joint/position", &payload).unwrap();
    assert_eq!(decoded.legs.degrees().to_vec(), legs_deg);
    assert!((decoded.upper_rad[1] - (-1.0f64).to_radians()).abs() < 1e-15);

    let upper = UpperBody(std::array::from_fn(|i| i as f64 * 0.01));
    let cmd = Gr1Command::new(&upper, &decoded.legs);
    // The legs carry their own measured angles back, converted to radians.
    for (sent, measured) in cmd.values()[..12].iter().zip(&legs_deg) {
        assert_eq!(*sent, measured.to_radians());
    }
    assert_eq!(cmd.values()[12..], upper.0);
    let bytes = cmd.encode();
    let header = hex(
        "85 c402 6e64 c3 c404 74797065 a3 3c6638 c404 6b696e64 c400 \
         c405 7368617065 91 20 c404 64617461 c5 0100",
    );
    assert_eq!(&bytes[..header.len()], &header[..]);
    assert_eq!(bytes.len(), header.len() + 256);
    assert_eq!(
        &bytes[header.len() + 13 * 8..header.len() + 14 * 8],
        &0.01f64.to_le_bytes()
    );
}

#[test]
fn state_payload_errors_name_topic_and_joint() {
    let short = msgpack::encode(&msgpack::f64_array(&[0.0; 31]));
    let e = protocol::decode_joint_state("gr/joint/position", &short).unwrap_err();
    assert_eq!(
        e.to_string(),
        "topic gr/joint/position: 31 values, the robot has 32 joints"
    );
    let mut v = vec![0.0; 32];
    v[21] = f64::NAN;
    let nan = msgpack::encode(&msgpack::ndarray_f64(&v));
    let e = protocol::decode_joint_state("gr/joint/position", &nan).unwrap_err();
    assert!(
        e.to_string().contains("joint 21 ('left_elbow_pitch')"),
        "{e}"
    );
}

#[test]
fn the_robot_joint_mapping_matches_our_state_channels() {
    for (i, name) in STATE_CHANNELS.iter().enumerate().take(20) {
        assert_eq!(protocol::robot_index(name), Some(12 + i), "{name}");
    }
    for name in &STATE_CHANNELS[20..] {
        assert_eq!(protocol::robot_index(name), None, "{name}");
    }
    assert_eq!(protocol::robot_index("left_knee_pitch"), None);
    assert!((0..12).all(protocol::is_leg));
    assert!(!(12..32).any(protocol::is_leg));
}

#[test]
fn topics_and_services() {
    let t = Topics::default();
    assert_eq!(t.joint_position(), "gr/joint/position");
    assert_eq!(t.joint_velocity(), "gr/joint/velocity");
    assert_eq!(t.command_position(), "gr/control/joints/position");
    assert_eq!(t.enable(), "gr/control/enable");
    assert_eq!(t.gains(), "gr/control/gains");
    assert_eq!(t.modes(), "gr/control/modes");
    assert_eq!(t.info(), "gr/robot/info");
    assert_eq!(protocol::encode_enable(true), hex("a2 4f4e"));
    assert_eq!(protocol::encode_enable(false), hex("a3 4f4646"));
    // 12 legs at NONE (0), 20 upper joints at POSITION (4): array16 is not needed for 32 elements.
    let modes = protocol::encode_modes(ControlMode::Position);
    let mut golden = hex("dc 0020");
    golden.extend([0u8; 12]);
    golden.extend([4u8; 20]);
    assert_eq!(modes, golden);
    let g = Gains {
        pd_control_kp: vec![0.2; 32],
        pd_control_kd: vec![0.02; 32],
    };
    assert_eq!(Gains::decode("gr/control/gains", &g.encode()).unwrap(), g);
}

#[test]
fn inspire_angle_set_golden() {
    // All open (1000 = 0x03e8): EB 90 | id 01 | len 0F | write 12 | 1486 = CE 05 | 6 x E8 03 | sum.
    // Checksum: 01+0F+12+CE+05 = F5; 6 x (E8+03) = 0x582; F5 + 582 = 0x677 -> 0x77.
    let f = inspire::angle_set_frame(1, &[1.0; 6]).unwrap();
    assert_eq!(
        f,
        hex("EB90 01 0F 12 CE05 E803 E803 E803 E803 E803 E803 77")
    );
    assert_eq!(f.len(), 20);
    // Mixed: 0, 500, 1000, 250, 123, 999 -> 0000 F401 E803 FA00 7B00 E703; sum of data bytes
    // 0x43F, + F5 = 0x534 -> 0x34.
    let f = inspire::angle_set_frame(1, &[0.0, 0.5, 1.0, 0.25, 0.123, 0.999]).unwrap();
    assert_eq!(
        f,
        hex("EB90 01 0F 12 CE05 0000 F401 E803 FA00 7B00 E703 34")
    );
    // Hand id 2 changes the id byte and the checksum by one.
    let f2 = inspire::angle_set_frame(2, &[1.0; 6]).unwrap();
    assert_eq!((f2[2], f2[19]), (0x02, 0x78));
    assert!(matches!(
        inspire::angle_set_frame(1, &[1.0, 1.0, f32::NAN, 1.0, 1.0, 1.0]),
        Err(InspireError::BadOpening { index: 2, value }) if value.is_nan()
    ));
    assert!(matches!(
        inspire::angle_set_frame(1, &[1.0, 1.0, 1.2, 1.0, 1.0, 1.0]),
        Err(InspireError::BadOpening { index: 2, .. })
    ));
}

#[test]
fn inspire_angle_read_golden() {
    // EB 90 | 01 | len 04 | read 11 | 1546 = 0A 06 | 12 bytes = 0C | 01+04+11+0A+06+0C = 0x32.
    assert_eq!(
        inspire::angle_read_frame(1),
        hex("EB90 01 04 11 0A06 0C 32")
    );
    // The hand's reply: 90 EB | 01 | 0F | 11 | 0A 06 | six values | checksum.
    // Values 1000, 0, 500, 999, 250, 1 -> E803 0000 F401 E703 FA00 0100;
    // 01+0F+11+0A+06 = 0x31; data sum = E8+03+F4+01+E7+03+FA+01 = 0x3C5; 0x3F6 -> 0xF6.
    let reply = hex("90EB 01 0F 11 0A06 E803 0000 F401 E703 FA00 0100 F6");
    assert_eq!(reply.len(), 20);
    let units = inspire::parse_angle_reply(&reply, 1).unwrap();
    assert_eq!(units, [1000, 0, 500, 999, 250, 1]);
    assert_eq!(
        inspire::units_to_openings(&units),
        [1.0, 0.0, 0.5, 0.999, 0.25, 0.001]
    );
    assert_eq!(
        inspire::reply_frame(1, inspire::CMD_READ, inspire::ANGLE_ACT, &reply[7..19]),
        reply
    );
}

#[test]
fn inspire_errors_name_the_byte() {
    let good = hex("90EB 01 0F 11 0A06 E803 0000 F401 E703 FA00 0100 F6");
    let mut bad = good.clone();
    bad[19] = 0xF7;
    assert_eq!(
        inspire::parse_angle_reply(&bad, 1),
        Err(InspireError::BadChecksum {
            byte: 19,
            got: 0xF7,
            expected: 0xF6
        })
    );
    let e = inspire::parse_angle_reply(&bad, 1).unwrap_err();
    assert_eq!(
        e.to_string(),
        "inspire frame byte 19: checksum 0xf7, computed 0xf6"
    );
    let mut bad = good.clone();
    bad[1] = 0x90;
    assert_eq!(
        inspire::parse_angle_reply(&bad, 1),
        Err(InspireError::BadHeader {
            byte: 1,
            got: 0x90,
            expected: 0xEB
        })
    );
    assert!(matches!(
        inspire::parse_angle_reply(&good[..19], 1),
        Err(InspireError::BadLength {
            field: 0x0F,
            expected_total: 20,
            got: 19
        })
    ));
    assert_eq!(
        inspire::parse_angle_reply(&good, 2),
        Err(InspireError::WrongId {
            got: 1,
            expected: 2
        })
    );
    assert!(matches!(
        inspire::parse_angle_reply(&good[..5], 1),
        Err(InspireError::TooShort { len: 5, .. })
    ));
    let write_reply = inspire::reply_frame(1, inspire::CMD_WRITE, inspire::ANGLE_SET, &[1]);
    assert!(matches!(
        inspire::parse_angle_reply(&write_reply, 1),
        Err(InspireError::WrongCommand { got: 0x12, .. })
    ));
}

/// The same values encoded by Python's msgpack + msgpack_numpy must be byte-identical to ours.
#[test]
fn python_msgpack_numpy_cross_check() {
    let script = r#"
import sys
try:
    import msgpack, msgpack_numpy, numpy as np
except Exception as e:
    print("SKIP", e); sys.exit(0)
msgpack_numpy.patch()
vals = [i * 0.25 - 3.0 for i in range(32)]
print(msgpack.packb(np.array(vals, dtype='<f8')).hex())
print(msgpack.packb({"position": [0.5, 1, -1, 300, -40, True, None]}).hex())
print(msgpack.packb("OFF").hex())
"#;
    let out = match std::process::Command::new("python3")
        .arg("-c")
        .arg(script)
        .output()
    {
        Ok(o) if o.status.success() => String::from_utf8_lossy(&o.stdout).into_owned(),
        _ => {
            eprintln!("skipped: python3 is not available");
            return;
        }
    };
    if out.starts_with("SKIP") {
        eprintln!("skipped: {}", out.trim());
        return;
    }
    let lines: Vec<&str> = out.lines().collect();
    let vals: Vec<f64> = (0..32).map(|i| i as f64 * 0.25 - 3.0).collect();
    assert_eq!(msgpack::encode(&msgpack::ndarray_f64(&vals)), hex(lines[0]));
    assert_eq!(
        msgpack::to_f64_vec(&msgpack::decode(&hex(lines[0])).unwrap()).unwrap(),
        vals
    );
    assert_eq!(
        msgpack::encode(&msgpack::decode(&hex(lines[1])).unwrap()),
        hex(lines[1])
    );
    assert_eq!(protocol::encode_enable(false), hex(lines[2]));
}
