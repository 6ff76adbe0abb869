//! Where a policy's weights start from, and LoRA on the towers.
//!
//! CLIP-RT+ fine-tunes in full (everything trains); for small machines the towers may instead stay frozen
//! with LoRA on their linear layers, while the decoder, the head and the queries train in full. The frozen
//! towers are constants in the base's dtype (bf16 / f16 allowed), never variables: no gradient or optimizer
//! state is allocated for them. Every trainable tensor is an f32 variable (the master weights).

use std::path::PathBuf;

use candle_core::{DType, Device, Shape, Tensor, Var};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder, VarMap};
use maq_lora::{LoraConfig, TargetModules};
use serde::{Deserialize, Serialize};

use crate::checkpoint::{ClipRtCheckpoint, ClipRtLoadOptions};
use crate::config::ClipRtConfig;
use crate::Result;

/// PEFT's `all-linear` on open_clip's towers: each block's `attn.out_proj`, `mlp.c_fc` and `mlp.c_proj`
/// (`in_proj` is a bare parameter, not an `nn.Linear`), as a regex that PEFT reads the same way.
pub const TOWER_LORA_TARGETS: &str = r"(visual\.)?transformer\.resblocks\.\d+\.(attn\.out_proj|mlp\.c_fc|mlp\.c_proj)";

/// CLIP-RT+'s LIBERO fine-tuning recipe (everything trains): AdamW with these betas and epsilon, this
/// learning rate and weight decay, cosine decay after a linear warm-up.
pub const REFERENCE_LR: f64 = 5e-6;
pub const REFERENCE_BETAS: (f64, f64) = (0.9, 0.98);
pub const REFERENCE_EPS: f64 = 1e-6;
pub const REFERENCE_WEIGHT_DECAY: f64 = 0.1;
pub const REFERENCE_WARMUP_STEPS: usize = 1000;

/// Whether CLIP-RT+'s recipe decays tensor `name` of rank `rank`: open_clip's trainer exempts tensors of
/// rank < 2 (norms, biases, the class embedding), names with `ln` / `bn` / `bias` and `logit_scale`.
pub fn weight_decay_applies(name: &str, rank: usize) -> bool {
    rank >= 2 && !["ln", "bn", "bias", "logit_scale"].iter().any(|s| name.contains(s))
}

/// LoRA of rank `r` on the towers' linear layers.
pub fn clip_rt_lora_config(r: usize, alpha: f64) -> LoraConfig {
    LoraConfig::new(r, alpha, TargetModules::Regex(TOWER_LORA_TARGETS.into()))
}

/// Where a policy's starting weights come from; saved with a LoRA policy, whose frozen towers are rebuilt
/// from it rather than copied.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum BaseWeights {
    /// Random weights drawn from this seed (the presets).
    Seeded { seed: u64 },
    /// An open_clip / CLIP-RT+ checkpoint directory, and the preset for what its files do not say.
    Checkpoint {
        dir: PathBuf,
        #[serde(default)]
        preset: Option<String>,
    },
}

impl BaseWeights {
    /// The checkpoint a checkpoint base is (`None` for seeded weights).
    pub fn open(&self) -> Result<Option<ClipRtCheckpoint>> {
        match self {
            BaseWeights::Seeded { .. } => Ok(None),
            BaseWeights::Checkpoint { dir, preset } => Ok(Some(Self::open_dir(dir, preset)?)),
        }
    }

    /// A checkpoint base's directory opened with its preset (by name) for what its files do not say.
    pub fn open_dir(dir: &std::path::Path, preset: &Option<String>) -> Result<ClipRtCheckpoint> {
        let preset = preset.as_deref().map(ClipRtConfig::preset).transpose()?;
        ClipRtCheckpoint::open(dir, &ClipRtLoadOptions { preset, ..Default::default() })
    }

    /// The base's config: a checkpoint's (geometry, chunk, head), or the named preset for seeded weights.
    pub fn config(&self, preset: &str) -> Result<ClipRtConfig> {
        match self.open()? {
            Some(ckpt) => Ok(ckpt.config),
            None => ClipRtConfig::preset(preset),
        }
    }

    /// For `adapter_config.json`'s `base_model_name_or_path`.
    pub fn name(&self) -> String {
        match self {
            BaseWeights::Seeded { seed } => format!("maq-random-clip-rt-seed-{seed}"),
            BaseWeights::Checkpoint { dir, .. } => dir.display().to_string(),
        }
    }
}

