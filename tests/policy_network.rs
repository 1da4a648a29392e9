//! The iDP3 networks: parameter counts equal the reference's, shapes are right.

use burn::backend::Flex;
use burn::module::Module;
use burn::tensor::{Distribution, Tensor};
use idp3::policy::network::{ConditionalUnet1d, PyramidPointEncoder, StateMlp};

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
