//! Episode recordings: exact MCAP round trip, determinism, atomic writes, corruption detection,
//! the dataset reader, and (when Python's `mcap-protobuf-support` is installed) decoding by a
//! third-party reader with the embedded Foxglove schemas.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use idp3::record::{
    read_episode, Dataset, EpisodeMeta, EpisodeWriter, FrameRecord, RecordError, RgbImage,
    WorldPose,
};
use serde_json::json;

/// A fresh, empty scratch directory for one test.
fn scratch(name: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("record_mcap_{name}"));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("create scratch dir");
    dir
}

/// A deterministic pseudo-random stream (xorshift), so fixtures hold "arbitrary" floats whose
/// decimal forms are long — the values JSON would round.
struct Rng(u64);

impl Rng {
    fn next_f32(&mut self) -> f32 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        ((self.0 >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }
}

fn meta(seed: u64) -> EpisodeMeta {
    EpisodeMeta {
        task: "pick_place".into(),
        scene: "kitchen_table".into(),
        scene_file: "scenes/kitchen_table.toml".into(),
        seed,
        view: "ego".into(),
        control_period: 0.1 + 0.2 / 3.0,
        config: json!({
            "noise": {"depth_sigma": 0.1 + 0.2, "tiny": 1.0e-7 / 3.0, "big": 1.2345678901234567e300},
            "num_points": 4096,
            "negative": -7,
            "list": [0.3, 2.0, -0.0, "x", null, true],
            "name": "paper"
        }),
        crate_version: "0.1.0".into(),
        state_names: (0..32).map(|i| format!("state_joint_{i}")).collect(),
        action_names: (0..25).map(|i| format!("target_joint_{i}")).collect(),
    }
}

fn cloud(rng: &mut Rng, n: usize) -> Vec<[f32; 6]> {
    (0..n)
        .map(|_| {
            [
                rng.next_f32(),
                rng.next_f32(),
                rng.next_f32() + 1.5,
                (rng.next_f32().abs() * 255.0).floor(),
                (rng.next_f32().abs() * 255.0).floor(),
                (rng.next_f32().abs() * 255.0).floor(),
            ]
        })
        .collect()
}

/// Frame `tick`; `full` adds every optional part.
fn frame(tick: u64, full: bool) -> FrameRecord {
    let mut rng = Rng(0x9e37_79b9_7f4a_7c15 ^ (tick + 1).wrapping_mul(0x2545_f491_4f6c_dd1d));
    let mut state: Vec<f32> = (0..32).map(|_| rng.next_f32()).collect();
    // Values that a lossy path would mangle.
    state[0] = -0.0;
    state[1] = f32::MIN_POSITIVE / 8.0; // subnormal
    state[2] = f32::MAX;
    state[3] = 1.0 / 3.0;
    let action = (0..25).map(|_| rng.next_f32() * 3.0).collect();
    let ego_cloud = cloud(&mut rng, 40);
    FrameRecord {
        tick,
        time: tick as f64 * 0.05 + 0.1,
        state,
        action,
        ego_cloud,
        third_cloud: full.then(|| cloud(&mut rng, 17)),
        world_cloud: full.then(|| cloud(&mut rng, 23)),
        rgb: full.then(|| RgbImage {
            width: 7,
            height: 5,
            pixels: (0..35u8).map(|i| [i, i.wrapping_mul(7), 255 - i]).collect(),
        }),
        events: if full {
            vec![
                json!({"event": "grasp", "object": "cup", "t": 0.1 + 0.2, "force": [1.0e-7 / 3.0, -2.5, 3]}),
                json!({"event": "phase", "name": "lift"}),
            ]
        } else {
            Vec::new()
        },
        poses: if full {
            vec![
                WorldPose {
                    name: "head_camera_optical_frame".into(),
                    parent: "world".into(),
                    translation: [rng.next_f32(), rng.next_f32(), 1.4],
                    rotation: [0.5, -0.5, 0.5, -0.5],
                },
                WorldPose {
                    name: "cup".into(),
                    parent: "world".into(),
                    translation: [0.6, rng.next_f32(), 0.8],
                    rotation: [0.0, 0.0, (0.3f32).sin(), (0.3f32).cos()],
                },
            ]
        } else {
            Vec::new()
        },
    }
}

fn write_episode(path: &Path, meta: &EpisodeMeta, frames: &[FrameRecord]) -> PathBuf {
    let mut w = EpisodeWriter::create(path, meta).expect("create writer");
    for f in frames {
        w.write_frame(f).expect("write frame");
    }
    w.finish().expect("finish")
}

/// `v` with every object's keys sorted (what the writer stores).
fn sorted_keys(v: &serde_json::Value) -> serde_json::Value {
    match v {
        serde_json::Value::Array(items) => items.iter().map(sorted_keys).collect(),
        serde_json::Value::Object(map) => {
            let mut keys: Vec<&String> = map.keys().collect();
            keys.sort();
            serde_json::Value::Object(
                keys.into_iter()
                    .map(|k| (k.clone(), sorted_keys(&map[k])))
                    .collect(),
            )
        }
        other => other.clone(),
    }
}

fn mixed_frames(n: u64) -> Vec<FrameRecord> {
    (0..n).map(|t| frame(t, t % 2 == 0)).collect()
}

#[test]
fn round_trip_is_exact_with_all_fields() {
    let dir = scratch("round_trip_full");
    let path = dir.join("episode_000.mcap");
    let meta = meta(7);
    let frames: Vec<_> = (0..6).map(|t| frame(t, true)).collect();
    let written = write_episode(&path, &meta, &frames);
    assert_eq!(written, path);
    let (meta_back, frames_back) = read_episode(&path).expect("read back");
    assert_eq!(meta_back, meta);
    // Bit-level equality too (assert_eq on f32 would accept -0.0 == 0.0). Events come back with
    // their keys in sorted order, as recordings store them whatever order they were built in.
    let stored: Vec<FrameRecord> = frames
        .iter()
        .map(|f| FrameRecord {
            events: f.events.iter().map(sorted_keys).collect(),
            ..f.clone()
        })
        .collect();
    assert_eq!(
        serde_json::to_string(&frames_back).unwrap(),
        serde_json::to_string(&stored).unwrap()
    );
    assert_eq!(frames_back, frames);
    assert_eq!(frames_back[0].state[0].to_bits(), (-0.0f32).to_bits());
    assert_eq!(
        meta_back.control_period.to_bits(),
        meta.control_period.to_bits()
    );
}

/// A cloud whose colours are not all whole numbers 0-255 is stored as six floats, exactly; one
/// whose colours are is stored with colour bytes, exactly too.
#[test]
fn clouds_round_trip_exactly_whatever_their_colours() {
    let dir = scratch("round_trip_colours");
    let meta = meta(3);
    let mut frames: Vec<_> = (0..4).map(|t| frame(t, true)).collect();
    frames[0].ego_cloud[5][3] = 17.5;
    frames[1].ego_cloud[0][4] = -0.0;
    frames[2].ego_cloud[7][5] = 256.0;
    frames[3].ego_cloud[2][3] = f32::NAN;
    let path = write_episode(&dir.join("e.mcap"), &meta, &frames);
    let (_, back) = read_episode(&path).expect("read back");
    let bits = |fs: &[FrameRecord]| -> Vec<Vec<u32>> {
        fs.iter()
            .map(|f| f.ego_cloud.iter().flatten().map(|x| x.to_bits()).collect())
            .collect()
    };
    assert_eq!(bits(&back), bits(&frames));
    // The third-person and world clouds of the same frames kept whole-number colours.
    for (b, f) in back.iter().zip(&frames) {
        assert_eq!(b.third_cloud, f.third_cloud);
        assert_eq!(b.world_cloud, f.world_cloud);
    }
}

#[test]
fn round_trip_is_exact_without_optional_fields() {
    let dir = scratch("round_trip_minimal");
    let path = dir.join("episode_000.mcap");
    let mut meta = meta(1);
    meta.config = json!({});
    meta.state_names.clear(); // names fall back to generated ones in the file
    let mut frames = mixed_frames(5);
    frames[1].ego_cloud.clear();
    frames[3].third_cloud = Some(Vec::new()); // present but empty stays present
    write_episode(&path, &meta, &frames);
    let (meta_back, frames_back) = read_episode(&path).expect("read back");
    assert_eq!(meta_back, meta);
    assert_eq!(frames_back, frames);

    // An episode with no frames at all.
    let empty = dir.join("episode_001.mcap");
    write_episode(&empty, &meta, &[]);
    let (m, f) = read_episode(&empty).expect("read empty episode");
    assert_eq!(m, meta);
    assert!(f.is_empty());
}

#[test]
fn same_input_gives_byte_identical_files() {
    let dir = scratch("deterministic");
    let frames = mixed_frames(8);
    let a = write_episode(&dir.join("a.mcap"), &meta(3), &frames);
    let b = write_episode(&dir.join("b.mcap"), &meta(3), &frames);
    let (a, b) = (std::fs::read(a).unwrap(), std::fs::read(b).unwrap());
    assert!(!a.is_empty());
    assert!(a == b, "two recordings of the same episode differ");
    // And the content matters: a different seed gives different bytes.
    let c = write_episode(&dir.join("c.mcap"), &meta(4), &frames);
    assert_ne!(std::fs::read(c).unwrap(), a);
}

/// Regression: with serde_json's `preserve_order` on (zarrs turns it on crate-wide), a JSON
/// object keeps the order its keys were inserted in; a recording must not depend on it.
#[test]
fn the_order_events_and_config_were_built_in_does_not_change_the_bytes() {
    let dir = scratch("key_order");
    let build = |reversed: bool| {
        let mut frames = mixed_frames(4);
        let mut m = meta(3);
        let pairs = [("b_second", 2.5), ("a_first", 1.0), ("c_third", -0.0)];
        let object = |items: &[(&str, f64)]| {
            let mut map = serde_json::Map::new();
            for (k, v) in items {
                map.insert((*k).to_string(), serde_json::json!(v));
            }
            serde_json::Value::Object(map)
        };
        let mut items = pairs.to_vec();
        if reversed {
            items.reverse();
        }
        frames[1].events = vec![object(&items)];
        m.config = serde_json::json!({ "nested": object(&items), "z": 1 });
        (m, frames)
    };
    let (ma, fa) = build(false);
    let (mb, fb) = build(true);
    let a = std::fs::read(write_episode(&dir.join("a.mcap"), &ma, &fa)).unwrap();
    let b = std::fs::read(write_episode(&dir.join("b.mcap"), &mb, &fb)).unwrap();
    assert!(
        a == b,
        "the key order of an event or the config changed the file"
    );
    // And both read back to the same values, the float bits included.
    let (meta_a, frames_a) = read_episode(&dir.join("a.mcap")).unwrap();
    assert_eq!(meta_a.config, ma.config);
    assert_eq!(frames_a[1].events, fa[1].events);
    let c = frames_a[1].events[0]["c_third"].as_f64().unwrap();
    assert_eq!(c.to_bits(), (-0.0f64).to_bits());
}

/// The error must name the file, and must be an error (not a panic, not wrong data).
/// Returns the message, for the tests to show a sample with `--nocapture`.
fn assert_corrupt(path: &Path, what: &str) -> String {
    match read_episode(path) {
        Ok(_) => panic!("{what}: damaged file was read without error"),
        Err(e) => {
            let msg = e.to_string();
            assert!(
                msg.contains(&path.display().to_string()),
                "{what}: error does not name the file: {msg}"
            );
            assert_eq!(e.file(), path, "{what}");
            assert!(
                matches!(e, RecordError::Corrupt { .. }),
                "{what}: expected a Corrupt error, got {msg}"
            );
            msg
        }
    }
}

#[test]
fn truncated_file_is_an_error_naming_the_file() {
    let dir = scratch("truncated");
    let good = write_episode(&dir.join("good.mcap"), &meta(5), &mixed_frames(4));
    let bytes = std::fs::read(&good).unwrap();
    let bad = dir.join("cut.mcap");
    let n = bytes.len();
    let mut cuts = vec![
        0,
        1,
        7,
        8,
        9,
        30,
        n / 4,
        n / 2,
        3 * n / 4,
        n - 30,
        n - 9,
        n - 8,
        n - 1,
    ];
    cuts.extend((1..40).map(|k| k * n / 40));
    for cut in cuts {
        std::fs::write(&bad, &bytes[..cut]).unwrap();
        let _ = assert_corrupt(&bad, &format!("cut at {cut} of {n}"));
    }
    let msg = read_episode(&bad).unwrap_err().to_string();
    assert!(msg.contains("truncated"), "{msg}");
}

#[test]
fn corrupt_bytes_are_an_error_naming_the_file() {
    let dir = scratch("corrupt");
    let good = write_episode(&dir.join("good.mcap"), &meta(6), &mixed_frames(4));
    let bytes = std::fs::read(&good).unwrap();
    let bad = dir.join("flipped.mcap");

    // Not an MCAP file at all.
    std::fs::write(&bad, b"this is not an mcap file, just some text\n").unwrap();
    let _ = assert_corrupt(&bad, "text file");
    assert!(read_episode(&bad)
        .unwrap_err()
        .to_string()
        .contains("magic"));

    // Single flipped bits all over the file: magic, header, metadata, chunks, summary, footer.
    let step = (bytes.len() / 150).max(1);
    let mut positions: Vec<usize> = (0..bytes.len()).step_by(step).collect();
    positions.extend([0, 5, bytes.len() - 1, bytes.len() - 20]);
    let mut kinds = BTreeMap::new();
    for pos in positions {
        let mut damaged = bytes.clone();
        damaged[pos] ^= 0x10;
        std::fs::write(&bad, &damaged).unwrap();
        let msg = assert_corrupt(&bad, &format!("bit flip at byte {pos} of {}", bytes.len()));
        // One line per kind of message (the text before any numbers).
        let kind: String = msg.chars().take_while(|c| !c.is_ascii_digit()).collect();
        kinds.entry(kind).or_insert(msg);
    }
    for msg in kinds.values() {
        println!("sample error: {msg}");
    }

    // Trailing garbage after a complete file.
    let mut longer = bytes.clone();
    longer.extend_from_slice(b"garbage");
    std::fs::write(&bad, &longer).unwrap();
    let _ = assert_corrupt(&bad, "trailing bytes");
}

#[test]
fn dropped_writer_leaves_no_partial_file() {
    let dir = scratch("dropped");
    let path = dir.join("episode_000.mcap");
    let partial = dir.join("episode_000.mcap.partial");
    {
        let mut w = EpisodeWriter::create(&path, &meta(2)).expect("create");
        for f in mixed_frames(3) {
            w.write_frame(&f).expect("write");
        }
        assert!(partial.exists(), "the episode is written to a partial file");
        assert!(!path.exists(), "the target appears only on finish");
        // Dropped here, as on an error or a panic unwinding through the recorder.
    }
    assert!(!partial.exists(), "partial file left behind");
    assert!(!path.exists(), "an unfinished episode was published");
    assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 0);

