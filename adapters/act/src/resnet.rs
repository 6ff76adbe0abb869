//! ResNet18 as torchvision builds it (key names `conv1`, `bn1`, `layer{1..4}.{0,1}.{conv1,bn1,conv2,bn2}`,
//! `layer{2..4}.0.downsample.{0,1}`), with frozen batch norm and the layer4 feature map as output (no pooling,
//! no `fc`), as ACT uses it. Written here because candle-transformers' ResNet pools globally and its stem
//! max-pool has no backward.

use std::sync::Arc;

use candle_core::{DType, Result, Tensor};
use candle_nn::{Init, VarBuilder};
use maq::params::EpochCache;

use crate::channel_ops::{ChannelAffine, ConvBatchNorm, ConvBatchNormAddRelu};
use crate::im2col::{Conv2dNhwc, ConvAlgorithm, Im2Col};
use crate::pool::{pooled_size, MaxPool3x3S2};
use crate::winograd::Winograd;

/// torchvision's `FrozenBatchNorm2d`: `x · w/√(var + eps) + (b − mean · w/√(var + eps))` with all four
/// tensors as buffers (never trained). The affine map is folded from them and applied over the channel
/// (last) axis of channels-last maps: on the CPU as the epilogue of the convolution before it, with the ReLU
/// (and residual add) that follows ([`Conv::forward_bn`], [`crate::channel_ops`]), tensor ops elsewhere.
#[derive(Debug, Clone)]
struct FrozenBatchNorm2d {
    /// weight, bias, running_mean, running_var, as the variable store holds them: fine-tuning from a
    /// checkpoint writes its values into them after the model is built.
    buffers: [Tensor; 4],
    /// The fold, remade after any in-place write.
    folded: EpochCache<(), FoldedBatchNorm>,
}

/// A frozen batch norm's affine map.
#[derive(Debug, Clone)]
struct FoldedBatchNorm {
    scale: Tensor,
    shift: Tensor,
    /// The same map as host vectors, for the fused CPU ops (f32 only).
    cpu: Option<ChannelAffine>,
}

impl FrozenBatchNorm2d {
    fn new(c: usize, vb: VarBuilder, frozen: &mut Vec<String>) -> Result<Self> {
        let get = |name: &str, init: f64| vb.get_with_hints(c, name, Init::Const(init));
        let buffers = [get("weight", 1.0)?, get("bias", 0.0)?, get("running_mean", 0.0)?, get("running_var", 1.0)?];
        for name in ["weight", "bias", "running_mean", "running_var"] {
            frozen.push(format!("{}.{name}", vb.prefix()));
        }
        Ok(Self { buffers, folded: EpochCache::default() })
    }

    /// The affine map of the buffers' current values.
    fn folded(&self) -> Result<FoldedBatchNorm> {
        self.folded.get_or_insert_with((), || {
            let [w, b, mean, var] = &self.buffers;
            let scale = (w / (var + 1e-5)?.sqrt()?)?.detach();
            let shift = (b - (mean * &scale)?)?.detach();
            let cpu = if scale.device().is_cpu() && scale.dtype() == DType::F32 {
                Some(ChannelAffine { scale: Arc::new(scale.to_vec1()?), shift: Arc::new(shift.to_vec1()?) })
            } else {
                None
            };
            Ok(FoldedBatchNorm { scale, shift, cpu })
        })
    }
}

impl FoldedBatchNorm {
    /// `relu?(bn(x))` with tensor ops.
    fn forward(&self, x: &Tensor, relu: bool) -> Result<Tensor> {
        let y = x.broadcast_mul(&self.scale.to_dtype(x.dtype())?)?.broadcast_add(&self.shift.to_dtype(x.dtype())?)?;
        if relu {
            y.relu()
        } else {
            Ok(y)
        }
    }

    /// `relu(bn(x) + skip)` with tensor ops.
    fn forward_add_relu(&self, x: &Tensor, skip: &Tensor) -> Result<Tensor> {
        (self.forward(x, false)? + skip)?.relu()
    }
}