/// Frozen random weights from `seed`.
pub fn seeded_base(seed: u64, dtype: DType, device: &Device) -> VarBuilder<'static> {
    maq::params::seeded_frozen_builder(seed, dtype, device)
}

/// Serves trainable tensors: a base's where it has them with the requested shape (a checkpoint's decoder and
/// head; another chunk or action width trains those tensors from scratch), else a seeded draw. With a
/// `varmap` they become f32 variables in it; without, f32 constants (inference).
struct BaseOrSeeded {
    base: Option<VarBuilder<'static>>,
    varmap: Option<VarMap>,
    seeded: VarBuilder<'static>,
}

impl SimpleBackend for BaseOrSeeded {
    fn get(&self, s: Shape, name: &str, h: Init, dtype: DType, _dev: &Device) -> candle_core::Result<Tensor> {
        if let Some(base) = self.base.as_ref().filter(|b| b.contains_tensor(name)) {
            let stored = base.get_unchecked_dtype(name, DType::F32)?;
            if stored.dims() == s.dims() {
                match &self.varmap {
                    None => return Ok(stored),
                    Some(vm) => {
                        let mut data = vm.data().lock().expect("varmap lock");
                        if !data.contains_key(name) {
                            data.insert(name.to_string(), Var::from_tensor(&stored)?);
                        }
                    }
                }
            }
        }
        self.seeded.get_with_hints_dtype(s, name, h, dtype)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, _dev: &Device) -> candle_core::Result<Tensor> {
        candle_core::bail!("{name} ({dtype:?}) was requested without a shape; CLIP-RT+ builds every tensor with one")
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.varmap.as_ref().is_some_and(|vm| vm.data().lock().expect("varmap lock").contains_key(name))
            || self.base.as_ref().is_some_and(|b| b.contains_tensor(name))
    }
}

/// f32 variables in `varmap`: from `base` where it has the tensor with the model's shape, else seeded.
pub(crate) fn trainable_builder(base: Option<VarBuilder<'static>>, varmap: &VarMap, seed: u64, device: &Device) -> VarBuilder<'static> {
    let seeded = maq::params::seeded_var_builder(varmap, seed, DType::F32, device);
    VarBuilder::from_backend(Box::new(BaseOrSeeded { base, varmap: Some(varmap.clone()), seeded }), DType::F32, device.clone())
}

/// f32 constants: from `base` where it has the tensor, else drawn from `seed` (a plain OpenCLIP's fresh decoder).
pub(crate) fn frozen_f32_builder(base: VarBuilder<'static>, seed: u64, device: &Device) -> VarBuilder<'static> {
    let seeded = seeded_base(seed, DType::F32, device);
    VarBuilder::from_backend(Box::new(BaseOrSeeded { base: Some(base), varmap: None, seeded }), DType::F32, device.clone())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weight_decay_skips_norms_biases_and_vectors() {
        assert!(weight_decay_applies("transformer.resblocks.0.mlp.c_fc.weight", 2));
        assert!(weight_decay_applies("token_embedding2.weight", 2));
        assert!(weight_decay_applies("action_head.mlp_resnet_blocks.0.ffn.1.weight", 2));
        for (name, rank) in [
            ("visual.ln_pre.weight", 1),
            ("visual.class_embedding", 1),
            ("transformer.resblocks.0.attn.in_proj_bias", 1),
            ("logit_scale", 0),
        ] {
            assert!(!weight_decay_applies(name, rank), "{name}");
        }
    }

    #[test]
    fn lora_targets_the_towers_linear_layers_only() -> maq_lora::Result<()> {
        let c = clip_rt_lora_config(4, 8.0);
        for path in [
            "visual.transformer.resblocks.0.attn.out_proj",
            "transformer.resblocks.23.mlp.c_fc",
            "visual.transformer.resblocks.31.mlp.c_proj",
        ] {
            assert!(c.targets_path(path)?, "{path}");
        }
        for path in [
            "transformer2.resblocks.0.attn.out_proj",
            "action_head.fc1",
            "visual.transformer.resblocks.0.attn",
            "text.transformer.resblocks.0.mlp.c_fc",
        ] {
            assert!(!c.targets_path(path)?, "{path}");
        }
        Ok(())
    }
}