    // Finishing replaces an older recording atomically.
    write_episode(&path, &meta(2), &mixed_frames(2));
    write_episode(&path, &meta(2), &mixed_frames(3));
    assert_eq!(read_episode(&path).unwrap().1.len(), 3);
    assert!(!partial.exists());

    // A frame that cannot be recorded faithfully is refused, and nothing is left behind.
    let mut w = EpisodeWriter::create(&dir.join("bad.mcap"), &meta(2)).unwrap();
    let mut f = frame(0, true);
    if let Some(img) = f.rgb.as_mut() {
        img.pixels.pop();
    }
    let err = w.write_frame(&f).unwrap_err();
    assert!(matches!(err, RecordError::Invalid { .. }), "{err}");
    drop(w);
    assert!(!dir.join("bad.mcap").exists());
    assert!(!dir.join("bad.mcap.partial").exists());
}

#[test]
fn file_uses_foxglove_schemas_topics_and_sim_time() {
    let dir = scratch("layout");
    let path = write_episode(&dir.join("e.mcap"), &meta(9), &mixed_frames(3));
    let bytes = std::fs::read(&path).unwrap();

    let mut seen: BTreeMap<String, (String, String, String, usize)> = BTreeMap::new();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        let schema = m
            .channel
            .schema
            .as_ref()
            .expect("every channel has a schema");
        let entry = seen.entry(m.channel.topic.clone()).or_insert((
            schema.name.clone(),
            schema.encoding.clone(),
            m.channel.message_encoding.clone(),
            0,
        ));
        entry.3 += 1;
        // Sequence = tick, log time = publish time = sim time in ns (tick t at 0.1 + 0.05 t s).
        let t = u64::from(m.sequence);
        assert_eq!(
            m.log_time,
            (t * 50 + 100) * 1_000_000,
            "{}",
            m.channel.topic
        );
        assert_eq!(m.publish_time, m.log_time);
    }
    let expect = |topic: &str, schema: &str, enc: &str, count: usize| {
        let (s, se, me, c) = seen.get(topic).unwrap_or_else(|| panic!("no {topic}"));
        assert_eq!(s, schema, "{topic}");
        let schema_enc = if enc == "json" {
            "jsonschema"
        } else {
            "protobuf"
        };
        assert_eq!(se, schema_enc, "{topic}");
        assert_eq!(me, enc, "{topic}");
        assert_eq!(*c, count, "{topic}");
    };
    expect("/idp3/tick", "idp3.Tick", "json", 3);
    expect("/joint_states", "foxglove.JointStates", "protobuf", 3);
    expect(
        "/action/joint_targets",
        "foxglove.JointStates",
        "protobuf",
        3,
    );
    expect("/camera/ego/points", "foxglove.PointCloud", "protobuf", 3);
    // Frames 0 and 2 are full.
    expect("/camera/third/points", "foxglove.PointCloud", "protobuf", 2);
    expect("/world/points", "foxglove.PointCloud", "protobuf", 2);
    expect("/camera/rgb", "foxglove.RawImage", "protobuf", 2);
    expect("/tf", "foxglove.FrameTransforms", "protobuf", 2);
    expect("/task/events", "idp3.TaskEvent", "json", 4);

    let summary = mcap::Summary::read(&bytes).unwrap().expect("summary");
    let header = &summary.metadata_indexes[0];
    assert_eq!(header.name, "episode");
    let md = mcap::read::metadata(&bytes, header).unwrap();
    assert_eq!(md.metadata["task"], "pick_place");
    assert_eq!(md.metadata["seed"], "9");
    let att = &summary.attachment_indexes[0];
    assert_eq!(att.name, "episode_meta.json");
    let att = mcap::read::attachment(&bytes, att).unwrap();
    assert_eq!(att.media_type, "application/json");
    let from_json: EpisodeMeta = serde_json::from_slice(&att.data).unwrap();
    assert_eq!(from_json.state_names, meta(9).state_names);
    assert_eq!(from_json.seed, 9);
}

