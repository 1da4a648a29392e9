//! Every method (iDP3, DP3, DP) through the factory's one code path: training lowers the loss,
//! checkpoints round-trip, training is deterministic, config errors are named, DP augments as the
//! reference does (or, for older runs, only in training), and pretrained ResNet18 weights load (frozen or fine-tuned) with named errors.

use idp3::policy::common::diffusion::diffusion_loss;
use std::path::{Path, PathBuf};

use burn::backend::Flex;
use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::backend::Backend;
use burn::tensor::Tensor;
use idp3::data::EpisodeData;
use idp3::policy::dp::resnet::{torchvision_keys, PretrainedError};
use idp3::policy::dp::{
    init_dp_model, load_dp_checkpoint, rotate_nearest, DpAugmentation, DpConfig, DpModel, DpPolicy,
    ImagePipeline, PretrainedEncoder, PretrainedMode,
};
use idp3::policy::idp3::Idp3Policy;
use idp3::policy::idp3::{EncoderKind, Idp3Config};
use idp3::policy::TrainConfig;
use idp3::policy::{load_policy, Normalizer, Profile};
use idp3::policy::{stored_config, train_policy, CloudFrame, Method, PolicyConfig};
use idp3::policy::{Observation, Policy, PolicyError};
use idp3::util::rng::Rng;

mod common;

fn tiny_idp3() -> Idp3Config {
    common::tiny_policy()
}

fn tiny_dp3() -> Idp3Config {
    Idp3Config {
        horizon: 4,
        n_action_steps: 3,
        encoder: EncoderKind::Linear,
        train_timesteps: 100,
        ..common::tiny_policy()
    }
}

fn tiny_dp() -> DpConfig {
    DpConfig {
        horizon: 8,
        n_action_steps: 7,
        action_dim: 4,
        state_dim: 3,
        image_size: 24,
        crop_size: 20,
        resnet_width: 8,
        down_dims: vec![16, 32],
        n_groups: 4,
        step_embed_dim: 8,
        ..DpConfig::paper()
    }
}

fn tiny(method: Method) -> PolicyConfig {
    match method {
        Method::Idp3 => PolicyConfig::Idp3(tiny_idp3()),
        Method::Dp3 => PolicyConfig::Dp3(tiny_dp3()),
        Method::Dp => PolicyConfig::Dp(tiny_dp()),
    }
}

const IMG: usize = 24;

/// Two short episodes whose actions follow the state; every frame has a cloud and an image.
fn data() -> EpisodeData {
    let mut rng = Rng::new(2);
    let (frames, ppf) = (24, 40);
    EpisodeData {
        points: (0..frames * ppf * 3)
            .map(|_| rng.range(-0.4, 0.4) as f32)
            .collect(),
        points_per_frame: ppf,
        state: (0..frames * 3).map(|k| (k as f32 * 0.05).sin()).collect(),
        action: (0..frames * 4)
            .map(|k| (k as f32 * 0.07).cos() * 0.5)
            .collect(),
        episode_ends: vec![12, 24],
        images: Some(
            (0..frames * IMG * IMG * 3)
                .map(|_| rng.below(256) as u8)
                .collect(),
        ),
        image_size: IMG,
        camera: None,
    }
}

fn tc(steps: usize) -> TrainConfig {
    TrainConfig {
        steps,
        batch_size: 8,
        lr: 2e-3,
        warmup_steps: 2,
        checkpoint_every: 1000,
        log_every: 1,
        ..TrainConfig::default()
    }
}

fn temp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("idp3-methods-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn obs(cfg: &PolicyConfig, k: u64) -> Observation {
    let mut rng = Rng::new(100 + k);
    match cfg {
        PolicyConfig::Dp(c) => Observation::random_image(IMG as u32, c.state_dim, &mut rng),
        PolicyConfig::Idp3(c) | PolicyConfig::Dp3(c) => {
            Observation::random(c.num_points, c.state_dim, &mut rng)
        }
    }
}

fn actions(p: &mut dyn Policy, cfg: &PolicyConfig) -> Vec<u32> {
    p.reset();
    (0..3)
        .flat_map(|k| p.act(&obs(cfg, k)).unwrap())
        .flatten()
        .map(f32::to_bits)
        .collect()
}

fn mean(v: &[f32]) -> f32 {
    v.iter().sum::<f32>() / v.len() as f32
}

