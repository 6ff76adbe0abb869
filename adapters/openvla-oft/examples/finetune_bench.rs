//! Memory and speed of a LoRA fine-tuning step (CPU), and the projected memory of the 7B LIBERO preset;
//! or, with `--device`, chunk inference and a LoRA step of any preset on any device and base dtype.
//!
//! `cargo run --release -p maq-openvla-oft --example finetune_bench [-- --steps 5 --skip-mid]`
//!
//! On a GPU, the 7 B LIBERO geometry (random weights drawn on the GPU in bf16, ≈ 15 GB):
//! `cargo run --release --features cuda -p maq-openvla-oft --example finetune_bench -- --device cuda --dtype bf16 --preset libero --batch 1 --steps 5`
//! (`--preset` takes libero, aloha, tiny or mid; `--maq` for MAQ-OFT's queries; `--lora-rank` defaults to 32.) Prints a Markdown table of
//! medians and one JSON line.
//!
//! Each configuration runs in a child process of its own, so that its peak RSS (VmHWM) is its own:
//! building the policy (seeded random base, frozen, LoRA r = 32 on all linear layers) and then training
//! steps (forward, backward, gradient clip, AdamW) on one fixed batch. Prints a Markdown table.

use std::collections::{BTreeMap, HashMap};
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use maq::{Batch, ComputeDtype, Mode, Normalizer, Policy};
use maq_lora::{LoraConfig, TargetModules};
use maq_openvla_oft::finetune::finetune_memory;
use maq_openvla_oft::{BaseWeights, ByteLevelTokenizer, OftConfig, OftPolicy};

/// A mid-sized random-weight geometry (≈ 0.2 B parameters): two 112 px images, 6-block towers, an
/// 8-layer 1024-wide LLM with Llama's vocabulary.
fn mid() -> OftConfig {
    let mut cfg = OftConfig::tiny();
    for (tower, width) in [(&mut cfg.dino, 384), (&mut cfg.siglip, 384)] {
        tower.image_size = 112;
        tower.width = width;
        tower.depth = 6;
        tower.num_heads = 6;
        tower.mlp_hidden = 4 * width;
    }
    cfg.llm.hidden_size = 1024;
    cfg.llm.intermediate_size = 2816;
    cfg.llm.num_hidden_layers = 8;
    cfg.llm.num_attention_heads = 16;
    cfg.llm.num_key_value_heads = 16;
    cfg.llm.vocab_size = 32064;
    cfg.head_hidden_dim = 1024;
    cfg.chunk_size = 8;
    cfg.action_dim = 7;
    cfg.proprio_dim = Some(8);
    cfg.use_film = false;
    cfg
}

fn config(name: &str) -> OftConfig {
    match name {
        "mid" => mid(),
        preset => OftConfig::preset(preset).unwrap_or_else(|e| panic!("--preset: {e} (or mid)")),
    }
}

/// `--device`: inference and a LoRA training step on that device, base in `--dtype`, in this process.
fn device_bench(args: &[String], flag: impl Fn(&str) -> Option<String>) {
    let device = maq::device_from_name(&flag("--device").expect("--device")).unwrap_or_else(|e| panic!("{e}"));
    let dtype: ComputeDtype = flag("--dtype").unwrap_or_else(|| "bf16".into()).parse().unwrap_or_else(|e| panic!("--dtype: {e}"));
    let preset = flag("--preset").unwrap_or_else(|| "tiny".into());
    let parse = |name: &str, default: usize| flag(name).map(|v| v.parse().unwrap_or_else(|_| panic!("{name} N"))).unwrap_or(default);
    // `--maq`: the paper's MAQ-OFT queries (N = 10, mean pooling router) instead of the zero placeholders.
    let maq = args.iter().any(|a| a == "--maq");
    let mut cfg = config(&preset);
    if maq {
        cfg.queries = cfg.mixture_of_action_queries(10);
    }
    let bench = maq_openvla_oft::bench::DeviceBench {
        cfg,
        dtype,
        batch_size: parse("--batch", 1),
        lora_rank: parse("--lora-rank", 32),
        repeats: parse("--steps", 5),
    };
    let r = bench.run(&device).unwrap_or_else(|e| panic!("bench failed: {e}"));
    println!(
        "OpenVLA-OFT on {} ({} base, f32 LoRA r = {} and heads), random weights drawn on the device; medians of {} after one warm-up\n",
        r.device, r.dtype, bench.lora_rank, bench.repeats
    );
    println!("| preset | queries | batch | frozen params | trainable params | build s | chunk inference ms | LoRA train step ms | L1 first → last |");
    println!("|---|---|---|---|---|---|---|---|---|");
    println!(
        "| {preset} | {} | {} | {} | {} | {:.1} | {:.1} | {:.1} | {:.4} → {:.4} |",
        if maq { "MAQ N=10" } else { "placeholder" },
        r.batch_size,
        r.frozen_params,
        r.trainable_params,
        r.build_s,
        r.inference_s * 1e3,
        r.train_step_s * 1e3,
        r.first_loss,
        r.last_loss
    );
    println!("\n{}", serde_json::to_string(&r).expect("json"));
}

