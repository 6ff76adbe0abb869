//! # maq-lora — LoRA with PEFT-compatible adapter files
//!
//! `y = W x + (α/r) · B A dropout(x)` (Hu et al., 2021) with the base `W` frozen, `A` initialized gaussian
//! or Kaiming-uniform and `B` at zero, so a fresh adapter leaves the model unchanged. Adapter files use the
//! Hugging Face PEFT layout (`adapter_config.json` + `adapter_model.safetensors` with keys
//! `base_model.model.<module path>.lora_{A,B}.weight`), so adapters move between `maq` and PEFT.
//!
//! Models opt in by building their linear layers with [`LoraLinear::new`] and a [`LoraBuilder`]; the
//! builder's [`LoraConfig`] decides, by module path, which layers get an adapter.

mod config;
mod layer;
mod peft;

pub use config::{LoraConfig, LoraInit, TargetModules};
pub use layer::{LoraBuilder, LoraLinear};
pub use peft::{
    adapter_modules_not_built, adapter_tensors, is_lora, load_adapter, non_adapter_tensors, save_adapter, PeftAdapter, ADAPTER_CONFIG,
    ADAPTER_DIR, ADAPTER_WEIGHTS, PEFT_PREFIX,
};

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error(transparent)]
    Maq(#[from] maq::Error),
    #[error("invalid LoRA config: {0}")]
    Config(String),
    #[error("{}: {message}", path.display())]
    Adapter { path: PathBuf, message: String },
}

pub type Result<T> = std::result::Result<T, Error>;
