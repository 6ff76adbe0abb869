//! The convolution of ResNet on channels-last f32 maps on the CPU, as one candle custom op: im2col, then one
//! gemm with the weight as stored, backward by gemms and col2im; or, for the stride-1 3×3 convolutions on
//! maps large enough to pay for it, Winograd's algorithm ([`crate::winograd`]), as [`ConvAlgorithm::choose`]
//! decides.
//!
//! im2col row `(b, oy, ox)` holds entry `c·k² + ky·k + kx` = channel `c` of input pixel
//! `(oy·s + ky − p, ox·s + kx − p)` (zero outside): PyTorch's `(out, in, kh, kw)` weight order, so the
//! convolution multiplies by the weight viewed `(out, in·k²)` and transposed — no per-pass weight copy
//! (which would cost as much as the convolution itself at small image sizes). candle's own conv2d on CPU
//! works on channels-first maps and transposes its result; this keeps activations channels-last
//! (token-major for ACT's encoder) throughout.
//!
//! One op rather than im2col + matmul nodes: candle's backward gives every node a zero-filled gradient
//! accumulator and adds into it, which for the im2col matrix (k² times the input) was two extra passes
//! over the largest buffer of the step. Here the column gradient goes straight into col2im.

use std::mem::MaybeUninit;
use std::sync::Arc;

use candle_core::{CpuStorage, CustomOp2, Layout, Result, Shape, Tensor};
use maq::nn::cpu::{f32_values, matmul_add, matmul_append, matmul_weight_t, storage_f32_values, vec_by_chunks, MatRef};
use rayon::prelude::*;

use crate::winograd::{Winograd, F2X2_3X3, F4X4_3X3};

/// The largest im2col buffer a convolution builds at once (see [`Im2Col::images_per_chunk`]): past it, the
/// batch is taken in chunks of whole images. Large enough that each chunk's product stays efficient.
pub const COLUMN_BUDGET: usize = 64 << 20;

#[derive(Debug, Clone, Copy)]
pub struct Im2Col {
    pub k: usize,
    pub stride: usize,
    pub padding: usize,
}

impl Im2Col {
    pub fn out_size(&self, h: usize, w: usize) -> (usize, usize) {
        ((h + 2 * self.padding - self.k) / self.stride + 1, (w + 2 * self.padding - self.k) / self.stride + 1)
    }

    /// Images per im2col chunk: a convolution builds its column matrix for this many images at a time, so
    /// that the buffer stays within `budget` bytes ([`COLUMN_BUDGET`]; the stem's columns for 8 images at 480×640 would be
    /// 361 MB, in the forward pass and again in backward, on top of everything the step keeps alive).
    pub fn images_per_chunk(&self, (h, w, c): (usize, usize, usize), budget: usize) -> usize {
        let (ho, wo) = self.out_size(h, w);
        let bytes_per_image = ho * wo * self.k * self.k * c * std::mem::size_of::<f32>();
        (budget / bytes_per_image.max(1)).max(1)
    }

    /// Input pixel of output `(oy, ox)` and kernel offset `(ky, kx)`, if inside the map.
    #[inline]
    fn source(&self, oy: usize, ox: usize, ky: usize, kx: usize, h: usize, w: usize) -> Option<(usize, usize)> {
        let iy = (oy * self.stride + ky).checked_sub(self.padding)?;
        let ix = (ox * self.stride + kx).checked_sub(self.padding)?;
        (iy < h && ix < w).then_some((iy, ix))
    }

