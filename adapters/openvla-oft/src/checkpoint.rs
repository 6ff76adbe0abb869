//! Loading an OpenVLA-OFT checkpoint in its Hugging Face layout (`moojink/openvla-7b-oft-finetuned-libero-*`):
//!
//! - `config.json`: the `OpenVLAConfig` (`vision_backbone_id`, `text_config`, `pad_token_id`, `norm_stats`);
//! - `model-0000i-of-0000n.safetensors` + `model.safetensors.index.json`, or one `model.safetensors`:
//!   memory-mapped, bf16/f16/f32 converted to the requested dtype tensor by tensor when the model reads it
//!   (no conversion, hence no copy in another dtype, when the requested dtype is the stored one). The
//!   modules that train in full (action head, proprio projector, FiLM, queries) are always read in f32:
//!   they are small, and they are the f32 master weights of a fine-tuning run;
//!   OpenVLA-OFT's `finetune.py` saves these with the LoRA already **merged** into the base;
//! - `action_head--*_checkpoint.pt`, `proprio_projector--*_checkpoint.pt`: `torch.save` state dicts, DDP's
//!   `module.` prefix stripped, read as `action_head.*` / `proprio_projector.*`;
//! - `dataset_statistics.json` (else `config.json`'s `norm_stats`): per dataset the action/proprio bounds
//!   (q01/q99, or min/max for ALOHA) and mask, chosen by `unnorm_key`;
//! - `tokenizer.json` (Llama-2's tokenizer, read with the `tokenizers` crate);
//! - `lora_adapter/` (PEFT): the adapter relative to the *unmerged* base (`openvla/openvla-7b`). Since the
//!   shards already contain it, it is read and applied only on request (for shards that are the base);
//! - `vision_backbone--*_checkpoint.pt` (FiLM, the OFT+ ALOHA release): the whole FiLM-wrapped vision
//!   backbone, see [`read_film_backbone`]. Its presence turns FiLM on, and its tensors replace the shards'
//!   vision backbone.
//!
//! What `config.json` does not store comes from the tensors' shapes (widths, depths, patches, registers, the
//! vocabulary, key/value heads, the head's sizes, the proprio width) and, for the rest (ViT head counts, the
//! chunk length, the cameras), from a preset: given explicitly, or recognised from the action width as
//! OpenVLA-OFT's `constants.py` does (7 → LIBERO, 14 → ALOHA). Every missing, unexpected or mis-shaped tensor
//! is an error naming its file.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::{Path, PathBuf};

use candle_core::safetensors::MmapedSafetensors;
use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::VarBuilder;
use maq_lora::PeftAdapter;
use serde_json::Value;

use crate::config::{LlamaConfig, OftConfig, PromptTokens, VitConfig};
use crate::tokenizer::HfTokenizer;
use crate::{Error, Result};

pub const CONFIG_FILE: &str = "config.json";
pub const INDEX_FILE: &str = "model.safetensors.index.json";
pub const SINGLE_WEIGHTS_FILE: &str = "model.safetensors";
pub const STATISTICS_FILE: &str = "dataset_statistics.json";
pub const TOKENIZER_FILE: &str = "tokenizer.json";
pub const LORA_DIR: &str = "lora_adapter";
/// The pickle of the FiLM-wrapped vision backbone (`vision_backbone--*_checkpoint.pt`).
const FILM_PICKLE: &str = "vision_backbone";
/// The α that OpenVLA-OFT's FiLM inference (`openvla_utils._apply_film_to_vla`) gives its LoRA of rank r:
/// `lora_alpha = min(r, 16)`, as `finetune.py` trained it.
const FILM_LORA_ALPHA_CAP: usize = 16;
/// The only Prismatic vision backbone OpenVLA(-OFT) ships.
const FUSED_BACKBONE: &str = "dinosiglip-vit-so-224px";

fn file_error(path: &Path, message: impl std::fmt::Display) -> Error {
    Error::Checkpoint(format!("{}: {message}", path.display()))
}

/// What the Hugging Face files leave open, and which optional parts to use.
#[derive(Debug, Clone, Default)]
pub struct HfLoadOptions {
    /// Geometry the checkpoint does not store (ViT head counts, chunk length, cameras; not FiLM, which is on
    /// exactly when the checkpoint has its `vision_backbone--*_checkpoint.pt`). `None`: recognised
    /// from the action width (7 → [`OftConfig::libero`], 14 → [`OftConfig::aloha`]).
    pub preset: Option<OftConfig>,
    /// The dataset whose statistics un-normalize the actions; may be left out when there is only one.
    pub unnorm_key: Option<String>,
    /// Apply `lora_adapter/` on top of the shards. OpenVLA-OFT's shards are already merged: only set this
    /// for shards that are the base model.
    pub apply_lora_adapter: bool,
    /// Which statistics bound actions and proprio. `None`: by the action width, as `constants.py` picks
    /// its platform (14 → ALOHA's min/max, otherwise q01/q99).
    pub normalization: Option<BoundsNormalization>,
}

/// OpenVLA-OFT's `ACTION_PROPRIO_NORMALIZATION_TYPE`: `x_norm = 2 (x − low) / (high − low + 1e-8) − 1` with
/// `(low, high)` the q01/q99 (`BOUNDS_Q99`: LIBERO, Bridge) or the min/max (`BOUNDS`: ALOHA).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BoundsNormalization {
    Quantiles,
    MinMax,
}

