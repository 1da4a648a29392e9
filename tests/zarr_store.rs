//! The zarr training store: round trip, Python's zarr reads it, bad stores are named, and
//! `idp3 train` trains from it into a run directory and resumes.

use std::process::Command;

use idp3::data::blosc::{self, BloscError, BloscOptions, Shuffle};
use idp3::data::zarr::{read_array, write_array, write_array_with};
use idp3::data::EpisodeData;
use idp3::data::{
    read_episodes, read_replay_store, write_episodes, write_replay_store, write_replay_store_with,
    Compression, ReplayImages, ReplayStore,
};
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
    // Truncated chunk.
    let chunk = dir.join("data/action/0.0");
    let bytes = std::fs::read(&chunk).unwrap();
    std::fs::write(&chunk, &bytes[..bytes.len() - 7]).unwrap();
    let e = read_episodes(&dir).unwrap_err().to_string();
    assert!(e.contains("data/action") && e.contains("truncated"), "{e}");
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

/// Bytes of slowly varying f32s: what state, actions and point clouds look like to Blosc.
fn smooth_f32_bytes(n_floats: usize) -> Vec<u8> {
    (0..n_floats)
        .flat_map(|k| ((k as f32 * 0.001).sin() * 0.7).to_le_bytes())
        .collect()
}

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn header(chunk: &[u8]) -> blosc::ChunkHeader {
    blosc::ChunkHeader::parse(chunk).unwrap()
}

#[test]
fn blosc_round_trips_every_size_shuffle_and_typesize() {
    let block = 131072; // c-blosc's zstd clevel-3 block
    for typesize in [1usize, 4, 6, 8] {
        for shuffle in [Shuffle::Byte, Shuffle::None] {
            let opts = BloscOptions {
                shuffle,
                ..BloscOptions::default()
            };
            for n in [
                0usize,
                1,
                15,
                127,
                128,
                129,
                1000,
                4099,
                block,
                3 * block + 7,
                400_001,
            ] {
                for (kind, data) in [
                    ("smooth", smooth_f32_bytes(n.div_ceil(4))[..n].to_vec()),
                    ("random", random_bytes(n, n as u64 + typesize as u64)),
                    ("zeros", vec![0u8; n]),
                ] {
                    let c = blosc::compress(&data, typesize, &opts).unwrap();
                    let h = header(&c);
                    let what = format!("{kind} n={n} typesize={typesize} {shuffle:?}");
                    assert_eq!(
                        (h.version, h.versionlz, h.typesize),
                        (2, 1, typesize as u8),
                        "{what}"
                    );
                    assert_eq!(
                        (h.nbytes as usize, h.cbytes as usize),
                        (n, c.len()),
                        "{what}"
                    );
                    assert_eq!(h.codec(), "zstd", "{what}");
                    assert_eq!(h.flags & 0x01 != 0, shuffle == Shuffle::Byte, "{what}");
                    assert_eq!(h.flags & 0x10, 0x10, "zstd blocks are never split: {what}");
                    // Never larger than numcodecs' output buffer (input + 16).
                    assert!(c.len() <= n + 16, "{what}: {} bytes", c.len());
                    if n < 128 || kind == "random" {
                        assert!(h.memcpyed() && c.len() == n + 16, "{what}");
                    } else if kind == "zeros" {
                        assert!(!h.memcpyed() && c.len() < n / 2, "{what}: {}", c.len());
                    } else if typesize == 4 && shuffle == Shuffle::Byte && n >= 4099 {
                        // Shuffling groups the slowly varying sign/exponent bytes.
                        assert!(!h.memcpyed() && c.len() < n * 3 / 4, "{what}: {}", c.len());
                    }
                    assert_eq!(blosc::decompress(&c).unwrap(), data, "{what}");
                    assert_eq!(blosc::decompress_expecting(&c, n).unwrap(), data, "{what}");
                }
            }
        }
    }
}

#[test]
fn blosc_empty_chunk_matches_numcodecs() {
    // numcodecs' Blosc(cname='zstd', clevel=3, shuffle=1).encode(np.zeros(0, 'f4')).
    let c = blosc::compress(&[], 4, &BloscOptions::default()).unwrap();
    assert_eq!(c, [2, 1, 0x93, 4, 0, 0, 0, 0, 1, 0, 0, 0, 16, 0, 0, 0]);
    assert_eq!(blosc::decompress(&c).unwrap(), Vec::<u8>::new());
}

