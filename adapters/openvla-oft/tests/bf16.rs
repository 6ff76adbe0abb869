//! A bf16 frozen base (the dtype released OpenVLA checkpoints store) on the tiny preset and the fixture
//! checkpoint: the base stays bf16 (no f32 copy), trainable modules stay f32, the forward pass agrees with
//! f32 within bf16's precision, gradients reach every trainable variable and no base weight, and a few
//! fine-tuning steps lower the L1 loss.
//!
//! Tolerance: bf16 keeps 8 significant bits (a relative rounding error of at most 2⁻⁹ ≈ 0.2 % per value).
//! The bf16 model differs from the f32 one (given the same, bf16-valued, weights) by rounding every
//! activation between two ops; norm statistics, attention scores and softmax, the L1 head and the loss run
//! in f32. Through the random tiny preset — whose residual stream partly cancels, which amplifies relative
//! error — this drifts by 1–3 % in relative L2 (‖a − b‖ / ‖b‖) of the actions, measured; f16 (11 bits) drifts
//! ≈ 8× less, as rounding should. The tolerance is 2⁻⁴ (6 %) for bf16 and an eighth of it for f16.

use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder};
use maq::{Batch, ComputeDtype, Mode, Policy};
use maq_lora::{LoraConfig, TargetModules};
use maq_openvla_oft::finetune::{is_lora, is_trained_in_full};
use maq_openvla_oft::{BaseWeights, ByteLevelTokenizer, HfLoadOptions, OftConfig, OftPolicy};

mod support;
use support::{identity, maq_tiny};

/// Relative L2 error allowed between bf16 and f32 outputs (see the module doc).
const BF16_TOLERANCE: f32 = 1.0 / 16.0;

/// Serves a bf16 base cast to another dtype (f32, f16): the same weights as the bf16 model, so that a
/// comparison measures the precision of the computation alone.
struct CastBase {
    bf16: VarBuilder<'static>,
    dtype: DType,
}

impl SimpleBackend for CastBase {
    fn get(&self, s: Shape, name: &str, h: Init, _dtype: DType, _dev: &Device) -> candle_core::Result<Tensor> {
        self.bf16.get_with_hints_dtype(s, name, h, DType::BF16)?.to_dtype(self.dtype)
    }

    fn get_unchecked(&self, name: &str, _dtype: DType, _dev: &Device) -> candle_core::Result<Tensor> {
        self.bf16.get_unchecked_dtype(name, DType::BF16)?.to_dtype(self.dtype)
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.bf16.contains_tensor(name)
    }
}

/// The tiny preset's seeded base, rounded to bf16 and computing in `dtype`, with fresh LoRA (r = 4) and
/// heads, both from fixed seeds.
fn finetunable(cfg: &OftConfig, dtype: DType) -> OftPolicy {
    let base = BaseWeights::Seeded { seed: 0 };
    let tokenizer = Box::new(ByteLevelTokenizer::new(&cfg.prompt, cfg.llm.vocab_size).unwrap());
    let bf16 = base.var_builder(DType::BF16, &Device::Cpu).unwrap();
    let vb = match dtype {
        DType::BF16 => bf16,
        _ => VarBuilder::from_backend(Box::new(CastBase { bf16, dtype }), dtype, Device::Cpu),
    };
    let lora = LoraConfig::new(4, 8.0, TargetModules::AllLinear);
    OftPolicy::for_finetuning(cfg.clone(), identity(cfg), tokenizer, vb, base, lora, None, 1, &Device::Cpu).unwrap()
}

fn batch(cfg: &OftConfig, n: usize) -> Batch {
    let dev = Device::Cpu;
    let s = cfg.dino.image_size;
    let vals = |len: usize, k: usize| -> Vec<f32> { (0..len).map(|i| (((i * 7919 + k * 31) % 1000) as f32) / 1000.0).collect() };
    let mut b = Batch::new();
    for (k, camera) in cfg.cameras.iter().enumerate() {
        b = b.with(camera.clone(), Tensor::from_vec(vals(n * 3 * s * s, k), (n, 3, s, s), &dev).unwrap());
    }
    let p = cfg.proprio_dim.unwrap();
    b = b.with("observation.state", Tensor::from_vec(vals(n * p, 10), (n, p), &dev).unwrap());
    let (k, a) = (cfg.chunk_size, cfg.action_dim);
    b = b.with("action", Tensor::from_vec(vals(n * k * a, 11), (n, k, a), &dev).unwrap().affine(2.0, -1.0).unwrap());
    b.instructions = (0..n).map(|i| if i % 2 == 0 { "put the bowl on the plate".into() } else { "open the drawer".into() }).collect();
    b
}

