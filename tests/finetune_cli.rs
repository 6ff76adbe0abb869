//! `maq finetune --backbone openvla-oft --lora` end to end on the tiny preset: an MCAP episode file → L1
//! falls → PEFT adapter + heads → `--resume` equals an uninterrupted run → `--merge` → `maq infer`
//! reproduces the fine-tuned policy's actions; bad input fails with a clear message.

use std::collections::HashMap;
use std::path::Path;
use std::process::Command;

use candle_core::{Device, Tensor};
use maq::{Batch, Feature, FeatureKind};
use maq_data::{write_mcap, Episode, FrameValues, InMemoryDataset};

fn maq(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_maq")).args(args).env("RAYON_NUM_THREADS", "2").output().expect("run maq")
}

fn ok(args: &[&str]) -> String {
    let out = maq(args);
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(out.status.success(), "maq {args:?} failed: {err}");
    err
}

fn fails(args: &[&str]) -> String {
    let out = maq(args);
    assert!(!out.status.success(), "maq {args:?} should fail");
    String::from_utf8_lossy(&out.stderr).to_string()
}

/// Two tasks whose actions follow the state (learnable), a 24×32 top camera; `action_dim` wide actions.
fn dataset(action_dim: usize, camera: bool, task: bool) -> InMemoryDataset {
    let mut features = vec![Feature { name: "observation.state".into(), kind: FeatureKind::State, shape: vec![3] }];
    if camera {
        features.push(Feature { name: "observation.images.top".into(), kind: FeatureKind::Visual, shape: vec![3, 24, 32] });
    }
    features.push(Feature { name: "action".into(), kind: FeatureKind::Action, shape: vec![action_dim] });
    let episodes = (0..4)
        .map(|e| {
            let n = 16;
            let state: Vec<f32> = (0..n * 3).map(|i| ((e * 17 + i) as f32 * 0.21).sin()).collect();
            let sign = if e % 2 == 0 { 1.0 } else { -1.0 };
            let action: Vec<f32> = (0..n * action_dim).map(|i| sign * state[(i / action_dim) * 3 + i % 3] * 0.8 + 0.1).collect();
            let mut values = vec![("observation.state".into(), FrameValues::F32(state))];
            if camera {
                values.push((
                    "observation.images.top".into(),
                    FrameValues::U8((0..n * 3 * 24 * 32).map(|i| ((i * 7 + e * 40) % 256) as u8).collect()),
                ));
            }
            values.push(("action".into(), FrameValues::F32(action)));
            let task = task.then(|| if e % 2 == 0 { "push the block left".to_string() } else { "push the block right".to_string() });
            Episode { frames: n, task, stages: None, values }
        })
        .collect();
    InMemoryDataset::new(features, 50.0, episodes).unwrap()
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        if entry.path().is_dir() {
            copy_dir(&entry.path(), &to.join(entry.file_name()));
        } else {
            std::fs::copy(entry.path(), to.join(entry.file_name())).unwrap();
        }
    }
}

fn read(path: &Path) -> HashMap<String, Tensor> {
    candle_core::safetensors::load(path, &Device::Cpu).unwrap()
}

fn column(csv: &str, name: &str) -> Vec<f64> {
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let i = header.iter().position(|h| *h == name).unwrap_or_else(|| panic!("no column {name} in {header:?}"));
    lines.map(|l| l.split(',').nth(i).unwrap().parse().unwrap()).collect()
}