#[test]
fn dataset_gives_random_access_and_episode_ends() {
    let dir = scratch("dataset");
    // Written out of order: the dataset sorts by file name.
    let lengths = [
        ("episode_002.mcap", 2u64),
        ("episode_000.mcap", 3),
        ("episode_001.mcap", 0),
        ("episode_003.mcap", 4),
    ];
    for (i, (name, n)) in lengths.iter().enumerate() {
        let frames: Vec<_> = (0..*n).map(|t| frame(t + 100 * i as u64, false)).collect();
        write_episode(&dir.join(name), &meta(i as u64), &frames);
    }
    // Neither an abandoned partial file nor an unrelated file is an episode.
    std::fs::write(dir.join("episode_004.mcap.partial"), b"half written").unwrap();
    std::fs::write(dir.join("notes.txt"), b"hello").unwrap();

    let ds = Dataset::load(&dir).expect("load dataset");
    assert_eq!(ds.num_episodes(), 4);
    assert_eq!(ds.num_frames(), 9);
    assert_eq!(ds.episode_ends(), vec![3, 3, 5, 9]);
    let names: Vec<_> = ds
        .episodes()
        .iter()
        .map(|e| e.path.file_name().unwrap().to_string_lossy().into_owned())
        .collect();
    assert_eq!(
        names,
        [
            "episode_000.mcap",
            "episode_001.mcap",
            "episode_002.mcap",
            "episode_003.mcap"
        ]
    );
    // episode_000.mcap was written second (i = 1), so its seed is 1.
    assert_eq!(ds.episode(0).unwrap().meta.seed, 1);
    assert_eq!(ds.frame(0, 2).unwrap().tick, 102);
    assert_eq!(ds.frame(3, 0).unwrap().tick, 300);
    assert!(ds.frame(1, 0).is_none());
    assert!(ds.frame(9, 0).is_none());
    let globals: Vec<u64> = (0..ds.num_frames())
        .map(|i| ds.frame_global(i).unwrap().tick)
        .collect();
    assert_eq!(globals, [100, 101, 102, 0, 1, 300, 301, 302, 303]);
    assert_eq!(ds.locate(3), Some((2, 0)));
    assert!(ds.frame_global(9).is_none());
    assert_eq!(ds.frame_global(4).unwrap(), &frame(1, false));

    // A damaged episode fails the load and is named.
    std::fs::write(dir.join("episode_005.mcap"), b"\x89MCAP0\r\n").unwrap();
    let err = Dataset::load(&dir).unwrap_err();
    assert!(err.to_string().contains("episode_005.mcap"), "{err}");
}

