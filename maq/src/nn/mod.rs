//! Shared building blocks for the adapters, written so that gradients flow through every one of them.
//!
//! candle-nn's fused `softmax_last_dim`, `layer_norm`, `rms_norm` and rope kernels have no backward pass:
//! `backward()` succeeds but nothing upstream of them receives a gradient. Everything here is composed of
//! differentiable primitives, or is a custom op with its own backward (tested against the composed
//! version), so it is safe to train.

mod attention;
pub mod cpu;
mod linear;
mod mlp_resnet;
mod position;

pub use attention::{causal_mask, FixedQueryAttention, MultiheadAttention};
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
///
/// On the CPU, over the last dimension, it is one op whose backward reads only its output
/// (`∂x = y ⊙ (∂y − Σ ∂y ⊙ y)`), so that of an attention's `(B, H, T, S)` scores the graph keeps the
/// probabilities alone, not the shifted scores and their exponentials as well.
pub fn softmax<Dim: candle_core::shape::Dim>(xs: &Tensor, dim: Dim) -> Result<Tensor> {
    let dim = dim.to_index(xs.shape(), "softmax")?;
    let x = upcast_half(xs)?;
    if dim + 1 == x.rank() && x.device().is_cpu() && x.dtype() == DType::F32 {
        return x.contiguous()?.apply_op1(SoftmaxLastDim)?.to_dtype(xs.dtype());
    }
    let max = x.max_keepdim(dim)?.detach();
    let exp = x.broadcast_sub(&max)?.exp()?;
    let sum = exp.sum_keepdim(dim)?;
    exp.broadcast_div(&sum)?.to_dtype(xs.dtype())
}

/// Softmax over the last dimension of a contiguous f32 CPU tensor, rows in parallel.
struct SoftmaxLastDim;

/// Rows of `n` values per parallel task at least this many values.
const SOFTMAX_ROWS_PER_TASK: usize = 1 << 14;

impl candle_core::CustomOp1 for SoftmaxLastDim {
    fn name(&self) -> &'static str {
        "softmax-last-dim"
    }

    fn cpu_fwd(
        &self,
        storage: &candle_core::CpuStorage,
        layout: &candle_core::Layout,
    ) -> Result<(candle_core::CpuStorage, candle_core::Shape)> {
        let x = cpu::f32_values(storage, layout, self.name())?;
        let n = layout.shape().dims().last().copied().unwrap_or(1).max(1);
        let rows = SOFTMAX_ROWS_PER_TASK.div_ceil(n).max(1);
        let out = cpu::vec_by_chunks(x.len(), rows * n, |i, block| {
            for (row, x) in block.chunks_exact_mut(n).zip(x[i * rows * n..].chunks_exact(n)) {
                let max = x.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                let mut sum = 0f32;
                for (v, &x) in row.iter_mut().zip(x) {
                    *v = (x - max).exp();
                    sum += *v;
                }
                let inv = 1.0 / sum;
                row.iter_mut().for_each(|v| *v *= inv);
            }
        });
        Ok((candle_core::CpuStorage::F32(out), layout.shape().clone()))
    }

    fn bwd(&self, _x: &Tensor, res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(grad.contiguous()?.apply_op2_no_bwd(&res.contiguous()?, &SoftmaxGrad)?))
    }
}

/// The backward of [`SoftmaxLastDim`] from the gradient and the output: `y ⊙ (g − Σ g ⊙ y)` per row.
struct SoftmaxGrad;