    /// The `(b·ho·wo, k²·c)` im2col matrix of the contiguous `(b, h, w, c)` map `x`, one output row
    /// `(b, oy)` per task. Maps of few channels (the stem's camera image) take the `k` input rows under
    /// each output row as channel-major planes ([`Self::plane_row`]), others gather each entry from its
    /// input pixel ([`Self::gathered_row`]): the same matrix either way. `callgrind`, one forward of the
    /// 7×7 stem: its rows took 59.5M → 10.3M instructions from planes at batch 8 × 96×128, 187.8M → 32.2M
    /// at 1 × 480×640; planes made one forward of a stride-2 3×3 convolution of 64 channels 16M more.
    fn columns(&self, x: &[f32], (b, h, w, c): (usize, usize, usize, usize)) -> Vec<f32> {
        /// Up to this many channels, columns are built from planes: measured at 3 (an RGB image) and 64
        /// (ResNet's narrowest layers); ResNet has no map in between.
        const PLANES_MAX_CHANNELS: usize = 4;
        let (ho, wo) = self.out_size(h, w);
        let total = b * ho * wo * self.k * self.k * c;
        // Every entry is written exactly once below, so the buffer is not zero-filled first: that fill was a
        // pass as large as the whole im2col.
        let mut out: Vec<f32> = Vec::with_capacity(total);
        out.spare_capacity_mut()[..total].par_chunks_mut(wo * self.k * self.k * c).enumerate().for_each(|(by, dst)| {
            let (bi, oy) = (by / ho, by % ho);
            let image = &x[bi * h * w * c..][..h * w * c];
            if c <= PLANES_MAX_CHANNELS {
                self.plane_row(image, (h, w, c), oy, dst)
            } else {
                self.gathered_row(image, (h, w, c), oy, dst)
            }
        });
        // SAFETY: the chunks above cover `out[..total]` (b·ho rows of wo·k²·c entries each), and each row
        // function writes each entry of its chunk once.
        unsafe { out.set_len(total) };
        out
    }

    /// Output row `oy` of the columns of one `(h, w, c)` image, entry by entry: for each output pixel, the
    /// `k²` input pixels under the kernel (zero outside the map) are looked up once and read side by side.
    fn gathered_row(&self, image: &[f32], (h, w, c): (usize, usize, usize), oy: usize, dst: &mut [MaybeUninit<f32>]) {
        let kk = self.k * self.k;
        let zeros = vec![0f32; c];
        let mut sources: Vec<&[f32]> = vec![&zeros; kk];
        for (ox, out_row) in dst.chunks_exact_mut(kk * c).enumerate() {
            for ky in 0..self.k {
                for kx in 0..self.k {
                    sources[ky * self.k + kx] = match self.source(oy, ox, ky, kx, h, w) {
                        Some((iy, ix)) => &image[(iy * w + ix) * c..][..c],
                        None => &zeros,
                    };
                }
            }
            // Entry `ci·k² + offset`: written in order, reading the k² source pixels side by side.
            for (ci, entries) in out_row.chunks_exact_mut(kk).enumerate() {
                for (entry, src) in entries.iter_mut().zip(&sources) {
                    entry.write(src[ci]);
                }
            }
        }
    }

    /// Output row `oy` of the columns of one `(h, w, c)` image, from the `k` input rows under it copied
    /// channel-major and zero-padded (`planes[ky][ci][p + ix]`): each run of `k` entries (one `ci` and `ky`,
    /// every `kx`) is then `k` adjacent plane values, with no bounds to check per kernel offset.
    fn plane_row(&self, image: &[f32], (h, w, c): (usize, usize, usize), oy: usize, dst: &mut [MaybeUninit<f32>]) {
        let (k, stride, padding) = (self.k, self.stride, self.padding);
        // Output column `ox` reads padded columns `ox·s .. ox·s + k`, all below `w + 2p`.
        let plane_len = w + 2 * padding;
        // Zero where the kernel overhangs the map: the padding columns, and whole rows above or below it.
        let mut planes = vec![0f32; k * c * plane_len];
        for (ky, rows) in planes.chunks_exact_mut(c * plane_len).enumerate() {
            let Some(iy) = (oy * stride + ky).checked_sub(padding).filter(|&iy| iy < h) else { continue };
            for (ix, pixel) in image[iy * w * c..][..w * c].chunks_exact(c).enumerate() {
                for (ci, &v) in pixel.iter().enumerate() {
                    rows[ci * plane_len + padding + ix] = v;
                }
            }
        }
        for (ox, out_row) in dst.chunks_exact_mut(k * k * c).enumerate() {
            // Entry `ci·k² + ky·k + kx` is `planes[ky][ci][ox·s + kx]`.
            for (ci, entries) in out_row.chunks_exact_mut(k * k).enumerate() {
                for (ky, run) in entries.chunks_exact_mut(k).enumerate() {
                    let src = &planes[(ky * c + ci) * plane_len + ox * stride..][..k];
                    for (entry, &v) in run.iter_mut().zip(src) {
                        entry.write(v);
                    }
                }
            }
        }
    }

