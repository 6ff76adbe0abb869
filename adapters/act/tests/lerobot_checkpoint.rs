//! Loading LeRobot ACT policy directories (processor files of LeRobot >= 0.4, and the older in-model
//! normalization buffers), end-to-end chunks against LeRobot's preprocessor → policy → postprocessor,
//! save/reload round trips, and bad checkpoints / inputs.

mod support;

use std::path::Path;

use candle_core::{DType, Device, Tensor};
use maq::{Batch, Mode, Policy};
use maq_act::{ActPolicy, CheckpointFormat};
use support::{Layout, Result};

const TOLERANCE: f32 = 1e-4;

fn batch(inputs: &std::collections::HashMap<String, Tensor>) -> Batch {
    let mut b = Batch::new();
    for (k, v) in inputs {
        b = b.with(k.clone(), v.clone());
    }
    b
}

fn max_diff(a: &Tensor, b: &Tensor) -> Result<f32> {
    assert_eq!(a.dims(), b.dims());
    Ok((a - b)?.abs()?.max_all()?.to_scalar::<f32>()?)
}

fn fixtures() -> Vec<std::path::PathBuf> {
    let mut dirs: Vec<_> = std::fs::read_dir(support::fixtures_root())
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.join("e2e.safetensors").is_file())
        .collect();
    dirs.sort();
    dirs
}

#[test]
fn lerobot_directories_reproduce_lerobot_chunks() -> Result<()> {
    let all = fixtures();
    assert!(all.len() >= 5);
    for fixture in all {
        let (inputs, expected) = support::e2e(&fixture)?;
        for layout in [Layout::Processors, Layout::Buffers] {
            let dir = tempfile::tempdir()?;
            support::policy_dir(&fixture, dir.path(), layout)?;
            let policy = ActPolicy::load_dir(dir.path(), &Device::Cpu)?;
            let maq::Prediction { actions: chunk, routing } = policy.predict(&batch(&inputs))?;
            assert!(routing.is_none());
            let d = max_diff(&chunk, &expected)?;
            let name = fixture.file_name().unwrap().to_string_lossy().to_string();
            assert!(
                d <= TOLERANCE,
                "{name} ({}): un-normalized chunk differs from LeRobot by {d}",
                if layout == Layout::Buffers { "buffers" } else { "processors" }
            );
        }
    }
    Ok(())
}

#[test]
fn saved_policies_reload_identically() -> Result<()> {
    let fixture = support::fixtures_root().join("camera_postnorm_relu");
    let (inputs, expected) = support::e2e(&fixture)?;
    let src = tempfile::tempdir()?;
    support::policy_dir(&fixture, src.path(), Layout::Buffers)?;
    let policy = ActPolicy::load_dir(src.path(), &Device::Cpu)?;
    // For checking with LeRobot itself (scripts/check_lerobot_load.py): keep the LeRobot-format export.
    if let Ok(export) = std::env::var("MAQ_LEROBOT_EXPORT") {
        policy.save_as(Path::new(&export), CheckpointFormat::LeRobot)?;
    }
    for format in [CheckpointFormat::LeRobot, CheckpointFormat::Maq] {
        let out = tempfile::tempdir()?;
        policy.save_as(out.path(), format)?;
        assert!(out.path().join("policy_preprocessor.json").is_file(), "saved in LeRobot >= 0.4 layout");
        let config = std::fs::read_to_string(out.path().join("config.json"))?;
        assert!(!config.contains("\"queries\""), "fixed queries are LeRobot's own: no maq field");
        let again = ActPolicy::load_dir(out.path(), &Device::Cpu)?;
        let maq::Prediction { actions: chunk, routing: _ } = again.predict(&batch(&inputs))?;
        assert!(max_diff(&chunk, &expected)? <= TOLERANCE);
    }

    // A MAQ-ACT policy keeps its queries config and its gates.
    let mut cfg = policy.config().clone();
    cfg.queries = maq::QueryConfig::Mixture(maq::MixtureConfig::new(
        4,
        maq::RouterConfig::LatentPooling { num_latents: 2, num_heads: 4, proj_dim: 8, hidden_dim: 16 },
    ));
    let maq_policy = ActPolicy::new(cfg, policy.normalizer().clone(), 3, &Device::Cpu)?;
    let maq::Prediction { actions: chunk, routing } = maq_policy.predict(&batch(&inputs))?;
    let gates = routing.expect("MAQ routes").gates;
    assert_eq!(gates.dims(), [2, 4]);
    assert!(maq_policy.save_as(tempfile::tempdir()?.path(), CheckpointFormat::LeRobot).is_err(), "LeRobot has no MAQ");
    let out = tempfile::tempdir()?;
    maq_policy.save(out.path())?;
    let again = ActPolicy::load_dir(out.path(), &Device::Cpu)?;
    let maq::Prediction { actions: chunk2, routing: routing2 } = again.predict(&batch(&inputs))?;
    assert!(max_diff(&chunk, &chunk2)? < 1e-6);
    assert!(max_diff(&gates, &routing2.unwrap().gates)? < 1e-6);

    // Training groups: the backbone apart, frozen batch norm in neither.
    let groups = again.trainable_groups();
    assert_eq!(groups.iter().map(|g| g.name.as_str()).collect::<Vec<_>>(), ["backbone", "other"]);
    assert!(groups[0].vars.iter().all(|(n, _)| n.starts_with("backbone.") && !n.contains("bn") && !n.contains("downsample.1")));
    assert!(groups[1].vars.iter().any(|(n, _)| n == "maq.queries"));
    Ok(())
}

