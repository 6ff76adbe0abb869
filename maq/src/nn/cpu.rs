//! Access to the values of contiguous f32 CPU storage, chunked parallel passes and new buffers, and matrix
//! products into slices (maq's AVX-512 kernel, `avx512`, its dot products for few rows, `dot`, or gemm's),
//! for the custom ops (candle's `CustomOp*` / `InplaceOp*` CPU kernels) of `maq` and its adapters; and
//! [`on_pool`], which runs the passes that call those kernels on rayon's pool.

use std::mem::MaybeUninit;

use candle_core::{CpuStorage, Layout, Result, Storage};
use rayon::prelude::*;

/// Below this many values a kernel runs on the calling thread: handing work to another thread can cost a
/// wake-up (tens of µs), more than a small pass takes, and a small model makes hundreds of such passes per
/// step. With the passes on the pool ([`on_pool`]), 1 << 13 was no faster for ACT's small training step or
/// inference (six alternated pairs each, within ±7 %).
pub const PARALLEL_MIN: usize = 1 << 15;

/// About this many values per parallel task in an element-wise pass (a chunk for [`vec_by_chunks`] /
/// [`for_each_chunk_mut`]).
pub const VALUES_PER_TASK: usize = 1 << 14;

/// Whether a pass over `len` values is worth rayon's pool.
pub fn worth_parallel(len: usize) -> bool {
    len >= PARALLEL_MIN && rayon::current_num_threads() > 1
}

/// `f()` run on a worker thread of rayon's global pool when `device` is the CPU; directly where it is
/// not, where this thread is a worker already, or where the pool has one thread.
///
/// For whole passes (a training step's forward and backward, an inference pass), not single kernels. A
/// parallel kernel called from a thread outside the pool hands its job over and sleeps until the pool
/// has done it, two context switches per kernel, and a training step of ACT runs thousands of kernels.
/// Called on a worker, a kernel's first half runs on that worker while the others, spinning between
/// jobs, take the rest. `bench_act small train fixed 30 8` at 2 threads: 56–61k context switches → 7k.
/// While `f` waits in a kernel its worker may run other jobs queued in the pool; `f` must not block on
/// a thread that waits for the pool.
pub fn on_pool<R: Send>(device: &candle_core::Device, f: impl FnOnce() -> R + Send) -> R {
    if !device.is_cpu() || rayon::current_thread_index().is_some() || rayon::current_num_threads() < 2 {
        return f();
    }
    rayon::scope(|_| f())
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
    let write = |i: usize, chunk: &mut [MaybeUninit<f32>]| {
        chunk.fill(MaybeUninit::new(0.0));
        // SAFETY: every element was initialized on the line above, and `MaybeUninit<f32>` has `f32`'s layout.
        f(i, unsafe { &mut *(chunk as *mut [MaybeUninit<f32>] as *mut [f32]) })
    };
    // SAFETY: `write` initializes every value of its chunk.
    unsafe { vec_by_chunks_uninit(len, chunk_len, write) }
}

/// [`vec_by_chunks`] for a kernel that writes every value of its chunk, which then reaches `f` as it was
/// allocated: zero-filling it first is a whole extra write pass over the buffer (memset took 22 % of the samples
/// of a benchmark of the Winograd map transforms at ResNet18's 480×640 layer shapes, perf).
///
/// # Safety
/// `f(i, chunk)` must write every value of `chunk`.
pub unsafe fn vec_by_chunks_uninit(len: usize, chunk_len: usize, f: impl Fn(usize, &mut [MaybeUninit<f32>]) + Sync + Send) -> Vec<f32> {
    let mut out = Vec::with_capacity(len);
    let spare = &mut out.spare_capacity_mut()[..len];
    let chunk_len = chunk_len.max(1);
    if worth_parallel(len) {
        spare.par_chunks_mut(chunk_len).enumerate().for_each(|(i, c)| f(i, c));
    } else {
        spare.chunks_mut(chunk_len).enumerate().for_each(|(i, c)| f(i, c));
    }
    // SAFETY: the chunks cover the first `len` values, and the caller's `f` wrote each of them.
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

/// A matrix read from a slice through a row and a column stride: a row-major matrix, or its transpose
/// (the same values, strides swapped), for [`matmul_append`] / [`matmul_add`].
#[derive(Debug, Clone, Copy)]
pub struct MatRef<'a> {
    data: &'a [f32],
    rows: usize,
    cols: usize,
    row_stride: usize,
    col_stride: usize,
}