fn max_abs(t: &Tensor) -> f32 {
    t.to_dtype(DType::F32).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap()
}

/// `‖a − b‖ / ‖b‖` (Frobenius norms): the relative error over all values, which the single worst value
/// of thousands does not dominate.
fn relative_diff(a: &Tensor, b: &Tensor) -> f32 {
    let norm = |t: &Tensor| t.to_dtype(DType::F32).unwrap().sqr().unwrap().sum_all().unwrap().sqrt().unwrap().to_scalar::<f32>().unwrap();
    norm(&(a.to_dtype(DType::F32).unwrap() - b.to_dtype(DType::F32).unwrap()).unwrap()) / norm(b)
}

#[test]
fn a_bf16_forward_of_the_tiny_preset_matches_f32() {
    let cfg = maq_tiny();
    let (full, half, f16) = (finetunable(&cfg, DType::F32), finetunable(&cfg, DType::BF16), finetunable(&cfg, DType::F16));
    assert_eq!((full.network().dtype(), half.network().dtype(), f16.network().dtype()), (DType::F32, DType::BF16, DType::F16));
    let b = batch(&cfg, 2);
    let maq::Prediction { actions: a32, routing: r32 } = full.predict(&b).unwrap();
    let maq::Prediction { actions: a16, routing: r16 } = half.predict(&b).unwrap();
    assert_eq!(a16.dtype(), DType::F32, "the head regresses in f32");
    assert!(max_abs(&a32) > 1e-3, "degenerate actions");
    let bf16_error = relative_diff(&a16, &a32);
    assert!(bf16_error <= BF16_TOLERANCE, "bf16 actions differ from f32 by {bf16_error} (relative)");
    let (g32, g16) = (r32.unwrap().gates, r16.unwrap().gates);
    assert!(max_abs(&(g16 - &g32).unwrap()) <= BF16_TOLERANCE, "router gates differ");
    // f16 carries 3 more mantissa bits: the same computation drifts about 8× less, which is what rounding
    // (and not a wrong operation, which no precision fixes) does.
    let f16_error = relative_diff(&f16.predict_chunk(&b).unwrap(), &a32);
    assert!(f16_error <= BF16_TOLERANCE / 8.0, "f16 actions differ from f32 by {f16_error} (relative)");
}

#[test]
fn a_bf16_finetuning_step_reaches_every_trainable_variable_and_no_base_weight() {
    let cfg = maq_tiny();
    let policy = finetunable(&cfg, DType::BF16);
    let frozen = policy.frozen_base_tensors();
    assert!(frozen.len() > 50, "only {} base tensors", frozen.len());
    for (name, t) in &frozen {
        assert_eq!(t.dtype(), DType::BF16, "base tensor {name}");
        assert!(!t.is_variable(), "base tensor {name} is a Var");
    }
    let vars = policy.varmap().data().lock().unwrap().clone();
    for (name, v) in &vars {
        assert!(is_lora(name) || is_trained_in_full(name), "{name} is a variable but is base weight");
        assert_eq!(v.dtype(), DType::F32, "trainable {name} is not an f32 master weight");
    }
    let groups = policy.trainable_groups();
    let params =
        groups.iter().map(|g| maq::train::ParamGroup { name: g.name.clone(), lr: 1e-3, weight_decay: 0.0, vars: g.vars.clone() }).collect();
    let mut opt = maq::train::AdamW::new(params, Default::default()).unwrap();
    let b = batch(&cfg, 2);
    // The first step moves LoRA's B off zero; the second step's gradients then reach every A as well.
    for step in 0..2 {
        let out = policy.forward(&b, Mode::Train { step, seed: 0 }).unwrap();
        let grads = out.total_loss().unwrap().backward().unwrap();
        if step == 1 {
            for (name, var) in groups.iter().flat_map(|g| &g.vars) {
                let g = grads.get(var.as_tensor()).unwrap_or_else(|| panic!("{name} gets no gradient"));
                assert_eq!(g.dtype(), DType::F32, "{name}");
                assert!(max_abs(g) > 0.0, "{name} has an all-zero gradient");
            }
            // No weight matrix of the base (linear weights, embeddings, patch and position embeddings) gets
            // a gradient: frozen linears go through FrozenMatmul, and nothing upstream of the first LoRA
            // layer is on the backward graph. candle still writes a gradient for a constant that is a
            // direct argument of an op it differentiates, which leaves the base's vectors (norm weights,
            // biases, LayerScale: O(width) each).
            for (name, t) in &frozen {
                if t.rank() >= 2 {
                    assert!(grads.get(t).is_none(), "base weight {name} {:?} got a gradient", t.dims());
                }
            }
        }
        opt.step(&grads, 1.0).unwrap();
    }
}