impl BoundsNormalization {
    /// The platform default of `constants.py` for an action width.
    pub fn for_action_dim(action_dim: usize) -> Self {
        if action_dim == 14 {
            BoundsNormalization::MinMax
        } else {
            BoundsNormalization::Quantiles
        }
    }

    /// The statistics' names in `dataset_statistics.json` (and in [`maq::Normalizer`]).
    fn stat_names(self) -> (&'static str, &'static str) {
        match self {
            BoundsNormalization::Quantiles => ("q01", "q99"),
            BoundsNormalization::MinMax => ("min", "max"),
        }
    }

    fn norm_mode(self) -> maq::NormMode {
        match self {
            BoundsNormalization::Quantiles => maq::NormMode::Quantiles,
            BoundsNormalization::MinMax => maq::NormMode::MinMax,
        }
    }
}

/// The bounds of one feature (see [`BoundsNormalization`]), applied where `mask` is set; the other dims
/// (the gripper) pass unchanged.
#[derive(Debug, Clone, PartialEq)]
pub struct BoundsStats {
    pub low: Vec<f32>,
    pub high: Vec<f32>,
    pub mask: Vec<bool>,
}

/// The statistics of the dataset chosen by `unnorm_key`.
#[derive(Debug, Clone)]
pub struct DatasetStatistics {
    pub unnorm_key: String,
    pub normalization: BoundsNormalization,
    pub action: BoundsStats,
    pub proprio: Option<BoundsStats>,
}

/// Everything a checkpoint directory holds, ready to build [`crate::OftModel`] from.
pub struct OftCheckpoint {
    pub dir: PathBuf,
    pub config: OftConfig,
    /// The frozen weights under the names `OftModel::new` reads (shards + the two `.pt` modules).
    pub weights: VarBuilder<'static>,
    /// `lora_adapter/`, read when [`HfLoadOptions::apply_lora_adapter`] asks for it.
    pub lora_adapter: Option<PeftAdapter>,
    pub statistics: DatasetStatistics,
    pub tokenizer: HfTokenizer,
}

/// The tensors of a checkpoint: the memory-mapped shards plus the (small) pickled modules.
struct CheckpointTensors {
    shards: MmapedSafetensors,
    /// Tensor name → the file it is in, for error messages.
    file_of: HashMap<String, PathBuf>,
    pickled: HashMap<String, Tensor>,
    /// The FiLM vision backbone's pickle, where the vision tensors must come from.
    film_file: Option<PathBuf>,
}

impl CheckpointTensors {
    fn shape(&self, name: &str) -> Option<Vec<usize>> {
        if let Some(t) = self.pickled.get(name) {
            return Some(t.dims().to_vec());
        }
        self.file_of.contains_key(name).then(|| self.shards.get(name).ok().map(|v| v.shape().to_vec())).flatten()
    }

    fn names(&self) -> impl Iterator<Item = &String> {
        self.file_of.keys()
    }

    /// `name` on `dev`, in `dtype` for base weights and in f32 for the modules that train in full.
    fn load(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        let dtype = if crate::names::is_trained_in_full(name) { DType::F32 } else { dtype };
        let t = match self.pickled.get(name) {
            Some(t) => t.clone(),
            None => self.shards.load(name, dev).map_err(|e| e.context(format!("{}: tensor '{name}'", self.file(name))))?,
        };
        t.to_dtype(dtype)?.to_device(dev)
    }

    fn file(&self, name: &str) -> String {
        self.file_of.get(name).map(|p| p.display().to_string()).unwrap_or_else(|| "checkpoint".into())
    }
}

impl SimpleBackend for CheckpointTensors {
    fn get(&self, s: Shape, name: &str, _h: candle_nn::Init, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        match self.shape(name) {
            None => candle_core::bail!("the checkpoint has no tensor '{name}'"),
            Some(have) if have != s.dims() => {
                candle_core::bail!("{}: tensor '{name}' has shape {have:?}, the model expects {:?}", self.file(name), s.dims())
            }
            Some(_) => self.load(name, dtype, dev),
        }
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        self.load(name, dtype, dev)
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.pickled.contains_key(name) || self.file_of.contains_key(name)
    }
}

fn read_json(path: &Path) -> Result<Value> {
    let text = std::fs::read_to_string(path).map_err(|e| file_error(path, format!("cannot read: {e}")))?;
    serde_json::from_str(&text).map_err(|e| file_error(path, format!("invalid JSON: {e}")))
}

