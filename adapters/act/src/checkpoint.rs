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
use crate::model::ActModel;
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
    candle_core::safetensors::load(&path, device)
        .map_err(|e| checkpoint_error(&path, format!("not a readable safetensors file (truncated?): {e}")))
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
    let (_, expected) = maq::ParamCount::record(DType::F32, |vb| ActModel::new(cfg, vb).map_err(|e| maq::Error::Config(e.to_string())))?;
    maq::weights::compare_shapes(&path, expected.shapes(), &header.shapes(), "model.", &is_auxiliary_key)?;
    let weights = read_weights(dir, device)?;
    maq::weights::check_finite(&path, &weights)?;
    Ok(weights)
}

fn parse_norm_map(path: &Path, v: Option<&Value>) -> crate::Result<BTreeMap<String, NormMode>> {
    let Some(v) = v else { return Err(checkpoint_error(path, "no normalization map (norm_map / normalization_mapping)")) };
    serde_json::from_value(v.clone()).map_err(|e| checkpoint_error(path, format!("invalid normalization map: {e}")))
}

/// The processor steps (LeRobot's registry names) that ACT's pipelines hold and this loader carries out:
/// renaming and batching are the caller's (batches arrive under the policy's names, batched), the device is
/// the policy's, and the (un)normalizer is read. Anything else would be a transform silently skipped.
const PREPROCESSOR_STEPS: &[&str] = &["rename_observations_processor", "to_batch_processor", "device_processor", "normalizer_processor"];
const POSTPROCESSOR_STEPS: &[&str] = &["unnormalizer_processor", "device_processor"];

/// The `registry` step of the processor pipeline file at `path`, after checking that every step is one this
/// loader knows (`allowed`) and that there is exactly one `registry` step.
fn processor_step(path: &Path, allowed: &[&str], registry: &str) -> crate::Result<Value> {
    let text = std::fs::read_to_string(path).map_err(|e| checkpoint_error(path, format!("cannot read: {e}")))?;
    let v: Value = serde_json::from_str(&text).map_err(|e| checkpoint_error(path, format!("invalid JSON: {e}")))?;
    let steps = v.get("steps").and_then(Value::as_array).ok_or_else(|| checkpoint_error(path, "no 'steps' list"))?;
    let mut found = Vec::new();
    for (i, step) in steps.iter().enumerate() {
        let Some(name) = step.get("registry_name").and_then(Value::as_str) else {
            let class = step.get("class").and_then(Value::as_str).unwrap_or("none");
            return Err(checkpoint_error(
                path,
                format!("step {i} has no registry_name (class: {class}); only registered LeRobot steps can be loaded"),
            ));
        };
        if !allowed.contains(&name) {
            return Err(checkpoint_error(
                path,
                format!("step {i} '{name}' is not a processor step an ACT policy can run (known: {allowed:?})"),
            ));
        }
        if name == registry {
            found.push(step.clone());
        }
    }
    match found.len() {
        1 => Ok(found.remove(0)),
        n => Err(checkpoint_error(path, format!("{n} {registry} steps, expected one"))),
    }
}

/// A normalizer from a processor step: its eps, norm map and the statistics in its state file.
fn normalizer_of_step(
    dir: &Path,
    path: &Path,
    step: &Value,
    default_state: &str,
    features: &[Feature],
    device: &Device,
) -> crate::Result<Normalizer> {
    let config = step.get("config").ok_or_else(|| checkpoint_error(path, "the normalizer step has no config"))?;
    let eps = match config.get("eps") {
        None => 1e-8,
        Some(v) => v
            .as_f64()
            .filter(|e| e.is_finite() && *e >= 0.0)
            .ok_or_else(|| checkpoint_error(path, format!("eps {v} is not a non-negative number")))?,
    };
    let norm_map = parse_norm_map(path, config.get("norm_map"))?;
    let state_file = step.get("state_file").and_then(Value::as_str).unwrap_or(default_state);
    // A file beside this one: a state_file naming another directory is not a checkpoint's.
    if Path::new(state_file).file_name().and_then(|n| n.to_str()) != Some(state_file) {
        return Err(checkpoint_error(path, format!("state_file '{state_file}' is not a file name in the policy directory")));
    }
    let state_path = dir.join(state_file);
    let stats = maq::io::load_safetensors(&state_path, device)
        .map_err(|e| checkpoint_error(&state_path, format!("cannot read normalizer statistics: {e}")))?;
    Normalizer::new(eps, norm_map, features, &stats).map_err(|e| checkpoint_error(&state_path, e.to_string()))
}

