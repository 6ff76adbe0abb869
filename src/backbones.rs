//! The one place that maps a backbone name to its adapter.

use std::path::Path;

use anyhow::{bail, Context};
use clap::ValueEnum;
use maq::{Audit, MixtureConfig, QueryConfig, RouterConfig};
use maq_act::{ActConfig, ActPolicy};
use maq_openvla_oft::OftConfig;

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

/// OpenVLA-OFT's geometry from a JSON config file or a preset (default: LIBERO).
fn oft_config(config: Option<&Path>, preset: Option<&str>) -> anyhow::Result<OftConfig> {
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

/// Loads an OpenVLA-OFT policy directory (trained or LoRA fine-tuned), or a run's newest checkpoint.
pub fn load_oft_policy(path: &Path, device: &candle_core::Device) -> anyhow::Result<maq_openvla_oft::OftPolicy> {
    let (_, dir) = policy_type(path)?;
    Ok(maq_openvla_oft::OftPolicy::load_dir(&dir, device)?)
}
