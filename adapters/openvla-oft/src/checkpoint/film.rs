//! The FiLM-wrapped vision backbone of the OFT+ ALOHA release (`vision_backbone--*_checkpoint.pt`), read
//! under the model's names with its LoRA merged.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use candle_core::{DType, Tensor};

use super::files::file_error;
use super::pickle::read_state_dict;
use crate::Result;

/// The pickle of the FiLM-wrapped vision backbone (`vision_backbone--*_checkpoint.pt`).
pub(super) const FILM_PICKLE: &str = "vision_backbone";
/// The α that OpenVLA-OFT's FiLM inference (`openvla_utils._apply_film_to_vla`) gives its LoRA of rank r:
/// `lora_alpha = min(r, 16)`, as `finetune.py` trained it.
const FILM_LORA_ALPHA_CAP: usize = 16;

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
pub(super) fn read_film_backbone(path: &Path) -> Result<HashMap<String, Tensor>> {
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