#[test]
fn empty_dataset_directory_is_an_error_naming_it() {
    let dir = scratch("empty_dataset");
    std::fs::write(dir.join("episode_000.mcap.partial"), b"x").unwrap();
    let err = Dataset::load(&dir).unwrap_err();
    assert!(matches!(err, RecordError::NoRecordings { .. }), "{err}");
    assert!(
        err.to_string().contains(&dir.display().to_string()),
        "{err}"
    );
    let missing = dir.join("does_not_exist");
    let err = Dataset::load(&missing).unwrap_err();
    assert!(err.to_string().contains("does_not_exist"), "{err}");
}

const PY_DECODE: &str = r#"
import json, struct, sys
try:
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory
except Exception as e:  # ImportError, or a broken install
    print("import failed:", e)
    sys.exit(3)

def bits64(x):
    return struct.unpack("<Q", struct.pack("<d", x))[0]

out = {"clouds": [], "state": [], "action": [], "tf": [], "images": []}
topics = ["/camera/ego/points", "/joint_states", "/action/joint_targets", "/tf", "/camera/rgb"]
with open(sys.argv[1], "rb") as f:
    reader = make_reader(f, decoder_factories=[DecoderFactory()])
    for schema, channel, message, msg in reader.iter_decoded_messages(topics=topics):
        t = channel.topic
        if t == "/camera/ego/points":
            n = len(msg.data) // msg.point_stride
            out["clouds"].append({
                "schema": schema.name,
                "frame_id": msg.frame_id,
                "stride": msg.point_stride,
                "fields": [[fl.name, fl.offset, fl.type] for fl in msg.fields],
                # Per point and field: the bits of a FLOAT32 (7), the value of a UINT8 (1).
                "values": [[struct.unpack_from("<I" if fl.type == 7 else "<B", msg.data, i * msg.point_stride + fl.offset)[0] for fl in msg.fields] for i in range(n)],
                "pose_w": msg.pose.orientation.w,
                "stamp": [msg.timestamp.seconds, msg.timestamp.nanos],
            })
        elif t in ("/joint_states", "/action/joint_targets"):
            out["state" if t == "/joint_states" else "action"].append({
                "schema": schema.name,
                "names": [j.name for j in msg.joints],
                "bits": [bits64(j.position) for j in msg.joints],
                "has_position": all(j.HasField("position") for j in msg.joints),
                "has_velocity": any(j.HasField("velocity") for j in msg.joints),
            })
        elif t == "/tf":
            out["tf"].append([[tr.parent_frame_id, tr.child_frame_id, bits64(tr.translation.x), bits64(tr.rotation.w)] for tr in msg.transforms])
        elif t == "/camera/rgb":
            out["images"].append({"w": msg.width, "h": msg.height, "encoding": msg.encoding, "step": msg.step, "data": list(msg.data)})
