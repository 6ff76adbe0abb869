//! f32 products of few rows whose two operands are both contiguous along the depth: `lhs`'s rows and
//! `rhs`'s columns, as when a linear layer or a convolution multiplies its inputs by its weight `(n, k)`
//! read transposed. Each value of the result is then a dot product of two contiguous runs, computed here
//! with nothing packed.
//!
//! gemm (and maq's AVX-512 product) first copies such a weight into panels of adjacent columns, a gather
//! with a stride of `k` values, which few rows do not repay: in ACT's inference at batch 1 and 96×128
//! (layer4's products have 12 rows and a 9 MiB weight, the encoder's linear layers 15), gemm's packing was a
//! third of the samples of `perf record`. Here each block of `C` columns of the weight is read from memory
//! once, against `R` rows of `lhs` at a time that stay in cache, with 16-wide (AVX-512F) or 8-wide (AVX2 and
//! FMA) fused multiply-adds.

use std::arch::x86_64::*;

use rayon::prelude::*;

use super::{Shared, StridedMat};

/// Products with fewer rows than this take the dot products (where [`applies`] holds): packing is what
/// gemm's products of few rows spend most on.
pub const MAX_ROWS: usize = 48;
/// Columns of the result per block: a weight row each, loaded once per step of the depth.
const C: usize = 4;
/// Columns per parallel task, a multiple of `C`.
const COLUMNS_PER_TASK: usize = 8 * C;
/// Products with fewer multiply-adds than this run on the calling thread.
const PARALLEL_MIN_FMAS: usize = 1 << 20;

/// The instruction set the dot products run with, if this CPU has one of theirs.
#[derive(Clone, Copy, PartialEq, Eq, Debug)]
enum Isa {
    Avx512,
    Avx2,
}

fn isa() -> Option<Isa> {
    if super::avx512_enabled() {
        Some(Isa::Avx512)
    } else if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        Some(Isa::Avx2)
    } else {
        None
    }
}

/// Whether the product `(m, n, k)` of `lhs` and `rhs` takes the dot products: few rows, both operands
/// contiguous along the depth, and a CPU with AVX-512F or AVX2 and FMA.
pub fn applies((m, _, k): (usize, usize, usize), lhs: StridedMat, rhs: StridedMat) -> bool {
    m < MAX_ROWS && k > 0 && lhs.col_stride == 1 && rhs.row_stride == 1 && isa().is_some()
}

/// The `(m, n)` product `lhs (m, k) · rhs (k, n)` written to, or (`accumulate`) added to, `dst`, whose rows
/// are `dst_row_stride` values apart; on rayon's pool when `parallel` and large. Each value is one dot
/// product over the whole depth, summed in the same order whatever the thread count.
///
/// # Safety
/// [`applies`] must hold; `lhs` and `rhs` must be readable at every `(row, col)` of their shapes through
/// their strides, and `dst` writable (and readable when `accumulate`) at every `(i, j)`, `i < m`, `j < n`,
/// and not overlap them.
pub unsafe fn gemm(
    (m, n, k): (usize, usize, usize),
    dst: *mut f32,
    dst_row_stride: usize,
    accumulate: bool,
    lhs: StridedMat,
    rhs: StridedMat,
    parallel: bool,
) {
    let isa = isa().expect("dot::applies holds");
    // SAFETY: the caller's contract, and `isa` is this CPU's.
    unsafe { gemm_with(isa, (m, n, k), dst, dst_row_stride, accumulate, lhs, rhs, parallel) }
}

