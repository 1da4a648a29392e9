//! The iDP3 networks: parameter counts equal the reference's, shapes are right.

use burn::backend::Flex;
use burn::module::Module;
use burn::tensor::{Distribution, Tensor};
use idp3::policy::common::unet::ConditionalUnet1d;
use idp3::policy::idp3::encoder::{PyramidPointEncoder, StateMlp};

type B = Flex;

#[test]
fn parameter_counts_equal_the_reference() {
    let d = Default::default();
    let points = PyramidPointEncoder::<B>::new(128, 128, 4, &d);
    let state = StateMlp::<B>::new(32, 64, 64, &d);
    assert_eq!(points.num_params(), 263_808);
    assert_eq!(state.num_params(), 6_272);
    assert_eq!(points.num_params() + state.num_params(), 270_080, "encoder");
    let unet = ConditionalUnet1d::<B>::new(25, 384, 128, &[256, 512, 1024], 5, 8, &d);
    assert_eq!(unet.num_params(), 68_527_257, "U-Net");
}

#[test]
fn shapes_flow_through_encoder_and_unet() {
    let d = Default::default();
    let points = PyramidPointEncoder::<B>::new(32, 32, 4, &d);
    let cloud = Tensor::<B, 3>::random([2, 256, 3], Distribution::Uniform(-1.0, 1.0), &d);
    assert_eq!(points.forward(cloud).dims(), [2, 32]);
    let unet = ConditionalUnet1d::<B>::new(25, 64, 16, &[32, 64, 128], 5, 8, &d);
    let x = Tensor::<B, 3>::random([2, 16, 25], Distribution::Normal(0.0, 1.0), &d);
    let t = Tensor::<B, 1>::from_floats([3.0, 45.0], &d);
    let cond = Tensor::<B, 2>::random([2, 64], Distribution::Normal(0.0, 1.0), &d);
    assert_eq!(unet.forward(x, t, cond).dims(), [2, 16, 25]);
}

#[test]
fn encoder_ablation_variants_have_their_documented_sizes() {
    use idp3::policy::idp3::encoder::MlpPointEncoder;
    use idp3::policy::idp3::{EncoderKind, Idp3Config, Idp3Model};
    let d = Default::default();
    // DP3's encoder with 64 outputs plus DP3's 24-d state MLP: the logged 0.0648 M obs encoder.
    let dp3 = MlpPointEncoder::<B>::new(&[64, 128, 256], 64, false, &d);
    assert_eq!(
        dp3.num_params() + StateMlp::<B>::new(24, 64, 64, &d).num_params(),
        64_832
    );
    let count = |kind| {
        let cfg = Idp3Config {
            encoder: kind,
            down_dims: vec![16, 32, 64],
            step_embed_dim: 16,
            ..Idp3Config::paper()
        };
        let m = Idp3Model::<B>::new(&cfg, &d);
        let cloud = Tensor::<B, 3>::random([2, 64, 3], Distribution::Uniform(-1.0, 1.0), &d);
        assert_eq!(m.points.forward(cloud).dims(), [2, 128]);
        m.points.num_params()
    };
    assert_eq!(count(EncoderKind::ConvPyramid), 263_808);
    assert_eq!(
        count(EncoderKind::Conv),
        263_808 - 3 * 128 * 128,
        "the projection sees one stage"
    );
    assert_eq!(
        count(EncoderKind::Linear),
        256 + 128 + 8_320 + 256 + 33_024 + 512 + (256 * 128 + 128) + 256
    );
    assert_eq!(
        count(EncoderKind::LinearPyramid),
        256 + 128 + 8_320 + 256 + 33_024 + 512 + (448 * 128 + 128) + 256
    );
}

#[test]
fn dp3_sizes_match_its_logged_parameter_counts() {
    // DP3 issue #33 (adroit_hammer: agent 24, action 26): obs encoder 0.0648 M, U-Net 255.1533 M.
    let d = Default::default();
    let unet = ConditionalUnet1d::<B>::new(26, 2 * (64 + 64), 128, &[512, 1024, 2048], 5, 8, &d);
    let n = unet.num_params();
    assert!((n as f64 / 1e6 - 255.1533).abs() < 5e-5, "{n}");
}