#[test]
fn finetune_resume_merge_and_infer() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("demos.mcap");
    write_mcap(&data, &dataset(2, true, true)).unwrap();
    let d = data.to_str().unwrap();
    let full = dir.path().join("full");
    let split = dir.path().join("split");
    let args = |out: &Path, steps: &'static str| -> Vec<String> {
        [
            "finetune",
            "--backbone",
            "openvla-oft",
            "--lora",
            "--lora-rank",
            "4",
            "--preset",
            "tiny",
            "--queries",
            "maq",
            "--num-queries",
            "3",
            "--dataset",
            d,
            "--out",
            out.to_str().unwrap(),
            "--steps",
            steps,
            "--batch-size",
            "4",
            "--lr",
            "3e-3",
            "--save-every",
            "12",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect()
    };
    let run = |a: Vec<String>, extra: &[&str]| ok(&a.iter().map(|s| s.as_str()).chain(extra.iter().copied()).collect::<Vec<_>>());

    // Uninterrupted, with merge.
    run(args(&full, "24"), &["--merge"]);
    let csv = std::fs::read_to_string(full.join("metrics.csv")).unwrap();
    let l1 = column(&csv, "l1");
    assert_eq!(l1.len(), 24);
    assert!(column(&csv, "load_balance").iter().all(|v| v.is_finite()));
    let (first, last) = (l1[..4].iter().sum::<f64>() / 4.0, l1[20..].iter().sum::<f64>() / 4.0);
    assert!(last < 0.8 * first, "L1 did not fall: first {first:.4}, last {last:.4} ({l1:?})");
    let ckpt = full.join("checkpoints/step_00000024");
    let adapter = read(&ckpt.join("lora_adapter/adapter_model.safetensors"));
    let cfg: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(ckpt.join("lora_adapter/adapter_config.json")).unwrap()).unwrap();
    assert_eq!((cfg["peft_type"].as_str(), cfg["r"].as_u64(), cfg["target_modules"].as_str()), (Some("LORA"), Some(4), Some("all-linear")));
    let q_b = &adapter["base_model.model.language_model.model.layers.0.self_attn.q_proj.lora_B.weight"];
    assert!(q_b.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap() > 0.0, "LoRA B trained");
    for f in ["model.safetensors", "normalizer.safetensors", "config.json", "optimizer.safetensors"] {
        assert!(ckpt.join(f).is_file(), "{f} missing from the checkpoint");
    }
    let index: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(full.join("merged/model.safetensors.index.json")).unwrap()).unwrap();
    assert!(index["weight_map"]["language_model.model.layers.0.self_attn.q_proj.weight"].is_string());

    // A run killed after its step-12 checkpoint (LATEST still names it), resumed to 24: the same
    // weights, bit for bit.
    std::fs::create_dir_all(split.join("checkpoints")).unwrap();
    let step12 = "step_00000012";
    copy_dir(&full.join("checkpoints").join(step12), &split.join("checkpoints").join(step12));
    std::fs::write(split.join("checkpoints/LATEST"), step12).unwrap();
    std::fs::copy(full.join("metrics.csv"), split.join("metrics.csv")).unwrap();
    run(args(&split, "24"), &["--resume"]);
    let resumed = std::fs::read_to_string(split.join("metrics.csv")).unwrap();
    assert_eq!(column(&resumed, "loss"), column(&csv, "loss"), "the resumed run's losses differ");
    for file in ["lora_adapter/adapter_model.safetensors", "model.safetensors"] {
        let (a, b) = (read(&ckpt.join(file)), read(&split.join("checkpoints/step_00000024").join(file)));
        assert_eq!(a.len(), b.len());
        for (k, t) in &a {
            let diff = (t - &b[k]).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
            assert_eq!(diff, 0.0, "{file} {k}: resumed run differs by {diff}");
        }
    }

    // `maq infer` on the run directory: the adapter reloads and gives the fine-tuned policy's actions.
    let s = Tensor::new(&[[0.1f32, -0.2, 0.3], [0.5, 0.0, -0.4]], &Device::Cpu).unwrap();
    let img = Tensor::rand(0f32, 1.0, (2, 3, 24, 32), &Device::Cpu).unwrap();
    let obs: HashMap<String, Tensor> =
        [("observation.state".to_string(), s.clone()), ("observation.images.top".to_string(), img.clone())].into();
    let obs_path = dir.path().join("obs.safetensors");
    candle_core::safetensors::save(&obs, &obs_path).unwrap();
    let pred = dir.path().join("pred.safetensors");
    let (o, p) = (obs_path.to_str().unwrap(), pred.to_str().unwrap());
    ok(&["infer", "--checkpoint", full.to_str().unwrap(), "--observation", o, "--out", p, "--instruction", "push the block left"]);
    let out = read(&pred);
    assert_eq!(out["action"].dims(), [2, 3, 2]);
    assert_eq!(out["gates"].dims(), [2, 3]);
    let policy = maq_openvla_oft::OftPolicy::load_dir(&ckpt, &Device::Cpu).unwrap();
    let mut batch = Batch::new().with("observation.state", s).with("observation.images.top", img);
    batch.instructions = vec!["push the block left".into(); 2];
    let batch = maq_openvla_oft::prepare_cameras(policy.config(), batch).unwrap();
    let expected = policy.predict_chunk(&batch).unwrap();
    let diff = (&out["action"] - &expected).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
    assert_eq!(diff, 0.0, "maq infer differs from the reloaded policy by {diff}");
    let e = fails(&["infer", "--checkpoint", full.to_str().unwrap(), "--observation", o, "--out", p]);
    assert!(e.contains("--instruction"), "{e}");

    // Resuming on a dataset with another action width names the mismatch.
    let wide = dir.path().join("wide.mcap");
    write_mcap(&wide, &dataset(3, true, true)).unwrap();
    let mut a = args(&split, "30");
    let i = a.iter().position(|s| s == d).unwrap();
    a[i] = wide.to_str().unwrap().to_string();
    let e = fails(&a.iter().map(|s| s.as_str()).chain(["--resume"]).collect::<Vec<_>>());
    assert!(e.contains("action dim 2") && e.contains("3"), "{e}");
}

