//! Shared building blocks for the adapters, written so that gradients flow through every one of them.
//!
//! candle-nn's fused `softmax_last_dim`, `layer_norm`, `rms_norm` and rope kernels have no backward pass:
//! `backward()` succeeds but nothing upstream of them receives a gradient. Everything here is composed of
//! differentiable primitives instead, so it is safe to train.

mod attention;
pub mod cpu;
mod linear;
mod mlp_resnet;
mod position;

pub use attention::{causal_mask, MultiheadAttention};
pub use linear::{add_rows, linear, linear_no_bias, mul_rows, repeat_batch, Linear};
pub use mlp_resnet::MlpResNet;
pub use position::{sine_position_embedding_2d, sinusoid_table_1d};

use candle_core::{DType, Module, Result, Tensor, D};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

/// `xs` in f32 when it is a 16-bit float (else as it is), for the steps that must not reduce in half precision.
fn upcast_half(xs: &Tensor) -> Result<Tensor> {
    if crate::device::is_half(xs.dtype()) {
        xs.to_dtype(DType::F32)
    } else {
        Ok(xs.clone())
    }
}

/// Differentiable softmax over `dim`, in `xs`'s dtype.
///
/// The max subtracted for stability is detached: softmax is shift-invariant, so the gradient is exact
/// and the backward graph stays small. A bf16/f16 input is exponentiated and normalized in f32 and the
/// probabilities cast back, as PyTorch's Llama attention does (`softmax(..., dtype=float32).to(q.dtype)`):
/// a bf16 sum over a few hundred keys keeps only 8 bits of mantissa.
pub fn softmax<Dim: candle_core::shape::Dim>(xs: &Tensor, dim: Dim) -> Result<Tensor> {
    let dim = dim.to_index(xs.shape(), "softmax")?;
    let x = upcast_half(xs)?;
    let max = x.max_keepdim(dim)?.detach();
    let exp = x.broadcast_sub(&max)?.exp()?;
    let sum = exp.sum_keepdim(dim)?;
    exp.broadcast_div(&sum)?.to_dtype(xs.dtype())
}

/// Scaled dot-product attention `softmax(q kᵀ · scale + bias) v` over the last two dimensions
/// (`q (…, T_q, d)`, `k`, `v (…, T_k, d)`, `bias` broadcast to `(…, T_q, T_k)`, e.g. −∞ on padded keys),
/// differentiable, in `v`'s dtype.
///
/// With bf16/f16 inputs the scores are computed from f32 copies of `q` and `k` and never rounded to half
/// precision: a logit of 30 rounded to bf16 is off by up to 0.06, which moves its softmax weight by 6 %
/// (fused attention kernels keep scores in f32 accumulators for the same reason). The probabilities are
/// cast to `v`'s dtype for the value product, as PyTorch's attention does.
pub fn scaled_dot_product_attention(q: &Tensor, k: &Tensor, v: &Tensor, scale: f64, bias: Option<&Tensor>) -> Result<Tensor> {
    let (q32, k32) = (upcast_half(q)?, upcast_half(k)?);
    let mut scores = (q32.matmul(&k32.t()?)? * scale)?;
    if let Some(bias) = bias {
        scores = scores.broadcast_add(&bias.to_dtype(scores.dtype())?)?;
    }
    softmax(&scores, D::Minus1)?.to_dtype(v.dtype())?.matmul(v)
}

/// Layer normalization over the last dimension, composed of differentiable ops.
///
/// Statistics are computed in f32 even for half-precision inputs, as PyTorch does; the normalized values
/// are cast back before the (input-dtype) affine.
pub fn layer_norm(xs: &Tensor, weight: &Tensor, bias: Option<&Tensor>, eps: f64) -> Result<Tensor> {
    let dtype = xs.dtype();
    let xs = upcast_half(xs)?;
    let mean = xs.mean_keepdim(D::Minus1)?;
    let centered = xs.broadcast_sub(&mean)?;
    let var = centered.sqr()?.mean_keepdim(D::Minus1)?;
    let normed = centered.broadcast_div(&(var + eps)?.sqrt()?)?.to_dtype(dtype)?;
    let scaled = mul_rows(&normed, weight)?;
    match bias {
        Some(b) => add_rows(&scaled, b),
        None => Ok(scaled),
    }
}

