//! im2col for channels-last maps as a candle custom op with a backward pass (col2im), for the CPU.
//!
//! Output row `(b, oy, ox)` holds entry `c·k² + ky·k + kx` = channel `c` of input pixel
//! `(oy·s + ky − p, ox·s + kx − p)` (zero outside): PyTorch's `(out, in, kh, kw)` weight order, so the
//! convolution is one matmul with the weight as stored, viewed `(out, in·k²)` and transposed — no per-pass
//! weight copy (which would cost as much as the convolution itself at small image sizes). candle's own
//! conv2d on CPU works on channels-first maps and transposes its result; this keeps activations
//! channels-last (token-major for ACT's encoder) throughout.

use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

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

    /// Input pixel of output `(oy, ox)` and kernel offset `(ky, kx)`, if inside the map.
    #[inline]
    fn source(&self, oy: usize, ox: usize, ky: usize, kx: usize, h: usize, w: usize) -> Option<(usize, usize)> {
        let iy = (oy * self.stride + ky).checked_sub(self.padding)?;
        let ix = (ox * self.stride + kx).checked_sub(self.padding)?;
        (iy < h && ix < w).then_some((iy, ix))
    }
}

fn f32_slice<'a>(storage: &'a CpuStorage, layout: &Layout, op: &str) -> Result<&'a [f32]> {
    let CpuStorage::F32(data) = storage else { candle_core::bail!("{op}: only f32 is supported") };
    let Some((start, end)) = layout.contiguous_offsets() else { candle_core::bail!("{op}: the input must be contiguous") };
    Ok(&data[start..end])
}

impl CustomOp1 for Im2Col {
    fn name(&self) -> &'static str {
        "im2col-nhwc"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(storage, layout, self.name())?;
        let (b, h, w, c) = layout.shape().dims4()?;
        let (ho, wo) = self.out_size(h, w);
        let kk = self.k * self.k;
        let row = kk * c;
        let total = b * ho * wo * row;
        // Every entry is written exactly once below (zero outside the map), so the buffer is not zero-filled
        // first: that fill was a pass as large as the whole im2col.
        let mut out: Vec<f32> = Vec::with_capacity(total);
        let zeros = vec![0f32; c];
        out.spare_capacity_mut()[..total].par_chunks_mut(wo * row).enumerate().for_each(|(by, dst)| {
            let (bi, oy) = (by / ho, by % ho);
            let mut sources: Vec<&[f32]> = vec![&zeros; kk];
            for (ox, out_row) in dst.chunks_exact_mut(row).enumerate() {
                for ky in 0..self.k {
                    for kx in 0..self.k {
                        sources[ky * self.k + kx] = match self.source(oy, ox, ky, kx, h, w) {
                            Some((iy, ix)) => &x[((bi * h + iy) * w + ix) * c..][..c],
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
        });
        // SAFETY: the chunks above cover `out[..total]` (b·ho rows of wo·row entries each), and each entry
        // of each chunk is written once.
        unsafe { out.set_len(total) };
        Ok((CpuStorage::F32(out), Shape::from((b, ho, wo, row))))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        let (b, h, w, c) = arg.dims4()?;
        let col2im = Col2Im { op: *self, b, h, w, c };
        Ok(Some(grad_res.contiguous()?.apply_op1_no_bwd(&col2im)?))
    }
}

/// The adjoint of [`Im2Col`]: sums each column entry back into its input pixel.
struct Col2Im {
    op: Im2Col,
    b: usize,
    h: usize,
    w: usize,
    c: usize,
}

impl CustomOp1 for Col2Im {
    fn name(&self) -> &'static str {
        "col2im-nhwc"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let g = f32_slice(storage, layout, self.name())?;
        let Col2Im { op, b, h, w, c } = *self;
        let (ho, wo) = op.out_size(h, w);
        let kk = op.k * op.k;
        let row = kk * c;
        let mut out = vec![0f32; b * h * w * c];
        // Parallel over images; within one, output pixels overlap, so accumulate sequentially.
        out.par_chunks_mut(h * w * c).enumerate().for_each(|(bi, dst)| {
            for oy in 0..ho {
                for ox in 0..wo {
                    let base = ((bi * ho + oy) * wo + ox) * row;
                    for ky in 0..op.k {
                        for kx in 0..op.k {
                            if let Some((iy, ix)) = op.source(oy, ox, ky, kx, h, w) {
                                let offset = base + ky * op.k + kx;
                                let d = (iy * w + ix) * c;
                                for (ci, o) in dst[d..d + c].iter_mut().enumerate() {
                                    *o += g[offset + ci * kk];
                                }
                            }
                        }
                    }
                }
            }
        });
        Ok((CpuStorage::F32(out), Shape::from((b, h, w, c))))
    }
}
