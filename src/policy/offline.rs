//! The reference's offline metric: a policy's action error on held-out demonstration frames,
//! without simulation. It separates "did not learn the demonstrations" (a high error) from
//! "learned them but drifts in closed loop" (a low error and a low success rate).
//!
//! For each sampled frame `t` of the held-out episodes the policy is reset, observes the frames
//! before `t` (as many as it conditions on, never crossing the episode's start) and predicts its
//! action chunk at `t`; the chunk is compared with the demonstrated actions `t, t + 1, ...` that
//! lie inside the episode. Points are a random subset of each recorded cloud, one subset per
//! sample shared by its frames, as in training.

use serde::{Deserialize, Serialize};

use super::interface::{Observation, Policy, PolicyError};
use crate::data::EpisodeData;
use crate::sensor::RgbImage;
use crate::util::rng::Rng;

/// The error of predicted against demonstrated actions (joint targets, radians; hand openings
/// in their recorded units), over every compared action value.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ActionError {
    /// Root mean square error.
    pub rmse: f64,
    /// Mean absolute error.
    pub mae: f64,
    /// The same error for "hold the current state's targets" (each demonstrated action replaced
    /// by the one at `t`): what a policy that predicts no motion gets; a policy that learned
    /// the demonstrations is below it. It is taken over the same window as the policy's chunk,
    /// and the demonstration moves further over a longer one, so it grows with the horizon
    /// (about 0.024 rad over DP3's 4 actions, 0.096 over iDP3's 16 on the same data): compare a
    /// policy's error with its own hold-still figure, not another horizon's.
    pub hold_rmse: f64,
    /// Predicted chunks compared.
    pub samples: usize,
}

