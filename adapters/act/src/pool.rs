//! ResNet's stem max-pool (3×3, stride 2, padding 1) on contiguous channels-last f32 maps on the CPU, as a
//! candle custom op with a backward pass.
//!
//! Written with tensor ops it is a padded copy and nine strided `maximum`s, and in training candle's
//! backward adds a comparison mask, a select and a zero-filled accumulator for each of them: about forty
//! passes over the largest map of the network. This is one pass forward and one backward, which sends each
//! output's gradient to the first maximum of its window in row-major order, as PyTorch's CPU kernel does.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use maq::nn::cpu::{f32_values, storage_f32_values, vec_by_chunks};

/// Output side of the pool for an input side.
pub fn pooled_size(side: usize) -> usize {
    (side + 2 - 3) / 2 + 1
}

/// The input rows (or columns) of output row `o` inside a map of `side` rows.
fn window(o: usize, side: usize) -> std::ops::Range<usize> {
    (2 * o).saturating_sub(1)..(2 * o + 2).min(side)
}

/// `(b, h, w, c) → (b, ⌊(h − 1)/2⌋ + 1, ⌊(w − 1)/2⌋ + 1, c)`.
pub struct MaxPool3x3S2;

impl CustomOp1 for MaxPool3x3S2 {
    fn name(&self) -> &'static str {
        "max-pool-3x3-s2-nhwc"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = f32_values(storage, layout, self.name())?;
        let (b, h, w, c) = layout.shape().dims4()?;
        let (ho, wo) = (pooled_size(h), pooled_size(w));
        let mut out = vec![f32::NEG_INFINITY; b * ho * wo * c];
        out.par_chunks_mut(wo * c).enumerate().for_each(|(row, dst)| {
            let (bi, oy) = (row / ho, row % ho);
            for (ox, pixel) in dst.chunks_exact_mut(c).enumerate() {
                for iy in window(oy, h) {
                    for ix in window(ox, w) {
                        let src = &x[((bi * h + iy) * w + ix) * c..][..c];
                        for (m, &v) in pixel.iter_mut().zip(src) {
                            // `>` keeps the first maximum; NaN propagates as in PyTorch. A select, not a
                            // branch, so the loop over channels vectorizes.
                            *m = if v > *m || v.is_nan() { v } else { *m };
                        }
                    }
                }
            }
        });
        Ok((CpuStorage::F32(out), Shape::from((b, ho, wo, c))))
    }

    fn bwd(&self, x: &Tensor, pooled: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(x.apply_op2_no_bwd(&grad.contiguous()?, &MaxPoolGrad { pooled: pooled.clone() })?))
    }
}

/// `(x, ∂pooled) → ∂x` of [`MaxPool3x3S2`], given the pooled map.
struct MaxPoolGrad {
    pooled: Tensor,
}

impl CustomOp2 for MaxPoolGrad {
    fn name(&self) -> &'static str {
        "max-pool-3x3-s2-nhwc-backward"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let (x, grad) = (f32_values(s1, l1, self.name())?, f32_values(s2, l2, self.name())?);
        let (storage, layout) = self.pooled.storage_and_layout();
        let pooled = storage_f32_values(&storage, layout, self.name())?;
        let (b, h, w, c) = l1.shape().dims4()?;
        let (ho, wo) = (pooled_size(h), pooled_size(w));
        if l2.shape().dims() != [b, ho, wo, c] || pooled.len() != grad.len() {
            candle_core::bail!("{}: gradient {:?} for a ({b}, {h}, {w}, {c}) input", self.name(), l2.shape())
        }
        // Windows overlap, so each image is accumulated by one thread.
        let out = vec_by_chunks(b * h * w * c, h * w * c, |bi, dx| {
            // Per channel, the gradient not yet sent: the first maximum takes it and leaves zero for the
            // rest. Selects rather than branches, so the loop over channels vectorizes: a branch per channel
            // took 13× the time (perf, batch 8 at 96×128).
            let mut pending = vec![0f32; c];
            for oy in 0..ho {
                for ox in 0..wo {
                    let at = ((bi * ho + oy) * wo + ox) * c;
                    let max = &pooled[at..at + c];
                    pending.copy_from_slice(&grad[at..at + c]);
                    for iy in window(oy, h) {
                        for ix in window(ox, w) {
                            let src = &x[((bi * h + iy) * w + ix) * c..][..c];
                            let d = &mut dx[(iy * w + ix) * c..][..c];
                            for (((d, p), &v), &m) in d.iter_mut().zip(pending.iter_mut()).zip(src).zip(max) {
                                let first_max = (v == m) | v.is_nan(); // `|`: `||` would branch
                                *d += if first_max { *p } else { 0.0 };
                                *p = if first_max { 0.0 } else { *p };
                            }
                        }
                    }
                }
            }
        });
        Ok((CpuStorage::F32(out), Shape::from((b, h, w, c))))
    }
}
