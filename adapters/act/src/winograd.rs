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

use std::marker::PhantomData;
use std::mem::MaybeUninit;

use maq::nn::cpu::{axpy, gemm_strided, run_on_widest_lanes, vec_by_chunks, vec_by_chunks_uninit, LaneKernel, Lanes, StridedMat};
use rayon::prelude::*;

/// One Winograd algorithm: output tiles of `m × m` from input patches of `α × α`, `α = m + 2`.
#[derive(Debug)]
pub struct Winograd {
    pub name: &'static str,
    m: usize,
    alpha: usize,
    /// `G`, α × 3: the kernel transform.
    g: &'static [f32],
    /// The input and output transforms (`Bᵀ`, `Aᵀ`), as formulas.
    formulas: Formulas,
}

/// F(4×4, 3×3) with interpolation points 0, ±1, ±2, ∞ (Lavin & Gray's matrices; `Bᵀ` and `Aᵀ` are in the
/// tests, which check `F4`'s formulas against them). Its rounding error on f32 maps is a few 1e-6 relative
/// to the largest output, far below the 1e-4 parity tolerance (tested against im2col below).
pub const F4X4_3X3: Winograd = Winograd {
    name: "F(4x4, 3x3)",
    m: 4,
    alpha: 6,
    #[rustfmt::skip]
    g: &[
        1.0 / 4.0, 0.0, 0.0,
        -1.0 / 6.0, -1.0 / 6.0, -1.0 / 6.0,
        -1.0 / 6.0, 1.0 / 6.0, -1.0 / 6.0,
        1.0 / 24.0, 1.0 / 12.0, 1.0 / 6.0,
        1.0 / 24.0, -1.0 / 12.0, 1.0 / 6.0,
        0.0, 0.0, 1.0,
    ],
    formulas: Formulas::F4x4,
};

/// F(2×2, 3×3): 16 products per 4 output pixels (2.25× fewer multiply-adds), for small maps where 4×4
/// tiles would mostly cover padding.
pub const F2X2_3X3: Winograd = Winograd {
    name: "F(2x2, 3x3)",
    m: 2,
    alpha: 4,
    #[rustfmt::skip]
    g: &[
        1.0, 0.0, 0.0,
        0.5, 0.5, 0.5,
        0.5, -0.5, 0.5,
        0.0, 0.0, 1.0,
    ],
    formulas: Formulas::F2x2,
};

/// Which [`TileFormulas`] a [`Winograd`] transforms its tiles with.
#[derive(Debug, Clone, Copy)]
enum Formulas {
    F4x4,
    F2x2,
}

/// The 1-D transforms of one tile size, written out with their common terms shared (F(4×4)'s input transform
/// takes 12 additions and 7 multiplications per 6 vectors, against the 22 nonzero entries of `Bᵀ`). A tile's
/// 2-D transform applies one to its columns and then to its rows ([`sandwich`]), each on vectors of
/// adjacent channels held in registers. As `axpy` passes over a tile buffer (each vector loaded and stored
/// once per matrix entry) the input and output transforms took 8.1 ms of a 15–27 ms layer1 convolution at
/// 480×640 on a Zen 1 EPYC, 4.3 ms now (docs/speed-log.md). Arrays have 6 entries whatever α and m; those past them are
/// unused.
trait TileFormulas {
    const M: usize;
    const ALPHA: usize;
    /// `Bᵀ d`: α vectors to α.
    fn input<const L: usize>(d: &[Lanes<L>; 6]) -> [Lanes<L>; 6];
    /// `Aᵀ v`: α vectors to m.
    fn output<const L: usize>(v: &[Lanes<L>; 6]) -> [Lanes<L>; 6];
    /// `A y`, the adjoint of [`Self::output`]: m vectors to α.
    fn output_adjoint<const L: usize>(y: &[Lanes<L>; 6]) -> [Lanes<L>; 6];
}

/// F(4×4, 3×3)'s `Bᵀ` and `Aᵀ` ([`F4X4_3X3`]).
struct F4;

impl TileFormulas for F4 {
    const M: usize = 4;
    const ALPHA: usize = 6;

