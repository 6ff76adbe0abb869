//! `ClipRtPolicy`: the CLIP-RT+ network with its tokenizer and image pipeline, implementing [`maq::Policy`].
//!
//! Batches carry one camera image `observation.images.<cam>` `(B, 3, H, W)` in `[0, 1]` (the configured
//! camera, or whatever the batch's only camera is called), one task instruction per sample, and for training
//! `action (B, chunk, A)` with an optional `action_is_pad (B, chunk)`. Images of another size than the
//! tower's are resized (see [`crate::preprocess`]); OpenAI CLIP's mean / std are applied here. CLIP-RT+
//! regresses raw actions: there is no normalization, and [`ClipRtPolicy::predict`] returns the head's output.
//! The loss is CLIP-RT+'s masked L1 (the mean over the real, not padded, entries), named `l1`, plus
//! MAQ's `load_balance`. `observation.state` and `observation.environment_state` are accepted and not read.
//!
//! A saved policy directory holds `config.json` (the [`ClipRtConfig`], its `queries` recording the provider),
//! `model.safetensors` (open_clip's tensor names; MAQ under `action_queries.*`), `tokenizer.json`, and for a
//! LoRA fine-tuned policy `lora_adapter/` (PEFT), its weights file then holding only what trains in full.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use maq::params::is_under;
use maq::train::{masked_l1_loss, L1Reduction};
use maq::{
    Batch, ComputeDtype, Feature, FeatureKind, Mode, Policy, PolicyOutput, PolicySpec, QueryProvider, TrainableGroup, TrainingRecipe,
    ACTION_IS_PAD_KEY, ACTION_KEY,
};
use maq_lora::{LoraBuilder, LoraConfig, PeftAdapter};
use serde::{Deserialize, Serialize};

use crate::checkpoint::{ClipRtCheckpoint, ClipRtLoadOptions, TOKENIZER_FILE};
use crate::config::ClipRtConfig;
use crate::finetune::{
    frozen_f32_builder, seeded_base, trainable_builder, weight_decay_applies, BaseWeights, REFERENCE_BETAS, REFERENCE_EPS, REFERENCE_LR,
    REFERENCE_WARMUP_STEPS, REFERENCE_WEIGHT_DECAY,
};
use crate::model::{is_clip_rt_addition, ClipRtBuilders, ClipRtInputs, ClipRtModel, QUERY_PREFIX};
use crate::preprocess::{normalize_pixels, resize_images};
use crate::tokenizer::ClipTokenizer;
use crate::{Error, Result};

pub const CAMERA_PREFIX: &str = "observation.images.";
/// The camera name a policy reports when its config names none (LIBERO's in LeRobot datasets).
pub const DEFAULT_CAMERA: &str = "observation.images.image";
/// Dataset features CLIP-RT+ does not read (it sees no proprioception), accepted in batches.
const UNREAD_KEYS: [&str; 2] = ["observation.state", "observation.environment_state"];
pub const CONFIG_FILE: &str = "config.json";
pub const WEIGHTS_FILE: &str = "model.safetensors";
pub use maq_lora::ADAPTER_DIR as LORA_DIR;
const POLICY_TYPE: &str = "clip-rt";
/// The parameter group CLIP-RT+'s recipe does not decay.
const NO_DECAY: &str = "no_decay";
/// Steps of maq's default CLIP-RT+ run (the reference trains by epochs over LIBERO).
pub const RECIPE_STEPS: usize = 100_000;

/// What `config.json` of a saved policy holds.
#[derive(Debug, Serialize, Deserialize)]
struct SavedPolicy {
    #[serde(rename = "type")]
    kind: String,
    /// `placeholder` or `maq`, for readers of the file; `config.queries` has its settings.
    query_provider: String,
    config: ClipRtConfig,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    finetune: Option<SavedFinetune>,
}

/// A LoRA fine-tuned policy's frozen base, rebuilt on load.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct SavedFinetune {
    lora: LoraConfig,
    base: BaseWeights,
    #[serde(default)]
    base_dtype: ComputeDtype,
}

