//! LoRA fine-tuning of the tiny preset: what trains (and gets a gradient) and what stays frozen (and is no
//! `Var`), gradient accumulation against one big batch, merging, and the fine-tuned save/load round trip.

use std::collections::{BTreeMap, HashMap};

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use maq::trainer::{Trainer, TrainerConfig};
use maq::{Batch, BatchSource, Mode, Policy};
use maq_lora::{LoraConfig, TargetModules};
use maq_openvla_oft::finetune::{is_lora, is_trained_in_full};
use maq_openvla_oft::{fuse_camera_images, BaseWeights, ByteLevelTokenizer, OftConfig, OftInputs, OftModel, OftPolicy};

mod support;
use support::identity;

fn finetunable(cfg: &OftConfig, seed: u64) -> OftPolicy {
    let base = BaseWeights::Seeded { seed };
    let tokenizer = Box::new(ByteLevelTokenizer::new(&cfg.prompt, cfg.llm.vocab_size).unwrap());
    let vb = base.var_builder(DType::F32, &Device::Cpu).unwrap();
    let lora = LoraConfig::new(4, 8.0, TargetModules::AllLinear);
    OftPolicy::for_finetuning(cfg.clone(), identity(cfg), tokenizer, vb, base, lora, None, seed + 1, &Device::Cpu).unwrap()
}

/// `n` observations with targets, from `seed`.
fn batch(cfg: &OftConfig, n: usize, seed: u64) -> Batch {
    let dev = Device::Cpu;
    let s = cfg.dino.image_size;
    let vals = |len: usize, k: u64| -> Vec<f32> {
        (0..len).map(|i| (((i as u64 * 7919 + seed * 104729 + k * 31) % 1000) as f32) / 1000.0).collect()
    };
    let mut b = Batch::new();
    for (k, camera) in cfg.cameras.iter().enumerate() {
        b = b.with(camera.clone(), Tensor::from_vec(vals(n * 3 * s * s, k as u64), (n, 3, s, s), &dev).unwrap());
    }
    let p = cfg.proprio_dim.unwrap();
    b = b.with("observation.state", Tensor::from_vec(vals(n * p, 10), (n, p), &dev).unwrap());
    let (k, a) = (cfg.chunk_size, cfg.action_dim);
    b = b.with("action", Tensor::from_vec(vals(n * k * a, 11), (n, k, a), &dev).unwrap().affine(2.0, -1.0).unwrap());
    b.instructions = (0..n)
        .map(|i| if (i as u64 + seed).is_multiple_of(2) { "put the bowl on the plate".into() } else { "open the drawer".into() })
        .collect();
    b
}

fn nonzero(g: &Tensor) -> bool {
    g.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap() > 0.0
}

fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap()
}

#[test]
fn lora_and_heads_train_and_the_base_is_frozen() {
    let mut cfg = OftConfig::tiny();
    cfg.queries = cfg.mixture_of_action_queries(4);
    let policy = finetunable(&cfg, 0);
    // Nothing of the base is a variable: every Var is a LoRA matrix or a module trained in full.
    let data = policy.varmap().data().lock().unwrap().clone();
    for name in data.keys() {
        assert!(is_lora(name) || is_trained_in_full(name), "{name} is a variable but is base weight");
    }
    let frozen = policy.merged_base_weights().unwrap(); // B = 0: the base as built
    assert!(frozen.keys().any(|n| n.starts_with("language_model.model.layers.0.self_attn.q_proj")));
    assert!(frozen.keys().all(|n| !data.contains_key(n)), "a base tensor is also a variable");

    let out = policy.forward(&batch(&cfg, 2, 0), Mode::Train { step: 1, seed: 0 }).unwrap();
    let grads = out.total_loss().unwrap().backward().unwrap();
    let groups = policy.trainable_groups();
    let names: Vec<&str> = groups.iter().map(|g| g.name.as_str()).collect();
    assert_eq!(names, ["lora", "heads", "queries"]);
    let mut lora_a = 0;
    for group in &groups {
        assert!(!group.vars.is_empty(), "group {} is empty", group.name);
        for (name, var) in &group.vars {
            let g = grads.get(var.as_tensor()).unwrap_or_else(|| panic!("{name} gets no gradient"));
            // B = 0 at the start, so A's gradient (through B) is zero on the first step; B's is not.
            if name.ends_with("lora_A.weight") {
                lora_a += 1;
            } else {
                assert!(nonzero(g), "{name} ({}) has an all-zero gradient", group.name);
            }
        }
    }
    assert!(lora_a > 0);
    // (candle's backward still computes a gradient for every input of a tracked op, constants included,
    // so the GradStore holds gradients of frozen weights too; they are dropped, never applied.)
}

