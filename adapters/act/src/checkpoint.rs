//! ACT policies on disk, in LeRobot's policy-directory layout (which is also `maq`'s):
//!
//! - `config.json`: LeRobot's `ACTConfig` (a `maq` checkpoint adds `"queries"` when they are not fixed);
//! - `model.safetensors`: the network under `model.*`, buffers included;
//! - LeRobot ≥ 0.4: `policy_preprocessor.json` + `policy_preprocessor_step_3_normalizer_processor.safetensors`
//!   and `policy_postprocessor.json` + `policy_postprocessor_step_0_unnormalizer_processor.safetensors`
//!   (flat `<feature>.<stat>` keys);
//! - older LeRobot: the statistics inside `model.safetensors` as `normalize_inputs.buffer_<feature>.<stat>`,
//!   `normalize_targets.buffer_action.<stat>`, `unnormalize_outputs.buffer_action.<stat>`.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use maq::{Feature, NormMode, Normalizer};
use serde_json::{json, Value};

use crate::config::ActConfig;
use crate::model::Act;
use crate::Error;

pub const CONFIG_FILE: &str = "config.json";
pub const MODEL_FILE: &str = "model.safetensors";
pub const PREPROCESSOR_FILE: &str = "policy_preprocessor.json";
pub const PREPROCESSOR_STATE: &str = "policy_preprocessor_step_3_normalizer_processor.safetensors";
pub const POSTPROCESSOR_FILE: &str = "policy_postprocessor.json";
pub const POSTPROCESSOR_STATE: &str = "policy_postprocessor_step_0_unnormalizer_processor.safetensors";

fn checkpoint_error(path: &Path, message: impl Into<String>) -> Error {
    Error::Checkpoint { path: path.to_path_buf(), message: message.into() }
}

/// Names `path` in an error raised while building from it.
pub(crate) fn checkpoint_path(path: &Path, e: Error) -> Error {
    match e {
        Error::Checkpoint { .. } => e,
        other => checkpoint_error(path, other.to_string()),
    }
}

/// Reads `config.json` of a policy directory.
pub fn read_config(dir: &Path) -> crate::Result<ActConfig> {
    let path = dir.join(CONFIG_FILE);
    let text = std::fs::read_to_string(&path).map_err(|e| checkpoint_error(&path, format!("cannot read: {e}")))?;
    let cfg: ActConfig = serde_json::from_str(&text).map_err(|e| checkpoint_error(&path, format!("not an ACT config: {e}")))?;
    match cfg.extra.get("type").and_then(Value::as_str) {
        None | Some("act") => {}
        Some(other) => return Err(checkpoint_error(&path, format!("policy type is '{other}', not 'act'"))),
    }
    cfg.validate().map_err(|e| checkpoint_error(&path, e.to_string()))?;
    Ok(cfg)
}

/// Reads every tensor of `model.safetensors`.
pub fn read_weights(dir: &Path, device: &Device) -> crate::Result<HashMap<String, Tensor>> {
    let path = dir.join(MODEL_FILE);
    if !path.is_file() {
        return Err(checkpoint_error(&path, "missing"));
    }
    candle_core::safetensors::load(&path, device).map_err(|e| checkpoint_error(&path, format!("not a readable safetensors file (truncated?): {e}")))
}

/// The features the normalizer covers: the inputs and the action.
pub fn normalized_features(cfg: &ActConfig) -> Vec<Feature> {
    cfg.input_features
        .iter()
        .chain(cfg.output_features.iter())
        .map(|(name, f)| Feature { name: name.clone(), kind: f.kind, shape: f.shape.clone() })
        .collect()
}

/// The network tensors of `model.safetensors`, checked against what `cfg` builds before they are used:
/// first the file's header (names and shapes, without reading any tensor data) against the shapes the
/// config implies, then the data, every tensor of which must be finite.
pub fn read_checked_weights(dir: &Path, cfg: &ActConfig, device: &Device) -> crate::Result<HashMap<String, Tensor>> {
    let path = dir.join(MODEL_FILE);
    if !path.is_file() {
        return Err(checkpoint_error(&path, "missing"));
    }
    let header = maq::SafetensorsHeader::read(&path)?;
    // The names and shapes the network asks for, from its real constructor on the shape recorder.
    let (_, expected) = maq::ParamCount::record(DType::F32, |vb| Act::new(cfg, vb).map_err(|e| maq::Error::Config(e.to_string())))?;
    maq::weights::compare_shapes(&path, expected.shapes(), &header.shapes(), "model.", &is_auxiliary_key)?;
    let weights = read_weights(dir, device)?;
    maq::weights::check_finite(&path, &weights)?;
    Ok(weights)
}

fn parse_norm_map(path: &Path, v: Option<&Value>) -> crate::Result<BTreeMap<String, NormMode>> {
    let Some(v) = v else { return Err(checkpoint_error(path, "no normalization map (norm_map / normalization_mapping)")) };
    serde_json::from_value(v.clone()).map_err(|e| checkpoint_error(path, format!("invalid normalization map: {e}")))
}

