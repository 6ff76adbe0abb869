//! Winograd's minimal filtering F(m×m, 3×3) (Lavin & Gray, 2015, <https://arxiv.org/abs/1509.09308>) for
//! the stride-1, padding-1 3×3 convolutions that make up most of ResNet18's work, on contiguous
//! channels-last f32 maps.
//!
//! The map is cut into m×m output tiles; each tile's α×α input patch (α = m + 2) is transformed
//! (`Bᵀ d B`), so is each kernel (`G g Gᵀ`), and the convolution becomes α² independent matrix products
//! over channels — `(tiles × in) · (in × out)` — whose results are transformed back (`Aᵀ M A`). For m = 4
//! that is 36 products per 16 output pixels instead of 9 per pixel: 4× fewer multiply-adds than im2col's
//! single product. The backward pass is the same machinery: the input gradient is this convolution of the
//! output gradient with the flipped, transposed kernel, and the weight gradient is the adjoint of every
//! step (α² products `dMᵀ V`, then `Gᵀ dU G`) — the exact gradient of what the forward pass computed.
//!
//! Buffers are tile-major — `[tile][α²][channel]` for the transformed maps and `[out][α²][in]` for the
//! transformed kernels — so the transforms run over contiguous chunks in parallel, and each of the α²
//! products reads its operands with a row stride (the product packs its right-hand side anyway, and reads
//! the left-hand one row by row).

use maq::nn::cpu::{axpy, gemm_strided, vec_by_chunks, StridedMat};
use rayon::prelude::*;

/// One Winograd algorithm: output tiles of `m × m` from input patches of `α × α`, `α = m + 2`.
#[derive(Debug)]
pub struct Winograd {
    pub name: &'static str,
    m: usize,
    alpha: usize,
    /// `Bᵀ`, α × α: the input transform.
    bt: &'static [f32],
    /// `G`, α × 3: the kernel transform.
    g: &'static [f32],
    /// `Aᵀ`, m × α: the output transform.
    at: &'static [f32],
}

/// F(4×4, 3×3) with interpolation points 0, ±1, ±2, ∞ (Lavin & Gray's matrices). Its rounding error on f32
/// maps is a few 1e-6 relative to the largest output, far below the 1e-4 parity tolerance (tested against im2col below).
pub const F4X4_3X3: Winograd = Winograd {
    name: "F(4x4, 3x3)",
    m: 4,
    alpha: 6,
    #[rustfmt::skip]
    bt: &[
        4.0, 0.0, -5.0, 0.0, 1.0, 0.0,
        0.0, -4.0, -4.0, 1.0, 1.0, 0.0,
        0.0, 4.0, -4.0, -1.0, 1.0, 0.0,
        0.0, -2.0, -1.0, 2.0, 1.0, 0.0,
        0.0, 2.0, -1.0, -2.0, 1.0, 0.0,
        0.0, 4.0, 0.0, -5.0, 0.0, 1.0,
    ],
    #[rustfmt::skip]
    g: &[
        1.0 / 4.0, 0.0, 0.0,
        -1.0 / 6.0, -1.0 / 6.0, -1.0 / 6.0,
        -1.0 / 6.0, 1.0 / 6.0, -1.0 / 6.0,
        1.0 / 24.0, 1.0 / 12.0, 1.0 / 6.0,
        1.0 / 24.0, -1.0 / 12.0, 1.0 / 6.0,
        0.0, 0.0, 1.0,
    ],
    #[rustfmt::skip]
    at: &[
        1.0, 1.0, 1.0, 1.0, 1.0, 0.0,
        0.0, 1.0, -1.0, 2.0, -2.0, 0.0,
        0.0, 1.0, 1.0, 4.0, 4.0, 0.0,
        0.0, 1.0, -1.0, 8.0, -8.0, 1.0,
    ],
};

