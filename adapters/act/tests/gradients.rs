//! ACT and MAQ-ACT train: every trainable variable receives a non-zero gradient, batch norm stays frozen,
//! and a tiny batch can be overfit.

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use maq::params::seeded_var_builder;
use maq::train::{masked_l1_loss, AdamW, AdamWConfig, L1Reduction, ParamGroup};
use maq::FeatureKind;
use maq_act::{kl_divergence, ActConfig, ActInputs, ActModel, FeatureDef};

type Result<T> = std::result::Result<T, Box<dyn std::error::Error>>;

fn tiny_config(maq: bool) -> ActConfig {
    let mut cfg = ActConfig::default();
    cfg.input_features.insert("observation.state".into(), FeatureDef { kind: FeatureKind::State, shape: vec![4] });
    cfg.input_features.insert("observation.environment_state".into(), FeatureDef { kind: FeatureKind::Env, shape: vec![3] });
    cfg.input_features.insert("observation.images.top".into(), FeatureDef { kind: FeatureKind::Visual, shape: vec![3, 64, 64] });
    cfg.output_features.insert("action".into(), FeatureDef { kind: FeatureKind::Action, shape: vec![4] });
    cfg.chunk_size = 6;
    cfg.n_action_steps = 6;
    cfg.dim_model = 32;
    cfg.n_heads = 4;
    cfg.dim_feedforward = 64;
    cfg.n_encoder_layers = 1;
    cfg.n_decoder_layers = 2;
    cfg.n_vae_encoder_layers = 1;
    cfg.latent_dim = 8;
    if maq {
        cfg.queries = maq::QueryConfig::Mixture(maq::MixtureConfig::new(
            4,
            maq::RouterConfig::LatentPooling { num_latents: 2, num_heads: 4, proj_dim: 8, hidden_dim: 16 },
        ));
    }
    cfg
}

struct Data {
    state: Tensor,
    env: Tensor,
    image: Tensor,
    actions: Tensor,
    is_pad: Tensor,
}

fn data(b: usize) -> Result<Data> {
    let dev = Device::Cpu;
    // Seeded, so the tests are deterministic.
    let rng = maq::nn::TrainRng::for_step(42, b);
    let mut pad = vec![0u8; b * 6];
    pad[5] = 1; // the first sample's last step is past the episode end
    Ok(Data {
        state: rng.normal(&[b, 4], &dev)?,
        env: rng.normal(&[b, 3], &dev)?,
        image: rng.normal(&[b, 3, 64, 64], &dev)?,
        actions: rng.normal(&[b, 6, 4], &dev)?,
        is_pad: Tensor::from_vec(pad, (b, 6), &dev)?,
    })
}

impl Data {
    fn to_device(&self, dev: &Device) -> Result<Data> {
        Ok(Data {
            state: self.state.to_device(dev)?,
            env: self.env.to_device(dev)?,
            image: self.image.to_device(dev)?,
            actions: self.actions.to_device(dev)?,
            is_pad: self.is_pad.to_device(dev)?,
        })
    }
}

fn inputs(d: &Data) -> ActInputs<'_> {
    ActInputs {
        state: Some(&d.state),
        env_state: Some(&d.env),
        images: vec![&d.image],
        actions: Some(&d.actions),
        action_is_pad: Some(&d.is_pad),
        latent_noise: None,
    }
}

fn loss(act: &ActModel, d: &Data, step: usize) -> Result<Tensor> {
    let out = act.forward(&inputs(d), Some(&maq::nn::TrainRng::for_step(0, step)), step)?;
    let valid = (1.0 - d.is_pad.to_dtype(DType::F32)?)?;
    let l1 = masked_l1_loss(&out.actions, &d.actions, Some(&valid), L1Reduction::MeanOverAll)?;
    let (mu, logvar) = out.latent.expect("training with actions runs the CVAE");
    let mut total = (l1 + (kl_divergence(&mu, &logvar)? * 10.0)?)?;
    if let Some(aux) = out.query.aux_loss {
        total = (total + aux)?;
    }
    Ok(total)
}

