//! The OpenVLA-OFT network: Prismatic's fused vision backbone and projector, the proprio token, the
//! bidirectional Llama-2, the action placeholders from a [`QueryProvider`] and the MLPResNet L1 head.
//!
//! Precision: the frozen base (towers, projector, LLM) computes in the dtype its weights were loaded in
//! (f32, or bf16/f16 as the checkpoint stores them — see [`OftModel::dtype`]); the modules that train in
//! full (proprio projector, FiLM, query provider, action head) always hold f32 weights, and activations
//! are cast at the boundaries between the two. What half precision cannot carry (norm statistics,
//! attention scores and their softmax, the language mean) runs in f32 inside `maq::nn`, the Llama RMSNorm
//! and here; so do the L1 head and the loss.
//!
//! Tensor names follow the Hugging Face checkpoint (`vision_backbone.*`, `projector.*`, `language_model.*`),
//! with the separately saved modules under `proprio_projector.*` and `action_head.model.*` (the names in
//! `proprio_projector--*.pt` / `action_head--*.pt` without DDP's `module.`), and the query provider under
//! `action_queries.*`.

use candle_core::{DType, Module, Tensor};
use candle_nn::VarBuilder;
use maq::nn::{MlpResNet, TrainRng};
use maq::{build_query_provider, QueryContext, QueryOutput, QueryProvider};
use maq_lora::{LoraBuilder, LoraLinear};

use crate::config::OftConfig;
use crate::llama::Llama;
use crate::vit::{lora_linear, VisionTransformer};
use crate::{Error, Result};

// Defined in the leaf `names` with the other tensor names; kept at its old path.
pub use crate::names::QUERY_PREFIX;

/// The fused projector: `fc1 (2176 → 8704) → GELU → fc2 (→ 4096) → GELU → fc3 (→ 4096)`.
struct Projector {
    fc1: LoraLinear,
    fc2: LoraLinear,
    fc3: LoraLinear,
}

impl Projector {
    fn new(vision_dim: usize, llm_dim: usize, vb: VarBuilder, lora: Option<&LoraBuilder>) -> Result<Self> {
        Ok(Self {
            fc1: lora_linear(vision_dim, 4 * vision_dim, true, vb.pp("fc1"), lora)?,
            fc2: lora_linear(4 * vision_dim, llm_dim, true, vb.pp("fc2"), lora)?,
            fc3: lora_linear(llm_dim, llm_dim, true, vb.pp("fc3"), lora)?,
        })
    }

    fn forward(&self, x: &Tensor, rng: Option<&TrainRng>) -> Result<Tensor> {
        let x = self.fc1.forward_t(x, rng)?.gelu_erf()?;
        let x = self.fc2.forward_t(&x, rng)?.gelu_erf()?;
        Ok(self.fc3.forward_t(&x, rng)?)
    }
}

/// `ProprioProjector`: `fc1 (P → D) → GELU → fc2 (D → D)`, one token.
struct ProprioProjector {
    fc1: candle_nn::Linear,
    fc2: candle_nn::Linear,
}

impl ProprioProjector {
    fn new(proprio_dim: usize, llm_dim: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self { fc1: candle_nn::linear(proprio_dim, llm_dim, vb.pp("fc1"))?, fc2: candle_nn::linear(llm_dim, llm_dim, vb.pp("fc2"))? })
    }

    fn forward(&self, proprio: &Tensor) -> Result<Tensor> {
        Ok(self.fc2.forward(&self.fc1.forward(proprio)?.gelu_erf()?)?)
    }
}

/// Prismatic's `pixel_values` for camera images in `[0, 1]`, each `(B, 3, H, W)`: per image the DINOv2-normalized
/// then the SigLIP-normalized channels, images one after another: `(B, 6 · n, H, W)`.
pub fn fuse_camera_images(cfg: &OftConfig, images: &[Tensor]) -> Result<Tensor> {
    let normalized = |image: &Tensor, tower: &crate::config::VitConfig| -> Result<Tensor> {
        let dev = image.device();
        let mean = Tensor::new(&tower.pixel_mean, dev)?.reshape((1, 3, 1, 1))?;
        let std = Tensor::new(&tower.pixel_std, dev)?.reshape((1, 3, 1, 1))?;
        Ok(image.broadcast_sub(&mean)?.broadcast_div(&std)?)
    };
    let mut channels = Vec::with_capacity(2 * images.len());
    for image in images {
        channels.push(normalized(image, &cfg.dino)?);
        channels.push(normalized(image, &cfg.siglip)?);
    }
    Ok(Tensor::cat(&channels, 1)?)
}