/// Pads a channels-last map `(B, H, W, C)` with `value`: `top`/`left` before, and after up to `(hp, wp)`.
fn pad_nhwc(x: &Tensor, top: usize, left: usize, hp: usize, wp: usize, value: f32) -> Result<Tensor> {
    let (b, h, w, c) = x.dims4()?;
    let fill = |shape: (usize, usize, usize, usize)| -> Result<Tensor> { Tensor::full(value, shape, x.device())?.to_dtype(x.dtype()) };
    let mut parts = Vec::new();
    if left > 0 {
        parts.push(fill((b, h, left, c))?);
    }
    parts.push(x.clone());
    if wp > w + left {
        parts.push(fill((b, h, wp - w - left, c))?);
    }
    let x = if parts.len() > 1 { Tensor::cat(&parts, 2)? } else { x.clone() };
    let mut parts = Vec::new();
    if top > 0 {
        parts.push(fill((b, top, wp, c))?);
    }
    parts.push(x);
    if hp > h + top {
        parts.push(fill((b, hp - h - top, wp, c))?);
    }
    if parts.len() > 1 {
        Tensor::cat(&parts, 1)
    } else {
        Ok(parts.pop().expect("one part"))
    }
}

/// The `(B, ho, wo, C)` view of a padded map sampled at rows `dy + stride·i`, columns `dx + stride·j`;
/// strided selection is a reshape + narrow, so it has a backward pass.
fn window(xp: &Tensor, dy: usize, dx: usize, ho: usize, wo: usize, stride: usize) -> Result<Tensor> {
    let (b, _, wp, c) = xp.dims4()?;
    let rows = xp.narrow(1, dy, stride * ho)?;
    let rows = if stride == 1 { rows } else { rows.reshape((b, ho, stride, wp, c))?.narrow(2, 0, 1)?.squeeze(2)? };
    let cols = rows.narrow(2, dx, stride * wo)?;
    if stride == 1 {
        Ok(cols)
    } else {
        cols.reshape((b, ho, wo, stride, c))?.narrow(3, 0, 1)?.squeeze(3)
    }
}

/// A bias-free convolution on channels-last maps: im2col and one matmul with PyTorch's
/// `(out, in, kh, kw)` weight viewed as `(in·kh·kw, out)`. Output `(B, ho, wo, out)` comes out
/// channels-last, with no layout copy.
#[derive(Debug, Clone)]
struct Conv {
    weight: Tensor,
    k: usize,
    stride: usize,
    padding: usize,
    /// The weight in Winograd form for inference passes, by tile size, kept while no parameter has changed
    /// in place: transforming the kernels costs as much as the convolution of a small map. Training passes
    /// transform the weight they are given each time.
    winograd_weights: EpochCache<usize, Arc<Vec<f32>>>,
}

impl Conv {
    fn new(cin: usize, cout: usize, k: usize, stride: usize, padding: usize, vb: VarBuilder) -> Result<Self> {
        // torchvision: kaiming_normal_(mode="fan_out", nonlinearity="relu").
        let std = (2.0 / (cout * k * k) as f64).sqrt();
        let weight = vb.get_with_hints((cout, cin, k, k), "weight", Init::Randn { mean: 0.0, stdev: std })?;
        Ok(Self { weight, k, stride, padding, winograd_weights: EpochCache::default() })
    }