#[test]
fn every_method_trains_and_its_loss_falls() {
    for method in [Method::Idp3, Method::Dp3, Method::Dp] {
        let cfg = tiny(method);
        let run = temp(&format!("loss-{}", method.name()));
        let mut losses = Vec::new();
        // DP's epsilon-prediction loss starts near 1 (the noise variance) and falls more slowly
        // than the sample-prediction loss of the point-cloud methods, under augmentations that
        // change every batch: it gets more steps and a looser bound.
        let (steps, factor) = if method == Method::Dp {
            (90, 0.95)
        } else {
            (30, 0.8)
        };
        let s = train_policy(&cfg, &tc(steps), &data(), &run, false, |_, l| {
            losses.push(l);
            true
        })
        .unwrap();
        assert_eq!(s.steps, steps);
        assert!(
            losses.iter().all(|l| l.is_finite()),
            "{method:?}: {losses:?}"
        );
        let window = steps / 5;
        let (first, last) = (mean(&losses[..window]), mean(&losses[steps - window..]));
        assert!(
            last < factor * first,
            "{method:?}: loss {first} -> {last} ({losses:?})"
        );
        // The run directory describes itself.
        assert_eq!(stored_config(&run).unwrap(), cfg);
        let _ = std::fs::remove_dir_all(&run);
    }
}

#[test]
fn checkpoints_round_trip_and_training_is_deterministic() {
    for method in [Method::Idp3, Method::Dp3, Method::Dp] {
        let cfg = tiny(method);
        let (a, b) = (
            temp(&format!("det-a-{}", method.name())),
            temp(&format!("det-b-{}", method.name())),
        );
        let sa = train_policy(&cfg, &tc(3), &data(), &a, false, |_, _| true).unwrap();
        let sb = train_policy(&cfg, &tc(3), &data(), &b, false, |_, _| true).unwrap();
        assert_eq!(sa.final_loss.to_bits(), sb.final_loss.to_bits());
        // The run directory and its checkpoint directory load the same policy.
        let mut pa = load_policy(&a, 7).unwrap();
        let mut pa2 = load_policy(&a.join("checkpoint"), 7).unwrap();
        let mut pb = load_policy(&b, 7).unwrap();
        assert_eq!(pa.inputs(), cfg.inputs(), "{method:?}");
        let x = actions(pa.as_mut(), &cfg);
        assert_eq!(x, actions(pa2.as_mut(), &cfg), "{method:?}: reload");
        assert_eq!(
            x,
            actions(pb.as_mut(), &cfg),
            "{method:?}: same seed, same weights"
        );
        let mut other = load_policy(&a, 8).unwrap();
        assert_ne!(
            x,
            actions(other.as_mut(), &cfg),
            "{method:?}: the seed matters"
        );
        let _ = std::fs::remove_dir_all(&a);
        let _ = std::fs::remove_dir_all(&b);
    }
}

/// The offline metric's positive control through the whole pipeline (train, store, load, normalise,
/// observe, sample, un-normalise): a point-cloud policy trained on two short episodes reproduces
/// their actions far better than holding still, and an untrained one does not. A bug anywhere on
/// that path (a chunk shifted by a frame, the wrong normaliser, the EMA weights not stored) shows
/// here as a training-set error near holding still's.
#[test]
fn a_trained_policy_reproduces_its_training_actions_offline() {
    use idp3::policy::offline::action_error;
    for method in [Method::Idp3, Method::Dp3] {
        let cfg = tiny(method);
        let run = temp(&format!("offline-{}", method.name()));
        let untrained = temp(&format!("offline-untrained-{}", method.name()));
        // 1500 steps (about 500 epochs of the 24 windows): at 400 the tiny iDP3 still scored
        // 0.397 against holding still's 0.345, at 1500 0.099 (lr 2e-3 and 5e-4 alike).
        train_policy(&cfg, &tc(1500), &data(), &run, false, |_, _| true).unwrap();
        train_policy(&cfg, &tc(1), &data(), &untrained, false, |_, _| true).unwrap();
        let mut policy = load_policy(&run, 0).unwrap();
        let fit = action_error(policy.as_mut(), &data(), 48, 5).unwrap();
        let mut policy = load_policy(&untrained, 0).unwrap();
        let raw = action_error(policy.as_mut(), &data(), 48, 5).unwrap();
        assert!(
            fit.rmse < 0.5 * fit.hold_rmse,
            "{method:?}: trained {fit:?}, untrained {raw:?}"
        );
        assert!(raw.rmse > fit.hold_rmse, "{method:?}: untrained {raw:?}");
        assert_eq!(fit.channels.len(), 4);
        let _ = std::fs::remove_dir_all(&run);
        let _ = std::fs::remove_dir_all(&untrained);
    }
}

