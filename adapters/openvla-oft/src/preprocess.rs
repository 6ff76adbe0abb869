//! OpenVLA-OFT's image preprocessing (experiments/robot/openvla_utils.py `prepare_images_for_vla`), with
//! TensorFlow's numbers:
//!
//! 1. `resize_image_for_policy`: an image that is not already `size × size` is resized with
//!    `tf.image.resize(method="lanczos3", antialias=True)`, then rounded (half to even) and clipped to uint8.
//!    The reference first round-trips the image through JPEG (as its RLDS data was stored); that lossy step
//!    depends on libjpeg's encoder and is not reproduced here.
//! 2. `center_crop_image` (when the policy was trained with random crops, as the released ones were): the
//!    uint8 image as float in `[0, 1]`, `tf.image.crop_and_resize` (bilinear) of the centered box covering
//!    90 % of the area (side √0.9), back to `size × size`, then `convert_image_dtype` to uint8 (× 255.5,
//!    truncated).
//!
//! The result, divided by 255 (PyTorch's `ToTensor`), is what the model's per-tower normalization reads; the
//! processor's own resize is a no-op at this size.

use candle_core::{Device, Tensor};

use crate::{Error, Result};

/// The area fraction OpenVLA-OFT's center crop keeps.
pub const CENTER_CROP_AREA: f32 = 0.9;

/// An RGB image, row-major `(height, width, 3)` uint8.
#[derive(Debug, Clone, PartialEq)]
pub struct RgbImage {
    pub height: usize,
    pub width: usize,
    pub pixels: Vec<u8>,
}

impl RgbImage {
    pub fn new(height: usize, width: usize, pixels: Vec<u8>) -> Result<Self> {
        if height == 0 || width == 0 || pixels.len() != height * width * 3 {
            return Err(Error::Input(format!("an RGB image of {height}×{width} needs {} bytes, got {}", height * width * 3, pixels.len())));
        }
        Ok(Self { height, width, pixels })
    }

    /// `(3, H, W)` f32 in `[0, 1]` (`ToTensor`).
    pub fn to_tensor(&self, device: &Device) -> Result<Tensor> {
        let t = Tensor::from_vec(self.pixels.clone(), (self.height, self.width, 3), device)?;
        Ok((t.permute((2, 0, 1))?.to_dtype(candle_core::DType::F32)? / 255.0)?)
    }
}

/// TensorFlow's Lanczos kernel (`sampling_kernels.h`) with radius 3.
fn lanczos3(x: f32) -> f32 {
    // TensorFlow's kPI = 3.14159265359 rounds to this same f32.
    use std::f32::consts::PI;
    let x = x.abs();
    if x > 3.0 {
        return 0.0;
    }
    if x <= 1e-3 {
        return 1.0;
    }
    3.0 * (PI * x).sin() * (PI * x / 3.0).sin() / (PI * PI * x * x)
}

/// Per output index, the first input index and the normalized weights (`ComputeSpansCore` of
/// `scale_and_translate_op.cc`, no translation, antialiased).
fn spans(output_size: usize, input_size: usize) -> Vec<(usize, Vec<f32>)> {
    let scale = output_size as f32 / input_size as f32;
    let inv_scale = 1.0 / scale;
    let kernel_scale = inv_scale.max(1.0);
    let radius = 3.0 * kernel_scale;
    (0..output_size)
        .map(|x| {
            let sample = (x as f32 + 0.5) * inv_scale;
            let last = input_size as i64 - 1;
            let start = ((sample - radius - 0.5).ceil() as i64).clamp(0, last);
            let end = ((sample + radius - 0.5).floor() as i64).clamp(0, last) + 1;
            let mut weights: Vec<f32> = (start..end).map(|s| lanczos3((s as f32 + 0.5 - sample) / kernel_scale)).collect();
            let total: f32 = weights.iter().sum();
            if total.abs() >= 1000.0 * f32::MIN_POSITIVE {
                let inv = 1.0 / total;
                weights.iter_mut().for_each(|w| *w *= inv);
            }
            (start as usize, weights)
        })
        .collect()
}

/// `tf.image.resize(image, (height, width), method="lanczos3", antialias=True)`, rounded half to even and
/// clipped to uint8. Columns are resampled first, then rows, in f32, as TensorFlow does.
pub fn resize_lanczos3(image: &RgbImage, height: usize, width: usize) -> Result<RgbImage> {
    if height == 0 || width == 0 {
        return Err(Error::Input(format!("cannot resize to {height}×{width}")));
    }
    let (h, w) = (image.height, image.width);
    let cols = spans(width, w);
    let rows = spans(height, h);
    let mut horizontal = vec![0f32; h * width * 3];
    for y in 0..h {
        for (x, (start, weights)) in cols.iter().enumerate() {
            for c in 0..3 {
                let mut acc = 0f32;
                for (i, wt) in weights.iter().enumerate() {
                    acc += wt * image.pixels[(y * w + start + i) * 3 + c] as f32;
                }
                horizontal[(y * width + x) * 3 + c] = acc;
            }
        }
    }
    let mut out = vec![0u8; height * width * 3];
    for (y, (start, weights)) in rows.iter().enumerate() {
        for x in 0..width {
            for c in 0..3 {
                let mut acc = 0f32;
                for (i, wt) in weights.iter().enumerate() {
                    acc += wt * horizontal[((start + i) * width + x) * 3 + c];
                }
                out[(y * width + x) * 3 + c] = acc.round_ties_even().clamp(0.0, 255.0) as u8;
            }
        }
    }
    RgbImage::new(height, width, out)
}