/// `nn.LayerNorm` with PyTorch's key names (`weight`, `bias`), initialized to ones/zeros.
#[derive(Debug, Clone)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Option<Tensor>,
    eps: f64,
}

impl LayerNorm {
    pub fn new(dim: usize, eps: f64, vb: VarBuilder) -> Result<Self> {
        let weight = vb.get_with_hints(dim, "weight", candle_nn::Init::Const(1.0))?;
        let bias = vb.get_with_hints(dim, "bias", candle_nn::Init::Const(0.0))?;
        Ok(Self { weight, bias: Some(bias), eps })
    }

    pub fn from_tensors(weight: Tensor, bias: Option<Tensor>, eps: f64) -> Self {
        Self { weight, bias, eps }
    }
}

impl Module for LayerNorm {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        layer_norm(xs, &self.weight, self.bias.as_ref(), self.eps)
    }
}

/// Activation functions used by the supported backbones, named as their configs name them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Activation {
    #[default]
    Relu,
    /// Exact (erf) GELU, PyTorch's `nn.GELU()` default.
    Gelu,
    /// tanh-approximated GELU.
    GeluTanh,
    /// OpenAI CLIP's `x * sigmoid(1.702 x)`.
    QuickGelu,
}

impl Module for Activation {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        match self {
            Activation::Relu => xs.relu(),
            Activation::Gelu => xs.gelu_erf(),
            Activation::GeluTanh => xs.gelu(),
            Activation::QuickGelu => xs * candle_nn::ops::sigmoid(&(xs * 1.702)?)?,
        }
    }
}

/// The randomness of one training pass (dropout masks, VAE noise), drawn from a RNG seeded by the run's
/// seed and the step: a run is reproducible and a resumed run continues exactly as an uninterrupted one.
/// (candle's CPU RNG cannot be seeded.) Shared behind a mutex because modules run with `&self`.
pub struct TrainRng(std::sync::Mutex<rand::rngs::StdRng>);

