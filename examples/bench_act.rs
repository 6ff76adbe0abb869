//! Times ACT / MAQ-ACT: chunk inference (batch 1) or one training step (forward with the CVAE, backward,
//! AdamW). Prints one JSON line per model: the median time (and a training step's phases), the process's
//! peak RSS and, for MAQ-ACT, the query provider's own time (the router and the mixture, forward and in
//! training backward, timed apart on an encoder memory of the same shape). `scripts/bench_act.sh` runs it next to LeRobot on PyTorch and
//! prints the comparison table; `scripts/gpu_check.sh` runs it on a GPU.
//!
//! `cargo run --release --example bench_act -- <default|small> <infer|train> <fixed|maq|both> <iters> <batch> [cpu|cuda] [f32|bf16]`
//! (`both`: ACT and MAQ-ACT alternately in one process, one line each; `bf16`: the ResNet18 in bf16, GPU only;
//! on a GPU the line names the convolutions: cuDNN in a build with `--features cudnn`).

use std::time::Instant;

use candle_core::{DType, Device, Tensor, D};
use candle_nn::VarMap;
use maq::params::seeded_var_builder;
use maq::train::{masked_l1_loss, AdamW, AdamWConfig, L1Reduction, ParamGroup};
use maq::{FeatureKind, QueryContext};
use maq_act::{kl_divergence, ActConfig, ActInputs, ActModel, FeatureDef};

fn config(name: &str, queries: &str) -> ActConfig {
    let mut cfg = ActConfig::aloha();
    if name == "small" {
        cfg.input_features.insert("observation.images.top".into(), FeatureDef { kind: FeatureKind::Visual, shape: vec![3, 96, 128] });
        cfg.chunk_size = 50;
        cfg.n_action_steps = 50;
        cfg.dim_model = 128;
        cfg.n_heads = 4;
        cfg.dim_feedforward = 512;
        cfg.n_encoder_layers = 2;
        cfg.n_vae_encoder_layers = 1;
    }
    if queries == "maq" {
        cfg.queries = ActConfig::maq_queries(8, cfg.dim_model);
    }
    cfg
}

fn median(v: Vec<f64>) -> f64 {
    quantile(v, 0.5)
}

/// The `q`-quantile of `v` (the nearest rank below; `v` not empty).
fn quantile(mut v: Vec<f64>, q: f64) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[((v.len() as f64 * q) as usize).min(v.len() - 1)]
}

/// A training step's phases, ms: forward with the loss, backward, clipping, AdamW.
type Phases = [f64; 4];

/// One model under test with its optimizer and its per-iteration timings.
struct Subject {
    queries: String,
    cfg: ActConfig,
    act: ActModel,
    opt: AdamW,
    times: Vec<f64>,
    /// The query provider's time per iteration (MAQ-ACT only).
    provider_times: Vec<f64>,
    /// A training step's phases per iteration.
    phase_times: Vec<Phases>,
}

impl Subject {
    fn new(name: &str, queries: &str, dev: &Device, backbone_dtype: DType) -> Result<Self, Box<dyn std::error::Error>> {
        let cfg = config(name, queries);
        let varmap = VarMap::new();
        let mut act = ActModel::new(&cfg, seeded_var_builder(&varmap, 0, DType::F32, dev))?;
        act.set_backbone_dtype(backbone_dtype);
        let frozen: std::collections::HashSet<String> = act.frozen_tensors().iter().cloned().collect();
        let vars =
            varmap.data().lock().unwrap().iter().filter(|(k, _)| !frozen.contains(*k)).map(|(k, v)| (k.clone(), v.clone())).collect();
        let opt = AdamW::new(vec![ParamGroup { name: "all".into(), lr: 1e-5, weight_decay: 1e-4, vars }], AdamWConfig::default())?;
        Ok(Self { queries: queries.into(), cfg, act, opt, times: Vec::new(), provider_times: Vec::new(), phase_times: Vec::new() })
    }

