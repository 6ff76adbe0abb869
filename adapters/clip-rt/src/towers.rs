//! The OpenCLIP towers with open_clip's key names, and the text-shaped action decoder.
//!
//! - [`VisionTower`] (`visual.*`): `conv1` patchify without bias, `class_embedding`, learned
//!   `positional_embedding`, `ln_pre`, the transformer, `ln_post` on the class token, `@ proj`.
//! - [`TextTransformer`] (top level, no prefix): `token_embedding`, `positional_embedding`, the transformer,
//!   `ln_final`, `@ text_projection`. As the text tower it runs with the causal mask and pools the end-of-text
//!   token (argmax of the ids); as CLIP-RT+'s decoder (suffix `2`: `token_embedding2`, `positional_embedding2`,
//!   `transformer2`, `ln_final2`, `text_projection2`) it reads given embeddings, with no mask and no pooling.
//!
//! Initialization (random presets, a fresh decoder) follows open_clip's `init_parameters`.

use candle_core::{DType, Module, Tensor};
use candle_nn::{Init, VarBuilder};
use maq::nn::{add_rows, causal_mask, Activation, LayerNorm, Linear, TrainRng};
use maq_lora::LoraBuilder;

use crate::config::{ClipRtConfig, TextConfig, VisionConfig};
use crate::transformer::{Transformer, TransformerGeometry};
use crate::{Error, Result};

fn activation(cfg: &ClipRtConfig) -> Activation {
    if cfg.quick_gelu {
        Activation::QuickGelu
    } else {
        Activation::Gelu
    }
}

fn normal(std: f64) -> Init {
    Init::Randn { mean: 0.0, stdev: std }
}

/// open_clip's `VisionTransformer` (`pool_type='tok'`).
pub struct VisionTower {
    cfg: VisionConfig,
    /// `conv1.weight (W, 3, p, p)` flattened to `(W, 3·p·p)`: a stride-p convolution over non-overlapping
    /// patches is one matmul, differentiable and cheap.
    conv1: Linear,
    class_embedding: Tensor,
    positional_embedding: Tensor,
    ln_pre: LayerNorm,
    transformer: Transformer,
    ln_post: LayerNorm,
    proj: Tensor,
}

impl VisionTower {
    pub fn new(cfg: &ClipRtConfig, vb: VarBuilder, lora: Option<&LoraBuilder>) -> Result<Self> {
        let v = &cfg.vision;
        let (w, p) = (v.width, v.patch_size);
        let scale = (w as f64).powf(-0.5);
        let conv1 = vb.pp("conv1").get_with_hints((w, 3, p, p), "weight", candle_nn::init::DEFAULT_KAIMING_NORMAL)?;
        let geometry = TransformerGeometry {
            width: w,
            heads: v.heads,
            mlp_width: v.mlp_width,
            layers: v.layers,
            activation: activation(cfg),
            norm_eps: cfg.norm_eps,
        };
        Ok(Self {
            conv1: Linear::new(conv1.reshape((w, 3 * p * p))?, None),
            class_embedding: vb.get_with_hints(w, "class_embedding", normal(scale))?,
            positional_embedding: vb.get_with_hints((v.num_positions(), w), "positional_embedding", normal(scale))?,
            ln_pre: LayerNorm::new(w, cfg.norm_eps, vb.pp("ln_pre"))?,
            transformer: Transformer::new(&geometry, vb.pp("transformer"), lora)?,
            ln_post: LayerNorm::new(w, cfg.norm_eps, vb.pp("ln_post"))?,
            proj: vb.get_with_hints((w, cfg.embed_dim), "proj", normal(scale))?,
            cfg: v.clone(),
        })
    }

    /// The weights' dtype, in which the tower computes.
    pub fn dtype(&self) -> DType {
        self.proj.dtype()
    }

    /// Image features `(B, E)` (not normalized) for normalized pixels `(B, 3, S, S)`, in the tower's dtype.
    pub fn forward(&self, pixels: &Tensor, rng: Option<&TrainRng>) -> Result<Tensor> {
        let (b, _, _, _) = pixels.dims4()?;
        let (p, g, w) = (self.cfg.patch_size, self.cfg.grid(), self.cfg.width);
        let pixels = pixels.to_dtype(self.dtype())?;
        // (B, 3, g·p, g·p) → (B, g, g, 3, p, p) → (B, g², 3·p·p): the patches in conv1's channel-major order.
        let patches = pixels.reshape(vec![b, 3, g, p, g, p])?.permute(vec![0, 2, 4, 1, 3, 5])?.reshape((b, g * g, 3 * p * p))?;
        let x = self.conv1.forward(&patches)?; // (B, g², W)
        let class = self.class_embedding.reshape((1, 1, w))?.broadcast_as((b, 1, w))?.contiguous()?;
        let x = add_rows(&Tensor::cat(&[&class, &x], 1)?, &self.positional_embedding)?; // (B, 1 + g², W)
        let x = self.transformer.forward(&self.ln_pre.forward(&x)?, None, rng)?;
        // ln_post is per token: on the class token alone it is what open_clip computes before pooling.
        let cls = self.ln_post.forward(&x.narrow(1, 0, 1)?.squeeze(1)?)?; // (B, W)
        Ok(cls.matmul(&self.proj)?) // (B, E)
    }
}

