//! Checkpoint directories in their other forms (safetensors, the `text.` / `text2.` aliases alone, f16, a
//! bare model config, a plain OpenCLIP without the decoder), the recognizer, and every kind of bad tensor
//! named in the error.

mod support;

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};
use maq::{Batch, ComputeDtype, Policy};
use maq_clip_rt::{is_clip_rt_checkpoint, BaseWeights, ClipRtCheckpoint, ClipRtConfig, ClipRtLoadOptions, ClipRtPolicy};
use support::*;

const TOL: f32 = 1e-4;

fn reference_tensors() -> HashMap<String, Tensor> {
    let dir = checkpoint_dir();
    ClipRtCheckpoint::open(dir.path(), &ClipRtLoadOptions::default()).unwrap().f32_tensors(&Device::Cpu).unwrap()
}

fn reference_batch() -> Batch {
    let e = expected();
    Batch { instructions: batch_instructions(), ..Batch::new().with("observation.images.front", e["images"].clone()) }
}

fn load(dir: &std::path::Path) -> maq_clip_rt::Result<ClipRtPolicy> {
    ClipRtPolicy::from_checkpoint(dir, &ClipRtLoadOptions::default(), ComputeDtype::F32, &Device::Cpu)
}

/// The error of loading `tensors` as open_clip_model.safetensors.
fn load_error(tensors: &HashMap<String, Tensor>) -> String {
    let dir = safetensors_dir(tensors);
    match load(dir.path()) {
        Ok(_) => panic!("loading should fail"),
        Err(e) => e.to_string(),
    }
}

/// CLIP-RT+'s alias spelling of a canonical name (`text.*`, `text2.*`), where it has one.
fn alias(name: &str) -> Option<String> {
    for part in ["token_embedding", "positional_embedding", "transformer", "ln_final", "text_projection"] {
        if let Some(rest) = name.strip_prefix(&format!("{part}2")) {
            return Some(format!("text2.{part}{rest}"));
        }
        if name == part || name.starts_with(&format!("{part}.")) {
            return Some(format!("text.{name}"));
        }
    }
    None
}

#[test]
fn safetensors_with_only_the_aliases_in_f16_load_to_the_same_actions() {
    let e = expected();
    // The fixture's weights lie on a 1/128 grid, which f16 holds exactly.
    let tensors: HashMap<String, Tensor> =
        reference_tensors().into_iter().map(|(n, t)| (alias(&n).unwrap_or(n), t.to_dtype(DType::F16).unwrap())).collect();
    assert!(
        tensors.contains_key("text2.transformer.resblocks.0.attn.in_proj_weight")
            && !tensors.contains_key("transformer2.resblocks.0.attn.in_proj_weight")
    );
    let dir = safetensors_dir(&tensors);
    assert!(is_clip_rt_checkpoint(dir.path()));
    let policy = load(dir.path()).unwrap();
    assert_close("actions (f16 safetensors, aliases)", &policy.predict(&reference_batch()).unwrap().actions, &e["actions"], TOL);
}

#[test]
fn a_bare_model_config_reads_like_the_hub_export() {
    let dir = checkpoint_dir();
    let wrapped: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("open_clip_config.json")).unwrap()).unwrap();
    std::fs::write(dir.path().join("open_clip_config.json"), wrapped["model_cfg"].to_string()).unwrap();
    let ckpt = ClipRtCheckpoint::open(dir.path(), &ClipRtLoadOptions::default()).unwrap();
    let tiny = ClipRtConfig::tiny();
    assert_eq!((&ckpt.config.vision, &ckpt.config.text, ckpt.config.pixel_std), (&tiny.vision, &tiny.text, tiny.pixel_std));
}