    /// The adjoint of [`Self::columns`]: each entry of the `(b·ho·wo, k²·c)` column gradient `g` summed back
    /// into its input pixel of the `(b, h, w, c)` map.
    fn columns_adjoint(&self, g: &[f32], (b, h, w, c): (usize, usize, usize, usize)) -> Vec<f32> {
        let (ho, wo) = self.out_size(h, w);
        let kk = self.k * self.k;
        let row = kk * c;
        // Parallel over images; within one, output pixels overlap, so accumulate sequentially.
        vec_by_chunks(b * h * w * c, h * w * c, |bi, dst| {
            for oy in 0..ho {
                for ox in 0..wo {
                    let base = ((bi * ho + oy) * wo + ox) * row;
                    for ky in 0..self.k {
                        for kx in 0..self.k {
                            if let Some((iy, ix)) = self.source(oy, ox, ky, kx, h, w) {
                                let offset = base + ky * self.k + kx;
                                let d = (iy * w + ix) * c;
                                for (ci, o) in dst[d..d + c].iter_mut().enumerate() {
                                    *o += g[offset + ci * kk];
                                }
                            }
                        }
                    }
                }
            }
        })
    }
}

/// How [`Conv2dNhwc`] computes: one im2col product, or Winograd tiles (stride-1, padding-1 3×3 only).
#[derive(Debug, Clone, Copy)]
pub enum ConvAlgorithm {
    Im2Col,
    Winograd(&'static Winograd),
}

impl ConvAlgorithm {
    pub fn name(&self) -> &'static str {
        match self {
            Self::Im2Col => "im2col",
            Self::Winograd(winograd) => winograd.name,
        }
    }

    /// The cheaper algorithm for a convolution of `cin → cout` channels with `(b, ho, wo)` outputs;
    /// `transformed_each_pass` when the weight is trained (a constant weight's Winograd form is kept by its
    /// layer).
    ///
    /// The cost model, in units of `in · out` multiply-adds: a product over `rows` rows with a `k² · in · out`
    /// (im2col) or `α² · in · out` (Winograd) right-hand side costs `points · (rows + R)`, where `R` is the
    /// row-equivalent of reading and packing that right-hand side — larger once it no longer fits in cache,
    /// and dominant for small maps. Rows are output pixels for im2col and tiles for Winograd. Transforming a
    /// trained kernel adds `points · τ`, also larger from memory. The constants are fitted to
    /// `cargo run --release --example conv_bench` on ResNet18's layer shapes (2 cores, 32 MiB L3): for the
    /// shapes of batch-1 inference at 480×640 and 96×128 and of batch-8 training at 96×128 it picks the
    /// fastest measured algorithm or one within 6 % of it; its worst pick there is 21 % slower than the best
    /// (batch-8 inference of 6×8 layer3 maps).
    pub fn choose(geometry: Im2Col, (cin, cout): (usize, usize), (b, ho, wo): (usize, usize, usize), transformed_each_pass: bool) -> Self {
        // (R, τ) when the right-hand side fits in half the L3 cache, and when it streams from memory.
        const IN_CACHE: (usize, usize) = (16, 40);
        const FROM_MEMORY: (usize, usize) = (48, 75);
        const CACHED_BYTES: usize = 16 << 20;
        if (geometry.k, geometry.stride, geometry.padding) != (3, 1, 1) {
            return Self::Im2Col;
        }
        let cost = |points: usize, rows: usize, transformed: bool| {
            let (r, tau) = if points * cin * cout * 4 < CACHED_BYTES { IN_CACHE } else { FROM_MEMORY };
            points * (rows + r + if transformed { tau } else { 0 })
        };
        let winograd_cost = |w: &Winograd| {
            let (th, tw) = w.grid(ho, wo);
            cost(w.points(), b * th * tw, transformed_each_pass)
        };
        let best = [&F2X2_3X3, &F4X4_3X3].into_iter().min_by_key(|w| winograd_cost(w)).expect("two algorithms");
        if winograd_cost(best) < cost(9, b * ho * wo, false) {
            Self::Winograd(best)
        } else {
            Self::Im2Col
        }
    }
}

