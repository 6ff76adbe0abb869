//! The `Policy` contract every backbone adapter implements, so that training, evaluation, serving and
//! auditing are written once.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{Device, Tensor, Var};
use serde::{Deserialize, Serialize};

use crate::query::{QueryProvider, Routing};
use crate::{Error, Result};

/// What a feature is, in LeRobot's vocabulary.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "UPPERCASE")]
pub enum FeatureKind {
    Visual,
    State,
    Env,
    Action,
    Language,
}

/// One named input or output, e.g. `observation.images.top` (VISUAL, [3, 480, 640]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Feature {
    pub name: String,
    pub kind: FeatureKind,
    /// Shape of one sample (no batch axis); empty for language.
    pub shape: Vec<usize>,
}

/// What a policy consumes and produces.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicySpec {
    /// Backbone name as the command line knows it (`act`, `clip-rt`, `openvla-oft`).
    pub backbone: String,
    pub inputs: Vec<Feature>,
    pub action_dim: usize,
    /// Actions per predicted chunk.
    pub chunk_size: usize,
}

/// A batch keyed by feature name (`observation.state (B, S)`, `observation.images.<cam> (B, 3, H, W)`,
/// and for training `action (B, K, A)` + `action_is_pad (B, K)`), plus instructions for language policies.
#[derive(Debug, Clone, Default)]
pub struct Batch {
    pub tensors: HashMap<String, Tensor>,
    pub instructions: Vec<String>,
}

impl Batch {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn with(mut self, name: impl Into<String>, tensor: Tensor) -> Self {
        self.tensors.insert(name.into(), tensor);
        self
    }

    /// The tensor for `name`, or an error listing what the batch has.
    pub fn get(&self, name: &str) -> Result<&Tensor> {
        self.tensors.get(name).ok_or_else(|| {
            let mut have: Vec<&str> = self.tensors.keys().map(|k| k.as_str()).collect();
            have.sort();
            Error::Context(format!("batch has no '{name}' (has {have:?})"))
        })
    }

    pub fn batch_size(&self) -> Result<usize> {
        let first = self.tensors.values().next().ok_or_else(|| Error::Context("empty batch".into()))?;
        Ok(first.dim(0)?)
    }
}

/// Training or inference. Training enables dropout and the CVAE posterior; its step drives the router
/// temperature schedule and, with the run's seed, every random draw of the pass (see `nn::TrainRng`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    Train { step: usize, seed: u64 },
    Eval,
}

impl Mode {
    pub fn is_training(&self) -> bool {
        matches!(self, Mode::Train { .. })
    }

    /// The seeded randomness of a training pass; `None` in inference.
    pub fn rng(&self) -> Option<crate::nn::TrainRng> {
        match self {
            Mode::Train { step, seed } => Some(crate::nn::TrainRng::for_step(*seed, *step)),
            Mode::Eval => None,
        }
    }

    pub fn step(&self) -> usize {
        match self {
            Mode::Train { step, .. } => *step,
            Mode::Eval => 0,
        }
    }
}

/// The result of a forward pass.
#[derive(Debug, Clone)]
pub struct PolicyOutput {
    /// Normalized action chunk `(B, chunk, A)`.
    pub actions: Tensor,
    /// The gates of this chunk, when the query provider routes.
    pub routing: Option<Routing>,
    /// Named, already-weighted loss terms (`l1`, `kl`, `load_balance`, ...); empty without targets.
    pub losses: Vec<(String, Tensor)>,
}

impl PolicyOutput {
    /// The sum of all loss terms.
    pub fn total_loss(&self) -> Result<Tensor> {
        let mut terms = self.losses.iter().map(|(_, t)| t);
        let first = terms.next().ok_or_else(|| Error::Context("this forward pass computed no loss (no targets given)".into()))?;
        terms.try_fold(first.clone(), |acc, t| Ok(acc.add(t)?))
    }
}

/// Variables trained together under one name; the trainer maps names (e.g. `backbone`) to learning rates.
#[derive(Debug, Clone)]
pub struct TrainableGroup {
    pub name: String,
    pub vars: Vec<(String, Var)>,
}

/// A backbone adapter: a policy whose action query comes from an injected [`QueryProvider`].
pub trait Policy: Send + Sync {
    fn spec(&self) -> &PolicySpec;

    /// The provider that builds this policy's chunk query.
    fn query_provider(&self) -> &dyn QueryProvider;

    /// Predicts the normalized chunk; when the batch carries targets, also the loss terms.
    fn forward(&self, batch: &Batch, mode: Mode) -> Result<PolicyOutput>;

    /// The trainable variables, grouped (frozen ones are not listed).
    fn trainable_groups(&self) -> Vec<TrainableGroup>;

    /// Writes the policy (weights, config, normalization stats) into `dir`, atomically per file.
    fn save(&self, dir: &Path) -> Result<()>;

    /// Reads a policy written by [`Policy::save`].
    fn load(dir: &Path, device: &Device) -> Result<Self>
    where
        Self: Sized;
}

/// Yields the training batch of a step. Implementations derive the batch from (seed, step) alone, so a
/// resumed run sees exactly the batches an uninterrupted one would.
pub trait BatchSource: Send {
    fn batch(&mut self, step: usize) -> Result<Batch>;
}