/// F(2×2, 3×3): 16 products per 4 output pixels (2.25× fewer multiply-adds), for small maps where 4×4
/// tiles would mostly cover padding.
pub const F2X2_3X3: Winograd = Winograd {
    name: "F(2x2, 3x3)",
    m: 2,
    alpha: 4,
    #[rustfmt::skip]
    bt: &[
        1.0, 0.0, -1.0, 0.0,
        0.0, 1.0, 1.0, 0.0,
        0.0, -1.0, 1.0, 0.0,
        0.0, 1.0, 0.0, -1.0,
    ],
    #[rustfmt::skip]
    g: &[
        1.0, 0.0, 0.0,
        0.5, 0.5, 0.5,
        0.5, -0.5, 0.5,
        0.0, 0.0, 1.0,
    ],
    #[rustfmt::skip]
    at: &[
        1.0, 1.0, 1.0, 0.0,
        0.0, 1.0, -1.0, -1.0,
    ],
};

/// A raw pointer shared by the α² products, which write disjoint entries of one buffer.
#[derive(Clone, Copy)]
struct SharedPtr(*mut f32);
// SAFETY: only used for writes to disjoint entries (one product per Winograd point), see the callers.
unsafe impl Send for SharedPtr {}
unsafe impl Sync for SharedPtr {}

/// `α²` independent products `dst_ξ (m, n) = lhs_ξ (m, k) · rhs_ξ (k, n)`, one per Winograd point ξ, run in
/// parallel (each single-threaded: there are many more products than cores). Each operand is given by
/// its base pointer for ξ = 0, the offset between consecutive ξ, and its (row, column) strides.
struct PointProducts {
    points: usize,
    m: usize,
    n: usize,
    k: usize,
}

#[derive(Clone, Copy)]
struct Strided {
    point_offset: usize,
    row: usize,
    col: usize,
}

impl PointProducts {
    /// Runs the products into a new buffer of `len` values, every one of which they write; `dst`'s columns
    /// are adjacent (`dst.col == 1`).
    fn run(&self, len: usize, dst: Strided, lhs: (&[f32], Strided), rhs: (&[f32], Strided)) -> Vec<f32> {
        assert_eq!(dst.col, 1, "Winograd products write rows of adjacent values");
        let mut out: Vec<f32> = Vec::with_capacity(len);
        let base = SharedPtr(out.as_mut_ptr());
        let (lhs, ls) = lhs;
        let (rhs, rs) = rhs;
        (0..self.points).into_par_iter().for_each(|xi| {
            // Rebinding moves the whole `SharedPtr` (which is `Sync`) into the closure; without it the
            // closure would capture only its raw-pointer field, which is not.
            #[allow(clippy::redundant_locals)]
            let base = base;
            // SAFETY: the callers' strides address, for each ξ, the disjoint set of `m·n` entries of point ξ
            // inside `out[..len]` (and inside `lhs` / `rhs` for the reads: their lengths are checked by the
            // callers' shapes); without `accumulate` the product writes every such entry and reads none.
            unsafe {
                gemm_strided(
                    (self.m, self.n, self.k),
                    base.0.add(xi * dst.point_offset),
                    dst.row,
                    false,
                    StridedMat { ptr: lhs.as_ptr().add(xi * ls.point_offset), row_stride: ls.row as isize, col_stride: ls.col as isize },
                    StridedMat { ptr: rhs.as_ptr().add(xi * rs.point_offset), row_stride: rs.row as isize, col_stride: rs.col as isize },
                    false,
                );
            }
        });
        // SAFETY: the α² products together wrote all `len` entries (the callers' buffers are exactly the
        // α² point blocks of every tile / kernel pair).
        unsafe { out.set_len(len) };
        out
    }
}

impl Winograd {
    /// The output tile's side, m.
    pub fn tile(&self) -> usize {
        self.m
    }

    /// α², the number of Winograd points (products per tile).
    pub fn points(&self) -> usize {
        self.alpha * self.alpha
    }

    /// Tiles per column and row of an `h × w` output map.
    pub(crate) fn grid(&self, h: usize, w: usize) -> (usize, usize) {
        (h.div_ceil(self.m), w.div_ceil(self.m))
    }