    #[inline(always)]
    fn input<const L: usize>(d: &[Lanes<L>; 6]) -> [Lanes<L>; 6] {
        let (even, odd) = (d[4] - d[2] * 4.0, d[3] - d[1] * 4.0);
        let (even2, odd2) = (d[4] - d[2], (d[3] - d[1]) * 2.0);
        [d[0] * 4.0 - d[2] * 5.0 + d[4], even + odd, even - odd, even2 + odd2, even2 - odd2, d[1] * 4.0 - d[3] * 5.0 + d[5]]
    }

    #[inline(always)]
    fn output<const L: usize>(v: &[Lanes<L>; 6]) -> [Lanes<L>; 6] {
        let (s12, d12, s34, d34) = (v[1] + v[2], v[1] - v[2], v[3] + v[4], v[3] - v[4]);
        [v[0] + s12 + s34, d12 + d34 * 2.0, s12 + s34 * 4.0, d12 + d34 * 8.0 + v[5], Lanes::ZERO, Lanes::ZERO]
    }

    #[inline(always)]
    fn output_adjoint<const L: usize>(y: &[Lanes<L>; 6]) -> [Lanes<L>; 6] {
        let (even, odd) = (y[0] + y[2], y[1] + y[3]);
        let (even4, odd4) = (y[0] + y[2] * 4.0, y[1] * 2.0 + y[3] * 8.0);
        [y[0], even + odd, even - odd, even4 + odd4, even4 - odd4, y[3]]
    }
}

/// F(2×2, 3×3)'s `Bᵀ` and `Aᵀ` ([`F2X2_3X3`]).
struct F2;

impl TileFormulas for F2 {
    const M: usize = 2;
    const ALPHA: usize = 4;

    #[inline(always)]
    fn input<const L: usize>(d: &[Lanes<L>; 6]) -> [Lanes<L>; 6] {
        [d[0] - d[2], d[1] + d[2], d[2] - d[1], d[1] - d[3], Lanes::ZERO, Lanes::ZERO]
    }

    #[inline(always)]
    fn output<const L: usize>(v: &[Lanes<L>; 6]) -> [Lanes<L>; 6] {
        [v[0] + v[1] + v[2], v[1] - v[2] - v[3], Lanes::ZERO, Lanes::ZERO, Lanes::ZERO, Lanes::ZERO]
    }

    #[inline(always)]
    fn output_adjoint<const L: usize>(y: &[Lanes<L>; 6]) -> [Lanes<L>; 6] {
        [y[0], y[0] + y[1], y[0] - y[1], -y[1], Lanes::ZERO, Lanes::ZERO]
    }
}

/// One of a tile size's 1-D transforms, `N_IN` vectors to `N_OUT`, as a type, so that [`sandwich`] calls
/// (and inlines) it directly.
trait Transform1d {
    const N_IN: usize;
    const N_OUT: usize;
    fn apply<const L: usize>(v: &[Lanes<L>; 6]) -> [Lanes<L>; 6];
}

/// [`TileFormulas::input`].
struct InputTransform<T>(PhantomData<T>);
/// [`TileFormulas::output`].
struct OutputTransform<T>(PhantomData<T>);
/// [`TileFormulas::output_adjoint`].
struct AdjointTransform<T>(PhantomData<T>);

impl<T: TileFormulas> Transform1d for InputTransform<T> {
    const N_IN: usize = T::ALPHA;
    const N_OUT: usize = T::ALPHA;
    #[inline(always)]
    fn apply<const L: usize>(v: &[Lanes<L>; 6]) -> [Lanes<L>; 6] {
        T::input(v)
    }
}

impl<T: TileFormulas> Transform1d for OutputTransform<T> {
    const N_IN: usize = T::ALPHA;
    const N_OUT: usize = T::M;
    #[inline(always)]
    fn apply<const L: usize>(v: &[Lanes<L>; 6]) -> [Lanes<L>; 6] {
        T::output(v)
    }
}

impl<T: TileFormulas> Transform1d for AdjointTransform<T> {
    const N_IN: usize = T::M;
    const N_OUT: usize = T::ALPHA;
    #[inline(always)]
    fn apply<const L: usize>(v: &[Lanes<L>; 6]) -> [Lanes<L>; 6] {
        T::output_adjoint(v)
    }
}

