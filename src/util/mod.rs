//! Small shared utilities: a seeded random number generator and atomic file writes.

pub mod chart;
pub mod lanes;
pub mod machine;
pub mod rng;
pub mod stats;

use std::io::Write;
use std::path::Path;

/// A configuration value the code cannot run with: the field (its dotted path within the
/// config), the value as written, and the rule it breaks. Every config's `validate` returns it,
/// so a caller can name the file too and a test can check the field.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("`{field}` = {value}: {reason}")]
pub struct InvalidConfig {
    pub field: String,
    pub value: String,
    pub reason: String,
}

impl InvalidConfig {
    pub fn new(
        field: impl Into<String>,
        value: impl std::fmt::Display,
        reason: impl Into<String>,
    ) -> Self {
        Self {
            field: field.into(),
            value: value.to_string(),
            reason: reason.into(),
        }
    }

    /// The same error for a config nested under `section` (`grasp.close_at`).
    pub fn within(mut self, section: &str) -> Self {
        self.field = format!("{section}.{}", self.field);
        self
    }
}

/// Writes `bytes` to `path` through a temporary file in the same directory and a rename, so a reader
/// never sees a half-written file and an interrupted write leaves the previous version intact.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir)?;
    let file_name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let tmp = dir.join(format!(".{file_name}.tmp{}", std::process::id()));
    {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
    }
    std::fs::rename(&tmp, path)
}

/// Keeps freed heap memory for reuse instead of returning it to the kernel (glibc only; a no-op
/// elsewhere, and when the user set any `MALLOC_*_` variable). With glibc's defaults a block
/// above its mmap threshold (128 KiB, rising to at most 32 MiB) is its own `mmap`, unmapped on
/// free; each worker thread allocates from its own arena, whose 64 MiB heaps are unmapped when
/// they empty; and a trimmed heap regrows. Every one of these makes the next buffer of the same
/// size page-fault its memory in again, zeroed by the kernel, every training step. So: no
/// per-block mappings, one arena (so the tensors that rayon's workers allocate come from the one
/// heap too), and no trimming below 1 GiB of free top.
///
/// Measured (issue 16's notes): `idp3 demos --rounds 4` 16.3 to 15.1 CPU seconds and cpu-profile
/// iDP3 training 6-14 % faster with the threshold alone; the mappings and the arenas were left,
/// and at 4096 points (tensors of 67 MB) the kernel's page-fault handling still took 38 % of a
/// training step (`perf`): 2.04 s per step with 39 s of system time in a 21-step run, 1.28 s
/// and 5.5 s with these settings, the same losses bit for bit, peak RSS 4.49 to 4.76 GB; at
/// 8192 points 4.35 to 2.74 s per step. One arena serialises allocations across threads; a
/// training step makes a few hundred, so that is not measurable on 2 cores (unmeasured on
/// many). Returns the settings glibc refused (none with these values).
pub fn keep_freed_memory() -> Vec<&'static str> {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        if user_tuned_malloc() {
            return Vec::new();
        }
        let settings = [
            // Every allocation comes from the heap, none from a mapping of its own (were the
            // heap unable to grow, glibc still maps memory for it).
            ("M_MMAP_MAX", libc::M_MMAP_MAX, 0),
            // One arena: the main heap, which grows without the 64 MiB limit of the others.
            ("M_ARENA_MAX", libc::M_ARENA_MAX, 1),
            // Free memory at the heap's top goes back to the kernel only beyond this (a training
            // step frees its whole working set at once)...
            ("M_TRIM_THRESHOLD", libc::M_TRIM_THRESHOLD, 1 << 30),
            // ...and the heap grows by this much more than asked, in one system call.
            ("M_TOP_PAD", libc::M_TOP_PAD, 256 << 20),
        ];
        settings
            .into_iter()
            // SAFETY: mallopt only sets allocator parameters and reports a value it refuses.
            .filter(|&(_, param, value)| unsafe { libc::mallopt(param, value) } == 0)
            .map(|(name, _, _)| name)
            .collect()
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    Vec::new()
}