pub struct ClipRtPolicy {
    model: ClipRtModel,
    /// Where the network's tensors are: batches built on the host move here.
    device: Device,
    cfg: ClipRtConfig,
    tokenizer: ClipTokenizer,
    spec: PolicySpec,
    /// The trainable tensors: all of them in full training; LoRA and what trains in full when fine-tuned;
    /// none for a checkpoint loaded for inference.
    varmap: VarMap,
    finetune: Option<SavedFinetune>,
}

fn spec_of(cfg: &ClipRtConfig) -> PolicySpec {
    let s = cfg.vision.image_size;
    let camera = cfg.camera.clone().unwrap_or_else(|| DEFAULT_CAMERA.to_string());
    let inputs = vec![
        Feature { name: camera, kind: FeatureKind::Visual, shape: vec![3, s, s] },
        Feature { name: "task".into(), kind: FeatureKind::Language, shape: vec![] },
    ];
    PolicySpec { backbone: POLICY_TYPE.into(), inputs, action_dim: cfg.action_dim, chunk_size: cfg.chunk_size }
}

/// `cfg` for a dataset's features: its camera (the configured one, or the dataset's only one) and the width
/// of its `action`; the chunk stays as configured.
pub fn config_for_dataset(mut cfg: ClipRtConfig, features: &[Feature]) -> Result<ClipRtConfig> {
    let cameras: Vec<&str> = features.iter().filter(|f| f.kind == FeatureKind::Visual).map(|f| f.name.as_str()).collect();
    cfg.camera = Some(match (&cfg.camera, cameras.as_slice()) {
        (Some(c), _) if cameras.contains(&c.as_str()) => c.clone(),
        (Some(c), _) => return Err(Error::Config(format!("camera '{c}' is not among the dataset's cameras {cameras:?}"))),
        (None, [one]) => one.to_string(),
        (None, []) => return Err(Error::Config("CLIP-RT+ reads a camera image, and the dataset has none".into())),
        (None, many) => return Err(Error::Config(format!("CLIP-RT+ reads one camera; the dataset has {many:?}: choose one (camera)"))),
    });
    let action = features
        .iter()
        .find(|f| f.name == ACTION_KEY)
        .ok_or_else(|| Error::Config(format!("the dataset has no '{ACTION_KEY}' feature")))?;
    cfg.action_dim = action.shape.iter().product();
    cfg.validate()?;
    Ok(cfg)
}

impl ClipRtPolicy {
    fn assemble(
        model: ClipRtModel,
        tokenizer: ClipTokenizer,
        varmap: VarMap,
        finetune: Option<SavedFinetune>,
        device: &Device,
    ) -> Result<Self> {
        let cfg = model.config().clone();
        if tokenizer.vocab_size() > cfg.text.vocab_size {
            return Err(Error::Config(format!(
                "the tokenizer has {} tokens, more than the model's vocabulary of {}",
                tokenizer.vocab_size(),
                cfg.text.vocab_size
            )));
        }
        Ok(Self { spec: spec_of(&cfg), model, device: device.clone(), cfg, tokenizer, varmap, finetune })
    }

    /// A randomly initialized policy (weights from `seed`, every tensor an f32 variable), bundled tokenizer.
    pub fn new(cfg: ClipRtConfig, seed: u64, device: &Device) -> Result<Self> {
        Self::for_training(cfg, &BaseWeights::Seeded { seed }, seed, device)
    }

    /// A policy for full fine-tuning (CLIP-RT+'s recipe: everything trains, f32 variables): from a
    /// checkpoint's tensors where they have the shapes `cfg` builds (a plain OpenCLIP's towers; a CLIP-RT+
    /// checkpoint's decoder and head too), the rest — and everything for a seeded base — drawn from `seed`.
    pub fn for_training(cfg: ClipRtConfig, base: &BaseWeights, seed: u64, device: &Device) -> Result<Self> {
        let ckpt = base.open()?;
        let tokenizer = match &ckpt {
            Some(c) => c.tokenizer.clone(),
            None => ClipTokenizer::bundled()?,
        };
        let base_vb = ckpt.as_ref().map(|c| c.var_builder(DType::F32, device));
        let varmap = VarMap::new();
        let vb = trainable_builder(base_vb, &varmap, seed, device);
        let model = ClipRtModel::new(&cfg, ClipRtBuilders::single(vb), None)?;
        Self::assemble(model, tokenizer, varmap, None, device)
    }