/// Memory-maps the shards the index names (or the single `model.safetensors`).
fn open_shards(dir: &Path) -> Result<(MmapedSafetensors, HashMap<String, PathBuf>)> {
    let index_path = dir.join(INDEX_FILE);
    let (files, expected): (Vec<PathBuf>, Option<BTreeMap<String, String>>) = if index_path.is_file() {
        let index = read_json(&index_path)?;
        let map = index.get("weight_map").and_then(Value::as_object).ok_or_else(|| file_error(&index_path, "no 'weight_map' object"))?;
        let mut weight_map = BTreeMap::new();
        for (name, file) in map {
            let file = file.as_str().ok_or_else(|| file_error(&index_path, format!("weight_map['{name}'] is not a file name")))?;
            weight_map.insert(name.clone(), file.to_string());
        }
        let files: BTreeSet<&String> = weight_map.values().collect();
        (files.into_iter().map(|f| dir.join(f)).collect(), Some(weight_map))
    } else if dir.join(SINGLE_WEIGHTS_FILE).is_file() {
        (vec![dir.join(SINGLE_WEIGHTS_FILE)], None)
    } else {
        return Err(file_error(dir, format!("neither {INDEX_FILE} nor {SINGLE_WEIGHTS_FILE} is there")));
    };
    for f in &files {
        if !f.is_file() {
            return Err(file_error(f, format!("missing (named by {INDEX_FILE})")));
        }
    }
    // SAFETY: the files are only read; a checkpoint changed while it is mapped is the caller's to avoid.
    let shards = unsafe { MmapedSafetensors::multi(&files) }.map_err(|e| Error::Checkpoint(format!("cannot read the weights: {e}")))?;
    let mut file_of = HashMap::new();
    for f in &files {
        // Each shard's header alone, to know which file holds which tensor.
        let single = unsafe { MmapedSafetensors::new(f) }.map_err(|e| file_error(f, e))?;
        for (name, _) in single.tensors() {
            if let Some(previous) = file_of.insert(name.clone(), f.clone()) {
                return Err(file_error(f, format!("tensor '{name}' is also in {}", previous.display())));
            }
        }
    }
    if let Some(weight_map) = expected {
        for (name, file) in &weight_map {
            match file_of.get(name) {
                Some(f) if f.ends_with(file) => {}
                Some(f) => return Err(file_error(&index_path, format!("tensor '{name}' is in {}, the index says {file}", f.display()))),
                None => return Err(file_error(&dir.join(file), format!("tensor '{name}' (listed in {INDEX_FILE}) is missing"))),
            }
        }
        if let Some(extra) = file_of.keys().find(|n| !weight_map.contains_key(*n)) {
            return Err(file_error(&file_of[extra], format!("tensor '{extra}' is not listed in {INDEX_FILE}")));
        }
    }
    Ok((shards, file_of))
}

/// The one file in `dir` whose name contains `pattern` and `checkpoint` and ends in `.pt`, as
/// OpenVLA-OFT's `find_checkpoint_file` picks it.
fn find_pickle(dir: &Path, pattern: &str) -> Result<Option<PathBuf>> {
    let mut found = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(|e| file_error(dir, format!("cannot list: {e}")))? {
        let path = entry.map_err(|e| file_error(dir, e))?.path();
        let name = path.file_name().and_then(|n| n.to_str()).unwrap_or_default();
        if name.contains(pattern) && name.contains("checkpoint") && name.ends_with(".pt") {
            found.push(path);
        }
    }
    found.sort();
    match found.len() {
        0 => Ok(None),
        1 => Ok(found.pop()),
        _ => Err(file_error(dir, format!("several {pattern} checkpoints: {found:?}"))),
    }
}

/// A `torch.save` state dict, DDP's `module.` stripped.
fn read_state_dict(path: &Path) -> Result<Vec<(String, Tensor)>> {
    let tensors = candle_core::pickle::read_all(path).map_err(|e| file_error(path, format!("cannot read the PyTorch state dict: {e}")))?;
    if tensors.is_empty() {
        return Err(file_error(path, "holds no tensors"));
    }
    Ok(tensors.into_iter().map(|(name, t)| (name.strip_prefix("module.").map(str::to_string).unwrap_or(name), t)).collect())
}

/// A `torch.save` state dict, DDP's `module.` stripped, under `prefix.`.
fn read_pickle(path: &Path, prefix: &str) -> Result<HashMap<String, Tensor>> {
    Ok(read_state_dict(path)?.into_iter().map(|(name, t)| (format!("{prefix}.{name}"), t)).collect())
}

