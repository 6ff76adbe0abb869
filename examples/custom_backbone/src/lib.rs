//! `tiny-mlp`: a backbone written outside maq's own adapters, to show what a new backbone takes — this one
//! file implementing `maq::Policy` and `maq::Backbone`, and a main.rs of a few lines that hands it to the
//! command (`maq_cli::main`). Everything else — train, fine-tune, eval, serve, infer, audit, demo — comes
//! from the command.
//!
//! The model: the normalized state (and environment state) → a linear encoder → one context token; the
//! action queries (`(K, D)`: its own fixed embedding, or a Mixture of Action Queries routed on the token)
//! plus the token → tanh → a linear head → the normalized chunk `(B, K, A)`.

use std::collections::BTreeMap;
use std::path::Path;

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{VarBuilder, VarMap};
use maq::train::{masked_l1_loss, L1Reduction};
use maq::{
    Backbone, Batch, Feature, FeatureKind, LoadRequest, Mode, ModelRequest, NormMode, Normalizer, ParamCount, Policy, PolicyOutput,
    PolicySpec, Preset, QueryConfig, QueryContext, QueryDefaults, QueryKind, QueryProvider, RouterConfig, RouterKind, TrainRequest,
    TrainableGroup, ACTION_IS_PAD_KEY, ACTION_KEY,
};
use serde::{Deserialize, Serialize};

/// The backbone: one line in a registry (`&custom_backbone::TinyMlp`).
pub struct TinyMlp;

const NAME: &str = "tiny-mlp";
/// Steps of its training recipe.
const RECIPE_STEPS: usize = 2_000;
const PRESETS: &[Preset] = &[Preset { name: "small", description: "width 32, chunks of 10 actions" }];

/// What `config.json` of a saved policy holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TinyMlpConfig {
    /// `tiny-mlp`: how the command knows which backbone loads the directory.
    #[serde(rename = "type")]
    pub kind: String,
    /// The state inputs it reads (STATE and ENV features), in order.
    pub inputs: Vec<Feature>,
    pub action_dim: usize,
    pub chunk_size: usize,
    pub width: usize,
    pub queries: QueryConfig,
}

impl TinyMlpConfig {
    fn small() -> Self {
        Self { kind: NAME.into(), inputs: Vec::new(), action_dim: 0, chunk_size: 10, width: 32, queries: QueryConfig::Fixed }
    }

    fn spec(&self) -> PolicySpec {
        PolicySpec { backbone: NAME.into(), inputs: self.inputs.clone(), action_dim: self.action_dim, chunk_size: self.chunk_size }
    }

    fn features(&self) -> Vec<Feature> {
        let action = Feature { name: ACTION_KEY.into(), kind: FeatureKind::Action, shape: vec![self.action_dim] };
        self.inputs.iter().cloned().chain([action]).collect()
    }

    fn input_dim(&self) -> usize {
        self.inputs.iter().map(|f| f.shape.iter().product::<usize>()).sum()
    }

    fn validate(&self) -> maq::Result<()> {
        if self.inputs.is_empty() || self.action_dim == 0 || self.chunk_size == 0 || self.width == 0 {
            return Err(maq::Error::Config(format!("{NAME} needs a state input, actions, chunk_size > 0 and width > 0 ({self:?})")));
        }
        self.queries.validate()
    }
}

pub struct TinyMlpPolicy {
    cfg: TinyMlpConfig,
    spec: PolicySpec,
    encoder: maq::nn::Linear,
    queries: Box<dyn QueryProvider>,
    head: maq::nn::Linear,
    normalizer: Normalizer,
    varmap: VarMap,
    device: Device,
}

const MODEL_FILE: &str = "model.safetensors";
const STATS_FILE: &str = "normalizer.safetensors";
const CONFIG_FILE: &str = "config.json";

impl TinyMlpPolicy {
    fn build(cfg: TinyMlpConfig, normalizer: Normalizer, varmap: VarMap, vb: VarBuilder) -> maq::Result<Self> {
        cfg.validate()?;
        Ok(Self {
            encoder: maq::nn::linear(cfg.input_dim(), cfg.width, vb.pp("encoder"))?,
            queries: maq::build_query_provider(&cfg.queries, cfg.chunk_size, cfg.width, vb.pp("queries"))?,
            head: maq::nn::linear(cfg.width, cfg.action_dim, vb.pp("head"))?,
            spec: cfg.spec(),
            device: vb.device().clone(),
            cfg,
            normalizer,
            varmap,
        })
    }