/// Fine-tuning from a checkpoint in the Hugging Face layout (the tiny one the generator writes) with its
/// bf16 shards kept in bf16 (`--dtype bf16`): its weights and tokenizer are the base, the action head and
/// proprio projector of another width start fresh, and the saved policy reloads from the checkpoint in
/// bf16 to the same actions.
#[test]
fn finetune_from_a_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("demos.mcap");
    write_mcap(&data, &dataset(2, true, true)).unwrap();
    let checkpoint = Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/openvla_oft_ckpt/checkpoint");
    let out = dir.path().join("run");
    ok(&[
        "finetune",
        "--backbone",
        "openvla-oft",
        "--lora",
        "--lora-rank",
        "4",
        "--checkpoint",
        checkpoint.to_str().unwrap(),
        "--preset",
        "tiny",
        "--dataset",
        data.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--steps",
        "6",
        "--batch-size",
        "2",
        "--save-every",
        "6",
        "--dtype",
        "bf16",
    ]);
    let ckpt = out.join("checkpoints/step_00000006");
    let saved: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(ckpt.join("config.json")).unwrap()).unwrap();
    assert_eq!(saved["finetune"]["base"]["kind"], "checkpoint", "{saved}");
    assert_eq!(saved["tokenizer"], "tokenizer_json", "the checkpoint's tokenizer is used");
    assert_eq!(saved["finetune"]["base_dtype"], "bf16", "{saved}");
    let l1 = column(&std::fs::read_to_string(out.join("metrics.csv")).unwrap(), "l1");
    assert!(l1.len() == 6 && l1.iter().all(|l| l.is_finite()), "{l1:?}");

    // Four fixed observations (the training frames' patterns, so no run depends on a random draw): the
    // bf16/f32 drift below is measured over all four, which evens out how close a single one happens to
    // sit to a bf16 rounding boundary.
    let s = Tensor::new(&[[0.1f32, -0.2, 0.3], [0.5, 0.0, -0.4], [-0.3, 0.6, 0.2], [0.0, -0.5, -0.1]], &Device::Cpu).unwrap();
    let pixels: Vec<f32> = (0..4 * 3 * 24 * 32).map(|i| ((i * 7 + (i / (3 * 24 * 32)) * 40) % 256) as f32 / 255.0).collect();
    let img = Tensor::from_vec(pixels, (4, 3, 24, 32), &Device::Cpu).unwrap();
    let obs: HashMap<String, Tensor> =
        [("observation.state".to_string(), s.clone()), ("observation.images.top".to_string(), img.clone())].into();
    let obs_path = dir.path().join("obs.safetensors");
    candle_core::safetensors::save(&obs, &obs_path).unwrap();
    let pred = dir.path().join("pred.safetensors");
    ok(&[
        "infer",
        "--checkpoint",
        out.to_str().unwrap(),
        "--observation",
        obs_path.to_str().unwrap(),
        "--out",
        pred.to_str().unwrap(),
        "--instruction",
        "push the block left",
    ]);
    let policy = maq_openvla_oft::OftPolicy::load_dir(&ckpt, &Device::Cpu).unwrap();
    assert_eq!(policy.network().dtype(), candle_core::DType::BF16, "the base is rebuilt in the dtype it was trained in");
    let mut batch = Batch::new().with("observation.state", s).with("observation.images.top", img);
    batch.instructions = vec!["push the block left".into(); 4];
    let batch = maq_openvla_oft::prepare_cameras(policy.config(), batch).unwrap();
    let expected = policy.predict_chunk(&batch).unwrap();
    let actions = &read(&pred)["action"];
    assert_eq!(actions.dims(), [4, policy.config().chunk_size, 2]);
    let diff = (actions - &expected).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
    assert_eq!(diff, 0.0, "maq infer differs from the reloaded policy by {diff}");

    // `--dtype f32` rebuilds the bf16-trained base in f32: the same policy within bf16's drift.
    ok(&[
        "infer",
        "--checkpoint",
        out.to_str().unwrap(),
        "--observation",
        obs_path.to_str().unwrap(),
        "--out",
        pred.to_str().unwrap(),
        "--instruction",
        "push the block left",
        "--dtype",
        "f32",
    ]);
    let widened = &read(&pred)["action"];
    let norm = |t: &Tensor| t.sqr().unwrap().sum_all().unwrap().sqrt().unwrap().to_scalar::<f32>().unwrap();
    let relative = norm(&(widened - actions).unwrap()) / norm(actions);
    // bf16 keeps 8 significant bits and the tiny random-weight base amplifies them: 3.0% over these four
    // observations on Zen 5 (both kernel paths); single random images gave 0.7–8.1% across machines. The
    // bound still tells a base rebuilt wrongly (other weights, fresh heads), whose actions are unrelated.
    assert!(relative > 0.0 && relative < 1.0 / 8.0, "f32 and bf16 bases give actions {relative} apart (relative L2)");
}

