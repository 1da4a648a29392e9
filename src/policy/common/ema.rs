//! The exponential moving average of the weights that iDP3 evaluates and deploys
//! (decay = 1 - (1 + step)^-0.75, capped at 0.9999; see `scheduler::ema_decay`).

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::tensor::backend::Backend;
use burn::tensor::Tensor;

use super::scheduler::ema_decay;

/// Every float parameter of a module, flattened, in visiting order.
struct Collect<B: Backend> {
    out: Vec<Tensor<B, 1>>,
}

impl<B: Backend> ModuleVisitor<B> for Collect<B> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<B, D>>) {
        let t = param.val();
        let n = t.shape().num_elements();
        self.out.push(t.reshape([n]));
    }
}

/// Blends each parameter with the collected one at the same position.
struct Blend<B: Backend> {
    src: Vec<Tensor<B, 1>>,
    next: usize,
    decay: f32,
}

impl<B: Backend> ModuleMapper<B> for Blend<B> {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<B, D>>) -> Param<Tensor<B, D>> {
        let src = self.src[self.next].clone();
        self.next += 1;
        let decay = self.decay;
        // decay * t + (1 - decay) * src, written so that a parameter that did not change (a
        // frozen encoder) stays bit-identical, as the reference copies such parameters.
        param.map(|t| {
            let dims = t.dims();
            if decay == 0.0 {
                return src.reshape(dims);
            }
            t.clone() + (src.reshape(dims) - t) * (1.0 - decay)
        })
    }
}

/// The averaged model and its schedule.
#[derive(Clone, Debug)]
pub struct Ema<M> {
    pub model: M,
    pub power: f64,
    pub max: f64,
}

impl<M> Ema<M> {
    pub fn new(model: M) -> Self {
        Self {
            model,
            power: 0.75,
            max: 0.9999,
        }
    }

    /// Folds `current` in after optimizer step `optimizer_step` (1-based). Returns the decay used.
    pub fn update<B: Backend>(&mut self, current: &M, optimizer_step: usize) -> f64
    where
        M: Module<B> + Clone,
    {
        let decay = ema_decay(optimizer_step, self.power, self.max);
        let mut c = Collect { out: Vec::new() };
        current.visit(&mut c);
        let mut blend = Blend {
            src: c.out,
            next: 0,
            decay: decay as f32,
        };
        self.model = self.model.clone().map(&mut blend);
        decay
    }
}
