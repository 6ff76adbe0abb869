//! `ActPolicy`: the ACT network with its normalization, implementing [`maq::Policy`].

use std::collections::{HashMap, HashSet};
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use maq::train::{masked_l1_loss, L1Reduction};
use maq::{
    Batch, Feature, FeatureKind, Mode, Normalizer, Policy, PolicyOutput, PolicySpec, QueryConfig, QueryProvider, TrainableGroup,
    TrainingRecipe, ACTION_IS_PAD_KEY, ACTION_KEY,
};

use crate::checkpoint::{self, checkpoint_path, is_auxiliary_key};
use crate::config::ActConfig;
use crate::model::{kl_divergence, ActInputs, ActModel};
use crate::Error;

/// LeRobot's ACT training length (steps).
pub const RECIPE_STEPS: usize = 100_000;

/// Which layout [`ActPolicy::save_as`] writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CheckpointFormat {
    /// LeRobot's layout plus `"queries"` in config.json when the queries are not ACT's own.
    Maq,
    /// Exactly LeRobot's layout (fixed queries only), loadable by `ACTPolicy.from_pretrained`.
    LeRobot,
}

pub struct ActPolicy {
    act: ActModel,
    cfg: ActConfig,
    normalizer: Normalizer,
    /// Un-normalizes predicted actions: LeRobot's postprocessor statistics, which may differ from the
    /// preprocessor's; the same as `normalizer` for policies built here.
    unnormalizer: Normalizer,
    spec: PolicySpec,
    /// Every tensor of the network (trainable ones and frozen buffers), named as under `model.`.
    varmap: VarMap,
    frozen: HashSet<String>,
    /// Where the network's tensors are: batches (built on the host) move here.
    device: Device,
}

impl ActPolicy {
    fn from_varmap(cfg: ActConfig, normalizer: Normalizer, varmap: VarMap, vb: VarBuilder) -> crate::Result<Self> {
        let device = vb.device().clone();
        let act = ActModel::new(&cfg, vb)?;
        let frozen = act.frozen_tensors().iter().cloned().collect();
        let spec = PolicySpec {
            backbone: "act".into(),
            inputs: cfg.input_features.iter().map(|(n, f)| Feature { name: n.clone(), kind: f.kind, shape: f.shape.clone() }).collect(),
            action_dim: cfg.action_dim(),
            chunk_size: cfg.chunk_size,
        };
        Ok(Self { act, cfg, unnormalizer: normalizer.clone(), normalizer, spec, varmap, frozen, device })
    }

    /// A freshly initialized policy (weights from `seed`) with the given normalization.
    pub fn new(cfg: ActConfig, normalizer: Normalizer, seed: u64, device: &Device) -> crate::Result<Self> {
        let varmap = VarMap::new();
        let vb = maq::params::seeded_var_builder(&varmap, seed, DType::F32, device);
        Self::from_varmap(cfg, normalizer, varmap, vb)
    }

