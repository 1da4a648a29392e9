//! Training runs: a run directory with metrics and an EMA checkpoint; an interrupted run resumes
//! to the same result; bad datasets are named.

use burn::backend::{Autodiff, Flex};
use idp3::data::EpisodeData;
use idp3::policy::idp3::train;
use idp3::policy::idp3::Idp3Config;
use idp3::policy::idp3::Idp3Policy;
use idp3::policy::TrainConfig;
use idp3::policy::{Observation, Policy};
use idp3::util::rng::Rng;

mod common;

type B = Autodiff<Flex>;

fn tiny() -> Idp3Config {
    common::tiny_policy()
}

fn data(cfg: &Idp3Config) -> EpisodeData {
    let mut rng = Rng::new(2);
    let frames = 40;
    let ppf = 48;
    EpisodeData {
        points: (0..frames * ppf * 3)
            .map(|_| rng.range(-0.4, 0.4) as f32)
            .collect(),
        points_per_frame: ppf,
        state: (0..frames * cfg.state_dim)
            .map(|k| (k as f32 * 0.01).sin())
            .collect(),
        action: (0..frames * cfg.action_dim)
            .map(|k| (k as f32 * 0.02).cos() * 0.5)
            .collect(),
        episode_ends: vec![25, 40],
        images: None,
        image_size: 0,
        camera: None,
    }
}

fn tc() -> TrainConfig {
    TrainConfig {
        steps: 12,
        batch_size: 4,
        lr: 1e-3,
        warmup_steps: 3,
        checkpoint_every: 4,
        log_every: 1,
        keep_steps: vec![6, 12],
        ..TrainConfig::default()
    }
}

/// The metric lines without their wall-clock time (the one value a resumed run may change).
fn without_wall_time(metrics: &str) -> Vec<serde_json::Value> {
    metrics
        .lines()
        .map(|l| {
            let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
            assert!(v["wall_s"].as_f64().is_some_and(|w| w >= 0.0), "{l}");
            v.as_object_mut().unwrap().remove("wall_s");
            v
        })
        .collect()
}

fn act(run: &std::path::Path, cfg: &Idp3Config) -> Vec<u32> {
    let dir = idp3::policy::factory::checkpoint_dir(run);
    let mut p = Idp3Policy::<Flex>::load(&dir, Default::default(), 0).unwrap();
    let mut rng = Rng::new(5);
    let obs = Observation {
        points: (0..cfg.num_points)
            .map(|_| [rng.range(-0.3, 0.3) as f32, 0.1, 0.5])
            .collect(),
        state: vec![0.1, 0.2, 0.3],
        image: None,
    };
    p.act(&obs)
        .unwrap()
        .into_iter()
        .flatten()
        .map(f32::to_bits)
        .collect()
}

fn temp(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("idp3-train-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

#[test]
fn an_interrupted_run_resumes_to_the_same_result() {
    let cfg = tiny();
    let d = data(&cfg);
    let device = Default::default();
    let a = temp("a");
    let s = train::<B>(&cfg, &tc(), &d, &a, false, &device, |_, _| true).unwrap();
    assert_eq!(s.steps, 12);
    let metrics = std::fs::read_to_string(a.join("metrics.jsonl")).unwrap();
    assert_eq!(metrics.lines().count(), 12);
    // The loss curve is a 640 x 400 PNG.
    let png = std::fs::read(a.join("loss_curve.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");
    assert_eq!(u32::from_be_bytes(png[16..20].try_into().unwrap()), 640);
    for f in ["model.mpk", "config.json", "normalizer.json", "state.json"] {
        assert!(a.join("checkpoint").join(f).exists(), "{f}");
    }
    assert!(a.join("train_config.json").exists() && a.join("policy_config.json").exists());
    // The kept steps' policies, the last one the final checkpoint's EMA policy.
    for step in [6, 12] {
        let snap = TrainConfig::snapshot_dir(&a, step);
        assert!(snap.join("model.mpk").exists(), "{}", snap.display());
    }
    assert!(!TrainConfig::snapshot_dir(&a, 4).exists());
    assert_eq!(
        act(&TrainConfig::snapshot_dir(&a, 12), &cfg),
        act(&a, &cfg),
        "the step-12 snapshot is the final policy"
    );
    assert_ne!(act(&TrainConfig::snapshot_dir(&a, 6), &cfg), act(&a, &cfg));

    // Interrupted after step 10 (the last checkpoint is step 8), then resumed.
    let b = temp("b");
    train::<B>(&cfg, &tc(), &d, &b, false, &device, |step, _| step < 10).unwrap();
    assert_eq!(
        std::fs::read_to_string(b.join("metrics.jsonl"))
            .unwrap()
            .lines()
            .count(),
        10
    );
    let s = train::<B>(&cfg, &tc(), &d, &b, true, &device, |_, _| true).unwrap();
    assert_eq!(s.resumed_from, 8);
    assert_eq!(
        without_wall_time(&std::fs::read_to_string(b.join("metrics.jsonl")).unwrap()),
        without_wall_time(&metrics),
        "no line lost or duplicated, the same values"
    );
    assert_eq!(
        act(&a, &cfg),
        act(&b, &cfg),
        "the resumed EMA policy acts identically"
    );
    // A different policy config cannot resume this run.
    let mut other = cfg.clone();
    other.state_hidden = 16;
    let e = train::<B>(&other, &tc(), &d, &b, true, &device, |_, _| true)
        .unwrap_err()
        .to_string();
    assert!(e.contains("another policy config"), "{e}");
    std::fs::remove_dir_all(&a).ok();
    std::fs::remove_dir_all(&b).ok();
}

#[test]
fn bad_datasets_are_named() {
    let cfg = tiny();
    let device = Default::default();
    let dir = temp("bad");
    let mut d = data(&cfg);
    d.state.truncate(d.state.len() - 3);
    let e = train::<B>(&cfg, &tc(), &d, &dir, false, &device, |_, _| true)
        .unwrap_err()
        .to_string();
    assert!(e.contains("state") && e.contains("width 3"), "{e}");
    let mut d = data(&cfg);
    d.action[7] = f32::NAN;
    assert!(
        train::<B>(&cfg, &tc(), &d, &dir, false, &device, |_, _| true)
            .unwrap_err()
            .to_string()
            .contains("non-finite")
    );
    let mut d = data(&cfg);
    d.episode_ends = vec![30, 20];
    assert!(
        train::<B>(&cfg, &tc(), &d, &dir, false, &device, |_, _| true)
            .unwrap_err()
            .to_string()
            .contains("episode_ends")
    );
    std::fs::remove_dir_all(&dir).ok();
}
