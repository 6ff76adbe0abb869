//! The tiny preset as a `maq::Policy`: every trainable tensor gets a gradient (LoRA adapters included),
//! bad input is rejected with a clear message, and a saved policy reloads to the same actions.

use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;
use maq::{Batch, Mode, Policy};
use maq_lora::LoraBuilder;
use maq_openvla_oft::audit::oft_lora_config;
use maq_openvla_oft::{fuse_camera_images, OftConfig, OftInputs, OftModel, OftPolicy};

mod support;
use support::{identity, maq_tiny};

/// Two observations with instructions of different lengths (so the sequences are padded), with targets.
fn batch(cfg: &OftConfig, with_targets: bool) -> Batch {
    let dev = Device::Cpu;
    let s = cfg.dino.image_size;
    let mut b = Batch::new();
    for camera in &cfg.cameras {
        b = b.with(camera.clone(), Tensor::rand(0f32, 1.0, (2, 3, s, s), &dev).unwrap());
    }
    b = b.with("observation.state", Tensor::randn(0f32, 1.0, (2, cfg.proprio_dim.unwrap()), &dev).unwrap());
    if with_targets {
        b = b.with("action", Tensor::randn(0f32, 1.0, (2, cfg.chunk_size, cfg.action_dim), &dev).unwrap());
    }
    b.instructions = vec!["put the bowl on the plate".into(), "open the drawer".into()];
    b
}

fn nonzero(g: &Tensor) -> bool {
    g.abs().unwrap().sum_all().unwrap().to_dtype(DType::F32).unwrap().to_scalar::<f32>().unwrap() > 0.0
}

#[test]
fn every_trainable_tensor_gets_a_gradient_and_only_unused_ones_do_not() {
    let cfg = maq_tiny();
    let policy = OftPolicy::new(cfg.clone(), identity(&cfg), 0, &Device::Cpu).unwrap();
    let out = policy.forward(&batch(&cfg, true), Mode::Train { step: 3, seed: 1 }).unwrap();
    assert_eq!(out.actions.dims(), [2, 3, 4]);
    let names: Vec<&str> = out.losses.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(names, ["l1", "load_balance"]);
    let grads = out.total_loss().unwrap().backward().unwrap();
    let groups = policy.trainable_groups();
    let mut trainable = std::collections::HashSet::new();
    for group in &groups {
        assert!(!group.vars.is_empty(), "group {} is empty", group.name);
        for (name, var) in &group.vars {
            let g = grads.get(var.as_tensor()).unwrap_or_else(|| panic!("{name} ({}) gets no gradient", group.name));
            assert!(nonzero(g), "{name} ({}) has an all-zero gradient", group.name);
            trainable.insert(name.clone());
        }
    }
    // What is left out is exactly what the action path never reads (so the list is not hiding a bug).
    let data = policy.varmap().data().lock().unwrap();
    let left_out: Vec<&String> = data.keys().filter(|n| !trainable.contains(*n)).collect();
    assert!(!left_out.is_empty());
    for name in left_out {
        assert!(grads.get(data[name].as_tensor()).is_none_or(|g| !nonzero(g)), "{name} is listed unused but gets a gradient");
        let expected_unused =
            name.contains(".blocks.2.") || name.contains(".norm.") || name.contains("attn_pool") || name.contains("lm_head");
        assert!(expected_unused, "{name} is left out of training but is not one of the unused tensors");
    }
    let heads: Vec<&String> = groups[1].vars.iter().map(|(n, _)| n).collect();
    assert!(heads.iter().any(|n| n.ends_with("blocks.0.scale.weight")), "FiLM trains with the heads");
}