#[test]
fn blosc_stores_incompressible_blocks_raw_inside_a_compressed_chunk() {
    // Block 1 of 3 is random: its stream is kept raw (csize == block size) while the chunk as a
    // whole stays compressed.
    let block = 131072;
    let mut data = smooth_f32_bytes(block / 4);
    data.extend(random_bytes(block, 5));
    data.extend(vec![7u8; 1000]);
    let c = blosc::compress(&data, 4, &BloscOptions::default()).unwrap();
    let h = header(&c);
    assert!(!h.memcpyed());
    assert_eq!(h.blocksize as usize, block);
    let start = u32::from_le_bytes(c[20..24].try_into().unwrap()) as usize;
    let csize = u32::from_le_bytes(c[start..start + 4].try_into().unwrap()) as usize;
    assert_eq!(csize, block, "the random block is stored raw");
    assert_eq!(blosc::decompress(&c).unwrap(), data);
    // clevel 0 is a plain copy, as in c-blosc.
    let opts = BloscOptions {
        clevel: 0,
        ..BloscOptions::default()
    };
    let c = blosc::compress(&data, 4, &opts).unwrap();
    assert!(header(&c).memcpyed() && c.len() == data.len() + 16);
    assert_eq!(blosc::decompress(&c).unwrap(), data);
}

/// Builds a chunk the way c-blosc does for splitting codecs (one zstd stream per byte plane), as
/// c-blosc writes zstd under `BLOSC_SPLITMODE=ALWAYS`: the decoder must follow the split rule.
fn split_chunk(data: &[u8], typesize: usize, blocksize: usize) -> Vec<u8> {
    let nblocks = data.len().div_ceil(blocksize);
    let mut body = Vec::new();
    let mut starts = Vec::new();
    for (b, block) in data.chunks(blocksize).enumerate() {
        starts.push(16 + 4 * nblocks + body.len());
        let n = block.len() / typesize;
        let mut sh = vec![0u8; block.len()];
        for i in 0..n {
            for j in 0..typesize {
                sh[j * n + i] = block[i * typesize + j];
            }
        }
        sh[n * typesize..].copy_from_slice(&block[n * typesize..]);
        let leftover = b == nblocks - 1 && data.len() % blocksize != 0;
        let nsplits = if !leftover && block.len() / typesize >= 128 {
            typesize
        } else {
            1
        };
        for part in sh.chunks(block.len() / nsplits) {
            let z = zstd::bulk::compress(part, 5).unwrap();
            let (len, bytes) = if z.len() < part.len() {
                (z.len(), z)
            } else {
                (part.len(), part.to_vec())
            };
            body.extend_from_slice(&(len as u32).to_le_bytes());
            body.extend_from_slice(&bytes);
        }
    }
    let mut c = vec![2u8, 1, 0x81, typesize as u8];
    c.extend_from_slice(&(data.len() as u32).to_le_bytes());
    c.extend_from_slice(&(blocksize as u32).to_le_bytes());
    c.extend_from_slice(&((16 + 4 * nblocks + body.len()) as u32).to_le_bytes());
    for s in starts {
        c.extend_from_slice(&(s as u32).to_le_bytes());
    }
    c.extend_from_slice(&body);
    c
}

#[test]
fn blosc_decodes_split_streams_and_leftover_blocks() {
    let mut data = smooth_f32_bytes(3000);
    data.extend(random_bytes(1001, 9)); // stored-raw streams and a short, unsplit last block
    let c = split_chunk(&data, 4, 4096);
    assert_eq!(blosc::decompress(&c).unwrap(), data);
}