#[test]
fn a_few_bf16_finetuning_steps_lower_the_l1_loss() {
    let cfg = OftConfig::tiny();
    let policy = finetunable(&cfg, DType::BF16);
    let params = policy
        .trainable_groups()
        .into_iter()
        .map(|g| maq::train::ParamGroup { name: g.name, lr: 2e-3, weight_decay: 0.0, vars: g.vars })
        .collect();
    let mut opt = maq::train::AdamW::new(params, Default::default()).unwrap();
    let b = batch(&cfg, 2);
    let mut l1 = Vec::new();
    for step in 0..12 {
        let out = policy.forward(&b, Mode::Train { step, seed: 0 }).unwrap();
        l1.push(out.losses[0].1.to_scalar::<f32>().unwrap());
        let mut grads = out.total_loss().unwrap().backward().unwrap();
        maq::train::clip_grad_norm(&mut grads, &opt.vars(), 1.0).unwrap();
        opt.step(&grads, 1.0).unwrap();
    }
    let (first, last) = (l1[0], *l1.last().unwrap());
    assert!(l1.iter().all(|l| l.is_finite()), "{l1:?}");
    assert!(last < 0.7 * first, "L1 went from {first} to {last}: {l1:?}");
}

fn checkpoint_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/openvla_oft_ckpt/checkpoint")
}

fn checkpoint_options() -> HfLoadOptions {
    HfLoadOptions { preset: Some(OftConfig::tiny()), unnorm_key: Some("libero_spatial_no_noops".into()), ..Default::default() }
}

#[test]
fn the_fixture_checkpoint_in_bf16_keeps_its_stored_base_and_acts_like_f32() {
    // Inference: the base computes in bf16; the actions stay within bf16's drift of the f32 ones.
    let full = OftPolicy::from_hf_checkpoint(&checkpoint_dir(), &checkpoint_options(), ComputeDtype::F32, &Device::Cpu).unwrap();
    let half = OftPolicy::from_hf_checkpoint(&checkpoint_dir(), &checkpoint_options(), ComputeDtype::Bf16, &Device::Cpu).unwrap();
    assert_eq!(half.network().dtype(), DType::BF16);
    let cfg = full.config().clone();
    let mut b = batch(&cfg, 2);
    b.tensors.remove("action");
    // Proprio inside the statistics' bounds, as a robot's would be.
    b.tensors.insert("observation.state".into(), Tensor::zeros((2, cfg.proprio_dim.unwrap()), DType::F32, &Device::Cpu).unwrap());
    let (a32, a16) = (full.predict_chunk(&b).unwrap(), half.predict_chunk(&b).unwrap());
    let diff = relative_diff(&a16, &a32);
    assert!(diff <= BF16_TOLERANCE, "bf16 actions differ from f32 by {diff} of their scale");

    // Fine-tuning on the checkpoint: every base tensor is the stored bf16 tensor itself (bit for bit, so
    // never widened), and the heads the checkpoint ships start as f32 variables.
    let base = BaseWeights::Checkpoint { dir: checkpoint_dir(), preset: Some("tiny".into()) };
    let vb = base.var_builder(DType::BF16, &Device::Cpu).unwrap();
    let stored = maq_openvla_oft::load_checkpoint(&checkpoint_dir(), &checkpoint_options(), DType::F32, &Device::Cpu).unwrap();
    let lora = LoraConfig::new(4, 8.0, TargetModules::AllLinear);
    let tokenizer = base.tokenizer(&cfg).unwrap();
    let policy = OftPolicy::for_finetuning(cfg.clone(), identity(&cfg), tokenizer, vb, base, lora, None, 1, &Device::Cpu).unwrap();
    let frozen = policy.frozen_base_tensors();
    assert!(frozen.contains_key("language_model.model.layers.0.self_attn.q_proj.weight"));
    for (name, t) in &frozen {
        assert_eq!(t.dtype(), DType::BF16, "base tensor {name}");
        let f32_copy = stored.weights.get(t.dims(), name).unwrap();
        assert_eq!(max_abs(&(t.to_dtype(DType::F32).unwrap() - f32_copy).unwrap()), 0.0, "{name} is not the stored bf16 tensor");
    }
    let head = policy.varmap().data().lock().unwrap()["action_head.model.fc2.weight"].clone();
    assert_eq!(head.dtype(), DType::F32);
    let stored_head = stored.weights.get(head.dims(), "action_head.model.fc2.weight").unwrap();
    assert_eq!(max_abs(&(head.as_tensor() - stored_head).unwrap()), 0.0, "the released head is the starting point");
}