    /// `Bᵀ d B` of every tile's α×α input patch (zero outside the map: padding 1): `[tile][α²][c]`, tiles in
    /// `(b, tile row, tile column)` order.
    fn transform_input(&self, x: &[f32], (b, h, w, c): (usize, usize, usize, usize)) -> Vec<f32> {
        let (a, m, bt) = (self.alpha, self.m, self.bt);
        let (th, tw) = self.grid(h, w);
        let block = self.points() * c;
        vec_by_chunks(b * th * tw * block, tw * block, |row, dst| {
            let (bi, ty) = (row / th, row % th);
            // tmp[i][j] = Σ_k Bᵀ[i][k] d[k][j], over channels.
            let mut tmp = vec![0f32; block];
            for (tx, tile) in dst.chunks_exact_mut(block).enumerate() {
                tmp.fill(0.0);
                for k in 0..a {
                    let Some(iy) = (ty * m + k).checked_sub(1).filter(|&y| y < h) else { continue };
                    for j in 0..a {
                        let Some(ix) = (tx * m + j).checked_sub(1).filter(|&x| x < w) else { continue };
                        let src = &x[((bi * h + iy) * w + ix) * c..][..c];
                        for i in 0..a {
                            let coef = bt[i * a + k];
                            if coef != 0.0 {
                                axpy(&mut tmp[(i * a + j) * c..][..c], coef, src);
                            }
                        }
                    }
                }
                // tile[i][jj] = Σ_j tmp[i][j] Bᵀ[jj][j].
                for i in 0..a {
                    for jj in 0..a {
                        let d = &mut tile[(i * a + jj) * c..][..c];
                        for j in 0..a {
                            let coef = bt[jj * a + j];
                            if coef != 0.0 {
                                axpy(d, coef, &tmp[(i * a + j) * c..][..c]);
                            }
                        }
                    }
                }
            }
        })
    }

    /// `G g Gᵀ` of every kernel of the contiguous `(cout, cin, 3, 3)` weight, as `[out][α²][in]`. With
    /// `flipped`, of the flipped, transposed kernel `g'[ci][co][r][s] = g[co][ci][2 − r][2 − s]` (out = cin,
    /// in = cout): the kernel whose convolution gives the input gradient. Computed per output channel over
    /// all input channels at once (the `[r][s][in]` taps gathered first), so every step is a vector `axpy`.
    pub fn transform_weight(&self, weight: &[f32], cout: usize, cin: usize, flipped: bool) -> Vec<f32> {
        let (a, g) = (self.alpha, self.g);
        let (n_out, n_in) = if flipped { (cin, cout) } else { (cout, cin) };
        vec_by_chunks(n_out * self.points() * n_in, self.points() * n_in, |o, dst| {
            // taps[r][s][i] = g'[o][i][r][s].
            let mut taps = vec![0f32; 9 * n_in];
            for i in 0..n_in {
                for rs in 0..9 {
                    taps[rs * n_in + i] = match flipped {
                        false => weight[(o * cin + i) * 9 + rs],
                        true => weight[(i * cin + o) * 9 + 8 - rs],
                    };
                }
            }
            // tmp[p][s] = Σ_r G[p][r] taps[r][s], then U[p][q] = Σ_s tmp[p][s] G[q][s].
            let mut tmp = vec![0f32; a * 3 * n_in];
            for p in 0..a {
                for r in 0..3 {
                    let coef = g[p * 3 + r];
                    if coef != 0.0 {
                        for s in 0..3 {
                            axpy(&mut tmp[(p * 3 + s) * n_in..][..n_in], coef, &taps[(r * 3 + s) * n_in..][..n_in]);
                        }
                    }
                }
                for q in 0..a {
                    for s in 0..3 {
                        let coef = g[q * 3 + s];
                        if coef != 0.0 {
                            axpy(&mut dst[(p * a + q) * n_in..][..n_in], coef, &tmp[(p * 3 + s) * n_in..][..n_in]);
                        }
                    }
                }
            }
        })
    }