    /// A policy for LoRA fine-tuning: the towers frozen in `base_dtype` (f32, bf16 or f16) with LoRA (`lora`,
    /// or `adapter`'s config and weights) on their linear layers; the decoder, head and queries train in full
    /// as f32 variables, from the base where it has them, else from `seed`.
    #[allow(clippy::too_many_arguments)]
    pub fn for_finetuning(
        cfg: ClipRtConfig,
        base: BaseWeights,
        base_dtype: ComputeDtype,
        lora: LoraConfig,
        adapter: Option<&PeftAdapter>,
        seed: u64,
        device: &Device,
    ) -> Result<Self> {
        let varmap = VarMap::new();
        let lora = match adapter {
            Some(a) => {
                maq::weights::insert_f32_vars(&varmap, &a.tensors)?;
                a.config.clone()
            }
            None => lora,
        };
        let policy = Self::build_finetuned(cfg, base, base_dtype, lora, varmap, seed, device)?;
        if let Some(a) = adapter {
            let unused = maq_lora::adapter_modules_not_built(&policy.varmap, a);
            if !unused.is_empty() {
                return Err(Error::Config(format!("{}: adapters for modules this model does not build: {unused:?}", a.dir.display())));
            }
        }
        Ok(policy)
    }

    fn build_finetuned(
        cfg: ClipRtConfig,
        base: BaseWeights,
        base_dtype: ComputeDtype,
        lora: LoraConfig,
        varmap: VarMap,
        seed: u64,
        device: &Device,
    ) -> Result<Self> {
        let (towers, base_f32, tokenizer) = match &base {
            BaseWeights::Seeded { seed } => (seeded_base(*seed, base_dtype.dtype(), device), None, ClipTokenizer::bundled()?),
            BaseWeights::Checkpoint { dir, preset } => {
                let c = BaseWeights::open_dir(dir, preset)?;
                (c.var_builder(base_dtype.dtype(), device), Some(c.var_builder(DType::F32, device)), c.tokenizer)
            }
        };
        let trainable = trainable_builder(base_f32, &varmap, seed, device);
        let builder = LoraBuilder::fresh(lora.clone(), trainable.clone())?;
        let model = ClipRtModel::new(&cfg, ClipRtBuilders { towers, trainable }, Some(&builder))?;
        Self::assemble(model, tokenizer, varmap, Some(SavedFinetune { lora, base, base_dtype }), device)
    }

    /// A CLIP-RT+ / OpenCLIP checkpoint directory (see [`crate::checkpoint`]) for inference on `device`: the
    /// towers in `dtype`, the decoder, head and queries in f32, all constants (memory-mapped safetensors
    /// stay mapped). A checkpoint without a decoder gets a random one (seed 0): check
    /// [`ClipRtCheckpoint::has_decoder`] first where that matters. Such a policy has no trainable variables
    /// and is not re-saved.
    pub fn from_checkpoint(dir: &Path, options: &ClipRtLoadOptions, dtype: ComputeDtype, device: &Device) -> Result<Self> {
        let ckpt = ClipRtCheckpoint::open(dir, options)?;
        let towers = ckpt.var_builder(dtype.dtype(), device);
        let trainable = frozen_f32_builder(ckpt.var_builder(DType::F32, device), 0, device);
        let model = ClipRtModel::new(&ckpt.config, ClipRtBuilders { towers, trainable }, None)?;
        Self::assemble(model, ckpt.tokenizer, VarMap::new(), None, device)
    }

    pub fn config(&self) -> &ClipRtConfig {
        &self.cfg
    }

    pub fn network(&self) -> &ClipRtModel {
        &self.model
    }

