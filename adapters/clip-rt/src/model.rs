//! The CLIP-RT+ network: the OpenCLIP towers, the non-causal action decoder whose K action positions come
//! from a [`QueryProvider`], and the MLPResNet L1 head (`maq::nn::MlpResNet`, shared with OpenVLA-OFT).
//!
//! `decode_action` of CLIP-RT+: `x = [img_feat, inst_feat, queries] + positional_embedding2` with the
//! L2-normalized features as the first two tokens; `transformer2` → `ln_final2` → `@ text_projection2`;
//! positions 2.. `(B, K, D)` → `(B, chunk, action_dim · D)` → `action_head` → `(B, chunk, action_dim)`.
//! CLIP-RT+'s queries are K copies of the pad token's embedding (row `pad_id` of `token_embedding2`):
//! [`maq::PlaceholderQueries::from_pad`]; a [`maq::MixtureOfActionQueries`] under [`QUERY_PREFIX`] is MAQ.
//!
//! Tensors are built by two builders ([`ClipRtBuilders`]): `towers` for everything open_clip's CLIP has
//! (`visual.*`, the text tower at the top level, `logit_scale`), `trainable` for what CLIP-RT+ adds (the
//! decoder, `action_head.*`) and the query provider. They are one builder for full training; for LoRA
//! fine-tuning and half-precision inference the towers are frozen constants in their own dtype while the
//! rest are f32, and activations are cast at the boundary (the features are f32).

use candle_core::{DType, Module, Tensor};
use candle_nn::{Init, VarBuilder};
use maq::nn::{MlpResNet, TrainRng};
use maq::{build_query_provider, PlaceholderQueries, QueryConfig, QueryContext, QueryOutput, QueryProvider};
use maq_lora::LoraBuilder;

use crate::config::{ClipRtConfig, IMAGE_GROUP, INSTRUCTION_GROUP};
use crate::towers::{TextTransformer, VisionTower};
use crate::transformer::l2_normalize;
use crate::{Error, Result};

/// Where a Mixture of Action Queries keeps its tensors (`action_queries.queries`, `action_queries.router.*`).
pub const QUERY_PREFIX: &str = "action_queries";
/// Module paths of what CLIP-RT+ adds to CLIP (and trains in full in every mode).
pub const DECODER_PREFIXES: [&str; 5] = ["token_embedding2", "positional_embedding2", "transformer2", "ln_final2", "text_projection2"];
pub const HEAD_PREFIX: &str = "action_head";

/// Whether tensor `name` belongs to the decoder, the head or the query provider (not to open_clip's CLIP).
pub fn is_clip_rt_addition(name: &str) -> bool {
    use maq::params::is_under;
    DECODER_PREFIXES.iter().any(|p| is_under(name, p)) || is_under(name, HEAD_PREFIX) || is_under(name, QUERY_PREFIX)
}

/// The two builders the network reads its tensors from (see the module doc).
#[derive(Clone)]
pub struct ClipRtBuilders<'a> {
    pub towers: VarBuilder<'a>,
    pub trainable: VarBuilder<'a>,
}

impl<'a> ClipRtBuilders<'a> {
    /// One builder for everything (full training, audits, a saved policy).
    pub fn single(vb: VarBuilder<'a>) -> Self {
        Self { towers: vb.clone(), trainable: vb }
    }
}

/// One forward pass's inputs.
pub struct ClipRtInputs<'a> {
    /// `(B, 3, S, S)`, normalized with the config's pixel mean / std.
    pub pixel_values: &'a Tensor,
    /// Per sample, the prompt's `context_length` token ids (`[sot] + ids + [eot]`, zero-padded).
    pub token_ids: &'a [Vec<u32>],
}

pub struct ClipRtOutput {
    /// The action chunk `(B, chunk, action_dim)`, f32 (CLIP-RT+ regresses raw actions).
    pub actions: Tensor,
    /// What the query provider returned (its queries took the pad tokens' place).
    pub query: QueryOutput,
    /// L2-normalized `encode_image` / `encode_text` features `(B, E)`, f32.
    pub image_features: Tensor,
    pub text_features: Tensor,
}

pub struct ClipRtModel {
    cfg: ClipRtConfig,
    visual: VisionTower,
    text: TextTransformer,
    decoder: TextTransformer,
    action_head: MlpResNet,
    queries: Box<dyn QueryProvider>,
}

impl ClipRtModel {
    /// Builds the network; the query provider follows `cfg.queries`. `lora` adapts the towers' linear layers.
    pub fn new(cfg: &ClipRtConfig, vbs: ClipRtBuilders, lora: Option<&LoraBuilder>) -> Result<Self> {
        Self::with_query_provider(cfg, vbs, lora, None)
    }

