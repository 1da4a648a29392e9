//! Mish (`x * tanh(softplus(x))`, the U-Net's activation) as one fused autodiff node on the CPU
//! backends.
//!
//! burn composes it from seven element-wise operations (`mul_scalar`, `exp`, `+ 1`, `log`,
//! `div_scalar`, `tanh`, `mul`), each a pass over memory, an allocation and, under autodiff, a
//! graph node whose backward is another pass or two. Here the forward is one pass that keeps the
//! `tanh` factor, and the backward one pass that recomputes `exp(x)`.
//!
//! Bit for bit burn's values: every step is the same IEEE operation on the same operands in the
//! same order, burn's backward formulas included (`tanh`: `g * (1 - t²)` as `(-(t * t)) + 1`;
//! `log`: `g * (1 / u)`; the scalar 1s multiply exactly), and the input's two gradient terms
//! are added once, as burn adds them. `tests` compare both with `to_bits`. Every other backend
//! (the GPU ones) and element type run burn's `mish`.

use burn::backend::Flex;
use burn::tensor::backend::Backend;
use burn::tensor::ops::FloatTensor;
use burn::tensor::{DType, Tensor};
use burn_autodiff::checkpoint::base::Checkpointer;
use burn_autodiff::checkpoint::strategy::NoCheckpointing;
use burn_autodiff::grads::Gradients;
use burn_autodiff::ops::{Backward, Ops, OpsKind};
use burn_flex::FlexTensor;
use rayon::prelude::*;

use super::specialize::{flex_tensor, is, primitive, tensor, CpuAutodiff};

/// Elements one parallel task maps.
const TASK: usize = 4096;

/// `x * tanh(ln(1 + exp(x)))`, element-wise.
pub fn mish<B: Backend, const D: usize>(x: Tensor<B, D>) -> Tensor<B, D> {
    if x.dtype() != DType::F32 {
        return burn::tensor::activation::mish(x);
    }
    if is::<B, CpuAutodiff>() {
        return tensor::<CpuAutodiff, _, D>(tracked(primitive::<CpuAutodiff, _, D>(x)));
    }
    if is::<B, Flex>() {
        let (y, _) = forward(&primitive::<Flex, _, D>(x));
        return tensor::<Flex, _, D>(y);
    }
    burn::tensor::activation::mish(x)
}

/// burn's `softplus(x, 1)` then `tanh`, step by step.
#[inline]
fn tanh_softplus(x: f32) -> f32 {
    let e = (x * 1.0).exp();
    let u = e + 1.0;
    (u.ln() / 1.0).tanh()
}

/// The output and its `tanh` factor (kept for the backward).
fn forward(x: &FlexTensor) -> (FlexTensor, FlexTensor) {
    let x = x.to_contiguous();
    let shape = x.layout().shape().clone();
    let xs: &[f32] = x.storage();
    let mut y = vec![0.0f32; xs.len()];
    let mut t = vec![0.0f32; xs.len()];
    y.par_chunks_mut(TASK)
        .zip(t.par_chunks_mut(TASK))
        .zip(xs.par_chunks(TASK))
        .for_each(|((y, t), x)| {
            for ((y, t), &x) in y.iter_mut().zip(t.iter_mut()).zip(x) {
                *t = tanh_softplus(x);
                *y = x * *t;
            }
        });
    (flex_tensor(y, shape.clone()), flex_tensor(t, shape))
}

/// The input gradient: burn's backward of each composed step, in its order.
fn backward(grad: &FlexTensor, x: &FlexTensor, t: &FlexTensor) -> FlexTensor {
    let grad = grad.to_contiguous();
    let shape = x.layout().shape().clone();
    let (gs, xs, ts): (&[f32], &[f32], &[f32]) = (grad.storage(), x.storage(), t.storage());
    let mut dx = vec![0.0f32; xs.len()];
    dx.par_chunks_mut(TASK)
        .zip(gs.par_chunks(TASK))
        .zip(xs.par_chunks(TASK).zip(ts.par_chunks(TASK)))
        .for_each(|((dx, g), (x, t))| {
            for (((dx, &g), &x), &t) in dx.iter_mut().zip(g).zip(x).zip(t) {
                // `x * t`: the left factor's gradient `g * t`, the right's `g * x`.
                let through_product = g * t;
                let dt = g * x;
                // tanh, `/ 1`, log, `+ 1`, exp, `* 1`.
                let ds = (dt * ((-(t * t)) + 1.0)) * 1.0;
                let e = (x * 1.0).exp();
                let du = ds * (1.0 / (e + 1.0));
                let through_softplus = (du * e) * 1.0;
                *dx = through_product + through_softplus;
            }
        });
    flex_tensor(dx, shape)
}

