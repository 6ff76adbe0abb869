//! The `Policy` contract every backbone adapter implements, so that training, evaluation, serving and
//! auditing are written once over `Box<dyn Policy>`, and the batch plumbing every adapter shares (key,
//! shape and finiteness checks, the uint8 image rule).

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor, Var};
use serde::{Deserialize, Serialize};

use crate::query::{QueryProvider, Routing};
use crate::schedule::LrSchedule;
use crate::train::AdamWConfig;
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

/// The key of the action chunk in training batches (LeRobot's).
pub const ACTION_KEY: &str = "action";
/// The key of the chunk's padding mask `(B, K)`, non-zero past an episode's end.
pub const ACTION_IS_PAD_KEY: &str = "action_is_pad";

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

impl PolicySpec {
    /// Whether the policy is conditioned on a task instruction (a LANGUAGE input).
    pub fn reads_language(&self) -> bool {
        self.inputs.iter().any(|f| f.kind == FeatureKind::Language)
    }

    /// The tensor inputs (everything but language), in order.
    pub fn tensor_inputs(&self) -> impl Iterator<Item = &Feature> {
        self.inputs.iter().filter(|f| f.kind != FeatureKind::Language)
    }

    pub fn input(&self, name: &str) -> Option<&Feature> {
        self.tensor_inputs().find(|f| f.name == name)
    }

    /// Rejects keys the policy does not read (a misspelled camera would otherwise be ignored silently)
    /// and, for a language-conditioned policy, a batch without one instruction per sample.
    pub fn check_batch(&self, batch: &Batch) -> Result<()> {
        let known = |k: &str| k == ACTION_KEY || k == ACTION_IS_PAD_KEY || self.input(k).is_some();
        let mut extra: Vec<&String> = batch.tensors.keys().filter(|k| !known(k)).collect();
        if !extra.is_empty() {
            extra.sort();
            let reads: Vec<&str> = self.tensor_inputs().map(|f| f.name.as_str()).collect();
            return Err(Error::Input(format!("unexpected keys {extra:?}; this policy reads {reads:?}")));
        }
        let b = batch.batch_size()?;
        if self.reads_language() {
            if batch.instructions.len() != b {
                return Err(Error::Input(format!(
                    "{} instructions for {b} samples: this policy is prompted with one task instruction per sample",
                    batch.instructions.len()
                )));
            }
            if let Some(i) = batch.instructions.iter().position(|t| t.trim().is_empty()) {
                return Err(Error::Input(format!(
                    "sample {i} has no task instruction: this policy is prompted with its episode's task (`/task` in MCAP files, tasks.parquet in LeRobot datasets)"
                )));
            }
        }
        Ok(())
    }

    /// A dataset's training batch reduced to what this policy reads (its inputs, the action chunk and its
    /// padding): a dataset may record more than one policy uses.
    pub fn select(&self, mut batch: Batch) -> Batch {
        batch.tensors.retain(|k, _| k == ACTION_KEY || k == ACTION_IS_PAD_KEY || self.input(k).is_some());
        if !self.reads_language() {
            batch.instructions.clear();
        }
        batch
    }
}

/// A batch keyed by feature name (`observation.state (B, S)`, `observation.images.<cam> (B, 3, H, W)`,
/// and for training `action (B, K, A)` + `action_is_pad (B, K)`), plus instructions for language policies.
///
/// Camera images may be f32 in `[0, 1]` or uint8 in `[0, 255]`: [`Batch::input`] scales uint8 images by
/// 1/255, the one rule for every way a batch is made (datasets, `maq infer`, `maq serve`).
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
            Error::Input(format!("batch has no '{name}' (has {have:?})"))
        })
    }

    /// The number of samples, which every tensor must agree on.
    pub fn batch_size(&self) -> Result<usize> {
        let mut keys: Vec<&String> = self.tensors.keys().collect();
        keys.sort();
        let first = keys.first().ok_or_else(|| Error::Input("empty batch: no tensors".into()))?;
        let size = |k: &str| self.tensors[k].dims().first().copied().ok_or_else(|| Error::Input(format!("'{k}' is a scalar, not a batch")));
        let b = size(first)?;
        for k in &keys[1..] {
            let n = size(k)?;
            if n != b {
                return Err(Error::Input(format!("'{first}' has {b} samples but '{k}' has {n}: every key needs the same batch size")));
            }
        }
        if b == 0 {
            return Err(Error::Input(format!("'{first}' holds 0 samples: a batch needs at least one")));
        }
        Ok(b)
    }

    /// Input `feature` as f32 `(B, ..shape)` on `device`: its shape checked, uint8 camera images scaled by
    /// 1/255, and every value finite.
    pub fn input(&self, feature: &Feature, device: &Device) -> Result<Tensor> {
        let t = self.get(&feature.name)?;
        let dims = t.dims();
        if dims.len() != feature.shape.len() + 1 || dims[1..] != *feature.shape {
            let want: Vec<String> = feature.shape.iter().map(|d| d.to_string()).collect();
            return Err(Error::Input(format!("'{}' has shape {dims:?}, expected (B, {})", feature.name, want.join(", "))));
        }
        input_as_f32(t, &feature.name, feature.kind == FeatureKind::Visual, device)
    }
}

