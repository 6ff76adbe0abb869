//! Reading and writing adapters in the Hugging Face PEFT checkpoint format.

use std::collections::{BTreeSet, HashMap};
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use candle_nn::VarMap;
use serde_json::{json, Value};

use crate::config::{LoraConfig, LoraInit, TargetModules};
use crate::{Error, Result};

pub const ADAPTER_CONFIG: &str = "adapter_config.json";
pub const ADAPTER_WEIGHTS: &str = "adapter_model.safetensors";
/// PEFT prefixes every key with the wrapper's path to the base model.
pub const PEFT_PREFIX: &str = "base_model.model.";

/// The directory a policy keeps its PEFT adapter in (`lora_adapter/`, as OpenVLA-OFT's checkpoints do).
pub const ADAPTER_DIR: &str = "lora_adapter";

/// A LoRA adapter read from a PEFT directory: its config and its `<module path>.lora_{A,B}.weight` tensors.
#[derive(Debug, Clone)]
pub struct PeftAdapter {
    pub dir: PathBuf,
    pub config: LoraConfig,
    pub base_model_name_or_path: Option<String>,
    pub tensors: HashMap<String, Tensor>,
}

impl PeftAdapter {
    /// The module paths the file holds adapters for.
    pub fn module_paths(&self) -> BTreeSet<String> {
        self.tensors.keys().filter_map(|k| k.strip_suffix(".lora_A.weight").map(str::to_string)).collect()
    }
}

fn adapter_error(path: &Path, message: impl Into<String>) -> Error {
    Error::Adapter { path: path.to_path_buf(), message: message.into() }
}

/// Parses the LoRA settings of an `adapter_config.json`, rejecting features `maq` does not implement
/// rather than silently ignoring them.
fn parse_config(path: &Path, v: &Value) -> Result<(LoraConfig, Option<String>)> {
    let err = |m: String| adapter_error(path, m);
    let obj = v.as_object().ok_or_else(|| err("adapter config is not a JSON object".into()))?;
    let peft_type = obj.get("peft_type").and_then(Value::as_str).unwrap_or("");
    if peft_type != "LORA" {
        return Err(err(format!("peft_type is {peft_type:?}; only \"LORA\" adapters are supported")));
    }
    let r = obj.get("r").and_then(Value::as_u64).ok_or_else(|| err("'r' is missing or not a positive integer".into()))?;
    let alpha = obj.get("lora_alpha").and_then(Value::as_f64).ok_or_else(|| err("'lora_alpha' is missing or not a number".into()))?;
    let dropout = obj.get("lora_dropout").and_then(Value::as_f64).unwrap_or(0.0) as f32;
    let flag = |k: &str| obj.get(k).and_then(Value::as_bool).unwrap_or(false);
    for unsupported in ["fan_in_fan_out", "use_dora", "use_qalora"] {
        if flag(unsupported) {
            return Err(err(format!("'{unsupported}: true' is not supported")));
        }
    }
    if let Some(bias) = obj.get("bias").and_then(Value::as_str) {
        if bias != "none" {
            return Err(err(format!("bias = {bias:?} is not supported (only \"none\")")));
        }
    }
    for pattern in ["rank_pattern", "alpha_pattern"] {
        if obj.get(pattern).and_then(Value::as_object).is_some_and(|m| !m.is_empty()) {
            return Err(err(format!("a non-empty '{pattern}' (per-module rank/alpha) is not supported")));
        }
    }
    if obj.get("modules_to_save").is_some_and(|m| !m.is_null() && m.as_array().is_none_or(|a| !a.is_empty())) {
        return Err(err("'modules_to_save' is not supported: save those modules with the policy weights instead".into()));
    }
    let targets = match obj.get("target_modules") {
        Some(Value::String(s)) if s == "all-linear" => TargetModules::AllLinear,
        Some(Value::String(s)) => TargetModules::Regex(s.clone()),
        Some(Value::Array(a)) => TargetModules::Names(
            a.iter()
                .map(|n| n.as_str().map(str::to_string).ok_or_else(|| err(format!("target_modules entry {n} is not a string"))))
                .collect::<Result<Vec<_>>>()?,
        ),
        _ => return Err(err("'target_modules' is missing (expected a list of names, a regex or \"all-linear\")".into())),
    };
    let exclude = match obj.get("exclude_modules") {
        None | Some(Value::Null) => Vec::new(),
        Some(Value::Array(a)) => a.iter().filter_map(|n| n.as_str().map(str::to_string)).collect(),
        Some(other) => return Err(err(format!("exclude_modules {other} is not supported (only a list of names)"))),
    };
    let init = match obj.get("init_lora_weights") {
        Some(Value::String(s)) if s == "gaussian" => LoraInit::Gaussian,
        _ => LoraInit::Kaiming,
    };
    let config = LoraConfig { r: r as usize, alpha, dropout, init, targets, exclude, use_rslora: flag("use_rslora") };
    config.validate().map_err(|e| err(e.to_string()))?;
    let base = obj.get("base_model_name_or_path").and_then(Value::as_str).map(str::to_string);
    Ok((config, base))
}