/// The action error of `policy` on `samples` frames of `data` drawn with `seed` (the same seed,
/// the same frames and subsets).
pub fn action_error(
    policy: &mut dyn Policy,
    data: &EpisodeData,
    samples: usize,
    seed: u64,
) -> Result<ActionError, PolicyError> {
    let frames = data.frames();
    let action_dim = data.action.len().checked_div(frames).unwrap_or(0);
    let state_dim = data.state.len().checked_div(frames).unwrap_or(0);
    if frames == 0 || samples == 0 || action_dim == 0 {
        return Err(PolicyError::Config(
            "offline action error: no held-out frames".into(),
        ));
    }
    let inputs = policy.inputs();
    let n_obs = policy.n_obs_steps().max(1);
    let mut rng = Rng::derive(seed, "offline-action-error");
    let starts: Vec<usize> = std::iter::once(0)
        .chain(data.episode_ends.iter().copied())
        .collect();
    let (mut sq, mut abs, mut hold_sq, mut n) = (0.0f64, 0.0f64, 0.0f64, 0usize);
    for _ in 0..samples {
        let t = rng.below(frames);
        let ep = data.episode_ends.partition_point(|&e| e <= t);
        let (ep_start, ep_end) = (starts[ep], data.episode_ends[ep]);
        let mut idx: Vec<usize> = (0..data.points_per_frame).collect();
        crate::sensor::pointcloud::shuffle(&mut idx, &mut rng);
        let obs = |f: usize| -> Observation {
            let points = if inputs.cloud.is_some() {
                let base = f * data.points_per_frame * 3;
                (0..inputs.num_points)
                    .map(|k| match idx.get(k) {
                        Some(&i) => {
                            let p = &data.points[base + i * 3..base + i * 3 + 3];
                            [p[0], p[1], p[2]]
                        }
                        None => [0.0; 3],
                    })
                    .collect()
            } else {
                Vec::new()
            };
            let image = match (&data.images, inputs.image) {
                (Some(img), true) => {
                    let s = data.image_size;
                    let bytes = &img[f * s * s * 3..(f + 1) * s * s * 3];
                    Some(RgbImage {
                        width: s as u32,
                        height: s as u32,
                        pixels: bytes.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
                    })
                }
                _ => None,
            };
            Observation {
                points,
                state: data.state[f * state_dim..(f + 1) * state_dim].to_vec(),
                image,
            }
        };
        policy.reset();
        for f in t.saturating_sub(n_obs - 1).max(ep_start)..t {
            policy.observe(&obs(f))?;
        }
        let chunk = policy.act(&obs(t))?;
        let held = &data.action[t * action_dim..(t + 1) * action_dim];
        for (k, predicted) in chunk.iter().enumerate() {
            let f = t + k;
            if f >= ep_end {
                break;
            }
            let shown = &data.action[f * action_dim..(f + 1) * action_dim];
            for ((p, s), h) in predicted.iter().zip(shown).zip(held) {
                let d = (*p - *s) as f64;
                sq += d * d;
                abs += d.abs();
                hold_sq += ((*h - *s) as f64).powi(2);
                n += 1;
            }
        }
    }
    let n_f = n.max(1) as f64;
    Ok(ActionError {
        rmse: (sq / n_f).sqrt(),
        mae: abs / n_f,
        hold_rmse: (hold_sq / n_f).sqrt(),
        samples,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Frames whose state is their own index, so a test policy knows where it is.
    fn data() -> EpisodeData {
        let frames = 60;
        EpisodeData {
            points: vec![0.1; frames * 4 * 3],
            points_per_frame: 4,
            state: (0..frames).map(|f| f as f32).collect(),
            action: (0..frames * 2)
                .map(|k| ((k / 2) as f32 * 0.1).sin() + (k % 2) as f32)
                .collect(),
            episode_ends: vec![35, 60],
            images: None,
            image_size: 0,
            camera: None,
        }
    }

    /// Predicts `chunk` actions from the frame its state names: the demonstration's own actions
    /// (`oracle`) or a constant.
    struct Fixed {
        oracle: Option<EpisodeData>,
        observed: usize,
        chunk: usize,
    }

    impl Policy for Fixed {
        fn reset(&mut self) {
            self.observed = 0;
        }
        fn observe(&mut self, _: &Observation) -> Result<(), PolicyError> {
            self.observed += 1;
            Ok(())
        }
        fn n_obs_steps(&self) -> usize {
            2
        }
        fn num_points(&self) -> usize {
            3
        }
        fn act(&mut self, obs: &Observation) -> Result<Vec<Vec<f32>>, PolicyError> {
            assert_eq!(obs.points.len(), 3);
            assert!(
                self.observed <= 1,
                "at most n_obs - 1 frames before the chunk"
            );
            let t = obs.state[0] as usize;
            Ok((0..self.chunk)
                .map(|k| match &self.oracle {
                    Some(d) => {
                        let f = (t + k).min(d.frames() - 1);
                        d.action[f * 2..f * 2 + 2].to_vec()
                    }
                    None => vec![5.0, 5.0],
                })
                .collect())
        }
    }

    #[test]
    fn the_demonstrations_own_actions_score_zero_and_a_constant_scores_high() {
        let d = data();
        let mut oracle = Fixed {
            oracle: Some(d.clone()),
            observed: 0,
            chunk: 8,
        };
        let good = action_error(&mut oracle, &d, 40, 3).unwrap();
        assert!(good.rmse < 1e-6, "{good:?}");
        assert!(good.hold_rmse > 0.05, "the demonstration moves: {good:?}");
        let mut constant = Fixed {
            oracle: None,
            observed: 0,
            chunk: 8,
        };
        let bad = action_error(&mut constant, &d, 40, 3).unwrap();
        assert!(bad.rmse > 3.0 && bad.rmse > bad.hold_rmse, "{bad:?}");
        // The same seed compares the same frames.
        assert_eq!(action_error(&mut constant, &d, 40, 3).unwrap(), bad);
        let mut empty = d.clone();
        empty.episode_ends.clear();
        assert!(action_error(&mut constant, &empty, 40, 3).is_err());
    }

    #[test]
    fn holding_still_is_scored_over_the_policys_own_horizon() {
        let d = data();
        let hold = |chunk| {
            let mut oracle = Fixed {
                oracle: Some(d.clone()),
                observed: 0,
                chunk,
            };
            action_error(&mut oracle, &d, 40, 3).unwrap().hold_rmse
        };
        let (short, long) = (hold(4), hold(16));
        assert!(
            short > 0.0 && long > 2.0 * short,
            "4 actions: {short}, 16: {long}"
        );
    }
}
