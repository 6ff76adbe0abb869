//! Access to the values of contiguous f32 CPU storage, and the matrix product with a weight as stored, for
//! the custom ops (candle's `CustomOp*` / `InplaceOp*` CPU kernels) of `maq` and its adapters.

use std::mem::MaybeUninit;

use candle_core::{CpuStorage, Layout, Result, Storage};
use rayon::prelude::*;

/// Below this many values a kernel runs on the calling thread: handing work to rayon's pool from outside it
/// costs a thread wake-up (tens of µs), more than a small pass takes, and a small model makes hundreds of
/// such passes per step.
pub const PARALLEL_MIN: usize = 1 << 15;

/// Whether a pass over `len` values is worth rayon's pool.
pub fn worth_parallel(len: usize) -> bool {
    len >= PARALLEL_MIN && rayon::current_num_threads() > 1
}

/// `f(i, chunk)` for the `chunk_len`-sized chunks of `out` in order of `i` (the last may be shorter), in
/// parallel when `out` is large ([`worth_parallel`]).
pub fn for_each_chunk_mut(out: &mut [f32], chunk_len: usize, f: impl Fn(usize, &mut [f32]) + Sync + Send) {
    let chunk_len = chunk_len.max(1);
    if worth_parallel(out.len()) {
        out.par_chunks_mut(chunk_len).enumerate().for_each(|(i, c)| f(i, c));
    } else {
        out.chunks_mut(chunk_len).enumerate().for_each(|(i, c)| f(i, c));
    }
}

/// A new buffer of `len` values written chunk by chunk by `f(i, chunk)`, as [`for_each_chunk_mut`] writes
/// one. Each chunk reaches `f` zeroed, by the task that then writes it while it is in that core's cache:
/// zeroing the whole buffer first (`vec![0.0; len]`) is a memset on the calling thread while the other
/// cores wait, ~1 % of an ACT training step's samples at 480×640 before this.
pub fn vec_by_chunks(len: usize, chunk_len: usize, f: impl Fn(usize, &mut [f32]) + Sync + Send) -> Vec<f32> {
    let mut out = Vec::with_capacity(len);
    let write = |i: usize, chunk: &mut [MaybeUninit<f32>]| {
        chunk.fill(MaybeUninit::new(0.0));
        // SAFETY: every element was initialized on the line above, and `MaybeUninit<f32>` has `f32`'s layout.
        f(i, unsafe { &mut *(chunk as *mut [MaybeUninit<f32>] as *mut [f32]) })
    };
    let spare = &mut out.spare_capacity_mut()[..len];
    let chunk_len = chunk_len.max(1);
    if worth_parallel(len) {
        spare.par_chunks_mut(chunk_len).enumerate().for_each(|(i, c)| write(i, c));
    } else {
        spare.chunks_mut(chunk_len).enumerate().for_each(|(i, c)| write(i, c));
    }
    // SAFETY: the chunks cover the first `len` values, and `write` initialized each of them.
    unsafe { out.set_len(len) };
    out
}

/// The values of a contiguous f32 tensor's CPU storage; `op` names the kernel in the error.
pub fn f32_values<'a>(storage: &'a CpuStorage, layout: &Layout, op: &str) -> Result<&'a [f32]> {
    match (storage, layout.contiguous_offsets()) {
        (CpuStorage::F32(data), Some((start, end))) => Ok(&data[start..end]),
        (CpuStorage::F32(_), None) => candle_core::bail!("{op}: the input must be contiguous"),
        _ => candle_core::bail!("{op}: only f32 is supported"),
    }
}

/// [`f32_values`] of a tensor's storage (from `Tensor::storage_and_layout`), for a kernel that reads tensors
/// besides its op arguments (e.g. in a custom op's backward); an error unless it is on the CPU.
pub fn storage_f32_values<'a>(storage: &'a Storage, layout: &Layout, op: &str) -> Result<&'a [f32]> {
    match storage {
        Storage::Cpu(storage) => f32_values(storage, layout, op),
        _ => candle_core::bail!("{op}: the tensor is not on the CPU"),
    }
}

/// [`f32_values`], writable (for in-place ops).
pub fn f32_values_mut<'a>(storage: &'a mut CpuStorage, layout: &Layout, op: &str) -> Result<&'a mut [f32]> {
    match (storage, layout.contiguous_offsets()) {
        (CpuStorage::F32(data), Some((start, end))) => Ok(&mut data[start..end]),
        (CpuStorage::F32(_), None) => candle_core::bail!("{op}: the input must be contiguous"),
        _ => candle_core::bail!("{op}: only f32 is supported"),
    }
}

/// Appends `(m, n) = lhs (m, k) · rhsᵀ` to `dst`, where `rhs` is `(n, k)` row-major: a convolution's or a
/// linear layer's product with the weight as stored (PyTorch's `(out, in)`). The appended rows are fully
/// written (gemm with `read_dst = false`).
pub fn matmul_weight_t(dst: &mut Vec<f32>, lhs: &[f32], rhs: &[f32], m: usize, n: usize, k: usize) -> Result<()> {
    if lhs.len() != m * k || rhs.len() != n * k {
        candle_core::bail!("matmul: {} and {} values for ({m}, {k})·({n}, {k})ᵀ", lhs.len(), rhs.len())
    }
    dst.reserve(m * n);
    let start = dst.len();
    let threads = rayon::current_num_threads();
    let parallelism = if threads > 1 { gemm::Parallelism::Rayon(threads) } else { gemm::Parallelism::None };
    // SAFETY: the pointers cover (m, k), (n, k) and (m, n) row-major buffers (checked above, and `dst` has
    // room for m·n more); with `read_dst = false` gemm only writes those m·n entries, every one of them,
    // before `set_len`.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr().add(start),
            1,
            n as isize,
            false,
            lhs.as_ptr(),
            1,
            k as isize,
            rhs.as_ptr(),
            k as isize,
            1,
            0.0,
            1.0,
            false,
            false,
            false,
            parallelism,
        );
        dst.set_len(start + m * n);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every chunk reaches `f` zeroed, with its index, the last one shorter: on the calling thread for a
    /// small buffer and in a pool of two threads for a large one.
    #[test]
    fn vec_by_chunks_hands_out_zeroed_chunks_in_order() {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
        for len in [0, 1, 999, 3 * PARALLEL_MIN + 5] {
            let chunk = 1000;
            let out = pool.install(|| {
                vec_by_chunks(len, chunk, |i, dst| {
                    assert!(dst.len() == chunk || (i + 1) * chunk >= len, "chunk {i} of {len} has {} values", dst.len());
                    for (j, v) in dst.iter_mut().enumerate() {
                        *v += (i * chunk + j) as f32; // `+=`: the chunk must arrive zeroed
                    }
                })
            });
            assert_eq!(out.len(), len);
            assert!(out.iter().enumerate().all(|(k, &v)| v == k as f32), "len {len}");
        }
    }
}
