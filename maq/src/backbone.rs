//! The `Backbone` contract: what an adapter crate exports once (a unit struct, e.g. `maq_act::Act`) so that
//! the command line — train, fine-tune, evaluate, serve, infer, audit, demo — is written once over every
//! backbone, and a new backbone is one crate plus one registry line.
//!
//! The command asks a backbone for three things: an audit of a model it describes ([`ModelRequest`]), a
//! policy to train on a dataset ([`TrainRequest`]), and a policy loaded from a checkpoint directory
//! ([`LoadRequest`]). Everything backbone-specific — its configs and presets, which action queries it
//! takes and their defaults, its normalization, its checkpoint layouts, LoRA targets, devices — stays
//! behind this trait. Options only one backbone has (OpenVLA-OFT's `--unnorm-key`, ...) are declared as
//! [`BackboneOption`]s: the command adds them to its arguments and hands their values back as
//! [`BackboneOptions`].

use std::collections::{BTreeMap, HashMap};
use std::fmt;
use std::path::Path;
use std::str::FromStr;

use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::params::{Audit, FinetuneMemory};
use crate::policy::{Feature, Policy};
use crate::query::{MixtureConfig, QueryConfig};
use crate::router::RouterConfig;
use crate::{ComputeDtype, Error, Result};

/// A named geometry of a backbone (`libero`, `tiny`, ...).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Preset {
    pub name: &'static str,
    pub description: &'static str,
}

/// Which kind of action query a policy decodes its chunk from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum QueryKind {
    /// One learned K×D embedding (ACT's).
    Fixed,
    /// K placeholder tokens (decoder-only VLAs: zeros, or one learned pad repeated).
    Placeholder,
    /// A Mixture of Action Queries.
    Maq,
}

impl QueryKind {
    pub const ALL: [QueryKind; 3] = [QueryKind::Fixed, QueryKind::Placeholder, QueryKind::Maq];

    pub fn name(self) -> &'static str {
        match self {
            QueryKind::Fixed => "fixed",
            QueryKind::Placeholder => "placeholder",
            QueryKind::Maq => "maq",
        }
    }
}

/// Which router a mixture uses (paper §3.3).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RouterKind {
    /// Perceiver-style latent pooling (MAQ-ACT).
    Latent,
    /// Flatten the context tokens, then linear (CLIP-RT+).
    Token,
    /// Mean per modality, then linear (OpenVLA-OFT).
    Mean,
}

impl RouterKind {
    pub const ALL: [RouterKind; 3] = [RouterKind::Latent, RouterKind::Token, RouterKind::Mean];

    pub fn name(self) -> &'static str {
        match self {
            RouterKind::Latent => "latent",
            RouterKind::Token => "token",
            RouterKind::Mean => "mean",
        }
    }
}

macro_rules! named_enum_text {
    ($ty:ty, $what:literal) => {
        impl fmt::Display for $ty {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str(self.name())
            }
        }

        impl FromStr for $ty {
            type Err = Error;

            fn from_str(s: &str) -> Result<Self> {
                Self::ALL.into_iter().find(|k| k.name() == s).ok_or_else(|| {
                    let names: Vec<&str> = Self::ALL.iter().map(|k| k.name()).collect();
                    Error::Config(format!("unknown {} '{s}' (one of {})", $what, names.join(", ")))
                })
            }
        }
    };
}

named_enum_text!(QueryKind, "query kind");
named_enum_text!(RouterKind, "router");

/// The action queries a backbone accepts, and what it uses when the command does not say.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct QueryDefaults {
    /// The backbone's own provider (ACT: fixed; the VLAs: placeholder).
    pub default: QueryKind,
    pub accepted: &'static [QueryKind],
    /// N of a mixture (paper: ACT 8, CLIP-RT+ 16, OpenVLA-OFT 10).
    pub num_queries: usize,
    pub router: RouterKind,
}

/// The query provider asked for on the command line; unset fields take the backbone's defaults.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct QueryChoice {
    pub kind: Option<QueryKind>,
    pub num_queries: Option<usize>,
    pub router: Option<RouterKind>,
}

impl QueryChoice {
    pub fn maq(num_queries: usize, router: Option<RouterKind>) -> Self {
        Self { kind: Some(QueryKind::Maq), num_queries: Some(num_queries), router }
    }