#[test]
fn lora_adapters_train_and_leave_a_fresh_model_unchanged() {
    let cfg = OftConfig::tiny();
    let dev = Device::Cpu;
    let base = VarMap::new();
    let adapters = VarMap::new();
    let vb = maq::params::seeded_var_builder(&base, 0, DType::F32, &dev);
    let lora = LoraBuilder::fresh(oft_lora_config(4), maq::params::seeded_var_builder(&adapters, 1, DType::F32, &dev)).unwrap();
    let with_lora = OftModel::new(&cfg, vb.clone(), Some(&lora)).unwrap();
    let plain = OftModel::new(&cfg, vb, None).unwrap();
    // Every linear layer of the towers (SigLIP's pooling head too), projector and LLM (lm_head too).
    let per_tower = |depth: usize| depth * 4;
    let expected = per_tower(3) + per_tower(3) + 5 + 3 + cfg.llm.num_hidden_layers * 7 + 1;
    assert_eq!(lora.adapted_modules().len(), expected);

    let b = batch(&cfg, false);
    let images: Vec<Tensor> = cfg.cameras.iter().map(|c| b.get(c).unwrap().clone()).collect();
    let pixels = fuse_camera_images(&cfg, &images).unwrap();
    let prompts = vec![vec![1, 40, 50, 60], vec![1, 70]];
    let inputs = OftInputs { pixel_values: &pixels, proprio: Some(b.get("observation.state").unwrap()), prompt_ids: &prompts };
    let y = with_lora.forward(&inputs, Some(0), None).unwrap().actions;
    let y0 = plain.forward(&inputs, None, None).unwrap().actions;
    let same = (&y - &y0).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
    assert!(same < 1e-6, "B = 0 at the start: LoRA must not change the output ({same})");
    let grads = y.sqr().unwrap().sum_all().unwrap().backward().unwrap();
    let data = adapters.data().lock().unwrap();
    for (name, var) in data.iter().filter(|(n, _)| n.ends_with("lora_B.weight")) {
        let unused = name.contains(".blocks.2.") || name.contains("attn_pool") || name.contains("lm_head");
        let g = grads.get(var.as_tensor()).filter(|g| nonzero(g));
        assert_eq!(g.is_some(), !unused, "{name}: gradient present = {}", g.is_some());
    }
}

#[test]
fn bad_input_is_rejected_clearly() {
    let cfg = maq_tiny();
    let policy = OftPolicy::new(cfg.clone(), identity(&cfg), 0, &Device::Cpu).unwrap();
    let err = |b: &Batch| policy.forward(b, Mode::Eval).expect_err("must fail").to_string();

    // Camera images of another size are brought to the towers' size (OpenVLA-OFT's resize), as
    // prepare_cameras does; an image that is not (B, 3, H, W) is an error naming the camera.
    let mut b = batch(&cfg, false);
    b.tensors.insert("observation.images.top".into(), Tensor::rand(0f32, 1.0, (2, 3, 56, 56), &Device::Cpu).unwrap());
    let resized = maq_openvla_oft::prepare_cameras(&cfg, b.clone()).unwrap();
    let (a, r) = (policy.forward(&b, Mode::Eval).unwrap().actions, policy.forward(&resized, Mode::Eval).unwrap().actions);
    assert_eq!((a - r).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap(), 0.0);
    b.tensors.insert("observation.images.top".into(), Tensor::zeros((2, 56, 56), DType::F32, &Device::Cpu).unwrap());
    let e = err(&b);
    assert!(e.contains("observation.images.top") && e.contains("(B, 3, H, W)"), "{e}");

    let mut b = batch(&cfg, false);
    b.tensors.remove("observation.images.wrist");
    let e = err(&b);
    assert!(e.contains("observation.images.wrist"), "{e}");

    let mut b = batch(&cfg, false);
    b.tensors.insert("observation.images.third".into(), Tensor::zeros((2, 3, 28, 28), DType::F32, &Device::Cpu).unwrap());
    let e = err(&b);
    assert!(e.contains("unexpected keys") && e.contains("observation.images.third"), "{e}");

    let mut b = batch(&cfg, false);
    let state = Tensor::new(&[[f32::NAN, 0., 0., 0., 0.], [0.; 5]], &Device::Cpu).unwrap();
    b.tensors.insert("observation.state".into(), state);
    assert!(err(&b).contains("NaN"), "{}", err(&b));

    let mut b = batch(&cfg, false);
    b.instructions.pop();
    assert!(err(&b).contains("1 instructions"), "{}", err(&b));

    // At the model level: the wrong number of fused images, a prompt without BOS.
    let pixels = Tensor::zeros((1, 6, 28, 28), DType::F32, &Device::Cpu).unwrap();
    let proprio = Tensor::zeros((1, 5), DType::F32, &Device::Cpu).unwrap();
    let prompts = vec![vec![1, 9]];
    let e = policy.network().forward(&OftInputs { pixel_values: &pixels, proprio: Some(&proprio), prompt_ids: &prompts }, None, None);
    let e = e.err().expect("one image for a two-camera model").to_string();
    assert!(e.contains("2 image(s)") && e.contains("(1, 12, 28, 28)"), "{e}");
    let pixels = Tensor::zeros((1, 12, 28, 28), DType::F32, &Device::Cpu).unwrap();
    let no_bos = vec![vec![9, 9]];
    let e = policy.network().forward(&OftInputs { pixel_values: &pixels, proprio: Some(&proprio), prompt_ids: &no_bos }, None, None);
    assert!(e.err().expect("no BOS").to_string().contains("BOS"));
}