    pub fn tokenizer(&self) -> &ClipTokenizer {
        &self.tokenizer
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The trainable tensors by name (empty for a checkpoint loaded for inference).
    pub fn varmap(&self) -> &VarMap {
        &self.varmap
    }

    pub fn is_finetuned(&self) -> bool {
        self.finetune.is_some()
    }

    /// The LoRA matrices, keyed `<module path>.lora_{A,B}.weight` (empty unless fine-tuned).
    pub fn lora_tensors(&self) -> HashMap<String, Tensor> {
        maq_lora::adapter_tensors(&self.varmap)
    }

    /// The prompt ids of each instruction (`context_length` each).
    pub fn encode_instructions(&self, instructions: &[String]) -> Result<Vec<Vec<u32>>> {
        instructions
            .iter()
            .enumerate()
            .map(|(i, text)| {
                if text.trim().is_empty() {
                    return Err(Error::Input(format!("sample {i} has no task instruction (CLIP-RT+ is prompted with the episode's task)")));
                }
                self.tokenizer.encode(&self.cfg.prompt(text), self.cfg.text.context_length)
            })
            .collect()
    }
}

/// Batch reading: the camera, finite inputs, the loss.
impl ClipRtPolicy {
    /// The camera image of a batch: the configured camera, or the batch's only camera whatever its name.
    fn camera<'a>(&self, batch: &'a Batch) -> Result<(&'a str, &'a Tensor)> {
        let mut cameras: Vec<&'a String> = batch.tensors.keys().filter(|k| k.starts_with(CAMERA_PREFIX)).collect();
        cameras.sort();
        let configured = self.cfg.camera.as_ref().and_then(|c| batch.tensors.get_key_value(c)).map(|(k, _)| k.as_str());
        let name = match (configured, cameras.as_slice()) {
            (_, [one]) => one.as_str(),
            (Some(c), _) => c,
            (None, []) => return Err(Error::Input(format!("the batch has no camera image ('{CAMERA_PREFIX}<cam>')"))),
            (None, many) => {
                let want = self.cfg.camera.as_deref().map(|c| format!(" and none is '{c}'")).unwrap_or_default();
                return Err(Error::Input(format!("CLIP-RT+ reads one camera; the batch has {many:?}{want}")));
            }
        };
        Ok((name, &batch.tensors[name]))
    }

    /// `t` as f32 on the policy's device, checked as [`maq::Batch::input`] checks an input.
    fn finite(&self, name: &str, t: &Tensor) -> Result<Tensor> {
        Ok(maq::input_as_f32(t, name, name.starts_with(CAMERA_PREFIX), &self.device)?)
    }

    fn check_keys(&self, batch: &Batch) -> Result<()> {
        let mut extra: Vec<&String> = batch
            .tensors
            .keys()
            .filter(|k| !k.starts_with(CAMERA_PREFIX) && !UNREAD_KEYS.contains(&k.as_str()) && *k != ACTION_KEY && *k != ACTION_IS_PAD_KEY)
            .collect();
        extra.sort();
        if !extra.is_empty() {
            return Err(Error::Input(format!(
                "unexpected keys {extra:?}; CLIP-RT+ reads one '{CAMERA_PREFIX}<cam>' image, '{ACTION_KEY}' and '{ACTION_IS_PAD_KEY}' \
                 (and accepts {UNREAD_KEYS:?}, which datasets carry, without reading them)"
            )));
        }
        Ok(())
    }

    /// The normalized pixels `(B, 3, S, S)` of the batch's camera.
    fn pixels(&self, batch: &Batch) -> Result<Tensor> {
        let (name, image) = self.camera(batch)?;
        if image.rank() != 4 || image.dim(1)? != 3 {
            return Err(Error::Input(format!("'{name}' has shape {:?}, expected (B, 3, H, W)", image.dims())));
        }
        let b = batch.instructions.len();
        if image.dim(0)? != b {
            return Err(Error::Input(format!("'{name}' has {} images for {b} task instructions (one per sample)", image.dim(0)?)));
        }
        let image = resize_images(&self.finite(name, image)?, self.cfg.vision.image_size, self.cfg.resize_mode)?;
        normalize_pixels(&image, self.cfg.pixel_mean, self.cfg.pixel_std)
    }

