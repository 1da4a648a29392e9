//! The policy at run time: checkpoints round-trip bit-exactly, the EMA follows its schedule, the
//! frame cache gives the same actions as encoding both frames, bad input is named.

use burn::backend::Flex;
use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::Tensor;
use idp3::policy::common::diffusion::sample_chunk;
use idp3::policy::common::ema::Ema;
use idp3::policy::idp3::{load_checkpoint, Idp3Policy};
use idp3::policy::idp3::{Idp3Config, Idp3Model};
use idp3::policy::Normalizer;
use idp3::policy::{Observation, Policy, PolicyError};
use idp3::util::rng::Rng;

type B = Flex;

fn small() -> Idp3Config {
    Idp3Config {
        num_points: 64,
        encoder_hidden: 16,
        encoder_out: 16,
        encoder_stages: 2,
        state_hidden: 16,
        state_out: 16,
        down_dims: vec![16, 32, 64],
        n_groups: 8,
        step_embed_dim: 16,
        ..Idp3Config::paper()
    }
}

fn normalizer(cfg: &Idp3Config) -> Normalizer {
    let mut rng = Rng::new(3);
    let data: Vec<f32> = (0..cfg.action_dim * 50)
        .map(|_| rng.range(-2.0, 2.0) as f32)
        .collect();
    Normalizer::fit_limits(&data, cfg.action_dim).unwrap()
}

fn obs(cfg: &Idp3Config, seed: u64) -> Observation {
    Observation::random(cfg.num_points, cfg.state_dim, &mut Rng::new(seed))
}

fn temp(name: &str) -> std::path::PathBuf {
    std::env::temp_dir().join(format!("idp3-{name}-{}", std::process::id()))
}

