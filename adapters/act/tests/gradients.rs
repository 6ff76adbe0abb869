//! ACT and MAQ-ACT train: every trainable variable receives a non-zero gradient, batch norm stays frozen,
//! and a tiny batch can be overfit.

use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;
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
        let frozen: std::collections::HashSet<&String> = act.frozen_tensors().iter().collect();
        assert_eq!(frozen.len(), 4 * 20, "ResNet18 has 20 frozen batch norms");
        let vars = varmap.data().lock().unwrap().clone();
        let d = data(2)?;
        // At initialization the decoder input is zero and every bias is zero, so the first decoder layer's
        // self-attention values are exactly zero and its out_proj weight gets no gradient (as in LeRobot).
        // One optimizer step moves the biases; from then on every variable must receive a gradient.
        let trainable: Vec<_> = vars.iter().filter(|(k, _)| !frozen.contains(*k)).map(|(k, v)| (k.clone(), v.clone())).collect();
        let mut opt =
            AdamW::new(vec![ParamGroup { name: "all".into(), lr: 1e-3, weight_decay: 0.0, vars: trainable }], AdamWConfig::default())?;
        opt.step(&loss(&act, &d, 0)?.backward()?, 1.0)?;
        let grads = loss(&act, &d, 1)?.backward()?;
        let mut trained = 0;
        for (name, var) in &vars {
            if frozen.contains(name) {
                continue;
            }
            trained += 1;
            let g = grads.get(var.as_tensor()).unwrap_or_else(|| panic!("maq={maq}: {name} gets no gradient"));
            let norm = g.abs()?.sum_all()?.to_scalar::<f32>()?;
            assert!(norm > 0.0, "maq={maq}: {name} has a zero gradient");
        }
        assert!(vars.contains_key("decoder_pos_embed.weight") != maq);
        assert!(vars.contains_key("maq.queries") == maq);
        assert!(trained > 60, "only {trained} trainable variables");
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
