//! `OftPolicy`: the OpenVLA-OFT network with its normalization and tokenizer, implementing [`maq::Policy`].
//!
//! Batches carry one `(B, 3, H, W)` image in `[0, 1]` per configured camera (already resized and
//! center-cropped to the towers' size), `observation.state (B, P)`, the task instructions, and for
//! training `action (B, chunk, A)` (+ optional `action_is_pad (B, chunk)`).

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use maq::params::is_under;
use maq::train::{masked_l1_loss, L1Reduction};
use maq::{
    Batch, ComputeDtype, Feature, FeatureKind, Mode, NormMode, Normalizer, Policy, PolicyOutput, PolicySpec, QueryProvider, TrainableGroup,
    TrainingRecipe, ACTION_IS_PAD_KEY,
};
use maq_lora::{LoraBuilder, LoraConfig, PeftAdapter};
use serde::{Deserialize, Serialize};

use crate::checkpoint::{load_checkpoint, HfLoadOptions};
use crate::config::OftConfig;
use crate::finetune::{finetune_var_builder, prepare_cameras, BaseWeights, FrozenTensors};
use crate::model::{fuse_camera_images, OftInputs, OftModel};
use crate::names::{is_film, is_trained_in_full, QUERY_PREFIX};
use crate::spec::spec_of;
use crate::tokenizer::{ByteLevelTokenizer, PromptTokenizer};
use crate::{Error, Result};

// The batch keys live in the leaf `names` (the checkpoint's statistics use them too); kept at their old paths.
pub use crate::names::{ACTION_KEY, STATE_KEY};
const CONFIG_FILE: &str = "config.json";
const WEIGHTS_FILE: &str = "model.safetensors";
const STATS_FILE: &str = "normalizer.safetensors";
/// OpenVLA-OFT's training length (steps).
pub const RECIPE_STEPS: usize = 150_000;
/// Largest merged shard (Hugging Face's default `max_shard_size` is 5 GB; OpenVLA ships four ~4 GB shards).
const MERGED_SHARD_BYTES: usize = 4_000_000_000;
/// The PEFT adapter directory of a fine-tuned policy.
pub use maq_lora::ADAPTER_DIR as LORA_DIR;

/// What `config.json` of a saved policy holds.
#[derive(Debug, Serialize, Deserialize)]
struct SavedPolicy {
    #[serde(rename = "type")]
    kind: String,
    config: OftConfig,
    tokenizer: String,
    norm_eps: f64,
    norm_map: BTreeMap<String, NormMode>,
    /// Set for a LoRA fine-tuned policy: its weights file then holds only the modules trained in full, the
    /// adapter is in `lora_adapter/`, and the base weights are rebuilt from here.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    finetune: Option<SavedFinetune>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
struct SavedFinetune {
    lora: LoraConfig,
    base: BaseWeights,
    /// The dtype the base was trained in, which reloading rebuilds it in (f32 for policies saved before it was recorded).
    #[serde(default)]
    base_dtype: ComputeDtype,
}

/// What a LoRA fine-tuned policy keeps besides its trainable variables.
struct Finetune {
    lora: LoraConfig,
    base: BaseWeights,
    base_dtype: ComputeDtype,
    /// The base tensors the network reads (for `--merge`).
    frozen: FrozenTensors,
}

pub struct OftPolicy {
    model: OftModel,
    /// Where the network's tensors are: batches (built on the host by datasets and clients) move here.
    device: Device,
    cfg: OftConfig,
    normalizer: Normalizer,
    tokenizer: Box<dyn PromptTokenizer>,
    spec: PolicySpec,
    /// The trainable tensors: all of them for a fully trained policy; for a fine-tuned one the LoRA
    /// matrices and the modules trained in full (the base is not in here).
    varmap: VarMap,
    finetune: Option<Finetune>,
}

impl OftPolicy {
    fn from_varmap(
        cfg: OftConfig,
        normalizer: Normalizer,
        tokenizer: Box<dyn PromptTokenizer>,
        varmap: VarMap,
        vb: VarBuilder,
    ) -> Result<Self> {
        let device = vb.device().clone();
        let model = OftModel::new(&cfg, vb, None)?;
        Ok(Self { spec: spec_of(&cfg), model, device, cfg, normalizer, tokenizer, varmap, finetune: None })
    }

