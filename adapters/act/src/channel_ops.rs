//! A convolution with the frozen batch norm and what follows it in a ResNet block as its epilogue, as candle
//! custom ops for channels-last f32 maps on the CPU: `relu?(conv(x)·scale + shift)` and
//! `relu(conv(x)·scale + shift + skip)`.
//!
//! Written with tensor ops, a batch norm + ReLU is three nodes (broadcast mul, broadcast add, relu); in
//! training candle's backward then makes about a dozen full-size passes for them, among them a gradient for
//! the constant scale that nobody reads and a zero-filled accumulator per node. These ops apply the affine
//! map in place on the convolution's output, so the map before the batch norm is never a graph node that
//! candle keeps until the backward pass ends (≈ 0.5 GB at batch 8 and 480×640), and their backward makes one
//! pass through the affine map before the convolution's own: the ReLU's mask comes from the output.

use std::sync::Arc;

use candle_core::{CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};

use maq::nn::cpu::{f32_values, for_each_chunk_mut, vec_by_chunks};

use crate::im2col::Conv2dNhwc;

/// Whole pixels of `channels` values, a quarter of one thread's share of `len`: a task's chunk of a map.
fn pixel_chunk(channels: usize, len: usize) -> usize {
    let share = len.div_ceil(rayon::current_num_threads() * 4);
    share.div_ceil(channels).max(1) * channels
}

/// `f(out_pixel, [input_pixel; N])` for each pixel of the chunk `dst` that starts at value `start`.
fn pixels_of_chunk<const N: usize>(
    start: usize,
    dst: &mut [f32],
    channels: usize,
    inputs: [&[f32]; N],
    f: &impl Fn(&mut [f32], [&[f32]; N]),
) {
    for (p, out_pixel) in dst.chunks_exact_mut(channels).enumerate() {
        let at = start + p * channels;
        f(out_pixel, inputs.map(|x| &x[at..at + channels]));
    }
}

/// Rewrites `out` pixel by pixel: `f(out_pixel, [input_pixel; N])` gets one pixel's `channels` values of the
/// output and of each input (so that its loops over channels vectorize), in parallel for large maps.
fn for_each_pixel<const N: usize>(channels: usize, out: &mut [f32], inputs: [&[f32]; N], f: impl Fn(&mut [f32], [&[f32]; N]) + Sync) {
    let chunk = pixel_chunk(channels, out.len());
    for_each_chunk_mut(out, chunk, |i, dst| pixels_of_chunk(i * chunk, dst, channels, inputs, &f));
}

/// A new map built pixel by pixel from `inputs`, as [`for_each_pixel`] rewrites one (each pixel zeroed first).
fn map_pixels<const N: usize>(channels: usize, inputs: [&[f32]; N], f: impl Fn(&mut [f32], [&[f32]; N]) + Sync) -> Vec<f32> {
    let chunk = pixel_chunk(channels, inputs[0].len());
    vec_by_chunks(inputs[0].len(), chunk, |i, dst| pixels_of_chunk(i * chunk, dst, channels, inputs, &f))
}

/// The per-channel affine map of a frozen batch norm (`x·scale + shift`).
#[derive(Debug, Clone)]
pub struct ChannelAffine {
    pub scale: Arc<Vec<f32>>,
    pub shift: Arc<Vec<f32>>,
}

impl ChannelAffine {
    fn check(&self, layout: &Layout, op: &str) -> Result<usize> {
        let c = *layout.shape().dims().last().unwrap_or(&0);
        if c != self.scale.len() {
            candle_core::bail!("{op}: {} channels for a batch norm of {}", c, self.scale.len())
        }
        Ok(c)
    }
}

/// The convolution's output as f32 values with its shape, checked against the batch norm's channels.
fn convolve(
    conv: &Conv2dNhwc,
    affine: &ChannelAffine,
    x: (&CpuStorage, &Layout),
    weight: (&CpuStorage, &Layout),
) -> Result<(Vec<f32>, Shape, usize)> {
    let (storage, shape) = conv.cpu_fwd(x.0, x.1, weight.0, weight.1)?;
    let CpuStorage::F32(out) = storage else { candle_core::bail!("conv2d-nhwc: a non-f32 output") };
    let c = affine.check(&Layout::contiguous(&shape), "conv2d-nhwc-batch-norm")?;
    Ok((out, shape, c))
}

/// `relu?(conv(x, weight)·scale + shift)`: a convolution ([`Conv2dNhwc`]) with its frozen batch norm (and the
/// ReLU after it) applied in place.
#[derive(Debug, Clone)]
pub struct ConvBatchNorm {
    pub conv: Conv2dNhwc,
    pub affine: ChannelAffine,
    pub relu: bool,
}

