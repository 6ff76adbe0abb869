//! The one place that maps a backbone name to its adapter.

use std::path::Path;

use anyhow::{bail, Context};
use clap::ValueEnum;
use candle_core::Tensor;
use maq::{Audit, Batch, ComputeDtype, Feature, MixtureConfig, PolicySpec, QueryConfig, RouterConfig};
use maq_act::{ActConfig, ActPolicy};
use maq_eval::ChunkPolicy;
use maq_openvla_oft::{HfLoadOptions, OftConfig, OftPolicy};

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum Backbone {
    /// Action Chunking Transformer (LeRobot layout)
    Act,
    /// CLIP-RT+ (not built yet)
    ClipRt,
    /// OpenVLA-OFT (Prismatic DINOv2 + SigLIP, bidirectional Llama-2, L1 head)
    OpenvlaOft,
}

/// The query provider asked for on the command line.
pub enum QueryChoice {
    /// The backbone's own provider.
    Default,
    Fixed,
    Placeholder,
    Mixture { num_queries: Option<usize>, router: Option<&'static str> },
}

/// Reads an ACT config from a LeRobot/maq `config.json` or a checkpoint directory holding one.
fn read_act_config(path: &Path) -> anyhow::Result<ActConfig> {
    let file = if path.is_dir() { path.join("config.json") } else { path.to_path_buf() };
    let text = std::fs::read_to_string(&file).with_context(|| format!("cannot read {}", file.display()))?;
    let cfg: ActConfig = serde_json::from_str(&text).with_context(|| format!("{} is not an ACT config", file.display()))?;
    Ok(cfg)
}

fn act_queries(cfg: &ActConfig, choice: &QueryChoice) -> anyhow::Result<QueryConfig> {
    Ok(match choice {
        QueryChoice::Default => cfg.queries.clone(),
        QueryChoice::Fixed => QueryConfig::Fixed,
        QueryChoice::Placeholder => bail!("ACT adds its query as a position embedding; use --queries fixed or maq"),
        QueryChoice::Mixture { num_queries, router } => {
            let n = num_queries.unwrap_or(8);
            let router = match router.unwrap_or("latent") {
                "latent" => RouterConfig::latent_pooling_for_width(cfg.dim_model),
                // ACT's context is its whole encoder memory: the latent, state/env tokens and every camera token.
                "token" => {
                    let camera_tokens: usize = cfg.image_features().iter().map(|(_, f)| f.shape[1].div_ceil(32) * f.shape[2].div_ceil(32)).sum();
                    RouterConfig::TokenPreserving { num_tokens: cfg.n_1d_tokens() + camera_tokens, hidden_dim: None }
                }
                _ => RouterConfig::MeanPooling { pools: vec![vec!["encoder".into()]], hidden_dim: None },
            };
            QueryConfig::Mixture(MixtureConfig::new(n, router))
        }
    })
}

/// OpenVLA-OFT's queries: its zero placeholders by default; MAQ with N = 10 and the mean pooling router.
fn oft_queries(cfg: &OftConfig, choice: &QueryChoice) -> anyhow::Result<QueryConfig> {
    Ok(match choice {
        QueryChoice::Default | QueryChoice::Placeholder => QueryConfig::Placeholder { learned_pad: false },
        QueryChoice::Fixed => bail!("OpenVLA-OFT's action queries are placeholder tokens; use --queries placeholder or maq"),
        QueryChoice::Mixture { num_queries, router } => {
            let n = num_queries.unwrap_or(10);
            let d = cfg.llm.hidden_size;
            match router.unwrap_or("mean") {
                "mean" => cfg.mixture_of_action_queries(n),
                "latent" => QueryConfig::Mixture(MixtureConfig::new(n, RouterConfig::latent_pooling_for_width(d))),
                // Every context token: patches, proprio and the pooled language token.
                _ => QueryConfig::Mixture(MixtureConfig::new(
                    n,
                    RouterConfig::TokenPreserving { num_tokens: cfg.num_vision_tokens() + 1, hidden_dim: None },
                )),
            }
        }
    })
}

/// OpenVLA-OFT's geometry from a JSON config file, a checkpoint directory (Hugging Face layout, where
/// `preset` fills in what its files do not store) or a preset (default: LIBERO).
fn oft_config(config: Option<&Path>, preset: Option<&str>) -> anyhow::Result<OftConfig> {
    if let Some(dir) = config.filter(|p| maq_openvla_oft::is_hf_checkpoint(p)) {
        let preset = preset.map(OftConfig::preset).transpose()?;
        return Ok(maq_openvla_oft::read_config(dir, &HfLoadOptions { preset, ..Default::default() })?);
    }
    match (config, preset) {
        (Some(_), Some(_)) => bail!("give either --config or --preset, not both"),
        (Some(path), None) => {
            let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
            serde_json::from_str(&text).with_context(|| format!("{} is not an OpenVLA-OFT config", path.display()))
        }
        (None, preset) => Ok(OftConfig::preset(preset.unwrap_or("libero"))?),
    }
}

/// LoRA rank the OpenVLA-OFT audit reports (the reference fine-tuning's r = 32 on all linear layers).
const OFT_AUDIT_LORA_RANK: usize = 32;

pub fn audit(backbone: Backbone, queries: &QueryChoice, config: Option<&Path>, preset: Option<&str>) -> anyhow::Result<Audit> {
    if preset.is_some() && !matches!(backbone, Backbone::OpenvlaOft) {
        bail!("--preset only applies to --backbone openvla-oft");
    }
    match backbone {
        Backbone::Act => {
            let mut cfg = match config {
                Some(p) => read_act_config(p)?,
                None => ActConfig::aloha(),
            };
            cfg.queries = act_queries(&cfg, queries)?;
            Ok(maq_act::audit::audit(&cfg)?)
        }
        Backbone::ClipRt => bail!("the clip-rt backbone is not built yet (CLIP-RT+ adapter issue)"),
        Backbone::OpenvlaOft => {
            let mut cfg = oft_config(config, preset)?;
            cfg.queries = oft_queries(&cfg, queries)?;
            Ok(maq_openvla_oft::audit::audit(&cfg, Some(OFT_AUDIT_LORA_RANK))?)
        }
    }
}

/// The projected memory of LoRA fine-tuning (rank `lora_rank`, bf16 base) of the audited geometry.
pub fn finetune_memory(
    backbone: Backbone,
    queries: &QueryChoice,
    config: Option<&Path>,
    preset: Option<&str>,
    lora_rank: usize,
) -> anyhow::Result<maq_openvla_oft::finetune::FinetuneMemory> {
    if !matches!(backbone, Backbone::OpenvlaOft) {
        bail!("--memory projects LoRA fine-tuning, which maq offers for openvla-oft");
    }
    let mut cfg = oft_config(config, preset)?;
    cfg.queries = oft_queries(&cfg, queries)?;
    Ok(maq_openvla_oft::finetune::finetune_memory(&cfg, lora_rank, candle_core::DType::BF16)?)
}

/// The policy directory `path` names: itself, or for a `maq train` output directory its newest checkpoint.
pub fn policy_dir(path: &Path) -> anyhow::Result<std::path::PathBuf> {
    if !path.join("config.json").is_file() {
        if let Some((_, dir)) = maq::trainer::latest_checkpoint(path)? {
            return Ok(dir);
        }
    }
    Ok(maq_act::checkpoint::resolve_dir(path))
}

/// How the command line loads an OpenVLA-OFT checkpoint in the Hugging Face layout.
#[derive(clap::Args, Clone, Debug, Default)]
pub struct OftCheckpointArgs {
    /// OpenVLA-OFT checkpoints: the dataset whose statistics un-normalize the actions (needed when
    /// dataset_statistics.json holds several)
    #[arg(long)]
    pub unnorm_key: Option<String>,
    /// OpenVLA-OFT checkpoints: the preset (libero, aloha, tiny) for what the files do not store (chunk
    /// length, cameras, ViT heads); default: recognised from the action width (7: libero, 14: aloha)
    #[arg(long)]
    pub oft_preset: Option<String>,
    /// OpenVLA-OFT checkpoints: apply lora_adapter/ on top of the shards. Released checkpoints already hold
    /// the merged weights; use this only for shards that are the base model
    #[arg(long)]
    pub apply_lora_adapter: bool,
    /// OpenVLA-OFT checkpoints: the statistics that bound actions and proprio; default: by the action width
    /// (14: min-max, as ALOHA; otherwise quantiles, q01/q99)
    #[arg(long, value_enum)]
    pub oft_normalization: Option<OftNormalizationArg>,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum OftNormalizationArg {
    /// q01/q99 (OpenVLA-OFT's BOUNDS_Q99: LIBERO)
    Quantiles,
    /// min/max (BOUNDS: ALOHA)
    MinMax,
}

impl OftCheckpointArgs {
    fn options(&self) -> anyhow::Result<HfLoadOptions> {
        Ok(HfLoadOptions {
            preset: self.oft_preset.as_deref().map(OftConfig::preset).transpose()?,
            unnorm_key: self.unnorm_key.clone(),
            apply_lora_adapter: self.apply_lora_adapter,
            normalization: self.oft_normalization.map(|n| match n {
                OftNormalizationArg::Quantiles => maq_openvla_oft::BoundsNormalization::Quantiles,
                OftNormalizationArg::MinMax => maq_openvla_oft::BoundsNormalization::MinMax,
            }),
        })
    }
}

/// Where and in which precision an OpenVLA-OFT policy runs (`maq finetune`, `maq infer`, `maq serve`).
#[derive(clap::Args, Clone, Debug)]
pub struct DeviceArgs {
    /// Device: cpu, cuda (GPU 0) or cuda:N. CUDA needs a build with `--features cuda`; OpenVLA-OFT only
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// OpenVLA-OFT: dtype of the frozen base weights and the activations through them: f32, bf16 (keeps a
    /// bf16 checkpoint as stored, half the memory) or f16. Trainable modules stay f32. Default: f32, or the
    /// dtype a fine-tuned policy was trained in
    #[arg(long, value_parser = parse_compute_dtype)]
    pub dtype: Option<ComputeDtype>,
}

fn parse_compute_dtype(s: &str) -> Result<ComputeDtype, String> {
    s.parse().map_err(|e: maq::Error| e.to_string())
}

impl DeviceArgs {
    pub fn device(&self) -> anyhow::Result<candle_core::Device> {
        maq::device_from_name(&self.device).context("--device")
    }
}

/// A policy of any adapter, as `maq infer` and `maq serve` run it.
pub enum AnyPolicy {
    Act(Box<ActPolicy>),
    Oft(Box<OftPolicy>),
}

impl AnyPolicy {
    pub fn spec(&self) -> &PolicySpec {
        match self {
            AnyPolicy::Act(p) => maq::Policy::spec(p.as_ref()),
            AnyPolicy::Oft(p) => maq::Policy::spec(p.as_ref()),
        }
    }