impl<'a> MatRef<'a> {
    /// The row-major `(rows, cols)` matrix `data`; an error unless it has exactly that many values.
    pub fn row_major(data: &'a [f32], rows: usize, cols: usize) -> Result<Self> {
        if data.len() != rows * cols {
            candle_core::bail!("matmul: {} values for a ({rows}, {cols}) matrix", data.len())
        }
        Ok(Self { data, rows, cols, row_stride: cols, col_stride: 1 })
    }

    /// The transpose, reading the same values.
    pub fn t(self) -> Self {
        Self { rows: self.cols, cols: self.rows, row_stride: self.col_stride, col_stride: self.row_stride, ..self }
    }
}

/// A matrix read through a base pointer and its row and column strides (in values): the raw form of a
/// [`MatRef`], for products whose operands interleave in one buffer (the Winograd convolution's points).
#[derive(Debug, Clone, Copy)]
pub struct StridedMat {
    pub ptr: *const f32,
    pub row_stride: isize,
    pub col_stride: isize,
}

/// The raw pointers of one product that its parallel tasks share (maq's kernels, `avx512` and `dot`): the
/// tasks only read `lhs` and `rhs`, and each writes its own part of `dst`.
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy)]
struct Shared {
    dst: *mut f32,
    lhs: StridedMat,
    rhs: StridedMat,
}
// SAFETY: the kernels' contracts: `lhs` and `rhs` are only read, and the tasks write disjoint parts of `dst`.
#[cfg(target_arch = "x86_64")]
unsafe impl Send for Shared {}
#[cfg(target_arch = "x86_64")]
unsafe impl Sync for Shared {}

impl MatRef<'_> {
    fn strided(&self) -> StridedMat {
        StridedMat { ptr: self.data.as_ptr(), row_stride: self.row_stride as isize, col_stride: self.col_stride as isize }
    }
}

#[cfg(target_arch = "x86_64")]
pub mod avx512;
#[cfg(target_arch = "x86_64")]
pub mod dot;

/// Whether maq's AVX-512 code runs (the products' kernel, [`axpy`]'s 16-wide loop): where the CPU has
/// AVX-512F, unless `MAQ_AVX512=off` (to compare with gemm's AVX2 kernels and the narrower loops in one
/// build). Decided once per process.
pub fn avx512_enabled() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        static ON: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
        *ON.get_or_init(|| avx512::available() && std::env::var("MAQ_AVX512").map_or(true, |v| v != "off"))
    }
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// `dst += a · src`, element by element, on the widest vectors the CPU has (AVX-512F: 16 lanes, AVX2: 8;
/// the build itself targets baseline x86-64, 4 lanes). The same multiplications and additions in every
/// case (no fused multiply-add), so the same results on every CPU. The Winograd kernel transforms are made
/// of it.
pub fn axpy(dst: &mut [f32], a: f32, src: &[f32]) {
    #[cfg(target_arch = "x86_64")]
    {
        if avx512_enabled() {
            // SAFETY: the CPU has AVX-512F.
            return unsafe { axpy_avx512(dst, a, src) };
        }
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2.
            return unsafe { axpy_avx2(dst, a, src) };
        }
    }
    axpy_baseline(dst, a, src)
}