    /// One timed iteration: chunk inference, or a training step (forward with the CVAE, backward, clip,
    /// AdamW; with the time of each phase).
    fn iteration(&mut self, inputs: &ActInputs, actions: &Tensor, train: bool, i: usize) -> maq::Result<(f64, Option<Phases>)> {
        let t0 = Instant::now();
        let mut phases = None;
        // On rayon's pool, as the `maq` binary's passes run (`maq::nn::cpu::on_pool`).
        maq::nn::cpu::on_pool(actions.device(), || -> maq::Result<()> {
            if train {
                let out = self.act.forward(inputs, Some(&maq::nn::TrainRng::for_step(0, i)), i)?;
                let (mu, logvar) = out.latent.expect("VAE");
                let mut loss =
                    (masked_l1_loss(&out.actions, actions, None, L1Reduction::MeanOverAll)? + (kl_divergence(&mu, &logvar)? * 10.0)?)?;
                if let Some(aux) = out.query.aux_loss {
                    loss = (loss + aux)?;
                }
                // On a GPU the phases are only as apart as the launches (no synchronization in between, which
                // would slow the step); on the CPU each op has finished when it returns.
                let forward = t0.elapsed();
                let mut grads = loss.backward()?;
                let backward = t0.elapsed();
                maq::train::clip_grad_norm(&mut grads, &self.opt.vars(), 10.0)?;
                let clip = t0.elapsed();
                self.opt.step(&grads, 1.0)?;
                actions.device().synchronize()?;
                let end = t0.elapsed();
                let ms = |d: std::time::Duration| d.as_secs_f64() * 1e3;
                phases = Some([ms(forward), ms(backward - forward), ms(clip - backward), ms(end - clip)]);
            } else {
                let out = self.act.forward(inputs, None, 0)?;
                out.actions.to_vec3::<f32>()?;
            }
            Ok(())
        })?;
        Ok((t0.elapsed().as_secs_f64() * 1e3, phases))
    }