#[test]
fn after_one_step_every_lora_matrix_gets_a_gradient() {
    let cfg = OftConfig::tiny();
    let policy = finetunable(&cfg, 0);
    let groups = policy.trainable_groups();
    let vars: Vec<candle_core::Var> = groups.iter().flat_map(|g| g.vars.iter().map(|(_, v)| v.clone())).collect();
    let params = groups.into_iter().map(|g| maq::train::ParamGroup { name: g.name, lr: 1e-2, weight_decay: 0.0, vars: g.vars }).collect();
    let mut opt = maq::train::AdamW::new(params, Default::default()).unwrap();
    let b = batch(&cfg, 2, 1);
    let step = |opt: &mut maq::train::AdamW| {
        let out = policy.forward(&b, Mode::Train { step: 0, seed: 0 }).unwrap();
        let grads = out.total_loss().unwrap().backward().unwrap();
        opt.step(&grads, 1.0).unwrap();
        grads
    };
    step(&mut opt);
    let grads = step(&mut opt);
    for v in &vars {
        assert!(grads.get(v.as_tensor()).is_some_and(nonzero), "a trainable tensor {:?} gets no gradient after B moved", v.dims());
    }
}

/// Step `s` of the big-batch run is the two micro-batches `2s`, `2s + 1` of the accumulating run, joined.
struct Batches {
    micro: usize,
    join: bool,
    cfg: OftConfig,
}

impl BatchSource for Batches {
    fn batch(&mut self, step: usize) -> maq::Result<Batch> {
        if !self.join {
            return Ok(batch(&self.cfg, self.micro, step as u64));
        }
        let (a, b) = (batch(&self.cfg, self.micro, 2 * step as u64), batch(&self.cfg, self.micro, 2 * step as u64 + 1));
        let mut joined = Batch::new();
        for (k, t) in &a.tensors {
            joined = joined.with(k.clone(), Tensor::cat(&[t, &b.tensors[k]], 0)?);
        }
        joined.instructions = a.instructions.iter().chain(&b.instructions).cloned().collect();
        Ok(joined)
    }
}

#[test]
fn gradient_accumulation_equals_one_big_batch() {
    let cfg = OftConfig::tiny();
    let run = |accum: usize, join: bool| -> HashMap<String, Tensor> {
        let dir = tempfile::tempdir().unwrap();
        let tc = TrainerConfig {
            steps: 2,
            seed: 0,
            lr: 1e-2,
            group_lr: BTreeMap::new(),
            weight_decay: 0.01,
            group_weight_decay: BTreeMap::new(),
            adam: Default::default(),
            grad_clip_norm: Some(1.0),
            lr_schedule: maq::LrSchedule::Constant,
            checkpoint_every: 0,
            grad_accum: accum,
            settings: BTreeMap::new(),
        };
        let trainer = Trainer::new(tc, dir.path(), &Device::Cpu).unwrap();
        let start = maq::trainer::Start::Fresh(Box::new(finetunable(&cfg, 3)));
        let policy = trainer.run(start, &mut Batches { micro: 2, join, cfg: cfg.clone() }, &mut |_| {}).unwrap();
        policy.trainable_groups().into_iter().flat_map(|g| g.vars).map(|(k, v)| (k, v.as_tensor().copy().unwrap())).collect()
    };
    let accumulated = run(2, false);
    let big = run(1, true);
    let untouched = finetunable(&cfg, 3);
    let start = untouched.varmap().data().lock().unwrap().clone();
    let mut moved = 0;
    for (name, t) in &big {
        // AdamW steps every element by about lr = 1e-2, whatever its gradient's size, so float-summation
        // differences in tiny gradient elements show up at ~1e-5 of the weights.
        let d = max_diff(t, &accumulated[name]);
        assert!(d < 2e-4, "{name}: accumulated and big-batch runs differ by {d}");
        moved += (max_diff(t, start[name].as_tensor()) > 5e-3) as usize;
    }
    assert!(moved > big.len() / 2, "training moved only {moved} of {} tensors", big.len());
}