#[test]
fn every_trainable_variable_gets_a_gradient() -> Result<()> {
    for maq in [false, true] {
        let varmap = VarMap::new();
        let act = ActModel::new(&tiny_config(maq), seeded_var_builder(&varmap, 0, DType::F32, &Device::Cpu))?;
        assert_eq!(act.frozen_tensors().len(), 4 * 20, "ResNet18 has 20 frozen batch norms");
        assert!(varmap.data().lock().unwrap().contains_key("decoder_pos_embed.weight") != maq);
        assert!(varmap.data().lock().unwrap().contains_key("maq.queries") == maq);
        every_trainable_variable_trains(&act, &varmap, &data(2)?, &format!("maq={maq}"))?;
    }
    Ok(())
}

/// The GPU path's ResNet18 (candle's convolutions with the size fix, the tensor-op max-pool and batch norm,
/// half-precision activations over f32 master weights: none of the CPU custom ops) run on the CPU, where CI
/// sees it: its loss stays near the f32 path's, and every trainable variable still gets an f32 gradient. In
/// f16, which takes the same code as bf16 (`--dtype bf16` on a GPU): candle's CPU has no bf16 matmul.
#[test]
fn the_half_precision_backbone_path_trains_on_the_cpu() -> Result<()> {
    for maq in [false, true] {
        let varmap = VarMap::new();
        let mut act = ActModel::new(&tiny_config(maq), seeded_var_builder(&varmap, 0, DType::F32, &Device::Cpu))?;
        let d = data(2)?;
        let f32_loss = loss(&act, &d, 1)?.to_scalar::<f32>()?;
        act.set_backbone_dtype(DType::F16);
        let f16_loss = loss(&act, &d, 1)?.to_scalar::<f32>()?;
        assert!((f32_loss - f16_loss).abs() <= 0.01 * f32_loss.abs(), "maq={maq}: loss {f32_loss} in f32, {f16_loss} in f16");
        every_trainable_variable_trains(&act, &varmap, &d, &format!("maq={maq}, f16 backbone"))?;
    }
    Ok(())
}

/// After one AdamW step on `d`, every variable of `varmap` but the frozen batch norms gets a non-zero f32
/// gradient.
fn every_trainable_variable_trains(act: &ActModel, varmap: &VarMap, d: &Data, case: &str) -> Result<()> {
    let frozen: std::collections::HashSet<&String> = act.frozen_tensors().iter().collect();
    let vars = varmap.data().lock().unwrap().clone();
    // At initialization the decoder input is zero and every bias is zero, so the first decoder layer's
    // self-attention values are exactly zero and its out_proj weight gets no gradient (as in LeRobot).
    // One optimizer step moves the biases; from then on every variable must receive a gradient.
    let trainable: Vec<_> = vars.iter().filter(|(k, _)| !frozen.contains(*k)).map(|(k, v)| (k.clone(), v.clone())).collect();
    assert!(trainable.len() > 60, "{case}: only {} trainable variables", trainable.len());
    let mut opt =
        AdamW::new(vec![ParamGroup { name: "all".into(), lr: 1e-3, weight_decay: 0.0, vars: trainable.clone() }], AdamWConfig::default())?;
    opt.step(&loss(act, d, 0)?.backward()?, 1.0)?;
    let grads = loss(act, d, 1)?.backward()?;
    for (name, var) in &trainable {
        let g = grads.get(var.as_tensor()).unwrap_or_else(|| panic!("{case}: {name} gets no gradient"));
        assert_eq!(g.dtype(), DType::F32, "{case}: {name}'s gradient");
        let norm = g.abs()?.sum_all()?.to_scalar::<f32>()?;
        assert!(norm > 0.0, "{case}: {name} has a zero gradient");
    }
    Ok(())
}

#[test]
fn a_tiny_batch_overfits() -> Result<()> {
    let mut cfg = tiny_config(true);
    cfg.dropout = 0.0;
    let varmap = VarMap::new();
    let act = ActModel::new(&cfg, seeded_var_builder(&varmap, 1, DType::F32, &Device::Cpu))?;
    let frozen: std::collections::HashSet<String> = act.frozen_tensors().iter().cloned().collect();
    let vars: Vec<_> =
        varmap.data().lock().unwrap().iter().filter(|(k, _)| !frozen.contains(*k)).map(|(k, v)| (k.clone(), v.clone())).collect();
    let mut opt = AdamW::new(vec![ParamGroup { name: "all".into(), lr: 3e-3, weight_decay: 0.0, vars }], AdamWConfig::default())?;
    let d = data(2)?;
    let first = loss(&act, &d, 0)?.to_scalar::<f32>()?;
    for step in 0..25 {
        let l = loss(&act, &d, step)?;
        opt.step(&l.backward()?, 1.0)?;
    }
    let last = loss(&act, &d, 25)?.to_scalar::<f32>()?;
    assert!(last < first * 0.5, "loss fell only from {first} to {last}");
    Ok(())
}

