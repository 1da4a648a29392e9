//! The zarr training store: round trip, Python's zarr reads it, bad stores are named, and
//! `idp3 train` trains from it into a run directory and resumes.

use std::process::Command;

use idp3::data::zarr::{read_array, write_array};
use idp3::data::{read_episodes, write_episodes};
use idp3::policy::train::EpisodeData;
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
    // Compressed arrays are refused by name.
    write_array(&dir, "data/action", &[20, 25], 500, &vec![0.0f32; 500]).unwrap();
    let meta = dir.join("data/action/.zarray");
    let text = std::fs::read_to_string(&meta).unwrap().replace(
        "\"compressor\": null",
        "\"compressor\": {\"id\": \"blosc\"}",
    );
    std::fs::write(&meta, text).unwrap();
    let e = read_episodes(&dir).unwrap_err().to_string();
    assert!(e.contains("blosc") && e.contains("data/action"), "{e}");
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