    /// The kind this choice asks of a backbone with `defaults`, checked against what it accepts; N and the
    /// router only go with a mixture.
    pub fn kind_for(&self, backbone: &str, defaults: &QueryDefaults) -> Result<QueryKind> {
        let kind = self.kind.unwrap_or(defaults.default);
        if !defaults.accepted.contains(&kind) {
            let accepted: Vec<&str> = defaults.accepted.iter().map(|k| k.name()).collect();
            return Err(Error::Config(format!("{backbone} takes --queries {} (not {kind})", accepted.join(" or "))));
        }
        if kind != QueryKind::Maq && (self.num_queries.is_some() || self.router.is_some()) {
            return Err(Error::Config("--num-queries and --router only apply with --queries maq".into()));
        }
        Ok(kind)
    }

    /// The provider config for a backbone: `own` is its non-routing provider of a kind (fixed or placeholder),
    /// `router` a router of a kind sized for its context tokens.
    pub fn resolve(
        &self,
        backbone: &str,
        defaults: &QueryDefaults,
        own: impl Fn(QueryKind) -> QueryConfig,
        router: impl Fn(RouterKind) -> Result<RouterConfig>,
    ) -> Result<QueryConfig> {
        match self.kind_for(backbone, defaults)? {
            QueryKind::Maq => {
                let n = self.num_queries.unwrap_or(defaults.num_queries);
                let cfg = QueryConfig::Mixture(MixtureConfig::new(n, router(self.router.unwrap_or(defaults.router))?));
                cfg.validate()?;
                Ok(cfg)
            }
            kind => Ok(own(kind)),
        }
    }
}

/// How a backbone-specific option is written on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OptionKind {
    /// `--name` alone.
    Flag,
    /// `--name VALUE`.
    Value { value_name: &'static str },
    /// `--name VALUE` with one of these values.
    Choice { value_name: &'static str, values: &'static [&'static str] },
}

/// An option only some backbones have, e.g. OpenVLA-OFT's `--unnorm-key`; the command adds it to every
/// subcommand that builds or loads a policy and passes its value back in [`BackboneOptions`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BackboneOption {
    /// The long flag without dashes (`unnorm-key`).
    pub name: &'static str,
    pub help: &'static str,
    pub kind: OptionKind,
}

/// The values of the backbone options given on the command line (flags as `"true"`).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct BackboneOptions {
    values: BTreeMap<String, String>,
}

impl BackboneOptions {
    pub fn set(&mut self, name: impl Into<String>, value: impl Into<String>) {
        self.values.insert(name.into(), value.into());
    }

    pub fn value(&self, name: &str) -> Option<&str> {
        self.values.get(name).map(String::as_str)
    }

    pub fn flag(&self, name: &str) -> bool {
        self.values.contains_key(name)
    }

    /// The names given.
    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.values.keys().map(String::as_str)
    }

    pub fn is_empty(&self) -> bool {
        self.values.is_empty()
    }
}

/// Where and in which precision a policy runs. `dtype` is the dtype of frozen weights and the
/// activations through them (trainable modules stay f32); `None`: the backbone's default, or what a
/// saved policy was trained in.
#[derive(Debug, Clone)]
pub struct Runtime {
    pub device: Device,
    pub dtype: Option<ComputeDtype>,
}

impl Default for Runtime {
    fn default() -> Self {
        Self { device: Device::Cpu, dtype: None }
    }
}

impl Runtime {
    pub fn cpu() -> Self {
        Self::default()
    }

    /// Whether this is the host in f32 (what backbones with only CPU kernels run on).
    pub fn is_cpu_f32(&self) -> bool {
        self.device.is_cpu() && self.dtype.is_none_or(|d| d == ComputeDtype::F32)
    }
}

/// The model the command describes: a config file or a checkpoint directory whose geometry to use, or a
/// preset, and the action queries.
#[derive(Debug, Clone, Copy)]
pub struct ModelRequest<'a> {
    /// A config file (JSON) or a checkpoint directory.
    pub config: Option<&'a Path>,
    pub preset: Option<&'a str>,
    pub queries: QueryChoice,
    /// Actions per chunk, instead of the config's.
    pub chunk_size: Option<usize>,
    pub options: &'a BackboneOptions,
}