/// GPU 0, or `None` with the reason printed (a build without `--features cuda`, or no device).
fn cuda_device() -> Option<Device> {
    if !candle_core::utils::cuda_is_available() {
        eprintln!("skipped: this build has no CUDA support (run with --features cuda on a machine with a GPU)");
        return None;
    }
    match Device::new_cuda(0) {
        Ok(dev) => Some(dev),
        Err(e) => {
            eprintln!("skipped: no CUDA device: {e}");
            None
        }
    }
}

/// ACT's GPU path (candle's convolutions with the size fix, the tensor-op pool and batch norm: none of
/// the CPU custom ops) computes the CPU path's loss and gradients, for ACT and MAQ-ACT; a bf16 ResNet18
/// stays close and still trains every variable. Skipped, with the reason printed, without a GPU.
#[test]
fn the_gpu_path_matches_the_cpu_path() -> Result<()> {
    let Some(gpu) = cuda_device() else { return Ok(()) };
    for maq in [false, true] {
        let cfg = tiny_config(maq);
        let cpu_vars = VarMap::new();
        let cpu = ActModel::new(&cfg, seeded_var_builder(&cpu_vars, 0, DType::F32, &Device::Cpu))?;
        let gpu_vars = VarMap::new();
        for (name, var) in cpu_vars.data().lock().unwrap().iter() {
            gpu_vars.data().lock().unwrap().insert(name.clone(), Var::from_tensor(&var.to_device(&gpu)?)?);
        }
        let mut on_gpu = ActModel::new(&cfg, VarBuilder::from_varmap(&gpu_vars, DType::F32, &gpu))?;
        let frozen: std::collections::HashSet<String> = cpu.frozen_tensors().iter().cloned().collect();
        let (d_cpu, d_gpu) = (data(2)?, data(2)?.to_device(&gpu)?);
        let (l_cpu, l_gpu) = (loss(&cpu, &d_cpu, 1)?, loss(&on_gpu, &d_gpu, 1)?);
        let (a, b) = (l_cpu.to_scalar::<f32>()?, l_gpu.to_device(&Device::Cpu)?.to_scalar::<f32>()?);
        assert!((a - b).abs() <= 1e-4 * a.abs().max(1.0), "maq={maq}: loss {a} on the CPU, {b} on the GPU");
        let (g_cpu, g_gpu) = (l_cpu.backward()?, l_gpu.backward()?);
        let gpu_data = gpu_vars.data().lock().unwrap().clone();
        for (name, var) in cpu_vars.data().lock().unwrap().iter().filter(|(k, _)| !frozen.contains(*k)) {
            let (Some(gc), Some(gg)) = (g_cpu.get(var), g_gpu.get(&gpu_data[name])) else {
                assert!(
                    g_cpu.get(var).is_none() && g_gpu.get(&gpu_data[name]).is_none(),
                    "maq={maq}: {name} has a gradient on one device only"
                );
                continue;
            };
            let gg = gg.to_device(&Device::Cpu)?;
            let scale = gc.abs()?.max_all()?.to_scalar::<f32>()?.max(1e-3);
            let diff = (gc - &gg)?.abs()?.max_all()?.to_scalar::<f32>()?;
            assert!(diff <= 2e-3 * scale, "maq={maq}: {name}'s gradient differs by {diff} (largest entry {scale})");
        }
        on_gpu.set_backbone_dtype(DType::BF16);
        let l_bf16 = loss(&on_gpu, &d_gpu, 1)?;
        let c = l_bf16.to_device(&Device::Cpu)?.to_scalar::<f32>()?;
        assert!((a - c).abs() <= 0.05 * a.abs(), "maq={maq}: loss {a} in f32, {c} with a bf16 ResNet18");
        every_trainable_variable_trains(&on_gpu, &gpu_vars, &d_gpu, &format!("maq={maq}, bf16 backbone on the GPU"))?;
    }
    Ok(())
}
