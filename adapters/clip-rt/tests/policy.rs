//! The tiny preset as a `maq::Policy`: shapes, every trainable tensor gets a gradient (full fine-tuning,
//! MAQ, LoRA), a tiny batch is overfit, saved policies reload to the same actions, and bad input is
//! rejected with a clear message.

mod support;

use std::collections::HashSet;

use candle_core::{DType, Device, Tensor};
use maq::train::{AdamW, AdamWConfig, ParamGroup};
use maq::{Batch, ComputeDtype, Feature, FeatureKind, Mode, Policy};
use maq_clip_rt::{clip_rt_lora_config, config_for_dataset, BaseWeights, ClipRtConfig, ClipRtPolicy};

const CAMERA: &str = "observation.images.top";

/// The tiny geometry with a short chunk (K = 4 × 3) for speed; `maq` swaps in a 4-query mixture.
fn tiny(maq: bool) -> ClipRtConfig {
    let mut cfg = ClipRtConfig::tiny();
    (cfg.chunk_size, cfg.action_dim) = (4, 3);
    if maq {
        cfg.queries = cfg.query_config(&maq::QueryChoice::maq(4, None)).unwrap();
    }
    cfg
}

/// Two observations of another size than the tower's (resized), with targets, the second half padded.
fn batch(cfg: &ClipRtConfig, seed: u64) -> Batch {
    let dev = Device::Cpu;
    let values = |n: usize, scale: f32| -> Vec<f32> {
        (0..n).map(|i| ((i as u64 * 2654435761 + seed * 97) % 1000) as f32 / 1000.0 * scale).collect()
    };
    let (k, a) = (cfg.chunk_size, cfg.action_dim);
    let images = Tensor::from_vec(values(2 * 3 * 32 * 40, 1.0), (2, 3, 32, 40), &dev).unwrap();
    let actions = (Tensor::from_vec(values(2 * k * a, 2.0), (2, k, a), &dev).unwrap() - 1.0).unwrap();
    let pad = Tensor::from_vec((0..2 * k).map(|i| u8::from(i >= k + k / 2)).collect::<Vec<_>>(), (2, k), &dev).unwrap();
    let mut b = Batch::new().with(CAMERA, images).with("action", actions).with("action_is_pad", pad);
    b = b.with("observation.state", Tensor::zeros((2, 5), DType::F32, &dev).unwrap());
    b.instructions = vec!["put the bowl on the stove".into(), "open the top drawer of the cabinet".into()];
    b
}

fn nonzero(g: &Tensor) -> bool {
    g.abs().unwrap().sum_all().unwrap().to_dtype(DType::F32).unwrap().to_scalar::<f32>().unwrap() > 0.0
}

/// Every tensor of every trainable group gets a non-zero gradient; what is left out gets none.
fn assert_every_trainable_tensor_gets_a_gradient(policy: &ClipRtPolicy, cfg: &ClipRtConfig, expect_groups: &[&str]) {
    let out = policy.forward(&batch(cfg, 0), Mode::Train { step: 2, seed: 1 }).unwrap();
    assert_eq!(out.actions.dims(), [2, cfg.chunk_size, cfg.action_dim]);
    let names: Vec<&str> = out.losses.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(names, if cfg.queries.kind() == maq::QueryKind::Maq { vec!["l1", "load_balance"] } else { vec!["l1"] });
    let grads = out.total_loss().unwrap().backward().unwrap();
    let groups = policy.trainable_groups();
    assert_eq!(groups.iter().map(|g| g.name.as_str()).collect::<Vec<_>>(), expect_groups);
    let mut trainable = HashSet::new();
    for group in &groups {
        for (name, var) in &group.vars {
            let g = grads.get(var.as_tensor()).unwrap_or_else(|| panic!("{name} ({}) gets no gradient", group.name));
            assert!(nonzero(g), "{name} ({}) has an all-zero gradient", group.name);
            trainable.insert(name.clone());
        }
    }
    let data = policy.varmap().data().lock().unwrap();
    for (name, var) in data.iter().filter(|(n, _)| !trainable.contains(*n)) {
        assert!(grads.get(var.as_tensor()).is_none_or(|g| !nonzero(g)), "{name} is left out but gets a gradient");
        assert!(name == "logit_scale" || name == "token_embedding2.weight", "{name} is left out of training");
    }
}