#[test]
fn merged_weights_reproduce_the_adapted_model_and_a_saved_policy_reloads() {
    let mut cfg = OftConfig::tiny();
    cfg.queries = cfg.mixture_of_action_queries(3);
    let policy = finetunable(&cfg, 5);
    // Give every B a value, as training would.
    for (name, var) in policy.varmap().data().lock().unwrap().iter() {
        if name.ends_with("lora_B.weight") {
            maq::params::set_var(var, &Tensor::randn(0f32, 0.05, var.shape(), &Device::Cpu).unwrap()).unwrap();
        }
    }
    let b = batch(&cfg, 2, 4);
    let adapted = policy.predict_chunk(&b).unwrap();

    // The merged base plus the trained modules, without LoRA, gives the same chunk.
    let mut tensors: HashMap<String, Tensor> = policy.merged_base_weights().unwrap().into_iter().collect();
    for (name, var) in policy.varmap().data().lock().unwrap().iter() {
        if !is_lora(name) {
            tensors.insert(name.clone(), var.as_tensor().clone());
        }
    }
    let dir = tempfile::tempdir().unwrap();
    let files =
        maq_openvla_oft::finetune::write_shards(&dir.path().join("merged"), &tensors.clone().into_iter().collect(), 20_000).unwrap();
    assert!(files.len() > 2, "small shards: several files plus the index ({files:?})");
    let index: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("merged/model.safetensors.index.json")).unwrap()).unwrap();
    assert_eq!(index["weight_map"].as_object().unwrap().len(), tensors.len());
    let mut reread = HashMap::new();
    for f in files.iter().filter(|f| f.extension().is_some_and(|e| e == "safetensors")) {
        reread.extend(candle_core::safetensors::load(f, &Device::Cpu).unwrap());
    }
    let merged = OftModel::new(&cfg, VarBuilder::from_tensors(reread, DType::F32, &Device::Cpu), None).unwrap();
    let s = cfg.dino.image_size;
    let images: Vec<Tensor> = cfg.cameras.iter().map(|c| b.get(c).unwrap().clone()).collect();
    assert_eq!(images[0].dims()[2], s);
    let pixels = fuse_camera_images(&cfg, &images).unwrap();
    let tok = ByteLevelTokenizer::new(&cfg.prompt, cfg.llm.vocab_size).unwrap();
    let prompts: Vec<Vec<u32>> = b.instructions.iter().map(|i| maq_openvla_oft::PromptTokenizer::encode_prompt(&tok, i).unwrap()).collect();
    let inputs = OftInputs { pixel_values: &pixels, proprio: Some(b.get("observation.state").unwrap()), prompt_ids: &prompts };
    let merged_actions = merged.forward(&inputs, None, None).unwrap().actions; // identity normalizer
    let d = max_diff(&adapted, &merged_actions);
    assert!(d < 1e-4, "merged model differs by {d}");

    // Save: PEFT adapter + trained modules only; reload to the same chunk.
    let saved = dir.path().join("policy");
    policy.save(&saved).unwrap();
    let adapter: HashMap<String, Tensor> =
        candle_core::safetensors::load(saved.join("lora_adapter/adapter_model.safetensors"), &Device::Cpu).unwrap();
    assert!(adapter.keys().all(|k| k.starts_with("base_model.model.") && is_lora(k)));
    assert!(adapter.contains_key("base_model.model.language_model.model.layers.0.self_attn.q_proj.lora_A.weight"));
    let heads = candle_core::safetensors::load(saved.join("model.safetensors"), &Device::Cpu).unwrap();
    assert!(heads.keys().all(|k| is_trained_in_full(k)), "the weights file holds only what trains in full");
    let loaded = OftPolicy::load_dir(&saved, &Device::Cpu).unwrap();
    assert!(loaded.is_finetuned());
    let d = max_diff(&adapted, &loaded.predict_chunk(&b).unwrap());
    assert_eq!(d, 0.0, "reloaded fine-tuned policy differs by {d}");

    // A truncated adapter is rejected, naming the file.
    let mut partial = adapter.clone();
    partial.retain(|k, _| !k.contains("layers.1."));
    candle_core::safetensors::save(&partial, saved.join("lora_adapter/adapter_model.safetensors")).unwrap();
    let e = OftPolicy::load_dir(&saved, &Device::Cpu).err().expect("missing adapters").to_string();
    assert!(e.contains("lora_adapter"), "{e}");
}
