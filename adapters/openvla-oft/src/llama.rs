//! Llama-2 as OpenVLA-OFT runs it: `transformers`' `LlamaModel` (key names `embed_tokens`,
//! `layers.N.{input_layernorm,self_attn.{q,k,v,o}_proj,post_attention_layernorm,mlp.{gate,up,down}_proj}`,
//! `norm`) with **bidirectional** attention — every token attends to every non-pad token — returning the
//! final (normed) hidden states. RMSNorm and rotary embeddings are composed of differentiable ops, since
//! candle's fused `rms_norm` and `rope` kernels have no backward pass.

use candle_core::{DType, Device, Module, Tensor, D};
use candle_nn::{Embedding, Init, VarBuilder};
use maq::nn::{scaled_dot_product_attention, TrainRng};
use maq_lora::{LoraBuilder, LoraLinear};

use crate::config::LlamaConfig;
use crate::vit::lora_linear;
use crate::Result;

/// `x / sqrt(mean(x²) + eps) · weight`, statistics in f32 as `LlamaRMSNorm` computes them.
pub struct RmsNorm {
    weight: Tensor,
    eps: f64,
}

impl RmsNorm {
    pub fn new(dim: usize, eps: f64, vb: VarBuilder) -> Result<Self> {
        Ok(Self { weight: vb.get_with_hints(dim, "weight", Init::Const(1.0))?, eps })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dtype = x.dtype();
        let xf = x.to_dtype(DType::F32)?;
        let inv_rms = (xf.sqr()?.mean_keepdim(D::Minus1)? + self.eps)?.sqrt()?.recip()?;
        Ok(xf.broadcast_mul(&inv_rms)?.to_dtype(dtype)?.broadcast_mul(&self.weight)?)
    }
}

/// Rotary tables for positions `0..len`: `cos`, `sin` of shape `(len, head_dim)`, each frequency twice
/// (`transformers`' half-split layout, rotated with `rotate_half`). The angles are computed in f32 and only
/// the cosines and sines cast to `dtype`, as `LlamaRotaryEmbedding` does: a bf16 angle `position · freq`
/// would be off by up to a radian at position 500.
pub fn rotary_tables(len: usize, head_dim: usize, theta: f64, dtype: DType, device: &Device) -> Result<(Tensor, Tensor)> {
    let half = head_dim / 2;
    let inv_freq: Vec<f32> = (0..half).map(|i| (1.0 / theta.powf(2.0 * i as f64 / head_dim as f64)) as f32).collect();
    let inv_freq = Tensor::from_vec(inv_freq, (1, half), device)?;
    let pos = Tensor::arange(0u32, len as u32, device)?.to_dtype(DType::F32)?.reshape((len, 1))?;
    let freqs = pos.broadcast_mul(&inv_freq)?; // (len, half)
    let emb = Tensor::cat(&[&freqs, &freqs], 1)?; // (len, head_dim)
    Ok((emb.cos()?.to_dtype(dtype)?, emb.sin()?.to_dtype(dtype)?))
}

/// `x · cos + rotate_half(x) · sin` for `x (B, H, S, hd)`, `rotate_half(x) = [−x₂, x₁]`.
fn apply_rotary(x: &Tensor, cos: &Tensor, sin: &Tensor) -> Result<Tensor> {
    let hd = x.dim(D::Minus1)?;
    let (x1, x2) = (x.narrow(D::Minus1, 0, hd / 2)?, x.narrow(D::Minus1, hd / 2, hd / 2)?);
    let rotated = Tensor::cat(&[&x2.neg()?, &x1], D::Minus1)?;
    Ok((x.broadcast_mul(cos)? + rotated.broadcast_mul(sin)?)?)
}

struct SelfAttention {
    q_proj: LoraLinear,
    k_proj: LoraLinear,
    v_proj: LoraLinear,
    o_proj: LoraLinear,
    num_heads: usize,
    num_kv_heads: usize,
    head_dim: usize,
}

impl SelfAttention {
    fn new(cfg: &LlamaConfig, vb: VarBuilder, lora: Option<&LoraBuilder>) -> Result<Self> {
        let (d, hd) = (cfg.hidden_size, cfg.head_dim());
        let kv = cfg.num_key_value_heads * hd;
        Ok(Self {
            q_proj: lora_linear(d, d, false, vb.pp("q_proj"), lora)?,
            k_proj: lora_linear(d, kv, false, vb.pp("k_proj"), lora)?,
            v_proj: lora_linear(d, kv, false, vb.pp("v_proj"), lora)?,
            o_proj: lora_linear(d, d, false, vb.pp("o_proj"), lora)?,
            num_heads: cfg.num_attention_heads,
            num_kv_heads: cfg.num_key_value_heads,
            head_dim: hd,
        })
    }

    /// `x (B, S, D)`; `key_bias (B, 1, 1, S)` (f32) is 0 for real tokens and −∞ for padding.
    fn forward(&self, x: &Tensor, cos: &Tensor, sin: &Tensor, key_bias: &Tensor, rng: Option<&TrainRng>) -> Result<Tensor> {
        let (b, s, d) = x.dims3()?;
        let heads = |t: Tensor, n: usize| -> Result<Tensor> { Ok(t.reshape((b, s, n, self.head_dim))?.transpose(1, 2)?.contiguous()?) };
        let q = apply_rotary(&heads(self.q_proj.forward_t(x, rng)?, self.num_heads)?, cos, sin)?;
        let k = apply_rotary(&heads(self.k_proj.forward_t(x, rng)?, self.num_kv_heads)?, cos, sin)?;
        let v = heads(self.v_proj.forward_t(x, rng)?, self.num_kv_heads)?;
        // Grouped-query attention: each key/value head serves `num_heads / num_kv_heads` query heads.
        let group = self.num_heads / self.num_kv_heads;
        let repeat = |t: Tensor| -> Result<Tensor> {
            if group == 1 {
                return Ok(t);
            }
            Ok(t.unsqueeze(2)?.broadcast_as((b, self.num_kv_heads, group, s, self.head_dim))?.reshape((
                b,
                self.num_heads,
                s,
                self.head_dim,
            ))?)
        };
        let (k, v) = (repeat(k)?, repeat(v)?);
        let out = scaled_dot_product_attention(&q, &k, &v.contiguous()?, (self.head_dim as f64).powf(-0.5), Some(key_bias))?; // (B, H, S, hd)
        Ok(self.o_proj.forward_t(&out.transpose(1, 2)?.reshape((b, s, d))?, rng)?)
    }
}

