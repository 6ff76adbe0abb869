//! f32 matrix products with AVX-512's 16-wide FMAs, for the CPUs that have them.
//!
//! gemm (candle's matmul, which [`super::gemm_strided`] calls otherwise) picks one instruction set per
//! process and keeps its AVX-512 kernels behind a build feature whose packing made ACT's small products 2.5×
//! slower (docs/speed-log.md, issue 16), so on an AVX-512 machine maq's products ran 8-wide. This is a small product
//! of its own, chosen at run time (`available`): `rhs` is packed into panels of `NR` columns (zero-padded); `lhs` is read in
//! place through its strides, `MR` rows at a time, one broadcast per value (no packing: at ACT's shapes `n`
//! is often 64, too few columns to repay a copy of `lhs`); each `MR × NR` block of the result stays in 24 of
//! the 32 vector registers over a panel's whole depth.

use rayon::prelude::*;
use std::arch::x86_64::*;
use std::mem::MaybeUninit;

use super::{Shared, StridedMat};

/// Rows of the result per microkernel call, one broadcast of `lhs` each per step.
const MR: usize = 12;
/// Columns per microkernel call: two 16-wide registers.
const NR: usize = 32;
/// Depth of a packed panel of `rhs`: `KC × NR` values (32 KiB) stay in L1 beside the `MR` rows of `lhs`.
const KC: usize = 256;
/// Products with fewer rows go to the dot products ([`super::dot`], for a weight read transposed) or to
/// gemm: `rhs` is packed whole for every product, which a few rows do not repay. One thread on the AVX-512
/// Xeon of docs/speed-log.md, against gemm's AVX2 kernels (`cargo run --release -p maq --example product_bench`):
/// 1.3–1.6× gemm's speed at ACT's shapes, 1.2× at 48 rows, level at 24, slower below. On the Zen 5 EPYC the
/// sweep is faster than gemm down to 8 rows, but its `rhs` is 256 KiB, packed again and again from cache;
/// with 8 here (before `dot` existed), small inference at batch 1, whose layer4 products have 12 rows and
/// pack a 9 MiB weight each, took 1.31× the time (median of 8 alternated pairs, `bench_act small infer fixed
/// 120 1`).
pub const MIN_ROWS: usize = 48;
/// Products with fewer multiply-adds than this (per round, below) run on the calling thread.
const PARALLEL_MIN_FMAS: usize = 1 << 20;
/// The depth is taken in rounds of whole `KC` blocks whose packed panels fit in this many values (4 MiB; at
/// least one `KC` block): each round packs in one pass of the thread pool and multiplies in another. A
/// round per `KC` block was 36 of those passes for one layer4 convolution of ACT's small geometry (`k` =
/// 4608). Small in the tests, so that their shapes take several rounds.
const PACKED_PER_ROUND: usize = if cfg!(test) { 1 << 14 } else { 1 << 20 };

/// Whether this CPU runs AVX-512 Foundation instructions (checked once, then cached by std).
pub fn available() -> bool {
    std::arch::is_x86_feature_detected!("avx512f")
}

