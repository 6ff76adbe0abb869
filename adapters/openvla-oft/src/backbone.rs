//! OpenVLA-OFT as a [`maq::Backbone`]: its presets, zero placeholders or a Mixture of Action Queries
//! (MAQ-OFT: N = 10, mean pooling router), checkpoints in the Hugging Face layout and `maq`'s own, LoRA
//! fine-tuning on every linear layer, on the CPU or CUDA in f32/bf16/f16.

use std::collections::BTreeMap;
use std::path::Path;

use maq::{
    Backbone, BackboneOption, BackboneOptions, FeatureKind, LoadRequest, ModelRequest, NormMode, Normalizer, OptionKind, Policy, Preset,
    QueryConfig, QueryDefaults, QueryKind, RouterConfig, RouterKind, Runtime, TrainRequest,
};
use maq_lora::{LoraConfig, TargetModules};

use crate::checkpoint::{is_hf_checkpoint, BoundsNormalization, HfLoadOptions, CHECKPOINT_FILES};
use crate::config::OftConfig;
use crate::finetune::BaseWeights;
use crate::names::{ACTION_KEY, STATE_KEY};
use crate::policy::OftPolicy;
use crate::{Error, Result};

/// The OpenVLA-OFT backbone (the registry's `&maq_openvla_oft::OpenVlaOft`).
#[derive(Debug, Clone, Copy, Default)]
pub struct OpenVlaOft;

const PRESETS: &[Preset] = &[
    Preset {
        name: "libero",
        description: "OpenVLA-OFT for LIBERO: 7.7 B parameters, 2 cameras at 224 px, chunk 8 × 7 actions, 8-d proprio",
    },
    Preset { name: "aloha", description: "OpenVLA-OFT for ALOHA: 3 cameras, chunk 25 × 14 actions, 14-d proprio" },
    Preset { name: "tiny", description: "random weights at test size (towers and LLM of width 32–64), for trying the pipeline on a CPU" },
];

const OPTIONS: &[BackboneOption] = &[
    BackboneOption {
        name: "unnorm-key",
        help: "OpenVLA-OFT checkpoints: the dataset whose statistics un-normalize the actions (needed when dataset_statistics.json holds several)",
        kind: OptionKind::Value { value_name: "KEY" },
    },
    BackboneOption {
        name: "oft-preset",
        help: "OpenVLA-OFT checkpoints: the preset for what the files do not store (chunk length, cameras, ViT heads); default: recognised from the action width (7: libero, 14: aloha)",
        kind: OptionKind::Choice { value_name: "PRESET", values: &["libero", "aloha", "tiny"] },
    },
    BackboneOption {
        name: "apply-lora-adapter",
        help: "OpenVLA-OFT checkpoints: apply lora_adapter/ on top of the shards. Released checkpoints already hold the merged weights; use this only for shards that are the base model",
        kind: OptionKind::Flag,
    },
    BackboneOption {
        name: "oft-normalization",
        help: "OpenVLA-OFT checkpoints: the statistics that bound actions and proprio; default: by the action width (14: min-max, as ALOHA; otherwise quantiles, q01/q99)",
        kind: OptionKind::Choice { value_name: "BOUNDS", values: &["quantiles", "min-max"] },
    },
];

/// LoRA rank the audit reports (the reference fine-tuning's r = 32 on all linear layers).
const AUDIT_LORA_RANK: usize = 32;

/// How the backbone options read a Hugging Face checkpoint.
fn load_options(options: &BackboneOptions) -> Result<HfLoadOptions> {
    Ok(HfLoadOptions {
        preset: options.value("oft-preset").map(OftConfig::preset).transpose()?,
        unnorm_key: options.value("unnorm-key").map(str::to_string),
        apply_lora_adapter: options.flag("apply-lora-adapter"),
        normalization: match options.value("oft-normalization") {
            None => None,
            Some("min-max") => Some(BoundsNormalization::MinMax),
            Some("quantiles") => Some(BoundsNormalization::Quantiles),
            Some(other) => return Err(Error::Config(format!("--oft-normalization {other}: use quantiles or min-max"))),
        },
    })
}

