//! The files of a checkpoint directory by name, and the errors that name them.

use std::path::Path;

use serde_json::Value;

use crate::{Error, Result};

pub const CONFIG_FILE: &str = "config.json";
pub const INDEX_FILE: &str = "model.safetensors.index.json";
pub const SINGLE_WEIGHTS_FILE: &str = "model.safetensors";
pub const STATISTICS_FILE: &str = "dataset_statistics.json";
pub const TOKENIZER_FILE: &str = "tokenizer.json";
pub use maq_lora::ADAPTER_DIR as LORA_DIR;

pub(super) fn file_error(path: &Path, message: impl std::fmt::Display) -> Error {
    Error::Checkpoint(format!("{}: {message}", path.display()))
}

pub(super) fn read_json(path: &Path) -> Result<Value> {
    let text = std::fs::read_to_string(path).map_err(|e| file_error(path, format!("cannot read: {e}")))?;
    serde_json::from_str(&text).map_err(|e| file_error(path, format!("invalid JSON: {e}")))
}