/// `(B, H, W, in) ⊛ (out, in, k, k) → (B, ho, wo, out)`: a bias-free convolution of a contiguous channels-last
/// f32 map with a contiguous PyTorch-layout weight.
#[derive(Debug, Clone)]
pub struct Conv2dNhwc {
    pub geometry: Im2Col,
    pub algorithm: ConvAlgorithm,
    /// The weight already in Winograd form (a constant weight's, transformed once and kept by its layer).
    pub transformed_weight: Option<Arc<Vec<f32>>>,
    /// The largest im2col buffer built at once, bytes ([`COLUMN_BUDGET`]).
    pub column_budget: usize,
}

impl Conv2dNhwc {
    pub fn new(geometry: Im2Col, algorithm: ConvAlgorithm, transformed_weight: Option<Arc<Vec<f32>>>) -> Self {
        Self { geometry, algorithm, transformed_weight, column_budget: COLUMN_BUDGET }
    }
}

impl CustomOp2 for Conv2dNhwc {
    fn name(&self) -> &'static str {
        "conv2d-nhwc"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let (x, weight) = (f32_values(s1, l1, self.name())?, f32_values(s2, l2, self.name())?);
        let (b, h, w, c) = l1.shape().dims4()?;
        let (cout, cin, kh, kw) = l2.shape().dims4()?;
        let k = self.geometry.k;
        if (cin, kh, kw) != (c, k, k) {
            candle_core::bail!("{}: weight {:?} for a {k}×{k} convolution of {c} channels", self.name(), l2.shape())
        }
        let (ho, wo) = self.geometry.out_size(h, w);
        if let ConvAlgorithm::Winograd(winograd) = self.algorithm {
            if (k, self.geometry.stride, self.geometry.padding) != (3, 1, 1) {
                candle_core::bail!("{}: Winograd computes 3×3 convolutions of stride 1 and padding 1, not {:?}", self.name(), self.geometry)
            }
            let owned;
            let u: &[f32] = match &self.transformed_weight {
                Some(u) if u.len() == cout * winograd.points() * cin => u,
                Some(u) => candle_core::bail!("{}: {} transformed weight values for a {:?} weight", self.name(), u.len(), l2.shape()),
                None => {
                    owned = winograd.transform_weight(weight, cout, cin, false);
                    &owned
                }
            };
            return Ok((CpuStorage::F32(winograd.conv(x, (b, h, w, c), u, cout)), Shape::from((b, ho, wo, cout))));
        }
        let pointwise = k == 1 && self.geometry.stride == 1 && self.geometry.padding == 0;
        let mut out = Vec::with_capacity(b * ho * wo * cout);
        if pointwise {
            matmul_weight_t(&mut out, x, weight, b * ho * wo, cout, c)?;
        } else {
            let chunk = self.geometry.images_per_chunk((h, w, c), self.column_budget);
            for (images, x) in x.chunks(chunk * h * w * c).enumerate().map(|(i, x)| (chunk.min(b - i * chunk), x)) {
                let cols = self.geometry.columns(x, (images, h, w, c));
                matmul_weight_t(&mut out, &cols, weight, images * ho * wo, cout, k * k * c)?;
            }
        }
        Ok((CpuStorage::F32(out), Shape::from((b, ho, wo, cout))))
    }

    fn bwd(&self, x: &Tensor, weight: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (b, h, w, c) = x.dims4()?;
        let (cout, _, _, _) = weight.dims4()?;
        let (ho, wo) = self.geometry.out_size(h, w);
        if grad.dims() != [b, ho, wo, cout] {
            candle_core::bail!("{}: gradient {:?} for a ({b}, {ho}, {wo}, {cout}) output", self.name(), grad.dims())
        }
        // The input's gradient only where something upstream needs it (not for the image into the stem).
        let needs_input_grad = x.track_op();
        let (x, weight, grad) = (x.contiguous()?, weight.contiguous()?, grad.contiguous()?);
        let ((xs, xl), (ws, wl), (gs, gl)) = (x.storage_and_layout(), weight.storage_and_layout(), grad.storage_and_layout());
        let op = "conv2d-nhwc backward";
        let (xv, wv, gv) = (storage_f32_values(&xs, xl, op)?, storage_f32_values(&ws, wl, op)?, storage_f32_values(&gs, gl, op)?);
        let (grad_x, grad_weight) = match self.algorithm {
            ConvAlgorithm::Winograd(winograd) => winograd.conv_backward(xv, wv, gv, (b, h, w, c), cout, needs_input_grad),
            ConvAlgorithm::Im2Col => self.im2col_backward(xv, wv, gv, (b, h, w, c), cout, needs_input_grad)?,
        };
        let grad_x = grad_x.map(|g| Tensor::from_vec(g, (b, h, w, c), x.device())).transpose()?;
        Ok((grad_x, Some(Tensor::from_vec(grad_weight, weight.dims(), weight.device())?)))
    }
}

