//! The diffusion policy trains on CPU: it overfits a tiny synthetic dataset, deterministically.

use burn::backend::{Autodiff, Flex};
use burn::module::AutodiffModule;
use burn::optim::{GradientsParams, Optimizer};
use burn::tensor::backend::Backend;
use burn::tensor::{Distribution, Tensor, TensorData};
use idp3::policy::common::diffusion::{diffusion_loss, sample_chunk};
use idp3::policy::idp3::{Idp3Config, Idp3Model};
use idp3::policy::TrainConfig;
use idp3::util::rng::Rng;

mod common;

type B = Autodiff<Flex>;

fn tiny() -> Idp3Config {
    common::tiny_policy()
}

struct Batch<Bk: Backend> {
    points: Tensor<Bk, 4>,
    state: Tensor<Bk, 3>,
    actions: Tensor<Bk, 3>,
}

fn dataset<Bk: Backend>(cfg: &Idp3Config, device: &Bk::Device) -> Batch<Bk> {
    let mut rng = Rng::new(11);
    let n = 4;
    let pts: Vec<f32> = (0..n * 2 * cfg.num_points * 3)
        .map(|_| rng.range(-0.5, 0.5) as f32)
        .collect();
    let state: Vec<f32> = (0..n * 2 * cfg.state_dim)
        .map(|_| rng.range(-1.0, 1.0) as f32)
        .collect();
    // Actions: a smooth function of the sample's state, in [-1, 1].
    let mut actions = Vec::new();
    for s in 0..n {
        for h in 0..cfg.horizon {
            for a in 0..cfg.action_dim {
                let x = state[s * 2 * cfg.state_dim + a % cfg.state_dim] * 2.0 + 0.3 * h as f32;
                actions.push(0.8 * x.sin());
            }
        }
    }
    Batch {
        points: Tensor::from_data(TensorData::new(pts, [n, 2, cfg.num_points, 3]), device),
        state: Tensor::from_data(TensorData::new(state, [n, 2, cfg.state_dim]), device),
        actions: Tensor::from_data(
            TensorData::new(actions, [n, cfg.horizon, cfg.action_dim]),
            device,
        ),
    }
}

/// Trains for `steps` and returns the loss curve and one sampled action sequence.
fn train(steps: usize, seed: u64) -> (Vec<f32>, Vec<f32>) {
    let cfg = tiny();
    cfg.validate().unwrap();
    let device = Default::default();
    let mut model = Idp3Model::<B>::new_seeded(&cfg, &device, seed);
    let sched = cfg.scheduler();
    let mut optim = TrainConfig::default().optimizer().init();
    let data = dataset::<B>(&cfg, &device);
    let mut rng = Rng::new(seed);
    let mut losses = Vec::new();
    for _ in 0..steps {
        let cond = model.global_cond(data.points.clone(), data.state.clone());
        let loss = diffusion_loss(&model.unet, &sched, cond, data.actions.clone(), &mut rng);
        losses.push(loss.clone().into_scalar());
        let grads = GradientsParams::from_grads(loss.backward(), &model);
        model = optim.step(3e-3, model, grads);
    }
    let cond = model.global_cond(data.points.clone(), data.state.clone());
    let sample = sample_chunk(
        &model.unet,
        &sched,
        cfg.inference_steps,
        cond,
        cfg.horizon,
        cfg.action_dim,
        &mut Rng::new(1),
    );
    (losses, sample.into_data().to_vec::<f32>().unwrap())
}

#[test]
fn a_small_policy_overfits_a_tiny_dataset() {
    let (losses, sample) = train(400, 0);
    let start: f32 = losses[..20].iter().sum::<f32>() / 20.0;
    let end: f32 = losses[losses.len() - 20..].iter().sum::<f32>() / 20.0;
    assert!(end < 0.05 && end < start / 5.0, "loss {start} -> {end}");
    // Sampling reproduces the training actions.
    let cfg = tiny();
    let data = dataset::<B>(&cfg, &Default::default())
        .actions
        .into_data()
        .to_vec::<f32>()
        .unwrap();
    let err: f32 = sample
        .iter()
        .zip(&data)
        .map(|(a, b)| (a - b).abs())
        .sum::<f32>()
        / data.len() as f32;
    assert!(err < 0.15, "mean abs error of sampled actions {err}");
}

#[test]
fn training_is_deterministic_for_a_seed() {
    let (a, sa) = train(15, 3);
    let (b, sb) = train(15, 3);
    assert_eq!(a, b);
    assert_eq!(sa, sb);
    let (c, _) = train(15, 4);
    assert_ne!(a, c);
}

/// The training step's promise (`TrainConfig::shards`): the result depends on the shard count,
/// never on the workers. One worker runs the shards in turn; two give each shard one worker;
/// four give each two (its GEMMs split). All three must produce the same weights, bit for bit.
#[test]
fn a_sharded_step_trains_the_same_on_one_two_and_four_workers() {
    let cfg = Idp3Config::cpu();
    let device = Default::default();
    let model = Idp3Model::<B>::new(&cfg, &device);
    let batch = 4;
    let uniform = Distribution::Uniform(-0.5, 0.5);
    let shape = [batch, cfg.n_obs_steps, cfg.num_points, 3];
    let points = Tensor::<B, 4>::random(shape, uniform, &device);
    let state = Tensor::<B, 3>::random([batch, cfg.n_obs_steps, cfg.state_dim], uniform, &device);
    let actions = Tensor::<B, 3>::random([batch, cfg.horizon, cfg.action_dim], uniform, &device);
    let sched = cfg.scheduler();
    let step = |workers: usize| {
        idp3::util::with_threads(workers, || {
            let mut rng = Rng::new(3);
            let (loss, grads) = idp3::policy::common::trainer::sharded_step(
                &model,
                batch,
                2,
                &mut rng,
                |m, s, rng| {
                    let n = s.len();
                    let cond = m.global_cond(
                        points.clone().narrow(0, s.start, n),
                        state.clone().narrow(0, s.start, n),
                    );
                    diffusion_loss(
                        &m.unet,
                        &sched,
                        cond,
                        actions.clone().narrow(0, s.start, n),
                        rng,
                    )
                },
            );
            let mut optim = TrainConfig::default().optimizer().init::<B, Idp3Model<B>>();
            let stepped = optim.step(1e-3, model.clone(), grads).valid();
            let cond = stepped.global_cond(points.clone().inner(), state.clone().inner());
            let t = Tensor::from_floats([1.0, 7.0, 20.0, 40.0], &device);
            let out = stepped.unet.forward(actions.clone().inner(), t, cond);
            (loss, out.into_data().to_vec::<f32>().expect("f32 output"))
        })
        .expect("a worker pool")
    };
    let one = step(1);
    assert!(one.0.is_finite());
    assert_eq!(one, step(2), "two workers");
    assert_eq!(one, step(4), "four workers");
}