/// Input `name`'s values `t` as f32 on `device`: camera images (`camera`) in uint8 scaled by 1/255, in
/// float checked to lie in [0, 1] ([`check_unit_images`]), and every value finite.
pub fn input_as_f32(t: &Tensor, name: &str, camera: bool, device: &Device) -> Result<Tensor> {
    let values = match (t.dtype(), camera) {
        (DType::U8, true) => (t.to_device(device)?.to_dtype(DType::F32)? / 255.0)?,
        _ => t.to_device(device)?.to_dtype(DType::F32)?,
    };
    // Integers are finite (and uint8 images in range) by their type: no reduction, no wait for a device.
    match (t.dtype().is_float(), camera) {
        (false, _) => {}
        (true, true) => check_unit_images(&values, name)?,
        (true, false) => check_finite(&values, &format!("'{name}'"))?,
    }
    Ok(values)
}

/// How far past [0, 1] a float camera image may reach: rounding and resampling overshoot a little, while the
/// usual mistakes (0–255 pixels as floats, images normalized with ImageNet's statistics) go far past it.
const IMAGE_RANGE_SLACK: f32 = 0.01;

/// Fails when the float camera images `images` hold a NaN or an infinity ([`check_finite`]) or leave
/// [0, 1], naming them `name`: such input would otherwise run, silently wrong.
pub fn check_unit_images(images: &Tensor, name: &str) -> Result<()> {
    let images = images.to_dtype(DType::F32)?;
    // One read back for the three, which on a GPU is one wait for the device instead of three per camera
    // and step.
    let summary = Tensor::stack(&[non_finite_sum(&images)?, images.min_all()?, images.max_all()?], 0)?.to_vec1::<f32>()?;
    let (finite, lo, hi) = (summary[0] == 0.0, summary[1], summary[2]);
    if !finite {
        return Err(non_finite(&format!("'{name}'")));
    }
    if lo < -IMAGE_RANGE_SLACK || hi > 1.0 + IMAGE_RANGE_SLACK {
        return Err(Error::Input(format!(
            "'{name}' holds float pixels from {lo} to {hi}; float camera images must lie in [0, 1] (send 0-255 pixels as uint8, and images before any normalization)"
        )));
    }
    Ok(())
}

/// Fails when `t` holds a NaN or an infinity, naming it as `what`.
pub fn check_finite(t: &Tensor, what: &str) -> Result<()> {
    if non_finite_sum(&t.to_dtype(DType::F32)?)?.to_scalar::<f32>()? == 0.0 {
        Ok(())
    } else {
        Err(non_finite(what))
    }
}

/// A scalar that is 0 exactly when every value of the f32 tensor `t` is finite: 0 · x is 0 for every finite
/// x and NaN for NaN and ±∞, so the sum is exact and cannot overflow (one reduction instead of a host copy).
fn non_finite_sum(t: &Tensor) -> Result<Tensor> {
    Ok(t.affine(0.0, 0.0)?.sum_all()?)
}

fn non_finite(what: &str) -> Error {
    Error::Input(format!("{what} contains NaN or infinite values"))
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

/// What a policy predicts for raw observations.
#[derive(Debug, Clone)]
pub struct Prediction {
    /// The un-normalized chunk `(B, chunk, A)`, in the robot's action space.
    pub actions: Tensor,
    /// How the mixture routed this chunk, for MAQ policies.
    pub routing: Option<Routing>,
}

/// A backbone's reference training recipe (optimizer, schedule, clipping, run length), which the command's
/// flags override.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainingRecipe {
    pub steps: usize,
    /// Learning rate of every group not named in `group_lr`.
    pub lr: f64,
    pub group_lr: BTreeMap<String, f64>,
    pub weight_decay: f64,
    /// Groups with a weight decay of their own (e.g. `no_decay` → 0 for norms, biases and gains).
    pub group_weight_decay: BTreeMap<String, f64>,
    pub adam: AdamWConfig,
    pub grad_clip_norm: Option<f64>,
    pub lr_schedule: LrSchedule,
}

impl TrainingRecipe {
    /// The recipe for a run of `steps` steps: a cosine schedule spans the run (its warm-up at most the run).
    pub fn for_steps(mut self, steps: usize) -> Self {
        self.steps = steps;
        if let LrSchedule::Cosine { warmup_steps, total_steps, .. } = &mut self.lr_schedule {
            *total_steps = steps;
            *warmup_steps = (*warmup_steps).min(steps);
        }
        self
    }
}

