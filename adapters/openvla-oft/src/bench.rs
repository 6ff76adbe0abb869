//! Timing of chunk inference and of a LoRA fine-tuning step on any device and base dtype, over random
//! frozen weights drawn on the device itself (a 7 B geometry in bf16 never passes through host memory).
//! `examples/finetune_bench.rs` prints these as a table; the tests run it at the tiny size on the CPU.

use std::collections::{BTreeMap, HashMap};
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use maq::{Batch, ComputeDtype, Mode, Normalizer, Policy};
use maq_lora::{LoraConfig, TargetModules};

use crate::{BaseWeights, ByteLevelTokenizer, OftConfig, OftPolicy, Result};

/// What to time.
#[derive(Debug, Clone)]
pub struct DeviceBench {
    pub cfg: OftConfig,
    pub dtype: ComputeDtype,
    pub batch_size: usize,
    /// LoRA rank on all linear layers (OpenVLA-OFT: 32).
    pub lora_rank: usize,
    /// Timed repetitions of each measurement, after one untimed warm-up.
    pub repeats: usize,
}

/// Medians over [`DeviceBench::repeats`] runs, in seconds.
#[derive(Debug, Clone, serde::Serialize)]
pub struct DeviceBenchResult {
    pub device: String,
    pub dtype: String,
    pub batch_size: usize,
    pub frozen_params: usize,
    pub trainable_params: usize,
    /// Building the policy, random base weights included.
    pub build_s: f64,
    /// One normalized-observation → un-normalized chunk on the host, LoRA unmerged.
    pub inference_s: f64,
    /// Forward, backward, gradient clipping and AdamW.
    pub train_step_s: f64,
    /// The L1 loss of the first and last timed training step (finite: the step computes something).
    pub first_loss: f32,
    pub last_loss: f32,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// A host-side batch of `n` samples: random camera images in [0, 1], state and target actions.
fn random_batch(cfg: &OftConfig, n: usize) -> Result<Batch> {
    let dev = Device::Cpu;
    let s = cfg.dino.image_size;
    let mut b = Batch::new();
    for camera in &cfg.cameras {
        b = b.with(camera.clone(), Tensor::rand(0f32, 1.0, (n, 3, s, s), &dev)?);
    }
    if let Some(p) = cfg.proprio_dim {
        b = b.with(crate::names::STATE_KEY, Tensor::rand(-1f32, 1.0, (n, p), &dev)?);
    }
    b = b.with(crate::names::ACTION_KEY, Tensor::rand(-1f32, 1.0, (n, cfg.chunk_size, cfg.action_dim), &dev)?);
    b.instructions =
        (0..n).map(|i| if i % 2 == 0 { "put the bowl on the plate" } else { "open the top drawer of the cabinet" }.to_string()).collect();
    Ok(b)
}

impl DeviceBench {
    pub fn run(&self, device: &Device) -> Result<DeviceBenchResult> {
        let cfg = &self.cfg;
        let started = Instant::now();
        let base_vb = maq::params::device_random_frozen_builder(self.dtype.dtype(), device);
        // The base's provenance is only read when a policy is saved, which the bench never does; its
        // weights are `base_vb`'s device-drawn ones, not this seed's.
        let provenance = BaseWeights::Seeded { seed: 0 };
        let tokenizer = Box::new(ByteLevelTokenizer::new(&cfg.prompt, cfg.llm.vocab_size)?);
        let normalizer = Normalizer::new(1e-8, BTreeMap::new(), &OftPolicy::features(cfg), &HashMap::new())?;
        let lora = LoraConfig::new(self.lora_rank, 16.0, TargetModules::AllLinear);
        let policy = OftPolicy::for_finetuning(cfg.clone(), normalizer, tokenizer, base_vb, provenance, lora, None, 1, device)?;
        device.synchronize()?;
        let build_s = started.elapsed().as_secs_f64();

        let frozen_params = policy.frozen_base_tensors().values().map(|t| t.elem_count()).sum();
        let groups = policy.trainable_groups();
        let trainable_params = groups.iter().flat_map(|g| g.vars.iter().map(|(_, v)| v.elem_count())).sum();
        let params =
            groups.into_iter().map(|g| maq::train::ParamGroup { name: g.name, lr: 5e-4, weight_decay: 0.01, vars: g.vars }).collect();
        let mut opt = maq::train::AdamW::new(params, Default::default())?;
        let vars = opt.vars();
        let batch = random_batch(cfg, self.batch_size)?;
        let mut observation = batch.clone();
        observation.tensors.remove(crate::names::ACTION_KEY);

        let mut inference = Vec::with_capacity(self.repeats);
        for i in 0..=self.repeats {
            let t = Instant::now();
            // On the host, as a robot client needs it: the copy waits for the device to finish.
            policy.predict_chunk(&observation)?.to_device(&Device::Cpu)?;
            if i > 0 {
                inference.push(t.elapsed().as_secs_f64());
            }
        }
        let (mut steps, mut losses) = (Vec::with_capacity(self.repeats), Vec::with_capacity(self.repeats));
        for step in 0..=self.repeats {
            let t = Instant::now();
            // On rayon's pool where the device is the CPU, as `maq finetune` runs its steps.
            let out = maq::nn::cpu::on_pool(device, || -> Result<_> {
                let out = policy.forward(&batch, Mode::Train { step, seed: 0 })?;
                let mut grads = out.total_loss()?.backward()?;
                maq::train::clip_grad_norm(&mut grads, &vars, 1.0)?;
                opt.step(&grads, 1.0)?;
                Ok(out)
            })?;
            device.synchronize()?;
            if step > 0 {
                steps.push(t.elapsed().as_secs_f64());
                losses.push(out.losses[0].1.to_dtype(DType::F32)?.to_scalar::<f32>()?);
            }
        }
        Ok(DeviceBenchResult {
            device: format!("{device:?}"),
            dtype: self.dtype.to_string(),
            batch_size: self.batch_size,
            frozen_params,
            trainable_params,
            build_s,
            inference_s: median(inference),
            train_step_s: median(steps),
            first_loss: losses[0],
            last_loss: *losses.last().expect("at least one timed step"),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_device_bench_runs_the_tiny_preset_in_bf16_on_the_cpu() -> Result<()> {
        let bench = DeviceBench { cfg: OftConfig::tiny(), dtype: ComputeDtype::Bf16, batch_size: 2, lora_rank: 4, repeats: 2 };
        let r = bench.run(&Device::Cpu)?;
        assert_eq!((r.dtype.as_str(), r.batch_size), ("bf16", 2));
        // The whole base is built (on the device, in bf16), and nothing trained in full is in it.
        let count = crate::audit::count(&bench.cfg, None)?;
        assert_eq!(r.frozen_params, count.total() - count.filter(crate::names::is_trained_in_full).total(), "{r:?}");
        assert!(r.trainable_params > 0 && r.inference_s > 0.0 && r.train_step_s > 0.0, "{r:?}");
        assert!(r.first_loss.is_finite() && r.last_loss.is_finite(), "{r:?}");
        Ok(())
    }
}