/// One forward pass's inputs, already normalized.
pub struct OftInputs<'a> {
    /// `(B, 6 · num_images, H, W)`: per image 3 DINOv2-normalized then 3 SigLIP-normalized channels.
    pub pixel_values: &'a Tensor,
    /// `(B, proprio_dim)` when the model has a proprio token.
    pub proprio: Option<&'a Tensor>,
    /// Per sample, the tokenized prompt starting with BOS (`"In: What action should the robot take to …?\nOut:"`).
    pub prompt_ids: &'a [Vec<u32>],
}

pub struct OftOutput {
    /// Normalized chunk `(B, chunk, action_dim)`.
    pub actions: Tensor,
    /// What the query provider returned (its queries took the placeholders' place).
    pub query: QueryOutput,
    /// The K final hidden states the head read, `(B, K, D)`.
    pub action_hidden_states: Tensor,
}

pub struct OftModel {
    cfg: OftConfig,
    dino: VisionTransformer,
    siglip: VisionTransformer,
    projector: Projector,
    llm: Llama,
    proprio_projector: Option<ProprioProjector>,
    action_head: MlpResNet,
    queries: Box<dyn QueryProvider>,
}

impl OftModel {
    /// Builds the network under `vb`; `lora` adds adapters to the linear layers it targets.
    pub fn new(cfg: &OftConfig, vb: VarBuilder, lora: Option<&LoraBuilder>) -> Result<Self> {
        cfg.validate()?;
        let d = cfg.llm.hidden_size;
        let film = cfg.use_film.then_some(d);
        let vision = vb.pp("vision_backbone");
        Ok(Self {
            dino: VisionTransformer::new(&cfg.dino, film, vision.pp("featurizer"), lora)?,
            siglip: VisionTransformer::new(&cfg.siglip, film, vision.pp("fused_featurizer"), lora)?,
            projector: Projector::new(cfg.vision_dim(), d, vb.pp("projector"), lora)?,
            llm: Llama::new(&cfg.llm, vb.pp("language_model"), lora)?,
            proprio_projector: match cfg.proprio_dim {
                Some(p) => Some(ProprioProjector::new(p, d, vb.pp("proprio_projector"))?),
                None => None,
            },
            action_head: MlpResNet::new(
                cfg.head_blocks,
                d * cfg.action_dim,
                cfg.head_hidden_dim,
                cfg.action_dim,
                vb.pp("action_head").pp("model"),
            )?,
            queries: build_query_provider(&cfg.queries, cfg.action_tokens(), d, vb.pp(QUERY_PREFIX))?,
            cfg: cfg.clone(),
        })
    }

    pub fn config(&self) -> &OftConfig {
        &self.cfg
    }

    pub fn query_provider(&self) -> &dyn QueryProvider {
        self.queries.as_ref()
    }

    /// The dtype of the frozen base's weights and of the activations through it (the token embedding's).
    pub fn dtype(&self) -> DType {
        self.llm.dtype()
    }

    /// Module paths whose tensors the action path never reads: the last block, final norm and SigLIP pooling
    /// head of each tower (Prismatic reads block depth−2), and the LM head (OFT regresses from hidden states).
    pub fn unused_prefixes(&self) -> Vec<String> {
        let mut out: Vec<String> = self.dino.unused_prefixes().into_iter().map(|p| format!("vision_backbone.featurizer.{p}")).collect();
        out.extend(self.siglip.unused_prefixes().into_iter().map(|p| format!("vision_backbone.fused_featurizer.{p}")));
        out.extend(Llama::unused_prefixes().into_iter().map(|p| format!("language_model.{p}")));
        out
    }

