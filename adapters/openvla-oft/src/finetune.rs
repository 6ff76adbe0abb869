//! LoRA fine-tuning of OpenVLA-OFT: the base network stays frozen and is never copied; what trains is
//! LoRA on every linear layer (towers, projector, LLM), the proprio projector, the action head, FiLM and
//! the query provider (placeholders or MAQ) — OpenVLA-OFT's recipe.
//!
//! The network is built once on a [`VarBuilder`] whose backend routes each tensor by name: the trainable
//! modules become variables in the policy's `VarMap` (initialized from the base weights when those hold
//! them, e.g. a released OFT checkpoint's action head), everything else is read from the base builder as
//! a constant (a memory-mapped checkpoint, or seeded random weights for the presets). Nothing frozen is a
//! `Var`, so no optimizer state and no gradient is ever allocated for the 7 B base weights.
//!
//! The base keeps the dtype its builder serves (bf16 for a bf16 checkpoint read with `dtype = bf16`: no
//! f32 copy of 7 B weights), while every trainable tensor — LoRA matrices and the modules trained in full
//! — is an f32 variable (the master weights AdamW updates).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use candle_core::{DType, Device, Shape, Tensor, Var};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder, VarMap};
use maq::params::is_under;
use maq::Batch;
use serde::{Deserialize, Serialize};

use crate::config::OftConfig;
use crate::names::LORA_PREFIX;
use crate::{Error, Result};

// Defined in the leaf `names` (loading and the policy sort tensors by them too); kept at their old paths.
pub use crate::names::{is_lora, is_trained_in_full};

/// Where the frozen base weights of a fine-tuned policy come from; saved with the policy so that it can
/// be rebuilt (resume, inference) without copying the base.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum BaseWeights {
    /// Random weights drawn by [`maq::params::seeded_frozen_builder`] with this seed (the presets).
    Seeded { seed: u64 },
    /// A Hugging Face OpenVLA(-OFT) checkpoint directory, and the preset for what its files do not store.
    Checkpoint {
        dir: PathBuf,
        #[serde(default)]
        preset: Option<String>,
    },
}

impl BaseWeights {
    /// How a checkpoint base is read (its geometry and weights; a fine-tuning run brings its own statistics
    /// and adapter).
    fn load_options(preset: &Option<String>) -> Result<crate::HfLoadOptions> {
        Ok(crate::HfLoadOptions { preset: preset.as_deref().map(OftConfig::preset).transpose()?, ..Default::default() })
    }

    /// The builder over the frozen base weights in `dtype` on `device`, in the names [`crate::OftModel::new`]
    /// reads. Seeded weights are drawn in f32 on the host (reproducibly) and cast; a checkpoint's are read
    /// in `dtype` from its memory-mapped shards.
    pub fn var_builder(&self, dtype: DType, device: &Device) -> Result<VarBuilder<'static>> {
        match self {
            BaseWeights::Seeded { seed } => Ok(maq::params::seeded_frozen_builder(*seed, dtype, device)),
            BaseWeights::Checkpoint { dir, preset } => {
                crate::checkpoint::load_base_weights(dir, &Self::load_options(preset)?, dtype, device)
            }
        }
    }

    /// The prompt tokenizer that goes with the base: the byte-level stand-in for random weights, the
    /// checkpoint's `tokenizer.json` otherwise.
    pub fn tokenizer(&self, cfg: &OftConfig) -> Result<Box<dyn crate::PromptTokenizer>> {
        Ok(match self {
            BaseWeights::Seeded { .. } => Box::new(crate::ByteLevelTokenizer::new(&cfg.prompt, cfg.llm.vocab_size)?),
            BaseWeights::Checkpoint { dir, .. } => {
                Box::new(crate::tokenizer::HfTokenizer::from_file(&dir.join(crate::checkpoint::TOKENIZER_FILE))?)
            }
        })
    }

    /// For `adapter_config.json`'s `base_model_name_or_path`.
    pub fn name(&self) -> String {
        match self {
            BaseWeights::Seeded { seed } => format!("maq-random-base-seed-{seed}"),
            BaseWeights::Checkpoint { dir, .. } => dir.display().to_string(),
        }
    }
}

/// The base tensors a fine-tuned network was built from, by name (shared, not copied: a `Tensor` is a
/// reference to its storage).
pub type FrozenTensors = Arc<Mutex<BTreeMap<String, Tensor>>>;

/// Routes each tensor the model asks for: trained-in-full modules to `trainable` (variables in `varmap`),
/// the rest to the frozen `base`, remembering what it served for merging.
struct FinetuneBackend {
    base: VarBuilder<'static>,
    trainable: VarBuilder<'static>,
    varmap: VarMap,
    frozen: FrozenTensors,
}