/// No backbone options.
pub static NO_OPTIONS: BackboneOptions = BackboneOptions { values: BTreeMap::new() };

impl Default for ModelRequest<'_> {
    fn default() -> Self {
        Self { config: None, preset: None, queries: QueryChoice::default(), chunk_size: None, options: &NO_OPTIONS }
    }
}

/// LoRA on the layers a backbone declares ([`Backbone::lora_targets`]), PEFT's `r`, `lora_alpha`, `lora_dropout`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoraRequest {
    pub rank: usize,
    pub alpha: f64,
    pub dropout: f32,
}

/// A dataset as a backbone sees it when it builds a policy: its features and their statistics.
#[derive(Debug, Clone, Copy)]
pub struct DatasetSummary<'a> {
    /// Where it came from, for messages.
    pub name: &'a str,
    pub features: &'a [Feature],
    /// Flat `<feature>.<stat>` tensors (`mean`, `std`, `min`, `max`, `q01`, `q99`), as [`crate::Normalizer`] takes them.
    pub stats: &'a HashMap<String, Tensor>,
}

/// A policy to train: the model, the dataset it learns from, and how.
#[derive(Debug, Clone, Copy)]
pub struct TrainRequest<'a> {
    pub model: ModelRequest<'a>,
    pub dataset: DatasetSummary<'a>,
    /// A checkpoint whose weights training starts from (fine-tuning); `None`: freshly initialized.
    pub init: Option<&'a Path>,
    /// Train LoRA adapters on a frozen base instead of every weight.
    pub lora: Option<LoraRequest>,
    /// Steps of the run (the router temperature anneals over them); `None`: the backbone's recipe's.
    pub steps: Option<usize>,
    pub seed: u64,
    pub runtime: &'a Runtime,
}

/// How a checkpoint is loaded.
#[derive(Debug, Clone, Copy)]
pub struct LoadRequest<'a> {
    pub runtime: &'a Runtime,
    pub options: &'a BackboneOptions,
}

/// What every adapter crate exports once. See the module doc; `maq_cli::run(&[&Act, &OpenVlaOft, ...])`
/// is the registry.
pub trait Backbone: Send + Sync {
    /// The name on the command line and the `type` in the configs of the policies it saves (`act`).
    fn name(&self) -> &'static str;

    /// One line for `--help`.
    fn description(&self) -> &'static str;

    /// Its named geometries; the first is the default.
    fn presets(&self) -> &'static [Preset];

    /// The preset sized for the built-in simulator on a CPU (`maq demo`'s default).
    fn sim_preset(&self) -> &'static str;

    /// Which action queries it takes and their defaults.
    fn queries(&self) -> QueryDefaults;

    /// The normalization it applies by default, by feature kind (`VISUAL`, `STATE`, `ENV`, `ACTION`),
    /// as LeRobot's `normalization_mapping`; kinds not listed pass through.
    fn normalization(&self) -> BTreeMap<String, crate::NormMode>;

    /// The options of its own.
    fn options(&self) -> &'static [BackboneOption] {
        &[]
    }

    /// Which layers LoRA adapts (a sentence for `--help`); `None`: LoRA is not offered.
    fn lora_targets(&self) -> Option<&'static str> {
        None
    }

    /// Whether its LoRA fine-tuned policies fold their adapters into the base ([`crate::Policy::write_merged`],
    /// `--merge`); asked before training, so that a run does not fail at its end.
    fn merges_lora(&self) -> bool {
        false
    }

    /// Whether it runs on `runtime` (device and dtype); the default is the host in f32.
    fn check_runtime(&self, runtime: &Runtime) -> Result<()> {
        if runtime.is_cpu_f32() {
            Ok(())
        } else {
            Err(Error::Config(format!("{} runs on the CPU in f32 only (drop --device/--dtype)", self.name())))
        }
    }

    /// Whether `dir` is a checkpoint in a layout of its own that has no `config.json` `type` naming this
    /// backbone (a Hugging Face or LeRobot layout, an OpenCLIP directory, ...).
    fn recognizes(&self, dir: &Path) -> bool;

    /// The files of a checkpoint repository on a model hub (glob patterns), for downloads.
    fn hub_files(&self) -> &'static [&'static str] {
        &[]
    }

    /// Loads a checkpoint: one this backbone's policies saved (`type` = [`Backbone::name`]) or one it
    /// [`recognizes`](Backbone::recognizes).
    fn load(&self, dir: &Path, request: &LoadRequest) -> Result<Box<dyn Policy>>;

    /// Counts the parameters of the model `request` describes, by component, without allocating them.
    fn audit(&self, request: &ModelRequest) -> Result<Audit>;

    /// The projected memory of LoRA fine-tuning at `rank` with the base in `base_dtype`.
    fn finetune_memory(&self, request: &ModelRequest, rank: usize, base_dtype: ComputeDtype) -> Result<FinetuneMemory> {
        let _ = (request, rank, base_dtype);
        Err(Error::Config(format!("{} offers no LoRA fine-tuning to project the memory of", self.name())))
    }

    /// A policy ready to train on the request's dataset.
    fn build(&self, request: &TrainRequest) -> Result<Box<dyn Policy>>;
}

