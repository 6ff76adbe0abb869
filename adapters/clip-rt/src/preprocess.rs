//! Camera images `(B, 3, H, W)` in `[0, 1]` to the tower's input: resized when their size differs, then
//! normalized with the config's pixel statistics (OpenAI CLIP's for CLIP-RT+).
//!
//! The resize is bicubic with PIL's kernel (a = −0.5) and, when shrinking, PIL's antialiasing (the kernel
//! widened by the scale factor): what torchvision's `Resize(S, BICUBIC, antialias=True)` computes on float
//! tensors, matched in the tests. With open_clip's `resize_mode = shortest` the shorter side goes to S and the
//! center S × S is kept (`Resize(S)` + `CenterCrop(S)`); `squash` resizes both sides to S. CLIP-RT+'s own
//! pipeline applies this to 8-bit PIL images (LIBERO's 224 px frames → 378 px), rounding to 8 bits after each
//! pass; on float input the difference is below 1/255.
//!
//! Both passes are matrix products with precomputed weights, `out = R_h · x · R_wᵀ`: device-agnostic and
//! differentiable.

use candle_core::{DType, Device, Tensor};

use crate::config::ResizeMode;
use crate::{Error, Result};

/// PIL's bicubic kernel with a = −0.5.
fn bicubic(x: f64) -> f64 {
    const A: f64 = -0.5;
    let x = x.abs();
    if x < 1.0 {
        ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        (((x - 5.0) * x + 8.0) * x - 4.0) * A
    } else {
        0.0
    }
}

/// The `(out, inp)` matrix resampling a line of `inp` pixels to `out` (PIL's `precompute_coeffs`), keeping
/// output rows `keep.0 .. keep.0 + keep.1` (the crop).
fn resample_matrix(inp: usize, out: usize, keep: (usize, usize)) -> Vec<f32> {
    let scale = inp as f64 / out as f64;
    let filter_scale = scale.max(1.0);
    let support = 2.0 * filter_scale;
    let mut m = vec![0f32; keep.1 * inp];
    for (row, o) in (keep.0..keep.0 + keep.1).enumerate() {
        let center = (o as f64 + 0.5) * scale;
        // As PIL / torch: truncation toward zero, then clamped to the image.
        let lo = ((center - support + 0.5) as i64).max(0) as usize;
        let hi = ((center + support + 0.5) as i64).min(inp as i64) as usize;
        let weights: Vec<f64> = (lo..hi).map(|i| bicubic((i as f64 - center + 0.5) / filter_scale)).collect();
        let total: f64 = weights.iter().sum();
        for (i, w) in (lo..hi).zip(weights) {
            m[row * inp + i] = if total != 0.0 { (w / total) as f32 } else { 0.0 };
        }
    }
    m
}

/// Output size and crop offset of one axis: torchvision's `Resize(size)` keeps the aspect ratio with the
/// shorter side at `size` (`int(size · long / short)`), `CenterCrop` takes `round((n − size) / 2)` (Python's
/// round, ties to even).
fn axis_plan(len: usize, other: usize, size: usize, mode: ResizeMode) -> (usize, usize) {
    let resized = match mode {
        ResizeMode::Squash => size,
        ResizeMode::Shortest if len <= other => size,
        ResizeMode::Shortest => (size as f64 * len as f64 / other as f64) as usize,
    };
    let offset = ((resized - size) as f64 / 2.0).round_ties_even() as usize;
    (resized, offset)
}

/// Images `(B, 3, H, W)` resized (and center-cropped) to `(B, 3, size, size)`; unchanged at that size.
pub fn resize_images(images: &Tensor, size: usize, mode: ResizeMode) -> Result<Tensor> {
    let (b, c, h, w) = images.dims4()?;
    if (h, w) == (size, size) {
        return Ok(images.clone());
    }
    if h == 0 || w == 0 {
        return Err(Error::Input(format!("cannot resize an empty image of {h} × {w}")));
    }
    let dev: &Device = images.device();
    let (rh, top) = axis_plan(h, w, size, mode);
    let (rw, left) = axis_plan(w, h, size, mode);
    let mh = Tensor::from_vec(resample_matrix(h, rh, (top, size)), (size, h), dev)?; // (S, H)
    let mw = Tensor::from_vec(resample_matrix(w, rw, (left, size)), (size, w), dev)?; // (S, W)
    let x = images.to_dtype(DType::F32)?.reshape((b * c * h, w))?.matmul(&mw.t()?)?; // (B·3·H, S)
    let x = x.reshape((b * c, h, size))?.transpose(1, 2)?.reshape((b * c * size, h))?.matmul(&mh.t()?)?; // (B·3·S_w, S_h)
    Ok(x.reshape((b, c, size, size))?.transpose(2, 3)?.contiguous()?) // (B, 3, S, S)
}

/// `(x − mean) / std` per channel of `(B, 3, S, S)`.
pub fn normalize_pixels(images: &Tensor, mean: [f32; 3], std: [f32; 3]) -> Result<Tensor> {
    let dev = images.device();
    let mean = Tensor::new(&mean, dev)?.reshape((1, 3, 1, 1))?;
    let std = Tensor::new(&std, dev)?.reshape((1, 3, 1, 1))?;
    Ok(images.broadcast_sub(&mean)?.broadcast_div(&std)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_sum_to_one_and_identity_sizes_pass_through() -> Result<()> {
        for (inp, out) in [(40, 28), (20, 28), (224, 378), (378, 224)] {
            let m = resample_matrix(inp, out, (0, out));
            for row in m.chunks(inp) {
                assert!((row.iter().sum::<f32>() - 1.0).abs() < 1e-5);
            }
        }
        let x = Tensor::rand(0f32, 1.0, (1, 3, 28, 28), &Device::Cpu)?;
        let same = resize_images(&x, 28, ResizeMode::Shortest)?;
        assert_eq!((same - &x)?.abs()?.max_all()?.to_scalar::<f32>()?, 0.0);
        // A constant image stays constant; the shorter side sets the scale, the crop the other side.
        let flat = Tensor::full(0.25f32, (2, 3, 40, 52), &Device::Cpu)?;
        let r = resize_images(&flat, 28, ResizeMode::Shortest)?;
        assert_eq!(r.dims(), [2, 3, 28, 28]);
        assert!((r - 0.25)?.abs()?.max_all()?.to_scalar::<f32>()? < 1e-5);
        assert_eq!(axis_plan(52, 40, 28, ResizeMode::Shortest), (36, 4));
        assert_eq!(axis_plan(20, 17, 28, ResizeMode::Shortest), (32, 2));
        assert_eq!(axis_plan(37, 28, 28, ResizeMode::Shortest), (37, 4), "4.5 rounds to even");
        assert_eq!(axis_plan(52, 40, 28, ResizeMode::Squash), (28, 0));
        Ok(())
    }
}