    /// The convolution of a channels-last map; `train` for a training pass (whose weight may have changed
    /// since the last one, so a transformed weight is not kept).
    fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        match self.cpu_op(x, train)? {
            Some(op) => x.contiguous()?.apply_op2(&self.weight.contiguous()?, op),
            None => self.forward_channels_first(x),
        }
    }

    /// `relu?(bn(conv(x)))`: on the CPU one op, the batch norm the convolution's epilogue.
    fn forward_bn(&self, x: &Tensor, bn: &FoldedBatchNorm, relu: bool, train: bool) -> Result<Tensor> {
        match (self.cpu_op(x, train)?, &bn.cpu) {
            (Some(conv), Some(affine)) => {
                x.contiguous()?.apply_op2(&self.weight.contiguous()?, ConvBatchNorm { conv, affine: affine.clone(), relu })
            }
            _ => bn.forward(&self.forward(x, train)?, relu),
        }
    }

    /// `relu(bn(conv(x)) + skip)`: on the CPU one op.
    fn forward_bn_add_relu(&self, x: &Tensor, bn: &FoldedBatchNorm, skip: &Tensor, train: bool) -> Result<Tensor> {
        match (self.cpu_op(x, train)?, &bn.cpu) {
            (Some(conv), Some(affine)) => x.contiguous()?.apply_op3(
                &self.weight.contiguous()?,
                &skip.contiguous()?,
                ConvBatchNormAddRelu { conv, affine: affine.clone() },
            ),
            _ => bn.forward_add_relu(&self.forward(x, train)?, skip),
        }
    }

    /// The channels-last CPU op for `x` (f32 on the CPU), with its algorithm chosen; `None` elsewhere.
    fn cpu_op(&self, x: &Tensor, train: bool) -> Result<Option<Conv2dNhwc>> {
        if !x.device().is_cpu() || x.dtype() != DType::F32 {
            return Ok(None);
        }
        let geometry = Im2Col { k: self.k, stride: self.stride, padding: self.padding };
        let (b, h, w, _) = x.dims4()?;
        let (ho, wo) = geometry.out_size(h, w);
        let (cout, cin, _, _) = self.weight.dims4()?;
        let algorithm = ConvAlgorithm::choose(geometry, (cin, cout), (b, ho, wo), train);
        let transformed_weight = match algorithm {
            ConvAlgorithm::Winograd(winograd) if !train => Some(self.winograd_weight(winograd, &self.weight.contiguous()?)?),
            _ => None,
        };
        Ok(Some(Conv2dNhwc::new(geometry, algorithm, transformed_weight)))
    }

    /// Off the CPU (or not f32): candle's conv2d on channels-first maps, in the map's dtype (the f32 master
    /// weight cast on the way, so its gradient comes back in f32).
    fn forward_channels_first(&self, x: &Tensor) -> Result<Tensor> {
        let weight = self.weight.to_dtype(x.dtype())?;
        let y = conv2d_channels_first(&x.permute((0, 3, 1, 2))?.contiguous()?, &weight, self.stride, self.padding)?;
        y.permute((0, 2, 3, 1))?.contiguous()
    }

    fn winograd_weight(&self, winograd: &'static Winograd, weight: &Tensor) -> Result<Arc<Vec<f32>>> {
        self.winograd_weights.get_or_insert_with(winograd.tile(), || {
            let (cout, cin, _, _) = weight.dims4()?;
            Ok(Arc::new(winograd.transform_weight(&weight.flatten_all()?.to_vec1::<f32>()?, cout, cin, false)))
        })
    }
}

/// candle's conv2d of a channels-first map `(B, C, H, W)`, with a backward pass right for every size.
///
/// candle's backward builds the input gradient with one `conv_transpose2d` whose output padding is the
/// height's remainder `(H + 2·padding − k) mod stride`, used for the width too: a map whose sides leave
/// different remainders (9×10 at stride 2, say) fails there. Zero rows (or columns) added at the far edge of
/// the side with the smaller remainder make the two equal without changing the output — they lie past the
/// last window — and their gradient is dropped by the padding's own backward.
fn conv2d_channels_first(x: &Tensor, weight: &Tensor, stride: usize, padding: usize) -> Result<Tensor> {
    let (_, _, h, w) = x.dims4()?;
    let k = weight.dim(2)?;
    let remainder = |side: usize| (side + 2 * padding).saturating_sub(k) % stride;
    let (rh, rw) = (remainder(h), remainder(w));
    let x = match rh.cmp(&rw) {
        std::cmp::Ordering::Less => x.pad_with_zeros(2, 0, rw - rh)?,
        std::cmp::Ordering::Greater => x.pad_with_zeros(3, 0, rh - rw)?,
        std::cmp::Ordering::Equal => x.clone(),
    };
    x.conv2d(weight, padding, stride, 1, 1)
}

#[derive(Debug, Clone)]
struct BasicBlock {
    conv1: Conv,
    bn1: FrozenBatchNorm2d,
    conv2: Conv,
    bn2: FrozenBatchNorm2d,
    downsample: Option<(Conv, FrozenBatchNorm2d)>,
}

impl BasicBlock {
    fn new(cin: usize, cout: usize, stride: usize, vb: VarBuilder, frozen: &mut Vec<String>) -> Result<Self> {
        let downsample = if stride != 1 || cin != cout {
            let ds = vb.pp("downsample");
            Some((Conv::new(cin, cout, 1, stride, 0, ds.pp(0))?, FrozenBatchNorm2d::new(cout, ds.pp(1), frozen)?))
        } else {
            None
        };
        Ok(Self {
            conv1: Conv::new(cin, cout, 3, stride, 1, vb.pp("conv1"))?,
            bn1: FrozenBatchNorm2d::new(cout, vb.pp("bn1"), frozen)?,
            conv2: Conv::new(cout, cout, 3, 1, 1, vb.pp("conv2"))?,
            bn2: FrozenBatchNorm2d::new(cout, vb.pp("bn2"), frozen)?,
            downsample,
        })
    }
}