#[test]
fn a_saved_policy_reloads_to_the_same_actions() {
    let cfg = maq_tiny();
    let policy = OftPolicy::new(cfg.clone(), identity(&cfg), 7, &Device::Cpu).unwrap();
    let b = batch(&cfg, false);
    let before = policy.predict_chunk(&b).unwrap();
    let dir = tempfile::tempdir().unwrap();
    policy.save(dir.path()).unwrap();
    let loaded = OftPolicy::load_dir(dir.path(), &Device::Cpu).unwrap();
    let after = loaded.predict_chunk(&b).unwrap();
    let d = (&before - &after).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
    assert_eq!(d, 0.0, "reloaded policy differs by {d}");
    assert_eq!(loaded.query_provider().num_queries(), 4);
}

/// A saved policy's weights file is checked against its config from the header (every missing, unexpected
/// and mis-shaped tensor named) and for non-finite values before the policy is built.
#[test]
fn a_saved_policy_with_bad_weights_is_refused_with_the_tensor_named() {
    let cfg = maq_tiny();
    let policy = OftPolicy::new(cfg.clone(), identity(&cfg), 7, &Device::Cpu).unwrap();
    let dir = tempfile::tempdir().unwrap();
    policy.save(dir.path()).unwrap();
    let path = dir.path().join("model.safetensors");
    let good = candle_core::safetensors::load(&path, &Device::Cpu).unwrap();
    let load_error = |tensors: &std::collections::HashMap<String, Tensor>| {
        candle_core::safetensors::save(tensors, &path).unwrap();
        match OftPolicy::load_dir(dir.path(), &Device::Cpu) {
            Ok(_) => panic!("loaded"),
            Err(e) => e.to_string(),
        }
    };
    let name = "action_head.model.fc1.weight";
    let mut edited = good.clone();
    let w = &good[name];
    let mut values = w.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    values[1] = f32::NAN;
    edited.insert(name.into(), Tensor::from_vec(values, w.dims(), &Device::Cpu).unwrap());
    let e = load_error(&edited);
    assert!(e.contains("model.safetensors") && e.contains(name) && e.contains("NaN"), "{e}");

    let mut edited = good.clone();
    edited.remove(name);
    edited.insert("extra.weight".into(), Tensor::zeros(2, DType::F32, &Device::Cpu).unwrap());
    edited.insert("action_head.model.fc1.bias".into(), Tensor::zeros(3, DType::F32, &Device::Cpu).unwrap());
    let e = load_error(&edited);
    for part in [
        "model.safetensors",
        "missing tensor 'action_head.model.fc1.weight'",
        "unexpected tensor 'extra.weight'",
        "tensor 'action_head.model.fc1.bias' has shape [3]",
    ] {
        assert!(e.contains(part), "'{part}' not in: {e}");
    }
}

#[test]
fn the_tiny_preset_overfits_one_batch() {
    let cfg = maq_tiny();
    let policy = OftPolicy::new(cfg.clone(), identity(&cfg), 3, &Device::Cpu).unwrap();
    let groups = policy
        .trainable_groups()
        .into_iter()
        .map(|g| maq::train::ParamGroup { name: g.name, lr: 1e-3, weight_decay: 0.0, vars: g.vars })
        .collect();
    let mut opt = maq::train::AdamW::new(groups, Default::default()).unwrap();
    let b = batch(&cfg, true);
    let mut l1 = Vec::new();
    for step in 0..30 {
        let out = policy.forward(&b, Mode::Train { step, seed: 0 }).unwrap();
        l1.push(out.losses[0].1.to_scalar::<f32>().unwrap());
        let grads = out.total_loss().unwrap().backward().unwrap();
        opt.step(&grads, 1.0).unwrap();
    }
    let (first, last) = (l1[0], *l1.last().unwrap());
    assert!(last < 0.3 * first, "L1 went from {first} to {last}: {l1:?}");
}
