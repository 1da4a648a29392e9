//! ResNet18 with GroupNorm in place of BatchNorm, the image encoder of the Diffusion Policy
//! baseline (DP replaces every BatchNorm with a GroupNorm of `channels / 16` groups, because
//! batch statistics are unreliable with small batches and with EMA weights). `width` is the
//! first stage's channel count: 64 is ResNet18 (stages 64, 128, 256, 512); the `cpu` profile uses
//! a narrower network with the same topology. The classifier is dropped: the output is the
//! global average pool, `8 * width` features.
//!
//! # Pretrained weights
//!
//! [`ResNetGn::load_safetensors`] reads a user-supplied ResNet18 file in safetensors format with
//! torchvision's key names (`conv1.weight`, `bn1.weight`, `layer1.0.conv1.weight`,
//! `layer2.0.downsample.0.weight`, `layer2.0.downsample.1.bias`, ...), optionally under a prefix
//! (R3M's `module.convnet.`). Every convolution weight must be present with its exact shape, as
//! f32. A BatchNorm's affine `weight` and `bias` become the GroupNorm's gamma and beta; its
//! `running_mean`, `running_var` and `num_batches_tracked` are ignored, because GroupNorm
//! normalises with the statistics of each sample and has no running statistics to hold them (the
//! same happens in DP, which swaps the norm layers after loading). `fc.*` is ignored.

use std::path::Path;

use burn::module::{Module, Param};
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::pool::{MaxPool2d, MaxPool2dConfig};
use burn::nn::{GroupNorm, GroupNormConfig, PaddingConfig2d};
use burn::tensor::activation::relu;
use burn::tensor::backend::Backend;
use burn::tensor::{Tensor, TensorData};

use crate::policy::common::conv2d::conv2d;
use crate::policy::common::norm::{group_norm, group_norm_relu};

pub use crate::policy::interface::PretrainedError;

/// GroupNorm groups for `channels` (DP: `channels / 16`).
fn groups(channels: usize) -> usize {
    (channels / 16).max(1)
}

fn conv<B: Backend>(
    cin: usize,
    cout: usize,
    k: usize,
    stride: usize,
    device: &B::Device,
) -> Conv2d<B> {
    Conv2dConfig::new([cin, cout], [k, k])
        .with_stride([stride, stride])
        .with_padding(PaddingConfig2d::Explicit(k / 2, k / 2, k / 2, k / 2))
        .with_bias(false)
        .init(device)
}

fn norm<B: Backend>(c: usize, device: &B::Device) -> GroupNorm<B> {
    GroupNormConfig::new(groups(c), c).init(device)
}

/// A basic residual block: two 3x3 convolutions with norms, an optional 1x1 projection.
#[derive(Module, Debug)]
pub struct BasicBlock<B: Backend> {
    conv1: Conv2d<B>,
    bn1: GroupNorm<B>,
    conv2: Conv2d<B>,
    bn2: GroupNorm<B>,
    downsample: Option<Downsample<B>>,
}

/// The 1x1 projection of a block that changes width or resolution (torchvision `downsample`).
#[derive(Module, Debug)]
pub struct Downsample<B: Backend> {
    conv: Conv2d<B>,
    norm: GroupNorm<B>,
}

impl<B: Backend> BasicBlock<B> {
    fn new(cin: usize, cout: usize, stride: usize, device: &B::Device) -> Self {
        Self {
            conv1: conv(cin, cout, 3, stride, device),
            bn1: norm(cout, device),
            conv2: conv(cout, cout, 3, 1, device),
            bn2: norm(cout, device),
            downsample: (stride != 1 || cin != cout).then(|| Downsample {
                conv: conv(cin, cout, 1, stride, device),
                norm: norm(cout, device),
            }),
        }
    }

    fn forward(&self, x: Tensor<B, 4>) -> Tensor<B, 4> {
        let h = group_norm_relu(&self.bn1, conv2d(&self.conv1, x.clone()));
        let h = group_norm(&self.bn2, conv2d(&self.conv2, h));
        let res = match &self.downsample {
            Some(d) => group_norm(&d.norm, conv2d(&d.conv, x)),
            None => x,
        };
        relu(h + res)
    }
}