impl OpenVlaOft {
    /// The geometry `request` describes: a JSON config file, a checkpoint directory in the Hugging Face
    /// layout (the preset filling in what its files do not store), or a preset (default: LIBERO); its
    /// queries as asked for.
    pub fn config(request: &ModelRequest) -> Result<OftConfig> {
        let preset = request.preset.map(|p| maq::preset_name(&OpenVlaOft, Some(p))).transpose()?;
        let mut cfg = match request.config {
            Some(dir) if is_hf_checkpoint(dir) => {
                let preset = preset.map(OftConfig::preset).transpose()?;
                crate::checkpoint::read_config(dir, &HfLoadOptions { preset, ..Default::default() })?
            }
            Some(_) if preset.is_some() => return Err(Error::Config("give either --config or --preset, not both".into())),
            Some(path) => {
                let text = std::fs::read_to_string(path).map_err(|e| maq::Error::io(path, e))?;
                serde_json::from_str(&text).map_err(|e| maq::Error::file(path, format!("not an OpenVLA-OFT config: {e}")))?
            }
            None => OftConfig::preset(maq::preset_name(&OpenVlaOft, preset)?)?,
        };
        if let Some(k) = request.chunk_size {
            cfg.chunk_size = k;
        }
        if request.queries != maq::QueryChoice::default() {
            cfg.queries = queries(&cfg, request)?;
        }
        cfg.validate()?;
        Ok(cfg)
    }
}

/// OpenVLA-OFT's queries: its zero placeholders by default; MAQ with N = 10 and the mean pooling router.
fn queries(cfg: &OftConfig, request: &ModelRequest) -> Result<QueryConfig> {
    let d = cfg.llm.hidden_size;
    let router = |kind| -> maq::Result<RouterConfig> {
        Ok(match kind {
            RouterKind::Mean => cfg.mean_pooling_router(),
            RouterKind::Latent => RouterConfig::latent_pooling_for_width(d),
            // Every context token: patches, proprio and the pooled language token.
            RouterKind::Token => RouterConfig::TokenPreserving { num_tokens: cfg.num_vision_tokens() + 1, hidden_dim: None },
        })
    };
    Ok(request.queries.resolve("openvla-oft", &OpenVlaOft.queries(), |_| QueryConfig::Placeholder { learned_pad: false }, router)?)
}

/// The base's geometry with the dataset's cameras, proprio and action width, and the requested queries.
fn config_for_dataset(mut cfg: OftConfig, request: &TrainRequest) -> Result<OftConfig> {
    let (name, features) = (request.dataset.name, request.dataset.features);
    let cameras: Vec<String> = features.iter().filter(|f| f.kind == FeatureKind::Visual).map(|f| f.name.clone()).collect();
    if cameras.is_empty() {
        return Err(Error::Config(format!(
            "{name}: the dataset has no camera feature (observation.images.*); OpenVLA-OFT needs 1–3 camera images (generate demos with --image HxW)"
        )));
    }
    if cameras.len() > 3 {
        return Err(Error::Config(format!("{name}: OpenVLA-OFT takes at most 3 cameras, the dataset has {}: {cameras:?}", cameras.len())));
    }
    let action = features.iter().find(|f| f.name == ACTION_KEY).ok_or_else(|| {
        Error::Config(format!(
            "{name}: the dataset has no '{ACTION_KEY}' feature (has {:?})",
            features.iter().map(|f| &f.name).collect::<Vec<_>>()
        ))
    })?;
    cfg.cameras = cameras;
    cfg.action_dim = action.shape.iter().product();
    cfg.proprio_dim = features.iter().find(|f| f.name == STATE_KEY).map(|f| f.shape.iter().product());
    if let Some(k) = request.model.chunk_size {
        cfg.chunk_size = k;
    }
    if request.model.queries != maq::QueryChoice::default() {
        cfg.queries = queries(&cfg, &request.model)?;
    }
    cfg.queries = cfg.queries.anneal_over(request.steps.unwrap_or(crate::policy::RECIPE_STEPS));
    cfg.validate()?;
    Ok(cfg)
}

