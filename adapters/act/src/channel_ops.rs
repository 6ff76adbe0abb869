//! Frozen batch norm fused with what follows it in a ResNet block, as candle custom ops for channels-last
//! f32 maps on the CPU: `relu?(x·scale + shift)` and `relu(x·scale + shift + skip)`, one pass each.
//!
//! Written with tensor ops, a batch norm + ReLU is three nodes (broadcast mul, broadcast add, relu); in
//! training candle's backward then makes about a dozen full-size passes for them, among them a gradient for
//! the constant scale that nobody reads and a zero-filled accumulator per node. These ops make one pass
//! forward and one backward, which only produces the gradients that flow into the network.

use std::sync::Arc;

use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use maq::nn::cpu::f32_values;

/// Below this many elements one thread does the pass: splitting costs more than it saves.
const PARALLEL_MIN: usize = 1 << 15;

/// Builds `out` pixel by pixel: `f(out_pixel, [input_pixel; N])` gets one pixel's `channels` values of the
/// output and of each input (so that its loops over channels vectorize), in parallel for large maps.
fn map_pixels<const N: usize>(channels: usize, inputs: [&[f32]; N], f: impl Fn(&mut [f32], [&[f32]; N]) + Sync) -> Vec<f32> {
    let len = inputs[0].len();
    let mut out = vec![0f32; len];
    let share = if len < PARALLEL_MIN { len } else { len.div_ceil(rayon::current_num_threads() * 4) };
    let chunk = share.div_ceil(channels).max(1) * channels;
    out.par_chunks_mut(chunk).enumerate().for_each(|(i, dst)| {
        let start = i * chunk;
        for (p, out_pixel) in dst.chunks_exact_mut(channels).enumerate() {
            let at = start + p * channels;
            f(out_pixel, inputs.map(|x| &x[at..at + channels]));
        }
    });
    out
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

/// `relu?(x·scale + shift)` over the last axis of a channels-last map.
#[derive(Debug, Clone)]
pub struct AffineAct {
    pub affine: ChannelAffine,
    pub relu: bool,
}

impl CustomOp1 for AffineAct {
    fn name(&self) -> &'static str {
        "batch-norm-act"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = f32_values(storage, layout, self.name())?;
        let c = self.affine.check(layout, self.name())?;
        let (scale, shift, relu) = (&self.affine.scale, &self.affine.shift, self.relu);
        let out = map_pixels(c, [x], |out, [x]| {
            for (((o, &x), &s), &b) in out.iter_mut().zip(x).zip(scale.iter()).zip(shift.iter()) {
                let y = x * s + b;
                *o = if relu { y.max(0.0) } else { y };
            }
        });
        Ok((CpuStorage::F32(out), layout.shape().clone()))
    }

    fn bwd(&self, _arg: &Tensor, res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        let op = GradThroughAffine { scale: Some(self.affine.scale.clone()), relu: self.relu };
        Ok(Some(grad_res.contiguous()?.apply_op2_no_bwd(&res.contiguous()?, &op)?))
    }
}

/// `relu(x·scale + shift + skip)`: the end of a residual block.
#[derive(Debug, Clone)]
pub struct AffineAddRelu {
    pub affine: ChannelAffine,
}

impl CustomOp2 for AffineAddRelu {
    fn name(&self) -> &'static str {
        "batch-norm-add-relu"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let (x, skip) = (f32_values(s1, l1, self.name())?, f32_values(s2, l2, self.name())?);
        if l1.shape() != l2.shape() {
            candle_core::bail!("{}: map {:?} and skip {:?} differ", self.name(), l1.shape(), l2.shape())
        }
        let c = self.affine.check(l1, self.name())?;
        let (scale, shift) = (&self.affine.scale, &self.affine.shift);
        let out = map_pixels(c, [x, skip], |out, [x, skip]| {
            for ((((o, &x), &k), &s), &b) in out.iter_mut().zip(x).zip(skip).zip(scale.iter()).zip(shift.iter()) {
                *o = (x * s + b + k).max(0.0);
            }
        });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(&self, _x: &Tensor, _skip: &Tensor, res: &Tensor, grad_res: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (grad, res) = (grad_res.contiguous()?, res.contiguous()?);
        let through_relu = grad.apply_op2_no_bwd(&res, &GradThroughAffine { scale: None, relu: true })?;
        let to_x = grad.apply_op2_no_bwd(&res, &GradThroughAffine { scale: Some(self.affine.scale.clone()), relu: true })?;
        Ok((Some(to_x), Some(through_relu)))
    }
}

/// The backward of both ops: `grad · [out > 0 if relu] · scale` (scale 1 when `None`), given the forward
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
        let relu = self.relu;
        let pass = |o: f32| !relu || o > 0.0;
        let result = match &self.scale {
            Some(scale) => map_pixels(c, [grad, out], |dst, [g, o]| {
                for (((d, &g), &o), &s) in dst.iter_mut().zip(g).zip(o).zip(scale.iter()) {
                    *d = if pass(o) { g * s } else { 0.0 };
                }
            }),
            None => map_pixels(c, [grad, out], |dst, [g, o]| {
                for ((d, &g), &o) in dst.iter_mut().zip(g).zip(o) {
                    *d = if pass(o) { g } else { 0.0 };
                }
            }),
        };
        Ok((CpuStorage::F32(result), l1.shape().clone()))
    }
}