print(json.dumps(out))
"#;

#[test]
fn python_mcap_protobuf_decodes_the_foxglove_messages() {
    let dir = scratch("python");
    let meta = meta(11);
    let frames = mixed_frames(3);
    let path = write_episode(&dir.join("e.mcap"), &meta, &frames);
    let out = match Command::new("python3")
        .arg("-c")
        .arg(PY_DECODE)
        .arg(&path)
        .output()
    {
        Ok(o) => o,
        Err(e) => {
            println!("note: skipping the Python decode check: cannot run python3: {e}");
            return;
        }
    };
    if out.status.code() == Some(3) {
        println!(
            "note: skipping the Python decode check (pip install mcap mcap-protobuf-support protobuf): {}",
            String::from_utf8_lossy(&out.stdout).trim()
        );
        return;
    }
    assert!(
        out.status.success(),
        "python decode failed:\n{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("python output is JSON");

    let clouds = v["clouds"].as_array().unwrap();
    assert_eq!(clouds.len(), frames.len());
    for (c, f) in clouds.iter().zip(&frames) {
        assert_eq!(c["schema"], "foxglove.PointCloud");
        assert_eq!(c["frame_id"], "head_camera_optical_frame");
        // Whole-number colours (as every camera cloud has) travel as bytes after the floats.
        assert_eq!(c["stride"], 16);
        assert_eq!(c["pose_w"], 1.0);
        // FLOAT32 = 7 and UINT8 = 1 in PackedElementField.NumericType.
        assert_eq!(
            c["fields"],
            json!([
                ["x", 0, 7],
                ["y", 4, 7],
                ["z", 8, 7],
                ["red", 12, 1],
                ["green", 13, 1],
                ["blue", 14, 1]
            ])
        );
        let values: Vec<[u32; 6]> = f
            .ego_cloud
            .iter()
            .map(|p| std::array::from_fn(|k| if k < 3 { p[k].to_bits() } else { p[k] as u32 }))
            .collect();
        assert_eq!(c["values"], json!(values));
        let ns = (f.time * 1e9).round() as u64;
        assert_eq!(c["stamp"], json!([ns / 1_000_000_000, ns % 1_000_000_000]));
    }
    for (key, names, pick) in [
        ("state", &meta.state_names, 0usize),
        ("action", &meta.action_names, 1usize),
    ] {
        let msgs = v[key].as_array().unwrap();
        assert_eq!(msgs.len(), frames.len(), "{key}");
        for (m, f) in msgs.iter().zip(&frames) {
            assert_eq!(m["schema"], "foxglove.JointStates");
            assert_eq!(m["names"], json!(names), "{key}");
            assert_eq!(m["has_position"], true);
            assert_eq!(m["has_velocity"], false);
            let values = if pick == 0 { &f.state } else { &f.action };
            let bits: Vec<u64> = values.iter().map(|&x| f64::from(x).to_bits()).collect();
            assert_eq!(m["bits"], json!(bits), "{key}");
        }
    }
    let tf = v["tf"].as_array().unwrap();
    assert_eq!(tf.len(), 2);
    let p = &frames[0].poses[1];
    assert_eq!(
        tf[0][1],
        json!([
            p.parent,
            p.name,
            f64::from(p.translation[0]).to_bits(),
            f64::from(p.rotation[3]).to_bits()
        ])
    );
    let img = &v["images"][0];
    let rgb = frames[0].rgb.as_ref().unwrap();
    assert_eq!(img["w"], rgb.width);
    assert_eq!(img["h"], rgb.height);
    assert_eq!(img["encoding"], "rgb8");
    assert_eq!(img["step"], 3 * rgb.width);
    let data: Vec<u8> = rgb.pixels.iter().flatten().copied().collect();
    assert_eq!(img["data"], json!(data));
}

/// The replay-buffer export takes the named recorded cloud and image of every frame, and a frame
/// without them is an error naming its file and frame; a policy's camera cloud is the recorded
/// view's.
#[test]
fn export_and_training_data_take_the_named_cloud() {
    use idp3::data::{
        episode_data_from_dataset, replay_store_from_dataset, CloudFrame, PolicyInputs,
        RecordedCloud,
    };
    let dir = scratch("export_clouds");
    let full: Vec<FrameRecord> = (0..4).map(|t| frame(t, true)).collect();
    let mut third = meta(1);
    third.view = "third".into();
    write_episode(&dir.join("episode_000.mcap"), &meta(0), &full[..3]);
    write_episode(&dir.join("episode_001.mcap"), &third, &full[3..]);
    let ds = Dataset::load(&dir).unwrap();

    let store = replay_store_from_dataset(&ds, RecordedCloud::World, true).unwrap();
    assert_eq!(store.episode_ends, vec![3, 4]);
    assert_eq!(store.points_per_frame, 23);
    assert_eq!(store.point_cloud.len(), 4 * 23 * 6);
    assert_eq!(
        &store.point_cloud[..6],
        &full[0].world_cloud.as_ref().unwrap()[0]
    );
    let img = store.img.as_ref().unwrap();
    assert_eq!((img.width, img.height, img.rgb.len()), (7, 5, 4 * 35 * 3));
    assert_eq!(store.state.len(), 4 * 32);
    assert!(replay_store_from_dataset(&ds, RecordedCloud::Ego, false)
        .unwrap()
        .img
        .is_none());

    // Ego episodes' camera cloud is the head camera's; a third-person episode's is its camera's,
    // which has another size, so the training data names the frame where the size changes.
    let inputs = PolicyInputs {
        cloud: Some(CloudFrame::Camera),
        image: false,
        num_points: 40,
    };
    let e = episode_data_from_dataset(&ds, &inputs)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("episode_001.mcap") && e.contains("frame 0") && e.contains("17 points"),
        "{e}"
    );

    let sparse = scratch("export_clouds_sparse");
    write_episode(&sparse.join("episode_000.mcap"), &meta(0), &mixed_frames(3));
    let ds = Dataset::load(&sparse).unwrap();
    let e = replay_store_from_dataset(&ds, RecordedCloud::Third, false)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("episode_000.mcap") && e.contains("frame 1") && e.contains("third_cloud"),
        "{e}"
    );
    let e = replay_store_from_dataset(&ds, RecordedCloud::Ego, true)
        .unwrap_err()
        .to_string();
    assert!(e.contains("frame 1") && e.contains("no rgb"), "{e}");
}