impl Backbone for OpenVlaOft {
    fn name(&self) -> &'static str {
        "openvla-oft"
    }

    fn description(&self) -> &'static str {
        "OpenVLA-OFT (Prismatic DINOv2 + SigLIP, bidirectional Llama-2, L1 head; MAQ-OFT with --queries maq)"
    }

    fn presets(&self) -> &'static [Preset] {
        PRESETS
    }

    fn sim_preset(&self) -> &'static str {
        "tiny"
    }

    fn queries(&self) -> QueryDefaults {
        QueryDefaults {
            default: QueryKind::Placeholder,
            accepted: &[QueryKind::Placeholder, QueryKind::Maq],
            num_queries: 10,
            router: RouterKind::Mean,
        }
    }

    /// State and actions to [-1, 1] by their 1st/99th percentiles (BOUNDS_Q99); the towers normalize the
    /// images themselves.
    fn normalization(&self) -> BTreeMap<String, NormMode> {
        [("STATE", NormMode::Quantiles), ("ACTION", NormMode::Quantiles), ("VISUAL", NormMode::Identity)]
            .into_iter()
            .map(|(k, v)| (k.to_string(), v))
            .collect()
    }

    fn options(&self) -> &'static [BackboneOption] {
        OPTIONS
    }

    fn lora_targets(&self) -> Option<&'static str> {
        Some("every linear layer of both vision towers, the projector and the LLM (PEFT's all-linear); the proprio projector, the L1 head, FiLM and the queries train in full")
    }

    fn merges_lora(&self) -> bool {
        true
    }

    /// The CPU, or CUDA in a build with `--features cuda`; the base in f32, bf16 or f16.
    fn check_runtime(&self, _runtime: &Runtime) -> maq::Result<()> {
        Ok(())
    }

    fn recognizes(&self, dir: &Path) -> bool {
        is_hf_checkpoint(dir)
    }

    fn hub_files(&self) -> &'static [&'static str] {
        &CHECKPOINT_FILES
    }

    fn load(&self, dir: &Path, request: &LoadRequest) -> maq::Result<Box<dyn Policy>> {
        let Runtime { device, dtype } = request.runtime;
        if is_hf_checkpoint(dir) {
            let policy = OftPolicy::from_hf_checkpoint(dir, &load_options(request.options)?, dtype.unwrap_or_default(), device)?;
            return Ok(Box::new(policy));
        }
        Ok(Box::new(OftPolicy::load_dir_with_base_dtype(dir, device, *dtype)?))
    }

    fn audit(&self, request: &ModelRequest) -> maq::Result<maq::Audit> {
        Ok(crate::audit::audit(&OpenVlaOft::config(request)?, Some(AUDIT_LORA_RANK))?)
    }

    fn finetune_memory(&self, request: &ModelRequest, rank: usize, base_dtype: maq::ComputeDtype) -> maq::Result<maq::FinetuneMemory> {
        Ok(crate::finetune::finetune_memory(&OpenVlaOft::config(request)?, rank, base_dtype.dtype())?)
    }

    /// With LoRA: adapters on a frozen base (a checkpoint's weights, or seeded random ones of a preset).
    /// Without: every weight trains from a seeded random preset (full fine-tuning of a checkpoint's 7 B
    /// weights is not offered).
    fn build(&self, request: &TrainRequest) -> maq::Result<Box<dyn Policy>> {
        let device = &request.runtime.device;
        let preset = request.model.preset.map(|p| maq::preset_name(self, Some(p))).transpose()?;
        let base = match (request.init, request.model.config) {
            (Some(_), Some(_)) => {
                return Err(Error::Config("give either --checkpoint (the base to fine-tune) or --config, not both".into()).into())
            }
            (Some(dir), None) => BaseWeights::Checkpoint { dir: dir.to_path_buf(), preset: preset.map(str::to_string) },
            (None, _) => BaseWeights::Seeded { seed: request.seed },
        };
        let base_cfg = match &base {
            BaseWeights::Checkpoint { dir, .. } => {
                OpenVlaOft::config(&ModelRequest { config: Some(dir), queries: Default::default(), chunk_size: None, ..request.model })?
            }
            BaseWeights::Seeded { .. } => {
                OpenVlaOft::config(&ModelRequest { queries: Default::default(), chunk_size: None, ..request.model })?
            }
        };
        let cfg = config_for_dataset(base_cfg, request)?;
        let normalizer = Normalizer::new(1e-8, self.normalization(), &OftPolicy::features(&cfg), request.dataset.stats)?;
        let Some(lora) = request.lora else {
            if request.init.is_some() {
                return Err(Error::Config("pass --lora: OpenVLA-OFT fine-tunes a checkpoint with LoRA adapters on its frozen base (full fine-tuning of 7 B weights is not offered)".into()).into());
            }
            return Ok(Box::new(OftPolicy::new(cfg, normalizer, request.seed, device)?));
        };
        let lora = LoraConfig { dropout: lora.dropout, ..LoraConfig::new(lora.rank, lora.alpha, TargetModules::AllLinear) };
        let tokenizer = base.tokenizer(&cfg)?;
        let base_vb = base.var_builder(request.runtime.dtype.unwrap_or_default().dtype(), device)?;
        let policy =
            OftPolicy::for_finetuning(cfg, normalizer, tokenizer, base_vb, base, lora, None, request.seed.wrapping_add(1), device)?;
        Ok(Box::new(policy))
    }
}