/// `P X Pᵀ` for the 1-D transform `P`: `X`'s `N_IN × N_IN` vectors read by `load(row, column)`, the
/// result's `N_OUT × N_OUT` handed to `store(row, column, value)`; the columns transformed first, then the
/// rows, through `scratch`, whose entries past `N_IN` in each row must be zero (they are never written, so
/// one zeroed buffer serves every tile).
#[inline(always)]
fn sandwich<P: Transform1d, const L: usize>(
    scratch: &mut [[Lanes<L>; 6]; 6],
    load: impl Fn(usize, usize) -> Lanes<L>,
    mut store: impl FnMut(usize, usize, Lanes<L>),
) {
    for j in 0..P::N_IN {
        let mut column = [Lanes::ZERO; 6];
        for (k, value) in column.iter_mut().enumerate().take(P::N_IN) {
            *value = load(k, j);
        }
        for (row, value) in scratch.iter_mut().zip(P::apply(&column)).take(P::N_OUT) {
            row[j] = value;
        }
    }
    for (i, row) in scratch.iter().enumerate().take(P::N_OUT) {
        for (j, value) in P::apply(row).into_iter().enumerate().take(P::N_OUT) {
            store(i, j, value);
        }
    }
}

/// The map rows (counted from the batch's first, `image · h + y`) and columns of the `side × side` pixels
/// of tile `(ty, tx)` of an `m × m` tiling of an `h × w` map, `shift` pixels up and left (1: the padded
/// input patch, 0: the output tile); `None` outside the map.
#[inline(always)]
fn tile_pixels(
    (image, ty, tx): (usize, usize, usize),
    (h, w): (usize, usize),
    (m, side, shift): (usize, usize, usize),
) -> ([Option<usize>; 6], [Option<usize>; 6]) {
    let (mut ys, mut xs) = ([None; 6], [None; 6]);
    for k in 0..side {
        ys[k] = (ty * m + k).checked_sub(shift).filter(|&y| y < h).map(|y| image * h + y);
        xs[k] = (tx * m + k).checked_sub(shift).filter(|&x| x < w);
    }
    (ys, xs)
}

/// Where a row of tiles lies: the map's `(b, h, w, channels)`, its image and tile row.
#[derive(Clone, Copy)]
struct TileRow {
    dims: (usize, usize, usize, usize),
    image: usize,
    tile_row: usize,
}

/// Map pixels transformed into tiles, one row of tiles into `dst` (`[tile][α²][channels]`): `Bᵀ d B` of the
/// padded input patches (`P` = [`InputTransform`], `shift` 1) for [`transform_input`], or `A dY Aᵀ` of the
/// output tiles (`P` = [`AdjointTransform`], `shift` 0) for [`output_adjoint`]; zero outside the map. `m`:
/// the output tile's side.
struct MapToTiles<'a, P> {
    map: &'a [f32],
    at: TileRow,
    m: usize,
    shift: usize,
    dst: &'a mut [MaybeUninit<f32>],
    transform: PhantomData<P>,
}

impl<P: Transform1d> LaneKernel for MapToTiles<'_, P> {
    #[inline(always)]
    fn run<const L: usize>(&mut self) {
        let TileRow { dims: (_, h, w, c), image, tile_row } = self.at;
        let (a, map) = (P::N_OUT, self.map);
        let (mut scratch, mut scratch_1) = ([[Lanes::<L>::ZERO; 6]; 6], [[Lanes::<1>::ZERO; 6]; 6]);
        for (tx, tile) in self.dst.chunks_exact_mut(a * a * c).enumerate() {
            let (ys, xs) = tile_pixels((image, tile_row, tx), (h, w), (self.m, P::N_IN, self.shift));
            let at = |k: usize, j: usize| Some((ys[k]? * w + xs[j]?) * c);
            // Blocks of L channels, then any left over one at a time.
            let bulk = c - c % L;
            for cb in (0..bulk).step_by(L) {
                map_tile::<P, L>(&mut scratch, map, &at, c, cb, tile);
            }
            for cb in bulk..c {
                map_tile::<P, 1>(&mut scratch_1, map, &at, c, cb, tile);
            }
        }
    }
}

