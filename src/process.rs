//! Process-wide settings for speed, made first thing in `main`: the allocator and the thread pools.
//!
//! The allocator: candle allocates every op's output; glibc's malloc hands large blocks back to the
//! kernel and mimalloc by default purges freed memory after 10 ms, so each pass page-faults its
//! activations back in (measured on an ACT training step: 57k page faults and 12.3 s CPU with the default,
//! 0.9k and 8.9 s without purging). So: mimalloc, never purging.

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// `mi_option_purge_delay` (15 in mimalloc v2 and v3 as bundled by libmimalloc-sys 0.1.49); the bindings do
/// not name it, but it directly precedes `mi_option_use_numa_nodes`, which they do.
const MI_OPTION_PURGE_DELAY: libmimalloc_sys::mi_option_t = libmimalloc_sys::mi_option_use_numa_nodes - 1;
const _: () = assert!(libmimalloc_sys::mi_option_use_numa_nodes == 16);

/// Lets a closed stdout (`maq eval | head`) end the process quietly, as Unix tools do, instead of a panic
/// in `println!`. Not for `maq serve`: there a client hanging up must cost an error on its socket only.
pub fn exit_quietly_on_closed_stdout() {
    #[cfg(unix)]
    // SAFETY: restoring the default disposition of one signal; the command has started no thread yet.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}

/// Both settings below. Call first thing in `main`, before any thread starts.
pub fn configure() {
    keep_freed_memory();
    one_thread_pool();
}

/// Keeps freed memory mapped for reuse.
fn keep_freed_memory() {
    // SAFETY: setting an option is thread-safe in mimalloc and takes plain integers.
    unsafe { libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, -1) }
}

/// mimalloc's default again (purge freed memory after 10 ms), for `maq serve`: a server idles between
/// requests, and a burst of large frames must not stay resident after it (issue 14: 1.45 GB idle after 16
/// concurrent 60 MiB frames), while its forward passes are few enough that page faults do not matter.
pub fn return_freed_memory() {
    // SAFETY: as in keep_freed_memory.
    unsafe { libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, 10) }
}

/// Leaves the parallel work to rayon's pool (gemm and maq's own CPU kernels) unless the user sets
/// `CANDLE_NUM_THREADS`. candle runs its element-wise ops on a second pool whose workers spin for a while
/// after each op, so with both pools at full size twice as many threads as cores compete. Measured on this
/// 2-core machine, interleaved, medians of 3: the small ACT training step took 313 ms with candle's pool at 1
/// thread against 339 ms at 2 (the spinning worker was 15 % of all CPU samples), inference at 480×640 about
/// the same.
fn one_thread_pool() {
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        // Edition 2021: `set_var` is safe; this runs before any other thread exists.
        std::env::set_var("CANDLE_NUM_THREADS", "1");
    }
}