impl candle_core::CustomOp2 for SoftmaxGrad {
    fn name(&self) -> &'static str {
        "softmax-last-dim-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &candle_core::CpuStorage,
        l1: &candle_core::Layout,
        s2: &candle_core::CpuStorage,
        l2: &candle_core::Layout,
    ) -> Result<(candle_core::CpuStorage, candle_core::Shape)> {
        let (g, y) = (cpu::f32_values(s1, l1, self.name())?, cpu::f32_values(s2, l2, self.name())?);
        if l1.shape() != l2.shape() {
            candle_core::bail!("{}: gradient {:?} and output {:?} differ", self.name(), l1.shape(), l2.shape())
        }
        let n = l1.shape().dims().last().copied().unwrap_or(1).max(1);
        let rows = SOFTMAX_ROWS_PER_TASK.div_ceil(n).max(1);
        let out = cpu::vec_by_chunks(g.len(), rows * n, |i, block| {
            let start = i * rows * n;
            for (r, dst) in block.chunks_exact_mut(n).enumerate() {
                let at = start + r * n;
                let (g, y) = (&g[at..at + n], &y[at..at + n]);
                let dot: f32 = g.iter().zip(y).map(|(g, y)| g * y).sum();
                for ((d, &g), &y) in dst.iter_mut().zip(g).zip(y) {
                    *d = y * (g - dot);
                }
            }
        });
        Ok((candle_core::CpuStorage::F32(out), l1.shape().clone()))
    }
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
///
/// On the CPU in f32 it is one op (`LayerNormOp`) whose backward recomputes the row statistics from the
/// input, so that the graph keeps only the output, not the centered, normalized and scaled maps as well.
pub fn layer_norm(xs: &Tensor, weight: &Tensor, bias: Option<&Tensor>, eps: f64) -> Result<Tensor> {
    let cpu_f32 = |t: &Tensor| t.device().is_cpu() && t.dtype() == DType::F32;
    let d = xs.dims().last().copied().unwrap_or(0);
    let fits = weight.dims() == [d] && bias.is_none_or(|b| b.dims() == [d]);
    if fits && cpu_f32(xs) && cpu_f32(weight) && bias.is_none_or(cpu_f32) {
        let bias = match bias {
            Some(b) => b.contiguous()?,
            None => Tensor::zeros(d, DType::F32, xs.device())?,
        };
        return xs.contiguous()?.apply_op3(&weight.contiguous()?, &bias, LayerNormOp { eps: eps as f32 });
    }
    layer_norm_composed(xs, weight, bias, eps)
}