impl BasicBlock {
    fn forward(&self, xs: &Tensor, train: bool) -> Result<Tensor> {
        let y = self.conv1.forward_bn(xs, &self.bn1.folded()?, true, train)?;
        let skip = match &self.downsample {
            Some((c, bn)) => c.forward_bn(xs, &bn.folded()?, false, train)?,
            None => xs.clone(),
        };
        self.conv2.forward_bn_add_relu(&y, &self.bn2.folded()?, &skip, train)
    }
}

/// 3×3, stride 2, padding 1 max-pool on channels-last maps, with a backward pass (unlike candle's
/// `max_pool2d`), so the stem trains: one custom op on the CPU, strided views and `maximum` elsewhere.
fn max_pool_3x3_s2(xs: &Tensor) -> Result<Tensor> {
    if xs.device().is_cpu() && xs.dtype() == DType::F32 {
        return xs.contiguous()?.apply_op1(MaxPool3x3S2);
    }
    max_pool_3x3_s2_tensor_ops(xs)
}

fn max_pool_3x3_s2_tensor_ops(xs: &Tensor) -> Result<Tensor> {
    let (_, h, w, _) = xs.dims4()?;
    let (ho, wo) = (pooled_size(h), pooled_size(w));
    let xp = pad_nhwc(xs, 1, 1, 2 * ho + 2, 2 * wo + 2, f32::NEG_INFINITY)?;
    let mut out: Option<Tensor> = None;
    for dy in 0..3 {
        for dx in 0..3 {
            let win = window(&xp, dy, dx, ho, wo, 2)?;
            out = Some(match out {
                None => win,
                Some(m) => m.maximum(&win)?,
            });
        }
    }
    out.expect("nine window offsets").contiguous()
}

/// ResNet18 trunk up to layer4 on channels-last maps: `(B, H, W, 3)` → `(B, ⌈H/32⌉, ⌈W/32⌉, 512)`.
#[derive(Debug, Clone)]
pub struct ResNet18 {
    conv1: Conv,
    bn1: FrozenBatchNorm2d,
    layers: Vec<Vec<BasicBlock>>,
}

impl ResNet18 {
    pub const OUT_CHANNELS: usize = 512;

    /// Builds under `vb`; the names of the frozen batch-norm buffers are appended to `frozen`.
    pub fn new(vb: VarBuilder, frozen: &mut Vec<String>) -> Result<Self> {
        let conv1 = Conv::new(3, 64, 7, 2, 3, vb.pp("conv1"))?;
        let bn1 = FrozenBatchNorm2d::new(64, vb.pp("bn1"), frozen)?;
        let mut layers = Vec::new();
        let mut cin = 64;
        for (i, cout) in [64, 128, 256, 512].into_iter().enumerate() {
            let stride = if i == 0 { 1 } else { 2 };
            let lvb = vb.pp(format!("layer{}", i + 1));
            let first = BasicBlock::new(cin, cout, stride, lvb.pp(0), frozen)?;
            let second = BasicBlock::new(cout, cout, 1, lvb.pp(1), frozen)?;
            layers.push(vec![first, second]);
            cin = cout;
        }
        Ok(Self { conv1, bn1, layers })
    }
}

impl ResNet18 {
    /// The layer4 map of channels-last images; `train` for a training pass.
    pub fn forward(&self, xs: &Tensor, train: bool) -> Result<Tensor> {
        let mut x = self.conv1.forward_bn(xs, &self.bn1.folded()?, true, train)?;
        x = max_pool_3x3_s2(&x)?;
        for layer in &self.layers {
            for block in layer {
                x = block.forward(&x, train)?;
            }
        }
        Ok(x)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Module, Var};

    /// NCHW → NHWC and back.
    fn nhwc(x: &Tensor) -> Result<Tensor> {
        x.permute((0, 2, 3, 1))?.contiguous()
    }
    fn nchw(x: &Tensor) -> Result<Tensor> {
        x.permute((0, 3, 1, 2))?.contiguous()
    }

    /// The largest absolute difference of two tensors.
    fn max_diff(a: &Tensor, b: &Tensor) -> Result<f32> {
        (a - b)?.abs()?.max_all()?.to_scalar::<f32>()
    }

