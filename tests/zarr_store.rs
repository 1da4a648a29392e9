//! The zarr training store: round trip, Python's zarr reads it, bad stores are named, and
//! `idp3 train` trains from it into a run directory and resumes.

use std::process::Command;

use idp3::data::zarr::{read_array, write_array, write_array_with};
use idp3::data::EpisodeData;
use idp3::data::{
    read_episodes, read_replay_store, write_episodes, write_replay_store, write_replay_store_with,
    Compression, ReplayImages, ReplayStore,
};
use idp3::data::{BloscOptions, Shuffle};
use idp3::util::rng::Rng;

fn temp(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("idp3-zarr-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn episodes(frames: usize, ppf: usize) -> EpisodeData {
    let mut rng = Rng::new(8);
    EpisodeData {
        points: (0..frames * ppf * 3)
            .map(|_| rng.range(-0.4, 0.9) as f32)
            .collect(),
        points_per_frame: ppf,
        state: (0..frames * 32).map(|k| (k as f32 * 0.01).sin()).collect(),
        action: (0..frames * 25).map(|k| (k as f32 * 0.013).cos()).collect(),
        episode_ends: vec![frames / 2, frames],
        images: None,
        image_size: 0,
        camera: None,
    }
}

#[test]
fn episodes_round_trip_exactly_across_chunks() {
    let dir = temp("rt");
    // 1203 frames: three chunks of 500, the last one padded.
    let e = episodes(1203, 4);
    write_episodes(&dir, &e, 32, 25, None).unwrap();
    let back = read_episodes(&dir).unwrap();
    assert_eq!(back.state, e.state);
    assert_eq!(back.action, e.action);
    assert_eq!(back.points, e.points);
    assert_eq!(back.episode_ends, e.episode_ends);
    assert_eq!(back.points_per_frame, 4);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn bad_stores_are_named() {
    let dir = temp("bad");
    write_episodes(&dir, &episodes(20, 4), 32, 25, None).unwrap();
    // A chunk cut short inside the array's 20 rows (the library reads only the rows the array
    // has, so a cut into the zero padding past them is harmless and reads as before).
    let chunk = dir.join("data/action/0.0");
    let bytes = std::fs::read(&chunk).unwrap();
    std::fs::write(&chunk, &bytes[..1000]).unwrap();
    let e = read_episodes(&dir).unwrap_err().to_string();
    assert!(e.contains("data/action"), "{e}");
    // Unsupported compressors are refused by name; a raw chunk declared blosc fails as blosc.
    let meta = dir.join("data/action/.zarray");
    for (compressor, word) in [
        ("{\"id\": \"gzip\", \"level\": 1}", "gzip"),
        ("{\"id\": \"blosc\"}", "blosc"),
    ] {
        write_array(&dir, "data/action", &[20, 25], 500, &vec![0.0f32; 500]).unwrap();
        let text = std::fs::read_to_string(&meta).unwrap().replace(
            "\"compressor\": null",
            &format!("\"compressor\": {compressor}"),
        );
        std::fs::write(&meta, text).unwrap();
        let e = read_episodes(&dir).unwrap_err().to_string();
        assert!(e.contains(word) && e.contains("data/action"), "{e}");
    }
    // Wrong dtype, missing store.
    assert!(read_array::<i64>(&dir, "data/state")
        .unwrap_err()
        .to_string()
        .contains("dtype <f4"));
    assert!(read_episodes(&temp("missing"))
        .unwrap_err()
        .to_string()
        .contains(".zarray"));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn python_zarr_reads_the_store_when_available() {
    let have = Command::new("python3")
        .args(["-c", "import zarr, numpy"])
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false);
    if !have {
        eprintln!("python3 with zarr is not installed: skipping the cross-check");
        return;
    }
    let dir = temp("py");
    let e = episodes(30, 5);
    write_episodes(&dir, &e, 32, 25, None).unwrap();
    let script = format!(
        "import zarr, numpy as np\nz = zarr.open(r'{}', mode='r')\nprint(z['data/state'].shape, z['data/state'].dtype, z['data/point_cloud'].shape, z['meta/episode_ends'][:].tolist(), float(z['data/action'][3, 4]))",
        dir.display()
    );
    let out = Command::new("python3")
        .args(["-c", &script])
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        text.contains("(30, 32) float32 (30, 5, 6) [15, 30]"),
        "{text}"
    );
    let v: f32 = text.split_whitespace().last().unwrap().parse().unwrap();
    assert_eq!(v, e.action[3 * 25 + 4]);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn python_zarr_v3_stores_are_read() {
    if !python_has("zarr, numpy") {
        return;
    }
    let dir = temp("py-v3");
    std::fs::create_dir_all(&dir).unwrap();
    let root = dir.join("v3.zarr");
    // zarr-python 3's defaults: format 3, the zstd codec, a partial last chunk.
    python(&format!(
        r#"
import zarr, numpy as np
T, N = 1203, 5
g = zarr.open_group(r'{root}', mode='w')
assert g.metadata.zarr_format == 3
a = np.arange(T * 32, dtype='f4').reshape(T, 32) * 0.5
for k, v in {{'data/state': a, 'data/action': a[:, :25] * 2,
             'data/point_cloud': np.arange(T * N * 6, dtype='f4').reshape(T, N, 6),
             'meta/episode_ends': np.array([600, T], dtype='i8')}}.items():
    g.create_array(k, shape=v.shape, chunks=(500,) + v.shape[1:], dtype=v.dtype)[:] = v
"#,
        root = root.display()
    ));
    let s = read_replay_store(&root).unwrap();
    assert_eq!((s.frames(), s.points_per_frame), (1203, 5));
    assert_eq!(s.state[1202 * 32 + 31], (1202 * 32 + 31) as f32 * 0.5);
    assert_eq!(s.action[3 * 25 + 4], (3 * 32 + 4) as f32);
    assert_eq!(s.episode_ends, vec![600, 1203]);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn train_command_trains_from_a_store_and_resumes() {
    let dir = temp("train");
    let store = dir.join("store");
    write_episodes(&store, &episodes(60, 1100), 32, 25, None).unwrap();
    let run = dir.join("run");
    let exe = env!("CARGO_BIN_EXE_idp3");
    let args = |steps: &str| {
        vec![
            "train".to_string(),
            "--data".into(),
            store.display().to_string(),
            "--out".into(),
            run.display().to_string(),
            "--steps".into(),
            steps.into(),
            "--batch-size".into(),
            "2".into(),
        ]
    };
    let out = Command::new(exe).args(args("2")).output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let summary: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(summary["steps"], 2);
    assert!(run.join("checkpoint/model.mpk").exists() && run.join("metrics.jsonl").exists());
    let mut more = args("3");
    more.push("--resume".into());
    let out = Command::new(exe).args(more).output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let summary: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(
        (summary["resumed_from"].as_u64(), summary["steps"].as_u64()),
        (Some(2), Some(3))
    );
    // A store with the wrong state width is refused with the width named.
    let bad = dir.join("bad");
    let mut e = episodes(20, 1100);
    e.state = vec![0.0; 20 * 30];
    write_episodes(&bad, &e, 30, 25, None).unwrap();
    let out = Command::new(exe)
        .args([
            "train",
            "--data",
            bad.to_str().unwrap(),
            "--out",
            dir.join("run2").to_str().unwrap(),
            "--steps",
            "1",
        ])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("width 32"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    std::fs::remove_dir_all(&dir).ok();
}

// ---------------------------------------------------------------------------------------------
// Blosc chunks and the iDP3 replay-store export.

fn random_bytes(n: usize, seed: u64) -> Vec<u8> {
    let mut rng = Rng::new(seed);
    (0..n).map(|_| rng.next_u64() as u8).collect()
}

/// Slowly varying f32s: what state, actions and point clouds look like to Blosc.
fn smooth_f32s(n: usize) -> Vec<f32> {
    (0..n).map(|k| (k as f32 * 0.001).sin() * 0.7).collect()
}

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// The Blosc1 header of a stored chunk: (format version, flags, typesize, uncompressed bytes).
fn blosc_header(chunk: &[u8]) -> (u8, u8, u8, u32) {
    assert!(chunk.len() >= 16, "a blosc chunk has a 16-byte header");
    let nbytes = u32::from_le_bytes(chunk[4..8].try_into().unwrap());
    (chunk[0], chunk[2], chunk[3], nbytes)
}

#[test]
fn blosc_stores_round_trip_every_dtype_shuffle_and_edge_chunk() {
    let dir = temp("blosc-rt");
    for shuffle in [Shuffle::Byte, Shuffle::None, Shuffle::Bit] {
        let c = Compression::Blosc(BloscOptions {
            shuffle,
            ..BloscOptions::default()
        });
        // 1 row, a partial chunk, exactly one chunk, and three chunks with a padded last one.
        for rows in [1usize, 7, 500, 1203] {
            let what = format!("{shuffle:?} rows={rows}");
            let f: Vec<f32> = smooth_f32s(rows * 6);
            let i: Vec<i64> = (0..rows as i64 * 2).map(|k| k * 37 - 900).collect();
            let u = random_bytes(rows * 3, rows as u64);
            write_array_with(&dir, "f", &[rows, 2, 3], 500, &f, c).unwrap();
            write_array_with(&dir, "i", &[rows, 2], 500, &i, c).unwrap();
            write_array_with(&dir, "u", &[rows, 3], 500, &u, c).unwrap();
            assert_eq!(
                read_array::<f32>(&dir, "f").unwrap(),
                (vec![rows, 2, 3], f),
                "{what}"
            );
            assert_eq!(
                read_array::<i64>(&dir, "i").unwrap(),
                (vec![rows, 2], i),
                "{what}"
            );
            assert_eq!(
                read_array::<u8>(&dir, "u").unwrap(),
                (vec![rows, 3], u),
                "{what}"
            );
            // Each chunk is a Blosc1 chunk of the full (padded) chunk shape, with the element
            // size as its typesize and the shuffle flag as asked.
            for (key, typesize, row_bytes) in [("f", 4u8, 24u32), ("i", 8, 16), ("u", 1, 3)] {
                let name = if key == "f" { "0.0.0" } else { "0.0" };
                let chunk = std::fs::read(dir.join(key).join(name)).unwrap();
                let (version, flags, ts, nbytes) = blosc_header(&chunk);
                assert_eq!((version, nbytes), (2, 500 * row_bytes), "{what} {key}");
                // Without a shuffle the library leaves c-blosc's typesize at 1 (numcodecs would
                // write the element size; both decode alike).
                if shuffle != Shuffle::None {
                    assert_eq!(ts, typesize, "{what} {key}");
                }
                let memcpyed = flags & 0x02 != 0;
                if !memcpyed && typesize > 1 {
                    assert_eq!(flags & 0x01 != 0, shuffle == Shuffle::Byte, "{what} {key}");
                    assert_eq!(flags & 0x04 != 0, shuffle == Shuffle::Bit, "{what} {key}");
                }
            }
        }
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn malformed_blosc_chunks_are_errors_naming_the_array() {
    let dir = temp("blosc-bad");
    let data: Vec<f32> = smooth_f32s(500 * 64);
    write_array_with(
        &dir,
        "data/cloud",
        &[500, 64],
        500,
        &data,
        Compression::default(),
    )
    .unwrap();
    let chunk = dir.join("data/cloud/0.0");
    let good = std::fs::read(&chunk).unwrap();
    let read_err = |bytes: &[u8]| {
        std::fs::write(&chunk, bytes).unwrap();
        read_array::<f32>(&dir, "data/cloud")
            .unwrap_err()
            .to_string()
    };
    for (what, bytes) in [
        ("truncated header", good[..10].to_vec()),
        ("truncated body", good[..good.len() - 9].to_vec()),
        ("not blosc", vec![0x5a; good.len()]),
    ] {
        let e = read_err(&bytes);
        assert!(e.contains("data/cloud"), "{what}: {e}");
    }
    // Random corruption anywhere is an error or a decode, never a crash.
    let mut rng = Rng::new(3);
    for _ in 0..300 {
        let mut b = good.clone();
        for _ in 0..1 + rng.below(3) {
            let at = rng.below(b.len());
            b[at] = rng.next_u64() as u8;
        }
        std::fs::write(&chunk, &b).unwrap();
        let _ = read_array::<f32>(&dir, "data/cloud");
    }
    std::fs::write(&chunk, &good).unwrap();
    assert_eq!(read_array::<f32>(&dir, "data/cloud").unwrap().1, data);
    std::fs::remove_dir_all(&dir).ok();
}

fn replay_store(frames: usize, n: usize, img: Option<(usize, usize)>) -> ReplayStore {
    let mut rng = Rng::new(21);
    let mut point_cloud = Vec::with_capacity(frames * n * 6);
    for t in 0..frames {
        for p in 0..n {
            let u = p as f32 / n as f32;
            point_cloud.extend_from_slice(&[
                u - 0.5 + rng.range(-0.002, 0.002) as f32,
                (t as f32 * 0.01).sin() * 0.1,
                0.6 + rng.range(-0.002, 0.002) as f32,
            ]);
            point_cloud.extend_from_slice(&[(p % 256) as f32, 128.0, 255.0]);
        }
    }
    let ends = vec![frames / 3, frames / 2, frames];
    ReplayStore {
        state: (0..frames * 32).map(|k| (k as f32 * 0.003).sin()).collect(),
        action: (0..frames * 25).map(|k| (k as f32 * 0.004).cos()).collect(),
        point_cloud,
        points_per_frame: n,
        img: img.map(|(h, w)| ReplayImages {
            height: h,
            width: w,
            rgb: random_bytes(frames * h * w * 3, 4),
        }),
        episode_ends: ends,
    }
}

fn zarray(root: &std::path::Path, key: &str) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(root.join(key).join(".zarray")).unwrap()).unwrap()
}

#[test]
fn replay_store_round_trips_with_the_documented_layout() {
    let dir = temp("replay");
    let root = dir.join("demo.zarr");
    // 1203 frames: chunks 0..500, 500..1000, and a padded 1000..1203.
    let s = replay_store(1203, 7, Some((4, 5)));
    write_replay_store(&root, &s).unwrap();
    assert_eq!(read_replay_store(&root).unwrap(), s);
    for g in ["", "data", "meta"] {
        assert!(root.join(g).join(".zgroup").is_file(), "group {g}");
    }
    let blosc = serde_json::json!({"id": "blosc", "cname": "zstd", "clevel": 3, "shuffle": 1, "blocksize": 0});
    for (key, shape, chunks, dtype, last_chunk) in [
        ("data/state", vec![1203, 32], vec![500, 32], "<f4", "2.0"),
        ("data/action", vec![1203, 25], vec![500, 25], "<f4", "2.0"),
        (
            "data/point_cloud",
            vec![1203, 7, 6],
            vec![500, 7, 6],
            "<f4",
            "2.0.0",
        ),
        (
            "data/img",
            vec![1203, 4, 5, 3],
            vec![500, 4, 5, 3],
            "|u1",
            "2.0.0.0",
        ),
        ("meta/episode_ends", vec![3], vec![500], "<i8", "0"),
    ] {
        let m = zarray(&root, key);
        assert_eq!(m["zarr_format"], 2, "{key}");
        assert_eq!(m["shape"], serde_json::json!(shape), "{key}");
        assert_eq!(m["chunks"], serde_json::json!(chunks), "{key}");
        assert_eq!(m["dtype"], dtype, "{key}");
        assert_eq!(m["order"], "C", "{key}");
        assert_eq!(m["compressor"], blosc, "{key}");
        assert!(m["filters"].is_null(), "{key}");
        assert!(
            root.join(key).join(last_chunk).is_file(),
            "{key}/{last_chunk}"
        );
    }
    // The training reader takes the compressed store too.
    let e = read_episodes(&root).unwrap();
    assert_eq!((e.frames(), e.points_per_frame), (1203, 7));
    assert_eq!(e.state, s.state);
    // Raw chunks remain available, and compress far worse on smooth data.
    let raw = dir.join("raw.zarr");
    write_replay_store_with(&raw, &s, Compression::None).unwrap();
    assert!(zarray(&raw, "data/state")["compressor"].is_null());
    assert_eq!(read_replay_store(&raw).unwrap(), s);
    let size = |p: std::path::PathBuf| std::fs::metadata(p).unwrap().len();
    for key in ["data/state/0.0", "data/point_cloud/0.0.0"] {
        let (packed, plain) = (size(root.join(key)), size(raw.join(key)));
        eprintln!("{key}: {plain} bytes raw, {packed} with blosc");
        assert!(packed * 3 < plain * 2, "{key}: {packed} vs {plain}");
    }
    // Without images, no data/img.
    let mut no_img = s.clone();
    no_img.img = None;
    write_replay_store(&root, &no_img).unwrap();
    assert!(!root.join("data/img").exists());
    assert_eq!(read_replay_store(&root).unwrap(), no_img);
    // write_array_with exposes the same chunks for other keys.
    write_array_with(
        &dir,
        "extra",
        &[3, 2],
        2,
        &[1u8, 2, 3, 4, 5, 6],
        Compression::default(),
    )
    .unwrap();
    assert_eq!(
        read_array::<u8>(&dir, "extra").unwrap(),
        (vec![3, 2], vec![1, 2, 3, 4, 5, 6])
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn replay_store_checks_shapes_and_never_corrupts_an_existing_store() {
    let dir = temp("replay-safe");
    let root = dir.join("demo.zarr");
    let good = replay_store(40, 3, Some((2, 2)));
    write_replay_store(&root, &good).unwrap();
    // Each case spoils one array of a valid store.
    type Spoil = fn(&mut ReplayStore);
    let cases: [(&str, Spoil); 5] = [
        ("data/state", |s| {
            s.state.pop();
        }),
        ("data/action", |s| s.action.push(0.0)),
        ("data/point_cloud", |s| s.points_per_frame = 4),
        ("data/img", |s| s.img.as_mut().unwrap().width = 3),
        ("meta/episode_ends", |s| s.episode_ends = vec![20, 13, 40]),
    ];
    for (key, spoil) in cases {
        let mut bad = good.clone();
        spoil(&mut bad);
        let e = write_replay_store(&root, &bad).unwrap_err().to_string();
        assert!(e.contains(key), "{key}: {e}");
        assert_eq!(read_replay_store(&root).unwrap(), good, "{key}");
    }
    // A new store replaces the old one whole, leaving no temporary siblings behind.
    let other = replay_store(10, 2, None);
    write_replay_store(&root, &other).unwrap();
    assert_eq!(read_replay_store(&root).unwrap(), other);
    let names: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names, vec!["demo.zarr".to_string()]);
    // A directory that is not a zarr store is never replaced.
    let plain = dir.join("notes");
    std::fs::create_dir_all(&plain).unwrap();
    std::fs::write(plain.join("keep.txt"), "x").unwrap();
    let e = write_replay_store(&plain, &other).unwrap_err().to_string();
    assert!(e.contains("not a zarr store"), "{e}");
    assert!(plain.join("keep.txt").is_file());
    // Reading names the array whose shape is off.
    write_array(&root, "data/action", &[10, 24], 500, &vec![0.0f32; 240]).unwrap();
    let e = read_replay_store(&root).unwrap_err().to_string();
    assert!(e.contains("data/action") && e.contains("[10, 24]"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

fn python_has(modules: &str) -> bool {
    let ok = Command::new("python3")
        .args(["-c", &format!("import {modules}")])
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false);
    if !ok {
        eprintln!("python3 cannot import {modules}: skipping the cross-check");
    }
    ok
}

fn python(script: &str) -> String {
    let out = Command::new("python3")
        .args(["-c", script])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

#[test]
fn python_zarr_and_our_blosc_stores_read_each_other_exactly() {
    if !python_has("zarr, numcodecs, numpy") {
        return;
    }
    let dir = temp("py-blosc");
    std::fs::create_dir_all(&dir).unwrap();
    // Ours -> Python: every array's bytes come back identical.
    let ours = dir.join("ours.zarr");
    let s = replay_store(1203, 9, Some((3, 4)));
    write_replay_store(&ours, &s).unwrap();
    let dump = dir.join("dump");
    let text = python(&format!(
        r#"
import json, os, zarr, numpy as np
z = zarr.open(r'{root}', mode='r', zarr_format=2)
os.makedirs(r'{dump}', exist_ok=True)
info = {{}}
for k in ['data/state', 'data/action', 'data/point_cloud', 'data/img', 'meta/episode_ends']:
    a = z[k]
    v = np.ascontiguousarray(a[:])
    v.tofile(os.path.join(r'{dump}', k.replace('/', '_')))
    info[k] = [list(a.shape), str(a.dtype), list(a.chunks)]
ends = z['meta/episode_ends'][:]
assert ends[-1] == z['data/state'].shape[0]
print(json.dumps(info))
"#,
        root = ours.display(),
        dump = dump.display()
    ));
    let info: serde_json::Value = serde_json::from_str(text.trim()).unwrap();
    assert_eq!(
        info["data/point_cloud"],
        serde_json::json!([[1203, 9, 6], "float32", [500, 9, 6]])
    );
    assert_eq!(
        info["data/img"],
        serde_json::json!([[1203, 3, 4, 3], "uint8", [500, 3, 4, 3]])
    );
    assert_eq!(info["meta/episode_ends"][1], "int64");
    let got = |k: &str| std::fs::read(dump.join(k.replace('/', "_"))).unwrap();
    assert!(got("data/state") == f32_bytes(&s.state));
    assert!(got("data/action") == f32_bytes(&s.action));
    assert!(got("data/point_cloud") == f32_bytes(&s.point_cloud));
    assert!(got("data/img") == s.img.as_ref().unwrap().rgb);
    let ends: Vec<u8> = s
        .episode_ends
        .iter()
        .flat_map(|&e| (e as i64).to_le_bytes())
        .collect();
    assert!(got("meta/episode_ends") == ends);

    // Python -> ours: numcodecs' Blosc(zstd, clevel 3, SHUFFLE), partial last chunks, a random
    // (memcpyed) image chunk, and an all-zero chunk zarr leaves unwritten.
    let theirs = dir.join("theirs.zarr");
    let raw = dir.join("raw");
    std::fs::create_dir_all(&raw).unwrap();
    python(&format!(
        r#"
import os, zarr, numpy as np
from numcodecs import Blosc
c = Blosc(cname='zstd', clevel=3, shuffle=Blosc.SHUFFLE)
T, N = 1203, 11
rng = np.random.default_rng(0)
g = zarr.open(r'{root}', mode='w', zarr_format=2)
arrs = {{
    'data/state': np.sin(np.arange(T * 32, dtype='f4').reshape(T, 32) * 0.01),
    'data/action': np.cos(np.arange(T * 25, dtype='f4').reshape(T, 25) * 0.02),
    'data/point_cloud': rng.normal(size=(T, N, 6)).astype('f4').round(3),
    'data/img': rng.integers(0, 256, size=(T, 6, 8, 3), dtype='u1'),
    'meta/episode_ends': np.array([500, 900, T], dtype='i8'),
}}
arrs['data/img'][500:1000] = 0
for k, v in arrs.items():
    a = g.create_array(k, shape=v.shape, chunks=(500,) + v.shape[1:], dtype=v.dtype, compressors=c, fill_value=0)
    a[:] = v
    v.tofile(os.path.join(r'{raw}', k.replace('/', '_')))
"#,
        root = theirs.display(),
        raw = raw.display()
    ));
    assert!(
        !theirs.join("data/img/1.0.0.0").exists(),
        "zarr skips all-zero chunks"
    );
    let back = read_replay_store(&theirs).unwrap();
    let want = |k: &str| std::fs::read(raw.join(k.replace('/', "_"))).unwrap();
    assert!(f32_bytes(&back.state) == want("data/state"));
    assert!(f32_bytes(&back.action) == want("data/action"));
    assert!(f32_bytes(&back.point_cloud) == want("data/point_cloud"));
    let img = back.img.unwrap();
    assert_eq!((img.height, img.width), (6, 8));
    assert!(img.rgb == want("data/img"));
    assert_eq!(back.episode_ends, vec![500, 900, 1203]);
    assert_eq!(back.points_per_frame, 11);

    // Chunk level: every chunk file we wrote is byte for byte what numcodecs' Blosc(zstd,
    // clevel 3, SHUFFLE) encodes from the same (zero-padded) chunk, for each array of the store.
    let text = python(&format!(
        r#"
import os, numpy as np
from numcodecs import Blosc
c = Blosc(cname='zstd', clevel=3, shuffle=Blosc.SHUFFLE)
root, dump = r'{root}', r'{dump}'
spec = {{'data/state': ((1203, 32), 'f4'), 'data/action': ((1203, 25), 'f4'),
        'data/point_cloud': ((1203, 9, 6), 'f4'), 'data/img': ((1203, 3, 4, 3), 'u1'),
        'meta/episode_ends': ((3,), 'i8')}}
checked = 0
for k, (shape, dt) in spec.items():
    v = np.fromfile(os.path.join(dump, k.replace('/', '_')), dtype=dt).reshape(shape)
    for i in range(0, shape[0], 500):
        block = np.zeros((500,) + shape[1:], dtype=dt)
        part = v[i:i + 500]
        block[:len(part)] = part
        name = '.'.join([str(i // 500)] + ['0'] * (len(shape) - 1))
        ours = open(os.path.join(root, k, name), 'rb').read()
        assert bytes(c.encode(block)) == ours, (k, name)
        checked += 1
print(checked)
"#,
        root = ours.display(),
        dump = dump.display()
    ));
    assert_eq!(text.trim(), "13", "chunks compared with numcodecs");
    std::fs::remove_dir_all(&dir).ok();
}

/// `cargo test --release --test zarr_store -- --ignored --nocapture measure`: ratio and speed on
/// a 500-frame, 4096-point chunk (synthetic depth-camera clouds: a table plane with noise and
/// integer colours, as the RealSense pipeline produces).
#[test]
#[ignore]
fn measure_blosc_store_on_a_point_cloud_chunk() {
    let (frames, n) = (500, 4096);
    let mut rng = Rng::new(1);
    let mut pc = Vec::with_capacity(frames * n * 6);
    for t in 0..frames {
        for p in 0..n {
            let (u, v) = ((p % 64) as f32 / 64.0, (p / 64) as f32 / 64.0);
            let z =
                0.7 + 0.05 * (u * 3.0 + t as f32 * 0.01).sin() + rng.range(-0.003, 0.003) as f32;
            pc.extend_from_slice(&[(u - 0.5) * z, (v - 0.5) * z, z]);
            pc.extend_from_slice(&[(100 + p % 50) as f32, 90.0, (60 + t % 20) as f32]);
        }
    }
    let bytes = f32_bytes(&pc);
    let dir = temp("measure");
    let t0 = std::time::Instant::now();
    write_array_with(
        &dir,
        "pc",
        &[frames, n, 6],
        frames,
        &pc,
        Compression::default(),
    )
    .unwrap();
    let enc = t0.elapsed().as_secs_f64();
    let t0 = std::time::Instant::now();
    let (_, back) = read_array::<f32>(&dir, "pc").unwrap();
    let dec = t0.elapsed().as_secs_f64();
    assert!(back == pc);
    let stored = std::fs::metadata(dir.join("pc/0.0.0")).unwrap().len() as f64;
    let mb = bytes.len() as f64 / 1e6;
    eprintln!(
        "point cloud chunk {mb:.1} MB -> {:.1} MB (ratio {:.2}); write {:.0} MB/s, read {:.0} MB/s ({} threads)",
        stored / 1e6,
        bytes.len() as f64 / stored,
        mb / enc,
        mb / dec,
        rayon::current_num_threads()
    );
    std::fs::remove_dir_all(&dir).ok();
}
