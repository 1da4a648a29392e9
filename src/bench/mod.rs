//! Benchmarks that print JSON: the simulator against MuJoCo on the same model and trajectory.
//! (Speed is measured here, never asserted in tests.)

pub mod policy;
pub mod render;
pub mod sim;

use std::path::Path;
use std::process::Command;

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
