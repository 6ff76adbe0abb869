//! The [`OftConfig`] of a checkpoint, derived from what its files hold: `config.json`, the tensors' shapes
//! (widths, depths, patches, registers, the vocabulary, key/value heads, the head's sizes, the proprio width)
//! and the tokenizer, with a platform preset for the rest.

use std::path::Path;

use candle_nn::var_builder::SimpleBackend;
use serde_json::Value;

use super::files::{file_error, CONFIG_FILE, TOKENIZER_FILE};
use super::tensors::CheckpointTensors;
use crate::config::{LlamaConfig, OftConfig, PromptTokens, VitConfig};
use crate::tokenizer::HfTokenizer;
use crate::{Error, Result};

/// The [`OftConfig`] a checkpoint implies: the sizes from its tensors' shapes and `config.json` (`hf`), the rest
/// from `preset` (else from the platform the action width names), the prompt tokens from its tokenizer, which
/// comes back with it. Checked for consistency here; against the tensors one by one by `check_tensors`.
pub(super) fn derive_config(
    dir: &Path,
    hf: &Value,
    tensors: &CheckpointTensors,
    preset: Option<&OftConfig>,
) -> Result<(OftConfig, HfTokenizer)> {
    let config_path = dir.join(CONFIG_FILE);
    let shapes = ShapeReader { tensors };
    let head_out = shapes.dims("action_head.model.fc2.weight", 2)?;
    let head_in = shapes.dims("action_head.model.fc1.weight", 2)?;
    let action_dim = head_out[0];
    let preset = match preset {
        Some(p) => p.clone(),
        None => platform_preset(action_dim)?,
    };
    let llm = llama_config(hf.get("text_config"), &shapes)?;
    if head_in[1] != action_dim * llm.hidden_size {
        return Err(Error::Checkpoint(format!(
            "{}: action_head.model.fc1 reads {} features, not action_dim × hidden = {action_dim} × {}",
            tensors.file("action_head.model.fc1.weight"),
            head_in[1],
            llm.hidden_size
        )));
    }
    let proprio_dim = match tensors.shape("proprio_projector.fc1.weight") {
        Some(d) if d.len() == 2 => Some(d[1]),
        Some(d) => return Err(Error::Checkpoint(format!("proprio_projector.fc1.weight has shape {d:?}, expected 2-d"))),
        None => None,
    };
    let tokenizer_path = dir.join(TOKENIZER_FILE);
    let tokenizer = HfTokenizer::from_file(&tokenizer_path)?;
    let token = |t: &str| tokenizer.token_id(t).ok_or_else(|| file_error(&tokenizer_path, format!("has no '{t}' token")));
    let pad_token_id = match hf.get("pad_token_id").and_then(Value::as_u64) {
        Some(p) => p as u32,
        None => token("<PAD>")?,
    };
    let config = OftConfig {
        dino: shapes.vit("vision_backbone.featurizer", &preset.dino)?,
        siglip: shapes.vit("vision_backbone.fused_featurizer", &preset.siglip)?,
        llm,
        proprio_dim,
        action_dim,
        head_hidden_dim: head_in[0],
        head_blocks: count_blocks(tensors.names(), "action_head.model.mlp_resnet_blocks"),
        // FiLM is what the checkpoint holds (its vision_backbone pickle), whatever the preset says.
        use_film: tensors.film_file.is_some(),
        prompt: PromptTokens {
            bos_token_id: token("<s>")?,
            stop_token_id: token("</s>")?,
            pad_token_id,
            // Llama's empty piece that training prompts end with (29871 in Llama-2's vocabulary).
            prompt_suffix_token_id: tokenizer.token_id("▁"),
        },
        queries: maq::QueryConfig::Placeholder { learned_pad: false },
        ..preset
    };
    config.validate().map_err(|e| file_error(&config_path, e))?;
    if let Some(sizes) = hf.get("image_sizes").and_then(Value::as_array) {
        if sizes.iter().any(|s| s.as_u64() != Some(config.dino.image_size as u64)) {
            return Err(file_error(
                &config_path,
                format!("image_sizes {sizes:?} disagree with the {} px the position embeddings imply", config.dino.image_size),
            ));
        }
    }
    if tokenizer.vocab_size() > config.llm.vocab_size {
        return Err(file_error(
            &tokenizer_path,
            format!("{} tokens, more than the model's vocabulary of {}", tokenizer.vocab_size(), config.llm.vocab_size),
        ));
    }
    Ok((config, tokenizer))
}

