//! `timm`'s VisionTransformer as Prismatic uses it: patch tokens of the second-to-last block, with `timm`'s
//! key names (`patch_embed.proj`, `blocks.N.{norm1,attn.qkv,attn.proj,ls1.scale_factor,norm2,mlp.fc1,mlp.fc2,
//! ls2.scale_factor}`, `norm`, `attn_pool.*`). Prismatic renames LayerScale's `gamma` to `scale_factor`
//! because Hugging Face rewrites parameters named `gamma` on load.

use candle_core::{Module, Tensor};
use candle_nn::{Init, VarBuilder};
use maq::nn::{scaled_dot_product_attention, Activation, LayerNorm, TrainRng};
use maq_lora::{LoraBuilder, LoraLinear};

use crate::config::VitConfig;
use crate::Result;

/// A linear layer that LoRA may adapt (`all-linear` targets every one of them).
pub(crate) fn lora_linear(i: usize, o: usize, bias: bool, vb: VarBuilder, lora: Option<&LoraBuilder>) -> Result<LoraLinear> {
    Ok(LoraLinear::new(i, o, bias, vb, lora)?)
}

/// Multi-head self-attention with a packed `qkv` projection.
struct Attention {
    qkv: LoraLinear,
    proj: LoraLinear,
    num_heads: usize,
}

impl Attention {
    fn new(cfg: &VitConfig, vb: VarBuilder, lora: Option<&LoraBuilder>) -> Result<Self> {
        let d = cfg.width;
        Ok(Self {
            qkv: lora_linear(d, 3 * d, true, vb.pp("qkv"), lora)?,
            proj: lora_linear(d, d, true, vb.pp("proj"), lora)?,
            num_heads: cfg.num_heads,
        })
    }

    fn forward(&self, x: &Tensor, rng: Option<&TrainRng>) -> Result<Tensor> {
        let (b, t, d) = x.dims3()?;
        let hd = d / self.num_heads;
        // (B, T, 3D) → (3, B, H, T, hd), the order timm unbinds q, k, v in.
        let qkv = self.qkv.forward_t(x, rng)?.reshape((b, t, 3, self.num_heads, hd))?.permute((2, 0, 3, 1, 4))?;
        let (q, k, v) = (qkv.get(0)?.contiguous()?, qkv.get(1)?.contiguous()?, qkv.get(2)?.contiguous()?);
        let out = scaled_dot_product_attention(&q, &k, &v, (hd as f64).powf(-0.5), None)?; // (B, H, T, hd)
        Ok(self.proj.forward_t(&out.transpose(1, 2)?.reshape((b, t, d))?, rng)?)
    }
}

/// `fc1 → act → fc2`.
struct Mlp {
    fc1: LoraLinear,
    fc2: LoraLinear,
    act: Activation,
}

impl Mlp {
    fn new(d: usize, hidden: usize, act: Activation, vb: VarBuilder, lora: Option<&LoraBuilder>) -> Result<Self> {
        Ok(Self { fc1: lora_linear(d, hidden, true, vb.pp("fc1"), lora)?, fc2: lora_linear(hidden, d, true, vb.pp("fc2"), lora)?, act })
    }

    fn forward(&self, x: &Tensor, rng: Option<&TrainRng>) -> Result<Tensor> {
        Ok(self.fc2.forward_t(&self.act.forward(&self.fc1.forward_t(x, rng)?)?, rng)?)
    }
}

/// FiLM's modulation of one block, `x ← (1 + γ) x + β` after attention, with `γ = scale(ℓ)`, `β = shift(ℓ)`
/// projected from the mean language embedding `ℓ` (OpenVLA-OFT's `FiLMedVisionTransformerBlock`).
pub struct Film {
    scale: candle_nn::Linear,
    shift: candle_nn::Linear,
}