/// open_clip's `TextTransformer` under the names of CLIP (`suffix = ""`) or of CLIP-RT+'s decoder (`"2"`).
pub struct TextTransformer {
    token_embedding: Tensor,
    positional_embedding: Tensor,
    transformer: Transformer,
    ln_final: LayerNorm,
    text_projection: Tensor,
    /// The additive causal mask `(ctx, ctx)` of the text tower; `None` for the decoder.
    causal_mask: Option<Tensor>,
}

impl TextTransformer {
    /// `context` positions (the text tower's 77, the decoder's 2 + K); `causal` for the text tower.
    pub fn new(cfg: &ClipRtConfig, context: usize, causal: bool, suffix: &str, vb: VarBuilder, lora: Option<&LoraBuilder>) -> Result<Self> {
        let t: &TextConfig = &cfg.text;
        let w = t.width;
        let geometry = TransformerGeometry {
            width: w,
            heads: t.heads,
            mlp_width: t.mlp_width,
            layers: t.layers,
            activation: activation(cfg),
            norm_eps: cfg.norm_eps,
        };
        let token_embedding = vb.pp(format!("token_embedding{suffix}")).get_with_hints((t.vocab_size, w), "weight", normal(0.02))?;
        let positional_embedding = vb.get_with_hints((context, w), &format!("positional_embedding{suffix}"), normal(0.01))?;
        let transformer = Transformer::new(&geometry, vb.pp(format!("transformer{suffix}")), lora)?;
        let ln_final = LayerNorm::new(w, cfg.norm_eps, vb.pp(format!("ln_final{suffix}")))?;
        let text_projection = vb.get_with_hints((w, cfg.embed_dim), &format!("text_projection{suffix}"), normal((w as f64).powf(-0.5)))?;
        let causal_mask = if causal { Some(causal_mask(context, DType::F32, vb.device())?) } else { None };
        Ok(Self { token_embedding, positional_embedding, transformer, ln_final, text_projection, causal_mask })
    }

    pub fn dtype(&self) -> DType {
        self.text_projection.dtype()
    }

    pub fn token_embedding(&self) -> &Tensor {
        &self.token_embedding
    }

    /// Text features `(B, E)` (not normalized) of token ids `(B, ctx)`, pooled at each row's end-of-text
    /// token, the largest id (open_clip's `argmax` pooling; the first occurrence on ties, as torch).
    pub fn encode(&self, ids: &[Vec<u32>], rng: Option<&TrainRng>) -> Result<Tensor> {
        let (ctx, w) = self.positional_embedding.dims2()?;
        let vocab = self.token_embedding.dim(0)?;
        let b = ids.len();
        let mut pooled = Vec::with_capacity(b);
        for (i, row) in ids.iter().enumerate() {
            if row.len() != ctx {
                return Err(Error::Input(format!("token ids of sample {i} have length {}, the text context is {ctx}", row.len())));
            }
            if let Some(bad) = row.iter().find(|&&t| t as usize >= vocab) {
                return Err(Error::Input(format!("token id {bad} of sample {i} is outside the vocabulary of {vocab}")));
            }
            let eot = row.iter().enumerate().fold(0, |best, (j, &t)| if t > row[best] { j } else { best });
            pooled.push((i * ctx + eot) as u32);
        }
        let device = self.token_embedding.device();
        let flat: Vec<u32> = ids.iter().flatten().copied().collect();
        let x = self.token_embedding.index_select(&Tensor::from_vec(flat, b * ctx, device)?, 0)?.reshape((b, ctx, w))?;
        let x = add_rows(&x, &self.positional_embedding)?; // (B, ctx, W)
        let mask = self.causal_mask.as_ref().map(|m| m.to_dtype(x.dtype())).transpose()?;
        let x = self.transformer.forward(&x, mask.as_ref(), rng)?.reshape((b * ctx, w))?;
        let eot = x.index_select(&Tensor::from_vec(pooled, b, device)?, 0)?; // (B, W)
        Ok(self.ln_final.forward(&eot)?.matmul(&self.text_projection)?) // (B, E)
    }

    /// The decoder pass: input embeddings `(B, ctx, W)` → `ln_final(transformer(x + pos)) @ text_projection`,
    /// `(B, ctx, E)` at every position, no mask.
    pub fn decode(&self, embeds: &Tensor, rng: Option<&TrainRng>) -> Result<Tensor> {
        let (b, ctx, _) = embeds.dims3()?;
        let x = add_rows(embeds, &self.positional_embedding)?;
        let x = self.ln_final.forward(&self.transformer.forward(&x, self.causal_mask.as_ref(), rng)?)?;
        let e = self.text_projection.dim(1)?;
        Ok(x.reshape((b * ctx, x.dim(2)?))?.matmul(&self.text_projection)?.reshape((b, ctx, e))?)
    }
}
