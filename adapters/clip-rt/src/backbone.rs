//! CLIP-RT+ as a [`maq::Backbone`]: its presets, the decoder's pad tokens or a Mixture of Action Queries
//! (N = 16, token preserving router), open_clip / CLIP-RT+ checkpoint directories and `maq`'s own layout,
//! full fine-tuning (CLIP-RT+'s recipe) or LoRA on the towers, on the CPU or CUDA.

use std::collections::BTreeMap;
use std::path::Path;

use maq::{
    Backbone, BackboneOption, BackboneOptions, ComputeDtype, LoadRequest, ModelRequest, NormMode, OptionKind, Policy, Preset,
    QueryDefaults, Runtime, TrainRequest,
};

use crate::checkpoint::{
    is_clip_rt_checkpoint, ClipRtCheckpoint, ClipRtLoadOptions, OPEN_CLIP_PICKLE, OPEN_CLIP_SAFETENSORS, TOKENIZER_FILE,
};
use crate::config::{ClipRtConfig, QUERY_DEFAULTS};
use crate::finetune::{clip_rt_lora_config, BaseWeights};
use crate::open_clip_config::{read_open_clip_config, OPEN_CLIP_CONFIG_FILE};
use crate::policy::{config_for_dataset, ClipRtPolicy, RECIPE_STEPS};
use crate::{Error, Result};

/// The CLIP-RT+ backbone (the registry's `&maq_clip_rt::ClipRt`).
#[derive(Debug, Clone, Copy, Default)]
pub struct ClipRt;

const PRESETS: &[Preset] = &[
    Preset {
        name: "libero",
        description: "CLIP-RT+ for LIBERO: ViT-H-14-378-quickgelu towers (1.35 B parameters), one 378 px camera, chunk 8 × 7 actions",
    },
    Preset { name: "tiny", description: "random weights at test size (28 px images, widths 64 / 32, 2 layers), the real CLIP vocabulary" },
];

const OPTIONS: &[BackboneOption] = &[BackboneOption {
    name: "clip-rt-preset",
    help: "CLIP-RT+ checkpoints: the preset for what an open_clip directory does not store (the geometry without open_clip_config.json, the chunk without a decoder, the prompt); default: libero",
    kind: OptionKind::Choice { value_name: "PRESET", values: &["libero", "tiny"] },
}];

/// How a foreign checkpoint directory is read.
fn load_options(options: &BackboneOptions) -> Result<ClipRtLoadOptions> {
    Ok(ClipRtLoadOptions { preset: options.value("clip-rt-preset").map(ClipRtConfig::preset).transpose()?, ..Default::default() })
}

impl ClipRt {
    /// The geometry `request` describes: an open_clip model config (`open_clip_config.json` or the bare
    /// model config) or a checkpoint directory holding one, on top of the preset (default: LIBERO); the
    /// queries as asked for.
    pub fn config(request: &ModelRequest) -> Result<ClipRtConfig> {
        let base = ClipRtConfig::preset(maq::preset_name(&ClipRt, request.preset)?)?;
        let mut cfg = match request.config {
            Some(dir) if dir.is_dir() && ClipRtPolicy::is_saved_policy(dir) => ClipRtPolicy::saved_config(dir)?,
            Some(dir) if dir.is_dir() => {
                ClipRtCheckpoint::open(dir, &ClipRtLoadOptions { preset: Some(base), ..Default::default() })?.config
            }
            Some(file) => read_open_clip_config(file, &base)?,
            None => base,
        };
        if let Some(k) = request.chunk_size {
            cfg.chunk_size = k;
        }
        if request.queries != maq::QueryChoice::default() {
            cfg.queries = cfg.query_config(&request.queries)?;
        }
        cfg.validate()?;
        Ok(cfg)
    }
}