    /// A policy for LoRA fine-tuning on top of frozen base weights: `base_vb` serves the base tensors in
    /// the names [`OftModel::new`] reads (a checkpoint's, or [`BaseWeights::var_builder`]'s) and in the
    /// dtype the base computes in (its builder's: f32, bf16 or f16), and `base` says where they came from.
    /// LoRA (`lora`, on all linear layers), FiLM, the proprio projector, the action head and the query
    /// provider train, as f32 variables; they start from `adapter` / the base weights where those hold
    /// them, and from `seed` otherwise.
    #[allow(clippy::too_many_arguments)]
    pub fn for_finetuning(
        cfg: OftConfig,
        normalizer: Normalizer,
        tokenizer: Box<dyn PromptTokenizer>,
        base_vb: VarBuilder<'static>,
        base: BaseWeights,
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
        let policy = Self::build_finetuned(cfg, normalizer, tokenizer, base_vb, base, lora, varmap, seed, device)?;
        if let Some(a) = adapter {
            let unused = maq_lora::adapter_modules_not_built(&policy.varmap, a);
            if !unused.is_empty() {
                return Err(Error::Config(format!("{}: adapters for modules this model does not build: {unused:?}", a.dir.display())));
            }
        }
        Ok(policy)
    }

    /// Builds a fine-tuned network over `base_vb`; variables already in `varmap` are used as they are.
    #[allow(clippy::too_many_arguments)]
    fn build_finetuned(
        cfg: OftConfig,
        normalizer: Normalizer,
        tokenizer: Box<dyn PromptTokenizer>,
        base_vb: VarBuilder<'static>,
        base: BaseWeights,
        lora: LoraConfig,
        varmap: VarMap,
        seed: u64,
        device: &Device,
    ) -> Result<Self> {
        let base_dtype = ComputeDtype::try_from(base_vb.dtype())?;
        let trainable = maq::params::seeded_var_builder(&varmap, seed, DType::F32, device);
        let (vb, frozen) = finetune_var_builder(base_vb, trainable.clone(), &varmap, device);
        let builder = LoraBuilder::fresh(lora.clone(), trainable)?;
        let model = OftModel::new(&cfg, vb, Some(&builder))?;
        let finetune = Some(Finetune { lora, base, base_dtype, frozen });
        Ok(Self { spec: spec_of(&cfg), model, device: device.clone(), cfg, normalizer, tokenizer, varmap, finetune })
    }

    /// Whether this policy is LoRA fine-tuned over frozen base weights.
    pub fn is_finetuned(&self) -> bool {
        self.finetune.is_some()
    }

    /// The LoRA matrices, keyed `<module path>.lora_{A,B}.weight` (empty unless fine-tuned).
    pub fn lora_tensors(&self) -> HashMap<String, Tensor> {
        maq_lora::adapter_tensors(&self.varmap)
    }

    /// The base weights with every LoRA adapter folded in (`W + (α/r) · B A`), by checkpoint name: what
    /// `--merge` writes. Only for fine-tuned policies.
    pub fn merged_base_weights(&self) -> Result<BTreeMap<String, Tensor>> {
        let ft = self.finetune.as_ref().ok_or_else(|| Error::Config("merge: this policy is not LoRA fine-tuned".into()))?;
        let lora = self.lora_tensors();
        let scale = ft.lora.scale();
        let frozen = ft.frozen.lock().expect("frozen lock");
        let mut out = BTreeMap::new();
        for (name, w) in frozen.iter() {
            let merged = match name
                .strip_suffix(".weight")
                .map(|m| (lora.get(&format!("{m}.lora_A.weight")), lora.get(&format!("{m}.lora_B.weight"))))
            {
                Some((Some(a), Some(b))) => (w.to_dtype(DType::F32)? + (b.matmul(a)? * scale)?)?.to_dtype(w.dtype())?,
                _ => w.clone(),
            };
            out.insert(name.clone(), merged);
        }
        Ok(out)
    }