    /// CLIP-RT+'s masked L1 of `actions` against the batch's targets.
    fn l1_loss(&self, batch: &Batch, actions: &Tensor) -> Result<Tensor> {
        let (b, k, a) = actions.dims3()?;
        let target = self.finite(ACTION_KEY, batch.get(ACTION_KEY)?)?;
        if target.dims() != [b, k, a] {
            return Err(Error::Input(format!("'{ACTION_KEY}' has shape {:?}, expected ({b}, {k}, {a})", target.dims())));
        }
        Ok(match batch.tensors.get(ACTION_IS_PAD_KEY) {
            Some(p) if p.dims() == [b, k] => {
                let valid = (1.0 - p.to_device(&self.device)?.to_dtype(DType::F32)?)?;
                masked_l1_loss(actions, &target, Some(&valid), L1Reduction::MeanOverValid)?
            }
            Some(p) => return Err(Error::Input(format!("'{ACTION_IS_PAD_KEY}' has shape {:?}, expected ({b}, {k})", p.dims()))),
            None => masked_l1_loss(actions, &target, None, L1Reduction::MeanOverAll)?,
        })
    }

    fn forward_inner(&self, batch: &Batch, mode: Mode) -> Result<PolicyOutput> {
        self.check_keys(batch)?;
        if batch.instructions.is_empty() {
            return Err(Error::Input("the batch has no task instructions (one per sample)".into()));
        }
        let pixel_values = self.pixels(batch)?;
        let token_ids = self.encode_instructions(&batch.instructions)?;
        let rng = mode.rng();
        let out = self.model.forward(
            &ClipRtInputs { pixel_values: &pixel_values, token_ids: &token_ids },
            mode.is_training().then_some(mode.step()),
            rng.as_ref(),
        )?;
        let mut losses = Vec::new();
        if batch.tensors.contains_key(ACTION_KEY) {
            losses.push(("l1".to_string(), self.l1_loss(batch, &out.actions)?));
            if let Some(aux) = &out.query.aux_loss {
                losses.push(("load_balance".to_string(), aux.clone()));
            }
        }
        Ok(PolicyOutput { actions: out.actions, routing: out.query.routing, losses })
    }

    /// `heads` (decoder and action head), `queries` (a mixture's queries and router), `backbone` (the
    /// towers; `lora` for a fine-tuned policy, whose towers are frozen) and `no_decay` (what CLIP-RT+'s
    /// recipe does not decay: tensors of rank < 2, norms, biases). Tensors the action path never reads
    /// ([`ClipRtModel::unused_prefixes`]) are left out: they would get no gradient.
    fn groups(&self) -> Vec<TrainableGroup> {
        let unused = self.model.unused_prefixes();
        let data = self.varmap.data().lock().expect("varmap lock");
        let mut names: Vec<&String> = data.keys().filter(|n| !unused.iter().any(|p| is_under(n, p))).collect();
        names.sort();
        let backbone = if self.is_finetuned() { "lora" } else { "backbone" };
        let mut groups: Vec<TrainableGroup> =
            [backbone, "heads", "queries", NO_DECAY].iter().map(|g| TrainableGroup { name: g.to_string(), vars: Vec::new() }).collect();
        for name in names {
            let group = if !weight_decay_applies(name, data[name].rank()) {
                3
            } else if is_under(name, QUERY_PREFIX) {
                2
            } else if is_clip_rt_addition(name) {
                1
            } else {
                0
            };
            groups[group].vars.push((name.clone(), data[name].clone()));
        }
        groups.retain(|g| !g.vars.is_empty());
        groups
    }
}

/// Saving and loading maq's own layout.
impl ClipRtPolicy {
    pub fn save_dir(&self, dir: &Path) -> Result<()> {
        if self.varmap.all_vars().is_empty() {
            return Err(Error::Config(
                "this policy's weights are a checkpoint's constants (from_checkpoint): keep that directory instead".into(),
            ));
        }
        std::fs::create_dir_all(dir).map_err(|e| maq::Error::io(dir, e))?;
        maq::io::save_safetensors(&maq_lora::non_adapter_tensors(&self.varmap), &dir.join(WEIGHTS_FILE))?;
        if let Some(ft) = &self.finetune {
            maq_lora::save_adapter(&dir.join(LORA_DIR), &ft.lora, Some(&ft.base.name()), &self.lora_tensors())?;
        }
        maq::io::write_atomic(&dir.join(TOKENIZER_FILE), self.tokenizer.json().as_bytes())?;
        let saved = SavedPolicy {
            kind: POLICY_TYPE.into(),
            query_provider: self.cfg.queries.kind().name().into(),
            config: self.cfg.clone(),
            finetune: self.finetune.clone(),
        };
        maq::io::write_json(&saved, &dir.join(CONFIG_FILE))?;
        Ok(())
    }

