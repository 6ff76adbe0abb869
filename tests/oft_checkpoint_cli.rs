//! `maq infer` and `maq audit --checkpoint` on an OpenVLA-OFT checkpoint in its Hugging Face layout (the tiny
//! one scripts/gen_oft_checkpoint.py writes, with the reference's actions).

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use candle_core::{Device, Tensor};

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/openvla_oft_ckpt")
}

fn maq(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_maq")).args(args).env("RAYON_NUM_THREADS", "1").output().expect("run maq")
}

/// The reference's two camera images and proprio as a `maq infer` observation file in `dir`.
fn write_observation(reference: &HashMap<String, Tensor>, dir: &Path) -> PathBuf {
    let raw = &reference["raw_images"]; // (B, 2 cameras, 3, S, S)
    let mut obs: HashMap<String, Tensor> = HashMap::new();
    for (i, camera) in ["observation.images.top", "observation.images.wrist"].iter().enumerate() {
        obs.insert(camera.to_string(), raw.narrow(1, i, 1).unwrap().squeeze(1).unwrap().contiguous().unwrap());
    }
    obs.insert("observation.state".into(), reference["proprio"].clone());
    let obs_path = dir.join("obs.safetensors");
    candle_core::safetensors::save(&obs, &obs_path).unwrap();
    obs_path
}

#[test]
fn infer_runs_an_oft_checkpoint_like_the_reference() {
    let reference = candle_core::safetensors::load(fixtures().join("reference.safetensors"), &Device::Cpu).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let obs_path = write_observation(&reference, dir.path());
    let out_path = dir.path().join("out.safetensors");
    let ckpt = fixtures().join("checkpoint");
    let mut args = vec![
        "infer",
        "--checkpoint",
        ckpt.to_str().unwrap(),
        "--observation",
        obs_path.to_str().unwrap(),
        "--out",
        out_path.to_str().unwrap(),
    ];
    args.extend(["--oft-preset", "tiny", "--unnorm-key", "libero_spatial_no_noops"]);
    args.extend(["--instruction", "pick up the black bowl and place it on the plate", "--instruction", "Open the top drawer"]);
    let out = maq(&args);
    assert!(out.status.success(), "maq infer failed: {}", String::from_utf8_lossy(&out.stderr));
    let action = candle_core::safetensors::load(&out_path, &Device::Cpu).unwrap().remove("action").unwrap();
    let diff = (action - &reference["actions"]).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
    assert!(diff <= 1e-4, "maq infer differs from the reference by {diff}");

    // `--dtype bf16` runs the stored bf16 shards as they are: the actions stay within bf16's drift of the
    // reference (relative L2 below 2⁻⁴, as the adapter's bf16 tests allow; measured ≈ 1.5 %).
    let bf16_args: Vec<&str> = args.iter().copied().chain(["--dtype", "bf16"]).collect();
    let out = maq(&bf16_args);
    assert!(out.status.success(), "maq infer --dtype bf16 failed: {}", String::from_utf8_lossy(&out.stderr));
    let action = candle_core::safetensors::load(&out_path, &Device::Cpu).unwrap().remove("action").unwrap();
    let norm = |t: &Tensor| t.sqr().unwrap().sum_all().unwrap().sqrt().unwrap().to_scalar::<f32>().unwrap();
    let relative = norm(&(&action - &reference["actions"]).unwrap()) / norm(&reference["actions"]);
    assert!(relative > 0.0 && relative < 1.0 / 16.0, "bf16 actions are {relative} (relative L2) from the f32 reference");

    // Several datasets' statistics and no --unnorm-key: the error lists them.
    let without_key: Vec<&str> = args.iter().copied().filter(|a| *a != "--unnorm-key" && *a != "libero_spatial_no_noops").collect();
    let out = maq(&without_key);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("libero_object_no_noops"), "{err}");
}

#[test]
fn infer_runs_a_film_checkpoint_like_the_reference() {
    // scripts/gen_oft_film_checkpoint.py's OFT+ layout: a vision_backbone--*_checkpoint.pt turns FiLM on.
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/openvla_oft_film_ckpt");
    let reference = candle_core::safetensors::load(root.join("reference.safetensors"), &Device::Cpu).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let obs_path = write_observation(&reference, dir.path());
    let out_path = dir.path().join("out.safetensors");
    let ckpt = root.join("checkpoint");
    let out = maq(&[
        "infer",
        "--checkpoint",
        ckpt.to_str().unwrap(),
        "--observation",
        obs_path.to_str().unwrap(),
        "--out",
        out_path.to_str().unwrap(),
        "--oft-preset",
        "tiny",
        "--unnorm-key",
        "libero_spatial_no_noops",
        "--instruction",
        "pick up the black bowl and place it on the plate",
        "--instruction",
        "Open the top drawer",
    ]);
    assert!(out.status.success(), "maq infer failed: {}", String::from_utf8_lossy(&out.stderr));
    let action = candle_core::safetensors::load(&out_path, &Device::Cpu).unwrap().remove("action").unwrap();
    let diff = (action - &reference["actions"]).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
    assert!(diff <= 1e-4, "maq infer on the FiLM checkpoint differs from the reference by {diff}");
}

#[test]
fn audit_reads_the_geometry_of_an_oft_checkpoint() {
    let ckpt = fixtures().join("checkpoint");
    let out = maq(&["audit", "--backbone", "openvla-oft", "--checkpoint", ckpt.to_str().unwrap(), "--preset", "tiny", "--json"]);
    assert!(out.status.success(), "maq audit failed: {}", String::from_utf8_lossy(&out.stderr));
    let a: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    // Every tensor of the shards and the two .pt modules, nothing else (the loader checks names and shapes).
    let tensors: usize = ["model-00001-of-00002.safetensors", "model-00002-of-00002.safetensors"]
        .iter()
        .map(|f| candle_core::safetensors::load(ckpt.join(f), &Device::Cpu).unwrap().values().map(|t| t.elem_count()).sum::<usize>())
        .sum();
    let heads: usize = ["action_head--150000_checkpoint.pt", "proprio_projector--150000_checkpoint.pt"]
        .iter()
        .map(|f| candle_core::pickle::read_all(ckpt.join(f)).unwrap().iter().map(|(_, t)| t.elem_count()).sum::<usize>())
        .sum();
    assert_eq!(a["total_params"].as_u64().unwrap() as usize, tensors + heads);
}