    /// A randomly initialized policy (weights from `seed`) with the byte-level stand-in tokenizer.
    pub fn new(cfg: OftConfig, normalizer: Normalizer, seed: u64, device: &Device) -> Result<Self> {
        let tokenizer = Box::new(ByteLevelTokenizer::new(&cfg.prompt, cfg.llm.vocab_size)?);
        let varmap = VarMap::new();
        let vb = maq::params::seeded_var_builder(&varmap, seed, DType::F32, device);
        Self::from_varmap(cfg, normalizer, tokenizer, varmap, vb)
    }

    /// An OpenVLA-OFT checkpoint in its Hugging Face layout (see [`crate::checkpoint`]) for inference on
    /// `device`, the base in `dtype` (f32; bf16 keeps released shards as stored) and the heads in f32:
    /// actions and proprio normalized with the chosen dataset's bounds and mask,
    /// prompts tokenized by the checkpoint's `tokenizer.json`, the LoRA adapter applied when asked for. Its
    /// weights are constants (memory-mapped on CPU): such a policy has no trainable variables and is not
    /// re-saved by [`Policy::save`].
    pub fn from_hf_checkpoint(dir: &Path, options: &HfLoadOptions, dtype: ComputeDtype, device: &Device) -> Result<Self> {
        let ckpt = load_checkpoint(dir, options, dtype.dtype(), device)?;
        let lora = match (&ckpt.lora_adapter, options.apply_lora_adapter) {
            (Some(adapter), true) => Some(maq_lora::LoraBuilder::from_adapter(adapter, DType::F32, device)?),
            _ => None,
        };
        let model = OftModel::new(&ckpt.config, ckpt.weights.clone(), lora.as_ref())?;
        if let Some(lora) = &lora {
            lora.finish()?;
        }
        let normalizer = ckpt.statistics.normalizer(&ckpt.config, device)?;
        let cfg = ckpt.config;
        let tokenizer = Box::new(ckpt.tokenizer);
        Ok(Self { spec: spec_of(&cfg), model, device: device.clone(), cfg, normalizer, tokenizer, varmap: VarMap::new(), finetune: None })
    }

    /// The features a policy of `cfg` normalizes, for building its [`Normalizer`].
    pub fn features(cfg: &OftConfig) -> Vec<Feature> {
        crate::spec::features(cfg)
    }