/// Whether the user set any of glibc's `MALLOC_*_` tunables (then theirs win over
/// [`keep_freed_memory`]'s).
#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn user_tuned_malloc() -> bool {
    std::env::vars_os().any(|(k, _)| {
        k.to_str()
            .is_some_and(|k| k.starts_with("MALLOC_") && k.ends_with('_'))
    })
}

/// Returns free heap memory to the kernel, also the pages inside the heap that the trim threshold
/// of [`keep_freed_memory`] keeps (glibc only; a no-op elsewhere). For after a large one-off
/// allocation is freed: loading demonstrations holds every recorded frame (clouds and images,
/// gigabytes) until the training arrays are extracted, and without this the process kept that
/// peak as its resident size for the whole training.
pub fn release_free_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: malloc_trim only returns unused pages of the allocator's own heaps.
    unsafe {
        libc::malloc_trim(0);
    }
}

/// CPU time (user + system, seconds) this process has used so far, from `/proc/self/stat` on
/// Linux; `None` elsewhere. Speeds "per core" divide by this, so work spread over threads is not
/// counted as free.
pub fn process_cpu_seconds() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // Fields after the parenthesised command name; utime and stime are the 12th and 13th of them.
    let rest = &stat[stat.rfind(')')? + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    let utime: f64 = f.get(11)?.parse().ok()?;
    let stime: f64 = f.get(12)?.parse().ok()?;
    // Linux reports clock ticks of USER_HZ, 100 on every mainstream configuration.
    Some((utime + stime) / 100.0)
}

/// Logical cores this process may run on (the affinity mask where the OS reports it).
pub fn available_cores() -> usize {
    std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1)
}

/// Sizes the process-wide rayon pool that the CPU backend's GEMMs, the batched matmuls and the
/// sweep workers share: `threads` workers, or one per available core when `None`. Called once,
/// before any parallel work; returns the number of workers.
pub fn init_threads(threads: Option<usize>) -> Result<usize, ThreadPoolError> {
    let n = match threads {
        Some(0) => return Err(ThreadPoolError::Zero),
        Some(n) => n,
        None => available_cores(),
    };
    rayon::ThreadPoolBuilder::new()
        .num_threads(n)
        .build_global()
        .map_err(|source| ThreadPoolError::Start { threads: n, source })?;
    Ok(n)
}

/// Why a worker pool did not start.
#[derive(Debug, thiserror::Error)]
pub enum ThreadPoolError {
    #[error("--threads 0: give at least one thread")]
    Zero,
    #[error("cannot start {threads} worker threads: {source}")]
    Start {
        threads: usize,
        #[source]
        source: rayon::ThreadPoolBuildError,
    },
}

/// Runs `work` on a private pool of `threads` workers: what the work's parallel kernels see as
/// `rayon::current_num_threads()`. Used to split the cores between concurrent jobs without
/// oversubscribing, and by the benchmarks to measure one thread against all of them.
pub fn with_threads<R: Send>(
    threads: usize,
    work: impl FnOnce() -> R + Send,
) -> Result<R, ThreadPoolError> {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads.max(1))
        .build()
        .map_err(|source| ThreadPoolError::Start { threads, source })?;
    Ok(pool.install(work))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// glibc refuses out-of-range values (an mmap threshold above 32 MiB, say) by returning 0;
    /// every setting must be taken, or the page-fault churn it prevents comes back silently.
    #[test]
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    fn glibc_takes_every_allocator_setting() {
        if user_tuned_malloc() {
            return; // The user's own settings win, and nothing is applied.
        }
        assert_eq!(keep_freed_memory(), Vec::<&str>::new());
        // The process still allocates and frees large blocks after the change.
        let block = vec![1u8; 80 << 20];
        assert_eq!(block.iter().map(|&b| b as usize).sum::<usize>(), 80 << 20);
    }
}