/// ResNet18 (stages of two basic blocks) with GroupNorm, without the classifier.
#[derive(Module, Debug)]
pub struct ResNetGn<B: Backend> {
    conv1: Conv2d<B>,
    bn1: GroupNorm<B>,
    pool: MaxPool2d,
    /// The four stages' blocks in order, two per stage (torchvision `layer{1..4}.{0,1}`).
    blocks: Vec<BasicBlock<B>>,
    width: usize,
}

impl<B: Backend> ResNetGn<B> {
    pub fn new(width: usize, device: &B::Device) -> Self {
        let mut blocks = Vec::new();
        let mut cin = width;
        for stage in 0..4 {
            let cout = width << stage;
            let stride = if stage == 0 { 1 } else { 2 };
            blocks.push(BasicBlock::new(cin, cout, stride, device));
            blocks.push(BasicBlock::new(cout, cout, 1, device));
            cin = cout;
        }
        Self {
            conv1: conv(3, width, 7, 2, device),
            bn1: norm(width, device),
            pool: MaxPool2dConfig::new([3, 3])
                .with_strides([2, 2])
                .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                .init(),
            blocks,
            width,
        }
    }

    /// Output features: `8 * width`.
    pub fn out_dim(&self) -> usize {
        8 * self.width
    }

    /// `images`: [n, 3, h, w] normalised pixels -> [n, 8 * width].
    pub fn forward(&self, images: Tensor<B, 4>) -> Tensor<B, 2> {
        let mut x = self
            .pool
            .forward(group_norm_relu(&self.bn1, conv2d(&self.conv1, images)));
        for block in &self.blocks {
            x = block.forward(x);
        }
        let [n, c, _, _] = x.dims();
        x.mean_dim(3).mean_dim(2).reshape([n, c])
    }

    /// Replaces every convolution weight and norm affine parameter with the file's (see the
    /// module doc for the key names and what happens to BatchNorm statistics).
    pub fn load_safetensors(
        mut self,
        path: &Path,
        prefix: &str,
        device: &B::Device,
    ) -> Result<Self, PretrainedError> {
        let file = path.display().to_string();
        let bytes = std::fs::read(path).map_err(|e| PretrainedError::MissingFile {
            file: file.clone(),
            message: e.to_string(),
        })?;
        let st =
            safetensors::SafeTensors::deserialize(&bytes).map_err(|e| PretrainedError::Format {
                file: file.clone(),
                message: e.to_string(),
            })?;
        let get = |key: &str, expected: &[usize]| -> Result<TensorData, PretrainedError> {
            let full = format!("{prefix}{key}");
            let view = st.tensor(&full).map_err(|_| PretrainedError::MissingKey {
                file: file.clone(),
                key: full.clone(),
            })?;
            if view.dtype() != safetensors::Dtype::F32 {
                return Err(PretrainedError::Dtype {
                    file: file.clone(),
                    key: full,
                    dtype: format!("{:?}", view.dtype()),
                });
            }
            if view.shape() != expected {
                return Err(PretrainedError::WrongShape {
                    file: file.clone(),
                    key: full,
                    expected: expected.to_vec(),
                    found: view.shape().to_vec(),
                });
            }
            let v: Vec<f32> = view
                .data()
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect();
            Ok(TensorData::new(v, expected.to_vec()))
        };
        let set_conv = |c: &mut Conv2d<B>, key: &str| -> Result<(), PretrainedError> {
            let dims = c.weight.val().dims();
            c.weight = Param::from_tensor(Tensor::from_data(get(key, &dims)?, device));
            Ok(())
        };
        let set_norm = |n: &mut GroupNorm<B>, key: &str| -> Result<(), PretrainedError> {
            let c = n.num_channels;
            let g = get(&format!("{key}.weight"), &[c])?;
            let b = get(&format!("{key}.bias"), &[c])?;
            n.gamma = Some(Param::from_tensor(Tensor::from_data(g, device)));
            n.beta = Some(Param::from_tensor(Tensor::from_data(b, device)));
            Ok(())
        };
        set_conv(&mut self.conv1, "conv1.weight")?;
        set_norm(&mut self.bn1, "bn1")?;
        for (j, block) in self.blocks.iter_mut().enumerate() {
            {
                let k = format!("layer{}.{}", j / 2 + 1, j % 2);
                set_conv(&mut block.conv1, &format!("{k}.conv1.weight"))?;
                set_norm(&mut block.bn1, &format!("{k}.bn1"))?;
                set_conv(&mut block.conv2, &format!("{k}.conv2.weight"))?;
                set_norm(&mut block.bn2, &format!("{k}.bn2"))?;
                if let Some(d) = &mut block.downsample {
                    set_conv(&mut d.conv, &format!("{k}.downsample.0.weight"))?;
                    set_norm(&mut d.norm, &format!("{k}.downsample.1"))?;
                }
            }
        }
        Ok(self)
    }
}