/// Reads a PEFT LoRA adapter directory (`adapter_config.json` + `adapter_model.safetensors`).
pub fn load_adapter(dir: &Path, device: &Device) -> Result<PeftAdapter> {
    let config_path = dir.join(ADAPTER_CONFIG);
    let text = std::fs::read_to_string(&config_path).map_err(|e| adapter_error(&config_path, format!("cannot read: {e}")))?;
    let value: Value = serde_json::from_str(&text).map_err(|e| adapter_error(&config_path, format!("invalid JSON: {e}")))?;
    let (config, base_model_name_or_path) = parse_config(&config_path, &value)?;

    let weights_path = dir.join(ADAPTER_WEIGHTS);
    if !weights_path.is_file() {
        let hint = if dir.join("adapter_model.bin").is_file() {
            " (found adapter_model.bin: PyTorch pickles are not read; re-save with safe_serialization=True)"
        } else {
            ""
        };
        return Err(adapter_error(&weights_path, format!("missing{hint}")));
    }
    let raw = candle_core::safetensors::load(&weights_path, device)
        .map_err(|e| adapter_error(&weights_path, format!("not a readable safetensors file: {e}")))?;
    let mut tensors = HashMap::new();
    for (key, t) in raw {
        let path = key
            .strip_prefix(PEFT_PREFIX)
            .ok_or_else(|| adapter_error(&weights_path, format!("key '{key}' does not start with '{PEFT_PREFIX}'")))?;
        // Some writers keep the adapter name ("default") in the key.
        let path = path.replace(".lora_A.default.weight", ".lora_A.weight").replace(".lora_B.default.weight", ".lora_B.weight");
        if !is_lora(&path) {
            return Err(adapter_error(&weights_path, format!("key '{key}' is not a LoRA A/B weight (unsupported adapter content)")));
        }
        tensors.insert(path, t);
    }
    let adapter = PeftAdapter { dir: dir.to_path_buf(), config, base_model_name_or_path, tensors };
    check_pairs(&weights_path, &adapter)?;
    Ok(adapter)
}

/// Every module has both matrices, `A (r, in)` and `B (out, r)` with the configured rank.
fn check_pairs(path: &Path, adapter: &PeftAdapter) -> Result<()> {
    let r = adapter.config.r;
    if adapter.tensors.is_empty() {
        return Err(adapter_error(path, "the adapter holds no tensors"));
    }
    for key in adapter.tensors.keys() {
        let (module, other) = match key.strip_suffix(".lora_A.weight") {
            Some(m) => (m, format!("{m}.lora_B.weight")),
            None => {
                let m = key.strip_suffix(".lora_B.weight").unwrap_or(key);
                (m, format!("{m}.lora_A.weight"))
            }
        };
        if !adapter.tensors.contains_key(&other) {
            return Err(adapter_error(path, format!("module '{module}' has {key} but no {other}")));
        }
    }
    for module in adapter.module_paths() {
        let a = &adapter.tensors[&format!("{module}.lora_A.weight")];
        let b = &adapter.tensors[&format!("{module}.lora_B.weight")];
        let (ad, bd) = (a.dims(), b.dims());
        if ad.len() != 2 || bd.len() != 2 || ad[0] != r || bd[1] != r {
            return Err(adapter_error(
                path,
                format!("module '{module}': lora_A {ad:?} and lora_B {bd:?} should be (r, in) and (out, r) with r = {r}"),
            ));
        }
    }
    Ok(())
}