#[test]
fn dp3_normalises_observations_and_reads_world_clouds() {
    let run = temp("dp3-norm");
    train_policy(&tiny(Method::Dp3), &tc(1), &data(), &run, false, |_, _| {
        true
    })
    .unwrap();
    let p = Idp3Policy::<Flex>::load(&run.join("checkpoint"), Default::default(), 0).unwrap();
    let norm = p
        .obs_normalizer()
        .expect("DP3 stores its observation normaliser");
    assert_eq!(norm.state.dim(), 3);
    assert_eq!(norm.points.as_ref().map(|n| n.dim()), Some(3));
    let loaded = load_policy(&run, 0).unwrap();
    assert_eq!(loaded.inputs().cloud, Some(CloudFrame::World));
    let _ = std::fs::remove_dir_all(&run);
}

#[test]
fn plain_idp3_checkpoints_still_load() {
    let cfg = tiny_idp3();
    let d = Default::default();
    let model = idp3::policy::idp3::Idp3Model::<Flex>::new_seeded(&cfg, &d, 3);
    let norm = Normalizer::fit_limits(&data().action, 4).unwrap();
    let mut p = Idp3Policy::new(model, cfg.clone(), norm, d, 1).unwrap();
    let dir = temp("legacy");
    p.save(&dir).unwrap();
    assert!(!dir.join("policy.json").exists());
    let mut back = load_policy(&dir, 1).unwrap();
    let pc = PolicyConfig::Idp3(cfg);
    assert_eq!(actions(&mut p, &pc), actions(back.as_mut(), &pc));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn configs_are_tagged_and_their_errors_named() {
    for m in [Method::Idp3, Method::Dp3, Method::Dp] {
        for p in [Profile::Cpu, Profile::Paper] {
            let c = PolicyConfig::profile(m, p);
            c.validate().unwrap();
            let json = serde_json::to_string(&c).unwrap();
            assert!(json.contains(&format!("\"type\":\"{}\"", m.name())));
            assert_eq!(PolicyConfig::parse(&json, true, "x.json").unwrap(), c);
        }
    }
    // DP3's published sizes.
    let PolicyConfig::Dp3(d) = PolicyConfig::profile(Method::Dp3, Profile::Paper) else {
        unreachable!()
    };
    assert_eq!(
        (
            d.down_dims.clone(),
            d.train_timesteps,
            d.horizon,
            d.n_obs_steps,
            d.n_action_steps,
            d.encoder_out
        ),
        (vec![512, 1024, 2048], 100, 4, 2, 3, 64)
    );
    // DP as iDP3's repository configures it (`dp_224x224_r3m.yaml`): iDP3's U-Net and 50
    // timesteps, not the original DP's [512, 1024, 2048] and 100.
    let PolicyConfig::Dp(d) = PolicyConfig::profile(Method::Dp, Profile::Paper) else {
        unreachable!()
    };
    assert_eq!(
        (
            d.down_dims.clone(),
            d.train_timesteps,
            d.horizon,
            d.n_obs_steps
        ),
        (vec![256, 512, 1024], 50, 16, 2)
    );
    // The reference's batch and epochs per method.
    use idp3::policy::factory::{reference_epochs, reference_train_config};
    assert_eq!(
        [Method::Idp3, Method::Dp3, Method::Dp]
            .map(|m| (reference_train_config(m).batch_size, reference_epochs(m))),
        [(64, 301.0), (128, 3000.0), (32, 301.0)]
    );
    // TOML with the tag, and the plain iDP3 config of older runs.
    let toml_text = "type = \"dp\"\n".to_string() + &toml::to_string(&DpConfig::cpu()).unwrap();
    assert_eq!(
        PolicyConfig::parse(&toml_text, false, "dp.toml").unwrap(),
        PolicyConfig::Dp(DpConfig::cpu())
    );
    let plain = toml::to_string(&Idp3Config::cpu()).unwrap();
    assert_eq!(
        PolicyConfig::parse(&plain, false, "old.toml").unwrap(),
        PolicyConfig::Idp3(Idp3Config::cpu())
    );
    // Unknown field, unknown type, wrong value: each named.
    let mut v = serde_json::to_value(PolicyConfig::profile(Method::Dp, Profile::Cpu)).unwrap();
    v["resnet_depth"] = serde_json::json!(34);
    let e = PolicyConfig::parse(&v.to_string(), true, "bad.json")
        .unwrap_err()
        .to_string();
    assert!(e.contains("resnet_depth") && e.contains("bad.json"), "{e}");
    let mut v = serde_json::to_value(PolicyConfig::profile(Method::Dp3, Profile::Cpu)).unwrap();
    v["type"] = serde_json::json!("dp4");
    let e = PolicyConfig::parse(&v.to_string(), true, "tag.json")
        .unwrap_err()
        .to_string();
    assert!(e.contains("dp4"), "{e}");
    let mut v = serde_json::to_value(PolicyConfig::profile(Method::Dp, Profile::Cpu)).unwrap();
    v["crop_size"] = serde_json::json!(500);
    let e = PolicyConfig::parse(&v.to_string(), true, "crop.json")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("crop.json") && e.contains("`dp.crop_size` = 500"),
        "{e}"
    );
    // A dataset without the images DP needs.
    let mut d = data();
    d.images = None;
    let e = train_policy(
        &tiny(Method::Dp),
        &tc(1),
        &d,
        &temp("noimg"),
        false,
        |_, _| true,
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("no images"), "{e}");
}

