//! `maq train` end to end: an MCAP episode file → checkpoints and metrics → `--resume` → `maq infer`.

use std::process::Command;

use maq::{Feature, FeatureKind};
use maq_data::{write_mcap, Episode, FrameValues, InMemoryDataset};

fn maq(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_maq")).args(args).env("RAYON_NUM_THREADS", "1").output().expect("run maq")
}

fn dataset() -> InMemoryDataset {
    let features = vec![
        Feature { name: "observation.state".into(), kind: FeatureKind::State, shape: vec![2] },
        Feature { name: "observation.images.top".into(), kind: FeatureKind::Visual, shape: vec![3, 32, 32] },
        Feature { name: "action".into(), kind: FeatureKind::Action, shape: vec![2] },
    ];
    let episodes = (0..3)
        .map(|e| {
            let n = 12;
            let state: Vec<f32> = (0..n * 2).map(|i| ((e * 31 + i) as f32 * 0.37).sin()).collect();
            let action: Vec<f32> = state.iter().map(|s| s * 0.5 + 0.1).collect();
            let image: Vec<u8> = (0..n * 3 * 32 * 32).map(|i| ((i * 13 + e * 7) % 251) as u8).collect();
            Episode {
                frames: n,
                task: Some("reach".into()),
                stages: None,
                values: vec![
                    ("observation.state".into(), FrameValues::F32(state)),
                    ("observation.images.top".into(), FrameValues::U8(image)),
                    ("action".into(), FrameValues::F32(action)),
                ],
            }
        })
        .collect();
    InMemoryDataset::new(features, 50.0, episodes).unwrap()
}

