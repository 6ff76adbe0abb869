//! # maq-act — the Action Chunking Transformer with pluggable action queries
//!
//! ACT (Zhao et al., 2023, <https://arxiv.org/abs/2304.13705>) as LeRobot implements it
//! (`lerobot/policies/act`), with the decoder's query position embedding injected as a
//! [`maq::QueryProvider`]: [`maq::FixedQueries`] under `decoder_pos_embed` is ACT itself, a
//! [`maq::MixtureOfActionQueries`] with a latent pooling router over the encoder memory is MAQ-ACT.
//! Tensor names follow LeRobot's `model.safetensors` (without the `model.` prefix inside [`ActModel`]).

pub mod audit;
pub mod backbone;
mod channel_ops;
pub mod checkpoint;
pub mod config;
pub mod im2col;
pub mod model;
pub mod policy;
mod pool;
pub mod resnet;
pub mod winograd;

pub use backbone::Act;
pub use config::{ActConfig, FeatureDef};
pub use model::{kl_divergence, ActInputs, ActModel, ActOutput};
pub use policy::{ActPolicy, CheckpointFormat};

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error(transparent)]
    Maq(#[from] maq::Error),
    #[error("invalid ACT config: {0}")]
    Config(String),
    #[error("ACT input: {0}")]
    Input(String),
    #[error("{}: {message}", path.display())]
    Checkpoint { path: std::path::PathBuf, message: String },
}

pub type Result<T> = std::result::Result<T, Error>;

/// Into the `maq` error the traits return: maq's and candle's own errors as they are, ACT's whole.
impl From<Error> for maq::Error {
    fn from(e: Error) -> Self {
        match e {
            Error::Maq(m) => m,
            Error::Candle(c) => maq::Error::Candle(c),
            other => maq::Error::Backbone(Box::new(other)),
        }
    }
}