/// The augmentation of runs made before the reference's: per-sample crops and jitter in training,
/// the deterministic centre crop at inference.
#[test]
fn dp_training_crop_augments_only_in_training() {
    let cfg = DpConfig {
        augmentation: DpAugmentation::TrainingCrop,
        normalize_state: true,
        ..tiny_dp()
    };
    let pipe = ImagePipeline::new(&cfg);
    let img: Vec<u8> = (0..IMG * IMG * 3).map(|k| (k * 7 % 251) as u8).collect();
    let eval = pipe.eval_augment();
    assert_eq!(
        (eval.x, eval.y, eval.brightness, eval.hue),
        (2, 2, 1.0, 0.0)
    );
    let (mut a, mut b) = (Vec::new(), Vec::new());
    pipe.apply(&img, &eval, &mut a);
    pipe.apply(&img, &eval, &mut b);
    assert_eq!(a, b);
    // The centre crop, mapped to [-1, 1], nothing else.
    assert_eq!(a.len(), 3 * 20 * 20);
    assert_eq!(a[0], img[(2 * IMG + 2) * 3] as f32 / 255.0 * 2.0 - 1.0);
    let mut rng = Rng::new(4);
    let (t1, t2) = (pipe.train_augment(&mut rng), pipe.train_augment(&mut rng));
    assert_ne!(t1, t2);
    let (mut c, mut d) = (Vec::new(), Vec::new());
    pipe.apply(&img, &t1, &mut c);
    pipe.apply(&img, &t2, &mut d);
    assert_ne!(c, a);
    assert_ne!(c, d);
    // Seeded: the same generator state gives the same augmentation.
    assert_eq!(Rng::new(4).clone().below(5), Rng::new(4).below(5));
    // Inference is deterministic: the same frames give the same actions after a reset.
    let d0 = Default::default();
    let model = DpModel::<Flex>::new_seeded(&cfg, &d0, 1);
    let norm = Normalizer::fit_limits(&data().action, 4).unwrap();
    let sn = Normalizer::fit_limits(&data().state, 3).unwrap();
    let mut p = DpPolicy::new(model, cfg.clone(), norm, sn, d0, 3).unwrap();
    let pc = PolicyConfig::Dp(cfg);
    assert_eq!(actions(&mut p, &pc), actions(&mut p, &pc));
    // A frame without an image is a named error.
    let e = p.act(&Observation::random(0, 3, &mut rng)).unwrap_err();
    assert!(e.to_string().contains("RGB image"), "{e}");
}