    /// The convolutions with their batch norm as the epilogue equal the convolution followed by tensor-op
    /// batch norm, forward and backward (input, weight and skip gradients), for im2col, pointwise and
    /// Winograd convolutions.
    #[test]
    fn conv_with_batch_norm_epilogue_matches_tensor_ops() -> Result<()> {
        let dev = Device::Cpu;
        let c = 6;
        let stats = std::collections::HashMap::from([
            ("weight".to_string(), Tensor::randn(1f32, 0.3, c, &dev)?),
            ("bias".to_string(), Tensor::randn(0f32, 0.3, c, &dev)?),
            ("running_mean".to_string(), Tensor::randn(0f32, 0.3, c, &dev)?),
            ("running_var".to_string(), (Tensor::randn(0f32, 0.3, c, &dev)?.abs()? + 0.5)?),
        ]);
        let fused = FrozenBatchNorm2d::new(c, VarBuilder::from_tensors(stats, DType::F32, &dev), &mut Vec::new())?.folded()?;
        assert!(fused.cpu.is_some());
        let plain = FoldedBatchNorm { cpu: None, ..fused.clone() };
        // (kernel, stride, padding, input side): im2col at stride 2, pointwise, and 3×3 stride 1 on a map
        // large enough that a training pass takes Winograd; larger than one thread's share, so the parallel
        // split runs too.
        for (k, stride, padding, side) in [(3, 2, 1, 31), (1, 1, 0, 40), (3, 1, 1, 48)] {
            let varmap = candle_nn::VarMap::new();
            let conv = Conv::new(5, c, k, stride, padding, VarBuilder::from_varmap(&varmap, DType::F32, &dev))?;
            let weight = varmap.all_vars().pop().expect("the conv's weight");
            let x = Var::randn(0f32, 1.0, (2, side, side + 3, 5), &dev)?;
            let out = conv.forward(x.as_tensor(), true)?;
            let skip = Var::randn(0f32, 1.0, out.dims(), &dev)?;
            let target = Tensor::randn(0f32, 1.0, out.dims(), &dev)?;
            let case = format!("{k}×{k} stride {stride} on {side}");
            let grads = |y: Tensor| -> Result<(Tensor, candle_core::backprop::GradStore)> {
                let g = (&y * &target)?.sum_all()?.backward()?;
                Ok((y, g))
            };
            for relu in [false, true] {
                let (a, ga) = grads(conv.forward_bn(x.as_tensor(), &fused, relu, true)?)?;
                let (b, gb) = grads(conv.forward_bn(x.as_tensor(), &plain, relu, true)?)?;
                assert!(max_diff(&a, &b)? < 1e-5, "{case}, relu {relu}: forward");
                for v in [&x, &weight] {
                    assert!(max_diff(ga.get(v).unwrap(), gb.get(v).unwrap())? < 1e-4, "{case}, relu {relu}: gradient");
                }
            }
            let (a, ga) = grads(conv.forward_bn_add_relu(x.as_tensor(), &fused, skip.as_tensor(), true)?)?;
            let (b, gb) = grads(conv.forward_bn_add_relu(x.as_tensor(), &plain, skip.as_tensor(), true)?)?;
            assert!(max_diff(&a, &b)? < 1e-5, "{case}, add-relu: forward");
            for v in [&x, &weight, &skip] {
                let (da, db) = (ga.get(v).unwrap(), gb.get(v).unwrap());
                assert!(max_diff(da, db)? < 1e-4, "{case}, add-relu: gradient");
                assert!(da.abs()?.sum_all()?.to_scalar::<f32>()? > 0.0);
            }
            // Inference passes (the Winograd weight kept by the layer) give the same.
            let (a, b) = (conv.forward_bn(x.as_tensor(), &fused, true, false)?, conv.forward_bn(x.as_tensor(), &plain, true, false)?);
            assert!(max_diff(&a, &b)? < 1e-5, "{case}: inference forward");
        }
        Ok(())
    }