    pub fn queries(&self) -> &QueryConfig {
        match self {
            AnyPolicy::Act(p) => &p.config().queries,
            AnyPolicy::Oft(p) => &p.config().queries,
        }
    }

    /// The un-normalized chunk `(B, chunk, A)` and, for a routed (MAQ) policy, the gates `(B, N)`; OpenVLA-OFT
    /// camera images of another size are first brought to the towers' size.
    pub fn predict_chunk(&self, batch: &Batch) -> anyhow::Result<(Tensor, Option<Tensor>)> {
        Ok(match self {
            AnyPolicy::Act(p) => {
                let (chunk, routing) = p.predict_chunk(batch)?;
                (chunk, routing.map(|r| r.gates))
            }
            AnyPolicy::Oft(p) => {
                let batch = maq_openvla_oft::prepare_cameras(p.config(), batch.clone())?;
                let (chunk, routing) = p.predict(&batch)?;
                (chunk, routing.map(|r| r.gates))
            }
        })
    }
}

impl ChunkPolicy for AnyPolicy {
    fn inputs(&self) -> &[Feature] {
        &self.spec().inputs
    }

    fn chunk_size(&self) -> usize {
        self.spec().chunk_size
    }

    fn predict(&mut self, batch: &Batch) -> maq_eval::Result<(Tensor, Option<Tensor>)> {
        AnyPolicy::predict_chunk(self, batch).map_err(|e| maq_eval::Error::Policy(format!("{e:#}")))
    }
}

/// Loads a policy directory of any adapter: an OpenVLA-OFT checkpoint in the Hugging Face layout (see
/// `maq_openvla_oft::checkpoint`), or one `maq` saved (or a training output directory's newest checkpoint).
/// OpenVLA-OFT runs on `runtime`'s device and base dtype; ACT on the CPU in f32 only (its convolution is
/// a CPU kernel).
pub fn load_any_policy(path: &Path, oft: &OftCheckpointArgs, runtime: &DeviceArgs) -> anyhow::Result<AnyPolicy> {
    let device = &runtime.device()?;
    let downloaded;
    let path = if path.exists() {
        path
    } else {
        downloaded = hub_checkpoint(path)?;
        downloaded.as_path()
    };
    if maq_openvla_oft::is_hf_checkpoint(path) {
        let dtype = runtime.dtype.unwrap_or_default();
        let policy =
            OftPolicy::from_hf_checkpoint(path, &oft.options()?, dtype, device).with_context(|| format!("OpenVLA-OFT checkpoint {}", path.display()))?;
        return Ok(AnyPolicy::Oft(Box::new(policy)));
    }
    match policy_type(path)? {
        (kind, dir) if kind == "openvla-oft" => Ok(AnyPolicy::Oft(Box::new(OftPolicy::load_dir_with_base_dtype(&dir, device, runtime.dtype)?))),
        (kind, dir) if kind == "act" => {
            if !device.is_cpu() || runtime.dtype.is_some_and(|d| d != ComputeDtype::F32) {
                bail!("{}: ACT runs on the CPU in f32 only (drop --device/--dtype)", dir.display());
            }
            Ok(AnyPolicy::Act(Box::new(ActPolicy::load_dir(&dir, device)?)))
        }
        (other, dir) => bail!("{}: policy type '{other}' is not supported (supported: act, openvla-oft)", dir.join("config.json").display()),
    }
}

/// A path that does not exist, taken as a Hub repository id (`org/name`): downloaded with `--features hf-hub`.
fn hub_checkpoint(path: &Path) -> anyhow::Result<std::path::PathBuf> {
    let id = path.to_string_lossy();
    #[cfg(feature = "hf-hub")]
    {
        eprintln!("{id}: not a local path, downloading it from the Hugging Face Hub into its cache");
        Ok(maq_openvla_oft::checkpoint::download_checkpoint(&id)?)
    }
    #[cfg(not(feature = "hf-hub"))]
    bail!("{id}: no such file or directory (Hub repository ids download only in a build with `--features hf-hub`)")
}

/// The `type` in a policy directory's `config.json` (`act` when absent, as in LeRobot's older layouts), and
/// the directory itself.
pub fn policy_type(path: &Path) -> anyhow::Result<(String, std::path::PathBuf)> {
    let dir = policy_dir(path)?;
    let config = dir.join("config.json");
    let text = std::fs::read_to_string(&config).with_context(|| format!("{}: cannot read the policy config", config.display()))?;
    let value: serde_json::Value = serde_json::from_str(&text).with_context(|| format!("{}: invalid JSON", config.display()))?;
    Ok((value.get("type").and_then(|t| t.as_str()).unwrap_or("act").to_string(), dir))
}

/// Loads a policy directory (or a training output directory's newest checkpoint), choosing the adapter
/// from `config.json`'s `type`.
pub fn load_policy(path: &Path, device: &candle_core::Device) -> anyhow::Result<ActPolicy> {
    match policy_type(path)? {
        (kind, dir) if kind == "act" => Ok(ActPolicy::load_dir(&dir, device)?),
        (other, dir) => bail!("{}: policy type '{other}' is not supported here (supported: act)", dir.join("config.json").display()),
    }
}
