//! Checkpoint files every method writes: weights in burn's named MessagePack record, configs and
//! normalisers as JSON, each written atomically.

use crate::run_dir::CheckpointDir;
use std::path::Path;

use burn::module::Module;
use burn::record::{FullPrecisionSettings, NamedMpkFileRecorder};
use burn::tensor::backend::Backend;
use burn::tensor::Tensor;
use serde::Serialize;

use super::normalizer::ObsNormalizer;
use crate::policy::PolicyError;
use crate::sensor::CameraSpec;

/// A file's read or write failed; the cause is kept as the error's source.
pub fn io(path: &Path, e: impl Into<Box<dyn std::error::Error + Send + Sync>>) -> PolicyError {
    PolicyError::Io {
        file: path.to_path_buf(),
        source: e.into(),
    }
}

/// Writes `obs_normalizer.json` (or removes a stale one when there is none), atomically.
pub fn save_obs_normalizer(norm: Option<&ObsNormalizer>, dir: &Path) -> Result<(), PolicyError> {
    let path = CheckpointDir(dir).obs_normalizer();
    match norm {
        Some(n) => {
            let bytes = serde_json::to_vec_pretty(n).map_err(|e| io(&path, e))?;
            crate::util::write_atomic(&path, &bytes).map_err(|e| io(&path, e))
        }
        None if path.exists() => std::fs::remove_file(&path).map_err(|e| io(&path, e)),
        None => Ok(()),
    }
}

/// Reads `obs_normalizer.json` when the checkpoint has one (DP3, DP).
pub fn load_obs_normalizer(dir: &Path) -> Result<Option<ObsNormalizer>, PolicyError> {
    let path = CheckpointDir(dir).obs_normalizer();
    if !path.exists() {
        return Ok(None);
    }
    let bytes = std::fs::read(&path).map_err(|e| io(&path, e))?;
    serde_json::from_slice(&bytes)
        .map(Some)
        .map_err(|e| PolicyError::Checkpoint {
            file: path.to_path_buf(),
            source: e.into(),
        })
}

/// Writes `camera.json`, the camera the policy was trained through (or removes a stale one when the
/// data did not say).
pub fn save_camera(camera: Option<&CameraSpec>, dir: &Path) -> Result<(), PolicyError> {
    let path = CheckpointDir(dir).camera();
    match camera {
        Some(c) => c.save(&path).map_err(|e| io(&path, e)),
        None if path.exists() => std::fs::remove_file(&path).map_err(|e| io(&path, e)),
        None => Ok(()),
    }
}

/// Reads `camera.json` when the checkpoint has one.
pub fn load_camera(dir: &Path) -> Result<Option<CameraSpec>, PolicyError> {
    let path = CheckpointDir(dir).camera();
    CameraSpec::load(&path).map_err(|e| PolicyError::Checkpoint {
        file: path.to_path_buf(),
        source: e.into(),
    })
}

/// Writes `dir/model.mpk` (burn's named MessagePack record) atomically.
pub fn save_weights<B: Backend, M: Module<B>>(model: &M, dir: &Path) -> Result<(), PolicyError> {
    std::fs::create_dir_all(dir).map_err(|e| io(dir, e))?;
    // Written beside the final file, then renamed over it (the recorder sets the extension).
    let tmp = dir.join(".model-partial");
    let recorder = NamedMpkFileRecorder::<FullPrecisionSettings>::new();
    model
        .clone()
        .save_file(&tmp, &recorder)
        .map_err(|e| io(&tmp, e))?;
    let written = tmp.with_extension("mpk");
    std::fs::rename(&written, CheckpointDir(dir).weights()).map_err(|e| io(&written, e))
}

/// Loads `dir/model.mpk` into `fresh` (a model built from the checkpoint's config, named by
/// `config_name` in errors); weights of other sizes are an error, not a panic.
pub fn load_weights<B: Backend, M: Module<B>>(
    fresh: M,
    dir: &Path,
    config_name: &str,
    device: &B::Device,
) -> Result<M, PolicyError> {
    let weights = CheckpointDir(dir).weights();
    if !weights.exists() {
        return Err(io(&weights, "no such file"));
    }
    let recorder = NamedMpkFileRecorder::<FullPrecisionSettings>::new();
    let expected = param_shapes(&fresh);
    let mismatch = || PolicyError::Checkpoint {
        file: weights.to_path_buf(),
        source: format!("the weights do not match {config_name} (different sizes)").into(),
    };
    // burn takes the record's tensors as they are (or panics on a structural mismatch), so the
    // shapes are compared explicitly.
    let model = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        fresh.load_file(weights.clone(), &recorder, device)
    }))
    .map_err(|_| mismatch())?
    .map_err(|e| PolicyError::Checkpoint {
        file: weights.to_path_buf(),
        source: e.into(),
    })?;
    if param_shapes(&model) != expected {
        return Err(mismatch());
    }
    Ok(model)
}

/// The shape of every float parameter, in visiting order.
pub fn param_shapes<B: Backend, M: Module<B>>(model: &M) -> Vec<Vec<usize>> {
    struct Shapes(Vec<Vec<usize>>);
    impl<B: Backend> burn::module::ModuleVisitor<B> for Shapes {
        fn visit_float<const D: usize>(&mut self, param: &burn::module::Param<Tensor<B, D>>) {
            self.0.push(param.val().dims().to_vec());
        }
    }
    let mut s = Shapes(Vec::new());
    model.visit(&mut s);
    s.0
}

pub fn write_json<T: Serialize>(path: &Path, v: &T) -> Result<(), PolicyError> {
    let bytes = serde_json::to_vec_pretty(v).map_err(|e| io(path, e))?;
    crate::util::write_atomic(path, &bytes).map_err(|e| io(path, e))
}

pub fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, PolicyError> {
    let bytes = std::fs::read(path).map_err(|e| io(path, e))?;
    serde_json::from_slice(&bytes).map_err(|e| PolicyError::Checkpoint {
        file: path.to_path_buf(),
        source: e.into(),
    })
}

/// Reads a tagged config file (`policy.json`: `{"type": ..., fields}`) of `method`: the fields as
/// `T`, without knowing the other methods' configs; a file of another method is an error naming it.
pub fn read_tagged<T: serde::de::DeserializeOwned>(
    path: &Path,
    method: &str,
) -> Result<T, PolicyError> {
    let mut value: serde_json::Value = read_json(path)?;
    let bad = |message: String| PolicyError::Checkpoint {
        file: path.to_path_buf(),
        source: message.into(),
    };
    let tag = value.as_object_mut().and_then(|o| o.remove("type"));
    match tag.as_ref().and_then(|t| t.as_str()) {
        Some(t) if t == method => {}
        other => {
            return Err(bad(format!(
                "holds a {} policy, not {method}",
                other.unwrap_or("untagged")
            )))
        }
    }
    serde_json::from_value(value).map_err(|e| bad(format!("{method}: {e}")))
}

/// The `type` of a checkpoint's tagged `policy.json`; `None` for a checkpoint without one (a
/// plain iDP3 checkpoint).
pub fn stored_type(dir: &Path) -> Result<Option<String>, PolicyError> {
    let path = CheckpointDir(dir).policy();
    if !path.exists() {
        return Ok(None);
    }
    let value: serde_json::Value = read_json(&path)?;
    Ok(value
        .get("type")
        .and_then(|t| t.as_str())
        .map(str::to_string))
}