    #[test]
    fn max_pool_matches_candle_and_its_gradient_the_tensor_op_version() -> Result<()> {
        let dev = Device::Cpu;
        for (h, w) in [(8, 8), (7, 9), (15, 20), (1, 2)] {
            let x = Var::randn(0f32, 1.0, (2, 3, h, w), &dev)?;
            let ours = nchw(&max_pool_3x3_s2(&nhwc(x.as_tensor())?)?)?;
            // candle's pool has no padding argument: replicate-padding gives the same maxima.
            let padded = x.as_tensor().pad_with_same(2, 1, 1)?.pad_with_same(3, 1, 1)?;
            let reference = padded.max_pool2d_with_stride(3, 2)?;
            assert_eq!(ours.dims(), reference.dims(), "{h}×{w}");
            let d = (ours.clone() - reference)?.abs()?.max_all()?.to_scalar::<f32>()?;
            assert_eq!(d, 0.0, "{h}×{w}: max-pool differs by {d}");
            // The gradient of <pool(x), t>: with distinct values each window's maximum is unique, so the
            // tensor-op version (candle's `maximum` backward) is an exact reference.
            let t = Tensor::randn(0f32, 1.0, ours.dims(), &dev)?;
            let g = (&ours * &t)?.sum_all()?.backward()?;
            let tensor_ops = nchw(&max_pool_3x3_s2_tensor_ops(&nhwc(x.as_tensor())?)?)?;
            let r = (&tensor_ops * &t)?.sum_all()?.backward()?;
            let (a, b) = (g.get(&x).expect("max-pool input gets a gradient"), r.get(&x).expect("reference gradient"));
            let d = (a - b)?.abs()?.max_all()?.to_scalar::<f32>()?;
            assert!(d < 1e-6, "{h}×{w}: max-pool gradient differs by {d}");
        }
        Ok(())
    }

    #[test]
    fn channels_last_conv_matches_candle_conv2d() -> Result<()> {
        let dev = Device::Cpu;
        for (k, stride, padding, h, w) in [(7, 2, 3, 17, 22), (3, 1, 1, 9, 8), (3, 2, 1, 9, 10), (1, 2, 0, 9, 7), (1, 1, 0, 4, 4)] {
            let x = Var::randn(0f32, 1.0, (2, 5, h, w), &dev)?;
            let weight = Var::randn(0f32, 0.3, (6, 5, k, k), &dev)?;
            let conv = Conv { weight: weight.as_tensor().clone(), k, stride, padding, winograd_weights: EpochCache::default() };
            let ours = nchw(&conv.forward(&nhwc(x.as_tensor())?, true)?)?;
            let cfg = candle_nn::Conv2dConfig { padding, stride, dilation: 1, groups: 1, cudnn_fwd_algo: None };
            let reference = candle_nn::Conv2d::new(weight.as_tensor().clone(), None, cfg).forward(x.as_tensor())?;
            assert_eq!(ours.dims(), reference.dims(), "k{k} s{stride} p{padding} {h}×{w}");
            let d = (ours.clone() - &reference)?.abs()?.max_all()?.to_scalar::<f32>()?;
            assert!(d < 1e-4, "k{k} s{stride} p{padding}: conv differs by {d}");
            // The input gradient is im2col's adjoint: <im2col(x), y> = <x, grad> for the loss <im2col(x), y>.
            let target = Tensor::randn(0f32, 1.0, ours.dims(), &dev)?;
            let g = (&ours * &target)?.sum_all()?.backward()?;
            let gx = g.get(&x).expect("input gradient");
            let lhs = (&ours * &target)?.sum_all()?.to_scalar::<f32>()?;
            let conv_of_x =
                |x: &Tensor| -> Result<f32> { (nchw(&conv.forward(&nhwc(x)?, true)?)? * &target)?.sum_all()?.to_scalar::<f32>() };
            // Linearity in x: the loss equals <x, ∂loss/∂x>.
            let rhs = (x.as_tensor() * gx)?.sum_all()?.to_scalar::<f32>()?;
            assert!((lhs - rhs).abs() <= 1e-3 * lhs.abs().max(1.0), "k{k} s{stride} p{padding}: adjoint {lhs} vs {rhs}");
            assert!((conv_of_x(x.as_tensor())? - lhs).abs() < 1e-3);
            // With stride 1 the gradients agree with candle's conv2d backward (whose stride-2 input gradient
            // has the wrong width for odd sizes, so it cannot serve as the reference there).
            if stride == 1 {
                let r = (reference * &target)?.sum_all()?.backward()?;
                for (name, v) in [("input", &x), ("weight", &weight)] {
                    let (a, b) = (g.get(v).expect("gradient"), r.get(v).expect("reference gradient"));
                    let d = (a - b)?.abs()?.max_all()?.to_scalar::<f32>()?;
                    assert!(d < 1e-3, "k{k} s{stride} p{padding}: {name} gradient differs by {d}");
                }
            }
        }
        Ok(())
    }

