//! ACT as a [`maq::Backbone`]: LeRobot's configs and presets, its fixed query or a Mixture of Action Queries
//! (MAQ-ACT: N = 8, latent pooling router), LeRobot policy directories (and `maq`'s own, which keep that
//! layout), on the CPU in f32 or on a GPU (`--features cuda`) in f32 or with a bf16/f16 ResNet18.

use std::collections::BTreeMap;
use std::path::Path;

use candle_core::DType;
use maq::{
    Backbone, ComputeDtype, FeatureKind, LoadRequest, ModelRequest, NormMode, Normalizer, Policy, Preset, QueryChoice, QueryConfig,
    QueryDefaults, QueryKind, RouterConfig, RouterKind, Runtime, TrainRequest,
};

use crate::config::ActConfig;
use crate::policy::ActPolicy;
use crate::{checkpoint, Error, Result};

/// The ACT backbone (the registry's `&maq_act::Act`).
#[derive(Debug, Clone, Copy, Default)]
pub struct Act;

const PRESETS: &[Preset] = &[
    Preset {
        name: "aloha",
        description: "LeRobot's ACT defaults (ResNet18, width 512, chunk 100) with ALOHA's 14-d state and action and one 480×640 top camera; training takes the features from the dataset",
    },
    Preset {
        name: "sim",
        description: "a CPU-sized ACT for the built-in simulator (configs/act_builtin_sim.json: width 64, 2 encoder layers, chunk 20)",
    },
];

/// The built-in simulator's ACT (configs/act_builtin_sim.json): LeRobot's architecture at a CPU-sized
/// width, every input standardized, and a learning rate suited to a few thousand steps.
const SIM_CONFIG: &str = include_str!("../../../configs/act_builtin_sim.json");

impl Act {
    /// The config `request` describes: a config file (LeRobot's field names) or a policy directory
    /// holding one, else the preset; its queries as asked for.
    pub fn config(request: &ModelRequest) -> Result<ActConfig> {
        with_queries(base_config(request)?, request)
    }
}

/// The architecture `request` names (a file, a policy directory or a preset) with its chunk size, not yet
/// validated: training first takes the features from the dataset.
fn base_config(request: &ModelRequest) -> Result<ActConfig> {
    let mut cfg = match (request.config, request.preset) {
        (Some(_), Some(_)) => return Err(Error::Config("give either --config or --preset, not both".into())),
        (Some(path), None) => read_config(path)?,
        (None, preset) => match maq::preset_name(&Act, preset)? {
            "sim" => sim_config()?,
            _ => ActConfig::aloha(),
        },
    };
    if let Some(k) = request.chunk_size {
        cfg.chunk_size = k;
        cfg.n_action_steps = cfg.n_action_steps.min(k);
    }
    Ok(cfg)
}

/// The `sim` preset with the built-in simulator's features: the arms' 8-d state, the 8-d object state
/// and 8-d actions.
fn sim_config() -> Result<ActConfig> {
    let mut cfg: ActConfig = serde_json::from_str(SIM_CONFIG).map_err(|e| Error::Config(format!("configs/act_builtin_sim.json: {e}")))?;
    let features =
        [("observation.state", FeatureKind::State), ("observation.environment_state", FeatureKind::Env), ("action", FeatureKind::Action)]
            .map(|(name, kind)| maq::Feature { name: name.into(), kind, shape: vec![8] });
    cfg.set_features(&features);
    Ok(cfg)
}

/// `cfg` with the queries `request` asks for; none asked for: the config's own (ACT's fixed query, or
/// what a saved MAQ-ACT policy has).
fn with_queries(mut cfg: ActConfig, request: &ModelRequest) -> Result<ActConfig> {
    if request.queries != QueryChoice::default() {
        cfg.validate()?; // the routers' sizes read the features
        cfg.queries = queries(&cfg, request)?;
    }
    cfg.validate()?;
    Ok(cfg)
}