    /// The prompt ids a sample runs with: as given, plus the empty token `▁` after `Out:` when it is missing,
    /// as OpenVLA-OFT's `predict_action` does to match its training data.
    fn prompt_with_suffix(&self, ids: &[u32]) -> Result<Vec<u32>> {
        let p = &self.cfg.prompt;
        if ids.first() != Some(&p.bos_token_id) {
            return Err(Error::Input(format!("a prompt must start with the BOS token {} (got {:?})", p.bos_token_id, ids.first())));
        }
        if let Some(bad) = ids.iter().find(|&&t| t as usize >= self.cfg.llm.vocab_size) {
            return Err(Error::Input(format!("prompt token id {bad} is outside the vocabulary of {}", self.cfg.llm.vocab_size)));
        }
        let mut ids = ids.to_vec();
        if let Some(suffix) = p.prompt_suffix_token_id {
            if ids.last() != Some(&suffix) {
                ids.push(suffix);
            }
        }
        Ok(ids)
    }

    /// Checks `pixel_values` against the configured towers and image count.
    fn check_pixels(&self, pixels: &Tensor, b: usize) -> Result<()> {
        let s = self.cfg.dino.image_size;
        let c = 6 * self.cfg.num_images();
        if pixels.dims() != [b, c, s, s] {
            return Err(Error::Input(format!(
                "pixel_values has shape {:?}, expected ({b}, {c}, {s}, {s}): {} image(s) of {s}×{s} px, 6 channels each (DINOv2 then SigLIP normalization)",
                pixels.dims(),
                self.cfg.num_images()
            )));
        }
        Ok(())
    }