/// `vision_backbone--*_checkpoint.pt` under the model's names, its LoRA merged.
///
/// OpenVLA-OFT's `finetune.py` wraps the model in PEFT (`get_peft_model`, all linear layers) and *then* wraps the
/// vision backbone in `FiLMedPrismaticVisionBackbone`, which puts each timm block under `block` beside its FiLM
/// `scale` / `shift` projections; with FiLM on it saves `vision_backbone.state_dict()` of that wrapper. The keys
/// are therefore `vision_backbone.{featurizer,fused_featurizer}.` followed by
/// - `blocks.N.block.<timm name>` inside the blocks, `blocks.N.{scale,shift}.{weight,bias}` for FiLM;
/// - for every linear layer, PEFT's `<module>.base_layer.{weight,bias}`, `<module>.lora_A.default.weight`
///   `(r, in)` and `<module>.lora_B.default.weight` `(out, r)`; the other tensors under their timm names.
///
/// Because the wrapper changed the vision modules' paths, the adapter saved beside it does not match them
/// when `finetune.py` merges it into the base for the shards: their vision backbone is the base's. Inference
/// (`openvla_utils._apply_film_to_vla`) rebuilds the same wrappers over the merged shards (a fresh LoRA of
/// rank r, α = min(r, 16), dropout 0) and loads this state dict strictly, so the vision backbone is entirely
/// this file's, its LoRA applied as `W x + (α / r) B A x`, which is the merged `(W + (α / r) B A) x` computed
/// here in f32 (the fresh LoRA on the LLM and projector starts with B = 0 and changes nothing).
fn read_film_backbone(path: &Path) -> Result<HashMap<String, Tensor>> {
    let err = |key: &str, message: &str| file_error(path, format!("'{key}': {message}"));
    let mut plain: HashMap<String, (String, Tensor)> = HashMap::new();
    // Module name (ours) → (key, lora_A) and (key, lora_B).
    let mut lora: BTreeMap<String, [Option<(String, Tensor)>; 2]> = BTreeMap::new();
    // Modules PEFT wrapped (`base_layer`): exactly those with a LoRA, as the strict load requires.
    let mut wrapped: BTreeMap<String, String> = BTreeMap::new();
    for (key, t) in read_state_dict(path)? {
        let Some(rest) = key.strip_prefix("vision_backbone.") else {
            return Err(err(&key, "not under vision_backbone. (the FiLM wrapper's state dict)"));
        };
        let tower = ["featurizer.", "fused_featurizer."].into_iter().find(|t| rest.starts_with(t));
        let Some(tower) = tower else { return Err(err(&key, "neither in featurizer nor in fused_featurizer")) };
        let mut name = rest[tower.len()..].to_string();
        // `blocks.N.block.X` → `blocks.N.X`; FiLM's `blocks.N.{scale,shift}` keep their names.
        if let Some(inner) = name.strip_prefix("blocks.") {
            let (index, after) = inner.split_once('.').ok_or_else(|| err(&key, "a block without a tensor name"))?;
            name = match after.strip_prefix("block.") {
                Some(timm) => format!("blocks.{index}.{timm}"),
                None if ["scale.", "shift."].iter().any(|f| after.starts_with(f)) => name,
                None => return Err(err(&key, "a block tensor outside FiLMedVisionTransformerBlock's block/scale/shift")),
            };
        }
        let ours = format!("vision_backbone.{tower}{name}");
        let side = if let Some(m) = ours.strip_suffix(".lora_A.default.weight") {
            Some((m.to_string(), 0))
        } else {
            ours.strip_suffix(".lora_B.default.weight").map(|m| (m.to_string(), 1))
        };
        if let Some((module, side)) = side {
            lora.entry(module).or_default()[side] = Some((key, t));
            continue;
        }
        if ours.contains(".lora_") {
            return Err(err(&key, "a LoRA tensor other than lora_A / lora_B of the 'default' adapter"));
        }
        let ours = match ours.split_once(".base_layer.") {
            Some((module, param)) => {
                wrapped.insert(module.to_string(), key.clone());
                format!("{module}.{param}")
            }
            None => ours,
        };
        if let Some((other, _)) = plain.insert(ours.clone(), (key.clone(), t)) {
            return Err(err(&key, &format!("maps to '{ours}', as '{other}' does")));
        }
    }
    if let Some((module, key)) = wrapped.iter().find(|(m, _)| !lora.contains_key(*m)) {
        return Err(err(key, &format!("'{module}' is PEFT-wrapped but has no lora_A / lora_B")));
    }
    let mut rank = None;
    for (module, [a, b]) in lora {
        let (Some((a_key, a)), Some((b_key, b))) = (a, b) else {
            return Err(file_error(path, format!("the LoRA of '{module}' lacks its lora_A or lora_B")));
        };
        let weight = format!("{module}.weight");
        let Some((w_key, w)) = plain.get(&weight).filter(|_| wrapped.contains_key(&module)) else {
            return Err(err(&a_key, &format!("a LoRA without its base layer '{module}.base_layer.weight'")));
        };
        let (out, inp) = w.dims2().map_err(|_| err(w_key, "not a linear weight"))?;
        let r = a.dim(0).map_err(|e| err(&a_key, &e.to_string()))?;
        if a.dims() != [r, inp] || b.dims() != [out, r] {
            return Err(err(&a_key, &format!("LoRA shapes {:?} / {:?} do not fit the weight {:?}", a.dims(), b.dims(), w.dims())));
        }
        // One rank for the whole model: the reference's strict load into a LoRA of `--lora_rank` needs it.
        if *rank.get_or_insert(r) != r {
            return Err(err(&a_key, &format!("rank {r}, while other LoRA tensors have rank {}", rank.unwrap_or(r))));
        }
        let scale = FILM_LORA_ALPHA_CAP.min(r) as f64 / r as f64;
        let f32 = |t: &Tensor, key: &str| t.to_dtype(DType::F32).map_err(|e| err(key, &e.to_string()));
        let merged = (f32(w, w_key)? + (f32(&b, &b_key)?.matmul(&f32(&a, &a_key)?)? * scale)?)?;
        let w_key = w_key.clone();
        plain.insert(weight, (w_key, merged));
    }
    Ok(plain.into_iter().map(|(name, (_, t))| (name, t)).collect())
}

/// Number of `<prefix>.<i>.` blocks among `names`.
fn count_blocks<'a>(names: impl Iterator<Item = &'a String>, prefix: &str) -> usize {
    let p = format!("{prefix}.");
    names
        .filter_map(|n| n.strip_prefix(&p).and_then(|rest| rest.split('.').next()).and_then(|i| i.parse::<usize>().ok()))
        .max()
        .map_or(0, |m| m + 1)
}

struct ShapeReader<'a> {
    tensors: &'a CheckpointTensors,
}

