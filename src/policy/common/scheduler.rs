//! The diffusion noise schedule and DDIM sampling steps, reproducing the reference's
//! `diffusers==0.11.1` `DDIMScheduler` (`../shared/reference/idp3-reference.md` sections 1.6 and 4).
//!
//! The schedule is `squaredcos_cap_v2` with betas computed in double precision and stored as f32,
//! alphas and their cumulative product in f32, as the reference does. Sampling uses evenly spaced
//! timesteps (`T / steps` apart, offset 0: [45, 40, ..., 0] for 50 and 10), eta = 0,
//! `set_alpha_to_one`, and clipping of the predicted sample to [-1, 1].

use serde::{Deserialize, Serialize};

/// What the denoising network predicts.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Prediction {
    /// The clean sample x0 (iDP3, DP3).
    Sample,
    /// The noise epsilon (image Diffusion Policy).
    Epsilon,
}

/// Which DDIM update to use with sample prediction.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DdimVariant {
    /// diffusers 0.11.1, which the published checkpoints ran on: the direction term uses the raw
    /// model output (the x0 prediction) as if it were epsilon:
    /// `x_prev = sqrt(a_prev) clip(x0) + sqrt(1 - a_prev) x0`.
    Reference,
    /// The textbook DDIM step: epsilon recovered from x_t and the clipped x0.
    Textbook,
}

/// x_prev = clipped * clip(x0_hat) + raw * x0_hat + sample * x_t + eps * eps_hat, where the
/// network's output is x0_hat (sample prediction) or eps_hat (epsilon prediction).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepCoefficients {
    pub clipped: f32,
    pub raw: f32,
    pub sample: f32,
}

#[derive(Clone, Debug, PartialEq)]
pub struct DdimScheduler {
    pub train_steps: usize,
    pub betas: Vec<f32>,
    pub alphas_cumprod: Vec<f32>,
    pub prediction: Prediction,
    pub variant: DdimVariant,
}

impl DdimScheduler {
    pub fn new(train_steps: usize, prediction: Prediction, variant: DdimVariant) -> Self {
        let alpha_bar = |s: f64| {
            ((s + 0.008) / 1.008 * std::f64::consts::FRAC_PI_2)
                .cos()
                .powi(2)
        };
        let betas: Vec<f32> = (0..train_steps)
            .map(|i| {
                let (t1, t2) = (
                    i as f64 / train_steps as f64,
                    (i + 1) as f64 / train_steps as f64,
                );
                (1.0 - alpha_bar(t2) / alpha_bar(t1)).min(0.999) as f32
            })
            .collect();
        let mut alphas_cumprod = Vec::with_capacity(train_steps);
        let mut acc = 1.0f32;
        for b in &betas {
            acc *= 1.0 - b;
            alphas_cumprod.push(acc);
        }
        Self {
            train_steps,
            betas,
            alphas_cumprod,
            prediction,
            variant,
        }
    }

    /// Inference timesteps, descending: `[(n-1) r, ..., r, 0]` with `r = T / n`.
    pub fn timesteps(&self, inference_steps: usize) -> Vec<usize> {
        let ratio = self.train_steps / inference_steps.max(1);
        (0..inference_steps).rev().map(|i| i * ratio).collect()
    }

    /// Coefficients of x_t and noise for training: x_t = sqrt(a_t) x0 + sqrt(1 - a_t) eps.
    pub fn add_noise_coefficients(&self, t: usize) -> (f32, f32) {
        let a = self.alphas_cumprod[t];
        (a.sqrt(), (1.0 - a).sqrt())
    }

    /// The DDIM (eta = 0) update from timestep `t` to `t - ratio`.
    pub fn step_coefficients(&self, t: usize, inference_steps: usize) -> StepCoefficients {
        let ratio = self.train_steps / inference_steps.max(1);
        let a_t = self.alphas_cumprod[t];
        let a_prev = if t >= ratio {
            self.alphas_cumprod[t - ratio]
        } else {
            1.0
        };
        match self.prediction {
            Prediction::Sample => match self.variant {
                DdimVariant::Reference => StepCoefficients {
                    clipped: a_prev.sqrt(),
                    raw: (1.0 - a_prev).sqrt(),
                    sample: 0.0,
                },
                DdimVariant::Textbook => {
                    // eps = (x_t - sqrt(a_t) x0c) / sqrt(1 - a_t)
                    let k = (1.0 - a_prev).sqrt() / (1.0 - a_t).sqrt();
                    StepCoefficients {
                        clipped: a_prev.sqrt() - k * a_t.sqrt(),
                        raw: 0.0,
                        sample: k,
                    }
                }
            },
            // x0 = (x_t - sqrt(1 - a_t) eps) / sqrt(a_t) is clipped; then x_prev = sqrt(a_prev) x0c + sqrt(1 - a_prev) eps.
            // Expressed on the network output eps, the clipped x0 has to be formed first; see `step`.
            Prediction::Epsilon => StepCoefficients {
                clipped: a_prev.sqrt(),
                raw: (1.0 - a_prev).sqrt(),
                sample: 0.0,
            },
        }
    }