impl Default for TrainingRecipe {
    /// AdamW at 1e-4 with PyTorch's betas, no weight decay, the gradient norm clipped to 1, a constant rate,
    /// 10k steps: a start for a backbone without a published recipe.
    fn default() -> Self {
        Self {
            steps: 10_000,
            lr: 1e-4,
            group_lr: BTreeMap::new(),
            weight_decay: 0.0,
            group_weight_decay: BTreeMap::new(),
            adam: AdamWConfig::default(),
            grad_clip_norm: Some(1.0),
            lr_schedule: LrSchedule::Constant,
        }
    }
}

/// A backbone adapter: a policy whose action query comes from an injected [`QueryProvider`]. Every command
/// holds policies as `Box<dyn Policy>`: loading is the [`crate::Backbone`]'s.
pub trait Policy: Send + Sync {
    fn spec(&self) -> &PolicySpec;

    /// The provider that builds this policy's chunk query.
    fn query_provider(&self) -> &dyn QueryProvider;

    /// The device its weights are on, where its passes run.
    fn device(&self) -> &Device;

    /// Predicts the normalized chunk; when the batch carries targets, also the loss terms.
    fn forward(&self, batch: &Batch, mode: Mode) -> Result<PolicyOutput>;

    /// Maps a normalized chunk `(B, chunk, A)` to the robot's action space.
    fn unnormalize_actions(&self, actions: &Tensor) -> Result<Tensor>;

    /// The un-normalized chunk and its routing for raw observations (what eval, serve and infer call); a
    /// non-finite action is an error, never an output.
    fn predict(&self, batch: &Batch) -> Result<Prediction> {
        let out = crate::nn::cpu::on_pool(self.device(), || self.forward(batch, Mode::Eval))?;
        let actions = self.unnormalize_actions(&out.actions)?;
        check_finite(&actions, "the predicted action chunk").map_err(|_| {
            Error::Input(
                "the policy predicted NaN or infinite actions: the observations are finite but beyond the range it can handle".into(),
            )
        })?;
        Ok(Prediction { actions, routing: out.routing })
    }

    /// The trainable variables, grouped (frozen ones are not listed).
    fn trainable_groups(&self) -> Vec<TrainableGroup>;

    /// How this backbone is trained by default (its reference recipe).
    fn recipe(&self) -> TrainingRecipe {
        TrainingRecipe::default()
    }

    /// Writes the policy (weights, config, normalization stats) into `dir`, atomically per file; its
    /// backbone's [`crate::Backbone::load`] reads it back.
    fn save(&self, dir: &Path) -> Result<()>;

    /// For LoRA fine-tuned policies: writes the base weights with the adapters folded in (`--merge`) into
    /// `dir` and returns the files written.
    fn write_merged(&self, dir: &Path) -> Result<Vec<PathBuf>> {
        let _ = dir;
        Err(Error::Config(format!("this {} policy has no LoRA adapters to merge", self.spec().backbone)))
    }

    /// One line on the architecture, for reports (`ACT: width 64, 4 heads, ...`).
    fn describe(&self) -> String {
        format!("{} with {} queries", self.spec().backbone, self.query_provider().kind())
    }
}

/// Yields the training batch of a step. Implementations derive the batch from (seed, step) alone, so a
/// resumed run sees exactly the batches an uninterrupted one would.
pub trait BatchSource: Send {
    fn batch(&mut self, step: usize) -> Result<Batch>;
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `values` as input `kind` of shape (1, 2): the value [`Batch::input`] gives, or its error.
    fn input(kind: FeatureKind, values: Tensor) -> std::result::Result<Vec<f32>, String> {
        let feature = Feature { name: "observation.images.top".into(), kind, shape: vec![2] };
        let batch = Batch::new().with(&feature.name, values.reshape((1, 2)).unwrap());
        batch.input(&feature, &Device::Cpu).map(|t| t.flatten_all().unwrap().to_vec1().unwrap()).map_err(|e| e.to_string())
    }

    #[test]
    fn camera_images_are_scaled_and_checked() {
        let floats = |v: [f32; 2]| Tensor::new(&v, &Device::Cpu).unwrap();
        assert_eq!(input(FeatureKind::Visual, Tensor::new(&[0u8, 255], &Device::Cpu).unwrap()).unwrap(), [0.0, 1.0]);
        assert_eq!(input(FeatureKind::Visual, floats([0.25, 1.005])).unwrap(), [0.25, 1.005]);
        let e = input(FeatureKind::Visual, floats([0.0, 255.0])).unwrap_err();
        assert!(e.contains("from 0 to 255") && e.contains("[0, 1]"), "{e}");
        for bad in [f32::NAN, f32::INFINITY] {
            let e = input(FeatureKind::Visual, floats([bad, 0.5])).unwrap_err();
            assert!(e.contains("'observation.images.top' contains NaN or infinite values"), "{e}");
        }
        // Other inputs have no range, but must be finite.
        assert_eq!(input(FeatureKind::State, floats([300.0, -5.0])).unwrap(), [300.0, -5.0]);
        assert!(input(FeatureKind::State, floats([f32::NAN, 0.0])).unwrap_err().contains("NaN"));
    }
}