impl Film {
    fn new(llm_dim: usize, vision_dim: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            scale: candle_nn::linear(llm_dim, vision_dim, vb.pp("scale"))?,
            shift: candle_nn::linear(llm_dim, vision_dim, vb.pp("shift"))?,
        })
    }

    /// `(γ, β)`, each `(B, 1, D_vision)` in `dtype` (the tower's), for the mean language embedding `(B, D_llm)`;
    /// the projections compute in their own (f32) weights' dtype.
    fn modulation(&self, language: &Tensor, dtype: candle_core::DType) -> Result<(Tensor, Tensor)> {
        let language = language.to_dtype(self.scale.weight().dtype())?;
        let project = |l: &candle_nn::Linear| -> Result<Tensor> { Ok(l.forward(&language)?.unsqueeze(1)?.to_dtype(dtype)?) };
        Ok((project(&self.scale)?, project(&self.shift)?))
    }
}

/// A pre-norm block: `x + ls1(attn(norm1 x))`, then `x + ls2(mlp(norm2 x))`.
struct Block {
    norm1: LayerNorm,
    attn: Attention,
    ls1: Option<Tensor>,
    norm2: LayerNorm,
    mlp: Mlp,
    ls2: Option<Tensor>,
    film: Option<Film>,
}

impl Block {
    fn new(cfg: &VitConfig, film_dim: Option<usize>, vb: VarBuilder, lora: Option<&LoraBuilder>) -> Result<Self> {
        let d = cfg.width;
        // timm's DINOv2 init_values = 1e-5.
        let layer_scale = |name: &str| -> Result<Option<Tensor>> {
            Ok(if cfg.layer_scale { Some(vb.pp(name).get_with_hints(d, "scale_factor", Init::Const(1e-5))?) } else { None })
        };
        Ok(Self {
            norm1: LayerNorm::new(d, cfg.norm_eps, vb.pp("norm1"))?,
            attn: Attention::new(cfg, vb.pp("attn"), lora)?,
            ls1: layer_scale("ls1")?,
            norm2: LayerNorm::new(d, cfg.norm_eps, vb.pp("norm2"))?,
            mlp: Mlp::new(d, cfg.mlp_hidden, cfg.activation, vb.pp("mlp"), lora)?,
            ls2: layer_scale("ls2")?,
            film: match film_dim {
                Some(llm_dim) => Some(Film::new(llm_dim, d, vb.clone())?),
                None => None,
            },
        })
    }

    fn forward(&self, x: &Tensor, language: Option<&Tensor>, rng: Option<&TrainRng>) -> Result<Tensor> {
        let scaled = |y: Tensor, ls: &Option<Tensor>| -> Result<Tensor> {
            Ok(match ls {
                Some(g) => y.broadcast_mul(g)?,
                None => y,
            })
        };
        let mut x = (x + scaled(self.attn.forward(&self.norm1.forward(x)?, rng)?, &self.ls1)?)?;
        if let (Some(film), Some(language)) = (&self.film, language) {
            let (gamma, beta) = film.modulation(language, x.dtype())?;
            x = x.broadcast_mul(&(gamma + 1.0)?)?.broadcast_add(&beta)?;
        }
        Ok((&x + scaled(self.mlp.forward(&self.norm2.forward(&x)?, rng)?, &self.ls2)?)?)
    }
}

/// One ViT tower. With FiLM (`film_dim` = the LLM width) every block carries `scale` / `shift` projections.
pub struct VisionTransformer {
    cfg: VitConfig,
    /// `patch_embed.proj.weight (D, 3, p, p)` flattened to `(D, 3·p·p)`: a stride-p convolution is a
    /// matmul over non-overlapping patches, and this way it is differentiable and cheap.
    patch_weight: Tensor,
    patch_bias: Tensor,
    prefix_tokens: Option<Tensor>,
    pos_embed: Tensor,
    blocks: Vec<Block>,
}

