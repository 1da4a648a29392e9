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
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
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
    /// The same two errors per action channel, in the action's order: which joints the policy
    /// gets wrong (a reach that misses the object shows in the arm, a grasp closed too early or
    /// late in the hand). Empty in results written before it existed.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub channels: Vec<ChannelError>,
}

/// One action channel's share of an [`ActionError`].
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ChannelError {
    pub rmse: f64,
    pub hold_rmse: f64,
}

/// The channels of a body part, pooled: equal counts per channel, so the pooled RMSE is the
/// root of the channels' mean square.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GroupError {
    pub group: String,
    pub channels: usize,
    pub rmse: f64,
    pub hold_rmse: f64,
}

impl ActionError {
    /// The per-channel errors pooled by body part (`group_of` names a channel's part; channels
    /// it maps to the same name are pooled, in first-seen order).
    pub fn by_group(&self, names: &[&str], group_of: impl Fn(&str) -> String) -> Vec<GroupError> {
        let mut groups: Vec<(String, usize, f64, f64)> = Vec::new();
        for (c, name) in self.channels.iter().zip(names) {
            let g = group_of(name);
            let i = match groups.iter().position(|(n, ..)| *n == g) {
                Some(i) => i,
                None => {
                    groups.push((g, 0, 0.0, 0.0));
                    groups.len() - 1
                }
            };
            let e = &mut groups[i];
            e.1 += 1;
            e.2 += c.rmse * c.rmse;
            e.3 += c.hold_rmse * c.hold_rmse;
        }
        groups
            .into_iter()
            .map(|(group, n, sq, hold_sq)| GroupError {
                group,
                channels: n,
                rmse: (sq / n as f64).sqrt(),
                hold_rmse: (hold_sq / n as f64).sqrt(),
            })
            .collect()
    }
}

/// The body part of one of the robot's 25 action channels (`robot::layout::ACTION_CHANNELS`).
pub fn action_group(channel: &str) -> String {
    let part = if channel.starts_with("waist") || channel.starts_with("head") {
        "waist and head"
    } else if channel.starts_with("left_hand") {
        "left hand"
    } else if channel.starts_with("right_hand") {
        "right hand"
    } else if channel.starts_with("left_") {
        "left arm"
    } else if channel.starts_with("right_") {
        "right arm"
    } else {
        channel
    };
    part.to_string()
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
    let mut channel_sq = vec![(0.0f64, 0.0f64); action_dim];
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
            for (((p, s), h), c) in predicted.iter().zip(shown).zip(held).zip(&mut channel_sq) {
                let d = (*p - *s) as f64;
                let hd = ((*h - *s) as f64).powi(2);
                sq += d * d;
                abs += d.abs();
                hold_sq += hd;
                c.0 += d * d;
                c.1 += hd;
                n += 1;
            }
        }
    }
    let n_f = n.max(1) as f64;
    // Every compared action has all channels, so each channel has n / action_dim values.
    let per_channel = ((n / action_dim).max(1)) as f64;
    Ok(ActionError {
        rmse: (sq / n_f).sqrt(),
        mae: abs / n_f,
        hold_rmse: (hold_sq / n_f).sqrt(),
        samples,
        channels: channel_sq
            .iter()
            .map(|&(sq, hold)| ChannelError {
                rmse: (sq / per_channel).sqrt(),
                hold_rmse: (hold / per_channel).sqrt(),
            })
            .collect(),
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

    impl Fixed {
        /// Replays the demonstration's own actions (8-step chunks): the positive control.
        fn oracle(d: &EpisodeData) -> Self {
            Self {
                oracle: Some(d.clone()),
                observed: 0,
                chunk: 8,
            }
        }

        /// Predicts a constant far from every action: the negative control.
        fn constant() -> Self {
            Self {
                oracle: None,
                observed: 0,
                chunk: 8,
            }
        }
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
        let mut oracle = Fixed::oracle(&d);
        let good = action_error(&mut oracle, &d, 40, 3).unwrap();
        assert!(good.rmse < 1e-6, "{good:?}");
        assert!(good.hold_rmse > 0.05, "the demonstration moves: {good:?}");
        let mut constant = Fixed::constant();
        let bad = action_error(&mut constant, &d, 40, 3).unwrap();
        assert!(bad.rmse > 3.0 && bad.rmse > bad.hold_rmse, "{bad:?}");
        // The same seed compares the same frames.
        assert_eq!(action_error(&mut constant, &d, 40, 3).unwrap(), bad);
        let mut empty = d.clone();
        empty.episode_ends.clear();
        assert!(action_error(&mut constant, &empty, 40, 3).is_err());
    }

    #[test]
    fn channel_errors_say_which_channel_is_wrong_and_pool_to_the_total() {
        let d = data();
        let mut oracle = Fixed::oracle(&d);
        let good = action_error(&mut oracle, &d, 40, 3).unwrap();
        assert_eq!(good.channels.len(), 2);
        assert!(good.channels.iter().all(|c| c.rmse < 1e-6), "{good:?}");
        let mut constant = Fixed::constant();
        let bad = action_error(&mut constant, &d, 40, 3).unwrap();
        // Channel 0 is sin(t) and channel 1 is sin(t) + 1: a constant 5 misses the first by more.
        let (c0, c1) = (bad.channels[0], bad.channels[1]);
        assert!(c0.rmse > c1.rmse + 0.5, "{bad:?}");
        let pooled = bad.by_group(&["a_x", "a_y"], |_| "both".into());
        assert_eq!(pooled.len(), 1);
        assert_eq!(pooled[0].channels, 2);
        assert!(
            (pooled[0].rmse - bad.rmse).abs() < 1e-9,
            "{pooled:?} {bad:?}"
        );
        assert!((pooled[0].hold_rmse - bad.hold_rmse).abs() < 1e-9);
        let split = bad.by_group(&["a_x", "a_y"], |n| n.to_string());
        assert_eq!(split.len(), 2);
        assert!((split[0].rmse - c0.rmse).abs() < 1e-12);
    }

    #[test]
    fn the_robots_channels_fall_into_five_body_parts() {
        let groups: Vec<String> = crate::robot::layout::ACTION_CHANNELS
            .iter()
            .map(|c| action_group(c))
            .collect();
        let count = |g: &str| groups.iter().filter(|x| *x == g).count();
        assert_eq!(count("waist and head"), 3);
        assert_eq!(count("left arm"), 5);
        assert_eq!(count("right arm"), 5);
        assert_eq!(count("left hand"), 6);
        assert_eq!(count("right hand"), 6);
    }

    #[test]
    fn holding_still_is_scored_over_the_policys_own_horizon() {
        let d = data();
        let hold = |chunk| {
            let mut oracle = Fixed {
                chunk,
                ..Fixed::oracle(&d)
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
