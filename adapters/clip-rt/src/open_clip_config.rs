//! open_clip's model config as CLIP-RT+ checkpoints carry it: `open_clip_config.json` as open_clip's hub
//! export writes it (`{"model_cfg": {...}, "preprocess_cfg": {...}}`), or a bare model config as in
//! open_clip's `model_configs/*.json` (`embed_dim`, `quick_gelu`, `vision_cfg`, `text_cfg`).
//!
//! open_clip's defaults fill what a config leaves out (`CLIPVisionCfg` / `CLIPTextCfg` of open_clip 2.24).
//! Options this adapter does not implement (timm or Hugging Face towers, attention pooling, LayerScale, a
//! class token in the text tower, other pooling) are errors naming the option, never silently ignored.
//! CLIP-RT+ hard-codes its chunk (8 × 7); a config may set it with `"clip_rt": {"num_action_chunk": 8,
//! "num_action_dim": 7}` in the model config (the reference's attribute names), else the base config's apply.

use std::path::Path;

use serde_json::Value;

use crate::config::{ClipRtConfig, ResizeMode, TextConfig, VisionConfig};
use crate::{Error, Result};

pub const OPEN_CLIP_CONFIG_FILE: &str = "open_clip_config.json";

/// A JSON object's fields with open_clip's defaults, errors naming `section.field`.
struct Fields<'a> {
    section: &'a str,
    obj: &'a serde_json::Map<String, Value>,
}

impl<'a> Fields<'a> {
    fn of(section: &'a str, v: Option<&'a Value>) -> std::result::Result<Self, String> {
        match v.and_then(Value::as_object) {
            Some(obj) => Ok(Self { section, obj }),
            None => Err(format!("'{section}' is missing or not an object")),
        }
    }

    fn usize_or(&self, key: &str, default: Option<usize>) -> std::result::Result<usize, String> {
        match self.obj.get(key) {
            None | Some(Value::Null) => default.ok_or_else(|| format!("'{}.{key}' is missing", self.section)),
            Some(v) => {
                v.as_u64().map(|n| n as usize).ok_or_else(|| format!("'{}.{key}' = {v} is not a non-negative integer", self.section))
            }
        }
    }

    fn f64_or(&self, key: &str, default: f64) -> std::result::Result<f64, String> {
        match self.obj.get(key) {
            None | Some(Value::Null) => Ok(default),
            Some(v) => v.as_f64().ok_or_else(|| format!("'{}.{key}' = {v} is not a number", self.section)),
        }
    }

    /// Errors when `key` is set to anything but `allowed` (or null / absent).
    fn only(&self, key: &str, allowed: &[Value], what: &str) -> std::result::Result<(), String> {
        match self.obj.get(key) {
            None | Some(Value::Null) => Ok(()),
            Some(v) if allowed.contains(v) => Ok(()),
            Some(v) => Err(format!("'{}.{key}' = {v}: {what} is not supported", self.section)),
        }
    }
}

/// The MLP width open_clip builds: `int(width * mlp_ratio)`.
fn mlp_width(f: &Fields, width: usize) -> std::result::Result<usize, String> {
    Ok((width as f64 * f.f64_or("mlp_ratio", 4.0)?) as usize)
}

fn vision_config(f: &Fields) -> std::result::Result<VisionConfig, String> {
    if let Some(Value::Array(_)) = f.obj.get("layers") {
        return Err("'vision_cfg.layers' is a list: ModifiedResNet image towers are not supported".into());
    }
    let image_size = match f.obj.get("image_size") {
        Some(Value::Array(hw)) if hw.len() == 2 && hw[0] == hw[1] => hw[0].as_u64().map(|n| n as usize),
        Some(Value::Array(hw)) => return Err(format!("'vision_cfg.image_size' = {hw:?}: only square images are supported")),
        _ => Some(f.usize_or("image_size", Some(224))?),
    }
    .ok_or("'vision_cfg.image_size' is not an integer")?;
    f.only("timm_model_name", &[], "a timm image tower")?;
    f.only("attentional_pool", &[Value::Bool(false)], "attentional pooling")?;
    f.only("ls_init_value", &[], "LayerScale")?;
    f.only("no_ln_pre", &[Value::Bool(false)], "a tower without ln_pre")?;
    f.only("pos_embed_type", &["learnable".into()], "a fixed position embedding")?;
    f.only("pool_type", &["tok".into()], "pooling other than the class token")?;
    f.only("final_ln_after_pool", &[Value::Bool(false)], "ln_post after pooling")?;
    if f.f64_or("patch_dropout", 0.0)? != 0.0 {
        return Err("'vision_cfg.patch_dropout' is not implemented (CLIP-RT+ trains without it)".into());
    }
    let width = f.usize_or("width", Some(768))?;
    let head_width = f.usize_or("head_width", Some(64))?;
    if head_width == 0 || width % head_width != 0 {
        return Err(format!("'vision_cfg.head_width' {head_width} does not divide the width {width}"));
    }
    Ok(VisionConfig {
        image_size,
        patch_size: f.usize_or("patch_size", Some(16))?,
        width,
        layers: f.usize_or("layers", Some(12))?,
        heads: width / head_width,
        mlp_width: mlp_width(f, width)?,
    })
}