/// [`layer_norm`] of differentiable tensor ops, for any device and dtype.
fn layer_norm_composed(xs: &Tensor, weight: &Tensor, bias: Option<&Tensor>, eps: f64) -> Result<Tensor> {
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

/// Layer norm over the last dimension of contiguous f32 `(…, D)` maps with weight and bias `(D)`.
struct LayerNormOp {
    eps: f32,
}

/// Rows of `d` values per parallel task at least this many values.
const NORM_ROWS_PER_TASK: usize = 1 << 14;

impl LayerNormOp {
    /// (mean, 1/√(var + eps)) of one row.
    fn stats(&self, row: &[f32]) -> (f32, f32) {
        let n = row.len() as f32;
        let mean = row.iter().sum::<f32>() / n;
        let var = row.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / n;
        (mean, 1.0 / (var + self.eps).sqrt())
    }
}

impl candle_core::CustomOp3 for LayerNormOp {
    fn name(&self) -> &'static str {
        "layer-norm"
    }

    fn cpu_fwd(
        &self,
        s1: &candle_core::CpuStorage,
        l1: &candle_core::Layout,
        s2: &candle_core::CpuStorage,
        l2: &candle_core::Layout,
        s3: &candle_core::CpuStorage,
        l3: &candle_core::Layout,
    ) -> Result<(candle_core::CpuStorage, candle_core::Shape)> {
        let (x, w, b) =
            (cpu::f32_values(s1, l1, self.name())?, cpu::f32_values(s2, l2, self.name())?, cpu::f32_values(s3, l3, self.name())?);
        let d = w.len().max(1);
        let rows = NORM_ROWS_PER_TASK.div_ceil(d).max(1);
        let out = cpu::vec_by_chunks(x.len(), rows * d, |i, dst| {
            let src = &x[i * rows * d..i * rows * d + dst.len()];
            for (y, x) in dst.chunks_exact_mut(d).zip(src.chunks_exact(d)) {
                let (mean, rstd) = self.stats(x);
                for (((y, &x), &w), &b) in y.iter_mut().zip(x).zip(w).zip(b) {
                    *y = (x - mean) * rstd * w + b;
                }
            }
        });
        Ok((candle_core::CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        let grad_x = if x.track_op() { Some(x.apply_op3_no_bwd(w, &grad, &LayerNormInputGrad { eps: self.eps })?) } else { None };
        let (grad_w, grad_b) = if w.track_op() || b.track_op() {
            let both = x.apply_op2_no_bwd(&grad, &LayerNormAffineGrad { eps: self.eps, d: w.elem_count() })?;
            (w.track_op().then(|| both.get(0)).transpose()?, b.track_op().then(|| both.get(1)).transpose()?)
        } else {
            (None, None)
        };
        Ok((grad_x, grad_w, grad_b))
    }
}

/// `∂x = rstd · (ĝ − mean(ĝ) − x̂ · mean(ĝ ⊙ x̂))` per row, with `ĝ = g ⊙ w` and `x̂` the normalized input.
struct LayerNormInputGrad {
    eps: f32,
}

impl candle_core::CustomOp3 for LayerNormInputGrad {
    fn name(&self) -> &'static str {
        "layer-norm-input-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &candle_core::CpuStorage,
        l1: &candle_core::Layout,
        s2: &candle_core::CpuStorage,
        l2: &candle_core::Layout,
        s3: &candle_core::CpuStorage,
        l3: &candle_core::Layout,
    ) -> Result<(candle_core::CpuStorage, candle_core::Shape)> {
        let (x, w, g) =
            (cpu::f32_values(s1, l1, self.name())?, cpu::f32_values(s2, l2, self.name())?, cpu::f32_values(s3, l3, self.name())?);
        if x.len() != g.len() {
            candle_core::bail!("{}: input {:?} and gradient {:?} differ", self.name(), l1.shape(), l3.shape())
        }
        let d = w.len().max(1);
        let stats = LayerNormOp { eps: self.eps };
        let rows = NORM_ROWS_PER_TASK.div_ceil(d).max(1);
        let out = cpu::vec_by_chunks(x.len(), rows * d, |i, dst| {
            let start = i * rows * d;
            for (r, dx) in dst.chunks_exact_mut(d).enumerate() {
                let at = start + r * d;
                let (x, g) = (&x[at..at + d], &g[at..at + d]);
                let (mean, rstd) = stats.stats(x);
                let (mut mean_g, mut mean_gx) = (0f32, 0f32);
                for ((&x, &g), &w) in x.iter().zip(g).zip(w) {
                    let (gh, xh) = (g * w, (x - mean) * rstd);
                    mean_g += gh;
                    mean_gx += gh * xh;
                }
                let (mean_g, mean_gx) = (mean_g / d as f32, mean_gx / d as f32);
                for (((dx, &x), &g), &w) in dx.iter_mut().zip(x).zip(g).zip(w) {
                    let xh = (x - mean) * rstd;
                    *dx = rstd * (g * w - mean_g - xh * mean_gx);
                }
            }
        });
        Ok((candle_core::CpuStorage::F32(out), l1.shape().clone()))
    }
}

/// `(2, D)`: the weight's gradient `Σ g ⊙ x̂` and the bias's `Σ g` over all rows.
struct LayerNormAffineGrad {
    eps: f32,
    d: usize,
}

impl candle_core::CustomOp2 for LayerNormAffineGrad {
    fn name(&self) -> &'static str {
        "layer-norm-affine-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &candle_core::CpuStorage,
        l1: &candle_core::Layout,
        s2: &candle_core::CpuStorage,
        l2: &candle_core::Layout,
    ) -> Result<(candle_core::CpuStorage, candle_core::Shape)> {
        use rayon::prelude::*;
        let (x, g) = (cpu::f32_values(s1, l1, self.name())?, cpu::f32_values(s2, l2, self.name())?);
        let d = self.d.max(1);
        if x.len() != g.len() || x.len() % d != 0 {
            candle_core::bail!("{}: input {:?} and gradient {:?} for {d} features", self.name(), l1.shape(), l2.shape())
        }
        let stats = LayerNormOp { eps: self.eps };
        let rows = NORM_ROWS_PER_TASK.div_ceil(d).max(1);
        // Partial sums per block of rows, added in block order (the same result for any thread count).
        let block = |(x, g): (&[f32], &[f32])| {
            let mut acc = vec![0f32; 2 * d];
            for (x, g) in x.chunks_exact(d).zip(g.chunks_exact(d)) {
                let (mean, rstd) = stats.stats(x);
                let (gw, gb) = acc.split_at_mut(d);
                for (((gw, gb), &x), &g) in gw.iter_mut().zip(gb.iter_mut()).zip(x).zip(g) {
                    *gw += g * (x - mean) * rstd;
                    *gb += g;
                }
            }
            acc
        };
        let partial: Vec<Vec<f32>> = if cpu::worth_parallel(x.len()) {
            x.par_chunks(rows * d).zip(g.par_chunks(rows * d)).map(block).collect()
        } else {
            x.chunks(rows * d).zip(g.chunks(rows * d)).map(block).collect()
        };
        let mut out = vec![0f32; 2 * d];
        for p in partial {
            out.iter_mut().zip(p).for_each(|(o, p)| *o += p);
        }
        Ok((candle_core::CpuStorage::F32(out), candle_core::Shape::from((2, d))))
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

    /// A seed drawn from the pass's stream, for randomness regenerated where it is needed (dropout's mask in
    /// its backward).
    pub fn next_seed(&self) -> u64 {
        use rand::Rng;
        self.0.lock().expect("train rng lock").random::<u64>()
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
///
/// On the CPU (f32) the mask is never stored: element `i` is dropped when a hash of (a seed drawn from
/// `rng`, `i`) falls below `p`, and the backward regenerates it from the seed. PyTorch keeps a byte mask per
/// dropout; a kept f32 mask would be a full-size map per call (≈ 350 MB in an ACT training step at batch 8).
/// Elsewhere the mask is a tensor, multiplied with [`mul_by_constant`].
pub fn dropout(xs: &Tensor, p: f32, rng: Option<&TrainRng>) -> Result<Tensor> {
    match rng {
        Some(_) if p > 0.0 && xs.device().is_cpu() && xs.dtype() == DType::F32 => {
            xs.contiguous()?.apply_op1(HashedDropout::draw(p, rng).expect("p > 0 with an rng"))
        }
        Some(rng) if p > 0.0 => mul_by_constant(xs, &rng.dropout_mask(xs.dims(), p, xs.device())?.to_dtype(xs.dtype())?),
        _ => Ok(xs.clone()),
    }
}

/// Inverted dropout with the mask a function of (seed, element index): `x / (1 − p)` where kept, 0 where
/// dropped. The backward is the same op on the gradient (the mask regenerated).
#[derive(Debug, Clone, Copy)]
pub(crate) struct HashedDropout {
    seed: u64,
    p: f32,
}

impl HashedDropout {
    /// A new mask for a training pass, dropping with probability `p` (`None` when nothing is dropped).
    pub(crate) fn draw(p: f32, rng: Option<&TrainRng>) -> Option<Self> {
        rng.filter(|_| p > 0.0).map(|rng| Self { seed: rng.next_seed(), p })
    }

    /// The scale of the kept elements, `1/(1 − p)`.
    pub(crate) fn scale(&self) -> f32 {
        1.0 / (1.0 - self.p)
    }

    /// Whether element `i` is kept: the top 24 bits of SplitMix64(seed, i) as a uniform in [0, 1) against p.
    pub(crate) fn keeps(&self, i: usize) -> bool {
        let mut z = self.seed.wrapping_add((i as u64).wrapping_add(1).wrapping_mul(0x9E37_79B9_7F4A_7C15));
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        ((z >> 40) as f32) * (1.0 / (1u64 << 24) as f32) >= self.p
    }
}

impl candle_core::CustomOp1 for HashedDropout {
    fn name(&self) -> &'static str {
        "dropout"
    }

    fn cpu_fwd(
        &self,
        storage: &candle_core::CpuStorage,
        layout: &candle_core::Layout,
    ) -> Result<(candle_core::CpuStorage, candle_core::Shape)> {
        let x = cpu::f32_values(storage, layout, self.name())?;
        let scale = self.scale();
        const CHUNK: usize = cpu::VALUES_PER_TASK;
        let out = cpu::vec_by_chunks(x.len(), CHUNK, |c, dst| {
            for (j, (d, &v)) in dst.iter_mut().zip(&x[c * CHUNK..]).enumerate() {
                *d = if self.keeps(c * CHUNK + j) { v * scale } else { 0.0 };
            }
        });
        Ok((candle_core::CpuStorage::F32(out), layout.shape().clone()))
    }

    fn bwd(&self, _x: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(grad.contiguous()?.apply_op1_no_bwd(self)?))
    }
}

/// `xs · constant` (same shape), differentiated for `xs` only. candle's backward of a plain product also
/// computes a full-size gradient for the other factor and keeps it in the gradient store until the store
/// is dropped, after the optimizer step: for every dropout mask, a map the size of the activation that
/// nothing reads.
pub fn mul_by_constant(xs: &Tensor, constant: &Tensor) -> Result<Tensor> {
    xs.apply_op2(constant, MulByConstant)
}

/// The op of [`mul_by_constant`]: candle's own elementwise product on each device, with a backward for the
/// first argument alone.
struct MulByConstant;

/// candle's own elementwise product of two same-shape storages, on any backend.
fn same_shape_product<S: candle_core::backend::BackendStorage>(
    op: &str,
    s1: &S,
    l1: &candle_core::Layout,
    s2: &S,
    l2: &candle_core::Layout,
) -> candle_core::Result<(S, candle_core::Shape)> {
    if l1.shape() != l2.shape() {
        candle_core::bail!("{op}: {:?} times {:?}", l1.shape(), l2.shape())
    }
    Ok((s1.binary_impl::<candle_core::op::Mul>(s2, l1, l2)?, l1.shape().clone()))
}

impl candle_core::CustomOp2 for MulByConstant {
    fn name(&self) -> &'static str {
        "mul-by-constant"
    }

    fn cpu_fwd(
        &self,
        s1: &candle_core::CpuStorage,
        l1: &candle_core::Layout,
        s2: &candle_core::CpuStorage,
        l2: &candle_core::Layout,
    ) -> candle_core::Result<(candle_core::CpuStorage, candle_core::Shape)> {
        same_shape_product(self.name(), s1, l1, s2, l2)
    }

    #[cfg(feature = "cuda")]
    fn cuda_fwd(
        &self,
        s1: &candle_core::CudaStorage,
        l1: &candle_core::Layout,
        s2: &candle_core::CudaStorage,
        l2: &candle_core::Layout,
    ) -> candle_core::Result<(candle_core::CudaStorage, candle_core::Shape)> {
        same_shape_product(self.name(), s1, l1, s2, l2)
    }

    fn bwd(&self, _xs: &Tensor, constant: &Tensor, _res: &Tensor, grad: &Tensor) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        Ok((Some(grad.mul(constant)?), None))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    /// The CPU dropout drops about p of the elements, scales the rest by 1/(1−p), regenerates the same mask
    /// for its gradient, and gives another mask on the next draw.
    #[test]
    fn hashed_dropout_masks_its_gradient_alike() -> Result<()> {
        let dev = Device::Cpu;
        let n = 100_000;
        let x = Var::from_tensor(&Tensor::ones(n, DType::F32, &dev)?)?;
        let rng = TrainRng::for_step(3, 7);
        let y = dropout(x.as_tensor(), 0.1, Some(&rng))?;
        let values = y.to_vec1::<f32>()?;
        let dropped = values.iter().filter(|v| **v == 0.0).count() as f64 / n as f64;
        assert!((dropped - 0.1).abs() < 0.005, "dropped {dropped}");
        assert!(values.iter().all(|v| *v == 0.0 || (v - 1.0 / 0.9).abs() < 1e-6));
        let grad = y.sum_all()?.backward()?.get(&x).expect("gradient").to_vec1::<f32>()?;
        assert_eq!(grad, values, "the gradient's mask is the output's");
        let again = dropout(x.as_tensor(), 0.1, Some(&rng))?.to_vec1::<f32>()?;
        assert!(again != values, "a second call draws another mask");
        let same = dropout(x.as_tensor(), 0.1, Some(&TrainRng::for_step(3, 7)))?.to_vec1::<f32>()?;
        assert_eq!(same, values, "the same (seed, step) gives the same mask");
        assert_eq!(dropout(x.as_tensor(), 0.1, None)?.to_vec1::<f32>()?, vec![1.0; n], "no rng: identity");
        Ok(())
    }

    /// The constant factor gets no gradient (candle's product would store a full-size one for it), the
    /// other the product's.
    #[test]
    fn mul_by_constant_differentiates_one_factor() -> Result<()> {
        let dev = Device::Cpu;
        let x = Var::from_vec(vec![1f32, -2., 3., 0.5], (2, 2), &dev)?;
        let mask = Tensor::new(&[[0f32, 2.], [2., 0.]], &dev)?;
        let w = Tensor::new(&[[1f32, 2.], [3., 4.]], &dev)?;
        let y = mul_by_constant(x.as_tensor(), &mask)?;
        assert_eq!(y.to_vec2::<f32>()?, (x.as_tensor() * &mask)?.to_vec2::<f32>()?);
        let grads = (y * &w)?.sum_all()?.backward()?;
        assert_eq!(grads.get(&x).expect("x's gradient").to_vec2::<f32>()?, [[0., 4.], [6., 0.]]);
        assert!(grads.get(&mask).is_none(), "the constant got a gradient");
        let plain = ((x.as_tensor() * &mask)? * &w)?.sum_all()?.backward()?;
        assert!(plain.get(&mask).is_some(), "candle's product stores one for it (if not, this op can go)");
        Ok(())
    }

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

    /// The one-op CPU softmax (last dimension) equals the composed one (the same rows as the first
    /// dimension of the transpose), forward and backward, with masked (−∞) entries and rows split over
    /// threads.
    #[test]
    fn last_dim_softmax_op_matches_the_composed_one() -> Result<()> {
        let dev = Device::Cpu;
        let (rows, n) = (300, 77);
        let x = Tensor::randn(0f32, 3.0, (rows, n), &dev)?;
        let masked = Tensor::arange(0u32, n as u32, &dev)?.ge(70u32)?.broadcast_as((rows, n))?;
        let x = Var::from_tensor(&masked.where_cond(&Tensor::full(f32::NEG_INFINITY, (rows, n), &dev)?, &x)?)?;
        let fused = softmax(x.as_tensor(), D::Minus1)?;
        let composed = softmax(&x.as_tensor().t()?, 0)?.t()?;
        let diff = |a: &Tensor, b: &Tensor| -> Result<f32> { (a - b)?.abs()?.max_all()?.to_scalar::<f32>() };
        assert!(diff(&fused, &composed)? < 1e-6);
        let w = Tensor::randn(0f32, 1.0, (rows, n), &dev)?;
        let (a, b) = ((fused * &w)?.sum_all()?.backward()?, (composed * &w)?.sum_all()?.backward()?);
        let (ga, gb) = (a.get(&x).expect("gradient"), b.get(&x).expect("gradient"));
        // Random rows (std 3) reach probabilities near 1, whose gradients are |w|-sized: f32 rounding.
        assert!(diff(ga, gb)? < 1e-5, "gradients differ by {}", diff(ga, gb)?);
        assert!(ga.abs()?.sum_all()?.to_scalar::<f32>()? > 0.0);
        Ok(())
    }

    #[test]
    fn layer_norm_matches_candle_and_has_gradient() -> Result<()> {
        let dev = Device::Cpu;
        // The one-op CPU layer norm against the composed one, forward and every gradient (rows split over
        // threads), with and without a bias.
        let x = Var::randn(0f32, 2.0, (3, 900, 24), &dev)?;
        let w = Var::randn(1f32, 0.3, 24, &dev)?;
        let b = Var::randn(0f32, 0.3, 24, &dev)?;
        let target = Tensor::randn(0f32, 1.0, (3, 900, 24), &dev)?;
        let diff = |a: &Tensor, b: &Tensor| -> Result<f32> { (a - b)?.abs()?.max_all()?.to_scalar::<f32>() };
        for bias in [Some(b.as_tensor()), None] {
            let fused = layer_norm(x.as_tensor(), w.as_tensor(), bias, 1e-5)?;
            let composed = layer_norm_composed(x.as_tensor(), w.as_tensor(), bias, 1e-5)?;
            assert!(diff(&fused, &composed)? < 1e-5);
            let ga = (&fused * &target)?.sum_all()?.backward()?;
            let gb = (&composed * &target)?.sum_all()?.backward()?;
            for v in [&x, &w].into_iter().chain(bias.map(|_| &b)) {
                let (a, c) = (ga.get(v).expect("gradient"), gb.get(v).expect("gradient"));
                let scale = c.abs()?.max_all()?.to_scalar::<f32>()?.max(1.0);
                assert!(diff(a, c)? < 1e-4 * scale, "gradient differs by {}", diff(a, c)?);
            }
            assert_eq!(bias.is_some(), ga.get(&b).is_some());
        }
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