    /// Runs the policy. `step` drives the router temperature; `rng` (training passes) enables LoRA dropout.
    pub fn forward(&self, inputs: &OftInputs, train_step: Option<usize>, rng: Option<&TrainRng>) -> Result<OftOutput> {
        let cfg = &self.cfg;
        let b = inputs.prompt_ids.len();
        if b == 0 {
            return Err(Error::Input("empty batch: no prompts".into()));
        }
        self.check_pixels(inputs.pixel_values, b)?;
        let device = inputs.pixel_values.device();
        let prompts = inputs.prompt_ids.iter().map(|p| self.prompt_with_suffix(p)).collect::<Result<Vec<_>>>()?;
        let stop = Tensor::new(&[cfg.prompt.stop_token_id], device)?;
        let stop_embed = self.llm.embed(&stop)?; // (1, D)
        let prompt_embeds = prompts.iter().map(|ids| self.llm.embed(&Tensor::new(ids.as_slice(), device)?)).collect::<Result<Vec<_>>>()?; // (T_b, D)

        // The mean embedding of each sample's text (BOS, prompt, stop): FiLM's conditioning and the router's
        // language token. OpenVLA-OFT averages the non-action embeddings of its padded batch, pads included;
        // per sample, as here, it is the same at inference (batch 1) and independent of the batch in training.
        // Averaged in f32: it feeds f32 modules (FiLM, the router), and a bf16 mean rounds at every add.
        let language = prompt_embeds
            .iter()
            .map(|e| Ok(Tensor::cat(&[e, &stop_embed], 0)?.to_dtype(DType::F32)?.mean_keepdim(0)?))
            .collect::<Result<Vec<_>>>()?;
        let language = Tensor::cat(&language, 0)?; // (B, D), f32

        // Vision: each image through both towers, features concatenated per patch, images along the patches.
        let film = cfg.use_film.then_some(&language);
        let mut per_image = Vec::with_capacity(cfg.num_images());
        for i in 0..cfg.num_images() {
            let dino = self.dino.forward(&inputs.pixel_values.narrow(1, 6 * i, 3)?, film, rng)?;
            let siglip = self.siglip.forward(&inputs.pixel_values.narrow(1, 6 * i + 3, 3)?, film, rng)?;
            per_image.push(Tensor::cat(&[dino, siglip], 2)?); // (B, 256, 2176)
        }
        let patches = self.projector.forward(&Tensor::cat(&per_image, 1)?, rng)?; // (B, N_p, D)

        let proprio = match (&self.proprio_projector, inputs.proprio) {
            (Some(proj), Some(p)) => {
                let want = cfg.proprio_dim.unwrap_or_default();
                if p.dims() != [b, want] {
                    return Err(Error::Input(format!("proprio has shape {:?}, expected ({b}, {want})", p.dims())));
                }
                Some(proj.forward(&p.to_dtype(DType::F32)?)?.unsqueeze(1)?) // (B, 1, D), f32
            }
            (Some(_), None) => return Err(Error::Input("this model has a proprio token: pass the proprioceptive state".into())),
            (None, Some(_)) => {
                return Err(Error::Input("this model has no proprio projector (proprio_dim is unset), yet proprio was given".into()))
            }
            (None, None) => None,
        };

        // The action placeholders: zeros (OpenVLA-OFT) or the mixed query (MAQ).
        let mut ctx = match train_step {
            Some(step) => QueryContext::training(step),
            None => QueryContext::inference(),
        };
        // The provider's weights are f32: its context is cast up, its queries down to the base dtype.
        ctx = ctx.with_group("vision", patches.to_dtype(DType::F32)?)?;
        if let Some(p) = &proprio {
            ctx = ctx.with_group("proprio", p.clone())?;
        }
        ctx = ctx.with_group("language", language.unsqueeze(1)?)?;
        let query = self.queries.forward(&ctx)?;
        let placeholders = query.queries.to_dtype(patches.dtype())?; // (B, K, D)

        // [BOS] + patches (+ proprio) + prompt + K placeholders + [STOP], right-padded to the longest sample.
        let vision_tokens = match &proprio {
            Some(p) => Tensor::cat(&[&patches, &p.to_dtype(patches.dtype())?], 1)?,
            None => patches.clone(),
        };
        let k = cfg.action_tokens();
        let nv = vision_tokens.dim(1)?;
        let lengths: Vec<usize> = prompts.iter().map(|p| p.len() + nv + k + 1).collect();
        let s = *lengths.iter().max().unwrap_or(&0);
        let pad_embed = self.llm.embed(&Tensor::new(&[cfg.prompt.pad_token_id], device)?)?;
        let mut rows = Vec::with_capacity(b);
        for (i, e) in prompt_embeds.iter().enumerate() {
            let mut parts =
                vec![e.narrow(0, 0, 1)?, vision_tokens.get(i)?, e.narrow(0, 1, e.dim(0)? - 1)?, placeholders.get(i)?, stop_embed.clone()];
            if lengths[i] < s {
                parts.push(pad_embed.broadcast_as((s - lengths[i], cfg.llm.hidden_size))?.contiguous()?);
            }
            rows.push(Tensor::cat(&parts, 0)?);
        }
        let embeds = Tensor::stack(&rows, 0)?; // (B, S, D)
        let valid: Vec<u8> = lengths.iter().flat_map(|&l| (0..s).map(move |j| (j < l) as u8)).collect();
        let valid = Tensor::from_vec(valid, (b, s), device)?;
        let hidden = self.llm.forward_embeds(&embeds, &valid, rng)?; // (B, S, D)

        // OpenVLA-OFT reads K hidden states starting at the last prompt token — one position before the
        // placeholders — as its training masks (labels shifted by one) do.
        let action_hidden_states = Tensor::stack(
            &prompts
                .iter()
                .enumerate()
                .map(|(i, p)| hidden.get(i)?.narrow(0, nv + p.len() - 1, k))
                .collect::<candle_core::Result<Vec<_>>>()?,
            0,
        )?; // (B, K, D)
            // The L1 head (f32 weights) regresses in f32, and so does the loss after it.
        let per_step = action_hidden_states.reshape((b, cfg.chunk_size, cfg.action_dim * cfg.llm.hidden_size))?.to_dtype(DType::F32)?;
        let actions = self.action_head.forward(&per_step)?; // (B, chunk, A), f32
        Ok(OftOutput { actions, query, action_hidden_states })
    }
}