#[test]
fn bad_input_is_rejected_clearly() {
    let dir = tempfile::tempdir().unwrap();
    let no_camera = dir.path().join("state_only.mcap");
    write_mcap(&no_camera, &dataset(2, false, true)).unwrap();
    let no_task = dir.path().join("no_task.mcap");
    write_mcap(&no_task, &dataset(2, true, false)).unwrap();
    let out = dir.path().join("run");
    let o = out.to_str().unwrap();
    let common = |data: &Path| -> Vec<String> {
        [
            "finetune",
            "--backbone",
            "openvla-oft",
            "--preset",
            "tiny",
            "--dataset",
            data.to_str().unwrap(),
            "--out",
            o,
            "--steps",
            "2",
            "--batch-size",
            "2",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect()
    };
    let with = |base: Vec<String>, extra: &[&str]| fails(&base.iter().map(|s| s.as_str()).chain(extra.iter().copied()).collect::<Vec<_>>());

    let e = with(common(&no_task), &[]);
    assert!(e.contains("--lora"), "{e}");
    let e = with(common(&no_camera), &["--lora"]);
    assert!(e.contains("no camera feature") && e.contains("state_only.mcap"), "{e}");
    let e = with(common(&no_task), &["--lora"]);
    assert!(e.contains("no task instruction"), "{e}");
    let nt = no_task.to_str().unwrap();
    let e = fails(&["finetune", "--backbone", "openvla-oft", "--lora", "--preset", "huge", "--dataset", nt, "--out", o]);
    assert!(e.contains("unknown preset 'huge'"), "{e}");
    let e = fails(&["finetune", "--backbone", "openvla-oft", "--lora", "--checkpoint", "/no/such/dir", "--dataset", nt, "--out", o]);
    assert!(e.contains("/no/such/dir"), "{e}");
    let e = fails(&["finetune", "--backbone", "act", "--lora", "--preset", "tiny", "--dataset", nt, "--out", o]);
    assert!(e.contains("maq train"), "{e}");
    let e = with(common(&no_task), &["--lora", "--device", "tpu"]);
    assert!(e.contains("'tpu'") && e.contains("cpu, cuda, cuda:N"), "{e}");
    let e = with(common(&no_task), &["--lora", "--dtype", "int8"]);
    assert!(e.contains("int8") && e.contains("bf16"), "{e}");
    if !candle_core::utils::cuda_is_available() {
        let e = with(common(&no_task), &["--lora", "--device", "cuda:0"]);
        assert!(e.contains("--features cuda"), "{e}");
    }
}

/// A fine-tuned OpenVLA-OFT policy (MAQ) trained on the built-in simulator's demonstrations (top camera and
/// task instruction) rolls out there with `maq eval`: every batch carries the task's instruction, and the
/// router's gates are traced against the expert's stages.
#[test]
fn a_finetuned_policy_is_evaluated_in_the_builtin_simulator() {
    let dir = tempfile::tempdir().unwrap();
    let (data, run, eval) = (dir.path().join("demos.mcap"), dir.path().join("run"), dir.path().join("eval"));
    let s = |p: &Path| p.to_str().unwrap().to_string();
    ok(&["data", "generate", "--env", "builtin:transfer-cube", "--episodes", "1", "--image", "32x40", "--out", &s(&data)]);
    ok(&[
        "finetune",
        "--backbone",
        "openvla-oft",
        "--lora",
        "--lora-rank",
        "4",
        "--preset",
        "tiny",
        "--queries",
        "maq",
        "--num-queries",
        "3",
        "--dataset",
        &s(&data),
        "--out",
        &s(&run),
        "--steps",
        "2",
        "--batch-size",
        "2",
    ]);
    ok(&[
        "eval",
        "--checkpoint",
        &s(&run),
        "--env",
        "builtin:transfer-cube",
        "--episodes",
        "2",
        "--stage-episodes",
        "1",
        "--out",
        &s(&eval),
    ]);
    let report: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(eval.join("eval.json")).unwrap()).unwrap();
    assert_eq!(report["tasks"][0]["task"], "transfer-cube");
    assert_eq!(report["tasks"][0]["episodes"], 2);
    assert!(report["stage_agreement_all_tasks"]["steps"].as_u64().unwrap() > 0, "MAQ's gates are traced: {report}");
    let routing = std::fs::read_to_string(eval.join("routing.csv")).unwrap();
    assert!(routing.lines().count() > 1, "rollout chunks' gates are written");
}
