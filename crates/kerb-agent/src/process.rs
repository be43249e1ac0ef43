//! Process-wide settings for the agent's speed: the environment that candle's thread pools
//! read, and glibc's allocator thresholds. The library never applies them itself: setting the
//! environment is only sound while no other thread runs (tokio's workers and job threads read
//! it), which only a program's `main` can promise, so `main` calls [`set_process_defaults`]
//! first thing. Neither setting changes a result; both change speed on a small machine.

/// candle's CPU matmul and its elementwise "barrier pool" size themselves from these
/// variables; on a small shared machine the default spins and is bimodal, so one thread is
/// the default unless the user chose otherwise.
const THREAD_VARIABLES: [&str; 2] = ["RAYON_NUM_THREADS", "CANDLE_NUM_THREADS"];

/// Applies every process-wide default: one candle thread unless the environment says
/// otherwise, and an allocator that keeps the update's buffers.
///
/// # Safety
/// No other thread may exist yet (call it first thing in `main`): it writes the environment.
pub unsafe fn set_process_defaults() {
    keep_freed_memory();
    for var in THREAD_VARIABLES {
        if std::env::var_os(var).is_none() {
            // SAFETY: the caller promises that no other thread exists.
            unsafe { std::env::set_var(var, "1") };
        }
    }
}

/// A batch-64 update allocates and frees a dozen buffers of 0.1–3 MiB. glibc's malloc serves
/// those with fresh `mmap`s (or trims them off the heap top) and the kernel zero-fills every
/// page again on first touch: measured as ~10% of a batch-64 update and the bimodal timings.
/// Raising both thresholds keeps that memory in the heap for reuse. Other allocators need
/// nothing.
fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        const MMAP_THRESHOLD: libc::c_int = 256 << 20;
        const TRIM_THRESHOLD: libc::c_int = 512 << 20;
        // SAFETY: mallopt only changes allocator tuning parameters.
        unsafe {
            libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD);
            libc::mallopt(libc::M_TRIM_THRESHOLD, TRIM_THRESHOLD);
        }
    }
}

/// Cores this process may run on (1 when the system cannot say): the default thread count of
/// training and evaluation.
pub fn available_cores() -> usize {
    std::thread::available_parallelism().map_or(1, usize::from)
}