    /// A freshly initialized policy (weights from `seed`).
    pub fn new(cfg: TinyMlpConfig, normalizer: Normalizer, seed: u64, device: &Device) -> maq::Result<Self> {
        let varmap = VarMap::new();
        let vb = maq::params::seeded_var_builder(&varmap, seed, DType::F32, device);
        Self::build(cfg, normalizer, varmap.clone(), vb)
    }

    /// Reads what [`Policy::save`] wrote.
    pub fn load(dir: &Path, device: &Device) -> maq::Result<Self> {
        let cfg: TinyMlpConfig = maq::io::read_json(&dir.join(CONFIG_FILE))?;
        let weights = maq::io::load_safetensors(&dir.join(MODEL_FILE), device)?;
        let stats = maq::io::load_safetensors(&dir.join(STATS_FILE), device)?;
        let normalizer = Normalizer::new(1e-8, normalization(), &cfg.features(), &stats)?;
        let varmap = VarMap::new();
        {
            let mut data = varmap.data().lock().expect("varmap lock");
            for (name, t) in weights {
                data.insert(name, candle_core::Var::from_tensor(&t)?);
            }
        }
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, device);
        Self::build(cfg, normalizer, varmap, vb)
    }
}

/// Every input and the actions standardized.
fn normalization() -> BTreeMap<String, NormMode> {
    ["STATE", "ENV", "ACTION"].into_iter().map(|k| (k.to_string(), NormMode::MeanStd)).collect()
}

impl Policy for TinyMlpPolicy {
    fn spec(&self) -> &PolicySpec {
        &self.spec
    }

    fn query_provider(&self) -> &dyn QueryProvider {
        self.queries.as_ref()
    }

    fn device(&self) -> &Device {
        &self.device
    }

    fn forward(&self, batch: &Batch, mode: Mode) -> maq::Result<PolicyOutput> {
        self.spec.check_batch(batch)?;
        let inputs = self
            .spec
            .inputs
            .iter()
            .map(|f| self.normalizer.normalize(&f.name, &batch.input(f, &self.device)?))
            .collect::<maq::Result<Vec<_>>>()?;
        let token = self.encoder.forward(&Tensor::cat(&inputs, 1)?)?.tanh()?.unsqueeze(1)?; // (B, 1, D)
        let ctx = match mode {
            Mode::Train { step, .. } => QueryContext::training(step),
            Mode::Eval => QueryContext::inference(),
        };
        let q = self.queries.forward(&ctx.with_group("state", token.clone())?)?; // (B, K, D)
        let actions = self.head.forward(&q.queries.broadcast_add(&token)?.tanh()?)?; // (B, K, A)
        let mut losses = Vec::new();
        if batch.tensors.contains_key(ACTION_KEY) {
            let target =
                Feature { name: ACTION_KEY.into(), kind: FeatureKind::Action, shape: vec![self.cfg.chunk_size, self.cfg.action_dim] };
            let target = self.normalizer.normalize(ACTION_KEY, &batch.input(&target, &self.device)?)?;
            let valid = match batch.tensors.get(ACTION_IS_PAD_KEY) {
                Some(pad) => Some((1.0 - pad.to_device(&self.device)?.to_dtype(DType::F32)?)?),
                None => None,
            };
            losses.push(("l1".to_string(), masked_l1_loss(&actions, &target, valid.as_ref(), L1Reduction::MeanOverValid)?));
        }
        if let Some(lb) = q.aux_loss {
            losses.push(("load_balance".to_string(), lb));
        }
        Ok(PolicyOutput { actions, routing: q.routing, losses })
    }

    fn unnormalize_actions(&self, actions: &Tensor) -> maq::Result<Tensor> {
        self.normalizer.unnormalize(ACTION_KEY, actions)
    }

    fn trainable_groups(&self) -> Vec<TrainableGroup> {
        let mut vars: Vec<_> = self.varmap.data().lock().expect("varmap lock").iter().map(|(k, v)| (k.clone(), v.clone())).collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        vec![TrainableGroup { name: "all".into(), vars }]
    }

    fn recipe(&self) -> maq::TrainingRecipe {
        maq::TrainingRecipe { steps: RECIPE_STEPS, lr: 3e-3, ..Default::default() }
    }

    fn save(&self, dir: &Path) -> maq::Result<()> {
        std::fs::create_dir_all(dir).map_err(|e| maq::Error::io(dir, e))?;
        let tensors = self.varmap.data().lock().expect("varmap lock").iter().map(|(k, v)| (k.clone(), v.as_tensor().clone())).collect();
        maq::io::save_safetensors(&tensors, &dir.join(MODEL_FILE))?;
        maq::io::save_safetensors(&self.normalizer.flat_stats(), &dir.join(STATS_FILE))?;
        maq::io::write_json(&self.cfg, &dir.join(CONFIG_FILE))
    }
}

