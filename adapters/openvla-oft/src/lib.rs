//! # maq-openvla-oft — OpenVLA-OFT with pluggable action queries
//!
//! OpenVLA-OFT (Kim, Finn & Liang, 2025, <https://arxiv.org/abs/2502.19645>; code: moojink/openvla-oft) as
//! its repository builds it: Prismatic's fused DINOv2 + SigLIP vision backbone (features of the
//! second-to-last block, 1–3 images concatenated along the patches), the 3-layer projector, a proprio
//! token, Llama-2-7B with bidirectional attention, K = chunk × action_dim placeholder tokens whose input
//! embeddings are zero, and the MLPResNet L1 regression head; FiLM optional.
//!
//! The placeholders come from an injected [`maq::QueryProvider`]: [`maq::PlaceholderQueries`] (zeros) is
//! OpenVLA-OFT itself; a [`maq::MixtureOfActionQueries`] with a mean pooling router over the vision +
//! proprio tokens and the language tokens is the paper's MAQ (N = 10). Every linear layer of the vision
//! towers, projector and LLM can carry a LoRA adapter (`maq-lora`), as OpenVLA-OFT fine-tunes with r = 32.

pub mod audit;
pub mod backbone;
pub mod bench;
pub mod checkpoint;
pub mod config;
pub mod finetune;
pub mod llama;
pub mod model;
pub mod names;
pub mod policy;
pub mod preprocess;
mod spec;
pub mod tokenizer;
pub mod vit;

pub use backbone::OpenVlaOft;
pub use checkpoint::{is_hf_checkpoint, load_checkpoint, read_config, BoundsNormalization, HfLoadOptions, OftCheckpoint};
pub use config::{LlamaConfig, OftConfig, PromptTokens, VitConfig};
pub use finetune::{prepare_cameras, BaseWeights};
pub use model::{fuse_camera_images, OftInputs, OftModel, OftOutput};
pub use policy::OftPolicy;
pub use tokenizer::{prompt_text, ByteLevelTokenizer, HfTokenizer, PromptTokenizer};

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error(transparent)]
    Maq(#[from] maq::Error),
    #[error(transparent)]
    Lora(#[from] maq_lora::Error),
    #[error("invalid OpenVLA-OFT config: {0}")]
    Config(String),
    #[error("OpenVLA-OFT input: {0}")]
    Input(String),
    #[error("OpenVLA-OFT checkpoint: {0}")]
    Checkpoint(String),
}

pub type Result<T> = std::result::Result<T, Error>;

/// Into the `maq` error the traits return: maq's and candle's own errors as they are, OpenVLA-OFT's whole.
impl From<Error> for maq::Error {
    fn from(e: Error) -> Self {
        match e {
            Error::Maq(m) => m,
            Error::Candle(c) => maq::Error::Candle(c),
            other => maq::Error::Backbone(Box::new(other)),
        }
    }
}