    /// Whether `dir` holds a policy [`ClipRtPolicy::save_dir`] wrote (`config.json` of type `clip-rt`).
    pub fn is_saved_policy(dir: &Path) -> bool {
        maq::io::read_json::<serde_json::Value>(&dir.join(CONFIG_FILE))
            .ok()
            .and_then(|v| v.get("type").and_then(|t| t.as_str()).map(|t| t == POLICY_TYPE))
            .unwrap_or(false)
    }

    /// The config of a saved policy directory.
    pub fn saved_config(dir: &Path) -> Result<ClipRtConfig> {
        Ok(read_saved(dir)?.config)
    }

    /// Reads a policy [`ClipRtPolicy::save_dir`] wrote: every tensor its config builds (what trains in full,
    /// for a fine-tuned one) must be in the file with its shape, and nothing else. A fine-tuned policy's
    /// towers are rebuilt from its base in the dtype it trained in.
    pub fn load_dir(dir: &Path, device: &Device) -> Result<Self> {
        Self::load_dir_with_base_dtype(dir, device, None)
    }

    /// [`ClipRtPolicy::load_dir`], a fine-tuned policy's towers in `base_dtype` when given.
    pub fn load_dir_with_base_dtype(dir: &Path, device: &Device, base_dtype: Option<ComputeDtype>) -> Result<Self> {
        let saved = read_saved(dir)?;
        let cfg = saved.config;
        let tokenizer = ClipTokenizer::from_file(&dir.join(TOKENIZER_FILE))?;
        let weights = load_checked(dir, &cfg, saved.finetune.is_some(), device)?;
        let varmap = VarMap::new();
        maq::weights::insert_f32_vars(&varmap, &weights)?;
        let Some(ft) = saved.finetune else {
            let vb = VarBuilder::from_varmap(&varmap, DType::F32, device);
            let model = ClipRtModel::new(&cfg, ClipRtBuilders::single(vb), None)?;
            return Self::assemble(model, tokenizer, varmap, None, device);
        };
        let adapter = maq_lora::load_adapter(&dir.join(LORA_DIR), device)?;
        if adapter.config.r != ft.lora.r || adapter.config.alpha != ft.lora.alpha {
            return Err(Error::Config(format!("{}: the adapter's r / alpha disagree with config.json's", dir.join(LORA_DIR).display())));
        }
        maq::weights::insert_f32_vars(&varmap, &adapter.tensors)?;
        let loaded = varmap.data().lock().expect("varmap lock").len();
        let mut policy = Self::build_finetuned(cfg, ft.base, base_dtype.unwrap_or(ft.base_dtype), ft.lora, varmap, 0, device)?;
        let built = policy.varmap.data().lock().expect("varmap lock").len();
        let unused = maq_lora::adapter_modules_not_built(&policy.varmap, &adapter);
        if built != loaded || !unused.is_empty() {
            return Err(Error::Config(format!(
                "{}: the adapter does not match the model: {} LoRA matrices missing, adapters for unknown modules {unused:?}",
                dir.join(LORA_DIR).display(),
                built.saturating_sub(loaded)
            )));
        }
        policy.tokenizer = tokenizer;
        Ok(policy)
    }
}

fn read_saved(dir: &Path) -> Result<SavedPolicy> {
    let saved: SavedPolicy = maq::io::read_json(&dir.join(CONFIG_FILE))?;
    if saved.kind != POLICY_TYPE {
        return Err(Error::Config(format!("{}: policy type '{}' is not {POLICY_TYPE}", dir.display(), saved.kind)));
    }
    Ok(saved)
}