impl CustomOp2 for ConvBatchNorm {
    fn name(&self) -> &'static str {
        "conv2d-nhwc-batch-norm"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let (mut out, shape, c) = convolve(&self.conv, &self.affine, (s1, l1), (s2, l2))?;
        let (scale, shift, relu) = (&self.affine.scale, &self.affine.shift, self.relu);
        for_each_pixel(c, &mut out, [], |out, []| {
            for ((o, &s), &b) in out.iter_mut().zip(scale.iter()).zip(shift.iter()) {
                let y = *o * s + b;
                *o = if relu { y.max(0.0) } else { y };
            }
        });
        Ok((CpuStorage::F32(out), shape))
    }

    fn bwd(&self, x: &Tensor, weight: &Tensor, res: &Tensor, grad_res: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let op = GradThroughAffine { scale: Some(self.affine.scale.clone()), relu: self.relu };
        let grad_conv = grad_res.contiguous()?.apply_op2_no_bwd(&res.contiguous()?, &op)?;
        // The convolution's backward reads its input, weight and output gradient, never its output.
        self.conv.bwd(x, weight, res, &grad_conv)
    }
}

/// `relu(conv(x, weight)·scale + shift + skip)`: the end of a residual block, in place on the convolution's
/// output.
#[derive(Debug, Clone)]
pub struct ConvBatchNormAddRelu {
    pub conv: Conv2dNhwc,
    pub affine: ChannelAffine,
}

impl CustomOp3 for ConvBatchNormAddRelu {
    fn name(&self) -> &'static str {
        "conv2d-nhwc-batch-norm-add-relu"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (mut out, shape, c) = convolve(&self.conv, &self.affine, (s1, l1), (s2, l2))?;
        if l3.shape() != &shape {
            candle_core::bail!("{}: the convolution gives {:?}, the skip is {:?}", self.name(), shape, l3.shape())
        }
        let skip = f32_values(s3, l3, self.name())?;
        let (scale, shift) = (&self.affine.scale, &self.affine.shift);
        for_each_pixel(c, &mut out, [skip], |out, [skip]| {
            for (((o, &k), &s), &b) in out.iter_mut().zip(skip).zip(scale.iter()).zip(shift.iter()) {
                *o = (*o * s + b + k).max(0.0);
            }
        });
        Ok((CpuStorage::F32(out), shape))
    }

    fn bwd(
        &self,
        x: &Tensor,
        weight: &Tensor,
        _skip: &Tensor,
        res: &Tensor,
        grad_res: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (grad, res) = (grad_res.contiguous()?, res.contiguous()?);
        let to_skip = grad.apply_op2_no_bwd(&res, &GradThroughAffine { scale: None, relu: true })?;
        let to_conv = grad.apply_op2_no_bwd(&res, &GradThroughAffine { scale: Some(self.affine.scale.clone()), relu: true })?;
        let (grad_x, grad_weight) = self.conv.bwd(x, weight, &res, &to_conv)?;
        Ok((grad_x, grad_weight, Some(to_skip)))
    }
}

/// The backward of the batch norm in both ops: `grad · [out > 0 if relu] · scale` (scale 1 when `None`), given the forward
/// output `out`.
struct GradThroughAffine {
    scale: Option<Arc<Vec<f32>>>,
    relu: bool,
}

impl CustomOp2 for GradThroughAffine {
    fn name(&self) -> &'static str {
        "batch-norm-act-grad"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let (grad, out) = (f32_values(s1, l1, self.name())?, f32_values(s2, l2, self.name())?);
        if l1.shape() != l2.shape() {
            candle_core::bail!("{}: gradient {:?} and output {:?} differ", self.name(), l1.shape(), l2.shape())
        }
        let c = *l1.shape().dims().last().unwrap_or(&1);
        let result = match (&self.scale, self.relu) {
            (Some(scale), true) => map_pixels(c, [grad, out], |dst, [g, o]| {
                for (((d, &g), &o), &s) in dst.iter_mut().zip(g).zip(o).zip(scale.iter()) {
                    *d = relu_gate(g * s, o);
                }
            }),
            (Some(scale), false) => map_pixels(c, [grad], |dst, [g]| {
                for ((d, &g), &s) in dst.iter_mut().zip(g).zip(scale.iter()) {
                    *d = g * s;
                }
            }),
            (None, true) => map_pixels(c, [grad, out], |dst, [g, o]| {
                for ((d, &g), &o) in dst.iter_mut().zip(g).zip(o) {
                    *d = relu_gate(g, o);
                }
            }),
            (None, false) => grad.to_vec(),
        };
        Ok((CpuStorage::F32(result), l1.shape().clone()))
    }
}

/// The gradient `g` through a ReLU whose output was `out`. A select, not a branch, and the ReLU choice made
/// outside the loops: with `!relu || out > 0` tested per value the loop stayed scalar and took 6.6× the time
/// (perf, the stem at batch 8 and 96×128).
#[inline(always)]
fn relu_gate(g: f32, out: f32) -> f32 {
    if out > 0.0 {
        g
    } else {
        0.0
    }
}