/// The `(m, n)` product `lhs (m, k) · rhs (k, n)` written to, or (`accumulate`) added to, `dst`, whose rows
/// are `dst_row_stride` values apart and whose columns are adjacent; on rayon's pool when `parallel` and
/// large.
///
/// # Safety
/// AVX-512F must be [`available`]; `lhs` and `rhs` must be readable at every `(row, col)` of their shapes
/// through their strides, and `dst` writable (and readable when `accumulate`) at every `(i, j)`, `i < m`,
/// `j < n`, and not overlap them.
pub unsafe fn gemm(
    (m, n, k): (usize, usize, usize),
    dst: *mut f32,
    dst_row_stride: usize,
    accumulate: bool,
    lhs: StridedMat,
    rhs: StridedMat,
    parallel: bool,
) {
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            super::zero_rows(dst, m, n, dst_row_stride);
        }
        return;
    }
    let (panels, row_blocks) = (n.div_ceil(NR), m.div_ceil(MR));
    let parallel = parallel && rayon::current_num_threads() > 1;
    let round = (PACKED_PER_ROUND / (panels * NR) / KC * KC).max(KC);
    // Not zero-filled: each round's panels are written whole (padding included) before they are read.
    let mut packed: Vec<f32> = Vec::with_capacity(panels * NR * round.min(k));
    let shared = Shared { dst, lhs, rhs };
    for start in (0..k).step_by(round) {
        let depth_here = round.min(k - start);
        // The round's packed panels, block by `KC` block of depth: block `s` (depth `start + s·KC`) of
        // panel `p` starts at `(s·KC·panels + p·kc)·NR`, `kc` its depth.
        let mut panel_slices = Vec::with_capacity(depth_here.div_ceil(KC) * panels);
        let mut rest = &mut packed.spare_capacity_mut()[..panels * NR * depth_here];
        for depth in (start..start + depth_here).step_by(KC) {
            let kc = KC.min(k - depth);
            let (this, next) = rest.split_at_mut(panels * kc * NR);
            panel_slices.extend(this.chunks_mut(kc * NR).enumerate().map(|(panel, out)| (depth, panel, out)));
            rest = next;
        }
        let pack = |(depth, panel, out): (usize, usize, &mut [MaybeUninit<f32>])| {
            // The whole `Shared` (which is `Sync`), not its raw-pointer fields, is captured.
            #[allow(clippy::redundant_locals)]
            let shared = shared;
            pack_panel(shared.rhs, depth, panel * NR, NR.min(n - panel * NR), out)
        };
        if parallel && super::worth_parallel(panels * NR * depth_here) {
            panel_slices.into_par_iter().for_each(pack);
        } else {
            panel_slices.into_iter().for_each(pack);
        }
        // SAFETY: `pack_panel` wrote every value of the round's panels, which is all that is read below.
        let packed = std::slice::from_raw_parts(packed.as_ptr(), panels * NR * depth_here);
        // One `MR × NR` block of the result over one `KC` block of depth (`sub` of this round).
        let tile = |block: usize, panel: usize, sub: usize| {
            // The whole `Shared` (which is `Sync`), not its raw-pointer fields, is captured.
            #[allow(clippy::redundant_locals)]
            let shared = shared;
            let depth = start + sub * KC;
            let kc = KC.min(k - depth);
            let (row, col) = (block * MR, panel * NR);
            let a = shared.lhs.ptr.offset(row as isize * shared.lhs.row_stride + depth as isize * shared.lhs.col_stride);
            let b = packed.as_ptr().add((sub * KC * panels + panel * kc) * NR);
            let c = shared.dst.add(row * dst_row_stride + col);
            let load = accumulate || depth > 0;
            let args = (kc, a, shared.lhs.row_stride, shared.lhs.col_stride, b, c, dst_row_stride, NR.min(n - col), load);
            match MR.min(m - row) {
                12 => kernel::<12>(args),
                11 => kernel::<11>(args),
                10 => kernel::<10>(args),
                9 => kernel::<9>(args),
                8 => kernel::<8>(args),
                7 => kernel::<7>(args),
                6 => kernel::<6>(args),
                5 => kernel::<5>(args),
                4 => kernel::<4>(args),
                3 => kernel::<3>(args),
                2 => kernel::<2>(args),
                _ => kernel::<1>(args),
            }
        };
        let subs = depth_here.div_ceil(KC);
        // Row blocks `blocks` over the round: a `KC` block of every panel (`KC · n` values) stays in L2 over
        // the blocks, the `MR` rows of `lhs` in L1 over the panels.
        let rows = |blocks: std::ops::Range<usize>| {
            (0..subs).for_each(|sub| blocks.clone().for_each(|block| (0..panels).for_each(|panel| tile(block, panel, sub))))
        };
        // In parallel over the longer of the two axes: rows for most products (a few contiguous ranges of
        // row blocks per thread), columns for the weight gradients (few output channels, a long sum over
        // pixels), where a packed panel stays in L1 over a `KC` block while the rows of `lhs` stream.
        if !parallel || m * n * depth_here < PARALLEL_MIN_FMAS {
            rows(0..row_blocks);
        } else if row_blocks >= panels {
            let per_task = row_blocks.div_ceil(2 * rayon::current_num_threads());
            (0..row_blocks.div_ceil(per_task)).into_par_iter().for_each(|t| rows(t * per_task..((t + 1) * per_task).min(row_blocks)));
        } else {
            (0..panels)
                .into_par_iter()
                .for_each(|panel| (0..subs).for_each(|sub| (0..row_blocks).for_each(|block| tile(block, panel, sub))));
        }
    }
}

/// Columns `col..col + cols` of rows `depth..depth + kc` of `rhs` as one panel: `kc` rows of `NR`
/// contiguous values, the columns past `cols` zero.
///
/// SAFETY: those entries of `rhs` must be readable; `out` holds `kc · NR` values.
unsafe fn pack_panel(rhs: StridedMat, depth: usize, col: usize, cols: usize, out: &mut [MaybeUninit<f32>]) {
    let kc = out.len() / NR;
    let from = rhs.ptr.offset(depth as isize * rhs.row_stride + col as isize * rhs.col_stride);
    let to = out.as_mut_ptr() as *mut f32;
    if rhs.col_stride == 1 {
        for p in 0..kc {
            std::ptr::copy_nonoverlapping(from.offset(p as isize * rhs.row_stride), to.add(p * NR), cols);
        }
    } else {
        for p in 0..kc {
            let row = from.offset(p as isize * rhs.row_stride);
            for j in 0..cols {
                *to.add(p * NR + j) = *row.offset(j as isize * rhs.col_stride);
            }
        }
    }
    if cols < NR {
        for p in 0..kc {
            std::ptr::write_bytes(to.add(p * NR + cols), 0, NR - cols);
        }
    }
}

type KernelArgs = (usize, *const f32, isize, isize, *const f32, *mut f32, usize, usize, bool);