/// Statistics buffers of the older layout: `<module>.buffer_<feature with dots as underscores>.<stat>`.
fn buffer_stats(
    weights: &HashMap<String, Tensor>,
    features: &[Feature],
    module: &dyn Fn(&Feature) -> &'static str,
) -> HashMap<String, Tensor> {
    let mut stats = HashMap::new();
    for f in features {
        let prefix = format!("{}.buffer_{}.", module(f), f.name.replace('.', "_"));
        for (key, t) in weights.iter().filter(|(k, _)| k.starts_with(&prefix)) {
            stats.insert(format!("{}.{}", f.name, &key[prefix.len()..]), t.clone());
        }
    }
    stats
}

/// The normalizer of the inputs and training targets: the preprocessor's normalizer step of LeRobot ≥ 0.4,
/// else the `normalize_inputs.*` / `normalize_targets.*` buffers in the weights.
pub fn read_normalizer(dir: &Path, cfg: &ActConfig, weights: &HashMap<String, Tensor>, device: &Device) -> crate::Result<Normalizer> {
    let features = normalized_features(cfg);
    let pre = dir.join(PREPROCESSOR_FILE);
    if pre.is_file() {
        let step = processor_step(&pre, PREPROCESSOR_STEPS, "normalizer_processor")?;
        return normalizer_of_step(dir, &pre, &step, PREPROCESSOR_STATE, &features, device);
    }
    let module = |f: &Feature| if f.kind == maq::FeatureKind::Action { "normalize_targets" } else { "normalize_inputs" };
    let stats = buffer_stats(weights, &features, &module);
    if stats.is_empty() {
        return Err(checkpoint_error(
            dir,
            format!("no normalization statistics: neither {PREPROCESSOR_FILE} nor normalize_inputs.* buffers in {MODEL_FILE}"),
        ));
    }
    let norm_map = parse_norm_map(&dir.join(CONFIG_FILE), cfg.extra.get("normalization_mapping"))?;
    Normalizer::new(1e-8, norm_map, &features, &stats).map_err(|e| checkpoint_error(&dir.join(MODEL_FILE), e.to_string()))
}

/// The normalizer that un-normalizes predicted actions, as LeRobot's postprocessor does: the
/// postprocessor's unnormalizer step with its own state file (LeRobot ≥ 0.4; its statistics may differ from
/// the preprocessor's), else the `unnormalize_outputs.*` buffers of the older layout.
pub fn read_unnormalizer(dir: &Path, cfg: &ActConfig, weights: &HashMap<String, Tensor>, device: &Device) -> crate::Result<Normalizer> {
    let actions: Vec<Feature> = normalized_features(cfg).into_iter().filter(|f| f.kind == maq::FeatureKind::Action).collect();
    let post = dir.join(POSTPROCESSOR_FILE);
    if dir.join(PREPROCESSOR_FILE).is_file() || post.is_file() {
        if !post.is_file() {
            return Err(checkpoint_error(
                &post,
                format!("missing, yet {PREPROCESSOR_FILE} is there: LeRobot ≥ 0.4 un-normalizes actions with the postprocessor"),
            ));
        }
        let step = processor_step(&post, POSTPROCESSOR_STEPS, "unnormalizer_processor")?;
        return normalizer_of_step(dir, &post, &step, POSTPROCESSOR_STATE, &actions, device);
    }
    let stats = buffer_stats(weights, &actions, &|_| "unnormalize_outputs");
    let norm_map = parse_norm_map(&dir.join(CONFIG_FILE), cfg.extra.get("normalization_mapping"))?;
    Normalizer::new(1e-8, norm_map, &actions, &stats)
        .map_err(|e| checkpoint_error(&dir.join(MODEL_FILE), format!("un-normalizing the actions (unnormalize_outputs.* buffers): {e}")))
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

/// Writes the pre/post-processor files of LeRobot ≥ 0.4: `normalizer` for the inputs and targets,
/// `unnormalizer` for the predicted actions.
pub fn write_processors(dir: &Path, cfg: &ActConfig, normalizer: &Normalizer, unnormalizer: &Normalizer) -> crate::Result<()> {
    let inputs: Vec<Feature> = normalized_features(cfg);
    let actions: Vec<Feature> = inputs.iter().filter(|f| f.kind == maq::FeatureKind::Action).cloned().collect();
    maq::io::save_safetensors(&normalizer.flat_stats(), &dir.join(PREPROCESSOR_STATE))?;
    maq::io::save_safetensors(&unnormalizer.flat_stats(), &dir.join(POSTPROCESSOR_STATE))?;
    maq::io::write_json(
        &processor_json("policy_preprocessor", "normalizer_processor", PREPROCESSOR_STATE, normalizer, &inputs),
        &dir.join(PREPROCESSOR_FILE),
    )?;
    maq::io::write_json(
        &processor_json("policy_postprocessor", "unnormalizer_processor", POSTPROCESSOR_STATE, unnormalizer, &actions),
        &dir.join(POSTPROCESSOR_FILE),
    )?;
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
