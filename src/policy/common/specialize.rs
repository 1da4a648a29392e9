//! Run-time specialisation on the CPU backends, for the fused kernels (`norm`, `conv2d`).
//!
//! Rust has no specialisation, and the models are generic over any burn backend: a fused CPU
//! kernel recognises burn-flex (with or without autodiff) by its type at run time and moves the
//! tensors into that concrete type through `Any`. No unsafe code, and no extra bound on the
//! models' backend; every other backend (the GPU ones) runs burn's own operations.

use std::any::{Any, TypeId};

use burn::backend::{Autodiff, Flex};
use burn::tensor::backend::Backend;
use burn::tensor::ops::FloatTensor;
use burn::tensor::{Shape, Tensor, TensorData, TensorPrimitive};
use burn_flex::FlexTensor;

/// The CPU training backend.
pub type CpuAutodiff = Autodiff<Flex>;

/// Whether `A` and `B` are the same type.
pub fn is<A: 'static, B: 'static>() -> bool {
    TypeId::of::<A>() == TypeId::of::<B>()
}

/// Moves `value` into type `U`, which the caller has checked (with [`is`]) is `T` itself.
pub fn cast<T: 'static, U: 'static>(value: T) -> U {
    let mut slot = Some(value);
    (&mut slot as &mut dyn Any)
        .downcast_mut::<Option<U>>()
        .and_then(Option::take)
        .expect("cast between different types: the caller checks `is` first")
}

/// `t`'s float primitive as backend `K`'s, `K` being `B` itself (checked with [`is`]).
pub fn primitive<K: Backend, B: Backend, const D: usize>(t: Tensor<B, D>) -> FloatTensor<K> {
    cast::<_, Tensor<K, D>>(t).into_primitive().tensor()
}

/// The inverse of [`primitive`]: backend `K`'s float primitive as a tensor of `B` (the same type).
pub fn tensor<K: Backend, B: Backend, const D: usize>(p: FloatTensor<K>) -> Tensor<B, D> {
    cast(Tensor::<K, D>::from_primitive(TensorPrimitive::Float(p)))
}

/// A contiguous f32 CPU tensor of `shape` holding `values` (a kernel's output).
pub fn flex_tensor(values: Vec<f32>, shape: impl Into<Shape>) -> FlexTensor {
    FlexTensor::from_data(TensorData::new(values, shape.into()))
}

/// What the fused kernels' tests share: seeded inputs, exact bits, the largest difference, a
/// pool of N threads.
#[cfg(test)]
pub(crate) mod testing {
    use burn::tensor::backend::Backend;
    use burn::tensor::{ElementConversion, Tensor, TensorData};

    /// A normal tensor drawn from the crate's own seeded generator. Not from `B::seed`: that
    /// seed is global to the backend, so tests running in parallel would draw from each other's
    /// streams (two calls with one seed gave different tensors).
    pub fn random<B: Backend, const D: usize>(
        shape: [usize; D],
        seed: u64,
        mean: f64,
        std: f64,
    ) -> Tensor<B, D> {
        let mut rng = crate::util::rng::Rng::new(seed);
        let values: Vec<f32> = (0..shape.iter().product::<usize>())
            .map(|_| (mean + std * rng.normal()) as f32)
            .collect();
        Tensor::from_data(TensorData::new(values, shape), &Default::default())
    }

    /// The bit patterns of f32 values, for comparisons that must be exact (signed zeros and
    /// NaNs included).
    pub fn bits(t: TensorData) -> Vec<u32> {
        t.to_vec::<f32>()
            .unwrap()
            .iter()
            .map(|v| v.to_bits())
            .collect()
    }

    pub fn max_abs_diff<B: Backend, const D: usize>(a: Tensor<B, D>, b: Tensor<B, D>) -> f32 {
        (a - b).abs().max().into_scalar().elem::<f32>()
    }

    /// `f` on a fresh rayon pool of `threads` workers.
    pub fn on_threads<R: Send>(threads: usize, f: impl FnOnce() -> R + Send) -> R {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .expect("a test thread pool")
            .install(f)
    }
}