/// `R` rows × up to `NR` columns of the result over depth `kc`: `a` is `lhs` at the block's first row and
/// depth (row / column strides `ars`, `acs`), `b` a packed panel, `c` the result's block (row stride
/// `crs`), `cols` its columns; `load` adds the values already in `c`.
#[target_feature(enable = "avx512f")]
unsafe fn kernel<const R: usize>((kc, a, ars, acs, b, c, crs, cols, load): KernelArgs) {
    let mut low = [_mm512_setzero_ps(); R];
    let mut high = [_mm512_setzero_ps(); R];
    let (mut a, mut b) = (a, b);
    for _ in 0..kc {
        let (b0, b1) = (_mm512_loadu_ps(b), _mm512_loadu_ps(b.add(16)));
        for i in 0..R {
            let x = _mm512_set1_ps(*a.offset(i as isize * ars));
            low[i] = _mm512_fmadd_ps(x, b0, low[i]);
            high[i] = _mm512_fmadd_ps(x, b1, high[i]);
        }
        a = a.wrapping_offset(acs); // past the last column after the last step: never read
        b = b.add(NR);
    }
    // Lanes past `cols` are neither read nor written (masked accesses do not fault there).
    let mask = |lanes: usize| ((1u32 << lanes.min(16)) - 1) as __mmask16;
    let (m0, m1) = (mask(cols), mask(cols.saturating_sub(16)));
    for i in 0..R {
        let (c0, c1) = (c.add(i * crs), c.add(i * crs).wrapping_add(16));
        let (mut v0, mut v1) = (low[i], high[i]);
        if load {
            v0 = _mm512_add_ps(v0, _mm512_maskz_loadu_ps(m0, c0));
            v1 = _mm512_add_ps(v1, _mm512_maskz_loadu_ps(m1, c1));
        }
        _mm512_mask_storeu_ps(c0, m0, v0);
        _mm512_mask_storeu_ps(c1, m1, v1);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Edge shapes (rows and columns short of a block, depths across `KC`, empty sums), both operands
    /// row-major and transposed, written and accumulated, serial and parallel, against an f64 triple loop;
    /// nothing outside the result is touched (its rows are padded).
    #[test]
    fn products_match_the_triple_loop() {
        if !available() {
            eprintln!("skipped: this CPU has no AVX-512F");
            return;
        }
        let values = |n: usize, seed: usize| (0..n).map(|i| ((i * 7919 + seed * 104729) % 1000) as f32 / 500.0 - 1.0).collect::<Vec<f32>>();
        let pool = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
        for (m, n, k) in
            [(1, 1, 1), (5, 7, 3), (12, 32, 256), (13, 33, 257), (100, 17, 600), (7, 100, 1), (0, 5, 5), (5, 5, 0), (37, 96, 513)]
        {
            let (a, b) = (values(m * k, 1), values(k * n, 2));
            for (a_t, b_t, accumulate, parallel) in (0..16).map(|c| (c & 1 == 1, c & 2 == 2, c & 4 == 4, c & 8 == 8)) {
                // (row, column) strides of `a` as (m, k) and `b` as (k, n), stored as given or transposed.
                let a_strides = if a_t { (1, m as isize) } else { (k as isize, 1) };
                let b_strides = if b_t { (1, k as isize) } else { (n as isize, 1) };
                let lhs = |a: &[f32]| StridedMat { ptr: a.as_ptr(), row_stride: a_strides.0, col_stride: a_strides.1 };
                let rhs = |b: &[f32]| StridedMat { ptr: b.as_ptr(), row_stride: b_strides.0, col_stride: b_strides.1 };
                let row_stride = n + 3;
                let before = values(m * row_stride + 1, 3);
                let mut out = before.clone();
                let dst = out.as_mut_slice();
                pool.install(|| unsafe { gemm((m, n, k), dst.as_mut_ptr(), row_stride, accumulate, lhs(&a), rhs(&b), parallel) });
                let entry =
                    |v: &[f32], (rs, cs): (isize, isize), r: usize, c: usize| v[(r as isize * rs + c as isize * cs) as usize] as f64;
                for (idx, (&o, &v)) in out.iter().zip(&before).enumerate() {
                    let (i, j) = (idx / row_stride, idx % row_stride);
                    if i < m && j < n {
                        let sum: f64 = (0..k).map(|p| entry(&a, a_strides, i, p) * entry(&b, b_strides, p, j)).sum();
                        let expected = if accumulate { v as f64 + sum } else { sum };
                        let case = format!("({m}, {n}, {k}) a_t {a_t} b_t {b_t} accumulate {accumulate} parallel {parallel} at ({i}, {j})");
                        assert!((o as f64 - expected).abs() < 1e-4 * (1.0 + k as f64).sqrt(), "{case}: {o} against {expected}");
                    } else {
                        assert_eq!(o, v, "({m}, {n}, {k}): the padding at {idx} was written");
                    }
                }
            }
        }
    }
}