/// iDP3's DP augmentation: crop 0.95, resize back, rotate within ±5°, jitter, drawn at inference
/// too (one draw per call for all frames), reproducibly for a seed; the network sees full-size
/// images; the state is not normalised; configs without the fields load as the older runs.
#[test]
fn dp_reference_augmentation_crops_resizes_rotates_and_draws_at_inference() {
    let paper = DpConfig::paper();
    assert_eq!(
        (
            paper.augmentation,
            paper.image_size,
            paper.crop_size,
            paper.input_size(),
            paper.normalize_state
        ),
        (DpAugmentation::Reference, 224, 212, 224, false)
    );
    assert_eq!(idp3::policy::dp::REFERENCE_ROTATION_DEG, 5.0);
    assert_eq!(DpConfig::cpu().crop_size, (0.95f64 * 96.0) as usize);
    let mut old = serde_json::to_value(DpConfig::cpu()).unwrap();
    let fields = old.as_object_mut().unwrap();
    fields.remove("augmentation");
    fields.remove("normalize_state");
    let old: DpConfig = serde_json::from_value(old).unwrap();
    assert_eq!(
        (old.augmentation, old.normalize_state),
        (DpAugmentation::TrainingCrop, true)
    );

    // Rotation: a quarter turn moves the top-left pixel to the bottom-left (counter-clockwise), a
    // small one keeps the centre and blackens the corners, none is the identity.
    let side = 8;
    let img: Vec<[u8; 3]> = (0..side * side).map(|k| [k as u8, 0, 255]).collect();
    assert_eq!(rotate_nearest(&img, side, 0.0), img);
    let quarter = rotate_nearest(&img, side, std::f32::consts::FRAC_PI_2);
    assert_eq!(quarter[(side - 1) * side], img[0]);
    let big: Vec<[u8; 3]> = vec![[200, 100, 50]; 64 * 64];
    let turned = rotate_nearest(&big, 64, 5f32.to_radians());
    assert_eq!(turned[32 * 64 + 32], big[0]);
    assert_eq!(turned[0], [0, 0, 0]);

    // The pipeline writes full-size images; draws differ and include a rotation within ±5°.
    let cfg = tiny_dp();
    assert_eq!(cfg.augmentation, DpAugmentation::Reference);
    let pipe = ImagePipeline::new(&cfg);
    assert_eq!(pipe.output_size, IMG);
    let img: Vec<u8> = (0..IMG * IMG * 3).map(|k| (k * 7 % 251) as u8).collect();
    let mut rng = Rng::new(4);
    let draws: Vec<_> = (0..50).map(|_| pipe.train_augment(&mut rng)).collect();
    assert!(draws.iter().all(|a| a.rotation.abs() <= 5f32.to_radians()));
    assert!(draws.iter().any(|a| a.rotation.abs() > 2f32.to_radians()));
    let mut out = Vec::new();
    pipe.apply(&img, &draws[0], &mut out);
    assert_eq!(out.len(), 3 * IMG * IMG);
    // Without rotation, jitter and with the crop at the origin, the centre pixel is the crop's
    // centre resized back (a smooth image, so the bilinear value is close to the source).
    let smooth: Vec<u8> = (0..IMG * IMG)
        .flat_map(|k| [(k % IMG * 8) as u8, (k / IMG * 8) as u8, 90])
        .collect();
    let plain = idp3::policy::dp::Augment {
        x: 0,
        y: 0,
        rotation: 0.0,
        brightness: 1.0,
        contrast: 1.0,
        saturation: 1.0,
        hue: 0.0,
    };
    let mut px = Vec::new();
    pipe.apply(&smooth, &plain, &mut px);
    let red_at = |u: usize, v: usize| (px[v * IMG + u] + 1.0) / 2.0 * 255.0;
    // Output column u samples crop column (u + 0.5) * 20 / 24 - 0.5: red = 8 x that.
    let expected = ((12.5f32 * 20.0 / 24.0 - 0.5) * 8.0).round();
    assert!(
        (red_at(12, 12) - expected).abs() <= 1.0,
        "{}",
        red_at(12, 12)
    );

    // Inference draws: the same observation twice in one episode is encoded under two draws, yet
    // a reset replays the episode exactly.
    let d0 = Default::default();
    let model = DpModel::<Flex>::new_seeded(&cfg, &d0, 1);
    let norm = Normalizer::fit_limits(&data().action, 4).unwrap();
    let mut p = DpPolicy::new(model, cfg.clone(), norm, Normalizer::identity(3), d0, 3).unwrap();
    let pc = PolicyConfig::Dp(cfg);
    assert_eq!(actions(&mut p, &pc), actions(&mut p, &pc));
}

/// Writes a ResNet18 file of `width` with torchvision's names (plus BatchNorm statistics and a
/// classifier, which are ignored), values from `seed`; `edit` may change the tensor list.
fn write_resnet(
    path: &Path,
    width: usize,
    seed: u64,
    edit: impl FnOnce(&mut Vec<(String, Vec<usize>)>),
) -> Vec<(String, Vec<f32>)> {
    let mut keys = torchvision_keys(width);
    keys.push(("bn1.running_mean".into(), vec![width]));
    keys.push(("bn1.num_batches_tracked".into(), vec![1]));
    keys.push(("fc.weight".into(), vec![10, 8 * width]));
    edit(&mut keys);
    let mut rng = Rng::new(seed);
    type Entry = (String, Vec<usize>, Vec<u8>, Vec<f32>);
    let values: Vec<Entry> = keys
        .into_iter()
        .map(|(k, shape)| {
            let n: usize = shape.iter().product();
            let v: Vec<f32> = (0..n).map(|_| rng.range(-0.1, 0.1) as f32).collect();
            let bytes = v.iter().flat_map(|x| x.to_le_bytes()).collect();
            (k, shape, bytes, v)
        })
        .collect();
    let views: Vec<(String, safetensors::tensor::TensorView)> = values
        .iter()
        .map(|(k, s, b, _)| {
            (
                k.clone(),
                safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), b)
                    .unwrap(),
            )
        })
        .collect();
    let bytes = safetensors::serialize(views, None).unwrap();
    std::fs::write(path, bytes).unwrap();
    values.into_iter().map(|(k, _, _, v)| (k, v)).collect()
}