    /// One DDIM step on plain numbers (the tensor version in the policy applies the same formula).
    pub fn step(
        &self,
        model_output: &[f32],
        t: usize,
        x_t: &[f32],
        inference_steps: usize,
    ) -> Vec<f32> {
        let c = self.step_coefficients(t, inference_steps);
        let a_t = self.alphas_cumprod[t];
        model_output
            .iter()
            .zip(x_t)
            .map(|(&m, &x)| match self.prediction {
                Prediction::Sample => c.clipped * m.clamp(-1.0, 1.0) + c.raw * m + c.sample * x,
                Prediction::Epsilon => {
                    let x0 = ((x - (1.0 - a_t).sqrt() * m) / a_t.sqrt()).clamp(-1.0, 1.0);
                    c.clipped * x0 + c.raw * m
                }
            })
            .collect()
    }
}

/// Learning-rate factor of diffusers' `get_cosine_schedule_with_warmup` (half a cosine cycle).
pub fn cosine_with_warmup(step: usize, warmup: usize, total: usize) -> f64 {
    if step < warmup {
        return step as f64 / warmup.max(1) as f64;
    }
    let progress = (step - warmup) as f64 / (total.saturating_sub(warmup)).max(1) as f64;
    (0.5 * (1.0 + (std::f64::consts::PI * progress).cos())).max(0.0)
}

/// The reference EMA decay after `optimizer_step` steps (power 0.75, max 0.9999, no warm-up offset).
pub fn ema_decay(optimizer_step: usize, power: f64, max: f64) -> f64 {
    let step = optimizer_step.saturating_sub(1);
    if step == 0 {
        return 0.0;
    }
    (1.0 - (1.0 + step as f64).powf(-power)).clamp(0.0, max)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schedule_matches_the_reference_values() {
        let s = DdimScheduler::new(50, Prediction::Sample, DdimVariant::Reference);
        assert!((s.betas[0] - 0.0017475).abs() < 1e-6, "{}", s.betas[0]);
        assert_eq!(s.betas[49], 0.999);
        assert_eq!(s.timesteps(10), vec![45, 40, 35, 30, 25, 20, 15, 10, 5, 0]);
        let expected = [
            0.01546, 0.07665, 0.17863, 0.31159, 0.46271, 0.61742, 0.76084, 0.87912, 0.96089,
            0.99825,
        ];
        for (t, e) in s.timesteps(10).iter().zip(expected) {
            assert!(
                (s.alphas_cumprod[*t] - e).abs() < 5e-5,
                "t={t}: {} vs {e}",
                s.alphas_cumprod[*t]
            );
        }
        // DP3: 100 training steps give [90, 80, ..., 0].
        assert_eq!(
            DdimScheduler::new(100, Prediction::Sample, DdimVariant::Reference).timesteps(10)[0],
            90
        );
    }

    #[test]
    fn reference_step_reproduces_the_pinned_diffusers_quirk() {
        let s = DdimScheduler::new(50, Prediction::Sample, DdimVariant::Reference);
        let x0 = [1.7f32, -0.4, 0.2];
        let xt = [0.3f32, 0.1, -2.0];
        let out = s.step(&x0, 45, &xt, 10);
        let a_prev = s.alphas_cumprod[40];
        for k in 0..3 {
            let want = a_prev.sqrt() * x0[k].clamp(-1.0, 1.0) + (1.0 - a_prev).sqrt() * x0[k];
            assert!((out[k] - want).abs() < 1e-6);
        }
        // The last step (a_prev = 1) returns the clipped prediction.
        assert_eq!(s.step(&x0, 0, &xt, 10), vec![1.0, -0.4, 0.2]);
    }

    #[test]
    fn textbook_step_is_consistent_with_the_forward_process() {
        // With the exact x0 and x_t on the forward process, the textbook step lands on the
        // forward process at t - 5 with the same noise.
        let s = DdimScheduler::new(50, Prediction::Sample, DdimVariant::Textbook);
        let (x0, eps) = (0.6f32, -0.8f32);
        let (a, b) = s.add_noise_coefficients(30);
        let xt = a * x0 + b * eps;
        let prev = s.step(&[x0], 30, &[xt], 10)[0];
        let (a2, b2) = s.add_noise_coefficients(25);
        assert!((prev - (a2 * x0 + b2 * eps)).abs() < 1e-5);
        // Epsilon prediction, same property.
        let e = DdimScheduler::new(50, Prediction::Epsilon, DdimVariant::Reference);
        let prev = e.step(&[eps], 30, &[xt], 10)[0];
        assert!((prev - (a2 * x0 + b2 * eps)).abs() < 1e-5);
    }

    #[test]
    fn learning_rate_and_ema_schedules() {
        assert_eq!(cosine_with_warmup(0, 500, 10_000), 0.0);
        assert!((cosine_with_warmup(250, 500, 10_000) - 0.5).abs() < 1e-12);
        assert!((cosine_with_warmup(500, 500, 10_000) - 1.0).abs() < 1e-12);
        assert!(cosine_with_warmup(10_000, 500, 10_000).abs() < 1e-12);
        assert_eq!(ema_decay(1, 0.75, 0.9999), 0.0);
        assert!((ema_decay(2, 0.75, 0.9999) - (1.0 - 2f64.powf(-0.75))).abs() < 1e-12);
        assert_eq!(ema_decay(10_000_000, 0.75, 0.9999), 0.9999);
    }
}