    /// [`ClipRtModel::new`] with a query provider of the caller's (`None`: from `cfg.queries`), which must give
    /// `(B, K, D)` queries.
    pub fn with_query_provider(
        cfg: &ClipRtConfig,
        vbs: ClipRtBuilders,
        lora: Option<&LoraBuilder>,
        queries: Option<Box<dyn QueryProvider>>,
    ) -> Result<Self> {
        cfg.validate()?;
        let towers = &vbs.towers;
        let visual = VisionTower::new(cfg, towers.pp("visual"), lora)?;
        let text = TextTransformer::new(cfg, cfg.text.context_length, true, "", towers.clone(), lora)?;
        // In every CLIP checkpoint, never on the action path.
        towers.get_with_hints((), "logit_scale", Init::Const((1.0f64 / 0.07).ln()))?;
        if cfg.logit_bias {
            towers.get_with_hints((), "logit_bias", Init::Const(0.0))?;
        }
        let t = &vbs.trainable;
        let decoder = TextTransformer::new(cfg, cfg.decoder_context(), false, "2", t.clone(), None)?;
        let d = cfg.text.width;
        let head_in = cfg.action_dim * cfg.embed_dim;
        let action_head = MlpResNet::new(cfg.head_blocks, head_in, cfg.head_hidden_dim, cfg.action_dim, t.pp(HEAD_PREFIX))?;
        let k = cfg.action_tokens();
        let queries = match (queries, &cfg.queries) {
            (Some(q), _) => q,
            (None, QueryConfig::Placeholder { learned_pad: true }) => {
                Box::new(PlaceholderQueries::from_pad(k, decoder.token_embedding().get(cfg.pad_id as usize)?)?)
            }
            (None, other) => build_query_provider(other, k, d, t.pp(QUERY_PREFIX))?,
        };
        if (queries.query_tokens(), queries.width()) != (k, d) {
            return Err(Error::Config(format!(
                "the query provider gives {} × {} queries, the decoder reads K = {k} of width {d}",
                queries.query_tokens(),
                queries.width()
            )));
        }
        Ok(Self { cfg: cfg.clone(), visual, text, decoder, action_head, queries })
    }

    pub fn config(&self) -> &ClipRtConfig {
        &self.cfg
    }

    pub fn query_provider(&self) -> &dyn QueryProvider {
        self.queries.as_ref()
    }

    /// The towers' dtype (f32, or bf16 / f16 for frozen half-precision towers).
    pub fn tower_dtype(&self) -> DType {
        self.visual.dtype()
    }

    /// Module paths the action path never reads: `logit_scale` (and `logit_bias`), and the decoder's token
    /// table when no pad token is read from it (MAQ or zero placeholders).
    pub fn unused_prefixes(&self) -> Vec<String> {
        let mut out = vec!["logit_scale".to_string(), "logit_bias".to_string()];
        if !matches!(self.cfg.queries, QueryConfig::Placeholder { learned_pad: true }) {
            out.push("token_embedding2".into());
        }
        out
    }

    /// `encode_image(normalize=True)`: `(B, E)` f32.
    pub fn encode_image(&self, pixel_values: &Tensor, rng: Option<&TrainRng>) -> Result<Tensor> {
        l2_normalize(&self.visual.forward(pixel_values, rng)?.to_dtype(DType::F32)?)
    }

    /// `encode_text(normalize=True)`: `(B, E)` f32.
    pub fn encode_text(&self, token_ids: &[Vec<u32>], rng: Option<&TrainRng>) -> Result<Tensor> {
        l2_normalize(&self.text.encode(token_ids, rng)?.to_dtype(DType::F32)?)
    }

    fn check_pixels(&self, pixels: &Tensor, b: usize) -> Result<()> {
        let s = self.cfg.vision.image_size;
        if pixels.dims() != [b, 3, s, s] {
            return Err(Error::Input(format!("pixel_values has shape {:?}, expected ({b}, 3, {s}, {s})", pixels.dims())));
        }
        Ok(())
    }

    /// Runs the policy. `train_step` drives the router temperature; `rng` (training passes) enables LoRA dropout.
    pub fn forward(&self, inputs: &ClipRtInputs, train_step: Option<usize>, rng: Option<&TrainRng>) -> Result<ClipRtOutput> {
        let b = inputs.token_ids.len();
        if b == 0 {
            return Err(Error::Input("empty batch: no prompts".into()));
        }
        self.check_pixels(inputs.pixel_values, b)?;
        let image_features = self.encode_image(inputs.pixel_values, rng)?; // (B, E)
        let text_features = self.encode_text(inputs.token_ids, rng)?; // (B, E)
        let (img, inst) = (image_features.unsqueeze(1)?, text_features.unsqueeze(1)?); // (B, 1, E) each
        let ctx = match train_step {
            Some(step) => QueryContext::training(step),
            None => QueryContext::inference(),
        };
        let ctx = ctx.with_group(IMAGE_GROUP, img.clone())?.with_group(INSTRUCTION_GROUP, inst.clone())?;
        let query = self.queries.forward(&ctx)?;
        let dtype = self.decoder.dtype();
        let queries = query.queries.to_dtype(dtype)?; // (B, K, D)
        let x = Tensor::cat(&[&img.to_dtype(dtype)?, &inst.to_dtype(dtype)?, &queries], 1)?; // (B, 2 + K, D)
        let out = self.decoder.decode(&x, rng)?; // (B, 2 + K, E)
        let (k, e) = (self.cfg.action_tokens(), self.cfg.embed_dim);
        let per_step = out.narrow(1, 2, k)?.reshape((b, self.cfg.chunk_size, self.cfg.action_dim * e))?;
        let actions = self.action_head.forward(&per_step.to_dtype(DType::F32)?)?; // (B, chunk, A)
        Ok(ClipRtOutput { actions, query, image_features, text_features })
    }
}