/// [`gemm`] with the given instruction set, which the CPU must have.
#[allow(clippy::too_many_arguments)]
unsafe fn gemm_with(
    isa: Isa,
    (m, n, k): (usize, usize, usize),
    dst: *mut f32,
    dst_row_stride: usize,
    accumulate: bool,
    lhs: StridedMat,
    rhs: StridedMat,
    parallel: bool,
) {
    let shared = Shared { dst, lhs, rhs };
    let columns = |cols: std::ops::Range<usize>| {
        // The whole `Shared` (which is `Sync`), not its raw-pointer fields, is captured.
        #[allow(clippy::redundant_locals)]
        let shared = shared;
        let task = Task { m, k, cols, dst: shared.dst, dst_row_stride, accumulate, lhs: shared.lhs, rhs: shared.rhs };
        // SAFETY: the caller's contract, for the task's columns; `isa` is what this CPU has.
        match isa {
            Isa::Avx512 => unsafe { columns_avx512(task) },
            Isa::Avx2 => unsafe { columns_avx2(task) },
        }
    };
    if parallel && m * n * k >= PARALLEL_MIN_FMAS && n > COLUMNS_PER_TASK && rayon::current_num_threads() > 1 {
        (0..n.div_ceil(COLUMNS_PER_TASK)).into_par_iter().for_each(|t| columns(t * COLUMNS_PER_TASK..((t + 1) * COLUMNS_PER_TASK).min(n)));
    } else {
        columns(0..n);
    }
}

/// Columns `cols` of the result, every row.
struct Task {
    m: usize,
    k: usize,
    cols: std::ops::Range<usize>,
    dst: *mut f32,
    dst_row_stride: usize,
    accumulate: bool,
    lhs: StridedMat,
    rhs: StridedMat,
}

/// The vector operations the blocks are written with.
trait Simd: Copy {
    const LANES: usize;
    /// The most rows per block: `MAX_BLOCK_ROWS · C` accumulators and `C` weight vectors fit the registers.
    const MAX_BLOCK_ROWS: usize;
    unsafe fn zero() -> Self;
    unsafe fn load(p: *const f32) -> Self;
    /// `self + a · b`, fused.
    unsafe fn mul_add(self, a: Self, b: Self) -> Self;
    unsafe fn sum(self) -> f32;
}

#[derive(Clone, Copy)]
struct Avx512(__m512);

impl Simd for Avx512 {
    const LANES: usize = 16;
    // 24 of the 32 registers accumulate, 4 hold the weight.
    const MAX_BLOCK_ROWS: usize = 6;
    #[inline(always)]
    unsafe fn zero() -> Self {
        Self(_mm512_setzero_ps())
    }
    #[inline(always)]
    unsafe fn load(p: *const f32) -> Self {
        Self(unsafe { _mm512_loadu_ps(p) })
    }
    #[inline(always)]
    unsafe fn mul_add(self, a: Self, b: Self) -> Self {
        Self(_mm512_fmadd_ps(a.0, b.0, self.0))
    }
    #[inline(always)]
    unsafe fn sum(self) -> f32 {
        _mm512_reduce_add_ps(self.0)
    }
}

#[derive(Clone, Copy)]
struct Avx2(__m256);

impl Simd for Avx2 {
    const LANES: usize = 8;
    // 8 of the 16 registers accumulate, 4 hold the weight, 1 a row of `lhs`. With 3 rows (12 accumulators)
    // that is 17: the compiler kept one accumulator on the stack, and its store and reload each step of the
    // depth made this loop half as fast.
    const MAX_BLOCK_ROWS: usize = 2;
    #[inline(always)]
    unsafe fn zero() -> Self {
        Self(_mm256_setzero_ps())
    }
    #[inline(always)]
    unsafe fn load(p: *const f32) -> Self {
        Self(unsafe { _mm256_loadu_ps(p) })
    }
    #[inline(always)]
    unsafe fn mul_add(self, a: Self, b: Self) -> Self {
        Self(_mm256_fmadd_ps(a.0, b.0, self.0))
    }
    #[inline(always)]
    unsafe fn sum(self) -> f32 {
        let half = _mm_add_ps(_mm256_castps256_ps128(self.0), _mm256_extractf128_ps(self.0, 1));
        let pairs = _mm_add_ps(half, _mm_movehl_ps(half, half));
        _mm_cvtss_f32(_mm_add_ss(pairs, _mm_shuffle_ps(pairs, pairs, 1)))
    }
}