    pub fn network(&self) -> &OftModel {
        &self.model
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The base frozen tensors a fine-tuned policy was built on, by name (empty unless fine-tuned): shared
    /// with the network, not copied.
    pub fn frozen_base_tensors(&self) -> BTreeMap<String, Tensor> {
        self.finetune.as_ref().map(|ft| ft.frozen.lock().expect("frozen lock").clone()).unwrap_or_default()
    }

    pub fn config(&self) -> &OftConfig {
        &self.cfg
    }

    /// Every tensor of the network by name.
    pub fn varmap(&self) -> &VarMap {
        &self.varmap
    }

    /// A feature of the spec by name (cameras, state), for [`Batch::input`].
    fn feature(&self, name: &str) -> Result<&Feature> {
        self.spec.input(name).ok_or_else(|| Error::Config(format!("the policy spec has no input '{name}'")))
    }

    fn forward_inner(&self, batch: &Batch, mode: Mode) -> Result<PolicyOutput> {
        // Camera images of another size are brought to the towers' size first (OpenVLA-OFT's resize).
        let batch = &prepare_cameras(&self.cfg, batch.clone())?;
        self.spec.check_batch(batch)?;
        let b = batch.instructions.len();
        let mut images = Vec::with_capacity(self.cfg.num_images());
        for camera in &self.cfg.cameras {
            images.push(batch.input(self.feature(camera)?, &self.device)?);
        }
        let pixel_values = fuse_camera_images(&self.cfg, &images)?; // (B, 6·n, S, S)
        let proprio = match self.cfg.proprio_dim {
            Some(_) => {
                let state = self.normalizer.normalize(STATE_KEY, &batch.input(self.feature(STATE_KEY)?, &self.device)?)?;
                // OpenVLA-OFT clips bounds-normalized proprio to [-1, 1] (training data and `normalize_proprio`).
                match self.normalizer.norm_map().get("STATE") {
                    Some(NormMode::MinMax | NormMode::Quantiles) => Some(state.clamp(-1f32, 1f32)?),
                    _ => Some(state),
                }
            }
            None => None,
        };
        let prompt_ids = batch.instructions.iter().map(|i| self.tokenizer.encode_prompt(i)).collect::<Result<Vec<_>>>()?;
        let inputs = OftInputs { pixel_values: &pixel_values, proprio: proprio.as_ref(), prompt_ids: &prompt_ids };
        let rng = mode.rng();
        let out = self.model.forward(&inputs, mode.is_training().then_some(mode.step()), rng.as_ref())?;

        let mut losses = Vec::new();
        if batch.tensors.contains_key(ACTION_KEY) {
            let (k, a) = (self.cfg.chunk_size, self.cfg.action_dim);
            let target = Feature { name: ACTION_KEY.into(), kind: FeatureKind::Action, shape: vec![k, a] };
            let target = self.normalizer.normalize(ACTION_KEY, &batch.input(&target, &self.device)?)?;
            let l1 = match batch.tensors.get(ACTION_IS_PAD_KEY) {
                Some(p) if p.dims() == [b, k] => {
                    let valid = (1.0 - p.to_device(&self.device)?.to_dtype(DType::F32)?)?;
                    masked_l1_loss(&out.actions, &target, Some(&valid), L1Reduction::MeanOverValid)?
                }
                Some(p) => return Err(Error::Input(format!("'action_is_pad' has shape {:?}, expected ({b}, {k})", p.dims()))),
                // OpenVLA-OFT's loss: the mean absolute error over the whole chunk.
                None => masked_l1_loss(&out.actions, &target, None, L1Reduction::MeanOverAll)?,
            };
            losses.push(("l1".to_string(), l1));
            if let Some(aux) = &out.query.aux_loss {
                losses.push(("load_balance".to_string(), aux.clone()));
            }
        }
        Ok(PolicyOutput { actions: out.actions, routing: out.query.routing, losses })
    }

    /// The un-normalized chunk `(B, chunk, A)` for raw observations.
    pub fn predict_chunk(&self, batch: &Batch) -> Result<Tensor> {
        Ok(Policy::predict(self, batch)?.actions)
    }

    fn save_dir(&self, dir: &Path) -> Result<()> {
        if self.varmap.all_vars().is_empty() {
            return Err(Error::Config(
                "this policy's weights are a checkpoint's constants (from_hf_checkpoint): keep that directory instead".into(),
            ));
        }
        std::fs::create_dir_all(dir).map_err(|e| maq::Error::io(dir, e))?;
        maq::io::save_safetensors(&maq_lora::non_adapter_tensors(&self.varmap), &dir.join(WEIGHTS_FILE))?;
        if let Some(ft) = &self.finetune {
            maq_lora::save_adapter(&dir.join(LORA_DIR), &ft.lora, Some(&ft.base.name()), &self.lora_tensors())?;
        }
        maq::io::save_safetensors(&self.normalizer.flat_stats(), &dir.join(STATS_FILE))?;
        let saved = SavedPolicy {
            kind: "openvla-oft".into(),
            config: self.cfg.clone(),
            tokenizer: self.tokenizer.kind().into(),
            norm_eps: self.normalizer.eps(),
            norm_map: self.normalizer.norm_map().clone(),
            finetune: self.finetune.as_ref().map(|ft| SavedFinetune {
                lora: ft.lora.clone(),
                base: ft.base.clone(),
                base_dtype: ft.base_dtype,
            }),
        };
        maq::io::write_json(&saved, &dir.join(CONFIG_FILE))?;
        Ok(())
    }

    /// The model config of a policy directory written by [`Policy::save`].
    pub fn saved_config(dir: &Path) -> Result<OftConfig> {
        let saved: SavedPolicy = maq::io::read_json(&dir.join(CONFIG_FILE))?;
        Ok(saved.config)
    }

    /// Reads a policy written by [`Policy::save`]: every tensor the config builds must be in the file with
    /// its shape, and nothing else. A fine-tuned policy's base is rebuilt in the dtype it was trained in.
    pub fn load_dir(dir: &Path, device: &Device) -> Result<Self> {
        Self::load_dir_with_base_dtype(dir, device, None)
    }

    /// [`OftPolicy::load_dir`], a fine-tuned policy's base rebuilt in `base_dtype` when given (e.g. a run
    /// trained in f32, served in bf16); ignored for policies without a frozen base.
    pub fn load_dir_with_base_dtype(dir: &Path, device: &Device, base_dtype: Option<ComputeDtype>) -> Result<Self> {
        let saved: SavedPolicy = maq::io::read_json(&dir.join(CONFIG_FILE))?;
        if saved.kind != "openvla-oft" {
            return Err(Error::Config(format!("{}: policy type '{}' is not openvla-oft", dir.display(), saved.kind)));
        }
        let cfg = saved.config;
        // A fine-tuned policy's tokenizer is its base's; a policy trained here from scratch uses the stand-in.
        let tokenizer: Box<dyn PromptTokenizer> = match &saved.finetune {
            Some(ft) => ft.base.tokenizer(&cfg)?,
            None if saved.tokenizer == "byte_level" => Box::new(ByteLevelTokenizer::new(&cfg.prompt, cfg.llm.vocab_size)?),
            None => return Err(Error::Config(format!("{}: tokenizer '{}' is not supported (byte_level)", dir.display(), saved.tokenizer))),
        };
        let weights_path = dir.join(WEIGHTS_FILE);
        let mut expected = crate::audit::count(&cfg, None)?;
        if saved.finetune.is_some() {
            expected = expected.filter(is_trained_in_full);
        }
        // The header against the config first: nothing of the config's size is read before they agree.
        let header = maq::SafetensorsHeader::read(&weights_path)?;
        maq::weights::compare_shapes(&weights_path, expected.shapes(), &header.shapes(), "", &|_| false)?;
        let weights = maq::io::load_safetensors(&weights_path, device)?;
        maq::weights::check_finite(&weights_path, &weights)?;
        let varmap = VarMap::new();
        maq::weights::insert_f32_vars(&varmap, &weights)?;
        let stats = maq::io::load_safetensors(&dir.join(STATS_FILE), device)?;
        let normalizer = Normalizer::new(saved.norm_eps, saved.norm_map, &Self::features(&cfg), &stats)?;
        let Some(ft) = saved.finetune else {
            let vb = VarBuilder::from_varmap(&varmap, DType::F32, device);
            return Self::from_varmap(cfg, normalizer, tokenizer, varmap, vb);
        };
        // Fine-tuned: the adapter joins the trained modules; the base is rebuilt from where it came from.
        let adapter = maq_lora::load_adapter(&dir.join(LORA_DIR), device)?;
        if adapter.config.r != ft.lora.r || adapter.config.alpha != ft.lora.alpha {
            return Err(Error::Config(format!(
                "{}: the adapter has r = {}, alpha = {} but the policy config says r = {}, alpha = {}",
                dir.join(LORA_DIR).display(),
                adapter.config.r,
                adapter.config.alpha,
                ft.lora.r,
                ft.lora.alpha
            )));
        }
        maq::weights::check_finite(&dir.join(LORA_DIR), &adapter.tensors)?;
        maq::weights::insert_f32_vars(&varmap, &adapter.tensors)?;
        let loaded = varmap.data().lock().expect("varmap lock").len();
        let base_vb = ft.base.var_builder(base_dtype.unwrap_or(ft.base_dtype).dtype(), device)?;
        let policy = Self::build_finetuned(cfg, normalizer, tokenizer, base_vb, ft.base, ft.lora, varmap, 0, device)?;
        // Building must have found every LoRA matrix in the file and created nothing new.
        let built = policy.varmap.data().lock().expect("varmap lock").len();
        let unused = maq_lora::adapter_modules_not_built(&policy.varmap, &adapter);
        if built != loaded || !unused.is_empty() {
            return Err(Error::Config(format!(
                "{}: the adapter does not match the model: {} LoRA matrices missing, adapters for unknown modules {unused:?}",
                dir.join(LORA_DIR).display(),
                built - loaded.min(built)
            )));
        }
        Ok(policy)
    }
}

impl Policy for OftPolicy {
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

