//! # maq-clip-rt — CLIP-RT+ with pluggable action queries
//!
//! CLIP-RT+ (Kang et al., "CLIP-RT: Learning Language-Conditioned Robotic Policies from Natural Language
//! Supervision", <https://arxiv.org/abs/2411.00508>; code: clip-rt/clip-rt, LIBERO variant with open_clip
//! 2.24.0) as its `CLIP(use_action_decoder=True)` builds it: the OpenCLIP `ViT-H-14-378-quickgelu` towers
//! (DFN5B weights) encode the camera image and the prompted instruction into L2-normalized features; a
//! second, non-causal text-shaped transformer (`text2`) reads `[img_feat, inst_feat]` followed by K = 8 × 7
//! action tokens and the MLPResNet L1 head regresses the chunk of raw actions from the K outputs.
//!
//! The K action tokens come from an injected [`maq::QueryProvider`]: [`maq::PlaceholderQueries`] with the
//! decoder's pad embedding (row 0 of `token_embedding2`) is CLIP-RT+ itself; a
//! [`maq::MixtureOfActionQueries`] routed by a [`maq::TokenPreservingRouter`] over the two feature tokens is
//! the paper's MAQ (N = 16). CLIP-RT+ fine-tunes everything; LoRA on the towers (`maq-lora`) is an option.
//!
//! Entry points: [`ClipRt`] (the `maq::Backbone`), [`ClipRtConfig`] (presets, validation, the query mapping), [`read_open_clip_config`],
//! [`is_clip_rt_checkpoint`] / [`ClipRtCheckpoint`] (foreign directories), [`ClipRtPolicy`] (construction,
//! prediction, saving and loading maq's layout), [`audit::audit`], [`clip_rt_lora_config`].
//!
//! Why not candle-transformers' CLIP: it has no backward through its fused softmax / layer norm, no LoRA
//! hooks, Hugging Face's key names rather than open_clip's, and no CLIP-RT+ decoder; its `openclip` module
//! is a text tower only.

pub mod audit;
pub mod backbone;
pub mod checkpoint;
pub mod config;
pub mod finetune;
pub mod model;
pub mod open_clip_config;
pub mod policy;
pub mod preprocess;
pub mod tokenizer;
pub mod towers;
pub mod transformer;

pub use backbone::ClipRt;
pub use checkpoint::{is_clip_rt_checkpoint, ClipRtCheckpoint, ClipRtLoadOptions};
pub use config::{ClipRtConfig, ResizeMode, TextConfig, VisionConfig, DEFAULT_NUM_QUERIES, LIBERO_PROMPT};
pub use finetune::{clip_rt_lora_config, weight_decay_applies, BaseWeights};
pub use model::{ClipRtBuilders, ClipRtInputs, ClipRtModel, ClipRtOutput, QUERY_PREFIX};
pub use open_clip_config::{config_from_open_clip, read_open_clip_config};
pub use policy::{config_for_dataset, ClipRtPolicy};
pub use tokenizer::ClipTokenizer;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error(transparent)]
    Maq(#[from] maq::Error),
    #[error(transparent)]
    Lora(#[from] maq_lora::Error),
    #[error("invalid CLIP-RT+ config: {0}")]
    Config(String),
    #[error("CLIP-RT+ input: {0}")]
    Input(String),
    #[error("CLIP-RT+ checkpoint: {0}")]
    Checkpoint(String),
}

pub type Result<T> = std::result::Result<T, Error>;

/// Into the `maq` error the traits return: maq's and candle's own errors as they are, CLIP-RT+'s whole.
impl From<Error> for maq::Error {
    fn from(e: Error) -> Self {
        match e {
            Error::Maq(m) => m,
            Error::Candle(c) => maq::Error::Candle(c),
            other => maq::Error::Backbone(Box::new(other)),
        }
    }
}