impl ShapeReader<'_> {
    fn dims(&self, name: &str, rank: usize) -> Result<Vec<usize>> {
        match self.tensors.shape(name) {
            Some(d) if d.len() == rank => Ok(d),
            Some(d) => Err(Error::Checkpoint(format!("{}: tensor '{name}' has shape {d:?}, expected rank {rank}", self.tensors.file(name)))),
            None => Err(Error::Checkpoint(format!("the checkpoint has no tensor '{name}' (looked in the shards and the .pt modules)"))),
        }
    }

    /// One timm ViT's geometry from its tensors; head count, activation and normalization from `base`.
    fn vit(&self, prefix: &str, base: &VitConfig) -> Result<VitConfig> {
        let pos = self.dims(&format!("{prefix}.pos_embed"), 3)?;
        let patch = self.dims(&format!("{prefix}.patch_embed.proj.weight"), 4)?;
        let fc1 = self.dims(&format!("{prefix}.blocks.0.mlp.fc1.weight"), 2)?;
        let (width, num_patches, patch_size) = (pos[2], pos[1], patch[2]);
        let grid = (num_patches as f64).sqrt().round() as usize;
        if grid * grid != num_patches || patch[1] != 3 {
            return Err(Error::Checkpoint(format!("{prefix}: {num_patches} position embeddings are not a square grid of 3-channel patches")));
        }
        let reg_tokens = match self.tensors.shape(&format!("{prefix}.reg_token")) {
            Some(d) => d.get(1).copied().unwrap_or(0),
            None => 0,
        };
        let has = |n: &str| self.tensors.contains_tensor(&format!("{prefix}.{n}"));
        Ok(VitConfig {
            image_size: grid * patch_size,
            patch_size,
            width,
            depth: count_blocks(self.tensors.names(), &format!("{prefix}.blocks")),
            mlp_hidden: fc1[0],
            class_token: has("cls_token"),
            reg_tokens,
            layer_scale: has("blocks.0.ls1.scale_factor"),
            attention_pool: has("attn_pool.latent"),
            ..base.clone()
        })
    }
}

/// `text_config` over transformers' `LlamaConfig` defaults (what `from_pretrained` uses for absent fields),
/// with the sizes the tensors fix.
fn llama_config(text: Option<&Value>, shapes: &ShapeReader) -> Result<LlamaConfig> {
    let embed = shapes.dims("language_model.model.embed_tokens.weight", 2)?;
    let gate = shapes.dims("language_model.model.layers.0.mlp.gate_proj.weight", 2)?;
    let k_proj = shapes.dims("language_model.model.layers.0.self_attn.k_proj.weight", 2)?;
    let get = |k: &str| text.and_then(|t| t.get(k));
    let heads = get("num_attention_heads").and_then(Value::as_u64).unwrap_or(32) as usize;
    let (vocab_size, hidden_size) = (embed[0], embed[1]);
    if heads == 0 || hidden_size % heads != 0 {
        return Err(Error::Checkpoint(format!("{CONFIG_FILE}: {heads} attention heads do not divide the hidden size {hidden_size}")));
    }
    let head_dim = hidden_size / heads;
    Ok(LlamaConfig {
        hidden_size,
        intermediate_size: gate[0],
        num_hidden_layers: count_blocks(shapes.tensors.names(), "language_model.model.layers"),
        num_attention_heads: heads,
        num_key_value_heads: k_proj[0] / head_dim,
        vocab_size,
        rms_norm_eps: get("rms_norm_eps").and_then(Value::as_f64).unwrap_or(1e-6),
        rope_theta: get("rope_theta").and_then(Value::as_f64).unwrap_or(10000.0),
        max_position_embeddings: get("max_position_embeddings").and_then(Value::as_u64).unwrap_or(2048) as usize,
    })
}

fn bounds_stats(path: &Path, key: &str, v: &Value, normalization: BoundsNormalization) -> Result<BoundsStats> {
    let floats = |stat: &str| -> Result<Vec<f32>> {
        let arr = v.get(stat).and_then(Value::as_array).ok_or_else(|| file_error(path, format!("'{key}.{stat}' is missing")))?;
        arr.iter()
            .map(|x| x.as_f64().map(|f| f as f32).ok_or_else(|| file_error(path, format!("'{key}.{stat}' holds a non-number {x}"))))
            .collect()
    };
    let (lo, hi) = normalization.stat_names();
    let (low, high) = (floats(lo)?, floats(hi)?);
    let mask = match v.get("mask").and_then(Value::as_array) {
        Some(m) => m.iter().map(|x| x.as_bool().ok_or_else(|| file_error(path, format!("'{key}.mask' holds a non-boolean {x}")))).collect::<Result<Vec<_>>>()?,
        None => vec![true; low.len()],
    };
    if high.len() != low.len() || mask.len() != low.len() {
        return Err(file_error(path, format!("'{key}': {lo}, {hi} and mask have {}, {} and {} entries", low.len(), high.len(), mask.len())));
    }
    if low.iter().chain(&high).any(|x| !x.is_finite()) {
        return Err(file_error(path, format!("'{key}' has a non-finite {lo}/{hi}")));
    }
    Ok(BoundsStats { low, high, mask })
}