    fn unnormalize_actions(&self, actions: &Tensor) -> maq::Result<Tensor> {
        self.normalizer.unnormalize(ACTION_KEY, actions)
    }

    /// `heads` (FiLM, proprio projector, action head), `queries` (the provider) and `backbone` (vision,
    /// projector, LLM) or, fine-tuned, `lora`. Tensors the action path never reads (see
    /// [`OftModel::unused_prefixes`]) are left out: they would get no gradient.
    fn trainable_groups(&self) -> Vec<TrainableGroup> {
        let unused = self.model.unused_prefixes();
        let data = self.varmap.data().lock().expect("varmap lock");
        let mut names: Vec<&String> = data.keys().filter(|n| !unused.iter().any(|p| is_under(n, p))).collect();
        names.sort();
        let mut groups: Vec<TrainableGroup> = [if self.is_finetuned() { "lora" } else { "backbone" }, "heads", "queries"]
            .iter()
            .map(|g| TrainableGroup { name: g.to_string(), vars: Vec::new() })
            .collect();
        for name in names {
            let group = if is_under(name, QUERY_PREFIX) {
                2
            } else if is_film(name) || is_under(name, "proprio_projector") || is_under(name, "action_head") {
                1
            } else {
                0
            };
            groups[group].vars.push((name.clone(), data[name].clone()));
        }
        groups
    }