#[test]
fn malformed_blosc_chunks_are_errors_naming_the_problem() {
    let data = smooth_f32_bytes(100_000);
    let good = blosc::compress(&data, 4, &BloscOptions::default()).unwrap();
    let err = |bytes: &[u8]| blosc::decompress(bytes).unwrap_err();
    let patched = |at: usize, v: u8| {
        let mut b = good.clone();
        b[at] = v;
        b
    };
    assert_eq!(err(&good[..10]), BloscError::TooShort { len: 10 });
    assert!(err(&patched(0, 3)).to_string().contains("version 3"));
    assert!(err(&patched(2, good[2] | 0x08))
        .to_string()
        .contains("reserved"));
    let lz4 = err(&patched(2, (good[2] & 0x1f) | (1 << 5))).to_string();
    assert!(lz4.contains("lz4"), "{lz4}");
    let zlib = err(&patched(2, (good[2] & 0x1f) | (3 << 5))).to_string();
    assert!(zlib.contains("zlib"), "{zlib}");
    assert_eq!(err(&patched(2, good[2] | 0x04)), BloscError::BitShuffle);
    assert!(err(&patched(1, 9))
        .to_string()
        .contains("codec format version 9"));
    let cut = err(&good[..good.len() - 1]).to_string();
    assert!(cut.contains("cbytes") && cut.contains("truncated"), "{cut}");
    // A block start pointing outside the chunk, and a corrupt zstd stream.
    let mut b = good.clone();
    b[16..20].copy_from_slice(&u32::MAX.to_le_bytes());
    assert!(
        matches!(err(&b), BloscError::BadBlock { block: 0, .. }),
        "{}",
        err(&b)
    );
    let mut b = good.clone();
    let start = u32::from_le_bytes(b[16..20].try_into().unwrap()) as usize;
    for x in &mut b[start + 4..start + 24] {
        *x ^= 0x5a;
    }
    assert!(
        matches!(
            err(&b),
            BloscError::Zstd { block: 0, .. } | BloscError::BadBlock { .. }
        ),
        "{}",
        err(&b)
    );
    // A header claiming more blocks than the chunk has room for is refused before allocating.
    let mut b = good.clone();
    b[8..12].copy_from_slice(&1u32.to_le_bytes());
    assert!(err(&b).to_string().contains("block table"), "{}", err(&b));
    // Memcpyed chunks must hold exactly nbytes.
    let mut m = blosc::compress(&[1, 2, 3], 1, &BloscOptions::default()).unwrap();
    m.push(0);
    m[12] += 1;
    assert!(err(&m).to_string().contains("memcpyed"));
    // The expected size is checked first.
    assert_eq!(
        blosc::decompress_expecting(&good, 12).unwrap_err(),
        BloscError::UnexpectedSize {
            expected: 12,
            actual: data.len()
        }
    );
    // Random corruption anywhere never panics.
    let mut rng = Rng::new(3);
    let split = split_chunk(&data[..40_000], 4, 8192);
    for base in [&good, &split] {
        for _ in 0..3000 {
            let mut b = base.clone();
            for _ in 0..1 + rng.below(3) {
                let at = rng.below(b.len());
                b[at] = rng.next_u64() as u8;
            }
            let _ = blosc::decompress(&b);
        }
    }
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

    // Chunk level: c-blosc (through numcodecs) decodes the chunk forms our encoder emits and the
    // split-stream form built by hand, byte for byte. (An empty chunk is left out: numcodecs
    // cannot decode even its own; ours is byte-identical to it, see the round-trip test.)
    let mut mixed = smooth_f32_bytes(32768);
    mixed.extend(random_bytes(131072, 5));
    mixed.extend(vec![3u8; 999]);
    let cases: Vec<(&str, Vec<u8>, Vec<u8>)> = vec![
        (
            "tiny",
            vec![9; 100],
            blosc::compress(&[9; 100], 4, &BloscOptions::default()).unwrap(),
        ),
        (
            "mixed",
            mixed.clone(),
            blosc::compress(&mixed, 4, &BloscOptions::default()).unwrap(),
        ),
        (
            "noshuffle",
            mixed.clone(),
            blosc::compress(
                &mixed,
                8,
                &BloscOptions {
                    shuffle: Shuffle::None,
                    ..BloscOptions::default()
                },
            )
            .unwrap(),
        ),
        (
            "split",
            mixed[..50_001].to_vec(),
            split_chunk(&mixed[..50_001], 4, 8192),
        ),
    ];
    let chunks = dir.join("chunks");
    std::fs::create_dir_all(&chunks).unwrap();
    for (name, _, c) in &cases {
        std::fs::write(chunks.join(format!("{name}.blosc")), c).unwrap();
    }
    python(&format!(
        r#"
import glob
from numcodecs import Blosc
for p in glob.glob(r'{dir}/*.blosc'):
    open(p[:-6] + '.out', 'wb').write(bytes(Blosc().decode(open(p, 'rb').read())))
"#,
        dir = chunks.display()
    ));
    for (name, data, _) in &cases {
        let out = std::fs::read(chunks.join(format!("{name}.out"))).unwrap();
        assert!(&out == data, "numcodecs decodes {name} differently");
    }
    std::fs::remove_dir_all(&dir).ok();
}

/// `cargo test --release --test zarr_store -- --ignored --nocapture measure`: ratio and speed on
/// a 500-frame, 4096-point chunk (synthetic depth-camera clouds: a table plane with noise and
/// integer colours, as the RealSense pipeline produces).
#[test]
#[ignore]
fn measure_blosc_on_a_point_cloud_chunk() {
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
    let t0 = std::time::Instant::now();
    let c = blosc::compress(&bytes, 4, &BloscOptions::default()).unwrap();
    let enc = t0.elapsed().as_secs_f64();
    let t0 = std::time::Instant::now();
    let d = blosc::decompress(&c).unwrap();
    let dec = t0.elapsed().as_secs_f64();
    assert!(d == bytes);
    let mb = bytes.len() as f64 / 1e6;
    eprintln!(
        "point cloud chunk {mb:.1} MB -> {:.1} MB (ratio {:.2}); encode {:.0} MB/s, decode {:.0} MB/s ({} threads)",
        c.len() as f64 / 1e6,
        bytes.len() as f64 / c.len() as f64,
        mb / enc,
        mb / dec,
        rayon::current_num_threads()
    );
}