/// Writes a PEFT adapter directory from `tensors` keyed `<module path>.lora_{A,B}.weight`; each file is
/// written atomically.
pub fn save_adapter(
    dir: &Path,
    config: &LoraConfig,
    base_model_name_or_path: Option<&str>,
    tensors: &HashMap<String, Tensor>,
) -> Result<()> {
    config.validate()?;
    let target_modules = match &config.targets {
        TargetModules::AllLinear => json!("all-linear"),
        TargetModules::Names(n) => json!(n),
        TargetModules::Regex(r) => json!(r),
    };
    let value = json!({
        "peft_type": "LORA",
        "task_type": null,
        "base_model_name_or_path": base_model_name_or_path,
        "r": config.r,
        "lora_alpha": config.alpha,
        "lora_dropout": config.dropout,
        "target_modules": target_modules,
        "exclude_modules": if config.exclude.is_empty() { Value::Null } else { json!(config.exclude) },
        "init_lora_weights": match config.init { LoraInit::Gaussian => json!("gaussian"), LoraInit::Kaiming => json!(true) },
        "use_rslora": config.use_rslora,
        "use_dora": false,
        "fan_in_fan_out": false,
        "bias": "none",
        "modules_to_save": null,
        "rank_pattern": {},
        "alpha_pattern": {},
        "layers_to_transform": null,
        "layers_pattern": null,
        "inference_mode": true,
        "revision": null,
    });
    let prefixed: HashMap<String, Tensor> = tensors.iter().map(|(k, t)| (format!("{PEFT_PREFIX}{k}"), t.clone())).collect();
    maq::io::save_safetensors(&prefixed, &dir.join(ADAPTER_WEIGHTS))?;
    maq::io::write_json(&value, &dir.join(ADAPTER_CONFIG))?;
    Ok(())
}

/// Whether `name` is a LoRA matrix (`<module>.lora_{A,B}.weight`), saved in the PEFT adapter, not the weights.
pub fn is_lora(name: &str) -> bool {
    name.ends_with(".lora_A.weight") || name.ends_with(".lora_B.weight")
}

/// The LoRA matrices held in a `VarMap`, keyed as [`save_adapter`] expects.
pub fn adapter_tensors(varmap: &VarMap) -> HashMap<String, Tensor> {
    varmap_tensors(varmap, is_lora)
}

/// Everything else a `VarMap` holds (the modules trained in full): a fine-tuned policy's weights file.
pub fn non_adapter_tensors(varmap: &VarMap) -> HashMap<String, Tensor> {
    varmap_tensors(varmap, |name| !is_lora(name))
}

/// The modules `adapter` has LoRA weights for that a network built on `varmap` did not create (a LoRA
/// builder puts `<module>.lora_A.weight` there for every module it adapts).
pub fn adapter_modules_not_built(varmap: &VarMap, adapter: &PeftAdapter) -> Vec<String> {
    let data = varmap.data().lock().expect("varmap lock");
    let adapted: std::collections::BTreeSet<&str> = data.keys().filter_map(|k| k.strip_suffix(".lora_A.weight")).collect();
    adapter.module_paths().into_iter().filter(|m| !adapted.contains(m.as_str())).collect()
}

fn varmap_tensors(varmap: &VarMap, keep: impl Fn(&str) -> bool) -> HashMap<String, Tensor> {
    let data = varmap.data().lock().expect("varmap lock");
    data.iter().filter(|(k, _)| keep(k)).map(|(k, v)| (k.clone(), v.as_tensor().clone())).collect()
}