/// `dataset_statistics.json` (or `config.json`'s `norm_stats`), the dataset chosen as OpenVLA's
/// `_check_unnorm_key` does.
fn read_statistics(dir: &Path, config: &Value, unnorm_key: Option<&str>, normalization: BoundsNormalization) -> Result<DatasetStatistics> {
    let path = dir.join(STATISTICS_FILE);
    let (path, all) = if path.is_file() {
        let v = read_json(&path)?;
        (path, v)
    } else {
        let p = dir.join(CONFIG_FILE);
        match config.get("norm_stats") {
            Some(v) if v.is_object() => (p, v.clone()),
            _ => return Err(file_error(&path, format!("missing, and {CONFIG_FILE} has no norm_stats: actions cannot be un-normalized"))),
        }
    };
    let datasets = all.as_object().ok_or_else(|| file_error(&path, "not a JSON object of datasets"))?;
    let keys: Vec<&String> = datasets.keys().collect();
    let key = match unnorm_key {
        Some(k) if datasets.contains_key(k) => k.to_string(),
        Some(k) => return Err(file_error(&path, format!("unnorm_key '{k}' is not among the datasets {keys:?}"))),
        None if keys.len() == 1 => keys[0].clone(),
        None => return Err(file_error(&path, format!("statistics of several datasets: choose one with unnorm_key from {keys:?}"))),
    };
    let entry = &datasets[&key];
    let action = entry.get("action").ok_or_else(|| file_error(&path, format!("'{key}' has no 'action' statistics")))?;
    let action = bounds_stats(&path, &format!("{key}.action"), action, normalization)?;
    let proprio = match entry.get("proprio") {
        Some(p) => Some(bounds_stats(&path, &format!("{key}.proprio"), p, normalization)?),
        None => None,
    };
    Ok(DatasetStatistics { unnorm_key: key, normalization, action, proprio })
}

/// The preset for what the files do not say, as `constants.py` picks its platform.
fn platform_preset(action_dim: usize) -> Result<OftConfig> {
    match action_dim {
        7 => Ok(OftConfig::libero()),
        14 => Ok(OftConfig::aloha()),
        a => Err(Error::Checkpoint(format!(
            "the action head predicts {a}-d actions, which is neither LIBERO (7) nor ALOHA (14): pass a preset for the \
             chunk length, cameras and ViT head counts"
        ))),
    }
}

/// The files of a checkpoint repository that [`load_checkpoint`] reads.
pub const CHECKPOINT_FILES: [&str; 10] = [
    CONFIG_FILE,
    INDEX_FILE,
    "model*.safetensors",
    STATISTICS_FILE,
    "tokenizer*",
    "special_tokens_map.json",
    "action_head--*checkpoint.pt",
    "proprio_projector--*checkpoint.pt",
    "vision_backbone--*checkpoint.pt",
    "lora_adapter/*",
];

/// Whether `dir` holds an OpenVLA checkpoint in the Hugging Face layout (`config.json` with
/// `model_type: "openvla"`), as opposed to a policy `maq` saved.
pub fn is_hf_checkpoint(dir: &Path) -> bool {
    let Ok(text) = std::fs::read_to_string(dir.join(CONFIG_FILE)) else { return false };
    serde_json::from_str::<Value>(&text).ok().and_then(|v| v.get("model_type").and_then(Value::as_str).map(|t| t == "openvla")).unwrap_or(false)
}

/// A checkpoint directory whose config has been derived and whose tensors have been checked against it.
struct OpenedCheckpoint {
    hf_config: Value,
    config: OftConfig,
    tensors: CheckpointTensors,
    tokenizer: HfTokenizer,
}

/// The [`OftConfig`] of a checkpoint directory (config.json, tensor shapes, tokenizer, preset), its tensors
/// checked against it; for audits, without the statistics or loading any weights.
pub fn read_config(dir: &Path, options: &HfLoadOptions) -> Result<OftConfig> {
    Ok(open_checkpoint(dir, options)?.config)
}

