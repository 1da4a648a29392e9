//! Small shared utilities: a seeded random number generator and atomic file writes.

pub mod chart;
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
/// elsewhere). Every tick of the sensing and recording loops allocates and frees buffers of
/// 0.1-1 MB; with glibc's defaults many of them are fresh `mmap`s or regrow a trimmed heap, so each
/// frame pays page faults and kernel page zeroing for them. Measured on `idp3 demos --rounds 4`:
/// 16.3 to 15.1 CPU seconds. The cost is holding up to `TRIM` of freed memory.
pub fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        /// Allocations below this come from the heap, not their own mapping.
        const MMAP: libc::c_int = 64 << 20;
        /// Free memory at the heap's top is returned to the kernel only beyond this.
        const TRIM: libc::c_int = 256 << 20;
        // SAFETY: mallopt only sets allocator parameters; both values are in range.
        unsafe {
            libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP);
            libc::mallopt(libc::M_TRIM_THRESHOLD, TRIM);
        }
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
