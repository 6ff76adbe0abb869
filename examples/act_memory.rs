//! Where the memory of an ACT training step goes, phase by phase: the process's resident memory (VmRSS) and
//! its peak within each phase (VmHWM, reset between phases through /proc/self/clear_refs), in MiB, for
//! LeRobot's default ALOHA geometry (one 480×640 camera, dim 512, ResNet18) on the CPU.
//!
//!   cargo run --release --example act_memory -- [batch (default 8)] [steps (default 2)]
//!
//! Linux only (it reads /proc). The allocator is the command's (`maq_cli::configure_process`), so the
//! figures are what `maq train` holds. After the first forward pass it also counts what the autograd graph
//! keeps alive until the backward pass ends: the distinct buffers of its nodes, by shape.

use std::collections::{BTreeMap, HashSet};

use candle_core::{CpuStorage, DType, Device, Storage, Tensor};
use candle_nn::VarMap;
use maq::params::seeded_var_builder;
use maq::train::{clip_grad_norm, masked_l1_loss, AdamW, AdamWConfig, L1Reduction, ParamGroup};
use maq_act::{kl_divergence, ActConfig, ActInputs, ActModel};

/// (resident, peak since the last reset) in MiB.
fn memory() -> (f64, f64) {
    let read = |field| maq::io::process_memory_mib(field).unwrap_or(f64::NAN);
    (read("VmRSS"), read("VmHWM"))
}

/// Starts a new phase: the peak is reset to the resident memory now.
fn new_phase() {
    // "5" resets the peak resident size (Linux ≥ 4.0); where it is refused the peaks are since the start.
    let _ = std::fs::write("/proc/self/clear_refs", "5");
}

fn report(phase: &str) {
    let (now, peak) = memory();
    println!("{phase:<40} {now:>9.0} {peak:>9.0}");
}

/// A buffer's address (views share one) and its size in bytes.
fn buffer(t: &Tensor) -> (usize, usize) {
    let (storage, _) = t.storage_and_layout();
    let key = &*storage as *const Storage as usize;
    let bytes = match &*storage {
        Storage::Cpu(CpuStorage::F32(v)) => v.len() * 4,
        Storage::Cpu(CpuStorage::U8(v)) => v.len(),
        _ => t.elem_count() * t.dtype().size_in_bytes(),
    };
    (key, bytes)
}

/// MiB held by the graph behind `loss` in distinct buffers of its tracked nodes (constants such as dropout
/// masks, held by the ops that read them, are not reachable from outside candle), by shape, largest first.
fn census(loss: &Tensor) -> Vec<(String, f64, usize)> {
    let mut seen = HashSet::new();
    let mut by_shape: BTreeMap<String, (usize, usize)> = BTreeMap::new();
    for node in loss.sorted_nodes() {
        let (key, bytes) = buffer(node);
        if !node.is_variable() && seen.insert(key) {
            let entry = by_shape.entry(format!("{:?} {:?}", node.dims(), node.dtype())).or_default();
            entry.0 += bytes;
            entry.1 += 1;
        }
    }
    let mut rows: Vec<(String, f64, usize)> = by_shape.into_iter().map(|(k, (b, n))| (k, b as f64 / (1 << 20) as f64, n)).collect();
    rows.sort_by(|a, b| b.1.total_cmp(&a.1));
    rows
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    maq_cli::configure_process();
    let arg = |i: usize, default: usize| std::env::args().nth(i).map(|s| s.parse::<usize>()).transpose().map(|v| v.unwrap_or(default));
    let (batch, steps) = (arg(1, 8)?, arg(2, 2)?);
    let dev = Device::Cpu;
    let cfg = ActConfig::aloha();
    println!("ACT, LeRobot's ALOHA geometry (480×640, dim {}), batch {batch}, CPU f32", cfg.dim_model);
    println!("{:<40} {:>9} {:>9}", "phase", "RSS MiB", "peak MiB");
    new_phase();
    let varmap = VarMap::new();
    let act = ActModel::new(&cfg, seeded_var_builder(&varmap, 0, DType::F32, &dev))?;
    let frozen: std::collections::HashSet<String> = act.frozen_tensors().iter().cloned().collect();
    let vars =
        varmap.data().lock().expect("var map").iter().filter(|(k, _)| !frozen.contains(*k)).map(|(k, v)| (k.clone(), v.clone())).collect();
    let mut opt = AdamW::new(vec![ParamGroup { name: "all".into(), lr: 1e-5, weight_decay: 1e-4, vars }], AdamWConfig::default())?;
    let state = Tensor::randn(0f32, 1.0, (batch, 14), &dev)?;
    let image = Tensor::randn(0f32, 1.0, (batch, 3, 480, 640), &dev)?;
    let actions = Tensor::randn(0f32, 1.0, (batch, cfg.chunk_size, 14), &dev)?;
    let is_pad = Tensor::zeros((batch, cfg.chunk_size), DType::U8, &dev)?;
    let inputs = ActInputs {
        state: Some(&state),
        env_state: None,
        images: vec![&image],
        actions: Some(&actions),
        action_is_pad: Some(&is_pad),
        latent_noise: None,
    };
    report("model built, inputs drawn");
    for step in 0..steps {
        new_phase();
        let out = act.forward(&inputs, Some(&maq::nn::TrainRng::for_step(0, step)), step)?;
        let (mu, logvar) = out.latent.ok_or("the training pass has no CVAE latent")?;
        let l1 = masked_l1_loss(&out.actions, &actions, None, L1Reduction::MeanOverAll)?;
        let loss = (l1 + (kl_divergence(&mu, &logvar)? * 10.0)?)?;
        report(&format!("step {step}: forward (graph alive)"));
        if step == 0 {
            let rows = census(&loss);
            let total: f64 = rows.iter().map(|r| r.1).sum();
            println!("  the graph's nodes hold {total:.0} MiB in distinct buffers (shapes of ≥ 8 MiB in all):");
            for (name, mib, n) in rows.iter().filter(|r| r.1 >= 8.0) {
                println!("    {name:<44} {mib:>8.0} MiB in {n} buffers");
            }
        }
        new_phase();
        let mut grads = loss.backward()?;
        report(&format!("step {step}: backward (graph still alive)"));
        drop((loss, out.actions, mu, logvar));
        report(&format!("step {step}: graph dropped"));
        new_phase();
        clip_grad_norm(&mut grads, &opt.vars(), 10.0)?;
        opt.step(&grads, 1.0)?;
        drop(grads);
        report(&format!("step {step}: AdamW step, gradients dropped"));
    }
    Ok(())
}