    /// `M_ξ = V_ξ U_ξᵀ` for every Winograd point: `[tile][α²][n_out]` from `[tile][α²][n_in]` and
    /// `[n_out][α²][n_in]`.
    fn products(&self, v: &[f32], u: &[f32], tiles: usize, n_in: usize, n_out: usize) -> Vec<f32> {
        let p = self.points();
        assert_eq!((v.len(), u.len()), (tiles * p * n_in, n_out * p * n_in), "winograd: operand sizes");
        let products = PointProducts { points: p, m: tiles, n: n_out, k: n_in };
        products.run(
            tiles * p * n_out,
            Strided { point_offset: n_out, row: p * n_out, col: 1 },
            (v, Strided { point_offset: n_in, row: p * n_in, col: 1 }),
            // rhs (k = in, n = out) is U as stored, read transposed.
            (u, Strided { point_offset: n_in, row: 1, col: p * n_in }),
        )
    }

    /// `Aᵀ M A` of every tile into the `(b, h, w, n)` output (tile pixels beyond the map dropped).
    fn transform_output(&self, mt: &[f32], (b, h, w, n): (usize, usize, usize, usize)) -> Vec<f32> {
        let (a, m, at) = (self.alpha, self.m, self.at);
        let (th, tw) = self.grid(h, w);
        let block = self.points() * n;
        vec_by_chunks(b * h * w * n, h * w * n, |bi, image| {
            image.par_chunks_mut(m * w * n).enumerate().for_each(|(ty, rows)| {
                let rows_here = rows.len() / (w * n);
                // tmp[p][j] = Σ_i Aᵀ[p][i] M[i][j].
                let mut tmp = vec![0f32; m * a * n];
                for tx in 0..tw {
                    let src = &mt[((bi * th + ty) * tw + tx) * block..][..block];
                    tmp.fill(0.0);
                    for p in 0..m {
                        for i in 0..a {
                            let coef = at[p * a + i];
                            if coef != 0.0 {
                                for j in 0..a {
                                    axpy(&mut tmp[(p * a + j) * n..][..n], coef, &src[(i * a + j) * n..][..n]);
                                }
                            }
                        }
                    }
                    // y[p][q] = Σ_j tmp[p][j] Aᵀ[q][j].
                    for p in 0..rows_here {
                        for q in 0..m.min(w - tx * m) {
                            let d = &mut rows[(p * w + tx * m + q) * n..][..n];
                            for j in 0..a {
                                let coef = at[q * a + j];
                                if coef != 0.0 {
                                    axpy(d, coef, &tmp[(p * a + j) * n..][..n]);
                                }
                            }
                        }
                    }
                }
            });
        })
    }

    /// The adjoint of [`Self::transform_output`]: `dM = A dY Aᵀ` per tile (zero for pixels beyond the map).
    fn output_adjoint(&self, dy: &[f32], (b, h, w, n): (usize, usize, usize, usize)) -> Vec<f32> {
        let (a, m, at) = (self.alpha, self.m, self.at);
        let (th, tw) = self.grid(h, w);
        let block = self.points() * n;
        vec_by_chunks(b * th * tw * block, tw * block, |row, dst| {
            let (bi, ty) = (row / th, row % th);
            // tmp[p][j] = Σ_q dY[p][q] Aᵀ[q][j].
            let mut tmp = vec![0f32; m * a * n];
            for (tx, tile) in dst.chunks_exact_mut(block).enumerate() {
                tmp.fill(0.0);
                for p in 0..m.min(h - ty * m) {
                    for q in 0..m.min(w - tx * m) {
                        let src = &dy[((bi * h + ty * m + p) * w + tx * m + q) * n..][..n];
                        for j in 0..a {
                            let coef = at[q * a + j];
                            if coef != 0.0 {
                                axpy(&mut tmp[(p * a + j) * n..][..n], coef, src);
                            }
                        }
                    }
                }
                // dM[i][j] = Σ_p Aᵀ[p][i] tmp[p][j].
                for i in 0..a {
                    for p in 0..m {
                        let coef = at[p * a + i];
                        if coef != 0.0 {
                            for j in 0..a {
                                axpy(&mut tile[(i * a + j) * n..][..n], coef, &tmp[(p * a + j) * n..][..n]);
                            }
                        }
                    }
                }
            }
        })
    }

