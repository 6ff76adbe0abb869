//! ACT configuration with LeRobot's `config.json` field names and defaults
//! (`lerobot/policies/act/configuration_act.py`), plus the query provider `maq` injects.

use indexmap::IndexMap;
use maq::{FeatureKind, MixtureConfig, QueryConfig, RouterConfig};
use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// One entry of `input_features` / `output_features`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FeatureDef {
    #[serde(rename = "type")]
    pub kind: FeatureKind,
    pub shape: Vec<usize>,
}

/// LeRobot's `ACTConfig`. Unknown fields of a LeRobot `config.json` are kept in `extra`, so a checkpoint
/// written back in LeRobot's layout loses nothing.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct ActConfig {
    /// Input features in checkpoint order (camera order matters: tokens are concatenated in it).
    pub input_features: IndexMap<String, FeatureDef>,
    pub output_features: IndexMap<String, FeatureDef>,
    pub chunk_size: usize,
    pub n_action_steps: usize,
    pub vision_backbone: String,
    pub pretrained_backbone_weights: Option<String>,
    pub replace_final_stride_with_dilation: bool,
    pub pre_norm: bool,
    pub dim_model: usize,
    pub n_heads: usize,
    pub dim_feedforward: usize,
    pub feedforward_activation: String,
    pub n_encoder_layers: usize,
    pub n_decoder_layers: usize,
    pub use_vae: bool,
    pub latent_dim: usize,
    pub n_vae_encoder_layers: usize,
    pub temporal_ensemble_coeff: Option<f64>,
    pub dropout: f32,
    pub kl_weight: f64,
    pub optimizer_lr: f64,
    pub optimizer_weight_decay: f64,
    pub optimizer_lr_backbone: f64,
    /// The action query provider (`maq` extension; absent in LeRobot files, where it is the fixed query).
    #[serde(skip_serializing_if = "is_fixed")]
    pub queries: QueryConfig,
    #[serde(flatten)]
    pub extra: serde_json::Map<String, serde_json::Value>,
}

fn is_fixed(q: &QueryConfig) -> bool {
    *q == QueryConfig::Fixed
}

impl Default for ActConfig {
    fn default() -> Self {
        Self {
            input_features: IndexMap::new(),
            output_features: IndexMap::new(),
            chunk_size: 100,
            n_action_steps: 100,
            vision_backbone: "resnet18".into(),
            pretrained_backbone_weights: Some("ResNet18_Weights.IMAGENET1K_V1".into()),
            replace_final_stride_with_dilation: false,
            pre_norm: false,
            dim_model: 512,
            n_heads: 8,
            dim_feedforward: 3200,
            feedforward_activation: "relu".into(),
            n_encoder_layers: 4,
            n_decoder_layers: 1,
            use_vae: true,
            latent_dim: 32,
            n_vae_encoder_layers: 4,
            temporal_ensemble_coeff: None,
            dropout: 0.1,
            kl_weight: 10.0,
            optimizer_lr: 1e-5,
            optimizer_weight_decay: 1e-4,
            optimizer_lr_backbone: 1e-5,
            queries: QueryConfig::Fixed,
            extra: serde_json::Map::new(),
        }
    }
}

impl ActConfig {
    /// LeRobot's defaults for the ALOHA setting: 14-d state and action, one 480×640 top camera.
    pub fn aloha() -> Self {
        let mut cfg = Self::default();
        cfg.input_features.insert("observation.state".into(), FeatureDef { kind: FeatureKind::State, shape: vec![14] });
        cfg.input_features.insert("observation.images.top".into(), FeatureDef { kind: FeatureKind::Visual, shape: vec![3, 480, 640] });
        cfg.output_features.insert("action".into(), FeatureDef { kind: FeatureKind::Action, shape: vec![14] });
        cfg
    }

    /// The paper's MAQ-ACT query provider: N queries mixed by a latent pooling router.
    pub fn maq_queries(num_queries: usize, dim_model: usize) -> QueryConfig {
        QueryConfig::Mixture(MixtureConfig::new(num_queries, RouterConfig::latent_pooling_for_width(dim_model)))
    }

    /// Takes the inputs (cameras, state, env state) and the action from a dataset's features, in order.
    pub fn set_features(&mut self, features: &[maq::Feature]) {
        self.input_features.clear();
        self.output_features.clear();
        for f in features {
            let def = FeatureDef { kind: f.kind, shape: f.shape.clone() };
            match f.kind {
                FeatureKind::Action => self.output_features.insert(f.name.clone(), def),
                FeatureKind::Language => continue,
                _ => self.input_features.insert(f.name.clone(), def),
            };
        }
    }

