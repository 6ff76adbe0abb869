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