/// `center_crop_image`: the centered box of `area` (a fraction of the image) through
/// `tf.image.crop_and_resize` (bilinear) back to the image's size, as uint8.
pub fn center_crop(image: &RgbImage, area: f32) -> Result<RgbImage> {
    if !(area > 0.0 && area <= 1.0) {
        return Err(Error::Input(format!("the center crop keeps a fraction of the area in (0, 1], got {area}")));
    }
    let (h, w) = (image.height, image.width);
    // The box as TensorFlow computes it in f32: side √area, offset (1 − side) / 2.
    let side = area.sqrt().clamp(0.0, 1.0);
    let lo = (1.0 - side) / 2.0;
    let hi = lo + side;
    let to_float = (1.0f64 / 255.0) as f32;
    let pixel = |y: usize, x: usize, c: usize| image.pixels[(y * w + x) * 3 + c] as f32 * to_float;
    // `crop_and_resize_op.cc`: in = y1 · (H − 1) + i · (y2 − y1)(H − 1)/(crop − 1).
    let coords = |n: usize| -> Vec<(usize, usize, f32)> {
        let step = if n > 1 { (hi - lo) * (n - 1) as f32 / (n - 1) as f32 } else { 0.0 };
        (0..n)
            .map(|i| {
                let v = if n > 1 { lo * (n - 1) as f32 + i as f32 * step } else { 0.5 * (lo + hi) * (n - 1) as f32 };
                let (a, b) = (v.floor(), v.ceil());
                (a as usize, (b as usize).min(n - 1), v - a)
            })
            .collect()
    };
    let (ys, xs) = (coords(h), coords(w));
    let mut out = vec![0u8; h * w * 3];
    for (oy, &(top, bottom, y_lerp)) in ys.iter().enumerate() {
        for (ox, &(left, right, x_lerp)) in xs.iter().enumerate() {
            for c in 0..3 {
                let t = pixel(top, left, c) + (pixel(top, right, c) - pixel(top, left, c)) * x_lerp;
                let b = pixel(bottom, left, c) + (pixel(bottom, right, c) - pixel(bottom, left, c)) * x_lerp;
                let v = (t + (b - t) * y_lerp).clamp(0.0, 1.0);
                // convert_image_dtype(float → uint8, saturate): × (255 + 0.5), truncated.
                out[(oy * w + ox) * 3 + c] = (v * 255.5).min(255.0) as u8;
            }
        }
    }
    RgbImage::new(h, w, out)
}

/// `prepare_images_for_vla` for one camera image: resized to `size × size` unless it already is, then the
/// 90 %-area center crop when `center_crop_enabled`. Returns `(3, size, size)` f32 in `[0, 1]`.
pub fn prepare_image(image: &RgbImage, size: usize, center_crop_enabled: bool, device: &Device) -> Result<Tensor> {
    let resized = if image.height == size && image.width == size { image.clone() } else { resize_lanczos3(image, size, size)? };
    let ready = if center_crop_enabled { center_crop(&resized, CENTER_CROP_AREA)? } else { resized };
    ready.to_tensor(device)
}

/// [`prepare_image`] for a batch of camera images `(B, 3, H, W)`: uint8, or float in `[0, 1]` (taken as the
/// uint8 pixels they came from, `round(x · 255)`, since the reference works on uint8 images). Returns
/// `(B, 3, size, size)` f32 in `[0, 1]` on the input's device.
pub fn prepare_images(images: &Tensor, size: usize, center_crop_enabled: bool) -> Result<Tensor> {
    let (_, c, h, w) =
        images.dims4().map_err(|_| Error::Input(format!("camera images have shape {:?}, expected (B, 3, H, W)", images.dims())))?;
    if c != 3 {
        return Err(Error::Input(format!("camera images have {c} channels, expected 3 (RGB)")));
    }
    let bytes = match images.dtype() {
        candle_core::DType::U8 => images.clone(),
        _ => (images.to_dtype(candle_core::DType::F32)?.clamp(0f32, 1f32)? * 255.0)?.round()?.to_dtype(candle_core::DType::U8)?,
    };
    // (B, 3, H, W) → (B, H, W, 3) rows of pixels, as the reference's numpy images are laid out.
    let hwc = bytes.permute((0, 2, 3, 1))?.contiguous()?.to_device(&Device::Cpu)?.flatten_all()?.to_vec1::<u8>()?;
    let out = hwc
        .chunks_exact(h * w * 3)
        .map(|pixels| prepare_image(&RgbImage::new(h, w, pixels.to_vec())?, size, center_crop_enabled, images.device()))
        .collect::<Result<Vec<_>>>()?;
    Ok(Tensor::stack(&out, 0)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn constant_images_stay_constant_and_bad_sizes_are_rejected() -> Result<()> {
        let img = RgbImage::new(7, 9, vec![200; 7 * 9 * 3])?;
        assert!(resize_lanczos3(&img, 5, 4)?.pixels.iter().all(|&p| p == 200));
        assert!(center_crop(&img, 0.9)?.pixels.iter().all(|&p| p == 200));
        assert!(RgbImage::new(2, 2, vec![0; 5]).is_err());
        assert!(center_crop(&img, 1.5).is_err());
        let t = prepare_image(&img, 4, true, &Device::Cpu)?;
        assert_eq!(t.dims(), [3, 4, 4]);
        Ok(())
    }
}