/// Reads an ACT config from a LeRobot/maq `config.json` or a checkpoint directory holding one.
fn read_config(path: &Path) -> Result<ActConfig> {
    let file = if path.is_dir() { checkpoint::resolve_dir(path).join(checkpoint::CONFIG_FILE) } else { path.to_path_buf() };
    let text = std::fs::read_to_string(&file).map_err(|e| maq::Error::io(&file, e))?;
    serde_json::from_str(&text).map_err(|e| Error::Checkpoint { path: file, message: format!("not an ACT config: {e}") })
}

/// The query provider `request` asks for, sized for `cfg` (a validated config).
fn queries(cfg: &ActConfig, request: &ModelRequest) -> Result<QueryConfig> {
    let router = |kind| {
        Ok(match kind {
            RouterKind::Latent => RouterConfig::latent_pooling_for_width(cfg.dim_model),
            // ACT's context is its whole encoder memory: the latent, state/env tokens and every camera token.
            RouterKind::Token => RouterConfig::TokenPreserving { num_tokens: cfg.n_1d_tokens() + camera_tokens(cfg), hidden_dim: None },
            RouterKind::Mean => RouterConfig::MeanPooling { pools: vec![vec!["encoder".into()]], hidden_dim: None },
        })
    };
    Ok(request.queries.resolve("act", &Act.queries(), |_| QueryConfig::Fixed, router)?)
}

/// Encoder tokens of the cameras: ResNet18's layer4 map (stride 32) of each.
fn camera_tokens(cfg: &ActConfig) -> usize {
    cfg.image_features().iter().map(|(_, f)| f.shape[1].div_ceil(32) * f.shape[2].div_ceil(32)).sum()
}

impl Backbone for Act {
    fn name(&self) -> &'static str {
        "act"
    }

    fn description(&self) -> &'static str {
        "Action Chunking Transformer (LeRobot's layout; MAQ-ACT with --queries maq)"
    }

    fn presets(&self) -> &'static [Preset] {
        PRESETS
    }

    fn sim_preset(&self) -> &'static str {
        "sim"
    }

    fn queries(&self) -> QueryDefaults {
        QueryDefaults {
            default: QueryKind::Fixed,
            accepted: &[QueryKind::Fixed, QueryKind::Maq],
            num_queries: 8,
            router: RouterKind::Latent,
        }
    }

    /// LeRobot's ACT default: images, state and actions standardized; environment state as is.
    fn normalization(&self) -> BTreeMap<String, NormMode> {
        [("VISUAL", NormMode::MeanStd), ("STATE", NormMode::MeanStd), ("ACTION", NormMode::MeanStd)]
            .into_iter()
            .map(|(k, v)| (k.to_string(), v))
            .collect()
    }

    /// LeRobot policy directories from before processor files carried a `type` (a `config.json` with
    /// ACT's fields), also as `pretrained_model/` inside a LeRobot training checkpoint.
    fn recognizes(&self, dir: &Path) -> bool {
        let file = checkpoint::resolve_dir(dir).join(checkpoint::CONFIG_FILE);
        let Ok(text) = std::fs::read_to_string(file) else { return false };
        serde_json::from_str::<serde_json::Value>(&text).ok().is_some_and(|v| v.get("dim_model").is_some() && v.get("chunk_size").is_some())
    }

    /// Any device in f32; on a GPU also bf16 or f16 for the ResNet18. The CPU is f32 only: its fast kernels
    /// are f32, and candle's CPU convolution has no bf16.
    fn check_runtime(&self, runtime: &Runtime) -> maq::Result<()> {
        match runtime.dtype.unwrap_or_default() {
            ComputeDtype::F32 => Ok(()),
            _ if !runtime.device.is_cpu() => Ok(()),
            dtype => Err(maq::Error::Config(format!(
                "ACT computes in f32 on the CPU (drop --dtype {dtype}); a bf16 or f16 backbone needs --device cuda"
            ))),
        }
    }

    fn load(&self, dir: &Path, request: &LoadRequest) -> maq::Result<Box<dyn Policy>> {
        self.check_runtime(request.runtime)?;
        Ok(Box::new(ActPolicy::load_dir(dir, &request.runtime.device)?.with_backbone_dtype(backbone_dtype(request.runtime))))
    }

    fn audit(&self, request: &ModelRequest) -> maq::Result<maq::Audit> {
        let cfg = base_config(request)?;
        // A training config (configs/*.json) leaves the features to the dataset: there is no model to count.
        if let (Some(path), true) = (request.config, cfg.input_features.is_empty()) {
            return Err(maq::Error::Config(format!(
                "{}: names no input features (a training config: training takes them from the dataset); audit a \
                 checkpoint or a `maq train` output directory, or a --preset",
                path.display()
            )));
        }
        Ok(crate::audit::audit(&with_queries(cfg, request)?)?)
    }

    fn build(&self, request: &TrainRequest) -> maq::Result<Box<dyn Policy>> {
        self.check_runtime(request.runtime)?;
        if request.lora.is_some() {
            return Err(maq::Error::Config("ACT has no LoRA targets: train it in full (drop --lora)".into()));
        }
        // A checkpoint to start from is also the model's config: then a preset has nothing to say.
        if let (Some(init), None, Some(preset)) = (request.init, request.model.config, request.model.preset) {
            return Err(maq::Error::Config(format!(
                "--preset {preset} with --checkpoint {}: the model is the checkpoint's (its config.json); drop --preset",
                init.display()
            )));
        }
        let model = ModelRequest { config: request.model.config.or(request.init), ..request.model };
        let mut cfg = base_config(&model)?;
        cfg.set_features(request.dataset.features);
        let mut cfg = with_queries(cfg, &model)?;
        cfg.queries = cfg.queries.anneal_over(request.steps.unwrap_or(crate::policy::RECIPE_STEPS));
        if let (Some(weights), false) = (&cfg.pretrained_backbone_weights, cfg.image_features().is_empty()) {
            eprintln!(
                "warning: the config names pretrained backbone weights ({weights}), which maq does not download: the \
                 ResNet18 starts from random weights (set \"pretrained_backbone_weights\": null to say so)"
            );
        }
        let norm_map = match cfg.extra.get("normalization_mapping") {
            Some(v) => serde_json::from_value(v.clone()).map_err(|e| Error::Config(format!("normalization_mapping in the config: {e}")))?,
            None => self.normalization(),
        };
        let normalizer = Normalizer::new(1e-8, norm_map, &checkpoint::normalized_features(&cfg), request.dataset.stats)?;
        let policy =
            ActPolicy::new(cfg, normalizer, request.seed, &request.runtime.device)?.with_backbone_dtype(backbone_dtype(request.runtime));
        if let Some(init) = request.init {
            start_from(&policy, init)?;
        }
        Ok(Box::new(policy))
    }
}