impl TrainRng {
    pub fn for_step(seed: u64, step: usize) -> Self {
        use rand::SeedableRng;
        // SplitMix-style mixing so neighbouring steps get unrelated streams.
        let mut z = seed ^ (step as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        Self(std::sync::Mutex::new(rand::rngs::StdRng::seed_from_u64(z ^ (z >> 31))))
    }

    /// Standard-normal samples of `shape`.
    pub fn normal(&self, shape: &[usize], device: &candle_core::Device) -> Result<Tensor> {
        use rand_distr::Distribution;
        let mut rng = self.0.lock().expect("train rng lock");
        let n = shape.iter().product();
        let v: Vec<f32> = (0..n).map(|_| rand_distr::StandardNormal.sample(&mut *rng)).collect();
        Tensor::from_vec(v, shape, device)
    }

    /// Inverted-dropout mask of `shape`: 0 with probability `p`, else `1/(1−p)`.
    pub fn dropout_mask(&self, shape: &[usize], p: f32, device: &candle_core::Device) -> Result<Tensor> {
        use rand::Rng;
        let mut rng = self.0.lock().expect("train rng lock");
        let n = shape.iter().product();
        let keep = 1.0 / (1.0 - p);
        let v: Vec<f32> = (0..n).map(|_| if rng.random::<f32>() < p { 0.0 } else { keep }).collect();
        Tensor::from_vec(v, shape, device)
    }
}

/// Dropout, active only in training passes (`rng` given); candle has no global train/eval mode.
pub fn dropout(xs: &Tensor, p: f32, rng: Option<&TrainRng>) -> Result<Tensor> {
    match rng {
        Some(rng) if p > 0.0 => xs * rng.dropout_mask(xs.dims(), p, xs.device())?.to_dtype(xs.dtype())?,
        _ => Ok(xs.clone()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    #[test]
    fn softmax_matches_candle_and_has_gradient() -> Result<()> {
        let dev = Device::Cpu;
        let x = Var::from_vec(vec![1f32, 2., 3., -1., 0.5, 4.], (2, 3), &dev)?;
        let ours = softmax(x.as_tensor(), D::Minus1)?;
        let fused = candle_nn::ops::softmax_last_dim(x.as_tensor())?;
        let diff = (ours.clone() - fused)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert!(diff < 1e-6, "softmax differs from candle's by {diff}");
        let w = Tensor::new(&[[1f32, 2., 3.], [3., 1., 2.]], &dev)?;
        let grads = (ours * w)?.sum_all()?.backward()?;
        let g = grads.get(&x).expect("softmax input gets a gradient");
        assert!(g.abs()?.sum_all()?.to_scalar::<f32>()? > 0.0);
        Ok(())
    }

    #[test]
    fn layer_norm_matches_candle_and_has_gradient() -> Result<()> {
        let dev = Device::Cpu;
        let x = Var::randn(0f32, 2.0, (4, 7), &dev)?;
        let w = Var::randn(1f32, 0.1, 7, &dev)?;
        let b = Var::randn(0f32, 0.1, 7, &dev)?;
        let ours = layer_norm(x.as_tensor(), w.as_tensor(), Some(b.as_tensor()), 1e-5)?;
        let fused = candle_nn::ops::layer_norm(x.as_tensor(), w.as_tensor(), b.as_tensor(), 1e-5)?;
        let diff = (ours.clone() - fused)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert!(diff < 1e-5, "layer norm differs from candle's by {diff}");
        let grads = ours.sqr()?.sum_all()?.backward()?;
        for (name, v) in [("x", &x), ("weight", &w), ("bias", &b)] {
            let g = grads.get(v).unwrap_or_else(|| panic!("{name} gets no gradient"));
            assert!(g.abs()?.sum_all()?.to_scalar::<f32>()? > 0.0, "{name} gradient is zero");
        }
        Ok(())
    }

    /// bf16 in, bf16 out, f32 inside: within bf16's rounding (2⁻⁸ relative) of the f32 result, rows of
    /// the softmax still summing to 1, and gradients reaching the bf16 input.
    #[test]
    fn half_precision_softmax_and_layer_norm_compute_in_f32() -> Result<()> {
        let dev = Device::Cpu;
        let x32 = Tensor::randn(0f32, 3.0, (4, 300), &dev)?;
        let x = Var::from_tensor(&x32.to_dtype(DType::BF16)?)?;
        let p = softmax(x.as_tensor(), D::Minus1)?;
        assert_eq!(p.dtype(), DType::BF16);
        let p_ref = softmax(&x.as_tensor().to_dtype(DType::F32)?, D::Minus1)?;
        let rel = ((p.to_dtype(DType::F32)? - &p_ref)?.abs()? / (&p_ref + 1e-30)?)?.max_all()?.to_scalar::<f32>()?;
        assert!(rel <= 1.0 / 256.0, "bf16 softmax is {rel} off relative to f32");
        let row_sums = p.to_dtype(DType::F32)?.sum(D::Minus1)?.to_vec1::<f32>()?;
        assert!(row_sums.iter().all(|s| (s - 1.0).abs() < 0.02), "{row_sums:?}");
        let w = Tensor::ones(300, DType::BF16, &dev)?;
        let y = layer_norm(x.as_tensor(), &w, None, 1e-5)?;
        assert_eq!(y.dtype(), DType::BF16);
        let y_ref = layer_norm(&x.as_tensor().to_dtype(DType::F32)?, &w.to_dtype(DType::F32)?, None, 1e-5)?;
        let diff = (y.to_dtype(DType::F32)? - y_ref)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert!(diff < 0.05, "bf16 layer norm differs from f32 by {diff}");
        let grads = ((p * 3.0)? + y)?.to_dtype(DType::F32)?.sqr()?.sum_all()?.backward()?;
        let g = grads.get(x.as_tensor()).expect("the bf16 input gets a gradient");
        assert_eq!(g.dtype(), DType::BF16);
        assert!(g.to_dtype(DType::F32)?.abs()?.sum_all()?.to_scalar::<f32>()? > 0.0);
        Ok(())
    }

    #[test]
    fn quick_gelu_and_gelu_values() -> Result<()> {
        let x = Tensor::new(&[-1f32, 0., 1.], &Device::Cpu)?;
        let q = Activation::QuickGelu.forward(&x)?.to_vec1::<f32>()?;
        let expect = [-1.0 / (1.0 + 1.702f32.exp()), 0.0, 1.0 / (1.0 + (-1.702f32).exp())];
        for (a, b) in q.iter().zip(expect) {
            assert!((a - b).abs() < 1e-6);
        }
        let g = Activation::Gelu.forward(&x)?.to_vec1::<f32>()?;
        assert!((g[2] - 0.841_344_7).abs() < 1e-5, "gelu(1) = {}", g[2]);
        Ok(())
    }
}