fn text_config(f: &Fields) -> std::result::Result<TextConfig, String> {
    f.only("hf_model_name", &[], "a Hugging Face text tower")?;
    f.only("ls_init_value", &[], "LayerScale")?;
    f.only("embed_cls", &[Value::Bool(false)], "a text class token")?;
    f.only("no_causal_mask", &[Value::Bool(false)], "a text tower without the causal mask")?;
    f.only("pool_type", &["argmax".into()], "text pooling other than argmax (EOT)")?;
    f.only("proj_bias", &[Value::Bool(false)], "a text projection with bias")?;
    f.only("final_ln_after_pool", &[Value::Bool(false)], "ln_final after pooling")?;
    let width = f.usize_or("width", Some(512))?;
    Ok(TextConfig {
        context_length: f.usize_or("context_length", Some(77))?,
        vocab_size: f.usize_or("vocab_size", Some(49408))?,
        width,
        heads: f.usize_or("heads", Some(8))?,
        layers: f.usize_or("layers", Some(12))?,
        mlp_width: mlp_width(f, width)?,
    })
}

/// The pixel statistics and resize of `preprocess_cfg` into `cfg`.
fn apply_preprocess(pre: &Value, cfg: &mut ClipRtConfig) -> std::result::Result<(), String> {
    let triple = |key: &str| -> std::result::Result<Option<[f32; 3]>, String> {
        match pre.get(key) {
            None | Some(Value::Null) => Ok(None),
            Some(Value::Array(a)) if a.len() == 3 && a.iter().all(Value::is_number) => {
                Ok(Some([0, 1, 2].map(|i| a[i].as_f64().unwrap_or_default() as f32)))
            }
            Some(v) => Err(format!("'preprocess_cfg.{key}' = {v} is not three numbers")),
        }
    };
    if let Some(m) = triple("mean")? {
        cfg.pixel_mean = m;
    }
    if let Some(s) = triple("std")? {
        cfg.pixel_std = s;
    }
    cfg.resize_mode = match pre.get("resize_mode").and_then(Value::as_str) {
        None | Some("shortest") => ResizeMode::Shortest,
        Some("squash") => ResizeMode::Squash,
        Some(other) => return Err(format!("'preprocess_cfg.resize_mode' = {other:?} is not supported (shortest, squash)")),
    };
    match pre.get("interpolation").and_then(Value::as_str) {
        None | Some("bicubic") => Ok(()),
        Some(other) => Err(format!("'preprocess_cfg.interpolation' = {other:?} is not supported (bicubic)")),
    }
}

/// The config an open_clip model config JSON describes, on top of `base` for what open_clip does not store
/// (the prompt, the camera, the queries, and the action chunk unless the JSON has a `clip_rt` section).
pub fn config_from_open_clip(value: &Value, base: &ClipRtConfig) -> std::result::Result<ClipRtConfig, String> {
    let model = value.get("model_cfg").unwrap_or(value);
    let top = Fields::of("model_cfg", Some(model))?;
    let embed_dim = top.usize_or("embed_dim", None)?;
    let quick_gelu = model.get("quick_gelu").and_then(Value::as_bool).unwrap_or(false);
    let vision = vision_config(&Fields::of("vision_cfg", model.get("vision_cfg"))?)?;
    let text = text_config(&Fields::of("text_cfg", model.get("text_cfg"))?)?;
    let norm_eps = match model.get("text_cfg").and_then(|t| t.get("norm_kwargs")).and_then(|n| n.get("eps")) {
        Some(e) => e.as_f64().ok_or("'text_cfg.norm_kwargs.eps' is not a number")?,
        None => 1e-5,
    };
    let libero = ClipRtConfig::libero();
    let model_name = if (&vision, &text, embed_dim) == (&libero.vision, &libero.text, libero.embed_dim) && quick_gelu {
        libero.model_name
    } else {
        format!("open_clip ViT ({} px, patch {}, width {}, {} layers)", vision.image_size, vision.patch_size, vision.width, vision.layers)
    };
    let mut cfg = ClipRtConfig {
        model_name,
        embed_dim,
        quick_gelu,
        vision,
        text,
        norm_eps,
        logit_bias: model.get("init_logit_bias").is_some_and(|b| !b.is_null()),
        head_hidden_dim: embed_dim,
        ..base.clone()
    };
    if let Some(clip_rt) = model.get("clip_rt") {
        let f = Fields::of("model_cfg.clip_rt", Some(clip_rt))?;
        cfg.chunk_size = f.usize_or("num_action_chunk", Some(base.chunk_size))?;
        cfg.action_dim = f.usize_or("num_action_dim", Some(base.action_dim))?;
    }
    if let Some(pre) = value.get("preprocess_cfg") {
        apply_preprocess(pre, &mut cfg)?;
    }
    Ok(cfg)
}