    /// The weight gradient from the transformed output gradient `dM` (`[tile][α²][cout]`) and input `V`
    /// (`[tile][α²][cin]`): `dU_ξ = dM_ξᵀ V_ξ`, then `dg = Gᵀ dU G` per kernel, as `(cout, cin, 3, 3)`.
    fn weight_gradient(&self, dm: &[f32], v: &[f32], tiles: usize, cout: usize, cin: usize) -> Vec<f32> {
        let (a, g, p) = (self.alpha, self.g, self.points());
        assert_eq!((dm.len(), v.len()), (tiles * p * cout, tiles * p * cin), "winograd: operand sizes");
        let products = PointProducts { points: p, m: cout, n: cin, k: tiles };
        let du = products.run(
            cout * p * cin,
            Strided { point_offset: cin, row: p * cin, col: 1 },
            // lhs (m = out, k = tile) is dM read transposed.
            (dm, Strided { point_offset: cout, row: 1, col: p * cout }),
            (v, Strided { point_offset: cin, row: p * cin, col: 1 }),
        );
        vec_by_chunks(cout * cin * 9, cin * 9, |o, dst| {
            let du = &du[o * p * cin..][..p * cin];
            // tmp[pp][s] = Σ_q dU[pp][q] G[q][s], then taps[r][s] = Σ_pp G[pp][r] tmp[pp][s], over channels.
            let mut tmp = vec![0f32; a * 3 * cin];
            for pp in 0..a {
                for q in 0..a {
                    for s in 0..3 {
                        let coef = g[q * 3 + s];
                        if coef != 0.0 {
                            axpy(&mut tmp[(pp * 3 + s) * cin..][..cin], coef, &du[(pp * a + q) * cin..][..cin]);
                        }
                    }
                }
            }
            let mut taps = vec![0f32; 9 * cin];
            for r in 0..3 {
                for pp in 0..a {
                    let coef = g[pp * 3 + r];
                    if coef != 0.0 {
                        for s in 0..3 {
                            axpy(&mut taps[(r * 3 + s) * cin..][..cin], coef, &tmp[(pp * 3 + s) * cin..][..cin]);
                        }
                    }
                }
            }
            for (i, kernel) in dst.chunks_exact_mut(9).enumerate() {
                for (rs, k) in kernel.iter_mut().enumerate() {
                    *k = taps[rs * cin + i];
                }
            }
        })
    }

    /// The stride-1, padding-1 3×3 convolution `(b, h, w, cin) → (b, h, w, cout)` with a weight already
    /// transformed by [`Self::transform_weight`].
    pub fn conv(&self, x: &[f32], (b, h, w, cin): (usize, usize, usize, usize), u: &[f32], cout: usize) -> Vec<f32> {
        let (th, tw) = self.grid(h, w);
        let v = self.transform_input(x, (b, h, w, cin));
        let mt = self.products(&v, u, b * th * tw, cin, cout);
        self.transform_output(&mt, (b, h, w, cout))
    }