    /// The path other devices and dtypes take (candle's conv2d on channels-first maps) equals the CPU op,
    /// forward and both gradients, also where the two sides leave different stride remainders (9×10 and
    /// 17×22 at stride 2), which candle's own backward cannot size.
    #[test]
    fn device_path_conv_matches_the_cpu_op() -> Result<()> {
        let dev = Device::Cpu;
        for (k, stride, padding, h, w) in [(7, 2, 3, 17, 22), (3, 2, 1, 9, 10), (3, 2, 1, 10, 9), (1, 2, 0, 9, 8), (3, 1, 1, 5, 6)] {
            let case = format!("k{k} s{stride} p{padding} {h}×{w}");
            let x = Var::randn(0f32, 1.0, (2, h, w, 5), &dev)?;
            let weight = Var::randn(0f32, 0.3, (6, 5, k, k), &dev)?;
            let conv = Conv { weight: weight.as_tensor().clone(), k, stride, padding, winograd_weights: EpochCache::default() };
            let cpu_op = conv.forward(x.as_tensor(), true)?;
            let device_path = nhwc(&conv2d_channels_first(&nchw(x.as_tensor())?, weight.as_tensor(), stride, padding)?)?;
            assert_eq!(cpu_op.dims(), device_path.dims(), "{case}");
            assert!(max_diff(&cpu_op, &device_path)? < 1e-4, "{case}: forward");
            let target = Tensor::randn(0f32, 1.0, cpu_op.dims(), &dev)?;
            let a = (&cpu_op * &target)?.sum_all()?.backward()?;
            let b = (&device_path * &target)?.sum_all()?.backward()?;
            for (name, v) in [("input", &x), ("weight", &weight)] {
                let (ga, gb) = (a.get(v).expect("gradient"), b.get(v).expect("device-path gradient"));
                assert_eq!(ga.dims(), gb.dims(), "{case}: {name} gradient shape");
                assert!(max_diff(ga, gb)? < 1e-3, "{case}: {name} gradient differs by {}", max_diff(ga, gb)?);
            }
        }
        Ok(())
    }

    /// The backbone in half precision (cast master weights, half-precision maps: what `--dtype bf16` runs
    /// on a GPU) follows the f32 one, and its gradients reach the f32 weights. f16 here: candle's CPU
    /// convolution has no bf16, and both take the same path.
    #[test]
    fn half_precision_backbone_follows_f32() -> Result<()> {
        let dev = Device::Cpu;
        let varmap = candle_nn::VarMap::new();
        let net = ResNet18::new(VarBuilder::from_varmap(&varmap, DType::F32, &dev), &mut Vec::new())?;
        let x = Tensor::randn(0f32, 1.0, (1, 64, 64, 3), &dev)?;
        let f32_map = net.forward(&x, true)?;
        let half_map = net.forward(&x.to_dtype(DType::F16)?, true)?;
        assert_eq!(half_map.dtype(), DType::F16);
        let half_map = half_map.to_dtype(DType::F32)?;
        let rel = ((&f32_map - &half_map)?.sqr()?.sum_all()?.sqrt()? / f32_map.sqr()?.sum_all()?.sqrt()?)?.to_scalar::<f32>()?;
        assert!(rel < 0.01, "the f16 layer4 map is {rel} (relative L2) from f32's");
        let grads = half_map.sqr()?.sum_all()?.backward()?;
        let data = varmap.data().lock().expect("varmap");
        let conv1 = data.get("conv1.weight").expect("stem weight");
        let g = grads.get(conv1).expect("the stem's f32 weight gets a gradient through the f16 pass");
        assert_eq!(g.dtype(), DType::F32);
        assert!(g.abs()?.sum_all()?.to_scalar::<f32>()? > 0.0);
        Ok(())
    }