    fn feature_of(&self, kind: FeatureKind) -> Option<(&String, &FeatureDef)> {
        self.input_features.iter().find(|(_, f)| f.kind == kind)
    }

    /// Dimension of `observation.state`, if the policy reads the robot state. (The accessors read
    /// unvalidated configs too: a malformed shape gives 0 here and an error from [`ActConfig::validate`].)
    pub fn state_dim(&self) -> Option<usize> {
        self.feature_of(FeatureKind::State).map(|(_, f)| f.shape.first().copied().unwrap_or(0))
    }

    /// Dimension of `observation.environment_state`, if present.
    pub fn env_state_dim(&self) -> Option<usize> {
        self.feature_of(FeatureKind::Env).map(|(_, f)| f.shape.first().copied().unwrap_or(0))
    }

    /// Camera feature names in checkpoint order.
    pub fn image_features(&self) -> Vec<(&String, &FeatureDef)> {
        self.input_features.iter().filter(|(_, f)| f.kind == FeatureKind::Visual).collect()
    }

    pub fn action_dim(&self) -> usize {
        self.output_features.values().find(|f| f.kind == FeatureKind::Action).and_then(|f| f.shape.first().copied()).unwrap_or(0)
    }

    /// Tokens before the camera tokens: latent, then state and env state when present.
    pub fn n_1d_tokens(&self) -> usize {
        1 + self.state_dim().is_some() as usize + self.env_state_dim().is_some() as usize
    }