#[test]
fn training_batches_give_the_loss_terms() -> Result<()> {
    let fixture = support::fixtures_root().join("env_state_camera");
    let (inputs, expected) = support::e2e(&fixture)?;
    let dir = tempfile::tempdir()?;
    support::policy_dir(&fixture, dir.path(), Layout::Processors)?;
    let policy = ActPolicy::load_dir(dir.path(), &Device::Cpu)?;
    // The policy's own prediction as the target: the eval-mode L1 is ≈ 0.
    let b = batch(&inputs).with("action", expected.clone());
    let eval = policy.forward(&b, Mode::Eval)?;
    let names: Vec<&str> = eval.losses.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(names, ["l1"]);
    assert!(eval.total_loss()?.to_scalar::<f32>()? < 1e-4);
    let pad = Tensor::zeros((2, 5), DType::U8, &Device::Cpu)?;
    let train = policy.forward(&b.with("action_is_pad", pad), Mode::Train { step: 0, seed: 0 })?;
    let names: Vec<&str> = train.losses.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(names, ["l1", "kl"]);
    Ok(())
}

fn err_of<T>(r: std::result::Result<T, impl std::fmt::Display>) -> String {
    match r {
        Ok(_) => panic!("expected an error"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn bad_checkpoints_and_inputs_are_rejected_clearly() -> Result<()> {
    let fixture = support::fixtures_root().join("camera_postnorm_relu");
    let (inputs, _) = support::e2e(&fixture)?;
    let dir = tempfile::tempdir()?;
    support::policy_dir(&fixture, dir.path(), Layout::Processors)?;
    let policy = ActPolicy::load_dir(dir.path(), &Device::Cpu)?;

    let mut missing = inputs.clone();
    missing.remove("observation.state");
    assert!(err_of(policy.predict(&batch(&missing))).contains("observation.state"));
    let mut extra = inputs.clone();
    extra.insert("observation.images.wrist".into(), inputs["observation.images.top"].clone());
    assert!(err_of(policy.predict(&batch(&extra))).contains("observation.images.wrist"));
    let mut wrong = inputs.clone();
    wrong.insert("observation.state".into(), Tensor::zeros((2, 7), DType::F32, &Device::Cpu)?);
    let e = err_of(policy.predict(&batch(&wrong)));
    assert!(e.contains("observation.state") && e.contains("[2, 7]"), "{e}");
    let mut nan = inputs.clone();
    nan.insert("observation.state".into(), Tensor::full(f32::NAN, (2, 4), &Device::Cpu)?);
    assert!(err_of(policy.predict(&batch(&nan))).contains("NaN"));

    let check = |edit: &dyn Fn(&Path), expect: &str| -> Result<()> {
        let d = tempfile::tempdir()?;
        support::policy_dir(&fixture, d.path(), Layout::Processors)?;
        edit(d.path());
        let e = match ActPolicy::load_dir(d.path(), &Device::Cpu) {
            Ok(_) => panic!("a checkpoint edited to fail with '{expect}' loaded"),
            Err(e) => e.to_string(),
        };
        assert!(e.contains(expect), "expected '{expect}' in: {e}");
        Ok(())
    };
    check(&|p| std::fs::remove_file(p.join("config.json")).unwrap(), "config.json")?;
    check(&|p| std::fs::write(p.join("config.json"), "{\"type\": \"diffusion\"}").unwrap(), "diffusion")?;
    check(
        &|p| {
            let f = p.join("model.safetensors");
            let bytes = std::fs::read(&f).unwrap();
            std::fs::write(&f, &bytes[..bytes.len() / 3]).unwrap();
        },
        "model.safetensors",
    )?;
    check(
        &|p| {
            let f = p.join("model.safetensors");
            let mut t = candle_core::safetensors::load(&f, &Device::Cpu).unwrap();
            t.remove("model.action_head.weight");
            candle_core::safetensors::save(&t, &f).unwrap();
        },
        "action_head.weight",
    )?;
    check(
        &|p| {
            let f = p.join("model.safetensors");
            let mut t = candle_core::safetensors::load(&f, &Device::Cpu).unwrap();
            t.insert("model.extra_head.weight".into(), Tensor::zeros(3, DType::F32, &Device::Cpu).unwrap());
            candle_core::safetensors::save(&t, &f).unwrap();
        },
        "extra_head",
    )?;
    check(
        &|p| {
            let f = p.join("model.safetensors");
            let mut t = candle_core::safetensors::load(&f, &Device::Cpu).unwrap();
            t.insert("model.action_head.weight".into(), Tensor::zeros((4, 32), DType::F32, &Device::Cpu).unwrap());
            candle_core::safetensors::save(&t, &f).unwrap();
        },
        "action_head",
    )?;
    check(&|p| std::fs::remove_file(p.join("policy_preprocessor_step_3_normalizer_processor.safetensors")).unwrap(), "normalizer")?;
    check(
        &|p| {
            std::fs::remove_file(p.join("policy_preprocessor.json")).unwrap();
        },
        "no normalization statistics",
    )?;
    Ok(())
}