#[test]
fn every_trainable_tensor_gets_a_gradient_full_and_maq() {
    for maq in [false, true] {
        let cfg = tiny(maq);
        let policy = ClipRtPolicy::new(cfg.clone(), 0, &Device::Cpu).unwrap();
        let groups: &[&str] = if maq { &["backbone", "heads", "queries", "no_decay"] } else { &["backbone", "heads", "no_decay"] };
        assert_every_trainable_tensor_gets_a_gradient(&policy, &cfg, groups);
    }
}

/// LoRA on the towers (frozen, in bf16), the decoder, head and queries in full: once B has moved off zero
/// (A's gradient goes through B), every LoRA matrix and trained module gets a gradient; the towers are no
/// variables at all.
#[test]
fn lora_fine_tuning_trains_adapters_decoder_and_queries() {
    let cfg = tiny(true);
    let policy = ClipRtPolicy::for_finetuning(
        cfg.clone(),
        BaseWeights::Seeded { seed: 5 },
        ComputeDtype::Bf16,
        clip_rt_lora_config(2, 4.0),
        None,
        0,
        &Device::Cpu,
    )
    .unwrap();
    assert_eq!(policy.network().tower_dtype(), DType::BF16);
    {
        let data = policy.varmap().data().lock().unwrap();
        assert!(data.keys().all(|n| !n.starts_with("visual.") || n.contains(".lora_")), "frozen tower tensors are no variables");
        let adapted = data.keys().filter(|n| n.ends_with(".lora_B.weight")).count();
        assert_eq!(adapted, 3 * (cfg.vision.layers + cfg.text.layers), "out_proj, c_fc and c_proj of every tower block");
        for (name, var) in data.iter().filter(|(n, _)| n.ends_with(".lora_B.weight")) {
            var.set(&Tensor::randn(0f32, 0.1, var.dims(), &Device::Cpu).unwrap()).unwrap_or_else(|e| panic!("{name}: {e}"));
        }
    }
    assert_every_trainable_tensor_gets_a_gradient(&policy, &cfg, &["lora", "heads", "queries", "no_decay"]);
}

#[test]
fn a_tiny_batch_is_overfit() {
    let cfg = tiny(true);
    let policy = ClipRtPolicy::new(cfg.clone(), 1, &Device::Cpu).unwrap();
    let groups =
        policy.trainable_groups().into_iter().map(|g| ParamGroup { name: g.name, lr: 2e-3, weight_decay: 0.0, vars: g.vars }).collect();
    let mut opt = AdamW::new(groups, AdamWConfig { beta1: 0.9, beta2: 0.98, eps: 1e-6 }).unwrap();
    let b = batch(&cfg, 3);
    let mut losses = Vec::new();
    for step in 0..40 {
        let out = policy.forward(&b, Mode::Train { step, seed: 0 }).unwrap();
        let l1 = out.losses[0].1.to_scalar::<f32>().unwrap();
        let grads = out.total_loss().unwrap().backward().unwrap();
        opt.step(&grads, 1.0).unwrap();
        losses.push(l1);
    }
    let (first, last) = (losses[0], *losses.last().unwrap());
    assert!(last < 0.3 * first, "L1 went from {first} to {last}: {losses:?}");
    eprintln!("L1 {first} -> {last}");
    let maq::Prediction { routing, .. } = policy.predict(&b).unwrap();
    let gates = routing.expect("MAQ routes").gates.sum(1).unwrap().to_vec1::<f32>().unwrap();
    assert!(gates.iter().all(|s| (s - 1.0).abs() < 1e-5), "gates sum to one: {gates:?}");
}

fn assert_same_actions(a: &ClipRtPolicy, b: &ClipRtPolicy, cfg: &ClipRtConfig) {
    let x = batch(cfg, 7);
    let (a, b) = (a.predict(&x).unwrap(), b.predict(&x).unwrap());
    let ((pa, ra), (pb, rb)) = ((a.actions, a.routing), (b.actions, b.routing));
    assert_eq!(support::max_diff(&pa, &pb), 0.0, "reloaded actions differ");
    if let (Some(ra), Some(rb)) = (ra, rb) {
        assert_eq!(support::max_diff(&ra.gates, &rb.gates), 0.0);
    }
}