/// Finds the normalization statistics: LeRobot ≥ 0.4 processor files, else buffers in the weights.
pub fn read_normalizer(dir: &Path, cfg: &ActConfig, weights: &HashMap<String, Tensor>, device: &Device) -> crate::Result<Normalizer> {
    let features = normalized_features(cfg);
    let pre = dir.join(PREPROCESSOR_FILE);
    if pre.is_file() {
        let text = std::fs::read_to_string(&pre).map_err(|e| checkpoint_error(&pre, format!("cannot read: {e}")))?;
        let v: Value = serde_json::from_str(&text).map_err(|e| checkpoint_error(&pre, format!("invalid JSON: {e}")))?;
        let steps = v.get("steps").and_then(Value::as_array).ok_or_else(|| checkpoint_error(&pre, "no 'steps' list"))?;
        let step = steps
            .iter()
            .find(|s| s.get("registry_name").and_then(Value::as_str) == Some("normalizer_processor"))
            .ok_or_else(|| checkpoint_error(&pre, "no normalizer_processor step"))?;
        let config = step.get("config").ok_or_else(|| checkpoint_error(&pre, "normalizer step has no config"))?;
        let eps = config.get("eps").and_then(Value::as_f64).unwrap_or(1e-8);
        let norm_map = parse_norm_map(&pre, config.get("norm_map"))?;
        let state_file = step.get("state_file").and_then(Value::as_str).unwrap_or(PREPROCESSOR_STATE);
        let state_path = dir.join(state_file);
        let stats = candle_core::safetensors::load(&state_path, device)
            .map_err(|e| checkpoint_error(&state_path, format!("cannot read normalizer statistics: {e}")))?;
        return Normalizer::new(eps, norm_map, &features, &stats).map_err(|e| checkpoint_error(&state_path, e.to_string()));
    }
    // Older layout: buffers named after the feature with dots replaced by underscores.
    let model = dir.join(MODEL_FILE);
    let mut stats = HashMap::new();
    for f in &features {
        let module = if f.kind == maq::FeatureKind::Action { "normalize_targets" } else { "normalize_inputs" };
        let prefix = format!("{module}.buffer_{}.", f.name.replace('.', "_"));
        for (key, t) in weights.iter().filter(|(k, _)| k.starts_with(&prefix)) {
            stats.insert(format!("{}.{}", f.name, &key[prefix.len()..]), t.clone());
        }
    }
    if stats.is_empty() {
        return Err(checkpoint_error(
            dir,
            format!("no normalization statistics: neither {PREPROCESSOR_FILE} nor normalize_inputs.* buffers in {MODEL_FILE}"),
        ));
    }
    let norm_map = parse_norm_map(&dir.join(CONFIG_FILE), cfg.extra.get("normalization_mapping"))?;
    Normalizer::new(1e-8, norm_map, &features, &stats).map_err(|e| checkpoint_error(&model, e.to_string()))
}

/// Whether a key of `model.safetensors` is something other than a network tensor that loading may skip.
pub fn is_auxiliary_key(key: &str) -> bool {
    key == "model.vae_encoder_pos_enc"
        || key.starts_with("normalize_inputs.")
        || key.starts_with("normalize_targets.")
        || key.starts_with("unnormalize_outputs.")
        || key.ends_with(".num_batches_tracked")
}

fn processor_json(name: &str, registry: &str, state_file: &str, normalizer: &Normalizer, features: &[Feature]) -> Value {
    let feats: serde_json::Map<String, Value> =
        features.iter().map(|f| (f.name.clone(), json!({"type": f.kind, "shape": f.shape}))).collect();
    let normalizer_step = json!({
        "registry_name": registry,
        "config": {"eps": normalizer.eps(), "features": feats, "norm_map": normalizer.norm_map()},
        "state_file": state_file,
    });
    let device = json!({"registry_name": "device_processor", "config": {"device": "cpu", "float_dtype": null}});
    let steps = if registry == "normalizer_processor" {
        vec![
            json!({"registry_name": "rename_observations_processor", "config": {"rename_map": {}}}),
            json!({"registry_name": "to_batch_processor", "config": {}}),
            device,
            normalizer_step,
        ]
    } else {
        vec![normalizer_step, device]
    };
    json!({"name": name, "steps": steps})
}

/// Writes the pre/post-processor files of LeRobot ≥ 0.4 for `normalizer`.
pub fn write_processors(dir: &Path, cfg: &ActConfig, normalizer: &Normalizer) -> crate::Result<()> {
    let stats = normalizer.flat_stats();
    let inputs: Vec<Feature> = normalized_features(cfg);
    let actions: Vec<Feature> = inputs.iter().filter(|f| f.kind == maq::FeatureKind::Action).cloned().collect();
    maq::io::save_safetensors(&stats, &dir.join(PREPROCESSOR_STATE))?;
    maq::io::save_safetensors(&stats, &dir.join(POSTPROCESSOR_STATE))?;
    maq::io::write_json(&processor_json("policy_preprocessor", "normalizer_processor", PREPROCESSOR_STATE, normalizer, &inputs), &dir.join(PREPROCESSOR_FILE))?;
    maq::io::write_json(&processor_json("policy_postprocessor", "unnormalizer_processor", POSTPROCESSOR_STATE, normalizer, &actions), &dir.join(POSTPROCESSOR_FILE))?;
    Ok(())
}

/// The directory a checkpoint path names: the path itself (LeRobot policy dirs, `maq` checkpoints) or
/// `pretrained_model/` inside a LeRobot training checkpoint.
pub fn resolve_dir(path: &Path) -> PathBuf {
    let nested = path.join("pretrained_model");
    if !path.join(CONFIG_FILE).is_file() && nested.join(CONFIG_FILE).is_file() {
        nested
    } else {
        path.to_path_buf()
    }
}
