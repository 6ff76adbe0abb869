//! ResNet18 as torchvision builds it (key names `conv1`, `bn1`, `layer{1..4}.{0,1}.{conv1,bn1,conv2,bn2}`,
//! `layer{2..4}.0.downsample.{0,1}`), with frozen batch norm and the layer4 feature map as output (no pooling,
//! no `fc`), as ACT uses it. Written here because candle-transformers' ResNet pools globally and its stem
//! max-pool has no backward.

use candle_core::{Module, Result, Tensor};
use candle_nn::{Conv2d, Conv2dConfig, Init, VarBuilder};

/// torchvision's `FrozenBatchNorm2d`: `x · w/√(var + eps) + (b − mean · w/√(var + eps))` with all four
/// tensors as buffers (never trained). The affine map is folded once at construction.
#[derive(Debug, Clone)]
struct FrozenBatchNorm2d {
    scale: Tensor,
    shift: Tensor,
}

impl FrozenBatchNorm2d {
    fn new(c: usize, vb: VarBuilder, frozen: &mut Vec<String>) -> Result<Self> {
        let get = |name: &str, init: f64| vb.get_with_hints(c, name, Init::Const(init));
        let (w, b, mean, var) = (get("weight", 1.0)?, get("bias", 0.0)?, get("running_mean", 0.0)?, get("running_var", 1.0)?);
        for name in ["weight", "bias", "running_mean", "running_var"] {
            frozen.push(format!("{}.{name}", vb.prefix()));
        }
        let scale = (w / (var + 1e-5)?.sqrt()?)?.detach();
        let shift = (b - (mean * &scale)?)?.detach();
        Ok(Self { scale: scale.reshape((1, c, 1, 1))?, shift: shift.reshape((1, c, 1, 1))? })
    }
}

impl Module for FrozenBatchNorm2d {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        xs.broadcast_mul(&self.scale)?.broadcast_add(&self.shift)
    }
}

fn conv(cin: usize, cout: usize, k: usize, stride: usize, padding: usize, vb: VarBuilder) -> Result<Conv2d> {
    let cfg = Conv2dConfig { padding, stride, dilation: 1, groups: 1, cudnn_fwd_algo: None };
    // torchvision: kaiming_normal_(mode="fan_out", nonlinearity="relu").
    let std = (2.0 / (cout * k * k) as f64).sqrt();
    let w = vb.get_with_hints((cout, cin, k, k), "weight", Init::Randn { mean: 0.0, stdev: std })?;
    Ok(Conv2d::new(w, None, cfg))
}

#[derive(Debug, Clone)]
struct BasicBlock {
    conv1: Conv2d,
    bn1: FrozenBatchNorm2d,
    conv2: Conv2d,
    bn2: FrozenBatchNorm2d,
    downsample: Option<(Conv2d, FrozenBatchNorm2d)>,
}

impl BasicBlock {
    fn new(cin: usize, cout: usize, stride: usize, vb: VarBuilder, frozen: &mut Vec<String>) -> Result<Self> {
        let downsample = if stride != 1 || cin != cout {
            let ds = vb.pp("downsample");
            Some((conv(cin, cout, 1, stride, 0, ds.pp(0))?, FrozenBatchNorm2d::new(cout, ds.pp(1), frozen)?))
        } else {
            None
        };
        Ok(Self {
            conv1: conv(cin, cout, 3, stride, 1, vb.pp("conv1"))?,
            bn1: FrozenBatchNorm2d::new(cout, vb.pp("bn1"), frozen)?,
            conv2: conv(cout, cout, 3, 1, 1, vb.pp("conv2"))?,
            bn2: FrozenBatchNorm2d::new(cout, vb.pp("bn2"), frozen)?,
            downsample,
        })
    }
}

impl Module for BasicBlock {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let y = self.bn1.forward(&self.conv1.forward(xs)?)?.relu()?;
        let y = self.bn2.forward(&self.conv2.forward(&y)?)?;
        let skip = match &self.downsample {
            Some((c, bn)) => bn.forward(&c.forward(xs)?)?,
            None => xs.clone(),
        };
        (y + skip)?.relu()
    }
}