/// SwiGLU MLP: `down(silu(gate x) · up x)`.
struct Mlp {
    gate_proj: LoraLinear,
    up_proj: LoraLinear,
    down_proj: LoraLinear,
}

impl Mlp {
    fn new(cfg: &LlamaConfig, vb: VarBuilder, lora: Option<&LoraBuilder>) -> Result<Self> {
        let (d, f) = (cfg.hidden_size, cfg.intermediate_size);
        Ok(Self {
            gate_proj: lora_linear(d, f, false, vb.pp("gate_proj"), lora)?,
            up_proj: lora_linear(d, f, false, vb.pp("up_proj"), lora)?,
            down_proj: lora_linear(f, d, false, vb.pp("down_proj"), lora)?,
        })
    }

    fn forward(&self, x: &Tensor, rng: Option<&TrainRng>) -> Result<Tensor> {
        let gate = candle_nn::ops::silu(&self.gate_proj.forward_t(x, rng)?)?;
        Ok(self.down_proj.forward_t(&(gate * self.up_proj.forward_t(x, rng)?)?, rng)?)
    }
}

struct DecoderLayer {
    input_layernorm: RmsNorm,
    self_attn: SelfAttention,
    post_attention_layernorm: RmsNorm,
    mlp: Mlp,
}

/// `LlamaForCausalLM` under `vb` (`model.*`, `lm_head`): the decoder stack and its embedding.
pub struct Llama {
    cfg: LlamaConfig,
    embed_tokens: Embedding,
    layers: Vec<DecoderLayer>,
    norm: RmsNorm,
}

impl Llama {
    pub fn new(cfg: &LlamaConfig, vb: VarBuilder, lora: Option<&LoraBuilder>) -> Result<Self> {
        let m = vb.pp("model");
        let d = cfg.hidden_size;
        let embeddings = m.pp("embed_tokens").get_with_hints((cfg.vocab_size, d), "weight", Init::Randn { mean: 0.0, stdev: 0.02 })?;
        let layers = (0..cfg.num_hidden_layers)
            .map(|i| {
                let l = m.pp("layers").pp(i);
                Ok(DecoderLayer {
                    input_layernorm: RmsNorm::new(d, cfg.rms_norm_eps, l.pp("input_layernorm"))?,
                    self_attn: SelfAttention::new(cfg, l.pp("self_attn"), lora)?,
                    post_attention_layernorm: RmsNorm::new(d, cfg.rms_norm_eps, l.pp("post_attention_layernorm"))?,
                    mlp: Mlp::new(cfg, l.pp("mlp"), lora)?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let norm = RmsNorm::new(d, cfg.rms_norm_eps, m.pp("norm"))?;
        // The token head is in the checkpoint (and a LoRA target), but OFT regresses actions from hidden states.
        lora_linear(d, cfg.vocab_size, false, vb.pp("lm_head"), lora)?;
        Ok(Self { cfg: cfg.clone(), embed_tokens: Embedding::new(embeddings, d), layers, norm })
    }

    /// The dtype of the weights (the token embedding's), which the hidden states carry.
    pub fn dtype(&self) -> DType {
        self.embed_tokens.embeddings().dtype()
    }

    /// Input embeddings of token ids `(B, S)` or `(S)`.
    pub fn embed(&self, ids: &Tensor) -> Result<Tensor> {
        Ok(self.embed_tokens.forward(ids)?)
    }

    /// Final hidden states `(B, S, D)` for input embeddings `(B, S, D)`; `valid (B, S)` is 1 for real tokens
    /// and 0 for padding, which no token attends to. Positions are `0..S` (padding sits at the end).
    pub fn forward_embeds(&self, embeds: &Tensor, valid: &Tensor, rng: Option<&TrainRng>) -> Result<Tensor> {
        let (b, s, _d) = embeds.dims3()?;
        let dtype = embeds.dtype();
        let (cos, sin) = rotary_tables(s, self.cfg.head_dim(), self.cfg.rope_theta, dtype, embeds.device())?;
        // f32, as the attention scores it is added to are (see `scaled_dot_product_attention`).
        let pad = valid.to_dtype(DType::U8)?.eq(0u8)?.reshape((b, 1, 1, s))?;
        let zeros = Tensor::zeros((b, 1, 1, s), DType::F32, embeds.device())?;
        let key_bias = pad.where_cond(&Tensor::full(f32::NEG_INFINITY, (b, 1, 1, s), embeds.device())?, &zeros)?;
        let mut x = embeds.clone();
        for layer in &self.layers {
            let h = layer.self_attn.forward(&layer.input_layernorm.forward(&x)?, &cos, &sin, &key_bias, rng)?;
            x = (x + h)?;
            let h = layer.mlp.forward(&layer.post_attention_layernorm.forward(&x)?, rng)?;
            x = (x + h)?;
        }
        self.norm.forward(&x)
    }

    /// Tensors the action path never reads.
    pub fn unused_prefixes() -> Vec<String> {
        vec!["lm_head".into()]
    }
}