/// `model.safetensors` of a saved policy, checked against what `cfg` builds (only what trains in full for a
/// fine-tuned policy): missing, unexpected, mis-shaped and non-finite tensors are errors naming the file.
fn load_checked(dir: &Path, cfg: &ClipRtConfig, finetuned: bool, device: &Device) -> Result<HashMap<String, Tensor>> {
    let path = dir.join(WEIGHTS_FILE);
    let weights = maq::io::load_safetensors(&path, device)?;
    let mut expected = crate::audit::count(cfg)?;
    if finetuned {
        expected = expected.filter(is_clip_rt_addition);
    }
    let mut problems: Vec<String> =
        expected.shapes().iter().filter(|(n, _)| !weights.contains_key(*n)).map(|(n, s)| format!("missing tensor '{n}' {s:?}")).collect();
    for (name, t) in &weights {
        match expected.shapes().get(name) {
            None => problems.push(format!("unexpected tensor '{name}'")),
            Some(s) if s.as_slice() != t.dims() => {
                problems.push(format!("tensor '{name}' has shape {:?}, the model expects {s:?}", t.dims()))
            }
            Some(_) if !t.to_dtype(DType::F32)?.sum_all()?.to_scalar::<f32>()?.is_finite() => {
                problems.push(format!("tensor '{name}' has NaN or infinite values"))
            }
            Some(_) => {}
        }
    }
    if problems.is_empty() {
        return Ok(weights);
    }
    problems.sort();
    let shown = problems.len().min(20);
    Err(Error::Checkpoint(format!("{}: {} tensor problem(s): {}", path.display(), problems.len(), problems[..shown].join("; "))))
}

impl Policy for ClipRtPolicy {
    fn spec(&self) -> &PolicySpec {
        &self.spec
    }

    fn query_provider(&self) -> &dyn QueryProvider {
        self.model.query_provider()
    }

    fn device(&self) -> &Device {
        &self.device
    }

    fn forward(&self, batch: &Batch, mode: Mode) -> maq::Result<PolicyOutput> {
        Ok(self.forward_inner(batch, mode)?)
    }

    /// CLIP-RT+ regresses raw actions: the head's output is the chunk.
    fn unnormalize_actions(&self, actions: &Tensor) -> maq::Result<Tensor> {
        Ok(actions.clone())
    }

    fn trainable_groups(&self) -> Vec<TrainableGroup> {
        self.groups()
    }

    /// CLIP-RT+'s LIBERO recipe: AdamW lr 5e-6, betas (0.9, 0.98), eps 1e-6, weight decay 0.1 except on
    /// `no_decay`, a linear warm-up of 1000 steps then cosine decay to 0 over the run, no gradient clipping.
    fn recipe(&self) -> TrainingRecipe {
        TrainingRecipe {
            steps: RECIPE_STEPS,
            lr: REFERENCE_LR,
            group_lr: Default::default(),
            weight_decay: REFERENCE_WEIGHT_DECAY,
            group_weight_decay: [(NO_DECAY.to_string(), 0.0)].into_iter().collect(),
            adam: maq::train::AdamWConfig { beta1: REFERENCE_BETAS.0, beta2: REFERENCE_BETAS.1, eps: REFERENCE_EPS },
            grad_clip_norm: None,
            lr_schedule: maq::LrSchedule::Cosine { warmup_steps: REFERENCE_WARMUP_STEPS, total_steps: RECIPE_STEPS, min_factor: 0.0 },
        }
    }

    fn save(&self, dir: &Path) -> maq::Result<()> {
        Ok(self.save_dir(dir)?)
    }

    fn describe(&self) -> String {
        let c = &self.cfg;
        let lora = self
            .finetune
            .as_ref()
            .map(|f| format!(", LoRA r = {} α = {} on {} towers", f.lora.r, f.lora.alpha, f.base_dtype))
            .unwrap_or_default();
        format!(
            "CLIP-RT+ ({}): {} px images, vision {} × {} layers, text and decoder {} × {} layers, chunk {} × {} actions, {} queries{lora}",
            c.model_name,
            c.vision.image_size,
            c.vision.width,
            c.vision.layers,
            c.text.width,
            c.text.layers,
            c.chunk_size,
            c.action_dim,
            c.queries.kind()
        )
    }
}