fn open_checkpoint(dir: &Path, options: &HfLoadOptions) -> Result<OpenedCheckpoint> {
    if !dir.is_dir() {
        return Err(file_error(dir, "not a checkpoint directory"));
    }
    let config_path = dir.join(CONFIG_FILE);
    let hf = read_json(&config_path)?;
    let model_type = hf.get("model_type").and_then(Value::as_str).unwrap_or("");
    if !matches!(model_type, "openvla" | "prismatic") {
        return Err(file_error(&config_path, format!("model_type '{model_type}' is not an OpenVLA checkpoint (openvla)")));
    }
    let backbone = hf.get("vision_backbone_id").and_then(Value::as_str).unwrap_or("");
    if backbone != FUSED_BACKBONE {
        return Err(file_error(&config_path, format!("vision_backbone_id '{backbone}' is not supported (only {FUSED_BACKBONE})")));
    }
    if let Some(p) = find_pickle(dir, "noisy_action_projector")? {
        return Err(file_error(&p, "the diffusion head checkpoints are not supported yet"));
    }

    let (shards, mut file_of) = open_shards(dir)?;
    let mut pickled = HashMap::new();
    let head_path = find_pickle(dir, "action_head")?.ok_or_else(|| file_error(dir, "no action_head--*_checkpoint.pt (the L1 regression head)"))?;
    for (path, prefix) in [(Some(head_path), "action_head"), (find_pickle(dir, "proprio_projector")?, "proprio_projector")] {
        let Some(path) = path else { continue };
        for (name, t) in read_pickle(&path, prefix)? {
            if let Some(other) = file_of.insert(name.clone(), path.clone()) {
                return Err(file_error(&path, format!("tensor '{name}' is also in {}", other.display())));
            }
            pickled.insert(name, t);
        }
    }
    let film_file = find_pickle(dir, FILM_PICKLE)?;
    if let Some(path) = &film_file {
        let vision = read_film_backbone(path)?;
        // The reference loads this state dict strictly over the shards' vision backbone: every vision tensor
        // of the shards must be in it, with the same shape, and the file's replace them.
        let mut shard_vision: Vec<&String> = file_of.keys().filter(|n| n.starts_with("vision_backbone.")).collect();
        shard_vision.sort();
        for name in shard_vision {
            let stored = shards.get(name).map_err(|e| file_error(&file_of[name], e))?.shape().to_vec();
            match vision.get(name) {
                None => return Err(file_error(path, format!("no tensor for '{name}' (the vision backbone is loaded whole from this file)"))),
                Some(t) if t.dims() != stored => {
                    return Err(file_error(path, format!("'{name}' has shape {:?}, {} holds {stored:?}", t.dims(), file_of[name].display())))
                }
                Some(_) => {}
            }
        }
        for (name, t) in vision {
            file_of.insert(name.clone(), path.clone());
            pickled.insert(name, t);
        }
    }
    let tensors = CheckpointTensors { shards, file_of, pickled, film_file };
    let shapes = ShapeReader { tensors: &tensors };

    let head_out = shapes.dims("action_head.model.fc2.weight", 2)?;
    let head_in = shapes.dims("action_head.model.fc1.weight", 2)?;
    let action_dim = head_out[0];
    let preset = match &options.preset {
        Some(p) => p.clone(),
        None => platform_preset(action_dim)?,
    };
    let llm = llama_config(hf.get("text_config"), &shapes)?;
    if head_in[1] != action_dim * llm.hidden_size {
        return Err(Error::Checkpoint(format!(
            "{}: action_head.model.fc1 reads {} features, not action_dim × hidden = {action_dim} × {}",
            tensors.file("action_head.model.fc1.weight"),
            head_in[1],
            llm.hidden_size
        )));
    }
    let proprio_dim = match tensors.shape("proprio_projector.fc1.weight") {
        Some(d) if d.len() == 2 => Some(d[1]),
        Some(d) => return Err(Error::Checkpoint(format!("proprio_projector.fc1.weight has shape {d:?}, expected 2-d"))),
        None => None,
    };
    let tokenizer_path = dir.join(TOKENIZER_FILE);
    let tokenizer = HfTokenizer::from_file(&tokenizer_path)?;
    let token = |t: &str| tokenizer.token_id(t).ok_or_else(|| file_error(&tokenizer_path, format!("has no '{t}' token")));
    let pad_token_id = match hf.get("pad_token_id").and_then(Value::as_u64) {
        Some(p) => p as u32,
        None => token("<PAD>")?,
    };
    let config = OftConfig {
        dino: shapes.vit("vision_backbone.featurizer", &preset.dino)?,
        siglip: shapes.vit("vision_backbone.fused_featurizer", &preset.siglip)?,
        llm,
        proprio_dim,
        action_dim,
        head_hidden_dim: head_in[0],
        head_blocks: count_blocks(tensors.names(), "action_head.model.mlp_resnet_blocks"),
        // FiLM is what the checkpoint holds (its vision_backbone pickle), whatever the preset says.
        use_film: tensors.film_file.is_some(),
        prompt: PromptTokens {
            bos_token_id: token("<s>")?,
            stop_token_id: token("</s>")?,
            pad_token_id,
            // Llama's empty piece that training prompts end with (29871 in Llama-2's vocabulary).
            prompt_suffix_token_id: tokenizer.token_id("▁"),
        },
        queries: maq::QueryConfig::Placeholder { learned_pad: false },
        ..preset
    };
    config.validate().map_err(|e| file_error(&config_path, e))?;
    if let Some(sizes) = hf.get("image_sizes").and_then(Value::as_array) {
        if sizes.iter().any(|s| s.as_u64() != Some(config.dino.image_size as u64)) {
            return Err(file_error(&config_path, format!("image_sizes {sizes:?} disagree with the {} px the position embeddings imply", config.dino.image_size)));
        }
    }
    if tokenizer.vocab_size() > config.llm.vocab_size {
        return Err(file_error(&tokenizer_path, format!("{} tokens, more than the model's vocabulary of {}", tokenizer.vocab_size(), config.llm.vocab_size)));
    }
    check_tensors(&config, &tensors)?;
    Ok(OpenedCheckpoint { hf_config: hf, config, tensors, tokenizer })
}

