//! Loading an OpenVLA-OFT checkpoint in its Hugging Face layout (`moojink/openvla-7b-oft-finetuned-libero-*`):
//!
//! - `config.json`: the `OpenVLAConfig` (`vision_backbone_id`, `text_config`, `pad_token_id`, `norm_stats`);
//! - `model-0000i-of-0000n.safetensors` + `model.safetensors.index.json`, or one `model.safetensors`:
//!   memory-mapped, bf16/f16/f32 converted to the requested dtype tensor by tensor when the model reads it
//!   (no conversion, hence no copy in another dtype, when the requested dtype is the stored one). The
//!   modules that train in full (action head, proprio projector, FiLM, queries) are always read in f32:
//!   they are small, and they are the f32 master weights of a fine-tuning run;
//!   OpenVLA-OFT's `finetune.py` saves these with the LoRA already **merged** into the base;
//! - `action_head--*_checkpoint.pt`, `proprio_projector--*_checkpoint.pt`: `torch.save` state dicts, DDP's
//!   `module.` prefix stripped, read as `action_head.*` / `proprio_projector.*`;
//! - `dataset_statistics.json` (else `config.json`'s `norm_stats`): per dataset the action/proprio bounds
//!   (q01/q99, or min/max for ALOHA) and mask, chosen by `unnorm_key`;
//! - `tokenizer.json` (Llama-2's tokenizer, read with the `tokenizers` crate);
//! - `lora_adapter/` (PEFT): the adapter relative to the *unmerged* base (`openvla/openvla-7b`). Since the
//!   shards already contain it, it is read and applied only on request (for shards that are the base);
//! - `vision_backbone--*_checkpoint.pt` (FiLM, the OFT+ ALOHA release): the whole FiLM-wrapped vision
//!   backbone, read by `film::read_film_backbone`. Its presence turns FiLM on, and its tensors replace the
//!   shards' vision backbone.
//!
//! What `config.json` does not store comes from the tensors' shapes (widths, depths, patches, registers, the
//! vocabulary, key/value heads, the head's sizes, the proprio width) and, for the rest (ViT head counts, the
//! chunk length, the cameras), from a preset: given explicitly, or recognised from the action width as
//! OpenVLA-OFT's `constants.py` does (7 → LIBERO, 14 → ALOHA). Every missing, unexpected or mis-shaped tensor
//! is an error naming its file.

mod files;
mod film;
mod pickle;
mod shapes;
mod statistics;
mod tensors;

use std::path::{Path, PathBuf};

use candle_core::{DType, Device};
use candle_nn::VarBuilder;
use maq_lora::PeftAdapter;
use serde_json::Value;

use self::files::{file_error, read_json};
pub use self::files::{CONFIG_FILE, INDEX_FILE, LORA_DIR, SINGLE_WEIGHTS_FILE, STATISTICS_FILE, TOKENIZER_FILE};
use self::pickle::find_pickle;
use self::shapes::derive_config;
use self::statistics::read_statistics;
pub use self::statistics::{BoundsNormalization, BoundsStats, DatasetStatistics};
use self::tensors::{check_tensors, open_tensors, CheckpointTensors};
use crate::config::OftConfig;
use crate::tokenizer::HfTokenizer;
use crate::Result;

/// The only Prismatic vision backbone OpenVLA(-OFT) ships.
const FUSED_BACKBONE: &str = "dinosiglip-vit-so-224px";

/// What the Hugging Face files leave open, and which optional parts to use.
#[derive(Debug, Clone, Default)]
pub struct HfLoadOptions {
    /// Geometry the checkpoint does not store (ViT head counts, chunk length, cameras; not FiLM, which is on
    /// exactly when the checkpoint has its `vision_backbone--*_checkpoint.pt`). `None`: recognised
    /// from the action width (7 → [`OftConfig::libero`], 14 → [`OftConfig::aloha`]).
    pub preset: Option<OftConfig>,
    /// The dataset whose statistics un-normalize the actions; may be left out when there is only one.
    pub unnorm_key: Option<String>,
    /// Apply `lora_adapter/` on top of the shards. OpenVLA-OFT's shards are already merged: only set this
    /// for shards that are the base model.
    pub apply_lora_adapter: bool,
    /// Which statistics bound actions and proprio. `None`: by the action width, as `constants.py` picks
    /// its platform (14 → ALOHA's min/max, otherwise q01/q99).
    pub normalization: Option<BoundsNormalization>,
}

/// Everything a checkpoint directory holds, ready to build [`crate::OftModel`] from.
pub struct OftCheckpoint {
    pub dir: PathBuf,
    pub config: OftConfig,
    /// The frozen weights under the names `OftModel::new` reads (shards + the two `.pt` modules).
    pub weights: VarBuilder<'static>,
    /// `lora_adapter/`, read when [`HfLoadOptions::apply_lora_adapter`] asks for it.
    pub lora_adapter: Option<PeftAdapter>,
    pub statistics: DatasetStatistics,
    pub tokenizer: HfTokenizer,
}

/// The files of a checkpoint repository that [`load_checkpoint`] reads.
pub const CHECKPOINT_FILES: [&str; 10] = [
    CONFIG_FILE,
    INDEX_FILE,
    "model*.safetensors",
    STATISTICS_FILE,
    "tokenizer*",
    "special_tokens_map.json",
    "action_head--*checkpoint.pt",
    "proprio_projector--*checkpoint.pt",
    "vision_backbone--*checkpoint.pt",
    "lora_adapter/*",
];