/// A plain OpenCLIP (no decoder keys) loads as the towers, with a fresh decoder and head: the features are
/// open_clip's, and fine-tuning starts from them.
#[test]
fn a_plain_open_clip_checkpoint_loads_the_towers_and_a_fresh_decoder() {
    let e = expected();
    let towers: HashMap<String, Tensor> =
        reference_tensors().into_iter().filter(|(n, _)| !maq_clip_rt::model::is_clip_rt_addition(n)).collect();
    let dir = safetensors_dir(&towers);
    let ckpt = ClipRtCheckpoint::open(dir.path(), &ClipRtLoadOptions::default()).unwrap();
    assert!(!ckpt.has_decoder);
    let policy = load(dir.path()).unwrap();
    let pixels = maq_clip_rt::preprocess::normalize_pixels(&e["images"], ckpt.config.pixel_mean, ckpt.config.pixel_std).unwrap();
    assert_close("image features (plain OpenCLIP)", &policy.network().encode_image(&pixels, None).unwrap(), &e["image_features"], TOL);
    let actions = policy.predict(&reference_batch()).unwrap().actions;
    assert_eq!(actions.dims(), [3, 8, 7]);
    assert!(max_diff(&actions, &e["actions"]) > 1e-2, "the decoder is not the reference's");
    let base = BaseWeights::Checkpoint { dir: dir.path().to_path_buf(), preset: Some("tiny".into()) };
    let trainable = ClipRtPolicy::for_training(ckpt.config.clone(), &base, 3, &Device::Cpu).unwrap();
    let t = trainable.network().encode_image(&pixels, None).unwrap();
    assert_close("image features (fine-tuning start)", &t, &e["image_features"], TOL);
    assert!(trainable.varmap().data().lock().unwrap().contains_key("transformer2.resblocks.0.attn.in_proj_weight"));
}

#[test]
fn missing_extra_misshaped_and_non_finite_tensors_are_named() {
    let reference = reference_tensors();
    let edit = |f: &dyn Fn(&mut HashMap<String, Tensor>)| {
        let mut t = reference.clone();
        f(&mut t);
        load_error(&t)
    };
    let err = edit(&|t| {
        t.remove("visual.ln_post.weight");
    });
    assert!(err.contains("open_clip_model.safetensors") && err.contains("missing tensor 'visual.ln_post.weight'"), "{err}");
    let err = edit(&|t| {
        t.insert("visual.proj".into(), Tensor::zeros((32, 64), DType::F32, &Device::Cpu).unwrap());
    });
    assert!(err.contains("'visual.proj' has shape [32, 64], the model expects [64, 32]"), "{err}");
    let err = edit(&|t| {
        t.insert("visual.extra".into(), Tensor::zeros(3, DType::F32, &Device::Cpu).unwrap());
    });
    assert!(err.contains("unexpected tensor 'visual.extra'"), "{err}");
    let err = edit(&|t| {
        t.remove("transformer2.resblocks.1.ln_1.weight");
    });
    assert!(err.contains("missing tensor 'transformer2.resblocks.1.ln_1.weight'"), "a partial decoder: {err}");
    let err = edit(&|t| {
        t.insert("text.positional_embedding".into(), Tensor::zeros((76, 32), DType::F32, &Device::Cpu).unwrap());
    });
    assert!(err.contains("'text.positional_embedding'") && err.contains("disagree"), "{err}");
    let err = edit(&|t| {
        let w = &t["transformer.resblocks.1.mlp.c_fc.weight"];
        let nan = (w.ones_like().unwrap() * f64::NAN).unwrap();
        t.insert("transformer.resblocks.1.mlp.c_fc.weight".into(), nan);
    });
    assert!(err.contains("transformer.resblocks.1.mlp.c_fc.weight") && err.contains("NaN"), "{err}");
}

