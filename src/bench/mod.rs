//! Benchmarks that print JSON, each with its peer on the same work in the same run: the
//! simulator against MuJoCo, the renderer against Embree, the policies against PyTorch.
//! (Speed is measured here, never asserted in tests.) Each module's `benchmark` returns the
//! whole report, the peer's numbers and the ratios included, so the CLI only prints it.

pub mod policy;
pub mod render;
pub mod sim;

use std::path::{Path, PathBuf};
use std::process::Command;

use crate::sim::SimError;

/// Why a benchmark could not run (a missing or failing peer is part of the report, not this).
#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    #[error(transparent)]
    Sim(#[from] SimError),
    #[error("benchmark policy: {0}")]
    Policy(#[from] crate::policy::PolicyError),
    #[error("benchmark policy config: {0}")]
    Config(#[from] crate::util::InvalidConfig),
    #[error(transparent)]
    Threads(#[from] crate::util::ThreadPoolError),
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("benchmark report: {0}")]
    Json(#[from] serde_json::Error),
    #[error("benchmark policy: the {device} device failed to finish its work")]
    Device {
        device: String,
        #[source]
        source: burn::tensor::backend::ExecutionError,
    },
}

/// A fresh working folder for a peer's files, removed by [`PeerDir::drop`] unless
/// `IDP3_KEEP_BENCH_DIR` is set (to inspect what the peer was given).
pub(crate) struct PeerDir(PathBuf);

impl PeerDir {
    pub(crate) fn new(name: &str) -> Result<Self, BenchError> {
        let dir = std::env::temp_dir().join(format!("idp3-bench-{name}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).map_err(|source| BenchError::Io {
            path: dir.clone(),
            source,
        })?;
        Ok(Self(dir))
    }

    pub(crate) fn path(&self) -> &Path {
        &self.0
    }
}

impl Drop for PeerDir {
    fn drop(&mut self) {
        if std::env::var_os("IDP3_KEEP_BENCH_DIR").is_none() {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }
}

/// The report entry of a peer that did not run.
pub(crate) fn peer_unavailable(reason: &str) -> serde_json::Value {
    serde_json::json!({"available": false, "reason": reason})
}

/// The number at `key` of a peer's report (NaN when it is missing).
pub(crate) fn peer_f64(peer: &serde_json::Value, key: &str) -> f64 {
    peer.get(key).and_then(|v| v.as_f64()).unwrap_or(f64::NAN)
}

/// The median of `v` (the upper one for an even count); NaN for none.
pub(crate) fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// Runs a Python peer script and returns the last JSON object it printed. `Ok(None)` when Python is
/// missing or the script reports `"available": false` (its library is not installed).
pub fn run_python_peer(
    script: &Path,
    args: &[&std::ffi::OsStr],
    name: &str,
) -> Result<Option<serde_json::Value>, String> {
    // Run inside the script's (temporary) folder: MuJoCo writes MUJOCO_LOG.TXT into the working directory.
    let mut cmd = Command::new("python3");
    if let Some(dir) = script.parent() {
        cmd.current_dir(dir);
    }
    let out = match cmd.arg(script).args(args).output() {
        Ok(o) => o,
        Err(_) => return Ok(None),
    };
    if !out.status.success() {
        return Err(format!(
            "{name} peer failed: {}",
            String::from_utf8_lossy(&out.stderr).trim()
        ));
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let line = text
        .lines()
        .rev()
        .find(|l| l.trim_start().starts_with('{'))
        .ok_or(format!("{name} peer printed no JSON"))?;
    let v: serde_json::Value =
        serde_json::from_str(line).map_err(|e| format!("{name} peer printed bad JSON: {e}"))?;
    if v.get("available") == Some(&serde_json::Value::Bool(false)) {
        return Ok(None);
    }
    Ok(Some(v))
}