    /// The query provider alone on an encoder memory of ACT's shape `(B, S, D)`: forward, and in training
    /// backward from the queries' sum too. A fixed query is a lookup; MAQ-ACT's is the router and mixture.
    fn provider_iteration(&self, memory: &Tensor, train: bool, i: usize) -> maq::Result<f64> {
        let t0 = Instant::now();
        maq::nn::cpu::on_pool(memory.device(), || -> maq::Result<()> {
            let ctx = if train { QueryContext::training(i) } else { QueryContext::inference() };
            let out = self.act.query_provider().forward(&ctx.with_group("encoder", memory.clone())?)?;
            if train {
                out.queries.sum_all()?.backward()?;
            }
            out.queries.sum(D::Minus1)?.to_vec2::<f32>()?;
            Ok(())
        })?;
        Ok(t0.elapsed().as_secs_f64() * 1e3)
    }
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    // The same process settings (allocator, thread pools) as the `maq` binary.
    maq_cli::configure_process();
    let args: Vec<String> = std::env::args().skip(1).collect();
    let arg = |i: usize, default: &str| args.get(i).cloned().unwrap_or_else(|| default.to_string());
    let (name, mode, queries) = (arg(0, "small"), arg(1, "infer"), arg(2, "fixed"));
    let iters: usize = arg(3, "10").parse()?;
    let batch: usize = arg(4, "1").parse()?;
    let dev = maq::device_from_name(&arg(5, "cpu"))?;
    let dtype: maq::ComputeDtype = arg(6, "f32").parse()?;
    // `both` alternates ACT and MAQ-ACT iteration by iteration in one process, so that the machine's drift
    // hits both alike and the overhead compares like with like.
    let kinds: Vec<&str> = if queries == "both" { vec!["fixed", "maq"] } else { vec![queries.as_str()] };
    let mut subjects = kinds.iter().map(|q| Subject::new(&name, q, &dev, dtype.dtype())).collect::<Result<Vec<_>, _>>()?;
    let cfg = subjects[0].cfg.clone();
    let (_, img) = cfg.image_features()[0];
    let state = Tensor::randn(0f32, 1.0, (batch, 14), &dev)?;
    let image = Tensor::randn(0f32, 1.0, (batch, img.shape[0], img.shape[1], img.shape[2]), &dev)?;
    let actions = Tensor::randn(0f32, 1.0, (batch, cfg.chunk_size, 14), &dev)?;
    let is_pad = Tensor::zeros((batch, cfg.chunk_size), DType::U8, &dev)?;
    let train = mode == "train";
    let inputs = ActInputs {
        state: Some(&state),
        env_state: None,
        images: vec![&image],
        actions: train.then_some(&actions),
        action_is_pad: train.then_some(&is_pad),
        latent_noise: None,
    };
    // The encoder memory the query provider reads: latent and state tokens, then the camera's.
    let tokens = cfg.n_1d_tokens() + img.shape[1].div_ceil(32) * img.shape[2].div_ceil(32);
    let memory = Tensor::randn(0f32, 1.0, (batch, tokens, cfg.dim_model), &dev)?;
    for i in 0..iters + 2 {
        // The order flips every iteration: whichever model runs second in an iteration was measured ~2 %
        // slower (the first one's working set has just left the caches), which would bias the ratio.
        let n = subjects.len();
        for k in 0..n {
            let subject = &mut subjects[if i % 2 == 0 { k } else { n - 1 - k }];
            let (ms, phases) = subject.iteration(&inputs, &actions, train, i)?;
            let provider_ms = if subject.queries == "maq" { Some(subject.provider_iteration(&memory, train, i)?) } else { None };
            if i >= 2 {
                subject.times.push(ms); // the first two are warm-up
                subject.provider_times.extend(provider_ms);
                subject.phase_times.extend(phases);
            }
        }
    }
    // With both: MAQ-ACT's time over ACT's within each two consecutive iterations (one in each order), so
    // that a burst of load on the shared machine hits both sides of each ratio alike; the median of those,
    // and their quartiles, which say how far this run settles it.
    let paired = (subjects.len() == 2 && iters >= 2).then(|| {
        let pair_sums = |t: &[f64]| t.chunks_exact(2).map(|p| p[0] + p[1]).collect::<Vec<f64>>();
        let ratios: Vec<f64> = pair_sums(&subjects[1].times).iter().zip(pair_sums(&subjects[0].times)).map(|(m, f)| m / f).collect();
        (median(ratios.clone()), quantile(ratios.clone(), 0.25), quantile(ratios.clone(), 0.75), ratios)
    });
    let peak_rss = maq::io::process_memory_mib("VmHWM").unwrap_or(f64::NAN);
    let n_models = subjects.len();
    for (k, subject) in subjects.into_iter().enumerate() {
        let mut extra = match &paired {
            Some((r, q1, q3, ratios)) if k == 1 => {
                // Every pair's ratio too, which `scripts/bench_act.sh` pools over its rounds.
                let all = ratios.iter().map(|r| format!("{r:.4}")).collect::<Vec<_>>().join(", ");
                format!(", \"paired_ratio\": {r:.4}, \"paired_ratio_quartiles\": [{q1:.4}, {q3:.4}], \"pair_ratios\": [{all}]")
            }
            _ => String::new(),
        };
        if dev.is_cuda() {
            // How candle convolves there: a build with `--features cudnn` uses cuDNN.
            extra += if cfg!(feature = "cudnn") { ", \"convolution\": \"cudnn\"" } else { ", \"convolution\": \"im2col + cuBLAS\"" };
        }
        if !subject.provider_times.is_empty() {
            extra += &format!(", \"provider_ms\": {:.3}", median(subject.provider_times));
        }
        if !subject.phase_times.is_empty() {
            let phase = |i: usize| median(subject.phase_times.iter().map(|p| p[i]).collect());
            extra += &format!(
                ", \"phases_ms\": {{\"forward\": {:.3}, \"backward\": {:.3}, \"clip\": {:.3}, \"optimizer\": {:.3}}}",
                phase(0),
                phase(1),
                phase(2),
                phase(3)
            );
        }
        println!(
            "{{\"impl\": \"maq\", \"config\": \"{name}\", \"mode\": \"{mode}\", \"queries\": \"{}\", \"batch\": {batch}, \"device\": \"{}\", \"dtype\": \"{dtype}\", \"median_ms\": {:.3}, \"peak_rss_mib\": {peak_rss:.0}, \"models_in_process\": {n_models}{extra}}}",
            subject.queries,
            arg(5, "cpu"),
            median(subject.times)
        );
    }
    Ok(())
}