    /// The gradients `(∂x, ∂weight)` of [`Self::conv`] for the output gradient `dy` (`(b, h, w, cout)`), the
    /// input `x` and the `(cout, cin, 3, 3)` weight; `∂x` only when `input_grad`.
    pub fn conv_backward(
        &self,
        x: &[f32],
        weight: &[f32],
        dy: &[f32],
        (b, h, w, cin): (usize, usize, usize, usize),
        cout: usize,
        input_grad: bool,
    ) -> (Option<Vec<f32>>, Vec<f32>) {
        let (th, tw) = self.grid(h, w);
        let dx = input_grad.then(|| self.conv(dy, (b, h, w, cout), &self.transform_weight(weight, cout, cin, true), cin));
        let v = self.transform_input(x, (b, h, w, cin));
        let dm = self.output_adjoint(dy, (b, h, w, cout));
        (dx, self.weight_gradient(&dm, &v, b * th * tw, cout, cin))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Direct convolution, stride 1, padding 1, in f64.
    fn direct(x: &[f32], (b, h, w, cin): (usize, usize, usize, usize), weight: &[f32], cout: usize) -> Vec<f64> {
        let mut y = vec![0f64; b * h * w * cout];
        for bi in 0..b {
            for oy in 0..h {
                for ox in 0..w {
                    for o in 0..cout {
                        let mut acc = 0f64;
                        for r in 0..3 {
                            for s in 0..3 {
                                let (Some(iy), Some(ix)) = ((oy + r).checked_sub(1), (ox + s).checked_sub(1)) else { continue };
                                if iy >= h || ix >= w {
                                    continue;
                                }
                                for i in 0..cin {
                                    acc += weight[((o * cin + i) * 3 + r) * 3 + s] as f64 * x[((bi * h + iy) * w + ix) * cin + i] as f64;
                                }
                            }
                        }
                        y[((bi * h + oy) * w + ox) * cout + o] = acc;
                    }
                }
            }
        }
        y
    }

    fn random(n: usize, seed: u64) -> Vec<f32> {
        let mut state = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (0..n)
            .map(|_| {
                state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                ((state >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
            })
            .collect()
    }

    fn max_diff(a: &[f32], b: &[f64]) -> f64 {
        a.iter().zip(b).map(|(&a, &b)| (a as f64 - b).abs()).fold(0.0, f64::max)
    }

    #[test]
    fn winograd_convolution_and_its_gradients_match_the_direct_convolution() {
        // Odd and even sizes (partial edge tiles), maps smaller than one tile, one and several images.
        for algo in [&F2X2_3X3, &F4X4_3X3] {
            // The last has ResNet's channel count, where rounding errors add up over 576 terms per output.
            for (b, h, w, cin, cout) in [(2, 7, 9, 5, 6), (1, 8, 8, 3, 4), (1, 1, 2, 4, 3), (3, 5, 13, 8, 7), (1, 12, 16, 64, 64)] {
                let dims = (b, h, w, cin);
                let x = random(b * h * w * cin, 1);
                let weight = random(cout * cin * 9, 2);
                let y = algo.conv(&x, dims, &algo.transform_weight(&weight, cout, cin, false), cout);
                let exact = direct(&x, dims, &weight, cout);
                let scale = exact.iter().fold(1f64, |m, v| m.max(v.abs()));
                let d = max_diff(&y, &exact) / scale;
                assert!(d < 1e-5, "F({0}×{0}) {dims:?}→{cout}: forward differs by {d} (relative to the largest output)", algo.m);

                // Gradients of the loss <y, t>: ∂x is the convolution's adjoint applied to t, ∂w its
                // correlation with x; both from the direct convolution by linearity (unit vectors).
                let t = random(b * h * w * cout, 3);
                let (dx, dw) = algo.conv_backward(&x, &weight, &t, dims, cout, true);
                let dx = dx.expect("input gradient");
                let loss =
                    |x: &[f32], weight: &[f32]| -> f64 { direct(x, dims, weight, cout).iter().zip(&t).map(|(y, &t)| y * t as f64).sum() };
                let base = loss(&x, &weight);
                for (name, grad, at, of) in [("input", &dx, 0usize, x.len()), ("weight", &dw, 1, weight.len())] {
                    assert_eq!(grad.len(), of);
                    for idx in (0..of).step_by(of / 17 + 1) {
                        let (mut xp, mut wp) = (x.clone(), weight.clone());
                        if at == 0 {
                            xp[idx] += 1.0
                        } else {
                            wp[idx] += 1.0
                        }
                        let exact = loss(&xp, &wp) - base;
                        let d = (grad[idx] as f64 - exact).abs();
                        assert!(
                            d < 1e-4 * exact.abs().max(1.0),
                            "F({m}×{m}) {dims:?}: {name} gradient [{idx}] {} vs {exact}",
                            grad[idx],
                            m = algo.m
                        );
                    }
                }
            }
        }
    }
}
