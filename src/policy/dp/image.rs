//! DP's image pipeline: resize, crop, rotation and colour jitter, as one draw ([`Augment`]) applied
//! the same way in training and at inference.

use super::config::{ColorJitter, DpAugmentation, DpConfig, REFERENCE_ROTATION_DEG};
use crate::util::rng::Rng;

/// Image preprocessing shared by training and inference.
#[derive(Clone, Debug)]
pub struct ImagePipeline {
    pub image_size: usize,
    pub crop_size: usize,
    pub jitter: ColorJitter,
    /// ImageNet mean/std (pretrained encoders) instead of [-1, 1].
    pub imagenet: bool,
    pub augmentation: DpAugmentation,
    /// Side of the images `apply` writes (`DpConfig::input_size`).
    pub output_size: usize,
}

const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// One draw of the augmentation: crop offset, rotation and jitter factors.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Augment {
    pub x: usize,
    pub y: usize,
    /// Counter-clockwise, radians (only under `DpAugmentation::Reference`).
    pub rotation: f32,
    pub brightness: f32,
    pub contrast: f32,
    pub saturation: f32,
    pub hue: f32,
}

impl ImagePipeline {
    pub fn new(cfg: &DpConfig) -> Self {
        Self {
            image_size: cfg.image_size,
            crop_size: cfg.crop_size,
            jitter: cfg.color_jitter.clone(),
            imagenet: cfg.pretrained.is_some(),
            augmentation: cfg.augmentation,
            output_size: cfg.input_size(),
        }
    }

    /// The deterministic transform: the centre crop, no rotation, no jitter (`TrainingCrop`'s
    /// inference; under `Reference` inference draws like training).
    pub fn eval_augment(&self) -> Augment {
        let m = (self.image_size - self.crop_size) / 2;
        Augment {
            x: m,
            y: m,
            rotation: 0.0,
            brightness: 1.0,
            contrast: 1.0,
            saturation: 1.0,
            hue: 0.0,
        }
    }

    /// A random training transform.
    pub fn train_augment(&self, rng: &mut Rng) -> Augment {
        let span = self.image_size - self.crop_size + 1;
        let j = &self.jitter;
        let f = |rng: &mut Rng, r: f32| rng.range(1.0 - r as f64, 1.0 + r as f64) as f32;
        let (x, y) = (rng.below(span), rng.below(span));
        let rotation = match self.augmentation {
            DpAugmentation::Reference => {
                let r = REFERENCE_ROTATION_DEG as f64;
                (rng.range(-r, r) as f32).to_radians()
            }
            DpAugmentation::TrainingCrop => 0.0,
        };
        Augment {
            x,
            y,
            rotation,
            brightness: f(rng, j.brightness),
            contrast: f(rng, j.contrast),
            saturation: f(rng, j.saturation),
            hue: rng.range(-j.hue as f64, j.hue as f64) as f32,
        }
    }

    /// `img`: `image_size`^2 RGB bytes, row-major -> CHW floats of `output_size`^2, appended to
    /// `out`: the crop (resized back and rotated under `Reference`), jittered, normalised.
    pub fn apply(&self, img: &[u8], a: &Augment, out: &mut Vec<f32>) {
        let (s, c) = (self.image_size, self.crop_size);
        let crop: Vec<[u8; 3]> = (0..c * c)
            .map(|k| {
                let i = ((a.y + k / c) * s + a.x + k % c) * 3;
                [img[i], img[i + 1], img[i + 2]]
            })
            .collect();
        let crop = match self.augmentation {
            DpAugmentation::Reference => {
                let resized = if c == s {
                    crop
                } else {
                    crate::sensor::resize_rgb(&crop, c as u32, c as u32, s as u32, s as u32)
                };
                rotate_nearest(&resized, s, a.rotation)
            }
            DpAugmentation::TrainingCrop => crop,
        };
        let mut px: Vec<[f32; 3]> = crop.iter().map(|p| p.map(|v| v as f32 / 255.0)).collect();
        let gray = |p: &[f32; 3]| 0.299 * p[0] + 0.587 * p[1] + 0.114 * p[2];
        if a.brightness != 1.0 {
            for p in &mut px {
                p.iter_mut()
                    .for_each(|x| *x = (*x * a.brightness).clamp(0.0, 1.0));
            }
        }
        if a.contrast != 1.0 {
            let mean = px.iter().map(gray).sum::<f32>() / px.len().max(1) as f32;
            for p in &mut px {
                p.iter_mut()
                    .for_each(|x| *x = ((*x - mean) * a.contrast + mean).clamp(0.0, 1.0));
            }
        }
        if a.saturation != 1.0 {
            for p in &mut px {
                let g = gray(p);
                p.iter_mut()
                    .for_each(|x| *x = ((*x - g) * a.saturation + g).clamp(0.0, 1.0));
            }
        }
        if a.hue != 0.0 {
            // A rotation of the chroma plane (YIQ) by the hue shift in turns.
            let (sin, cos) = (a.hue * std::f32::consts::TAU).sin_cos();
            for p in &mut px {
                let y = 0.299 * p[0] + 0.587 * p[1] + 0.114 * p[2];
                let i = 0.596 * p[0] - 0.274 * p[1] - 0.322 * p[2];
                let q = 0.211 * p[0] - 0.523 * p[1] + 0.312 * p[2];
                let (i, q) = (i * cos - q * sin, i * sin + q * cos);
                *p = [
                    (y + 0.956 * i + 0.621 * q).clamp(0.0, 1.0),
                    (y - 0.272 * i - 0.647 * q).clamp(0.0, 1.0),
                    (y - 1.106 * i + 1.703 * q).clamp(0.0, 1.0),
                ];
            }
        }
        for ch in 0..3 {
            for p in &px {
                out.push(if self.imagenet {
                    (p[ch] - IMAGENET_MEAN[ch]) / IMAGENET_STD[ch]
                } else {
                    p[ch] * 2.0 - 1.0
                });
            }
        }
    }
}

/// Rotates a square RGB image of side `side` by `angle` radians counter-clockwise about its
/// centre, nearest pixel, black where the rotated image does not reach (torchvision's
/// `RandomRotation` defaults: no expansion, fill 0).
pub fn rotate_nearest(img: &[[u8; 3]], side: usize, angle: f32) -> Vec<[u8; 3]> {
    if angle == 0.0 {
        return img.to_vec();
    }
    let (sin, cos) = angle.sin_cos();
    let centre = side as f32 / 2.0;
    let mut out = vec![[0u8; 3]; side * side];
    for v in 0..side {
        for u in 0..side {
            // The source of output pixel (u, v): its centre turned by `angle` in (u, v), whose
            // v axis points down, so the content turns the other way: counter-clockwise.
            let (x, y) = (u as f32 + 0.5 - centre, v as f32 + 0.5 - centre);
            let (sx, sy) = (cos * x - sin * y + centre, sin * x + cos * y + centre);
            if sx >= 0.0 && sy >= 0.0 && (sx as usize) < side && (sy as usize) < side {
                out[v * side + u] = img[sy as usize * side + sx as usize];
            }
        }
    }
    out
}

/// Resizes square RGB bytes of side `from` to side `to` (bilinear, `sensor::resize_rgb`).
pub fn resize_square(img: &[u8], from: usize, to: usize) -> Vec<u8> {
    if from == to {
        return img.to_vec();
    }
    let px: Vec<[u8; 3]> = img.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
    crate::sensor::resize_rgb(&px, from as u32, from as u32, to as u32, to as u32)
        .into_iter()
        .flatten()
        .collect()
}