#[test]
fn train_resume_and_infer() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("demos.mcap");
    write_mcap(&data, &dataset()).unwrap();
    let config = dir.path().join("act.json");
    std::fs::write(
        &config,
        r#"{"dim_model": 32, "n_heads": 4, "dim_feedforward": 64, "n_encoder_layers": 1, "n_decoder_layers": 1,
            "n_vae_encoder_layers": 1, "latent_dim": 4, "chunk_size": 4, "n_action_steps": 4, "optimizer_lr": 0.001}"#,
    )
    .unwrap();
    let out = dir.path().join("run");
    let base = |steps: &str| -> Vec<String> {
        ["train", "--queries", "maq", "--num-queries", "3", "--dataset", data.to_str().unwrap(), "--config", config.to_str().unwrap(),
         "--out", out.to_str().unwrap(), "--steps", steps, "--batch-size", "4", "--checkpoint-every", "3"]
            .iter()
            .map(|s| s.to_string())
            .collect()
    };
    let run = |args: Vec<String>| maq(&args.iter().map(|s| s.as_str()).collect::<Vec<_>>());
    let res = run(base("6"));
    assert!(res.status.success(), "{}", String::from_utf8_lossy(&res.stderr));
    assert_eq!(std::fs::read_to_string(out.join("checkpoints/LATEST")).unwrap(), "step_00000006");
    let mut resume = base("9");
    resume.push("--resume".into());
    let res = run(resume);
    assert!(res.status.success(), "{}", String::from_utf8_lossy(&res.stderr));
    let csv = std::fs::read_to_string(out.join("metrics.csv")).unwrap();
    assert_eq!(csv.lines().count(), 10, "header + 9 steps: {csv}");
    assert!(csv.lines().next().unwrap().contains("load_balance"));

    // The checkpoint serves `maq infer`, with MAQ gates.
    let obs = dir.path().join("obs.safetensors");
    let mut t = std::collections::HashMap::new();
    t.insert("observation.state".to_string(), candle_core::Tensor::zeros((1, 2), candle_core::DType::F32, &candle_core::Device::Cpu).unwrap());
    t.insert("observation.images.top".to_string(), candle_core::Tensor::full(0.5f32, (1, 3, 32, 32), &candle_core::Device::Cpu).unwrap());
    candle_core::safetensors::save(&t, &obs).unwrap();
    let chunk = dir.path().join("chunk.safetensors");
    let ckpt = out.join("checkpoints/step_00000009");
    let res = maq(&["infer", "--checkpoint", ckpt.to_str().unwrap(), "--observation", obs.to_str().unwrap(), "--out", chunk.to_str().unwrap()]);
    assert!(res.status.success(), "{}", String::from_utf8_lossy(&res.stderr));
    let got = candle_core::safetensors::load(&chunk, &candle_core::Device::Cpu).unwrap();
    assert_eq!(got["action"].dims(), [1, 4, 2]);
    assert_eq!(got["gates"].dims(), [1, 3]);
    // One rule for camera images everywhere: uint8 is scaled by 1/255 (here 128 ↔ 128/255).
    let infer = |image: candle_core::Tensor| {
        let mut t = t.clone();
        t.insert("observation.images.top".to_string(), image);
        candle_core::safetensors::save(&t, &obs).unwrap();
        let res = maq(&["infer", "--checkpoint", ckpt.to_str().unwrap(), "--observation", obs.to_str().unwrap(), "--out", chunk.to_str().unwrap()]);
        assert!(res.status.success(), "{}", String::from_utf8_lossy(&res.stderr));
        candle_core::safetensors::load(&chunk, &candle_core::Device::Cpu).unwrap()["action"].clone()
    };
    let bytes = candle_core::Tensor::full(128u8, (1, 3, 32, 32), &candle_core::Device::Cpu).unwrap();
    let (a, b) = (infer(bytes.clone()), infer((bytes.to_dtype(candle_core::DType::F32).unwrap() / 255.0).unwrap()));
    assert_eq!((a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap(), 0.0, "uint8 and [0, 1] images give the same chunk");

    // `maq data info` describes the file.
    let info = maq(&["data", "info", data.to_str().unwrap(), "--json"]);
    assert!(info.status.success(), "{}", String::from_utf8_lossy(&info.stderr));
    let v: serde_json::Value = serde_json::from_slice(&info.stdout).unwrap();
    assert_eq!((v["episodes"].as_u64(), v["frames"].as_u64(), v["fps"].as_f64()), (Some(3), Some(36), Some(50.0)));
    assert_eq!(v["features"][1]["shape"], serde_json::json!([3, 32, 32]));
    let text = maq(&["data", "info", data.to_str().unwrap()]);
    assert!(String::from_utf8_lossy(&text.stdout).contains("3 episodes, 36 frames at 50 fps"));
    // A dataset that does not exist is named.
    let res = maq(&["data", "convert", "missing.mcap", out.join("x").to_str().unwrap()]);
    assert!(!res.status.success() && String::from_utf8_lossy(&res.stderr).contains("missing.mcap"));

    // Not an MCAP file: a clear error.
    let res = maq(&["train", "--dataset", config.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    assert!(!res.status.success() && String::from_utf8_lossy(&res.stderr).contains("MCAP"));
}

/// A run is never silently overwritten, `--resume` keeps the run's settings, and `--checkpoint` starts
/// MAQ-ACT from a trained ACT: every tensor but the new queries and router is the checkpoint's.
#[test]
fn runs_are_kept_and_fine_tuning_starts_from_a_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("demos.mcap");
    write_mcap(&data, &dataset()).unwrap();
    let config = dir.path().join("act.json");
    std::fs::write(&config, r#"{"dim_model": 32, "n_heads": 4, "dim_feedforward": 64, "n_encoder_layers": 1, "n_decoder_layers": 1,
        "n_vae_encoder_layers": 1, "latent_dim": 4, "chunk_size": 4, "n_action_steps": 4}"#).unwrap();
    let run1 = dir.path().join("run1");
    let train = |out: &std::path::Path, extra: &[&str]| {
        let base = ["train", "--dataset", data.to_str().unwrap(), "--config", config.to_str().unwrap(), "--out", out.to_str().unwrap()];
        let defaults: Vec<&str> = [("--steps", "3"), ("--batch-size", "4")].iter().filter(|(f, _)| !extra.contains(f)).flat_map(|(f, v)| [*f, *v]).collect();
        maq(&[&base[..], &defaults, extra].concat())
    };
    let ok = |res: std::process::Output| assert!(res.status.success(), "{}", String::from_utf8_lossy(&res.stderr));
    let err = |res: std::process::Output| -> String {
        assert!(!res.status.success());
        String::from_utf8_lossy(&res.stderr).into_owned()
    };
    ok(train(&run1, &[]));
    let metrics = std::fs::read_to_string(run1.join("metrics.csv")).unwrap();
    assert!(err(train(&run1, &[])).contains("already holds a training run"));
    assert_eq!(std::fs::read_to_string(run1.join("metrics.csv")).unwrap(), metrics, "the refused run changed nothing");
    let e = err(train(&run1, &["--resume", "--steps", "4", "--batch-size", "2"]));
    assert!(e.contains("batch_size was 4, now 2"), "{e}");
    let e = err(train(&run1, &["--resume", "--steps", "4", "--queries", "maq"]));
    assert!(e.contains("fixed queries"), "{e}");

    // Fine-tuning into MAQ-ACT with a learning rate too small to move a weight: the start is the checkpoint.
    let run2 = dir.path().join("run2");
    let ckpt = run1.join("checkpoints/step_00000003");
    let tiny = ["--checkpoint", ckpt.to_str().unwrap(), "--queries", "maq", "--num-queries", "3", "--lr", "1e-30", "--lr-backbone", "1e-30", "--weight-decay", "0"];
    ok(train(&run2, &tiny));
    let load = |d: &std::path::Path| candle_core::safetensors::load(d.join("model.safetensors"), &candle_core::Device::Cpu).unwrap();
    let (before, after) = (load(&ckpt), load(&run2.join("checkpoints/step_00000003")));
    let mut shared = 0;
    for (name, t) in &after {
        match before.get(name) {
            Some(b) => {
                let d = (t - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
                assert_eq!(d, 0.0, "{name} does not start from the checkpoint");
                shared += 1;
            }
            None => assert!(name.contains("maq") || name.contains("queries"), "{name} is neither the checkpoint's nor MAQ's"),
        }
    }
    assert!(shared > 20 && after.len() > shared, "{shared} shared of {}", after.len());

    // --overwrite moves the old run aside.
    ok(train(&run1, &["--overwrite"]));
    let aside: Vec<_> = std::fs::read_dir(dir.path()).unwrap().filter_map(|e| e.ok()).filter(|e| e.file_name().to_string_lossy().starts_with("run1.replaced-")).collect();
    assert_eq!(aside.len(), 1);
    assert_eq!(std::fs::read_to_string(aside[0].path().join("metrics.csv")).unwrap(), metrics);

    // `maq data generate` does not overwrite a file either.
    let e = err(maq(&["data", "generate", "--episodes", "1", "--image", "none", "--out", data.to_str().unwrap()]));
    assert!(e.contains("--overwrite"), "{e}");
}