fn batch(cfg: &OftConfig, n: usize) -> Batch {
    let dev = Device::Cpu;
    let s = cfg.dino.image_size;
    let mut b = Batch::new();
    for camera in &cfg.cameras {
        b = b.with(camera.clone(), Tensor::rand(0f32, 1.0, (n, 3, s, s), &dev).unwrap());
    }
    b = b.with("observation.state", Tensor::randn(0f32, 1.0, (n, cfg.proprio_dim.unwrap()), &dev).unwrap());
    b = b.with("action", Tensor::randn(0f32, 0.5, (n, cfg.chunk_size, cfg.action_dim), &dev).unwrap());
    b.instructions = (0..n).map(|i| if i % 2 == 0 { "put the bowl on the plate" } else { "open the top drawer" }.to_string()).collect();
    b
}

/// Peak resident set size of this process, MiB.
fn peak_rss_mib() -> f64 {
    maq::io::process_memory_mib("VmHWM").unwrap_or(f64::NAN)
}

/// CPU seconds (user + system, all threads) this process has used: less sensitive than wall time to other
/// processes competing for the cores.
fn cpu_seconds() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    // Fields after the parenthesized command name: utime and stime are the 12th and 13th, in clock ticks.
    let rest = stat.rsplit_once(')').map(|(_, r)| r).unwrap_or("");
    let f: Vec<&str> = rest.split_whitespace().collect();
    let tick = |i: usize| f.get(i).and_then(|x| x.parse::<f64>().ok()).unwrap_or(f64::NAN);
    (tick(11) + tick(12)) / 100.0
}

