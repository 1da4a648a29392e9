//! The compute device a policy trains and runs on, as a library type, so that `idp3 train`,
//! `idp3 eval` and every sweep cell (locally or in a Slurm job array) choose it the same way.

use serde::{Deserialize, Serialize};

use super::interface::PolicyError;

/// Where burn runs: its `flex` CPU backend (always built), or a GPU backend behind a cargo
/// feature (`cuda`, `wgpu`).
#[derive(
    Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize, clap::ValueEnum,
)]
#[serde(rename_all = "snake_case")]
pub enum ComputeDevice {
    #[default]
    Cpu,
    Cuda,
    Wgpu,
}

impl ComputeDevice {
    pub fn name(self) -> &'static str {
        match self {
            ComputeDevice::Cpu => "cpu",
            ComputeDevice::Cuda => "cuda",
            ComputeDevice::Wgpu => "wgpu",
        }
    }

    /// Whether this binary was built with the device's backend.
    pub fn is_built(self) -> bool {
        match self {
            ComputeDevice::Cpu => true,
            ComputeDevice::Cuda => cfg!(feature = "cuda"),
            ComputeDevice::Wgpu => cfg!(feature = "wgpu"),
        }
    }

    /// An error naming the cargo feature when this build lacks the device's backend.
    pub fn check(self) -> Result<(), PolicyError> {
        if self.is_built() {
            Ok(())
        } else {
            Err(PolicyError::Config(format!(
                "device {0}: this build has no {0} backend; build with `cargo build --release --features {0}`",
                self.name()
            )))
        }
    }
}