    /// OpenVLA-OFT's recipe: AdamW lr 5e-4 (PyTorch's weight decay 0.01), ×0.1 once at 100k of 150k steps,
    /// the global gradient norm clipped to 1.
    fn recipe(&self) -> TrainingRecipe {
        TrainingRecipe {
            steps: RECIPE_STEPS,
            lr: 5e-4,
            group_lr: Default::default(),
            weight_decay: 0.01,
            group_weight_decay: Default::default(),
            adam: maq::train::AdamWConfig::default(),
            grad_clip_norm: Some(1.0),
            lr_schedule: maq::LrSchedule::StepDecay { step_size: 100_000, gamma: 0.1 },
        }
    }

    fn save(&self, dir: &Path) -> maq::Result<()> {
        Ok(self.save_dir(dir)?)
    }

    /// The base with LoRA folded in, as safetensors shards of at most 4 GB (+ index).
    fn write_merged(&self, dir: &Path) -> maq::Result<Vec<std::path::PathBuf>> {
        Ok(crate::finetune::write_shards(dir, &self.merged_base_weights()?, MERGED_SHARD_BYTES)?)
    }

    fn describe(&self) -> String {
        let c = &self.cfg;
        let lora = self
            .finetune
            .as_ref()
            .map(|f| format!(", LoRA r = {} α = {} over a frozen {} base", f.lora.r, f.lora.alpha, f.base_dtype))
            .unwrap_or_default();
        format!(
            "OpenVLA-OFT: {} camera(s) at {} px, LLM width {} × {} layers, chunk {} × {} actions, {} queries{lora}",
            c.cameras.len(),
            c.dino.image_size,
            c.llm.hidden_size,
            c.llm.num_hidden_layers,
            c.chunk_size,
            c.action_dim,
            c.queries.kind()
        )
    }
}