/// 3×3, stride 2, padding 1 max-pool written with strided views and `maximum`, which (unlike candle's
/// `max_pool2d`) has a backward pass, so the stem trains.
fn max_pool_3x3_s2(xs: &Tensor) -> Result<Tensor> {
    let (b, c, h, w) = xs.dims4()?;
    let (ho, wo) = ((h + 2 - 3) / 2 + 1, (w + 2 - 3) / 2 + 1);
    // Pad with -inf to (2·ho + 2, 2·wo + 2): one row/column on top/left (PyTorch's padding) and enough on
    // the bottom/right that every window offset has 2·ho rows to take.
    let (hp, wp) = (2 * ho + 2, 2 * wo + 2);
    let neg = |shape: (usize, usize, usize, usize)| -> Result<Tensor> {
        Tensor::full(f32::NEG_INFINITY, shape, xs.device())?.to_dtype(xs.dtype())
    };
    let x = Tensor::cat(&[neg((b, c, h, 1))?, xs.clone(), neg((b, c, h, wp - w - 1))?], 3)?;
    let x = Tensor::cat(&[neg((b, c, 1, wp))?, x, neg((b, c, hp - h - 1, wp))?], 2)?;
    let mut out: Option<Tensor> = None;
    for dy in 0..3 {
        // Rows dy, dy+2, ...: take 2·ho rows from dy, fold pairs, keep the first of each pair.
        let rows = x.narrow(2, dy, 2 * ho)?.reshape((b, c, ho, 2, wp))?.narrow(3, 0, 1)?.squeeze(3)?;
        for dx in 0..3 {
            let win = rows.narrow(3, dx, 2 * wo)?.reshape((b, c, ho, wo, 2))?.narrow(4, 0, 1)?.squeeze(4)?;
            out = Some(match out {
                None => win,
                Some(m) => m.maximum(&win)?,
            });
        }
    }
    out.expect("nine window offsets").contiguous()
}

/// ResNet18 trunk up to layer4: `(B, 3, H, W)` → `(B, 512, ⌈H/32⌉, ⌈W/32⌉)`.
#[derive(Debug, Clone)]
pub struct ResNet18 {
    conv1: Conv2d,
    bn1: FrozenBatchNorm2d,
    layers: Vec<Vec<BasicBlock>>,
}

impl ResNet18 {
    pub const OUT_CHANNELS: usize = 512;

    /// Builds under `vb`; the names of the frozen batch-norm buffers are appended to `frozen`.
    pub fn new(vb: VarBuilder, frozen: &mut Vec<String>) -> Result<Self> {
        let conv1 = conv(3, 64, 7, 2, 3, vb.pp("conv1"))?;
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

impl Module for ResNet18 {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let mut x = self.bn1.forward(&self.conv1.forward(xs)?)?.relu()?;
        x = max_pool_3x3_s2(&x)?;
        for layer in &self.layers {
            for block in layer {
                x = block.forward(&x)?;
            }
        }
        Ok(x)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    #[test]
    fn max_pool_matches_candle_and_has_gradient() -> Result<()> {
        let dev = Device::Cpu;
        for (h, w) in [(8, 8), (7, 9), (15, 20), (1, 2)] {
            let x = Var::randn(0f32, 1.0, (2, 3, h, w), &dev)?;
            let ours = max_pool_3x3_s2(x.as_tensor())?;
            // candle's pool has no padding argument: pad with -inf by hand for the reference.
            let padded = x.as_tensor().pad_with_same(2, 1, 1)?.pad_with_same(3, 1, 1)?;
            let reference = padded.max_pool2d_with_stride(3, 2)?;
            assert_eq!(ours.dims(), reference.dims(), "{h}×{w}");
            let d = (ours.clone() - reference)?.abs()?.max_all()?.to_scalar::<f32>()?;
            assert_eq!(d, 0.0, "{h}×{w}: max-pool differs by {d}");
            let g = ours.sum_all()?.backward()?;
            let total = g.get(&x).expect("max-pool input gets a gradient").sum_all()?.to_scalar::<f32>()?;
            assert!(total > 0.0);
        }
        Ok(())
    }
}