/// One tile's channels `cb..cb + L` for [`MapToTiles`]; `at(k, j)`: where the tile's pixel `(k, j)` starts in
/// `map` (`None` outside the map).
#[inline(always)]
fn map_tile<P: Transform1d, const L: usize>(
    scratch: &mut [[Lanes<L>; 6]; 6],
    map: &[f32],
    at: &impl Fn(usize, usize) -> Option<usize>,
    c: usize,
    cb: usize,
    tile: &mut [MaybeUninit<f32>],
) {
    let a = P::N_OUT;
    sandwich::<P, L>(
        scratch,
        |k, j| at(k, j).map_or(Lanes::ZERO, |at| Lanes::load(map, at + cb)),
        |i, j, value| value.write(tile, (i * a + j) * c + cb),
    );
}

/// `Aᵀ M A` of one row of tiles into `rows` (the output map's rows that the tile row covers), for
/// [`transform_output`]; tile pixels beyond the map are dropped.
struct OutputRows<'a, T> {
    mt: &'a [f32],
    at: TileRow,
    rows: &'a mut [MaybeUninit<f32>],
    formulas: PhantomData<T>,
}

impl<T: TileFormulas> LaneKernel for OutputRows<'_, T> {
    #[inline(always)]
    fn run<const L: usize>(&mut self) {
        let TileRow { dims: (_, h, w, n), image, tile_row } = self.at;
        let (a, m) = (T::ALPHA, T::M);
        let (th, tw) = (h.div_ceil(m), w.div_ceil(m));
        let (block, rows_here) = (a * a * n, self.rows.len() / (w * n));
        let (mut scratch, mut scratch_1) = ([[Lanes::<L>::ZERO; 6]; 6], [[Lanes::<1>::ZERO; 6]; 6]);
        for tx in 0..tw {
            let src = &self.mt[((image * th + tile_row) * tw + tx) * block..][..block];
            // The tile's pixels within `rows` (this tile row's part of the map).
            let (ys, xs) = tile_pixels((0, 0, tx), (rows_here, w), (m, m, 0));
            let at = |p: usize, q: usize| Some((ys[p]? * w + xs[q]?) * n);
            let bulk = n - n % L;
            for cb in (0..bulk).step_by(L) {
                output_tile::<T, L>(&mut scratch, src, &at, n, cb, self.rows);
            }
            for cb in bulk..n {
                output_tile::<T, 1>(&mut scratch_1, src, &at, n, cb, self.rows);
            }
        }
    }
}

/// One tile's channels `cb..cb + L` for [`OutputRows`]; `at(p, q)`: where the tile's pixel `(p, q)` starts
/// in `rows` (`None` beyond the map).
#[inline(always)]
fn output_tile<T: TileFormulas, const L: usize>(
    scratch: &mut [[Lanes<L>; 6]; 6],
    src: &[f32],
    at: &impl Fn(usize, usize) -> Option<usize>,
    n: usize,
    cb: usize,
    rows: &mut [MaybeUninit<f32>],
) {
    let a = T::ALPHA;
    sandwich::<OutputTransform<T>, L>(
        scratch,
        |i, j| Lanes::load(src, (i * a + j) * n + cb),
        |p, q, value| {
            if let Some(at) = at(p, q) {
                value.write(rows, at + cb)
            }
        },
    );
}

/// `Bᵀ d B` of every tile's α×α input patch (zero outside the map: padding 1): `[tile][α²][c]`, tiles in
/// `(b, tile row, tile column)` order.
fn transform_input<T: TileFormulas>(x: &[f32], dims: (usize, usize, usize, usize)) -> Vec<f32> {
    let (b, h, w, c) = dims;
    let (th, tw) = (h.div_ceil(T::M), w.div_ceil(T::M));
    let block = T::ALPHA * T::ALPHA * c;
    // SAFETY: each chunk is one row of tiles, all of whose values (every point of every tile, every
    // channel) `MapToTiles` writes.
    unsafe {
        vec_by_chunks_uninit(b * th * tw * block, tw * block, |row, dst| {
            let at = TileRow { dims, image: row / th, tile_row: row % th };
            run_on_widest_lanes(&mut MapToTiles::<InputTransform<T>> { map: x, at, m: T::M, shift: 1, dst, transform: PhantomData })
        })
    }
}