    /// Checks the config before anything is built from it: what LeRobot's `ACTConfig` rejects, what this
    /// implementation cannot build, and sizes past [`limits`] (a corrupt or hostile `config.json` must not
    /// make the loader allocate gigabytes before the weights are even looked at).
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::Config(m));
        if self.vision_backbone != "resnet18" {
            return bad(format!("vision_backbone '{}' is not supported (only resnet18)", self.vision_backbone));
        }
        if self.replace_final_stride_with_dilation {
            // torchvision's BasicBlock raises "Dilation > 1 not supported in BasicBlock" for resnet18 too.
            return bad(
                "replace_final_stride_with_dilation needs a bottleneck ResNet; resnet18 (BasicBlock) does not support dilation".into()
            );
        }
        self.validate_lerobot_fields()?;
        self.validate_features()?;
        self.validate_sizes()?;
        if !self.dim_model.is_multiple_of(self.n_heads) {
            return bad(format!("dim_model {} must be a positive multiple of n_heads {}", self.dim_model, self.n_heads));
        }
        if !self.dim_model.is_multiple_of(4) && !self.image_features().is_empty() {
            return bad(format!("dim_model {} must be divisible by 4 for the 2D sine position embedding", self.dim_model));
        }
        if self.n_action_steps > self.chunk_size {
            return bad(format!("need 0 < n_action_steps ({}) <= chunk_size ({})", self.n_action_steps, self.chunk_size));
        }
        if !matches!(self.feedforward_activation.as_str(), "relu" | "gelu") {
            return bad(format!("feedforward_activation '{}' is not supported (relu or gelu)", self.feedforward_activation));
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return bad(format!("dropout must be in [0, 1), got {}", self.dropout));
        }
        if self.temporal_ensemble_coeff.is_some() && self.n_action_steps != 1 {
            return bad("temporal ensembling needs n_action_steps = 1 (a new chunk every step)".into());
        }
        self.queries.validate()?;
        if matches!(self.queries, QueryConfig::Placeholder { .. }) {
            return bad("ACT adds its query as a position embedding: use fixed or maq queries, not placeholder".into());
        }
        Ok(())
    }

    /// LeRobot fields this struct keeps in `extra` but LeRobot's `ACTConfig.__post_init__` and its config
    /// parser check: one observation step, and normalization modes LeRobot knows.
    fn validate_lerobot_fields(&self) -> Result<()> {
        if let Some(v) = self.extra.get("n_obs_steps") {
            if v.as_u64() != Some(1) {
                return Err(Error::Config(format!("n_obs_steps is {v}: ACT (LeRobot's and this one) handles one observation step only")));
            }
        }
        if let Some(v) = self.extra.get("normalization_mapping") {
            serde_json::from_value::<std::collections::BTreeMap<String, maq::NormMode>>(v.clone()).map_err(|e| {
                Error::Config(format!("normalization_mapping {v}: {e} (modes: IDENTITY, MEAN_STD, MIN_MAX, QUANTILES, QUANTILE10)"))
            })?;
        }
        Ok(())
    }

    /// Inputs ACT can read and exactly one 1-d ACTION output.
    fn validate_features(&self) -> Result<()> {
        let bad = |m: String| Err(Error::Config(m));
        for (name, f) in &self.input_features {
            let ok = match f.kind {
                FeatureKind::Visual => f.shape.len() == 3 && f.shape[0] == 3 && f.shape[1] > 0 && f.shape[2] > 0,
                FeatureKind::State | FeatureKind::Env => f.shape.len() == 1 && f.shape[0] > 0,
                _ => false,
            };
            if !ok {
                return bad(format!("input feature '{name}' has type {:?} and shape {:?}, which ACT cannot read", f.kind, f.shape));
            }
        }
        if self.input_features.values().filter(|f| f.kind == FeatureKind::State).count() > 1
            || self.input_features.values().filter(|f| f.kind == FeatureKind::Env).count() > 1
        {
            return bad("ACT reads at most one STATE and one ENV input feature".into());
        }
        if self.image_features().is_empty() && self.env_state_dim().is_none() {
            return bad("ACT needs at least one camera or an environment state among its input features".into());
        }
        let mut outputs = self.output_features.iter();
        match (outputs.next(), outputs.next()) {
            (Some((_, f)), None) if f.kind == FeatureKind::Action && f.shape.len() == 1 && f.shape[0] > 0 => Ok(()),
            (None, _) => bad("output_features has no ACTION feature".into()),
            (Some((name, f)), None) => {
                bad(format!("output feature '{name}' has type {:?} and shape {:?}; ACT predicts one ACTION of shape [A]", f.kind, f.shape))
            }
            (Some(_), Some(_)) => {
                bad(format!("output_features has {} entries; ACT predicts exactly one ACTION", self.output_features.len()))
            }
        }
    }

    /// Every size is positive and within [`limits`].
    fn validate_sizes(&self) -> Result<()> {
        let mut sizes: Vec<(String, usize, usize)> = vec![
            ("chunk_size".into(), self.chunk_size, limits::CHUNK_SIZE),
            ("n_action_steps".into(), self.n_action_steps, limits::CHUNK_SIZE),
            ("dim_model".into(), self.dim_model, limits::WIDTH),
            ("n_heads".into(), self.n_heads, limits::WIDTH),
            ("dim_feedforward".into(), self.dim_feedforward, limits::FEEDFORWARD),
            ("n_encoder_layers".into(), self.n_encoder_layers, limits::LAYERS),
            ("n_decoder_layers".into(), self.n_decoder_layers, limits::LAYERS),
            ("latent_dim".into(), self.latent_dim, limits::WIDTH),
        ];
        if self.use_vae {
            sizes.push(("n_vae_encoder_layers".into(), self.n_vae_encoder_layers, limits::LAYERS));
        }
        for (name, f) in self.input_features.iter().chain(&self.output_features) {
            let (dims, limit) =
                if f.kind == FeatureKind::Visual { (&f.shape[1..], limits::IMAGE_SIDE) } else { (&f.shape[..], limits::FEATURE_DIM) };
            sizes.extend(dims.iter().map(|d| (format!("the shape of '{name}'"), *d, limit)));
        }
        for (what, value, limit) in sizes {
            if value == 0 || value > limit {
                return Err(Error::Config(format!("{what} is {value}; it must be between 1 and {limit}")));
            }
        }
        Ok(())
    }

    pub fn activation(&self) -> maq::nn::Activation {
        match self.feedforward_activation.as_str() {
            "gelu" => maq::nn::Activation::Gelu,
            _ => maq::nn::Activation::Relu,
        }
    }
}

/// The largest sizes [`ActConfig::validate`] accepts: far above any ACT trained (chunk 100, width 512,
/// 4 + 1 + 4 layers, 14-d actions, 480×640 cameras) and low enough that nothing a config implies before the
/// weights are checked runs away (the VAE's position table is `(chunk + 2) × dim_model` floats).
pub mod limits {
    pub const CHUNK_SIZE: usize = 4096;
    pub const WIDTH: usize = 8192;
    pub const FEEDFORWARD: usize = 65536;
    pub const LAYERS: usize = 64;
    /// A state, environment-state or action vector.
    pub const FEATURE_DIM: usize = 65536;
    /// A camera's height or width in pixels.
    pub const IMAGE_SIDE: usize = 8192;
}