/// Number of `<prefix>.<i>.` blocks among `names`.
fn count_blocks<'a>(names: impl Iterator<Item = &'a String>, prefix: &str) -> usize {
    let p = format!("{prefix}.");
    names
        .filter_map(|n| n.strip_prefix(&p).and_then(|rest| rest.split('.').next()).and_then(|i| i.parse::<usize>().ok()))
        .max()
        .map_or(0, |m| m + 1)
}

struct ShapeReader<'a> {
    tensors: &'a CheckpointTensors,
}

impl ShapeReader<'_> {
    fn dims(&self, name: &str, rank: usize) -> Result<Vec<usize>> {
        match self.tensors.shape(name) {
            Some(d) if d.len() == rank => Ok(d),
            Some(d) => {
                Err(Error::Checkpoint(format!("{}: tensor '{name}' has shape {d:?}, expected rank {rank}", self.tensors.file(name))))
            }
            None => Err(Error::Checkpoint(format!("the checkpoint has no tensor '{name}' (looked in the shards and the .pt modules)"))),
        }
    }

    /// One timm ViT's geometry from its tensors; head count, activation and normalization from `base`.
    fn vit(&self, prefix: &str, base: &VitConfig) -> Result<VitConfig> {
        let pos = self.dims(&format!("{prefix}.pos_embed"), 3)?;
        let patch = self.dims(&format!("{prefix}.patch_embed.proj.weight"), 4)?;
        let fc1 = self.dims(&format!("{prefix}.blocks.0.mlp.fc1.weight"), 2)?;
        let (width, num_patches, patch_size) = (pos[2], pos[1], patch[2]);
        let grid = (num_patches as f64).sqrt().round() as usize;
        if grid * grid != num_patches || patch[1] != 3 {
            return Err(Error::Checkpoint(format!(
                "{prefix}: {num_patches} position embeddings are not a square grid of 3-channel patches"
            )));
        }
        let reg_tokens = match self.tensors.shape(&format!("{prefix}.reg_token")) {
            Some(d) => d.get(1).copied().unwrap_or(0),
            None => 0,
        };
        let has = |n: &str| self.tensors.contains_tensor(&format!("{prefix}.{n}"));
        Ok(VitConfig {
            image_size: grid * patch_size,
            patch_size,
            width,
            depth: count_blocks(self.tensors.names(), &format!("{prefix}.blocks")),
            mlp_hidden: fc1[0],
            class_token: has("cls_token"),
            reg_tokens,
            layer_scale: has("blocks.0.ls1.scale_factor"),
            attention_pool: has("attn_pool.latent"),
            ..base.clone()
        })
    }
}

/// `text_config` over transformers' `LlamaConfig` defaults (what `from_pretrained` uses for absent fields),
/// with the sizes the tensors fix.
fn llama_config(text: Option<&Value>, shapes: &ShapeReader) -> Result<LlamaConfig> {
    let embed = shapes.dims("language_model.model.embed_tokens.weight", 2)?;
    let gate = shapes.dims("language_model.model.layers.0.mlp.gate_proj.weight", 2)?;
    let k_proj = shapes.dims("language_model.model.layers.0.self_attn.k_proj.weight", 2)?;
    let get = |k: &str| text.and_then(|t| t.get(k));
    let heads = get("num_attention_heads").and_then(Value::as_u64).unwrap_or(32) as usize;
    let (vocab_size, hidden_size) = (embed[0], embed[1]);
    if heads == 0 || hidden_size % heads != 0 {
        return Err(Error::Checkpoint(format!("{CONFIG_FILE}: {heads} attention heads do not divide the hidden size {hidden_size}")));
    }
    let head_dim = hidden_size / heads;
    Ok(LlamaConfig {
        hidden_size,
        intermediate_size: gate[0],
        num_hidden_layers: count_blocks(shapes.tensors.names(), "language_model.model.layers"),
        num_attention_heads: heads,
        num_key_value_heads: k_proj[0] / head_dim,
        vocab_size,
        rms_norm_eps: get("rms_norm_eps").and_then(Value::as_f64).unwrap_or(1e-6),
        rope_theta: get("rope_theta").and_then(Value::as_f64).unwrap_or(10000.0),
        max_position_embeddings: get("max_position_embeddings").and_then(Value::as_u64).unwrap_or(2048) as usize,
    })
}

/// The preset for what the files do not say, as `constants.py` picks its platform.
fn platform_preset(action_dim: usize) -> Result<OftConfig> {
    match action_dim {
        7 => Ok(OftConfig::libero()),
        14 => Ok(OftConfig::aloha()),
        a => Err(Error::Checkpoint(format!(
            "the action head predicts {a}-d actions, which is neither LIBERO (7) nor ALOHA (14): name a preset for the \
             chunk length, cameras and ViT head counts (--preset for maq train and audit, --oft-preset for infer, eval \
             and serve)"
        ))),
    }
}