impl VisionTransformer {
    pub fn new(cfg: &VitConfig, film_dim: Option<usize>, vb: VarBuilder, lora: Option<&LoraBuilder>) -> Result<Self> {
        let (d, p) = (cfg.width, cfg.patch_size);
        let pe = vb.pp("patch_embed").pp("proj");
        let fan_in = (3 * p * p) as f64;
        let bound = 1.0 / fan_in.sqrt();
        let patch_weight = pe.get_with_hints((d, 3, p, p), "weight", Init::Uniform { lo: -bound, up: bound })?.reshape((d, 3 * p * p))?;
        let patch_bias = pe.get_with_hints(d, "bias", Init::Const(0.0))?;
        let token = |name: &str, n: usize| vb.get_with_hints((1, n, d), name, Init::Randn { mean: 0.0, stdev: 0.02 });
        let mut prefix = Vec::new();
        if cfg.class_token {
            prefix.push(token("cls_token", 1)?);
        }
        if cfg.reg_tokens > 0 {
            prefix.push(token("reg_token", cfg.reg_tokens)?);
        }
        let prefix_tokens = if prefix.is_empty() { None } else { Some(Tensor::cat(&prefix, 1)?) };
        let pos_embed = token("pos_embed", cfg.num_patches())?;
        let blocks = (0..cfg.depth).map(|i| Block::new(cfg, film_dim, vb.pp("blocks").pp(i), lora)).collect::<Result<Vec<_>>>()?;
        // In the checkpoint but not on Prismatic's path (it reads block depth−2, before the final norm and
        // SigLIP's pooling head): built so that parameter counts, LoRA targets and strict loading see them.
        LayerNorm::new(d, cfg.norm_eps, vb.pp("norm"))?;
        if cfg.attention_pool {
            let ap = vb.pp("attn_pool");
            ap.get_with_hints((1, 1, d), "latent", Init::Randn { mean: 0.0, stdev: (d as f64).powf(-0.5) })?;
            lora_linear(d, d, true, ap.pp("q"), lora)?;
            lora_linear(d, 2 * d, true, ap.pp("kv"), lora)?;
            lora_linear(d, d, true, ap.pp("proj"), lora)?;
            LayerNorm::new(d, cfg.norm_eps, ap.pp("norm"))?;
            Mlp::new(d, cfg.mlp_hidden, cfg.activation, ap.pp("mlp"), lora)?;
        }
        Ok(Self { cfg: cfg.clone(), patch_weight, patch_bias, prefix_tokens, pos_embed, blocks })
    }

    /// Patch features of the second-to-last block for normalized images `(B, 3, H, W)`: `(B, N_patches, D)`.
    /// `language (B, D_llm)` drives FiLM when the tower has it.
    pub fn forward(&self, images: &Tensor, language: Option<&Tensor>, rng: Option<&TrainRng>) -> Result<Tensor> {
        let (b, _c, _h, _w) = images.dims4()?;
        let (p, g, d) = (self.cfg.patch_size, self.cfg.grid(), self.cfg.width);
        // Pixels arrive in f32; the tower computes in its weights' dtype.
        let images = images.to_dtype(self.patch_weight.dtype())?;
        // (B, 3, g·p, g·p) → (B, g, g, 3, p, p) → (B, g², 3·p·p), the channel-major order of the conv weight.
        let patches = images.reshape(vec![b, 3, g, p, g, p])?.permute(vec![0, 2, 4, 1, 3, 5])?.reshape((b, g * g, 3 * p * p))?;
        let x = patches.broadcast_matmul(&self.patch_weight.t()?)?.broadcast_add(&self.patch_bias)?; // (B, N, D)
        let mut x = x.broadcast_add(&self.pos_embed)?;
        if let Some(prefix) = &self.prefix_tokens {
            x = Tensor::cat(&[prefix.broadcast_as((b, self.cfg.num_prefix_tokens(), d))?.to_dtype(x.dtype())?, x], 1)?;
        }
        // timm runs the last block too and discards it; its output never reaches the features.
        for block in &self.blocks[..self.cfg.depth - 1] {
            x = block.forward(&x, language, rng)?;
        }
        Ok(x.narrow(1, self.cfg.num_prefix_tokens(), self.cfg.num_patches())?) // (B, N, D)
    }

    /// Names of tensors the forward pass never reads (the last block, `norm`, `attn_pool`), relative to this tower.
    pub fn unused_prefixes(&self) -> Vec<String> {
        let mut out = vec![format!("blocks.{}", self.cfg.depth - 1), "norm".to_string()];
        if self.cfg.attention_pool {
            out.push("attn_pool".into());
        }
        out
    }
}
