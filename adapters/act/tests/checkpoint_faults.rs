//! Faulty ACT checkpoints (from the fault campaign of issue 14): configs that used to panic or allocate
//! without bound, configs LeRobot rejects, weights whose header disagrees with the config, non-finite
//! weights, and LeRobot's un-normalization with the postprocessor's own statistics.

mod support;

use std::collections::HashMap;
use std::path::Path;
use std::time::{Duration, Instant};

use candle_core::{Device, Tensor};
use maq::Batch;
use maq::Policy;
use maq_act::{ActConfig, ActPolicy};
use serde_json::Value;
use support::{Layout, Result};

fn fixture() -> std::path::PathBuf {
    support::fixtures_root().join("camera_postnorm_relu")
}

/// A LeRobot ≥ 0.4 policy directory of the fixture.
fn policy_dir(layout: Layout) -> Result<tempfile::TempDir> {
    let dir = tempfile::tempdir()?;
    support::policy_dir(&fixture(), dir.path(), layout)?;
    Ok(dir)
}

fn edit_json(path: &Path, edit: impl FnOnce(&mut Value)) -> Result<()> {
    let mut v: Value = serde_json::from_str(&std::fs::read_to_string(path)?)?;
    edit(&mut v);
    std::fs::write(path, serde_json::to_string_pretty(&v)?)?;
    Ok(())
}

/// Loads `dir` and returns the error, which must come quickly (nothing of the config's size is built).
fn load_error(dir: &Path) -> String {
    let started = Instant::now();
    let e = match ActPolicy::load_dir(dir, &Device::Cpu) {
        Ok(_) => panic!("{} loaded", dir.display()),
        Err(e) => e.to_string(),
    };
    assert!(started.elapsed() < Duration::from_secs(5), "took {:?}: {e}", started.elapsed());
    e
}

fn config_error(edit: impl FnOnce(&mut Value)) -> Result<String> {
    let dir = policy_dir(Layout::Processors)?;
    edit_json(&dir.path().join("config.json"), edit)?;
    Ok(load_error(dir.path()))
}

#[test]
fn malformed_feature_shapes_are_errors_not_panics() -> Result<()> {
    let e = config_error(|c| c["output_features"]["action"]["shape"] = serde_json::json!([]))?;
    assert!(e.contains("config.json") && e.contains("'action'") && e.contains("[]"), "{e}");
    let e = config_error(|c| c["input_features"]["observation.state"]["shape"] = serde_json::json!([]))?;
    assert!(e.contains("'observation.state'"), "{e}");
    // The accessors never index an unchecked shape.
    let mut cfg: ActConfig = serde_json::from_str(&std::fs::read_to_string(fixture().join("config.json"))?)?;
    cfg.output_features["action"].shape.clear();
    cfg.input_features["observation.state"].shape.clear();
    assert_eq!((cfg.action_dim(), cfg.state_dim()), (0, Some(0)));
    assert!(cfg.validate().is_err());
    Ok(())
}

#[test]
fn absurd_sizes_are_refused_before_anything_is_built() -> Result<()> {
    for (field, value) in
        [("chunk_size", 1_000_000_000u64), ("dim_model", 1_000_000_000), ("n_encoder_layers", 1_000_000), ("dim_feedforward", 1 << 40)]
    {
        let e = config_error(|c| {
            c[field] = value.into();
            if field == "chunk_size" {
                c["n_action_steps"] = 1.into();
            }
        })?;
        assert!(e.contains(field) && e.contains(&value.to_string()) && e.contains("between 1 and"), "{field}: {e}");
    }
    let e = config_error(|c| c["input_features"]["observation.images.top"]["shape"] = serde_json::json!([3, 1_000_000, 64]))?;
    assert!(e.contains("observation.images.top") && e.contains("1000000"), "{e}");
    Ok(())
}