/// The autodiff node: the input (contiguous) and the `tanh` factor.
#[derive(Debug)]
struct MishBackward;

impl Backward<Flex, 1> for MishBackward {
    type State = (FlexTensor, FlexTensor);

    fn backward(
        self,
        ops: Ops<Self::State, 1>,
        grads: &mut Gradients,
        _checkpointer: &mut Checkpointer,
    ) {
        let [node] = ops.parents;
        let grad = grads.consume::<Flex>(&ops.node);
        let (x, t) = ops.state;
        if let Some(node) = node {
            grads.register::<Flex>(node.id, backward(&grad, &x, &t));
        }
    }
}

fn tracked(x: FloatTensor<CpuAutodiff>) -> FloatTensor<CpuAutodiff> {
    // Made contiguous once: the forward reads it and the backward keeps it.
    let xs = x.primitive.to_contiguous();
    let (y, t) = forward(&xs);
    match MishBackward
        .prepare::<NoCheckpointing>([x.node.clone()])
        .compute_bound()
        .stateful()
    {
        OpsKind::Tracked(prep) => prep.finish((xs, t), y),
        OpsKind::UnTracked(prep) => prep.finish(y),
    }
}

#[cfg(test)]
mod tests {
    use super::super::specialize::testing::{bits, on_threads, random};
    use super::*;
    use burn::tensor::TensorData;

    type Ad = CpuAutodiff;

    /// Output and input gradient of `f` on `x`, the loss a fixed random weighting of the output.
    fn run(f: fn(Tensor<Ad, 3>) -> Tensor<Ad, 3>, x: Tensor<Flex, 3>) -> (Vec<u32>, Vec<u32>) {
        let x = Tensor::<Ad, 3>::from_inner(x).require_grad();
        let y = f(x.clone());
        let weights = random::<Ad, 3>(y.dims(), 7, 0.0, 1.0);
        let grads = (y.clone() * weights).sum().backward();
        (
            bits(y.inner().into_data()),
            bits(x.grad(&grads).unwrap().into_data()),
        )
    }

    #[test]
    fn bit_for_bit_burns_mish_forward_and_backward() {
        // Wide enough for several parallel tasks; large and small magnitudes, exact zeros of
        // both signs and an exp overflow (x > 88.7).
        let mut values = random::<Flex, 3>([3, 40, 100], 5, 0.0, 4.0)
            .into_data()
            .to_vec::<f32>()
            .unwrap();
        values[..6].copy_from_slice(&[0.0, -0.0, 90.0, -90.0, 1e-30, -20.0]);
        let x = Tensor::<Flex, 3>::from_data(
            TensorData::new(values, [3, 40, 100]),
            &Default::default(),
        );
        let ours = run(mish, x.clone());
        let burns = run(burn::tensor::activation::mish, x);
        assert!(ours.0 == burns.0, "forward differs");
        assert!(ours.1 == burns.1, "backward differs");
    }

    #[test]
    fn inference_on_flex_is_burns_mish() {
        let x = random::<Flex, 2>([17, 33], 6, 0.0, 3.0);
        assert_eq!(
            bits(mish(x.clone()).into_data()),
            bits(burn::tensor::activation::mish(x).into_data())
        );
    }

    #[test]
    fn a_strided_input_and_any_thread_count_give_the_same_values() {
        let x = random::<Flex, 3>([4, 30, 70], 8, 0.0, 2.0);
        let strided = || x.clone().swap_dims(1, 2);
        let one = on_threads(1, || run(mish, strided()));
        let three = on_threads(3, || run(mish, strided()));
        assert_eq!(one, three);
        assert_eq!(one, run(burn::tensor::activation::mish, strided()));
    }
}