/// The ResNet18's compute dtype `--dtype` asks for (f32 by default).
fn backbone_dtype(runtime: &Runtime) -> DType {
    runtime.dtype.unwrap_or_default().dtype()
}

/// Fine-tuning: every tensor of `policy` takes the value the checkpoint at `dir` holds under its name,
/// except the action queries when the checkpoint's are of another kind (MAQ-ACT from an ACT checkpoint, or
/// back): this model's start fresh and the checkpoint's are not used, which a note on stderr says. Any
/// other missing, extra or mis-shaped tensor is an error, as is a NaN or infinite one.
fn start_from(policy: &ActPolicy, dir: &Path) -> Result<()> {
    let dir = checkpoint::resolve_dir(dir);
    let weights = checkpoint::read_weights(&dir, &candle_core::Device::Cpu)?;
    let file = dir.join(checkpoint::MODEL_FILE);
    maq::weights::check_finite(&file, &weights)?;
    let query_prefix = crate::model::query_prefix(policy.config());
    let data = policy.varmap().data().lock().expect("varmap lock");
    let (mut missing, mut fresh): (Vec<&str>, Vec<&str>) = (Vec::new(), Vec::new());
    for (name, var) in data.iter() {
        match weights.get(&format!("model.{name}")) {
            Some(t) if t.dims() == var.dims() => maq::params::set_var(var, &t.to_dtype(DType::F32)?.to_device(var.device())?)?,
            Some(t) => {
                return Err(Error::Checkpoint {
                    path: file,
                    message: format!("'{name}' has shape {:?}, this model's is {:?}", t.dims(), var.dims()),
                })
            }
            None if maq::params::is_under(name, query_prefix) => fresh.push(name),
            None => missing.push(name),
        }
    }
    missing.sort_unstable();
    if !missing.is_empty() {
        let why = misfit_cause(&missing, "the checkpoint's policy reads no camera, while this dataset has one");
        let message = format!("lacks {} of this model's tensors, e.g. '{}', to start from ({why})", missing.len(), missing[0]);
        return Err(Error::Checkpoint { path: file, message });
    }
    // The checkpoint's tensors this model has no place for: its own queries (said), or another architecture.
    let mut unused: Vec<&str> = weights
        .keys()
        .filter(|k| !checkpoint::is_auxiliary_key(k))
        .map(|k| k.strip_prefix("model.").unwrap_or(k))
        .filter(|name| !data.contains_key(*name))
        .collect();
    unused.sort_unstable();
    let (dropped, extra): (Vec<&str>, Vec<&str>) = unused.into_iter().partition(|name| crate::model::is_query_tensor(name));
    if !extra.is_empty() {
        let why = misfit_cause(&extra, "the checkpoint's policy reads a camera this dataset does not have");
        let message = format!("holds {} tensors this model has no place for, e.g. 'model.{}' ({why})", extra.len(), extra[0]);
        return Err(Error::Checkpoint { path: file, message });
    }
    if !dropped.is_empty() || !fresh.is_empty() {
        fresh.sort_unstable();
        eprintln!(
            "note: {}: the checkpoint's action queries are of another kind than this run's, so its {} query tensor(s) \
             ({}) are not used and this model's {} ({}) start fresh",
            file.display(),
            dropped.len(),
            summarize(&dropped),
            fresh.len(),
            summarize(&fresh),
        );
    }
    Ok(())
}