impl Backbone for ClipRt {
    fn name(&self) -> &'static str {
        "clip-rt"
    }

    fn description(&self) -> &'static str {
        "CLIP-RT+ (OpenCLIP towers, non-causal action decoder, L1 head; MAQ with --queries maq)"
    }

    fn presets(&self) -> &'static [Preset] {
        PRESETS
    }

    fn sim_preset(&self) -> &'static str {
        "tiny"
    }

    fn queries(&self) -> QueryDefaults {
        QUERY_DEFAULTS
    }

    /// None: CLIP-RT+ regresses raw actions and normalizes its image with OpenAI CLIP's mean/std itself.
    fn normalization(&self) -> BTreeMap<String, NormMode> {
        BTreeMap::new()
    }

    fn options(&self) -> &'static [BackboneOption] {
        OPTIONS
    }

    fn lora_targets(&self) -> Option<&'static str> {
        Some("the towers' attn.out_proj, mlp.c_fc and mlp.c_proj (PEFT's all-linear on open_clip); the decoder, the head and the queries train in full")
    }

    /// The CPU, or CUDA in a build with `--features cuda`; frozen towers in f32, bf16 or f16.
    fn check_runtime(&self, _runtime: &Runtime) -> maq::Result<()> {
        Ok(())
    }

    fn recognizes(&self, dir: &Path) -> bool {
        is_clip_rt_checkpoint(dir)
    }

    fn hub_files(&self) -> &'static [&'static str] {
        &[OPEN_CLIP_CONFIG_FILE, OPEN_CLIP_PICKLE, OPEN_CLIP_SAFETENSORS, TOKENIZER_FILE, "epoch_*.pt"]
    }

    fn load(&self, dir: &Path, request: &LoadRequest) -> maq::Result<Box<dyn Policy>> {
        let Runtime { device, dtype } = request.runtime;
        if ClipRtPolicy::is_saved_policy(dir) {
            return Ok(Box::new(ClipRtPolicy::load_dir_with_base_dtype(dir, device, *dtype)?));
        }
        let options = load_options(request.options)?;
        let checkpoint = ClipRtCheckpoint::open(dir, &options)?;
        if !checkpoint.has_decoder {
            return Err(Error::Checkpoint(format!(
                "{}: an OpenCLIP checkpoint without CLIP-RT+'s action decoder: fine-tune it first (`maq train --backbone clip-rt --checkpoint {}`)",
                dir.display(),
                dir.display()
            ))
            .into());
        }
        Ok(Box::new(ClipRtPolicy::from_checkpoint(dir, &options, dtype.unwrap_or_default(), device)?))
    }

    fn audit(&self, request: &ModelRequest) -> maq::Result<maq::Audit> {
        Ok(crate::audit::audit(&ClipRt::config(request)?, None)?)
    }

    fn finetune_memory(&self, request: &ModelRequest, rank: usize, base_dtype: ComputeDtype) -> maq::Result<maq::FinetuneMemory> {
        let counts = crate::audit::finetune_counts(&ClipRt::config(request)?, rank)?;
        let total = counts.base_params + counts.lora_params + counts.trained_in_full_params;
        Ok(maq::FinetuneMemory::new(total, counts.lora_params, counts.trained_in_full_params, base_dtype.dtype()))
    }

    /// Full fine-tuning (CLIP-RT+'s recipe) or LoRA on the towers, from `--checkpoint` (an open_clip or
    /// CLIP-RT+ directory: a plain OpenCLIP one gets a fresh decoder and head) or seeded random weights of
    /// the preset.
    fn build(&self, request: &TrainRequest) -> maq::Result<Box<dyn Policy>> {
        let (model, device) = (&request.model, &request.runtime.device);
        let base = match (request.init, model.config) {
            (Some(_), Some(_)) => {
                return Err(Error::Config("give either --checkpoint (the weights to start from) or --config, not both".into()).into())
            }
            (Some(dir), None) => BaseWeights::Checkpoint { dir: dir.to_path_buf(), preset: model.preset.map(str::to_string) },
            (None, _) => BaseWeights::Seeded { seed: request.seed },
        };
        let start = match &base {
            BaseWeights::Checkpoint { dir, .. } => ModelRequest { config: Some(dir), queries: Default::default(), ..*model },
            BaseWeights::Seeded { .. } => ModelRequest { queries: Default::default(), ..*model },
        };
        let mut cfg = config_for_dataset(ClipRt::config(&start)?, request.dataset.features)?;
        if model.queries != maq::QueryChoice::default() {
            cfg.queries = cfg.query_config(&model.queries)?;
        }
        cfg.queries = cfg.queries.anneal_over(request.steps.unwrap_or(RECIPE_STEPS));
        cfg.validate()?;
        let policy = match request.lora {
            None => ClipRtPolicy::for_training(cfg, &base, request.seed.wrapping_add(1), device)?,
            Some(lora) => {
                let lora = maq_lora::LoraConfig { dropout: lora.dropout, ..clip_rt_lora_config(lora.rank, lora.alpha) };
                let dtype = request.runtime.dtype.unwrap_or_default();
                ClipRtPolicy::for_finetuning(cfg, base, dtype, lora, None, request.seed.wrapping_add(1), device)?
            }
        };
        Ok(Box::new(policy))
    }
}