/// `Aᵀ M A` of every tile into the `(b, h, w, n)` output (tile pixels beyond the map dropped).
fn transform_output<T: TileFormulas>(mt: &[f32], dims: (usize, usize, usize, usize)) -> Vec<f32> {
    let (b, h, w, n) = dims;
    // SAFETY: each chunk is one image, cut into the rows of pixels of each row of tiles; `OutputRows` writes
    // every pixel of those (the tiles cover the map) and every channel.
    unsafe {
        vec_by_chunks_uninit(b * h * w * n, h * w * n, |image, map| {
            map.par_chunks_mut(T::M * w * n).enumerate().for_each(|(tile_row, rows)| {
                run_on_widest_lanes(&mut OutputRows::<T> { mt, at: TileRow { dims, image, tile_row }, rows, formulas: PhantomData })
            });
        })
    }
}

/// The adjoint of [`transform_output`]: `dM = A dY Aᵀ` per tile (zero for pixels beyond the map).
fn output_adjoint<T: TileFormulas>(dy: &[f32], dims: (usize, usize, usize, usize)) -> Vec<f32> {
    let (b, h, w, n) = dims;
    let (th, tw) = (h.div_ceil(T::M), w.div_ceil(T::M));
    let block = T::ALPHA * T::ALPHA * n;
    // SAFETY: as in `transform_input`: `MapToTiles` writes all of its row of tiles, zeros included.
    unsafe {
        vec_by_chunks_uninit(b * th * tw * block, tw * block, |row, dst| {
            let at = TileRow { dims, image: row / th, tile_row: row % th };
            run_on_widest_lanes(&mut MapToTiles::<AdjointTransform<T>> { map: dy, at, m: T::M, shift: 0, dst, transform: PhantomData })
        })
    }
}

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

    /// [`transform_input`] with this algorithm's formulas.
    fn transform_input(&self, x: &[f32], dims: (usize, usize, usize, usize)) -> Vec<f32> {
        match self.formulas {
            Formulas::F4x4 => transform_input::<F4>(x, dims),
            Formulas::F2x2 => transform_input::<F2>(x, dims),
        }
    }

    /// [`transform_output`] with this algorithm's formulas.
    fn transform_output(&self, mt: &[f32], dims: (usize, usize, usize, usize)) -> Vec<f32> {
        match self.formulas {
            Formulas::F4x4 => transform_output::<F4>(mt, dims),
            Formulas::F2x2 => transform_output::<F2>(mt, dims),
        }
    }

    /// [`output_adjoint`] with this algorithm's formulas.
    fn output_adjoint(&self, dy: &[f32], dims: (usize, usize, usize, usize)) -> Vec<f32> {
        match self.formulas {
            Formulas::F4x4 => output_adjoint::<F4>(dy, dims),
            Formulas::F2x2 => output_adjoint::<F2>(dy, dims),
        }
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

    /// Lavin & Gray's `Bᵀ` and `Aᵀ`, row-major: what the formulas of [`F4`] and [`F2`] compute.
    #[rustfmt::skip]
    const F4_BT: [[f32; 6]; 6] = [
        [4.0, 0.0, -5.0, 0.0, 1.0, 0.0],
        [0.0, -4.0, -4.0, 1.0, 1.0, 0.0],
        [0.0, 4.0, -4.0, -1.0, 1.0, 0.0],
        [0.0, -2.0, -1.0, 2.0, 1.0, 0.0],
        [0.0, 2.0, -1.0, -2.0, 1.0, 0.0],
        [0.0, 4.0, 0.0, -5.0, 0.0, 1.0],
    ];
    #[rustfmt::skip]
    const F4_AT: [[f32; 6]; 4] = [
        [1.0, 1.0, 1.0, 1.0, 1.0, 0.0],
        [0.0, 1.0, -1.0, 2.0, -2.0, 0.0],
        [0.0, 1.0, 1.0, 4.0, 4.0, 0.0],
        [0.0, 1.0, -1.0, 8.0, -8.0, 1.0],
    ];
    #[rustfmt::skip]
    const F2_BT: [[f32; 4]; 4] = [
        [1.0, 0.0, -1.0, 0.0],
        [0.0, 1.0, 1.0, 0.0],
        [0.0, -1.0, 1.0, 0.0],
        [0.0, 1.0, 0.0, -1.0],
    ];
    #[rustfmt::skip]
    const F2_AT: [[f32; 4]; 2] = [
        [1.0, 1.0, 1.0, 0.0],
        [0.0, 1.0, -1.0, -1.0],
    ];

    /// The `(n_out, n_in)` matrix of a 1-D transform, column by column from unit vectors.
    fn matrix_of(transform: fn(&[Lanes<1>; 6]) -> [Lanes<1>; 6], n_in: usize, n_out: usize) -> Vec<Vec<f32>> {
        let columns: Vec<[Lanes<1>; 6]> =
            (0..n_in).map(|k| transform(&std::array::from_fn(|i| Lanes([if i == k { 1.0 } else { 0.0 }])))).collect();
        (0..n_out).map(|i| columns.iter().map(|column| column[i].0[0]).collect()).collect()
    }

    fn check_formulas<T: TileFormulas, const A: usize, const M: usize>(winograd: &Winograd, bt: &[[f32; A]; A], at: &[[f32; A]; M]) {
        assert_eq!((T::ALPHA, T::M), (winograd.alpha, winograd.m), "{}", winograd.name);
        assert_eq!((A, M), (winograd.alpha, winograd.m), "{}", winograd.name);
        let rows = |matrix: &[[f32; A]]| matrix.iter().map(|row| row.to_vec()).collect::<Vec<_>>();
        assert_eq!(matrix_of(T::input::<1>, A, A), rows(bt), "{}: Bᵀ", winograd.name);
        assert_eq!(matrix_of(T::output::<1>, A, M), rows(at), "{}: Aᵀ", winograd.name);
        let a_matrix: Vec<Vec<f32>> = (0..A).map(|j| (0..M).map(|q| at[q][j]).collect()).collect();
        assert_eq!(matrix_of(T::output_adjoint::<1>, M, A), a_matrix, "{}: A", winograd.name);
    }

    #[test]
    fn tile_formulas_compute_lavin_and_grays_matrices() {
        check_formulas::<F4, 6, 4>(&F4X4_3X3, &F4_BT, &F4_AT);
        check_formulas::<F2, 4, 2>(&F2X2_3X3, &F2_BT, &F2_AT);
    }

    /// Every vector width gives the same values, bit for bit (19 channels: whole blocks and a remainder for
    /// each width), for the three tile transforms: the same arithmetic per channel whatever the CPU. And each
    /// writes every value of its buffer, as `vec_by_chunks_uninit` requires (edge tiles included: 7 × 10 maps).
    #[test]
    fn tile_transforms_agree_across_vector_widths() {
        fn run_with(mut kernel: impl LaneKernel, lanes: usize) {
            match lanes {
                1 => kernel.run::<1>(),
                4 => kernel.run::<4>(),
                8 => kernel.run::<8>(),
                _ => kernel.run::<16>(),
            }
        }
        // NaN where a kernel failed to write (which `vec_by_chunks_uninit` relies on).
        let widths = |len: usize, run: &dyn Fn(&mut [MaybeUninit<f32>], usize)| {
            [1, 4, 8, 16].map(|lanes| {
                let mut out = vec![MaybeUninit::new(f32::NAN); len];
                run(&mut out, lanes);
                // SAFETY: every value was initialized (NaN) above.
                out.into_iter().map(|v| unsafe { v.assume_init() }).collect::<Vec<f32>>()
            })
        };
        let dims @ (_, h, w, c) = (2, 7, 10, 19);
        let (x, tw, at) = (random(2 * h * w * c, 4), w.div_ceil(4), TileRow { dims, image: 1, tile_row: 1 });
        let block = 36 * c;
        let inputs = widths(tw * block, &|dst, lanes| {
            run_with(MapToTiles::<InputTransform<F4>> { map: &x, at, m: 4, shift: 1, dst, transform: PhantomData }, lanes)
        });
        let mt = random(2 * h.div_ceil(4) * tw * block, 5);
        let outputs = widths(4 * w * c, &|rows, lanes| run_with(OutputRows::<F4> { mt: &mt, at, rows, formulas: PhantomData }, lanes));
        let adjoints = widths(tw * block, &|dst, lanes| {
            run_with(MapToTiles::<AdjointTransform<F4>> { map: &x, at, m: 4, shift: 0, dst, transform: PhantomData }, lanes)
        });
        for (name, results) in [("input", inputs), ("output", outputs), ("output adjoint", adjoints)] {
            assert!(results[0].iter().all(|v| v.is_finite()), "{name}: values left unwritten");
            for (width, result) in [4, 8, 16].iter().zip(&results[1..]) {
                assert!(result == &results[0], "{name}: {width} lanes differ from one");
            }
        }
    }
}