#[target_feature(enable = "avx512f")]
unsafe fn columns_avx512(task: Task) {
    unsafe { columns::<Avx512>(task) }
}

#[target_feature(enable = "avx2,fma")]
unsafe fn columns_avx2(task: Task) {
    unsafe { columns::<Avx2>(task) }
}

/// The task's columns, `C` at a time (one at a time for the last few), each block of columns against
/// every row, `V::MAX_BLOCK_ROWS` rows at a time.
#[inline(always)]
unsafe fn columns<V: Simd>(task: Task) {
    let mut col = task.cols.start;
    while col < task.cols.end {
        let wide = task.cols.end - col >= C;
        let mut row = 0;
        while row < task.m {
            let rows = (task.m - row).min(V::MAX_BLOCK_ROWS);
            let t = &task;
            // SAFETY: rows `row..row + rows` and the block's columns are within the product.
            unsafe {
                match (rows, wide) {
                    (6, true) => block::<V, 6, C>(t, row, col),
                    (5, true) => block::<V, 5, C>(t, row, col),
                    (4, true) => block::<V, 4, C>(t, row, col),
                    (3, true) => block::<V, 3, C>(t, row, col),
                    (2, true) => block::<V, 2, C>(t, row, col),
                    (_, true) => block::<V, 1, C>(t, row, col),
                    (6, false) => block::<V, 6, 1>(t, row, col),
                    (5, false) => block::<V, 5, 1>(t, row, col),
                    (4, false) => block::<V, 4, 1>(t, row, col),
                    (3, false) => block::<V, 3, 1>(t, row, col),
                    (2, false) => block::<V, 2, 1>(t, row, col),
                    (_, false) => block::<V, 1, 1>(t, row, col),
                }
            }
            row += rows;
        }
        col += if wide { C } else { 1 };
    }
}