#[test]
fn saved_policies_reload_to_the_same_actions() {
    for maq in [false, true] {
        let cfg = tiny(maq);
        let policy = ClipRtPolicy::new(cfg.clone(), 2, &Device::Cpu).unwrap();
        let dir = tempfile::tempdir().unwrap();
        policy.save(dir.path()).unwrap();
        let saved: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.path().join("config.json")).unwrap()).unwrap();
        assert_eq!(saved["query_provider"], cfg.queries.kind().name());
        assert!(dir.path().join("tokenizer.json").is_file());
        let back = ClipRtPolicy::load_dir(dir.path(), &Device::Cpu).unwrap();
        assert_eq!(back.config(), &cfg);
        assert_same_actions(&policy, &back, &cfg);
    }
    // LoRA: the adapter in PEFT's layout, the weights file with only what trains in full, the towers rebuilt.
    let cfg = tiny(false);
    let policy = ClipRtPolicy::for_finetuning(
        cfg.clone(),
        BaseWeights::Seeded { seed: 9 },
        ComputeDtype::F32,
        clip_rt_lora_config(2, 4.0),
        None,
        0,
        &Device::Cpu,
    )
    .unwrap();
    for (_, var) in policy.varmap().data().lock().unwrap().iter().filter(|(n, _)| n.ends_with(".lora_B.weight")) {
        var.set(&Tensor::randn(0f32, 0.1, var.dims(), &Device::Cpu).unwrap()).unwrap();
    }
    let dir = tempfile::tempdir().unwrap();
    policy.save(dir.path()).unwrap();
    assert!(dir.path().join("lora_adapter/adapter_model.safetensors").is_file());
    let weights = candle_core::safetensors::load(dir.path().join("model.safetensors"), &Device::Cpu).unwrap();
    assert!(weights.keys().all(|n| maq_clip_rt::model::is_clip_rt_addition(n)), "only the decoder and head are in the weights file");
    let back = ClipRtPolicy::load_dir(dir.path(), &Device::Cpu).unwrap();
    assert!(back.is_finetuned());
    assert_same_actions(&policy, &back, &cfg);
}

#[test]
fn a_saved_policy_with_a_bad_tensor_is_refused() {
    let cfg = tiny(false);
    let dir = tempfile::tempdir().unwrap();
    ClipRtPolicy::new(cfg, 0, &Device::Cpu).unwrap().save_dir(dir.path()).unwrap();
    let path = dir.path().join("model.safetensors");
    let mut weights = candle_core::safetensors::load(&path, &Device::Cpu).unwrap();
    weights.remove("action_head.fc2.bias");
    weights.insert("visual.proj".into(), Tensor::zeros((3, 3), DType::F32, &Device::Cpu).unwrap());
    candle_core::safetensors::save(&weights, &path).unwrap();
    let err = ClipRtPolicy::load_dir(dir.path(), &Device::Cpu).err().unwrap().to_string();
    assert!(
        err.contains("model.safetensors")
            && err.contains("missing tensor 'action_head.fc2.bias'")
            && err.contains("'visual.proj' has shape [3, 3]"),
        "{err}"
    );
}

