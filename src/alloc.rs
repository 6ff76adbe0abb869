//! The process allocator. candle allocates every op's output; glibc's malloc hands large blocks back to the
//! kernel and mimalloc by default purges freed memory after 10 ms, so each pass page-faults its
//! activations back in (measured on an ACT training step: 57k page faults and 12.3 s CPU with the default,
//! 0.9k and 8.9 s without purging). So: mimalloc, never purging.

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// `mi_option_purge_delay` (15 in mimalloc v2 and v3 as bundled by libmimalloc-sys 0.1.49); the bindings do
/// not name it, but it directly precedes `mi_option_use_numa_nodes`, which they do.
const MI_OPTION_PURGE_DELAY: libmimalloc_sys::mi_option_t = libmimalloc_sys::mi_option_use_numa_nodes - 1;
const _: () = assert!(libmimalloc_sys::mi_option_use_numa_nodes == 16);

/// Keeps freed memory mapped for reuse. Call first thing in `main`.
pub fn keep_freed_memory() {
    // SAFETY: setting an option is thread-safe in mimalloc and takes plain integers.
    unsafe { libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, -1) }
}