/// Why a checkpoint's tensors and this model's differ by `names`: the cameras' ResNet18 (a camera on one
/// side only, `camera_cause`) when they are its, else another architecture.
fn misfit_cause(names: &[&str], camera_cause: &str) -> String {
    match names.iter().any(|n| n.starts_with("backbone.")) {
        true => format!("the cameras' ResNet18: {camera_cause}"),
        false => "another architecture?".into(),
    }
}

/// The first few of `names`, then how many more.
fn summarize(names: &[&str]) -> String {
    match names.len() {
        0 => "none".into(),
        n if n <= 3 => names.join(", "),
        n => format!("{}, ... {} more", names[..2].join(", "), n - 2),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use maq::RouterKind;

    #[test]
    fn the_cpu_runs_f32_only() {
        assert!(Act.check_runtime(&Runtime::cpu()).is_ok());
        assert!(Act.check_runtime(&Runtime { dtype: Some(ComputeDtype::F32), ..Runtime::cpu() }).is_ok());
        let err = Act.check_runtime(&Runtime { dtype: Some(ComputeDtype::Bf16), ..Runtime::cpu() }).unwrap_err().to_string();
        assert!(err.contains("--dtype bf16") && err.contains("--device cuda"), "{err}");
    }

    #[test]
    fn presets_and_query_choices() {
        let sim = Act::config(&ModelRequest { preset: Some("sim"), ..Default::default() }).unwrap();
        assert_eq!((sim.dim_model, sim.chunk_size), (64, 20));
        let err = Act::config(&ModelRequest { preset: Some("tiny"), ..Default::default() }).unwrap_err().to_string();
        assert!(err.contains("aloha, sim"), "{err}");
        let maq = Act::config(&ModelRequest { queries: QueryChoice::maq(4, Some(RouterKind::Token)), ..Default::default() }).unwrap();
        let QueryConfig::Mixture(m) = &maq.queries else { panic!("a mixture") };
        // ALOHA: latent + state + 15 × 20 camera tokens.
        assert_eq!(m.router, RouterConfig::TokenPreserving { num_tokens: 2 + 300, hidden_dim: None });
        let err = Act::config(&ModelRequest {
            queries: QueryChoice { kind: Some(QueryKind::Placeholder), ..Default::default() },
            ..Default::default()
        })
        .unwrap_err()
        .to_string();
        assert!(err.contains("fixed or maq"), "{err}");
    }
}