#[test]
fn bad_input_is_rejected_naming_the_problem() {
    let cfg = tiny(false);
    let policy = ClipRtPolicy::new(cfg.clone(), 0, &Device::Cpu).unwrap();
    let dev = Device::Cpu;
    let err = |b: Batch| policy.predict(&b).err().map(|e| e.to_string()).unwrap_or_else(|| panic!("accepted"));
    let mut b = batch(&cfg, 0);
    b.tensors.remove(CAMERA);
    assert!(err(b).contains("no camera image"));
    let b = batch(&cfg, 0).with("observation.images.wrist", Tensor::zeros((2, 3, 28, 28), DType::F32, &dev).unwrap());
    assert!(err(b).contains("one camera"));
    let b = batch(&cfg, 0).with(CAMERA, Tensor::zeros((2, 1, 28, 28), DType::F32, &dev).unwrap());
    let e = err(b);
    assert!(e.contains(CAMERA) && e.contains("(B, 3, H, W)"), "{e}");
    let nan = (Tensor::ones((2, 3, 28, 28), DType::F32, &dev).unwrap() * f64::NAN).unwrap();
    assert!(err(batch(&cfg, 0).with(CAMERA, nan)).contains("NaN"));
    let mut b = batch(&cfg, 0);
    b.instructions.clear();
    assert!(err(b).contains("no task instructions"));
    let mut b = batch(&cfg, 0);
    b.instructions.pop();
    assert!(err(b).contains("2 images for 1 task instructions"));
    let mut b = batch(&cfg, 0);
    b.instructions[1] = "  ".into();
    assert!(err(b).contains("sample 1 has no task instruction"));
    assert!(err(batch(&cfg, 0).with("language_tokens", Tensor::zeros(2, DType::F32, &dev).unwrap())).contains("unexpected keys"));
    let b = batch(&cfg, 0).with("action", Tensor::zeros((2, 5, 3), DType::F32, &dev).unwrap());
    let e = policy.forward(&b, Mode::Eval).err().unwrap().to_string();
    assert!(e.contains("'action' has shape [2, 5, 3]"), "{e}");
}

#[test]
fn a_dataset_sets_the_camera_and_the_action_width() {
    let feature = |name: &str, kind, shape: Vec<usize>| Feature { name: name.into(), kind, shape };
    let features = vec![
        feature(CAMERA, FeatureKind::Visual, vec![3, 64, 64]),
        feature("observation.state", FeatureKind::State, vec![4]),
        feature("action", FeatureKind::Action, vec![2]),
    ];
    let cfg = config_for_dataset(ClipRtConfig::tiny(), &features).unwrap();
    assert_eq!((cfg.camera.as_deref(), cfg.action_dim, cfg.chunk_size), (Some(CAMERA), 2, 8));
    let policy = ClipRtPolicy::new(cfg, 0, &Device::Cpu).unwrap();
    assert_eq!((policy.spec().inputs[0].name.as_str(), policy.spec().action_dim), (CAMERA, 2));
    let two = [features.clone(), vec![feature("observation.images.wrist", FeatureKind::Visual, vec![3, 64, 64])]].concat();
    assert!(config_for_dataset(ClipRtConfig::tiny(), &two).unwrap_err().to_string().contains("one camera"));
}

/// Every router can drive the mixture, and a provider of the caller's is used as given.
#[test]
fn every_router_and_an_injected_provider_run() {
    for router in maq::RouterKind::ALL {
        let mut cfg = tiny(false);
        cfg.queries = cfg.query_config(&maq::QueryChoice::maq(3, Some(router))).unwrap();
        let policy = ClipRtPolicy::new(cfg.clone(), 0, &Device::Cpu).unwrap();
        let maq::Prediction { actions, routing } = policy.predict(&batch(&cfg, 1)).unwrap();
        assert_eq!(actions.dims(), [2, 4, 3], "{router}");
        assert_eq!(routing.expect("routes").gates.dims(), [2, 3], "{router}");
    }
    let cfg = tiny(false);
    let zeros = Box::new(maq::PlaceholderQueries::zeros(cfg.action_tokens(), cfg.text.width, DType::F32, &Device::Cpu));
    let varmap = candle_nn::VarMap::new();
    let vb = maq::params::seeded_var_builder(&varmap, 0, DType::F32, &Device::Cpu);
    let net = maq_clip_rt::ClipRtModel::with_query_provider(&cfg, maq_clip_rt::ClipRtBuilders::single(vb), None, Some(zeros)).unwrap();
    assert_eq!(net.query_provider().kind(), maq::QueryKind::Placeholder);
    let wrong = Box::new(maq::PlaceholderQueries::zeros(5, cfg.text.width, DType::F32, &Device::Cpu));
    let vb = maq::params::seeded_var_builder(&candle_nn::VarMap::new(), 0, DType::F32, &Device::Cpu);
    let err = maq_clip_rt::ClipRtModel::with_query_provider(&cfg, maq_clip_rt::ClipRtBuilders::single(vb), None, Some(wrong))
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("K = 12"), "{err}");
}