#[test]
fn a_checkpoint_round_trips_to_bit_identical_actions() {
    let cfg = small();
    let d = Default::default();
    let model = Idp3Model::<B>::new_seeded(&cfg, &d, 5);
    let mut a = Idp3Policy::new(model, cfg.clone(), normalizer(&cfg), d, 9).unwrap();
    let dir = temp("ckpt");
    a.save(&dir).unwrap();
    let mut b = Idp3Policy::<B>::load(&dir, d, 9).unwrap();
    for k in 0..3 {
        let o = obs(&cfg, k);
        let (x, y) = (a.act(&o).unwrap(), b.act(&o).unwrap());
        assert_eq!(x.len(), cfg.n_action_steps);
        assert_eq!(x[0].len(), cfg.action_dim);
        let bits = |v: &Vec<Vec<f32>>| v.iter().flatten().map(|f| f.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&x), bits(&y));
    }
    // A config that does not match the weights is refused with the file named.
    let mut other = cfg.clone();
    other.down_dims = vec![32, 64, 128];
    std::fs::write(dir.join("config.json"), serde_json::to_vec(&other).unwrap()).unwrap();
    let e = load_checkpoint::<B>(&dir, &d).err().unwrap().to_string();
    assert!(e.contains("model.mpk") && e.contains("do not match"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
    let e = Idp3Policy::<B>::load(&dir, d, 0).err().unwrap().to_string();
    assert!(e.contains("config.json"), "{e}");
}

#[test]
fn the_frame_cache_matches_encoding_both_frames() {
    let cfg = small();
    let d = Default::default();
    let model = Idp3Model::<B>::new_seeded(&cfg, &d, 2);
    let norm = Normalizer::identity(cfg.action_dim);
    let mut p = Idp3Policy::new(model.clone(), cfg.clone(), norm, d, 4).unwrap();
    let (o1, o2) = (obs(&cfg, 1), obs(&cfg, 2));
    p.act(&o1).unwrap();
    let cached = p.act(&o2).unwrap();
    // The same sampling noise: a fresh policy whose first call already sees both frames.
    let to_tensors = |os: &[&Observation]| {
        let pts: Vec<f32> = os
            .iter()
            .flat_map(|o| o.points.iter().flatten().copied())
            .collect();
        let st: Vec<f32> = os.iter().flat_map(|o| o.state.iter().copied()).collect();
        (
            Tensor::<B, 4>::from_data(
                burn::tensor::TensorData::new(pts, [1, os.len(), cfg.num_points, 3]),
                &d,
            ),
            Tensor::<B, 3>::from_data(
                burn::tensor::TensorData::new(st, [1, os.len(), cfg.state_dim]),
                &d,
            ),
        )
    };
    let (pts, st) = to_tensors(&[&o1, &o2]);
    let cond = model.global_cond(pts, st);
    let mut rng = Rng::derive(4, "policy-sampling");
    // Skip the noise the first call drew.
    let _ = sample_chunk(
        &model.unet,
        &cfg.scheduler(),
        cfg.inference_steps,
        cond.clone(),
        cfg.horizon,
        cfg.action_dim,
        &mut rng,
    );
    let direct = sample_chunk(
        &model.unet,
        &cfg.scheduler(),
        cfg.inference_steps,
        cond,
        cfg.horizon,
        cfg.action_dim,
        &mut rng,
    )
    .into_data()
    .to_vec::<f32>()
    .unwrap();
    let first = cfg.n_obs_steps - 1;
    for (k, a) in cached.iter().enumerate() {
        for (j, v) in a.iter().enumerate() {
            assert!((v - direct[(first + k) * cfg.action_dim + j]).abs() < 1e-5);
        }
    }
    // Reset restarts the history and the sampling stream.
    p.reset();
    let again = p.act(&o1).unwrap();
    let mut fresh = Idp3Policy::new(
        model,
        cfg.clone(),
        Normalizer::identity(cfg.action_dim),
        d,
        4,
    )
    .unwrap();
    assert_eq!(again, fresh.act(&o1).unwrap());
}

#[test]
fn bad_observations_are_named() {
    let cfg = small();
    let d = Default::default();
    let mut p = Idp3Policy::new(
        Idp3Model::<B>::new(&cfg, &d),
        cfg.clone(),
        Normalizer::identity(cfg.action_dim),
        d,
        0,
    )
    .unwrap();
    let mut o = obs(&cfg, 0);
    o.state.pop();
    assert!(matches!(p.act(&o), Err(PolicyError::Observation(m)) if m.contains("state width 31")));
    let mut o = obs(&cfg, 0);
    o.state[4] = f32::NAN;
    assert!(p.act(&o).unwrap_err().to_string().contains("state[4]"));
    let mut o = obs(&cfg, 0);
    o.points.truncate(10);
    assert!(p.act(&o).unwrap_err().to_string().contains("10 points"));
    assert!(Idp3Policy::new(
        Idp3Model::<B>::new(&cfg, &d),
        cfg.clone(),
        Normalizer::identity(3),
        d,
        0
    )
    .is_err());
    let mut bad = cfg.clone();
    bad.horizon = 14;
    let e = bad.validate().unwrap_err();
    assert_eq!((e.field.as_str(), e.value.as_str()), ("horizon", "14"));
    assert!(e.reason.contains("divisible by 4"), "{e}");
    let mut empty = cfg.clone();
    empty.encoder_hidden = 0;
    let e = empty.validate().unwrap_err();
    assert_eq!(
        (e.field.as_str(), e.value.as_str()),
        ("encoder_hidden", "0")
    );
    assert!(e.reason.contains("at least 1"), "{e}");
}

struct First(Option<f32>);
impl ModuleVisitor<B> for First {
    fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<B, D>>) {
        if self.0.is_none() {
            self.0 = Some(p.val().into_data().to_vec::<f32>().unwrap()[0]);
        }
    }
}

fn first_param(m: &Idp3Model<B>) -> f32 {
    let mut v = First(None);
    m.visit(&mut v);
    v.0.unwrap()
}

#[test]
fn the_ema_follows_its_schedule() {
    let cfg = small();
    let d = Default::default();
    let a = Idp3Model::<B>::new_seeded(&cfg, &d, 1);
    let b = Idp3Model::<B>::new_seeded(&cfg, &d, 2);
    let (pa, pb) = (first_param(&a), first_param(&b));
    assert_ne!(pa, pb);
    let mut ema = Ema::new(a);
    // Step 1: decay 0, the average becomes the current weights.
    assert_eq!(ema.update(&b, 1), 0.0);
    assert_eq!(first_param(&ema.model), pb);
    let mut ema = Ema::new(Idp3Model::<B>::new_seeded(&cfg, &d, 1));
    let decay = ema.update(&b, 5);
    assert!((decay - (1.0 - 5f64.powf(-0.75))).abs() < 1e-12);
    let want = pa * decay as f32 + pb * (1.0 - decay as f32);
    assert!((first_param(&ema.model) - want).abs() < 1e-6);
}