/// Regression test for the vendored burn-flex patch that hands the GEMM an unzeroed output buffer
/// (`vendor/burn-flex/PATCHES.md`, change 2): every element must come from the product, so each
/// product is taken right after a NaN-filled buffer of its size was freed (the allocator hands
/// that memory back, so an element the GEMM skipped would read NaN). Covers the 2-D strided path
/// (transposed operands), the batched and broadcast path, the gemv and small-matrix kernels and an
/// empty inner dimension (all zeros).
#[test]
fn flex_matmul_writes_every_output_element() {
    use burn::tensor::TensorData;
    let d = Default::default();
    let values = |n: usize, seed: usize| -> Vec<f32> {
        (0..n)
            .map(|i| (((i * 7 + seed * 13) % 17) as f32 - 8.0) / 4.0)
            .collect()
    };
    let poison = |n: usize| drop(std::hint::black_box(vec![f32::NAN; n]));
    // [batch, m, k] x [batch or 1, k, n], naive in f64 for the reference.
    let cases: [(usize, usize, usize, usize, usize); 8] = [
        (1, 37, 29, 41, 1),   // 2-D, odd sizes
        (1, 256, 300, 96, 1), // 2-D, large enough for the threaded kernel
        (1, 1, 64, 50, 1),    // row vector (gemv)
        (1, 50, 64, 1, 1),    // column vector (gemv)
        (1, 9, 5, 11, 1),     // within the small-matrix kernel
        (6, 16, 24, 20, 6),   // batched
        (6, 16, 24, 20, 1),   // batched, right operand broadcast
        (3, 8, 0, 5, 3),      // empty inner dimension: zeros
    ];
    for (batch, m, k, n, rhs_batch) in cases {
        let (a, b) = (values(batch * m * k, 1), values(rhs_batch * k * n, 2));
        let expected: Vec<f32> = (0..batch * m * n)
            .map(|idx| {
                let (bi, i, j) = (idx / (m * n), (idx / n) % m, idx % n);
                let rb = if rhs_batch == 1 { 0 } else { bi };
                (0..k)
                    .map(|p| a[(bi * m + i) * k + p] as f64 * b[(rb * k + p) * n + j] as f64)
                    .sum::<f64>() as f32
            })
            .collect();
        let lhs = Tensor::<B, 3>::from_data(TensorData::new(a.clone(), [batch, m, k]), &d);
        let rhs = Tensor::<B, 3>::from_data(TensorData::new(b.clone(), [rhs_batch, k, n]), &d);
        poison(batch * m * n);
        let got: Vec<f32> = if batch == 1 {
            // The 2-D path, with the left operand handed over transposed (a strided view).
            let lhs_t = Tensor::<B, 2>::from_data(
                TensorData::new(
                    (0..m * k)
                        .map(|q| a[(q % m) * k + q / m])
                        .collect::<Vec<_>>(),
                    [k, m],
                ),
                &d,
            );
            lhs_t
                .transpose()
                .matmul(rhs.reshape([k, n]))
                .into_data()
                .to_vec()
                .unwrap()
        } else {
            lhs.matmul(rhs).into_data().to_vec().unwrap()
        };
        assert_eq!(got.len(), expected.len());
        for (idx, (g, e)) in got.iter().zip(&expected).enumerate() {
            assert!(
                (g - e).abs() <= 1e-4 * (1.0 + e.abs()),
                "[{batch}, {m}, {k}] x [{rhs_batch}, {k}, {n}]: element {idx} is {g}, expected {e}"
            );
        }
    }
}

/// Regression test for the vendored burn-flex patch that builds `repeat_dim`'s result in
/// elements of the dtype's width (change 3): the same values as repeating by hand, for every
/// dimension of a float tensor, an integer and a bool tensor, and a non-contiguous input.
#[test]
fn flex_repeat_dim_repeats_every_run() {
    use burn::tensor::{Bool, TensorData};
    let d = Default::default();
    let dims = [2usize, 3, 4];
    let values: Vec<f32> = (0..24).map(|i| i as f32 * 0.5 - 3.0).collect();
    let x = Tensor::<B, 3>::from_data(TensorData::new(values.clone(), dims), &d);
    for dim in 0..3 {
        let times = 3;
        let mut out_dims = dims;
        out_dims[dim] *= times;
        let expected: Vec<f32> = (0..out_dims.iter().product::<usize>())
            .map(|flat| {
                let (i, j, k) = (
                    flat / (out_dims[1] * out_dims[2]),
                    (flat / out_dims[2]) % out_dims[1],
                    flat % out_dims[2],
                );
                let mut at = [i, j, k];
                at[dim] %= dims[dim];
                values[(at[0] * dims[1] + at[1]) * dims[2] + at[2]]
            })
            .collect();
        let got = x.clone().repeat_dim(dim, times);
        assert_eq!(got.dims(), out_dims);
        assert_eq!(
            got.into_data().to_vec::<f32>().unwrap(),
            expected,
            "dim {dim}"
        );
        let ints = x.clone().int().repeat_dim(dim, times);
        let expected_ints: Vec<i64> = expected.iter().map(|&v| v as i64).collect();
        let got_ints: Vec<i64> = ints.into_data().convert::<i64>().to_vec::<i64>().unwrap();
        assert_eq!(got_ints, expected_ints, "int, dim {dim}");
        let bools: Tensor<B, 3, Bool> = x.clone().greater_elem(0.0).repeat_dim(dim, times);
        let expected_bools: Vec<bool> = expected.iter().map(|&v| v > 0.0).collect();
        assert_eq!(
            bools.into_data().to_vec::<bool>().unwrap(),
            expected_bools,
            "bool, dim {dim}"
        );
    }
    // A transposed (strided) input is made contiguous first.
    let t = x.clone().swap_dims(0, 2).repeat_dim(1, 2);
    let by_hand = x.swap_dims(0, 2).into_data().to_vec::<f32>().unwrap();
    let got = t.into_data().to_vec::<f32>().unwrap();
    for (row, pair) in got.chunks(2 * 3 * 2).zip(by_hand.chunks(3 * 2)) {
        assert_eq!(&row[..6], pair);
        assert_eq!(&row[6..], pair);
    }
}