    /// Loads a LeRobot ACT policy directory or a `maq` ACT checkpoint. The config is checked against the
    /// weights file's header before any tensor is read; every network tensor must be in the file with its
    /// shape and finite, and the file may hold nothing else but buffers and normalization statistics.
    /// Actions are un-normalized with the postprocessor's statistics (or `unnormalize_outputs.*`), as LeRobot does.
    pub fn load_dir(path: &Path, device: &Device) -> crate::Result<Self> {
        let dir = checkpoint::resolve_dir(path);
        let cfg = checkpoint::read_config(&dir)?;
        let weights = checkpoint::read_checked_weights(&dir, &cfg, device)?;
        let normalizer = checkpoint::read_normalizer(&dir, &cfg, &weights, device)?;
        let unnormalizer = checkpoint::read_unnormalizer(&dir, &cfg, &weights, device)?;
        let model_path = dir.join(checkpoint::MODEL_FILE);
        let varmap = VarMap::new();
        let network =
            weights.iter().filter(|(k, _)| !is_auxiliary_key(k)).filter_map(|(k, t)| Some((k.strip_prefix("model.")?.to_string(), t)));
        maq::weights::insert_f32_vars(&varmap, network)?;
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, device);
        let policy = Self::from_varmap(cfg, normalizer, varmap, vb).map_err(|e| checkpoint_path(&model_path, e))?;
        Ok(Self { unnormalizer, ..policy })
    }

    /// The policy with its ResNet18 computing in `dtype` (f32 master weights either way): `--dtype bf16`
    /// on a GPU.
    pub fn with_backbone_dtype(mut self, dtype: DType) -> Self {
        self.act.set_backbone_dtype(dtype);
        self
    }

    pub fn config(&self) -> &ActConfig {
        &self.cfg
    }

    /// Every tensor of the network (trainable ones and frozen buffers), named as under `model.`.
    pub fn varmap(&self) -> &VarMap {
        &self.varmap
    }

    pub fn normalizer(&self) -> &Normalizer {
        &self.normalizer
    }

    /// The normalizer predicted actions are un-normalized with.
    pub fn unnormalizer(&self) -> &Normalizer {
        &self.unnormalizer
    }

    pub fn network(&self) -> &ActModel {
        &self.act
    }

    /// The action feature's name (`action` in LeRobot's datasets).
    fn action_name(&self) -> &str {
        self.cfg.output_features.keys().next().map(|k| k.as_str()).unwrap_or("action")
    }

    fn forward_inner(&self, batch: &Batch, mode: Mode) -> crate::Result<PolicyOutput> {
        self.spec.check_batch(batch)?;
        let device = &self.device;
        let mut normalized: HashMap<String, Tensor> = HashMap::new();
        for f in self.spec.tensor_inputs() {
            normalized.insert(f.name.clone(), self.normalizer.normalize(&f.name, &batch.input(f, device)?)?);
        }
        let train = mode.is_training();
        // Targets, when the batch has them: the normalized chunk and its padding (none given: no padding).
        let target = match batch.tensors.get(ACTION_KEY) {
            None => None,
            Some(_) => {
                let k = self.cfg.chunk_size;
                let feature = Feature { name: ACTION_KEY.into(), kind: FeatureKind::Action, shape: vec![k, self.cfg.action_dim()] };
                let action = self.normalizer.normalize(self.action_name(), &batch.input(&feature, device)?)?;
                let b = action.dim(0)?;
                let is_pad = match batch.tensors.get(ACTION_IS_PAD_KEY) {
                    Some(p) if p.dims() == [b, k] => p.to_device(device)?.to_dtype(DType::U8)?,
                    Some(p) => return Err(Error::Input(format!("'action_is_pad' has shape {:?}, expected ({b}, {k})", p.dims()))),
                    None => Tensor::zeros((b, k), DType::U8, action.device())?,
                };
                Some((action, is_pad))
            }
        };
        let feature = |kind: FeatureKind| self.cfg.input_features.iter().find(|(_, f)| f.kind == kind).map(|(n, _)| &normalized[n]);
        let inputs = ActInputs {
            state: feature(FeatureKind::State),
            env_state: feature(FeatureKind::Env),
            images: self.cfg.image_features().iter().map(|(n, _)| &normalized[n.as_str()]).collect(),
            actions: target.as_ref().filter(|_| train).map(|(a, _)| a),
            action_is_pad: target.as_ref().filter(|_| train).map(|(_, p)| p),
            latent_noise: None,
        };
        let rng = mode.rng();
        let out = self.act.forward(&inputs, rng.as_ref(), mode.step())?;
        let mut losses = Vec::new();
        if let Some((target, is_pad)) = &target {
            let valid = (1.0 - is_pad.to_dtype(DType::F32)?)?;
            // LeRobot's reduction: padded steps count as zeros in the mean over B·K·A.
            losses.push(("l1".to_string(), masked_l1_loss(&out.actions, target, Some(&valid), L1Reduction::MeanOverAll)?));
            if let Some((mu, logvar)) = &out.latent {
                losses.push(("kl".to_string(), (kl_divergence(mu, logvar)? * self.cfg.kl_weight)?));
            }
            if let Some(aux) = &out.query.aux_loss {
                losses.push(("load_balance".to_string(), aux.clone()));
            }
        }
        Ok(PolicyOutput { actions: out.actions, routing: out.query.routing, losses })
    }

    /// Writes the policy in `format`; each file atomically.
    pub fn save_as(&self, dir: &Path, format: CheckpointFormat) -> crate::Result<()> {
        let mut cfg = self.cfg.clone();
        if format == CheckpointFormat::LeRobot && cfg.queries != QueryConfig::Fixed {
            return Err(Error::Config("LeRobot's ACT has only its fixed query: save MAQ policies in the maq format".into()));
        }
        cfg.extra.entry("type").or_insert_with(|| "act".into());
        let mut tensors: HashMap<String, Tensor> =
            self.varmap.data().lock().expect("varmap lock").iter().map(|(k, v)| (format!("model.{k}"), v.as_tensor().clone())).collect();
        if cfg.use_vae {
            // LeRobot's buffer, which its strict loader expects.
            let n = 1 + cfg.state_dim().is_some() as usize + cfg.chunk_size;
            let device = tensors.values().next().map(|t| t.device().clone()).unwrap_or(Device::Cpu);
            tensors.insert("model.vae_encoder_pos_enc".into(), maq::nn::sinusoid_table_1d(n, cfg.dim_model, &device)?.unsqueeze(0)?);
        }
        std::fs::create_dir_all(dir).map_err(|e| maq::Error::io(dir, e))?;
        maq::io::save_safetensors(&tensors, &dir.join(checkpoint::MODEL_FILE))?;
        checkpoint::write_processors(dir, &cfg, &self.normalizer, &self.unnormalizer)?;
        maq::io::write_json(&cfg, &dir.join(checkpoint::CONFIG_FILE))?;
        Ok(())
    }
}