impl TinyMlp {
    fn config(request: &ModelRequest, features: &[Feature]) -> maq::Result<TinyMlpConfig> {
        if request.config.is_some() {
            return Err(maq::Error::Config(format!("{NAME} has no config files: use --preset small")));
        }
        maq::preset_name(&TinyMlp, request.preset)?;
        let mut cfg = TinyMlpConfig::small();
        cfg.inputs = features.iter().filter(|f| matches!(f.kind, FeatureKind::State | FeatureKind::Env)).cloned().collect();
        cfg.action_dim = features.iter().find(|f| f.kind == FeatureKind::Action).map(|f| f.shape.iter().product()).unwrap_or(0);
        cfg.chunk_size = request.chunk_size.unwrap_or(cfg.chunk_size);
        let width = cfg.width;
        let router = |kind| -> maq::Result<RouterConfig> {
            Ok(match kind {
                RouterKind::Token => RouterConfig::TokenPreserving { num_tokens: 1, hidden_dim: None },
                RouterKind::Latent => RouterConfig::latent_pooling_for_width(width),
                RouterKind::Mean => RouterConfig::MeanPooling { pools: vec![vec!["state".into()]], hidden_dim: None },
            })
        };
        cfg.queries = request.queries.resolve(NAME, &TinyMlp.queries(), |_| QueryConfig::Fixed, router)?;
        Ok(cfg)
    }
}

impl Backbone for TinyMlp {
    fn name(&self) -> &'static str {
        NAME
    }

    fn description(&self) -> &'static str {
        "a state-only MLP policy (the out-of-tree example backbone)"
    }

    fn presets(&self) -> &'static [Preset] {
        PRESETS
    }

    fn sim_preset(&self) -> &'static str {
        "small"
    }

    fn queries(&self) -> QueryDefaults {
        QueryDefaults {
            default: QueryKind::Fixed,
            accepted: &[QueryKind::Fixed, QueryKind::Maq],
            num_queries: 4,
            router: RouterKind::Token,
        }
    }

    fn normalization(&self) -> BTreeMap<String, NormMode> {
        normalization()
    }

    /// Only its own layout (a `config.json` with `"type": "tiny-mlp"`), which the command recognizes.
    fn recognizes(&self, _dir: &Path) -> bool {
        false
    }

    fn load(&self, dir: &Path, request: &LoadRequest) -> maq::Result<Box<dyn Policy>> {
        self.check_runtime(request.runtime)?;
        Ok(Box::new(TinyMlpPolicy::load(dir, &request.runtime.device)?))
    }

    /// The built-in simulator's inputs (8-d state, 8-d object state, 8-d actions) sized the preset's way.
    fn audit(&self, request: &ModelRequest) -> maq::Result<maq::Audit> {
        let features = [
            ("observation.state", FeatureKind::State),
            ("observation.environment_state", FeatureKind::Env),
            (ACTION_KEY, FeatureKind::Action),
        ]
        .map(|(name, kind)| Feature { name: name.into(), kind, shape: vec![8] });
        let cfg = TinyMlp::config(request, &features)?;
        let (_, count) = ParamCount::record(DType::F32, |vb| {
            let varmap = VarMap::new();
            let normalizer = Normalizer::new(1e-8, BTreeMap::new(), &[], &Default::default())?;
            TinyMlpPolicy::build(cfg.clone(), normalizer, varmap, vb)
        })?;
        let default_queries = cfg.chunk_size * cfg.width;
        let components: [(&str, &[&str], bool); 3] =
            [("encoder", &["encoder"], true), ("action queries", &["queries"], true), ("head", &["head"], true)];
        Ok(maq::Audit::from_count(NAME, cfg.queries.kind().name(), &count, &components, "queries", "queries.router", default_queries))
    }

    fn build(&self, request: &TrainRequest) -> maq::Result<Box<dyn Policy>> {
        self.check_runtime(request.runtime)?;
        if request.init.is_some() || request.lora.is_some() {
            return Err(maq::Error::Config(format!("{NAME} trains from scratch, in full (no --checkpoint, no --lora)")));
        }
        let mut cfg = TinyMlp::config(&request.model, request.dataset.features)?;
        cfg.queries = cfg.queries.anneal_over(request.steps.unwrap_or(RECIPE_STEPS));
        cfg.validate()?;
        let normalizer = Normalizer::new(1e-8, normalization(), &cfg.features(), request.dataset.stats)?;
        Ok(Box::new(TinyMlpPolicy::new(cfg, normalizer, request.seed, &request.runtime.device)?))
    }
}