    /// Fine-tuning writes a checkpoint's batch-norm buffers into a model already built (`set_var`): the
    /// passes after it use them, as a model built from those values does.
    #[test]
    fn batch_norm_follows_buffers_written_after_construction() -> Result<()> {
        let dev = Device::Cpu;
        let varmap = candle_nn::VarMap::new();
        let mut frozen = Vec::new();
        let net = ResNet18::new(VarBuilder::from_varmap(&varmap, DType::F32, &dev), &mut frozen)?;
        let x = Tensor::randn(0f32, 1.0, (1, 40, 40, 3), &dev)?;
        let before = net.forward(&x, false)?;
        let mut values = std::collections::HashMap::new();
        for (name, var) in varmap.data().lock().expect("varmap").iter() {
            let noise = Tensor::randn(0f32, 0.1, var.dims(), &dev)?;
            let value = match name.rsplit('.').next() {
                _ if !frozen.contains(name) => var.as_tensor().copy()?,
                Some("weight") => (noise + 1.0)?,
                Some("running_var") => (noise.abs()? + 0.5)?,
                _ => noise,
            };
            if frozen.contains(name) {
                maq::params::set_var(var, &value).map_err(candle_core::Error::wrap)?;
            }
            values.insert(name.clone(), value);
        }
        let after = net.forward(&x, false)?;
        let rebuilt = ResNet18::new(VarBuilder::from_tensors(values, DType::F32, &dev), &mut Vec::new())?.forward(&x, false)?;
        let scale = rebuilt.abs()?.max_all()?.to_scalar::<f32>()?;
        assert!(max_diff(&after, &rebuilt)? <= 1e-4 * scale, "a pass after the write used the batch norm from before it");
        assert!(max_diff(&before, &after)? > 1e-2 * scale, "the new buffers changed nothing");
        // Training passes too.
        assert!(max_diff(&net.forward(&x, true)?, &rebuilt)? <= 1e-4 * scale);
        Ok(())
    }

    #[test]
    fn inference_passes_follow_optimizer_steps() -> Result<()> {
        // Maps large enough for Winograd (F(2×2) and F(4×4)), whose inference passes keep the transformed
        // kernel: after an optimizer step the next inference pass must use the updated weight.
        let dev = Device::Cpu;
        for (h, w) in [(12, 12), (40, 40)] {
            let weight = Var::randn(0f32, 0.3, (6, 5, 3, 3), &dev)?;
            let conv = Conv { weight: weight.as_tensor().clone(), k: 3, stride: 1, padding: 1, winograd_weights: EpochCache::default() };
            let geometry = Im2Col { k: 3, stride: 1, padding: 1 };
            assert!(matches!(ConvAlgorithm::choose(geometry, (5, 6), (1, h, w), false), ConvAlgorithm::Winograd(_)), "{h}×{w}");
            let x = Tensor::randn(0f32, 1.0, (1, h, w, 5), &dev)?;
            let reference = |weight: &Var| -> Result<Tensor> {
                let cfg = candle_nn::Conv2dConfig { padding: 1, stride: 1, dilation: 1, groups: 1, cudnn_fwd_algo: None };
                nhwc(&candle_nn::Conv2d::new(weight.as_tensor().clone(), None, cfg).forward(&nchw(&x)?)?)
            };
            let differs = |a: &Tensor, b: &Tensor| -> Result<f32> { (a - b)?.abs()?.max_all()?.to_scalar::<f32>() };
            assert!(differs(&conv.forward(&x, false)?, &reference(&weight)?)? < 1e-4);
            let mut opt = maq::train::AdamW::new(
                vec![maq::train::ParamGroup { name: "all".into(), lr: 0.1, weight_decay: 0.0, vars: vec![("w".into(), weight.clone())] }],
                maq::train::AdamWConfig::default(),
            )
            .map_err(candle_core::Error::wrap)?;
            let before = conv.forward(&x, false)?;
            opt.step(&conv.forward(&x, true)?.sum_all()?.backward()?, 1.0).map_err(candle_core::Error::wrap)?;
            let after = conv.forward(&x, false)?;
            assert!(differs(&before, &after)? > 1e-2, "{h}×{w}: the step changed nothing");
            assert!(differs(&after, &reference(&weight)?)? < 1e-4, "{h}×{w}: an inference pass used the weight from before the step");
            // Any other change of the weight goes through maq's one API for in-place updates.
            maq::params::set_var(&weight, &Tensor::randn(0f32, 0.3, (6, 5, 3, 3), &dev)?).map_err(candle_core::Error::wrap)?;
            assert!(
                differs(&conv.forward(&x, false)?, &reference(&weight)?)? < 1e-4,
                "{h}×{w}: an inference pass used a weight from before set_var"
            );
        }
        Ok(())
    }
}