/// [`config_from_open_clip`] of the JSON file at `path`, validated; errors name the file.
pub fn read_open_clip_config(path: &Path, base: &ClipRtConfig) -> Result<ClipRtConfig> {
    let fail = |m: String| Error::Checkpoint(format!("{}: {m}", path.display()));
    let text = std::fs::read_to_string(path).map_err(|e| fail(format!("cannot read: {e}")))?;
    let value: Value = serde_json::from_str(&text).map_err(|e| fail(format!("invalid JSON: {e}")))?;
    let cfg = config_from_open_clip(&value, base).map_err(fail)?;
    cfg.validate().map_err(|e| fail(e.to_string()))?;
    Ok(cfg)
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    /// open_clip's `ViT-H-14-378-quickgelu.json`, bare, is the LIBERO preset's geometry.
    #[test]
    fn the_released_model_config_is_the_libero_geometry() {
        let bare = json!({
            "embed_dim": 1024, "quick_gelu": true,
            "vision_cfg": {"image_size": 378, "layers": 32, "width": 1280, "head_width": 80, "patch_size": 14},
            "text_cfg": {"context_length": 77, "vocab_size": 49408, "width": 1024, "heads": 16, "layers": 24}
        });
        let libero = ClipRtConfig::libero();
        let cfg = config_from_open_clip(&bare, &libero).unwrap();
        assert_eq!(cfg, libero);
        let wrapped =
            json!({"model_cfg": bare, "preprocess_cfg": {"mean": [0.5, 0.5, 0.5], "std": [0.25, 0.25, 0.25], "resize_mode": "squash"}});
        let cfg = config_from_open_clip(&wrapped, &libero).unwrap();
        assert_eq!((cfg.pixel_mean, cfg.pixel_std, cfg.resize_mode), ([0.5; 3], [0.25; 3], ResizeMode::Squash));
        assert_eq!(cfg.vision, libero.vision);
    }

    #[test]
    fn unsupported_options_are_named() {
        let base = ClipRtConfig::tiny();
        let with = |edit: serde_json::Value| {
            let mut v = json!({"embed_dim": 32, "vision_cfg": {"image_size": 28, "layers": 2, "width": 64, "head_width": 16, "patch_size": 14},
                               "text_cfg": {"width": 32, "heads": 4, "layers": 2}, "clip_rt": {"num_action_chunk": 4, "num_action_dim": 3}});
            for (section, fields) in edit.as_object().unwrap() {
                for (k, val) in fields.as_object().unwrap() {
                    v[section][k] = val.clone();
                }
            }
            config_from_open_clip(&v, &base)
        };
        let ok = with(json!({})).unwrap();
        assert_eq!((ok.chunk_size, ok.action_dim, ok.text.mlp_width, ok.quick_gelu), (4, 3, 128, false));
        for (edit, needle) in [
            (json!({"vision_cfg": {"timm_model_name": "vit_base"}}), "timm"),
            (json!({"vision_cfg": {"layers": [3, 4, 6, 3]}}), "ModifiedResNet"),
            (json!({"vision_cfg": {"attentional_pool": true}}), "attentional pooling"),
            (json!({"text_cfg": {"hf_model_name": "roberta-base"}}), "Hugging Face"),
            (json!({"text_cfg": {"pool_type": "last"}}), "text_cfg.pool_type"),
            (json!({"vision_cfg": {"head_width": 48}}), "head_width"),
        ] {
            let err = with(edit).unwrap_err();
            assert!(err.contains(needle), "{err} (expected '{needle}')");
        }
        assert!(config_from_open_clip(&json!({"vision_cfg": {}, "text_cfg": {}}), &base).unwrap_err().contains("embed_dim"));
    }
}
