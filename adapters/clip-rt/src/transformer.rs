//! open_clip's transformer, shared by the vision tower, the text tower and the action decoder: pre-LN
//! residual blocks with keys `resblocks.N.{ln_1, attn.in_proj_weight, attn.in_proj_bias, attn.out_proj, ln_2,
//! mlp.c_fc, mlp.c_proj}` (batch-first here; open_clip 2.24 runs sequence-first, which changes nothing).
//!
//! The packed q/k/v projection is `maq::nn::MultiheadAttention`'s; the output projection and the MLP are
//! [`LoraLinear`]s, the layers PEFT's `all-linear` adapts (`attn.out_proj` is an `nn.Linear`, `in_proj` a bare
//! parameter), so LoRA reaches the same modules as it would in open_clip.

use candle_core::{Module, Tensor};
use candle_nn::VarBuilder;
use maq::nn::{Activation, LayerNorm, MultiheadAttention, TrainRng};
use maq_lora::{LoraBuilder, LoraLinear};

use crate::Result;

/// The width, heads, MLP, depth and activation of one open_clip `Transformer`.
#[derive(Debug, Clone, Copy)]
pub struct TransformerGeometry {
    pub width: usize,
    pub heads: usize,
    pub mlp_width: usize,
    pub layers: usize,
    pub activation: Activation,
    pub norm_eps: f64,
}

/// `ResidualAttentionBlock`: `x + out_proj(attn(ln_1 x))`, then `x + c_proj(act(c_fc(ln_2 x)))`.
struct ResidualAttentionBlock {
    ln_1: LayerNorm,
    attn: MultiheadAttention,
    out_proj: LoraLinear,
    ln_2: LayerNorm,
    c_fc: LoraLinear,
    c_proj: LoraLinear,
    act: Activation,
}

impl ResidualAttentionBlock {
    fn new(g: &TransformerGeometry, vb: VarBuilder, lora: Option<&LoraBuilder>) -> Result<Self> {
        let (d, mlp) = (g.width, g.mlp_width);
        let attn_vb = vb.pp("attn");
        Ok(Self {
            ln_1: LayerNorm::new(d, g.norm_eps, vb.pp("ln_1"))?,
            attn: MultiheadAttention::input_projection_only(d, g.heads, 0.0, attn_vb.clone())?,
            out_proj: LoraLinear::new(d, d, true, attn_vb.pp("out_proj"), lora)?,
            ln_2: LayerNorm::new(d, g.norm_eps, vb.pp("ln_2"))?,
            c_fc: LoraLinear::new(d, mlp, true, vb.pp("mlp").pp("c_fc"), lora)?,
            c_proj: LoraLinear::new(mlp, d, true, vb.pp("mlp").pp("c_proj"), lora)?,
            act: g.activation,
        })
    }

    /// `x (B, T, D)` → `(B, T, D)`; `mask (T, T)` additive (the text tower's causal mask).
    fn forward(&self, x: &Tensor, mask: Option<&Tensor>, rng: Option<&TrainRng>) -> Result<Tensor> {
        let h = self.ln_1.forward(x)?;
        let attended = self.attn.attend(&h, &h, &h, mask, None, rng)?; // (B, T, D), before out_proj
        let x = (x + self.out_proj.forward_t(&attended, rng)?)?;
        let h = self.act.forward(&self.c_fc.forward_t(&self.ln_2.forward(&x)?, rng)?)?; // (B, T, mlp)
        Ok((&x + self.c_proj.forward_t(&h, rng)?)?)
    }
}

/// open_clip's `Transformer`: `resblocks.0 .. resblocks.{layers-1}` under `vb`.
pub struct Transformer {
    resblocks: Vec<ResidualAttentionBlock>,
}

impl Transformer {
    pub fn new(g: &TransformerGeometry, vb: VarBuilder, lora: Option<&LoraBuilder>) -> Result<Self> {
        let resblocks =
            (0..g.layers).map(|i| ResidualAttentionBlock::new(g, vb.pp("resblocks").pp(i), lora)).collect::<Result<Vec<_>>>()?;
        Ok(Self { resblocks })
    }

    /// `x (B, T, D)` → `(B, T, D)`.
    pub fn forward(&self, x: &Tensor, mask: Option<&Tensor>, rng: Option<&TrainRng>) -> Result<Tensor> {
        let mut x = x.clone();
        for block in &self.resblocks {
            x = block.forward(&x, mask, rng)?;
        }
        Ok(x)
    }
}

/// `F.normalize(x, dim=-1)`: rows of `x (B, E)` scaled to unit L2 norm (norms below 1e-12 clamped, as
/// PyTorch does), differentiable.
pub fn l2_normalize(x: &Tensor) -> Result<Tensor> {
    let norm = x.sqr()?.sum_keepdim(1)?.sqrt()?.maximum(1e-12)?;
    Ok(x.broadcast_div(&norm)?)
}