impl<B: Backend> ResNetGn<B> {
    /// Every tensor [`Self::load_safetensors`] sets, under its torchvision name, with shape and
    /// values (for checks and for exporting the weights).
    pub fn torchvision_tensors(&self) -> Vec<(String, Vec<usize>, Vec<f32>)> {
        let mut out = Vec::new();
        let mut put = |name: String, t: Tensor<B, 1>, dims: Vec<usize>| {
            let v = t.into_data().to_vec::<f32>().unwrap_or_default();
            out.push((name, dims, v));
        };
        let conv =
            |name: String, c: &Conv2d<B>, put: &mut dyn FnMut(String, Tensor<B, 1>, Vec<usize>)| {
                let w = c.weight.val();
                let dims = w.dims().to_vec();
                let n: usize = dims.iter().product();
                put(name, w.reshape([n]), dims);
            };
        let norm = |name: &str,
                    n: &GroupNorm<B>,
                    put: &mut dyn FnMut(String, Tensor<B, 1>, Vec<usize>)| {
            if let (Some(g), Some(b)) = (&n.gamma, &n.beta) {
                put(format!("{name}.weight"), g.val(), vec![n.num_channels]);
                put(format!("{name}.bias"), b.val(), vec![n.num_channels]);
            }
        };
        conv("conv1.weight".into(), &self.conv1, &mut put);
        norm("bn1", &self.bn1, &mut put);
        for (j, block) in self.blocks.iter().enumerate() {
            let k = format!("layer{}.{}", j / 2 + 1, j % 2);
            conv(format!("{k}.conv1.weight"), &block.conv1, &mut put);
            norm(&format!("{k}.bn1"), &block.bn1, &mut put);
            conv(format!("{k}.conv2.weight"), &block.conv2, &mut put);
            norm(&format!("{k}.bn2"), &block.bn2, &mut put);
            if let Some(d) = &block.downsample {
                conv(format!("{k}.downsample.0.weight"), &d.conv, &mut put);
                norm(&format!("{k}.downsample.1"), &d.norm, &mut put);
            }
        }
        out
    }
}

/// The torchvision names and shapes of every tensor [`ResNetGn::load_safetensors`] reads, for a
/// network of `width` (tests and tools write files from it).
pub fn torchvision_keys(width: usize) -> Vec<(String, Vec<usize>)> {
    let mut out = vec![
        ("conv1.weight".to_string(), vec![width, 3, 7, 7]),
        ("bn1.weight".to_string(), vec![width]),
        ("bn1.bias".to_string(), vec![width]),
    ];
    let mut cin = width;
    for stage in 0..4 {
        let cout = width << stage;
        for i in 0..2 {
            let k = format!("layer{}.{i}", stage + 1);
            let bin = if i == 0 { cin } else { cout };
            out.push((format!("{k}.conv1.weight"), vec![cout, bin, 3, 3]));
            out.push((format!("{k}.bn1.weight"), vec![cout]));
            out.push((format!("{k}.bn1.bias"), vec![cout]));
            out.push((format!("{k}.conv2.weight"), vec![cout, cout, 3, 3]));
            out.push((format!("{k}.bn2.weight"), vec![cout]));
            out.push((format!("{k}.bn2.bias"), vec![cout]));
            if i == 0 && stage > 0 {
                out.push((format!("{k}.downsample.0.weight"), vec![cout, cin, 1, 1]));
                out.push((format!("{k}.downsample.1.weight"), vec![cout]));
                out.push((format!("{k}.downsample.1.bias"), vec![cout]));
            }
        }
        cin = cout;
    }
    out
}