impl SimpleBackend for FinetuneBackend {
    fn get(&self, s: Shape, name: &str, h: Init, dtype: DType, _dev: &Device) -> candle_core::Result<Tensor> {
        if is_trained_in_full(name) {
            let known = self.varmap.data().lock().expect("varmap lock").contains_key(name);
            if !known && self.base.contains_tensor(name) {
                // Start from the checkpoint's module (e.g. a released action head), as a variable — unless
                // it has another geometry (a robot with another action or proprio width), which then trains
                // from scratch like OFT's heads on the OpenVLA base. Builders that only make tensors of a
                // given shape (the seeded presets) have no stored shape to compare.
                let stored = self.base.get_unchecked_dtype(name, DType::F32).ok();
                let start = match stored {
                    Some(t) if t.dims() == s.dims() => Some(t),
                    Some(_) => None,
                    None => Some(self.base.get_with_hints_dtype(s.clone(), name, h, DType::F32)?),
                };
                if let Some(t) = start {
                    self.varmap.data().lock().expect("varmap lock").insert(name.to_string(), Var::from_tensor(&t)?);
                }
            }
            // f32 whatever the base dtype: these are master weights.
            return self.trainable.get_with_hints_dtype(s, name, h, DType::F32);
        }
        let t = self.base.get_with_hints_dtype(s, name, h, dtype)?.detach();
        self.frozen.lock().expect("frozen lock").insert(name.to_string(), t.clone());
        Ok(t)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, _dev: &Device) -> candle_core::Result<Tensor> {
        candle_core::bail!("{name} ({dtype:?}) was requested without a shape; OpenVLA-OFT builds every tensor with one")
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.varmap.data().lock().expect("varmap lock").contains_key(name) || self.base.contains_tensor(name)
    }
}

/// The builder a fine-tuned network is built on (see the module doc), and the map of frozen tensors it
/// fills. `trainable` creates missing variables in `varmap` (a seeded builder over it). The builder's
/// dtype is the base's, so that the frozen tensors are served as the base holds them.
pub(crate) fn finetune_var_builder(
    base: VarBuilder<'static>,
    trainable: VarBuilder<'static>,
    varmap: &VarMap,
    device: &Device,
) -> (VarBuilder<'static>, FrozenTensors) {
    let frozen: FrozenTensors = Arc::new(Mutex::new(BTreeMap::new()));
    let dtype = base.dtype();
    let backend = FinetuneBackend { base, trainable, varmap: varmap.clone(), frozen: frozen.clone() };
    (VarBuilder::from_backend(Box::new(backend), dtype, device.clone()), frozen)
}

/// Brings a batch's camera images to the towers' input size with OpenVLA-OFT's reference resize
/// ([`crate::preprocess::prepare_images`]).
pub fn prepare_cameras(cfg: &OftConfig, mut batch: Batch) -> Result<Batch> {
    let s = cfg.dino.image_size;
    for camera in &cfg.cameras {
        if let Some(image) = batch.tensors.get(camera) {
            if image.rank() != 4 || image.dim(1)? != 3 {
                return Err(Error::Input(format!("'{camera}' has shape {:?}, expected (B, 3, H, W)", image.dims())));
            }
            if image.dim(2)? != s || image.dim(3)? != s {
                // Float images are taken as the uint8 pixels they came from, clamped: first their range.
                if image.dtype() != candle_core::DType::U8 {
                    maq::check_unit_images(image, camera)?;
                }
                // The reference resize (TensorFlow's antialiased lanczos3, as OpenVLA-OFT's data pipeline);
                // no center crop, which OFT applies only at evaluation.
                batch.tensors.insert(camera.clone(), crate::preprocess::prepare_images(image, s, false)?);
            }
        }
    }
    Ok(batch)
}

/// Writes `tensors` as Hugging Face safetensors shards of at most `shard_bytes` each
/// (`model-0000i-of-0000n.safetensors`) and `model.safetensors.index.json`; returns the files written.
pub fn write_shards(dir: &Path, tensors: &BTreeMap<String, Tensor>, shard_bytes: usize) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(dir).map_err(|e| maq::Error::io(dir, e))?;
    let bytes = |t: &Tensor| t.elem_count() * t.dtype().size_in_bytes();
    let mut shards: Vec<Vec<&String>> = vec![Vec::new()];
    let mut filled = 0;
    for (name, t) in tensors {
        if filled > 0 && filled + bytes(t) > shard_bytes {
            shards.push(Vec::new());
            filled = 0;
        }
        shards.last_mut().expect("one shard").push(name);
        filled += bytes(t);
    }
    let n = shards.len();
    let mut weight_map = BTreeMap::new();
    let mut files = Vec::with_capacity(n + 1);
    for (i, names) in shards.iter().enumerate() {
        let file = format!("model-{:05}-of-{n:05}.safetensors", i + 1);
        let part: std::collections::HashMap<String, Tensor> = names.iter().map(|k| ((*k).clone(), tensors[*k].clone())).collect();
        maq::io::save_safetensors(&part, &dir.join(&file))?;
        for k in names {
            weight_map.insert((*k).clone(), file.clone());
        }
        files.push(dir.join(file));
    }
    let total: usize = tensors.values().map(bytes).sum();
    let index = serde_json::json!({ "metadata": { "total_size": total }, "weight_map": weight_map });
    let index_path = dir.join("model.safetensors.index.json");
    maq::io::write_json(&index, &index_path)?;
    files.push(index_path);
    Ok(files)
}

/// The projected memory of LoRA fine-tuning of `cfg` at `lora_rank` on all linear layers, the base in
/// `base_dtype` (see [`maq::FinetuneMemory`]).
pub fn finetune_memory(cfg: &OftConfig, lora_rank: usize, base_dtype: DType) -> Result<maq::FinetuneMemory> {
    let count = crate::audit::count(cfg, Some(lora_rank))?;
    let lora_params = count.under(LORA_PREFIX);
    let trained_in_full_params = count.filter(|n| !is_under(n, LORA_PREFIX) && is_trained_in_full(n)).total();
    Ok(maq::FinetuneMemory::new(count.total(), lora_params, trained_in_full_params, base_dtype))
}