/// Training data read one recording at a time (`episode_data_from_files`, which the sweep and
/// `idp3 train` use so that only one demonstration's frames are in memory at once) equals the
/// data of the whole dataset loaded together, and a recording whose cloud has another size is an
/// error naming that file.
#[test]
fn training_data_read_file_by_file_equals_the_whole_dataset() {
    use idp3::data::{
        episode_data_from_dataset, episode_data_from_files, CloudFrame, PolicyInputs,
    };
    let dir = scratch("training_data_by_file");
    // Square images, as the image policy takes them.
    let full: Vec<FrameRecord> = (0..6)
        .map(|t| {
            let mut f = frame(t, true);
            f.rgb = Some(RgbImage {
                width: 4,
                height: 4,
                pixels: (0..16u8).map(|i| [i, i ^ t as u8, 3 * i]).collect(),
            });
            f
        })
        .collect();
    write_episode(&dir.join("episode_000.mcap"), &meta(0), &full[..3]);
    write_episode(&dir.join("episode_001.mcap"), &meta(1), &full[3..5]);
    write_episode(&dir.join("episode_002.mcap"), &meta(2), &full[5..]);
    let paths = idp3::record::episode_paths(&dir).unwrap();
    assert_eq!(paths.len(), 3);
    let ds = Dataset::load(&dir).unwrap();
    for inputs in [
        PolicyInputs {
            cloud: Some(CloudFrame::Camera),
            image: false,
            num_points: 40,
        },
        PolicyInputs {
            cloud: Some(CloudFrame::World),
            image: true,
            num_points: 16,
        },
    ] {
        let whole = episode_data_from_dataset(&ds, &inputs).unwrap();
        let by_file = episode_data_from_files(&dir, &paths, &inputs).unwrap();
        assert_eq!(by_file.episode_ends, vec![3, 5, 6]);
        assert_eq!(by_file.episode_ends, whole.episode_ends);
        assert_eq!(by_file.points_per_frame, whole.points_per_frame);
        assert_eq!(by_file.points, whole.points);
        assert_eq!(by_file.state, whole.state);
        assert_eq!(by_file.action, whole.action);
        assert_eq!(by_file.images, whole.images);
        assert_eq!(by_file.image_size, whole.image_size);
        assert_eq!(by_file.camera, whole.camera);
    }

    let mut third = meta(3);
    third.view = "third".into();
    write_episode(&dir.join("episode_003.mcap"), &third, &full[..2]);
    let paths = idp3::record::episode_paths(&dir).unwrap();
    let inputs = PolicyInputs {
        cloud: Some(CloudFrame::Camera),
        image: false,
        num_points: 40,
    };
    let e = episode_data_from_files(&dir, &paths, &inputs)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("episode_003.mcap") && e.contains("17 points"),
        "{e}"
    );
}