fn child(name: &str, batch_size: usize, steps: usize) {
    let cfg = config(name);
    let dev = Device::Cpu;
    let t0 = Instant::now();
    let base = BaseWeights::Seeded { seed: 0 };
    let tokenizer = Box::new(ByteLevelTokenizer::new(&cfg.prompt, cfg.llm.vocab_size).unwrap());
    let stats = HashMap::new();
    let normalizer = Normalizer::new(1e-8, BTreeMap::new(), &OftPolicy::features(&cfg), &stats).unwrap();
    let lora = LoraConfig::new(32, 16.0, TargetModules::AllLinear);
    let policy = OftPolicy::for_finetuning(
        cfg.clone(),
        normalizer,
        tokenizer,
        base.var_builder(DType::F32, &dev).unwrap(),
        base,
        lora,
        None,
        1,
        &dev,
    )
    .unwrap();
    let build_s = t0.elapsed().as_secs_f64();
    let rss_built = peak_rss_mib();
    let groups = policy.trainable_groups();
    let trainable: usize = groups.iter().flat_map(|g| g.vars.iter().map(|(_, v)| v.elem_count())).sum();
    let frozen: usize = policy.merged_base_weights().unwrap().values().map(|t| t.elem_count()).sum();
    let params = groups.into_iter().map(|g| maq::train::ParamGroup { name: g.name, lr: 5e-4, weight_decay: 0.01, vars: g.vars }).collect();
    let mut opt = maq::train::AdamW::new(params, Default::default()).unwrap();
    let vars = opt.vars();
    let b = batch(&cfg, batch_size);
    let mut times = Vec::new();
    let mut held_grad_mib = 0.0;
    let mut cpu_start = 0.0;
    for step in 0..=steps {
        if step == 1 {
            cpu_start = cpu_seconds();
        }
        let t = Instant::now();
        // On rayon's pool, as `maq finetune` runs its steps.
        maq::nn::cpu::on_pool(&dev, || {
            let out = policy.forward(&b, Mode::Train { step, seed: 0 }).unwrap();
            let mut grads = out.total_loss().unwrap().backward().unwrap();
            // What backward left in the GradStore: candle computes a gradient for every input of a tracked op,
            // frozen weights included, so this is far more than the trainable gradients.
            let ids: Vec<_> = grads.get_ids().copied().collect();
            held_grad_mib = ids.iter().filter_map(|id| grads.get_id(*id)).map(|g| g.elem_count() * g.dtype().size_in_bytes()).sum::<usize>()
                as f64
                / (1 << 20) as f64;
            maq::train::clip_grad_norm(&mut grads, &vars, 1.0).unwrap();
            opt.step(&grads, 1.0).unwrap();
        });
        if step > 0 {
            times.push(t.elapsed().as_secs_f64()); // step 0 is warm-up
        }
    }
    let cpu_per_step = (cpu_seconds() - cpu_start) / steps as f64;
    times.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let median = times[times.len() / 2];
    println!(
        "{}",
        serde_json::json!({"config": name, "batch": batch_size, "frozen": frozen, "trainable": trainable, "build_s": build_s,
            "rss_built_mib": rss_built, "step_s": median, "rss_peak_mib": peak_rss_mib(), "steps": steps,
            "held_grad_mib": held_grad_mib, "cpu_step_s": cpu_per_step, "trainable_grad_mib": trainable as f64 * 4.0 / (1 << 20) as f64})
    );
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let flag = |name: &str| args.iter().position(|a| a == name).and_then(|i| args.get(i + 1)).map(|s| s.to_string());
    if flag("--device").is_some() {
        device_bench(&args, flag);
        return;
    }
    let steps: usize = flag("--steps").map(|s| s.parse().expect("--steps N")).unwrap_or(5);
    if let Some(name) = flag("--child") {
        let b: usize = flag("--batch").expect("--batch").parse().unwrap();
        child(&name, b, steps);
        return;
    }
    let mut runs = vec![("tiny", 8)];
    if !args.iter().any(|a| a == "--skip-mid") {
        runs.push(("mid", 2));
    }
    let exe = std::env::current_exe().unwrap();
    println!(
        "LoRA fine-tuning step on CPU ({} threads), LoRA r = 32 on all linear layers, seeded random frozen base (f32)\n",
        rayon_threads()
    );
    println!("| config | batch | frozen params | trainable params | build s | RSS after build MiB | step s (median of {steps}) | step CPU s (mean) | peak RSS MiB | gradients held after backward MiB (trainable only) |");
    println!("|---|---|---|---|---|---|---|---|---|---|");
    for (name, b) in runs {
        let out = std::process::Command::new(&exe)
            .args(["--child", name, "--batch", &b.to_string(), "--steps", &steps.to_string()])
            .output()
            .unwrap();
        if !out.status.success() {
            println!("| {name} | {b} | failed: {} |", String::from_utf8_lossy(&out.stderr).lines().last().unwrap_or(""));
            continue;
        }
        let v: serde_json::Value = serde_json::from_str(String::from_utf8_lossy(&out.stdout).trim()).unwrap();
        println!(
            "| {name} | {b} | {} | {} | {:.2} | {:.0} | {:.3} | {:.3} | {:.0} | {:.1} ({:.1}) |",
            v["frozen"],
            v["trainable"],
            v["build_s"].as_f64().unwrap(),
            v["rss_built_mib"].as_f64().unwrap(),
            v["step_s"].as_f64().unwrap(),
            v["cpu_step_s"].as_f64().unwrap(),
            v["rss_peak_mib"].as_f64().unwrap(),
            v["held_grad_mib"].as_f64().unwrap(),
            v["trainable_grad_mib"].as_f64().unwrap()
        );
    }
    println!("\nProjected memory of LoRA fine-tuning, from the parameter counts (activations not included):\n");
    println!("| preset | queries | base params | LoRA params | heads/FiLM/queries | base bf16 GiB | trainable f32 + grads + AdamW GiB | total GiB |");
    println!("|---|---|---|---|---|---|---|---|");
    let gib = |b: usize| b as f64 / (1u64 << 30) as f64;
    for preset in ["libero", "aloha"] {
        for maq in [false, true] {
            let mut cfg = OftConfig::preset(preset).unwrap();
            if maq {
                cfg.queries = cfg.mixture_of_action_queries(10);
            }
            let m = finetune_memory(&cfg, 32, DType::BF16).unwrap();
            println!(
                "| {preset} | {} | {} | {} | {} | {:.2} | {:.2} | {:.2} |",
                if maq { "MAQ N=10" } else { "placeholder" },
                m.base_params,
                m.lora_params,
                m.trained_in_full_params,
                gib(m.base_bytes),
                gib(m.trainable_weight_bytes + m.gradient_bytes + m.optimizer_bytes),
                gib(m.total_bytes)
            );
        }
    }
}

fn rayon_threads() -> String {
    std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "all".into())
}