/// Reads an OpenVLA-OFT checkpoint directory: its config, the frozen weights as a [`VarBuilder`] in `dtype`
/// on `device` (memory-mapped; the modules trained in full in f32), the LoRA adapter when asked for, the chosen dataset's statistics and the
/// tokenizer. Every tensor the config implies must be there with its shape, and nothing else.
pub fn load_checkpoint(dir: &Path, options: &HfLoadOptions, dtype: DType, device: &Device) -> Result<OftCheckpoint> {
    let OpenedCheckpoint { hf_config: hf, config, tensors, tokenizer } = open_checkpoint(dir, options)?;
    let action_dim = config.action_dim;
    let proprio_dim = config.proprio_dim;

    let normalization = options.normalization.unwrap_or_else(|| BoundsNormalization::for_action_dim(action_dim));
    let statistics = read_statistics(dir, &hf, options.unnorm_key.as_deref(), normalization)?;
    if statistics.action.low.len() != action_dim {
        return Err(file_error(&dir.join(STATISTICS_FILE), format!("'{}' action statistics have {} dims, the head predicts {action_dim}", statistics.unnorm_key, statistics.action.low.len())));
    }
    if let (Some(p), Some(s)) = (proprio_dim, &statistics.proprio) {
        if s.low.len() != p {
            return Err(file_error(&dir.join(STATISTICS_FILE), format!("'{}' proprio statistics have {} dims, the projector reads {p}", statistics.unnorm_key, s.low.len())));
        }
    }
    if proprio_dim.is_some() && statistics.proprio.is_none() {
        return Err(file_error(&dir.join(STATISTICS_FILE), format!("'{}' has no proprio statistics, yet the checkpoint has a proprio projector", statistics.unnorm_key)));
    }
    // The merged shards need nothing from the adapter, so it is read only when it is to be applied.
    let lora_dir = dir.join(LORA_DIR);
    let lora_adapter = match (options.apply_lora_adapter, lora_dir.is_dir()) {
        (false, _) => None,
        // finetune.py saved that adapter from the FiLM-wrapped model: its vision keys name no module of the
        // unwrapped one, and the vision LoRA is already in the vision_backbone pickle.
        (true, true) if config.use_film => {
            return Err(file_error(&lora_dir, "cannot be applied to a FiLM checkpoint: its vision LoRA comes from the vision_backbone pickle, and the shards are merged"))
        }
        (true, true) => Some(maq_lora::load_adapter(&lora_dir, device)?),
        (true, false) => return Err(file_error(&lora_dir, "missing, yet applying the LoRA adapter was asked for")),
    };
    let weights = VarBuilder::from_backend(Box::new(tensors), dtype, device.clone());
    Ok(OftCheckpoint { dir: dir.to_path_buf(), config, weights, lora_adapter, statistics, tokenizer })
}

/// A checkpoint's frozen weights (memory-mapped, in `dtype` on `device`), without its statistics or adapter:
/// what a fine-tuning run builds on, bringing its own statistics and training its own adapter.
pub fn load_base_weights(dir: &Path, options: &HfLoadOptions, dtype: DType, device: &Device) -> Result<VarBuilder<'static>> {
    let OpenedCheckpoint { tensors, .. } = open_checkpoint(dir, options)?;
    Ok(VarBuilder::from_backend(Box::new(tensors), dtype, device.clone()))
}

/// Compares the files' tensors with what `config` builds: missing, unexpected and mis-shaped names.
fn check_tensors(config: &OftConfig, tensors: &CheckpointTensors) -> Result<()> {
    let expected = crate::audit::count(config, None)?;
    let mut problems = Vec::new();
    for (name, shape) in expected.shapes() {
        match tensors.shape(name) {
            None => match tensors.film_file.as_ref().filter(|_| name.starts_with("vision_backbone.")) {
                Some(film) => problems.push(format!("{}: missing tensor '{name}' {shape:?}", film.display())),
                None => problems.push(format!("missing tensor '{name}' {shape:?}")),
            },
            Some(have) if &have != shape => problems.push(format!("{}: tensor '{name}' has shape {have:?}, expected {shape:?}", tensors.file(name))),
            Some(_) => {}
        }
    }
    let mut unexpected: Vec<&String> = tensors.names().filter(|n| !expected.shapes().contains_key(*n)).collect();
    unexpected.sort();
    for name in unexpected {
        problems.push(format!("{}: unexpected tensor '{name}'", tensors.file(name)));
    }
    if problems.is_empty() {
        return Ok(());
    }
    let shown = problems.len().min(20);
    Err(Error::Checkpoint(format!("{} tensor problem(s): {}{}", problems.len(), problems[..shown].join("; "), if shown < problems.len() { "; …" } else { "" })))
}

impl DatasetStatistics {
    /// A [`maq::Normalizer`] with OpenVLA-OFT's bounds (LeRobot's `QUANTILES` or `MIN_MAX`) for the action
    /// and the state. Unmasked dims (the gripper) get the bounds (−1, 1), on which the formula is the identity,
    /// as OpenVLA-OFT leaves them; OFT's `+ 1e-8` on the range is below f32 resolution for real ranges.
    pub fn normalizer(&self, cfg: &OftConfig, device: &Device) -> Result<maq::Normalizer> {
        let mut stats = HashMap::new();
        let mut insert = |feature: &str, s: &BoundsStats| -> Result<()> {
            let pick = |v: &[f32], identity: f32| -> Vec<f32> { v.iter().zip(&s.mask).map(|(x, m)| if *m { *x } else { identity }).collect() };
            let (lo, hi) = self.normalization.stat_names();
            stats.insert(format!("{feature}.{lo}"), Tensor::new(pick(&s.low, -1.0), device)?);
            stats.insert(format!("{feature}.{hi}"), Tensor::new(pick(&s.high, 1.0), device)?);
            Ok(())
        };
        insert(crate::names::ACTION_KEY, &self.action)?;
        let mode = self.normalization.norm_mode();
        let mut map = BTreeMap::from([("ACTION".to_string(), mode)]);
        if let Some(p) = &self.proprio {
            insert(crate::names::STATE_KEY, p)?;
            map.insert("STATE".to_string(), mode);
        }
        Ok(maq::Normalizer::new(1e-8, map, &crate::spec::features(cfg), &stats)?)
    }
}