impl Conv2dNhwc {
    /// The input gradient (when `needs_input_grad`) and the weight gradient of the im2col convolution from
    /// the output gradient `grad`, in the forward pass's chunks of images. The columns are recomputed rather
    /// than kept from the forward pass (one im2col is cheaper than holding k² copies of every input map for
    /// the whole step). The chunks' weight gradients are summed in place by the products themselves.
    fn im2col_backward(
        &self,
        x: &[f32],
        weight: &[f32],
        grad: &[f32],
        (b, h, w, c): (usize, usize, usize, usize),
        cout: usize,
        needs_input_grad: bool,
    ) -> Result<(Option<Vec<f32>>, Vec<f32>)> {
        let k = self.geometry.k;
        let (ho, wo) = self.geometry.out_size(h, w);
        let row = k * k * c;
        let pointwise = k == 1 && self.geometry.stride == 1 && self.geometry.padding == 0;
        let chunk = if pointwise { b.max(1) } else { self.geometry.images_per_chunk((h, w, c), self.column_budget) };
        let weight = MatRef::row_major(weight, cout, row)?;
        let mut grad_weight = Vec::with_capacity(cout * row);
        let mut grad_x_parts = Vec::new();
        for start in (0..b).step_by(chunk) {
            let images = chunk.min(b - start);
            let x = &x[start * h * w * c..][..images * h * w * c];
            let rows = images * ho * wo;
            let grad = MatRef::row_major(&grad[start * ho * wo * cout..][..rows * cout], rows, cout)?;
            let owned;
            let cols = match pointwise {
                true => x,
                false => {
                    owned = self.geometry.columns(x, (images, h, w, c));
                    &owned
                }
            };
            // ∂W (out, k²·in) = Σ over chunks of gradᵀ (out, rows) · columns (rows, k²·in).
            let cols = MatRef::row_major(cols, rows, row)?;
            match start {
                0 => matmul_append(&mut grad_weight, grad.t(), cols)?,
                _ => matmul_add(&mut grad_weight, grad.t(), cols)?,
            }
            // ∂columns (rows, k²·in) = grad (rows, out) · W (out, k²·in), summed back into the input pixels.
            if needs_input_grad {
                let mut grad_cols = Vec::new();
                matmul_append(&mut grad_cols, grad, weight)?;
                grad_x_parts.push(match pointwise {
                    true => grad_cols,
                    false => self.geometry.columns_adjoint(&grad_cols, (images, h, w, c)),
                });
            }
        }
        if b == 0 {
            grad_weight.resize(cout * row, 0.0);
        }
        let grad_x = match grad_x_parts.len() {
            0 if needs_input_grad => Some(Vec::new()), // an empty batch
            0 => None,
            1 => grad_x_parts.pop(),
            _ => Some(grad_x_parts.concat()),
        };
        Ok((grad_x, grad_weight))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    /// Both ways of building a row of columns give the same matrix (the convolution tests reach only one of
    /// them, by their channel count), at kernel sizes, strides and paddings that overhang every border,
    /// maps narrower than the kernel among them.
    #[test]
    fn planes_and_gathering_build_the_same_columns() {
        for (k, stride, padding) in [(7, 2, 3), (3, 1, 1), (3, 2, 1), (1, 2, 0), (1, 1, 0), (5, 3, 1)] {
            let geometry = Im2Col { k, stride, padding };
            for (h, w, c) in [(11, 9, 3), (4, 3, 1), (6, 13, 5)] {
                if h + 2 * padding < k || w + 2 * padding < k {
                    continue;
                }
                let image: Vec<f32> = (0..h * w * c).map(|i| (i as f32 * 0.37).sin()).collect();
                let (ho, wo) = geometry.out_size(h, w);
                let row_len = wo * k * k * c;
                for oy in 0..ho {
                    let build = |planes: bool| -> Vec<f32> {
                        let mut row = vec![MaybeUninit::new(f32::NAN); row_len];
                        match planes {
                            true => geometry.plane_row(&image, (h, w, c), oy, &mut row),
                            false => geometry.gathered_row(&image, (h, w, c), oy, &mut row),
                        }
                        // SAFETY: every entry was initialised (NaN) before the row functions wrote it.
                        row.into_iter().map(|v| unsafe { v.assume_init() }).collect()
                    };
                    let (from_planes, gathered) = (build(true), build(false));
                    assert!(gathered.iter().all(|v| v.is_finite()), "k{k} s{stride} p{padding} {h}×{w}×{c}: an entry left unwritten");
                    assert_eq!(from_planes, gathered, "k{k} s{stride} p{padding} {h}×{w}×{c}, output row {oy}");
                }
            }
        }
    }

    /// Taking the batch in chunks of images (as large maps do) gives the whole-batch result, forward and
    /// both gradients, also with an uneven last chunk.
    #[test]
    fn chunked_columns_match_the_whole_batch() -> Result<()> {
        let dev = Device::Cpu;
        for (k, stride, padding) in [(7, 2, 3), (3, 2, 1), (3, 1, 1), (1, 2, 0)] {
            let geometry = Im2Col { k, stride, padding };
            let x = Var::randn(0f32, 1.0, (5, 11, 9, 4), &dev)?;
            let weight = Var::randn(0f32, 0.3, (6, 4, k, k), &dev)?;
            let whole = Conv2dNhwc::new(geometry, ConvAlgorithm::Im2Col, None);
            // Two images' columns per chunk: chunks of 2, 2 and 1.
            let (ho, wo) = geometry.out_size(11, 9);
            let per_image = ho * wo * k * k * 4 * std::mem::size_of::<f32>();
            let chunked = Conv2dNhwc { column_budget: 2 * per_image, ..whole.clone() };
            assert_eq!(geometry.images_per_chunk((11, 9, 4), chunked.column_budget), 2);
            let (a, b) = (x.as_tensor().apply_op2(&weight, whole)?, x.as_tensor().apply_op2(&weight, chunked)?);
            let max_diff = |a: &Tensor, b: &Tensor| -> Result<f32> { (a - b)?.abs()?.max_all()?.to_scalar::<f32>() };
            // The same sums; gemm may block a shorter product differently, so not always bit for bit.
            assert!(max_diff(&a, &b)? < 1e-5, "k{k} s{stride}: forward differs by {}", max_diff(&a, &b)?);
            let target = Tensor::randn(0f32, 1.0, a.dims(), &dev)?;
            let (ga, gb) = ((&a * &target)?.sum_all()?.backward()?, (&b * &target)?.sum_all()?.backward()?);
            for (name, v) in [("input", &x), ("weight", &weight)] {
                let d = max_diff(ga.get(v).expect("gradient"), gb.get(v).expect("chunked gradient"))?;
                assert!(d < 1e-4, "k{k} s{stride}: {name} gradient differs by {d}");
            }
        }
        Ok(())
    }
}