#[test]
fn the_recognizer_tells_checkpoints_from_other_directories() {
    let ckpt = checkpoint_dir();
    assert!(is_clip_rt_checkpoint(ckpt.path()));
    let empty = tempfile::tempdir().unwrap();
    assert!(!is_clip_rt_checkpoint(empty.path()));
    std::fs::write(empty.path().join("config.json"), r#"{"model_type": "openvla"}"#).unwrap();
    std::fs::write(empty.path().join("model.safetensors"), b"").unwrap();
    assert!(!is_clip_rt_checkpoint(empty.path()), "another backbone's layout");
    assert!(!is_clip_rt_checkpoint(&ckpt.path().join("tokenizer.json")), "a file");
    let saved = tempfile::tempdir().unwrap();
    ClipRtPolicy::new(ClipRtConfig::tiny(), 0, &Device::Cpu).unwrap().save_dir(saved.path()).unwrap();
    assert!(!is_clip_rt_checkpoint(saved.path()) && ClipRtPolicy::is_saved_policy(saved.path()), "maq's own layout is told apart");
    let nothing = tempfile::tempdir().unwrap();
    let err = load(nothing.path()).err().unwrap().to_string();
    assert!(err.contains("no weights"), "{err}");
}

/// Half-precision towers (bf16, as for a frozen base on a GPU) with the decoder and head in f32: the
/// actions within bf16's rounding of open_clip's.
#[test]
fn bf16_towers_stay_close_to_the_reference() {
    let e = expected();
    let dir = checkpoint_dir();
    let policy = ClipRtPolicy::from_checkpoint(dir.path(), &ClipRtLoadOptions::default(), ComputeDtype::Bf16, &Device::Cpu).unwrap();
    assert_eq!(policy.network().tower_dtype(), DType::BF16);
    let actions = policy.predict(&reference_batch()).unwrap().actions;
    assert_eq!(actions.dtype(), DType::F32);
    assert_close("actions (bf16 towers)", &actions, &e["actions"], 2e-2);
    assert!(policy.varmap().all_vars().is_empty() && policy.trainable_groups().is_empty(), "a loaded checkpoint is constants");
    assert!(policy.save_dir(tempfile::tempdir().unwrap().path()).is_err(), "and is not re-saved");
}

/// Fine-tuning from a CLIP-RT+ checkpoint starts from its weights: in full (every tensor an f32 variable)
/// and with LoRA over bf16 towers (B = 0: the adapters change nothing yet), both giving the checkpoint's
/// actions; for another action width the decoder's position table and the head start fresh.
#[test]
fn fine_tuning_starts_from_the_checkpoint() {
    let e = expected();
    let dir = checkpoint_dir();
    let base = BaseWeights::Checkpoint { dir: dir.path().to_path_buf(), preset: None };
    let cfg = base.config("tiny").unwrap();
    let full = ClipRtPolicy::for_training(cfg.clone(), &base, 0, &Device::Cpu).unwrap();
    assert_close("actions (full fine-tuning start)", &full.predict(&reference_batch()).unwrap().actions, &e["actions"], TOL);
    let groups: Vec<String> = full.trainable_groups().into_iter().map(|g| g.name).collect();
    assert_eq!(groups, ["backbone", "heads", "no_decay"]);
    let lora = ClipRtPolicy::for_finetuning(
        cfg.clone(),
        base.clone(),
        ComputeDtype::Bf16,
        maq_clip_rt::clip_rt_lora_config(2, 4.0),
        None,
        0,
        &Device::Cpu,
    )
    .unwrap();
    assert_close("actions (LoRA start, bf16 towers)", &lora.predict(&reference_batch()).unwrap().actions, &e["actions"], 2e-2);
    let saved = tempfile::tempdir().unwrap();
    lora.save_dir(saved.path()).unwrap();
    let back = ClipRtPolicy::load_dir(saved.path(), &Device::Cpu).unwrap();
    assert_eq!(
        max_diff(&back.predict(&reference_batch()).unwrap().actions, &lora.predict(&reference_batch()).unwrap().actions),
        0.0,
        "the towers are rebuilt from the checkpoint"
    );
    let mut other = cfg;
    other.action_dim = 3;
    let fresh = ClipRtPolicy::for_training(other, &base, 0, &Device::Cpu).unwrap();
    let data = fresh.varmap().data().lock().unwrap();
    let reference = reference_tensors();
    let same = |n: &str| max_diff(data[n].as_tensor(), &reference[n]) == 0.0;
    assert!(same("transformer2.resblocks.0.attn.in_proj_weight") && same("visual.conv1.weight"), "what fits is the checkpoint's");
    assert_eq!(data["positional_embedding2"].dims(), [2 + 8 * 3, 32]);
    assert_eq!(data["action_head.fc2.weight"].dims(), [3, 32]);
}