#[test]
fn configs_lerobot_rejects_are_rejected() -> Result<()> {
    let e = config_error(|c| c["n_obs_steps"] = 2.into())?;
    assert!(e.contains("n_obs_steps is 2"), "{e}");
    let e = config_error(|c| c["normalization_mapping"]["ACTION"] = "BOGUS".into())?;
    assert!(e.contains("normalization_mapping") && e.contains("BOGUS"), "{e}");

    // Processor steps outside LeRobot's registry (or ones this loader cannot run) in either pipeline.
    for (file, index) in [("policy_preprocessor.json", 1), ("policy_postprocessor.json", 1)] {
        let dir = policy_dir(Layout::Processors)?;
        edit_json(&dir.path().join(file), |p| p["steps"][index]["registry_name"] = "bogus_step_processor".into())?;
        let e = load_error(dir.path());
        assert!(e.contains(file) && e.contains("'bogus_step_processor'"), "{file}: {e}");
    }
    let dir = policy_dir(Layout::Processors)?;
    edit_json(&dir.path().join("policy_postprocessor.json"), |p| {
        let step = p["steps"][1].as_object_mut().unwrap();
        step.remove("registry_name");
        step.insert("class".into(), "my_package.MyStep".into());
    })?;
    let e = load_error(dir.path());
    assert!(e.contains("no registry_name") && e.contains("my_package.MyStep"), "{e}");
    Ok(())
}

#[test]
fn the_config_is_checked_against_the_weights_header() -> Result<()> {
    // A chunk of 6 where the weights were trained with 5: named from the header, before any data is read.
    let e = config_error(|c| c["chunk_size"] = 6.into())?;
    assert!(
        e.contains("model.safetensors") && e.contains("tensor 'model.decoder_pos_embed.weight' has shape [5, 32], expected [6, 32]"),
        "{e}"
    );
    let e = config_error(|c| c["n_encoder_layers"] = 3.into())?;
    assert!(e.contains("missing tensor 'model.encoder.layers.2.linear1.weight'"), "{e}");
    // A header whose length field points past the end of the file.
    let dir = policy_dir(Layout::Processors)?;
    let path = dir.path().join("model.safetensors");
    let mut bytes = std::fs::read(&path)?;
    bytes[..8].copy_from_slice(&(u64::MAX / 2).to_le_bytes());
    std::fs::write(&path, &bytes)?;
    let e = load_error(dir.path());
    assert!(e.contains("model.safetensors") && e.contains("header claims"), "{e}");
    Ok(())
}

#[test]
fn non_finite_weights_are_named() -> Result<()> {
    for (key, value) in [("model.backbone.conv1.weight", f32::NAN), ("model.action_head.bias", f32::INFINITY)] {
        let dir = policy_dir(Layout::Processors)?;
        let path = dir.path().join("model.safetensors");
        let mut t = candle_core::safetensors::load(&path, &Device::Cpu)?;
        let w = &t[key];
        let mut values = w.flatten_all()?.to_vec1::<f32>()?;
        let mid = values.len() / 2;
        values[mid] = value;
        t.insert(key.into(), Tensor::from_vec(values, w.dims(), &Device::Cpu)?);
        candle_core::safetensors::save(&t, &path)?;
        let e = load_error(dir.path());
        assert!(e.contains("model.safetensors") && e.contains(key) && e.contains("NaN or infinite"), "{e}");
    }
    Ok(())
}

fn batch(inputs: &HashMap<String, Tensor>) -> Batch {
    inputs.iter().fold(Batch::new(), |b, (k, v)| b.with(k.clone(), v.clone()))
}

/// LeRobot's chunk had the postprocessor used statistics (mean', std') instead of (mean, std):
/// `((chunk − mean) / std) · std' + mean'`.
fn restated(chunk: &Tensor, stats: &HashMap<String, Tensor>, post: &HashMap<String, Tensor>) -> Result<Tensor> {
    let normalized = chunk.broadcast_sub(&stats["action.mean"])?.broadcast_div(&stats["action.std"])?;
    Ok(normalized.broadcast_mul(&post["action.std"])?.broadcast_add(&post["action.mean"])?)
}