impl fmt::Debug for dyn Backbone {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "Backbone({})", self.name())
    }
}

/// The preset a request names, or the backbone's default (its first), checked against its presets.
pub fn preset_name(backbone: &dyn Backbone, preset: Option<&str>) -> Result<&'static str> {
    let presets = backbone.presets();
    let found = match preset {
        None => presets.first(),
        Some(name) => presets.iter().find(|p| p.name == name),
    };
    found.map(|p| p.name).ok_or_else(|| {
        let names: Vec<&str> = presets.iter().map(|p| p.name).collect();
        Error::Config(format!("unknown preset '{}' for {} (presets: {})", preset.unwrap_or(""), backbone.name(), names.join(", ")))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    const DEFAULTS: QueryDefaults = QueryDefaults {
        default: QueryKind::Fixed,
        accepted: &[QueryKind::Fixed, QueryKind::Maq],
        num_queries: 8,
        router: RouterKind::Latent,
    };

    fn router(kind: RouterKind) -> Result<RouterConfig> {
        Ok(match kind {
            RouterKind::Token => RouterConfig::TokenPreserving { num_tokens: 3, hidden_dim: None },
            RouterKind::Mean => RouterConfig::MeanPooling { pools: vec![vec!["x".into()]], hidden_dim: None },
            RouterKind::Latent => RouterConfig::latent_pooling_for_width(16),
        })
    }

    #[test]
    fn choices_resolve_against_defaults() {
        let resolve = |c: QueryChoice| c.resolve("act", &DEFAULTS, |_| QueryConfig::Fixed, router);
        assert_eq!(resolve(QueryChoice::default()).unwrap(), QueryConfig::Fixed);
        let QueryConfig::Mixture(m) = resolve(QueryChoice { kind: Some(QueryKind::Maq), ..Default::default() }).unwrap() else {
            panic!("a mixture")
        };
        assert_eq!((m.num_queries, m.router.kind()), (8, RouterKind::Latent));
        let QueryConfig::Mixture(m) = resolve(QueryChoice::maq(4, Some(RouterKind::Token))).unwrap() else { panic!("a mixture") };
        assert_eq!((m.num_queries, m.router.kind()), (4, RouterKind::Token));
        let err = resolve(QueryChoice { kind: Some(QueryKind::Placeholder), ..Default::default() }).unwrap_err().to_string();
        assert!(err.contains("fixed or maq") && err.contains("placeholder"), "{err}");
        let err = resolve(QueryChoice { num_queries: Some(4), ..Default::default() }).unwrap_err().to_string();
        assert!(err.contains("--queries maq"), "{err}");
        assert!(resolve(QueryChoice::maq(0, None)).is_err(), "N = 0 is refused");
    }

    #[test]
    fn kinds_parse_only_their_names() {
        assert_eq!("token".parse::<RouterKind>().unwrap(), RouterKind::Token);
        assert_eq!("maq".parse::<QueryKind>().unwrap(), QueryKind::Maq);
        let err = "tokn".parse::<RouterKind>().unwrap_err().to_string();
        assert!(err.contains("latent, token, mean"), "a typo is an error, never another router: {err}");
    }
}