impl Policy for ActPolicy {
    fn spec(&self) -> &PolicySpec {
        &self.spec
    }

    fn query_provider(&self) -> &dyn QueryProvider {
        self.act.query_provider()
    }

    fn device(&self) -> &Device {
        &self.device
    }

    fn forward(&self, batch: &Batch, mode: Mode) -> maq::Result<PolicyOutput> {
        Ok(self.forward_inner(batch, mode)?)
    }

    fn unnormalize_actions(&self, actions: &Tensor) -> maq::Result<Tensor> {
        self.unnormalizer.unnormalize(self.action_name(), actions)
    }

    /// LeRobot's optimizer groups: the vision backbone (`lr_backbone`) and everything else.
    fn trainable_groups(&self) -> Vec<TrainableGroup> {
        let data = self.varmap.data().lock().expect("varmap lock");
        let mut backbone = Vec::new();
        let mut rest = Vec::new();
        let mut names: Vec<&String> = data.keys().filter(|k| !self.frozen.contains(*k)).collect();
        names.sort();
        for name in names {
            let entry = (name.clone(), data[name].clone());
            if maq::params::is_under(name, "backbone") {
                backbone.push(entry);
            } else {
                rest.push(entry);
            }
        }
        vec![TrainableGroup { name: "backbone".into(), vars: backbone }, TrainableGroup { name: "other".into(), vars: rest }]
    }

    /// LeRobot's ACT recipe: AdamW with the config's rates and weight decay (backbone group apart), the
    /// global gradient norm clipped to 10, a constant rate, 100k steps.
    fn recipe(&self) -> TrainingRecipe {
        TrainingRecipe {
            steps: RECIPE_STEPS,
            lr: self.cfg.optimizer_lr,
            group_lr: [("backbone".to_string(), self.cfg.optimizer_lr_backbone)].into_iter().collect(),
            weight_decay: self.cfg.optimizer_weight_decay,
            group_weight_decay: Default::default(),
            adam: maq::train::AdamWConfig::default(),
            grad_clip_norm: Some(10.0),
            lr_schedule: maq::LrSchedule::Constant,
        }
    }

    fn save(&self, dir: &Path) -> maq::Result<()> {
        Ok(self.save_as(dir, CheckpointFormat::Maq)?)
    }

    fn describe(&self) -> String {
        let c = &self.cfg;
        format!(
            "ACT: width {}, {} heads, feed-forward {}, {} encoder / {} decoder / {} VAE encoder layers, latent {}, chunk {}, dropout {}, KL weight {}; {} queries",
            c.dim_model,
            c.n_heads,
            c.dim_feedforward,
            c.n_encoder_layers,
            c.n_decoder_layers,
            if c.use_vae { c.n_vae_encoder_layers } else { 0 },
            c.latent_dim,
            c.chunk_size,
            c.dropout,
            c.kl_weight,
            describe_queries(&c.queries),
        )
    }
}

/// `fixed`, or `maq (N = 8, latent router, temperature 2 → 0.5 over 6000 steps, load balance 0.01)`: read
/// from the config, never restated.
pub fn describe_queries(q: &QueryConfig) -> String {
    match q {
        QueryConfig::Mixture(m) => format!(
            "maq (N = {}, {} router, temperature {} → {} over {} steps, load balance {})",
            m.num_queries,
            m.router.kind(),
            m.temperature.start,
            m.temperature.end,
            m.temperature.steps,
            m.load_balance_weight
        ),
        other => other.kind().to_string(),
    }
}