fn shifted(stats: &HashMap<String, Tensor>) -> Result<HashMap<String, Tensor>> {
    let mut post = stats.clone();
    post.insert("action.mean".into(), (&stats["action.mean"] + 0.75)?);
    post.insert("action.std".into(), (&stats["action.std"] * 2.5)?);
    Ok(post)
}

#[test]
fn actions_are_unnormalized_with_the_postprocessor_statistics() -> Result<()> {
    let (inputs, expected) = support::e2e(&fixture())?;
    let dir = policy_dir(Layout::Processors)?;
    let pre = candle_core::safetensors::load(dir.path().join("policy_preprocessor_step_3_normalizer_processor.safetensors"), &Device::Cpu)?;
    let post = shifted(&pre)?;
    // The postprocessor json names its state file; LeRobot reads that one.
    candle_core::safetensors::save(&post, dir.path().join("post_stats.safetensors"))?;
    edit_json(&dir.path().join("policy_postprocessor.json"), |p| p["steps"][0]["state_file"] = "post_stats.safetensors".into())?;
    let policy = ActPolicy::load_dir(dir.path(), &Device::Cpu)?;
    let chunk = policy.predict(&batch(&inputs))?.actions;
    let want = restated(&expected, &pre, &post)?;
    let d = (chunk - &want)?.abs()?.max_all()?.to_scalar::<f32>()?;
    assert!(d < 1e-4, "chunk differs from the postprocessor's un-normalization by {d}");

    // Saved and reloaded, the policy keeps both sets of statistics.
    let out = tempfile::tempdir()?;
    policy.save_as(out.path(), maq_act::CheckpointFormat::LeRobot)?;
    let again = ActPolicy::load_dir(out.path(), &Device::Cpu)?.predict(&batch(&inputs))?.actions;
    assert!((again - &want)?.abs()?.max_all()?.to_scalar::<f32>()? < 1e-4);

    // Without a postprocessor, LeRobot cannot un-normalize: neither can we.
    std::fs::remove_file(dir.path().join("policy_postprocessor.json"))?;
    let e = load_error(dir.path());
    assert!(e.contains("policy_postprocessor.json") && e.contains("missing"), "{e}");
    Ok(())
}

#[test]
fn legacy_checkpoints_unnormalize_with_their_unnormalize_outputs_buffers() -> Result<()> {
    let (inputs, expected) = support::e2e(&fixture())?;
    let dir = policy_dir(Layout::Buffers)?;
    let path = dir.path().join("model.safetensors");
    let mut weights = candle_core::safetensors::load(&path, &Device::Cpu)?;
    let pre = HashMap::from([
        ("action.mean".to_string(), weights["normalize_targets.buffer_action.mean"].clone()),
        ("action.std".to_string(), weights["normalize_targets.buffer_action.std"].clone()),
    ]);
    let post = shifted(&pre)?;
    weights.insert("unnormalize_outputs.buffer_action.mean".into(), post["action.mean"].clone());
    weights.insert("unnormalize_outputs.buffer_action.std".into(), post["action.std"].clone());
    candle_core::safetensors::save(&weights, &path)?;
    let chunk = ActPolicy::load_dir(dir.path(), &Device::Cpu)?.predict(&batch(&inputs))?.actions;
    let d = (chunk - restated(&expected, &pre, &post)?)?.abs()?.max_all()?.to_scalar::<f32>()?;
    assert!(d < 1e-4, "chunk differs from the unnormalize_outputs un-normalization by {d}");

    weights.retain(|k, _| !k.starts_with("unnormalize_outputs."));
    candle_core::safetensors::save(&weights, &path)?;
    let e = load_error(dir.path());
    assert!(e.contains("unnormalize_outputs") && e.contains("action.mean"), "{e}");
    Ok(())
}