#[inline(always)]
fn axpy_baseline(dst: &mut [f32], a: f32, src: &[f32]) {
    for (d, s) in dst.iter_mut().zip(src) {
        *d += a * s;
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn axpy_avx512(dst: &mut [f32], a: f32, src: &[f32]) {
    axpy_baseline(dst, a, src)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn axpy_avx2(dst: &mut [f32], a: f32, src: &[f32]) {
    axpy_baseline(dst, a, src)
}

/// `L` adjacent f32 values handled as one vector: a pixel's or a Winograd point's values for `L` adjacent
/// channels. Its operations are element-wise loops that compile to one vector instruction each inside a
/// [`LaneKernel`] run by [`run_on_widest_lanes`] with `L` at the CPU's vector width; like [`axpy`], plain
/// multiplications and additions (no fused multiply-add), so every width gives the same values.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Lanes<const L: usize>(pub [f32; L]);

impl<const L: usize> Lanes<L> {
    pub const ZERO: Self = Self([0.0; L]);

    /// The `L` values of `src` from `at`.
    #[inline(always)]
    pub fn load(src: &[f32], at: usize) -> Self {
        Self(src[at..at + L].try_into().expect("L values"))
    }

    /// Writes the `L` values to `dst` from `at`.
    #[inline(always)]
    pub fn store(self, dst: &mut [f32], at: usize) {
        dst[at..at + L].copy_from_slice(&self.0);
    }

    /// [`Self::store`] into a buffer being initialized ([`vec_by_chunks_uninit`]).
    #[inline(always)]
    pub fn write(self, dst: &mut [MaybeUninit<f32>], at: usize) {
        for (d, v) in dst[at..at + L].iter_mut().zip(self.0) {
            d.write(v);
        }
    }

    /// `f` applied lane by lane. Plain loops here: `array::from_fn`'s closures were left uninlined (and
    /// scalar) inside the transforms.
    #[inline(always)]
    fn map(mut self, f: impl Fn(f32) -> f32) -> Self {
        for a in self.0.iter_mut() {
            *a = f(*a);
        }
        self
    }

    /// `f` applied to the lanes of `self` and `rhs` pairwise.
    #[inline(always)]
    fn zip_with(mut self, rhs: Self, f: impl Fn(f32, f32) -> f32) -> Self {
        for (a, b) in self.0.iter_mut().zip(rhs.0) {
            *a = f(*a, b);
        }
        self
    }
}

impl<const L: usize> std::ops::Add for Lanes<L> {
    type Output = Self;
    #[inline(always)]
    fn add(self, rhs: Self) -> Self {
        self.zip_with(rhs, |a, b| a + b)
    }
}

impl<const L: usize> std::ops::Sub for Lanes<L> {
    type Output = Self;
    #[inline(always)]
    fn sub(self, rhs: Self) -> Self {
        self.zip_with(rhs, |a, b| a - b)
    }
}

impl<const L: usize> std::ops::Neg for Lanes<L> {
    type Output = Self;
    #[inline(always)]
    fn neg(self) -> Self {
        self.map(|a| -a)
    }
}

impl<const L: usize> std::ops::Mul<f32> for Lanes<L> {
    type Output = Self;
    #[inline(always)]
    fn mul(self, rhs: f32) -> Self {
        self.map(|a| a * rhs)
    }
}

/// Work written once for vectors of any width `L` ([`Lanes`]), which [`run_on_widest_lanes`] compiles for
/// each vector extension and runs with the CPU's. Mark `run` (and what it calls) `#[inline(always)]`: the
/// extension applies to the code inlined into the dispatching function only.
pub trait LaneKernel {
    fn run<const L: usize>(&mut self);
}

/// `kernel.run::<L>()` with AVX-512F and 16 lanes where [`avx512_enabled`], AVX2 and 8 lanes where the CPU
/// has AVX2, else baseline x86-64 (SSE2) and 4 lanes.
pub fn run_on_widest_lanes(kernel: &mut impl LaneKernel) {
    #[cfg(target_arch = "x86_64")]
    {
        if avx512_enabled() {
            // SAFETY: the CPU has AVX-512F.
            return unsafe { run_avx512(kernel) };
        }
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2.
            return unsafe { run_avx2(kernel) };
        }
    }
    kernel.run::<4>()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn run_avx512(kernel: &mut impl LaneKernel) {
    kernel.run::<16>()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn run_avx2(kernel: &mut impl LaneKernel) {
    kernel.run::<8>()
}

/// The `(m, n)` product `lhs (m, k) · rhs (k, n)` written to, or (`accumulate`) added to, `dst`, whose rows
/// are `dst_row_stride` values apart and whose columns are adjacent; on rayon's pool when `parallel` (and
/// the product is large enough to gain from it). maq's dot products ([`dot`]) where the product has few
/// rows and both operands are contiguous along the depth (a weight read transposed); else maq's AVX-512
/// kernel where [`avx512_enabled`] and the product has enough rows to repay packing `rhs`; else gemm's
/// (AVX2 / FMA or baseline, chosen by gemm at run time).
///
/// # Safety
/// `lhs` and `rhs` must be readable at every `(row, col)` of their shapes through their strides, and `dst`
/// writable (and readable when `accumulate`) at every `(i, j)`, `i < m`, `j < n`, and not overlap them.
pub unsafe fn gemm_strided(
    (m, n, k): (usize, usize, usize),
    dst: *mut f32,
    dst_row_stride: usize,
    accumulate: bool,
    lhs: StridedMat,
    rhs: StridedMat,
    parallel: bool,
) {
    #[cfg(target_arch = "x86_64")]
    if dot::applies((m, n, k), lhs, rhs) {
        // SAFETY: the caller's contract, and `applies` holds.
        return unsafe { dot::gemm((m, n, k), dst, dst_row_stride, accumulate, lhs, rhs, parallel) };
    }
    #[cfg(target_arch = "x86_64")]
    if m >= avx512::MIN_ROWS && avx512_enabled() {
        // SAFETY: the caller's contract, and AVX-512F is present.
        return unsafe { avx512::gemm((m, n, k), dst, dst_row_stride, accumulate, lhs, rhs, parallel) };
    }
    if k == 0 {
        // An empty sum, which gemm would leave unwritten.
        if !accumulate {
            unsafe { zero_rows(dst, m, n, dst_row_stride) };
        }
        return;
    }
    let threads = rayon::current_num_threads();
    let parallelism = if parallel && threads > 1 { gemm::Parallelism::Rayon(threads) } else { gemm::Parallelism::None };
    // dst ← α·dst + β·lhs·rhs, with α read only when `accumulate` (gemm's `read_dst`).
    let alpha = if accumulate { 1.0 } else { 0.0 };
    // SAFETY: the caller's contract.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst,
            1,
            dst_row_stride as isize,
            accumulate,
            lhs.ptr,
            lhs.col_stride,
            lhs.row_stride,
            rhs.ptr,
            rhs.col_stride,
            rhs.row_stride,
            alpha,
            1.0,
            false,
            false,
            false,
            parallelism,
        )
    }
}

/// Zeroes the first `n` values of each of `m` rows `row_stride` values apart: an empty sum's product.
///
/// SAFETY: `dst` must be writable at those values.
unsafe fn zero_rows(dst: *mut f32, m: usize, n: usize, row_stride: usize) {
    for i in 0..m {
        unsafe { std::ptr::write_bytes(dst.add(i * row_stride), 0, n) };
    }
}

/// `lhs · rhs` written to (`accumulate`: added to) the row-major `(lhs.rows, rhs.cols)` buffer at `dst`, on
/// rayon's pool.
///
/// SAFETY: `dst` must be valid for writes of `lhs.rows · rhs.cols` values, and for reads when `accumulate`;
/// `lhs.cols == rhs.rows`. Every operand index is in bounds because a [`MatRef`] is a whole row-major
/// matrix or its transpose.
unsafe fn gemm_into(dst: *mut f32, lhs: MatRef, rhs: MatRef, accumulate: bool) {
    unsafe { gemm_strided((lhs.rows, rhs.cols, lhs.cols), dst, rhs.cols, accumulate, lhs.strided(), rhs.strided(), true) }
}

fn check_inner(lhs: &MatRef, rhs: &MatRef) -> Result<()> {
    if lhs.cols != rhs.rows {
        candle_core::bail!("matmul: ({}, {})·({}, {})", lhs.rows, lhs.cols, rhs.rows, rhs.cols)
    }
    Ok(())
}

/// Appends the row-major `(lhs.rows, rhs.cols)` product `lhs · rhs` to `dst`. The new values are written
/// once, never zero-filled first.
pub fn matmul_append(dst: &mut Vec<f32>, lhs: MatRef, rhs: MatRef) -> Result<()> {
    check_inner(&lhs, &rhs)?;
    let len = lhs.rows * rhs.cols;
    dst.reserve(len);
    let start = dst.len();
    // SAFETY: `dst` has room for `len` more values; with `accumulate = false` the product writes each of
    // them and reads none, before `set_len`.
    unsafe {
        gemm_into(dst.as_mut_ptr().add(start), lhs, rhs, false);
        dst.set_len(start + len);
    }
    Ok(())
}

/// `dst += lhs · rhs` for a row-major `(lhs.rows, rhs.cols)` `dst`: a sum of products over chunks of rows
/// without a buffer for each product.
pub fn matmul_add(dst: &mut [f32], lhs: MatRef, rhs: MatRef) -> Result<()> {
    check_inner(&lhs, &rhs)?;
    if dst.len() != lhs.rows * rhs.cols {
        candle_core::bail!("matmul: {} values to add a ({}, {}) product to", dst.len(), lhs.rows, rhs.cols)
    }
    // SAFETY: `dst` holds exactly the product's values, initialized, read and written in place.
    unsafe { gemm_into(dst.as_mut_ptr(), lhs, rhs, true) };
    Ok(())
}

/// Appends `(m, n) = lhs (m, k) · rhsᵀ` to `dst`, where `rhs` is `(n, k)` row-major: a convolution's or a
/// linear layer's product with the weight as stored (PyTorch's `(out, in)`).
pub fn matmul_weight_t(dst: &mut Vec<f32>, lhs: &[f32], rhs: &[f32], m: usize, n: usize, k: usize) -> Result<()> {
    matmul_append(dst, MatRef::row_major(lhs, m, k)?, MatRef::row_major(rhs, n, k)?.t())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A pass moves to a worker of the global pool where the pool has two threads or more (and a nested
    /// call stays on that worker), and stays on the calling thread where it has one.
    #[test]
    fn on_pool_runs_a_pass_on_one_worker() {
        let cpu = candle_core::Device::Cpu;
        assert_eq!(rayon::current_thread_index(), None, "the test itself runs outside the pool");
        let (outer, inner) = on_pool(&cpu, || (rayon::current_thread_index(), on_pool(&cpu, rayon::current_thread_index)));
        assert_eq!(outer.is_some(), rayon::current_num_threads() > 1);
        assert_eq!(outer, inner);
    }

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

    /// Row-major and transposed operands, appended and then accumulated, against the triple loop (small
    /// integers, so every sum is exact).
    #[test]
    fn strided_products_match_the_triple_loop() -> Result<()> {
        let values = |n: usize, seed: usize| (0..n).map(|i| ((i * 7 + seed * 13) % 11) as f32 - 5.0).collect::<Vec<f32>>();
        let (m, k, n) = (5, 7, 3);
        let (a, a_t, b, b_t) = (values(m * k, 1), values(k * m, 2), values(k * n, 3), values(n * k, 4));
        // (operand, its (row, col) entry) for the row-major (m, k) `a`, and `a_t` stored as (k, m) and read transposed.
        type Entry<'a> = Box<dyn Fn(usize, usize) -> f32 + 'a>;
        let lhs_cases: [(MatRef, Entry); 2] = [
            (MatRef::row_major(&a, m, k)?, Box::new(|i, l| a[i * k + l])),
            (MatRef::row_major(&a_t, k, m)?.t(), Box::new(|i, l| a_t[l * m + i])),
        ];
        let rhs_cases: [(MatRef, Entry); 2] = [
            (MatRef::row_major(&b, k, n)?, Box::new(|l, j| b[l * n + j])),
            (MatRef::row_major(&b_t, n, k)?.t(), Box::new(|l, j| b_t[j * k + l])),
        ];
        for (lhs, x) in &lhs_cases {
            for (rhs, y) in &rhs_cases {
                let expected: Vec<f32> = (0..m * n).map(|ij| (0..k).map(|l| x(ij / n, l) * y(l, ij % n)).sum()).collect();
                let mut out = vec![1.5];
                matmul_append(&mut out, *lhs, *rhs)?;
                assert_eq!(out[0], 1.5, "the values before are kept");
                assert_eq!(out[1..], expected[..]);
                matmul_add(&mut out[1..], *lhs, *rhs)?;
                assert!(out[1..].iter().zip(&expected).all(|(o, e)| *o == 2.0 * e));
            }
        }
        assert!(matmul_append(&mut Vec::new(), lhs_cases[0].0, lhs_cases[0].0).is_err(), "(5, 7)·(5, 7)");
        assert!(matmul_add(&mut [0.0; 3], lhs_cases[0].0, rhs_cases[0].0).is_err(), "3 values for (5, 3)");
        Ok(())
    }
}