fn with_pretrained(path: &Path, mode: PretrainedMode) -> DpConfig {
    DpConfig {
        pretrained: Some(PretrainedEncoder {
            path: path.to_path_buf(),
            mode,
            prefix: String::new(),
        }),
        ..tiny_dp()
    }
}

#[test]
fn pretrained_weights_load_by_torchvision_names() {
    let dir = temp("pretrained");
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("resnet18.safetensors");
    let written = write_resnet(&file, 8, 5, |_| {});
    let cfg = with_pretrained(&file, PretrainedMode::FineTuned);
    let model = init_dp_model::<Flex>(&cfg, &Default::default(), 0).unwrap();
    let loaded = model.encoder.torchvision_tensors();
    assert_eq!(loaded.len(), torchvision_keys(8).len());
    for (name, _, values) in &loaded {
        let (_, want) = written.iter().find(|(k, _)| k == name).unwrap();
        assert_eq!(values, want, "{name}");
    }

    let err = |cfg: &DpConfig| init_dp_model::<Flex>(cfg, &Default::default(), 0).unwrap_err();
    // A missing file.
    let e = err(&with_pretrained(
        &dir.join("none.safetensors"),
        PretrainedMode::Frozen,
    ));
    assert!(
        matches!(&e, PolicyError::Pretrained(PretrainedError::MissingFile { file, .. }) if file.contains("none.safetensors")),
        "{e}"
    );
    // A wrong shape.
    let bad = dir.join("shape.safetensors");
    write_resnet(&bad, 8, 5, |k| {
        k.iter_mut()
            .find(|(n, _)| n == "layer3.0.conv1.weight")
            .unwrap()
            .1 = vec![32, 16, 5, 5];
    });
    let e = err(&with_pretrained(&bad, PretrainedMode::Frozen));
    assert!(
        matches!(&e, PolicyError::Pretrained(PretrainedError::WrongShape { key, .. }) if key == "layer3.0.conv1.weight"),
        "{e}"
    );
    assert!(e.to_string().contains("[32, 16, 3, 3]"), "{e}");
    // A missing key.
    let bad = dir.join("key.safetensors");
    write_resnet(&bad, 8, 5, |k| {
        k.retain(|(n, _)| n != "layer2.0.downsample.1.bias")
    });
    let e = err(&with_pretrained(&bad, PretrainedMode::Frozen));
    assert!(
        matches!(&e, PolicyError::Pretrained(PretrainedError::MissingKey { key, .. }) if key == "layer2.0.downsample.1.bias"),
        "{e}"
    );
    // Not a safetensors file.
    let bad = dir.join("junk.safetensors");
    std::fs::write(&bad, b"not a tensor file").unwrap();
    let e = err(&with_pretrained(&bad, PretrainedMode::Frozen));
    assert!(
        matches!(&e, PolicyError::Pretrained(PretrainedError::Format { .. })),
        "{e}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// Every float parameter of a module, flattened, in visiting order.
fn values<B: Backend, M: Module<B>>(m: &M) -> Vec<f32> {
    struct V(Vec<f32>);
    impl<B: Backend> ModuleVisitor<B> for V {
        fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<B, D>>) {
            self.0.extend(p.val().into_data().to_vec::<f32>().unwrap());
        }
    }
    let mut v = V(Vec::new());
    m.visit(&mut v);
    v.0
}

#[test]
fn a_frozen_encoder_stays_fixed_while_the_rest_trains() {
    let dir = temp("frozen");
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("resnet18.safetensors");
    write_resnet(&file, 8, 6, |_| {});
    let d = Default::default();
    for mode in [PretrainedMode::Frozen, PretrainedMode::FineTuned] {
        let cfg = with_pretrained(&file, mode);
        let initial = init_dp_model::<Flex>(&cfg, &d, 0).unwrap();
        let run = dir.join(format!("{mode:?}"));
        train_policy(
            &PolicyConfig::Dp(cfg),
            &tc(2),
            &data(),
            &run,
            false,
            |_, _| true,
        )
        .unwrap();
        let (trained, _, _, _) = load_dp_checkpoint::<Flex>(&run.join("checkpoint"), &d).unwrap();
        assert_ne!(
            values(&trained.unet),
            values(&initial.unet),
            "{mode:?}: the U-Net trains"
        );
        let same = values(&trained.encoder) == values(&initial.encoder);
        assert_eq!(same, mode == PretrainedMode::Frozen, "{mode:?}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// Speed of each method's `cpu` profile (not a timed test: it prints, it asserts nothing about
/// time). Run with `cargo test --release --test policy_methods measure -- --ignored --nocapture`.
#[test]
#[ignore]
fn measure_cpu_profiles() {
    let (frames, ppf, s) = (40, 1024, 224);
    let mut rng = Rng::new(1);
    let data = EpisodeData {
        points: (0..frames * ppf * 3)
            .map(|_| rng.range(-0.4, 0.9) as f32)
            .collect(),
        points_per_frame: ppf,
        state: (0..frames * 32).map(|k| (k as f32 * 0.01).sin()).collect(),
        action: (0..frames * 25).map(|k| (k as f32 * 0.02).cos()).collect(),
        episode_ends: vec![20, 40],
        images: Some(
            (0..frames * s * s * 3)
                .map(|_| rng.below(256) as u8)
                .collect(),
        ),
        image_size: s,
        camera: None,
    };
    let batch = 32;
    for method in [Method::Idp3, Method::Dp3, Method::Dp] {
        let cfg = PolicyConfig::profile(method, Profile::Cpu);
        let run = temp(&format!("measure-{}", method.name()));
        let mut stamps = Vec::new();
        let tc = TrainConfig {
            steps: 4,
            batch_size: batch,
            checkpoint_every: 1000,
            ..TrainConfig::default()
        };
        train_policy(&cfg, &tc, &data, &run, false, |_, _| {
            stamps.push(std::time::Instant::now());
            true
        })
        .unwrap();
        // Steps 2..4 (the first includes setup).
        let per_step = (stamps[3] - stamps[0]).as_secs_f64() / 3.0;
        let mut p = load_policy(&run, 0).unwrap();
        let mut rng = Rng::new(2);
        let o = match &cfg {
            PolicyConfig::Dp(c) => Observation::random_image(224, c.state_dim, &mut rng),
            PolicyConfig::Idp3(c) | PolicyConfig::Dp3(c) => {
                Observation::random(c.num_points, c.state_dim, &mut rng)
            }
        };
        p.act(&o).unwrap();
        let mut ms = Vec::new();
        for _ in 0..5 {
            let t = std::time::Instant::now();
            p.act(&o).unwrap();
            ms.push(t.elapsed().as_secs_f64() * 1e3);
        }
        ms.sort_by(|a, b| a.partial_cmp(b).unwrap());
        println!(
            "{:>5} cpu profile: {:.1} train samples/s (batch {batch}), {:.1} ms per action chunk (median of 5, batch 1, frame cache)",
            method.name(),
            batch as f64 / per_step,
            ms[2]
        );
        let _ = std::fs::remove_dir_all(&run);
    }
}

#[test]
fn describe_covers_every_method_and_pins_resnet18() {
    let d = PolicyConfig::profile(Method::Dp, Profile::Paper).describe();
    // torchvision's ResNet18 without its classifier: 11,689,512 - 513,000 (GroupNorm's affine
    // parameters replace BatchNorm's one for one).
    assert_eq!(d["image_encoder"], 11_176_512);
    assert_eq!(d["global_cond_dim"], (512 + 32) * 2);
    let d3 = PolicyConfig::profile(Method::Dp3, Profile::Paper).describe();
    assert_eq!(d3["policy"], "dp3");
    assert_eq!(d3["global_cond_dim"], 256);
}

fn idp3_cli(args: &[&str]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_idp3"))
        .args(args)
        .output()
        .unwrap()
}

#[test]
fn cli_describes_every_method_and_names_bad_input() {
    let o = idp3_cli(&[
        "policy",
        "describe",
        "--method",
        "dp",
        "--profile",
        "cpu",
        "--json",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["policy"], "dp");
    assert_eq!(v["config"]["type"], "dp");
    let dir = temp("cli");
    std::fs::create_dir_all(&dir).unwrap();
    let bad = dir.join("bad.toml");
    std::fs::write(&bad, "type = \"dp3\"\nhorizon = 4\nwarp_speed = 9\n").unwrap();
    let o = idp3_cli(&["policy", "describe", "--config", bad.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("warp_speed"), "{err}");
    if !cfg!(feature = "cuda") {
        let o = idp3_cli(&[
            "train",
            "--data",
            dir.to_str().unwrap(),
            "--out",
            dir.join("run").to_str().unwrap(),
            "--backend",
            "cuda",
        ]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            !o.status.success() && err.contains("--features cuda"),
            "{err}"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// An in-memory demonstration of `frames` egocentric frames (no third-person view).
fn ego_dataset(frames: usize) -> idp3::record::Dataset {
    use idp3::record::{Episode, EpisodeMeta, FrameRecord};
    let meta = EpisodeMeta {
        task: "pick_place".into(),
        scene: "lab".into(),
        scene_file: String::new(),
        seed: 0,
        view: "ego".into(),
        control_period: 1.0 / 15.0,
        config: serde_json::Value::Null,
        crate_version: String::new(),
        state_names: Vec::new(),
        action_names: Vec::new(),
    };
    let frames = (0..frames)
        .map(|k| FrameRecord {
            tick: k as u64,
            time: k as f64 / 15.0,
            state: vec![k as f32; 3],
            action: vec![0.1 * k as f32; 4],
            ego_cloud: vec![[0.0, 0.1, 0.5, 1.0, 2.0, 3.0]; 20],
            third_cloud: None,
            world_cloud: None,
            rgb: None,
            events: Vec::new(),
            poses: Vec::new(),
        })
        .collect();
    idp3::record::Dataset::from_episodes(
        PathBuf::from("mem"),
        vec![Episode {
            path: PathBuf::from("mem/demo-000.mcap"),
            meta,
            frames,
        }],
    )
}

#[test]
fn demonstrations_give_each_method_its_input_or_a_named_error() {
    use idp3::data::episode_data_from_dataset;
    let ds = ego_dataset(5);
    let d = episode_data_from_dataset(&ds, &tiny(Method::Idp3).inputs()).unwrap();
    assert_eq!(
        (d.frames(), d.points_per_frame, d.points.len()),
        (5, 20, 5 * 20 * 3)
    );
    assert_eq!(&d.points[..3], &[0.0, 0.1, 0.5], "xyz only");
    assert_eq!(d.state[3..6], [1.0; 3]);
    for (m, what) in [(Method::Dp3, "world_cloud"), (Method::Dp, "rgb")] {
        let e = episode_data_from_dataset(&ds, &tiny(m).inputs())
            .unwrap_err()
            .to_string();
        assert!(
            e.contains(what) && e.contains("demo-000.mcap") && e.contains("frame 0"),
            "{e}"
        );
    }
}

/// DP's epsilon-prediction loss on one fixed batch (same images, timesteps and noise every step)
/// falls steadily: the model and its gradients are wired end to end.
#[test]
fn dp_overfits_a_fixed_batch() {
    use burn::backend::Autodiff;
    use burn::optim::{AdamWConfig, GradientsParams, Optimizer};
    use burn::tensor::TensorData;
    type A = Autodiff<Flex>;
    let cfg = tiny_dp();
    let d = Default::default();
    let mut model = DpModel::<A>::new_seeded(&cfg, &d, 0);
    let mut optim = AdamWConfig::new().init::<A, DpModel<A>>();
    let mut rng = Rng::new(9);
    let (b, c) = (4, cfg.input_size());
    let img: Vec<f32> = (0..b * 2 * 3 * c * c)
        .map(|_| rng.range(-1.0, 1.0) as f32)
        .collect();
    let st: Vec<f32> = (0..b * 2 * 3)
        .map(|_| rng.range(-1.0, 1.0) as f32)
        .collect();
    let act: Vec<f32> = (0..b * 8 * 4).map(|k| (k as f32 * 0.3).sin()).collect();
    let sched = cfg.scheduler();
    let mut losses = Vec::new();
    for _ in 0..30 {
        let f = model.encode_frames(
            Tensor::from_data(TensorData::new(img.clone(), [b * 2, 3, c, c]), &d),
            Tensor::from_data(TensorData::new(st.clone(), [b * 2, 3]), &d),
        );
        let w = f.dims()[1];
        let cond = f.reshape([b, 2 * w]);
        let a = Tensor::from_data(TensorData::new(act.clone(), [b, 8, 4]), &d);
        let loss = diffusion_loss(&model.unet, &sched, cond, a, &mut Rng::new(3));
        losses.push(loss.clone().into_scalar());
        let grads = GradientsParams::from_grads(loss.backward(), &model);
        model = optim.step(1e-3, model, grads);
    }
    assert!(losses.iter().all(|l| l.is_finite()));
    assert!(losses[29] < 0.3 * losses[0], "{losses:?}");
}