/// Whether `dir` holds an OpenVLA checkpoint in the Hugging Face layout (`config.json` with
/// `model_type: "openvla"`), as opposed to a policy `maq` saved.
pub fn is_hf_checkpoint(dir: &Path) -> bool {
    let Ok(text) = std::fs::read_to_string(dir.join(CONFIG_FILE)) else { return false };
    serde_json::from_str::<Value>(&text)
        .ok()
        .and_then(|v| v.get("model_type").and_then(Value::as_str).map(|t| t == "openvla"))
        .unwrap_or(false)
}

/// A checkpoint directory whose config has been derived and whose tensors have been checked against it.
struct OpenedCheckpoint {
    hf_config: Value,
    config: OftConfig,
    tensors: CheckpointTensors,
    tokenizer: HfTokenizer,
}

/// The [`OftConfig`] of a checkpoint directory (config.json, tensor shapes, tokenizer, preset), its tensors
/// checked against it; for audits, without the statistics or loading any weights.
pub fn read_config(dir: &Path, options: &HfLoadOptions) -> Result<OftConfig> {
    Ok(open_checkpoint(dir, options)?.config)
}

fn open_checkpoint(dir: &Path, options: &HfLoadOptions) -> Result<OpenedCheckpoint> {
    if !dir.is_dir() {
        return Err(file_error(dir, "not a checkpoint directory"));
    }
    let config_path = dir.join(CONFIG_FILE);
    let hf = read_json(&config_path)?;
    let model_type = hf.get("model_type").and_then(Value::as_str).unwrap_or("");
    if !matches!(model_type, "openvla" | "prismatic") {
        return Err(file_error(&config_path, format!("model_type '{model_type}' is not an OpenVLA checkpoint (openvla)")));
    }
    let backbone = hf.get("vision_backbone_id").and_then(Value::as_str).unwrap_or("");
    if backbone != FUSED_BACKBONE {
        return Err(file_error(&config_path, format!("vision_backbone_id '{backbone}' is not supported (only {FUSED_BACKBONE})")));
    }
    if let Some(p) = find_pickle(dir, "noisy_action_projector")? {
        return Err(file_error(&p, "the diffusion head checkpoints are not supported yet"));
    }

    let tensors = open_tensors(dir)?;
    let (config, tokenizer) = derive_config(dir, &hf, &tensors, options.preset.as_ref())?;
    check_tensors(&config, &tensors)?;
    Ok(OpenedCheckpoint { hf_config: hf, config, tensors, tokenizer })
}

/// Reads an OpenVLA-OFT checkpoint directory: its config, the frozen weights as a [`VarBuilder`] in `dtype`
/// on `device` (memory-mapped; the modules trained in full in f32), the LoRA adapter when asked for, the chosen dataset's statistics and the
/// tokenizer. Every tensor the config implies must be there with its shape, and nothing else.
pub fn load_checkpoint(dir: &Path, options: &HfLoadOptions, dtype: DType, device: &Device) -> Result<OftCheckpoint> {
    let OpenedCheckpoint { hf_config: hf, config, tensors, tokenizer } = open_checkpoint(dir, options)?;
    let action_dim = config.action_dim;
    let proprio_dim = config.proprio_dim;

    let normalization = options.normalization.unwrap_or_else(|| BoundsNormalization::for_action_dim(action_dim));
    let statistics = read_statistics(dir, &hf, options.unnorm_key.as_deref(), normalization)?;
    if statistics.action.low.len() != action_dim {
        return Err(file_error(
            &dir.join(STATISTICS_FILE),
            format!(
                "'{}' action statistics have {} dims, the head predicts {action_dim}",
                statistics.unnorm_key,
                statistics.action.low.len()
            ),
        ));
    }
    if let (Some(p), Some(s)) = (proprio_dim, &statistics.proprio) {
        if s.low.len() != p {
            return Err(file_error(
                &dir.join(STATISTICS_FILE),
                format!("'{}' proprio statistics have {} dims, the projector reads {p}", statistics.unnorm_key, s.low.len()),
            ));
        }
    }
    if proprio_dim.is_some() && statistics.proprio.is_none() {
        return Err(file_error(
            &dir.join(STATISTICS_FILE),
            format!("'{}' has no proprio statistics, yet the checkpoint has a proprio projector", statistics.unnorm_key),
        ));
    }
    // The merged shards need nothing from the adapter, so it is read only when it is to be applied.
    let lora_dir = dir.join(LORA_DIR);
    let lora_adapter =
        match (options.apply_lora_adapter, lora_dir.is_dir()) {
            (false, _) => None,
            // finetune.py saved that adapter from the FiLM-wrapped model: its vision keys name no module of the
            // unwrapped one, and the vision LoRA is already in the vision_backbone pickle.
            (true, true) if config.use_film => return Err(file_error(
                &lora_dir,
                "cannot be applied to a FiLM checkpoint: its vision LoRA comes from the vision_backbone pickle, and the shards are merged",
            )),
            (true, true) => Some(maq_lora::load_adapter(&lora_dir, device)?),
            (true, false) => return Err(file_error(&lora_dir, "missing, yet applying the LoRA adapter was asked for")),
        };
    let weights = VarBuilder::from_backend(Box::new(tensors), dtype, device.clone());
    Ok(OftCheckpoint { dir: dir.to_path_buf(), config, weights, lora_adapter, statistics, tokenizer })
}

/// A checkpoint's frozen weights (memory-mapped, in `dtype` on `device`), without its statistics or adapter:
/// what a fine-tuning run builds on, bringing its own statistics and training its own adapter.
pub fn load_base_weights(dir: &Path, options: &HfLoadOptions, dtype: DType, device: &Device) -> Result<VarBuilder<'static>> {
    let OpenedCheckpoint { tensors, .. } = open_checkpoint(dir, options)?;
    Ok(VarBuilder::from_backend(Box::new(tensors), dtype, device.clone()))
}
