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

    /// An error naming the cargo feature when this build lacks the device's backend, or naming
    /// the driver library when the machine lacks it (burn's CUDA backend would panic on first
    /// use instead).
    pub fn check(self) -> Result<(), PolicyError> {
        if !self.is_built() {
            return Err(PolicyError::Config(format!(
                "device {0}: this build has no {0} backend; build with `cargo build --release --features {0}`",
                self.name()
            )));
        }
        if self == ComputeDevice::Cuda && !cuda_driver_present() {
            return Err(PolicyError::Config(
                "device cuda: no CUDA driver on this machine (libcuda.so.1 cannot be loaded; \
                 is there an NVIDIA GPU and its driver, and is the library on LD_LIBRARY_PATH?)"
                    .into(),
            ));
        }
        Ok(())
    }
}

/// Whether the CUDA driver library can be loaded (what burn's CUDA backend loads at first use).
fn cuda_driver_present() -> bool {
    #[cfg(target_os = "linux")]
    {
        ["libcuda.so.1", "libcuda.so"].iter().any(|name| {
            let name = std::ffi::CString::new(*name).expect("no NUL in a library name");
            // SAFETY: dlopen with a valid C string; the handle is closed at once. Loading the
            // driver library runs no code of ours.
            unsafe {
                let handle = libc::dlopen(name.as_ptr(), libc::RTLD_LAZY | libc::RTLD_LOCAL);
                if handle.is_null() {
                    return false;
                }
                libc::dlclose(handle);
                true
            }
        })
    }
    #[cfg(not(target_os = "linux"))]
    {
        true
    }
}
