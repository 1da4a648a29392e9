//! The `idp3` command-line tool (the commands are in `cli/`).

mod cli;

fn main() -> anyhow::Result<()> {
    keep_freed_memory_in_the_heap();
    cli::main()
}

/// glibc hands every freed block above its mmap threshold straight back to the kernel, and a
/// training step frees and re-allocates tensors of a few MB each, so every step page-faults
/// that memory in again and the kernel zeroes it (`clear_page`, page faults and `memset` were
/// about 8 % of the iDP3 step in `perf`). Serving those blocks from the heap and never trimming
/// it made cpu-profile iDP3 training 6 % and 14 % faster in two paired `idp3 bench policy` runs
/// (DP within noise), at 5-9 % more peak memory; see issue 16's note.
/// A user's own `MALLOC_*_` settings are left as they are.
fn keep_freed_memory_in_the_heap() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        let user_tuned = std::env::vars_os().any(|(k, _)| {
            k.to_str()
                .is_some_and(|k| k.starts_with("MALLOC_") && k.ends_with('_'))
        });
        if !user_tuned {
            // SAFETY: mallopt only changes the allocator's thresholds; it is called before any
            // other thread exists.
            unsafe {
                libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
                libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
                libc::mallopt(libc::M_TOP_PAD, 256 << 20);
            }
        }
    }
}