/// `R × CB` values of the result from `(row, col)`: `R` rows of `lhs` against `CB` columns of `rhs`, the
/// `R · CB` sums kept in vector registers over the depth, then reduced (with the depth's last `k mod LANES`
/// terms added in scalar).
#[inline(always)]
unsafe fn block<V: Simd, const R: usize, const CB: usize>(task: &Task, row: usize, col: usize) {
    let Task { k, dst, dst_row_stride, accumulate, lhs, rhs, .. } = *task;
    unsafe {
        let a: [*const f32; R] = std::array::from_fn(|r| lhs.ptr.offset((row + r) as isize * lhs.row_stride));
        let w: [*const f32; CB] = std::array::from_fn(|c| rhs.ptr.offset((col + c) as isize * rhs.col_stride));
        let mut acc = [[V::zero(); CB]; R];
        let whole = k / V::LANES * V::LANES;
        let mut p = 0;
        while p < whole {
            let mut wv = [V::zero(); CB];
            for c in 0..CB {
                wv[c] = V::load(w[c].add(p));
            }
            for r in 0..R {
                let x = V::load(a[r].add(p));
                for c in 0..CB {
                    acc[r][c] = acc[r][c].mul_add(x, wv[c]);
                }
            }
            p += V::LANES;
        }
        for r in 0..R {
            for c in 0..CB {
                let mut sum = acc[r][c].sum();
                for q in whole..k {
                    sum += *a[r].add(q) * *w[c].add(q);
                }
                let out = dst.add((row + r) * dst_row_stride + col + c);
                *out = if accumulate { *out + sum } else { sum };
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Each instruction set this CPU has (not only the one [`gemm`] picks), or none with the reason printed.
    fn isas_here() -> Vec<Isa> {
        let mut isas = Vec::new();
        if super::super::avx512::available() {
            isas.push(Isa::Avx512);
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            isas.push(Isa::Avx2);
        }
        if isas.is_empty() {
            eprintln!("skipped: this CPU has neither AVX-512F nor AVX2 with FMA");
        }
        isas
    }

    /// Every block shape and edge (rows 1–47 around the block heights, columns around `C` and a task's
    /// width, depths around the vector width), written and accumulated, serial and parallel (13 × 75 × 1100
    /// is large enough to be split), strided rows in `lhs` and `dst`: equal to an f64 triple loop, and
    /// nothing outside the result written, for each instruction set this CPU has.
    #[test]
    fn products_match_the_triple_loop() {
        let value = |i: usize| ((i * 7919) % 1000) as f32 / 500.0 - 1.0;
        for isa in isas_here() {
            for (m, n, k) in [
                (1, 1, 1),
                (1, 5, 7),
                (2, 4, 16),
                (3, 9, 17),
                (5, 33, 31),
                (6, 4, 64),
                (7, 37, 100),
                (12, 70, 4608 / 8),
                (13, 64, 15),
                (13, 75, 1100),
                (47, 41, 129),
            ] {
                for (accumulate, parallel) in [(false, false), (true, false), (false, true), (true, true)] {
                    let case = format!("{isa:?} {m}×{n}×{k} accumulate={accumulate} parallel={parallel}");
                    // `lhs` rows padded to k + 3 values; the weight `(n, k)` read transposed as `rhs`.
                    let (lhs_stride, dst_stride) = (k + 3, n + 2);
                    let lhs: Vec<f32> = (0..m * lhs_stride).map(value).collect();
                    let weight: Vec<f32> = (0..n * k).map(|i| value(i + 17)).collect();
                    let mut dst: Vec<f32> = (0..m * dst_stride).map(|i| value(i + 5)).collect();
                    let before = dst.clone();
                    let lhs_m = StridedMat { ptr: lhs.as_ptr(), row_stride: lhs_stride as isize, col_stride: 1 };
                    let rhs_m = StridedMat { ptr: weight.as_ptr(), row_stride: 1, col_stride: k as isize };
                    // SAFETY: the buffers hold every index the strides reach; the CPU has `isa`.
                    unsafe { gemm_with(isa, (m, n, k), dst.as_mut_ptr(), dst_stride, accumulate, lhs_m, rhs_m, parallel) };
                    for i in 0..m {
                        for j in 0..dst_stride {
                            let got = dst[i * dst_stride + j];
                            if j >= n {
                                assert_eq!(got, before[i * dst_stride + j], "{case}: ({i}, {j}) outside the result was written");
                                continue;
                            }
                            let exact: f64 = (0..k).map(|q| lhs[i * lhs_stride + q] as f64 * weight[j * k + q] as f64).sum::<f64>()
                                + if accumulate { before[i * dst_stride + j] as f64 } else { 0.0 };
                            let scale: f64 =
                                (0..k).map(|q| (lhs[i * lhs_stride + q] as f64 * weight[j * k + q] as f64).abs()).sum::<f64>() + 1.0;
                            assert!((got as f64 - exact).abs() <= 1e-5 * scale, "{case}: ({i}, {j}) = {got}, expected {exact}");
                        }
                    }
                }
            }
        }
    }

    /// The same values whatever the thread count: each is one dot product, summed in one order.
    #[test]
    fn parallel_products_equal_serial_ones_bit_for_bit() {
        let (m, n, k) = (12, 512, 1024);
        let lhs: Vec<f32> = (0..m * k).map(|i| (i % 97) as f32 / 97.0 - 0.5).collect();
        let weight: Vec<f32> = (0..n * k).map(|i| (i % 89) as f32 / 89.0 - 0.5).collect();
        let lhs_m = StridedMat { ptr: lhs.as_ptr(), row_stride: k as isize, col_stride: 1 };
        let rhs_m = StridedMat { ptr: weight.as_ptr(), row_stride: 1, col_stride: k as isize };
        for isa in isas_here() {
            let run = |parallel: bool| {
                let mut dst = vec![0f32; m * n];
                // SAFETY: the buffers hold the whole product; the CPU has `isa`.
                unsafe { gemm_with(isa, (m, n, k), dst.as_mut_ptr(), n, false, lhs_m, rhs_m, parallel) };
                dst
            };
            assert_eq!(run(false), run(true), "{isa:?}");
        }
    }
}
