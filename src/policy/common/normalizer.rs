//! Min-max ("limits") normalisation per dimension to [-1, 1], as the reference fits it for actions:
//! scale = 2 / (max - min), offset = -1 - scale * min; a dimension whose range is below 1e-4 gets
//! scale 1 and offset -min (it maps to 0). Stored with the weights as JSON.

use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Normalizer {
    pub scale: Vec<f32>,
    pub offset: Vec<f32>,
    pub min: Vec<f32>,
    pub max: Vec<f32>,
}

impl Normalizer {
    /// The identity on `dim` dimensions (iDP3's point-cloud and state normalisers).
    pub fn identity(dim: usize) -> Self {
        Self {
            scale: vec![1.0; dim],
            offset: vec![0.0; dim],
            min: vec![-1.0; dim],
            max: vec![1.0; dim],
        }
    }

    /// Fits per-dimension limits on rows of width `dim`. `None` when there is no data.
    pub fn fit_limits(data: &[f32], dim: usize) -> Option<Self> {
        if dim == 0 || data.is_empty() || !data.len().is_multiple_of(dim) {
            return None;
        }
        let mut min = vec![f32::INFINITY; dim];
        let mut max = vec![f32::NEG_INFINITY; dim];
        for row in data.chunks_exact(dim) {
            for k in 0..dim {
                min[k] = min[k].min(row[k]);
                max[k] = max[k].max(row[k]);
            }
        }
        let mut scale = vec![1.0; dim];
        let mut offset = vec![0.0; dim];
        for k in 0..dim {
            if max[k] - min[k] < 1e-4 {
                offset[k] = -min[k];
            } else {
                scale[k] = 2.0 / (max[k] - min[k]);
                offset[k] = -1.0 - scale[k] * min[k];
            }
        }
        Some(Self {
            scale,
            offset,
            min,
            max,
        })
    }

    pub fn dim(&self) -> usize {
        self.scale.len()
    }

    /// In place, rows of width `dim()`.
    pub fn normalize(&self, data: &mut [f32]) {
        let d = self.dim();
        for (i, x) in data.iter_mut().enumerate() {
            *x = *x * self.scale[i % d] + self.offset[i % d];
        }
    }

    pub fn unnormalize(&self, data: &mut [f32]) {
        let d = self.dim();
        for (i, x) in data.iter_mut().enumerate() {
            *x = (*x - self.offset[i % d]) / self.scale[i % d];
        }
    }
}

/// Min-max normalisers of the observation (DP3 normalises state and cloud, DP the state; iDP3
/// none), stored with the weights as `obs_normalizer.json`.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObsNormalizer {
    pub state: Normalizer,
    /// Per xyz channel; `None` for image policies.
    pub points: Option<Normalizer>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn limits_map_to_unit_range_and_round_trip() {
        let data = vec![0.0, 5.0, 2.0, 1.0, 5.0, -2.0, 0.5, 5.0, 0.0];
        let n = Normalizer::fit_limits(&data, 3).unwrap();
        let mut x = data.clone();
        n.normalize(&mut x);
        assert_eq!(&x[0..3], &[-1.0, 0.0, 1.0]);
        assert_eq!(&x[3..6], &[1.0, 0.0, -1.0]);
        assert_eq!(x[7], 0.0, "a constant dimension maps to 0");
        n.unnormalize(&mut x);
        for (a, b) in x.iter().zip(&data) {
            assert!((a - b).abs() < 1e-6);
        }
        let json = serde_json::to_string(&n).unwrap();
        assert_eq!(serde_json::from_str::<Normalizer>(&json).unwrap(), n);
        assert!(Normalizer::fit_limits(&data, 4).is_none());
    }
}
