//! The Mixture of Action Queries end to end: mixing, temperature, gradients through every router, a tiny
//! regression task that trains, and bad input.

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use maq::params::seeded_var_builder;
use maq::train::{AdamW, AdamWConfig, ParamGroup};
use maq::{
    build_query_provider, MixtureConfig, MixtureOfActionQueries, QueryConfig, QueryContext, QueryProvider, RouterConfig,
    TemperatureSchedule,
};

type Result<T> = std::result::Result<T, Box<dyn std::error::Error>>;

const D: usize = 32;
const K: usize = 5;
const N: usize = 4;
const STEPS: usize = 800;

fn routers() -> Vec<RouterConfig> {
    vec![
        RouterConfig::LatentPooling { num_latents: 3, num_heads: 4, proj_dim: 8, hidden_dim: 16 },
        RouterConfig::TokenPreserving { num_tokens: 3, hidden_dim: None },
        RouterConfig::TokenPreserving { num_tokens: 3, hidden_dim: Some(16) },
        RouterConfig::MeanPooling { pools: vec![vec!["vision".into(), "proprio".into()], vec!["language".into()]], hidden_dim: None },
    ]
}

/// Three token groups: vision (B, 1, D), proprio (B, 1, D), language (B, 1, D).
fn context(tokens: &Tensor, train: Option<usize>) -> Result<QueryContext> {
    let ctx = match train {
        Some(step) => QueryContext::training(step),
        None => QueryContext::inference(),
    };
    Ok(ctx
        .with_group("vision", tokens.narrow(1, 0, 1)?)?
        .with_group("proprio", tokens.narrow(1, 1, 1)?)?
        .with_group("language", tokens.narrow(1, 2, 1)?)?)
}

fn mixture(router: RouterConfig, varmap: &VarMap, seed: u64) -> Result<MixtureOfActionQueries> {
    let mut cfg = MixtureConfig::new(N, router);
    cfg.temperature = TemperatureSchedule { start: 2.0, end: 0.5, steps: 100 };
    let vb = seeded_var_builder(varmap, seed, DType::F32, &Device::Cpu);
    Ok(MixtureOfActionQueries::new(&cfg, K, D, vb.pp("maq"))?)
}

#[test]
fn one_hot_gates_select_a_query_and_gates_sum_to_one() -> Result<()> {
    let varmap = VarMap::new();
    let maq = mixture(routers()[1].clone(), &varmap, 0)?;
    let queries = varmap.data().lock().unwrap()["maq.queries"].as_tensor().clone(); // (N, K, D)
    for i in 0..N {
        let mut onehot = vec![0f32; N];
        onehot[i] = 1.0;
        let gates = Tensor::from_vec(onehot, (1, N), &Device::Cpu)?;
        let mixed = maq.mix(&gates)?.squeeze(0)?;
        let d = (mixed - queries.get(i)?)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert!(d < 1e-6, "one-hot gate {i} does not select query {i} ({d})");
    }
    let tokens = seeded_normal(1, &[6, 3, D])?;
    let out = maq.forward(&context(&tokens, Some(10))?)?;
    assert_eq!(out.queries.dims(), [6, K, D]);
    let routing = out.routing.expect("MAQ routes");
    assert_eq!(routing.gates.dims(), [6, N]);
    for s in routing.gates.sum(1)?.to_vec1::<f32>()? {
        assert!((s - 1.0).abs() < 1e-5, "gates sum to {s}");
    }
    assert!(out.aux_loss.is_some(), "training passes return the load-balance loss");
    assert!((routing.temperature - TemperatureSchedule { start: 2.0, end: 0.5, steps: 100 }.at(10)).abs() < 1e-12);
    let eval = maq.forward(&context(&tokens, None)?)?;
    assert_eq!(eval.routing.unwrap().temperature, 0.5, "inference uses the final temperature");
    assert!(eval.aux_loss.is_none());
    Ok(())
}

/// The latent router folds its input-independent part once for inference passes: its logits equal a
/// training pass's (with non-zero biases everywhere), and follow parameters written in place (through
/// `maq::params::set_var`) on the next pass.
#[test]
fn inference_passes_of_the_latent_router_follow_parameter_changes() -> Result<()> {
    let varmap = VarMap::new();
    let maq = mixture(routers()[0].clone(), &varmap, 3)?;
    let var = |name: &str| varmap.data().lock().unwrap()[name].clone();
    for name in ["maq.router.cross_attn.in_proj_bias", "maq.router.cross_attn.out_proj.bias", "maq.router.self_attn.in_proj_bias"] {
        maq::params::set_var(&var(name), &seeded_normal(5, var(name).dims())?)?;
    }
    let tokens = seeded_normal(4, &[2, 3, D])?;
    let logits = |train: Option<usize>| -> Result<Vec<f32>> {
        Ok(maq.forward(&context(&tokens, train)?)?.routing.expect("MAQ routes").logits.flatten_all()?.to_vec1()?)
    };
    let close = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(a, b)| (a - b).abs() <= 1e-5 * (1.0 + b.abs()));
    let before = logits(None)?;
    assert!(close(&before, &logits(Some(0))?), "inference and training logits differ");
    assert_eq!(before, logits(None)?, "a second inference pass differs");
    for (name, scale) in [("maq.router.latents", 3.0), ("maq.router.proj.weight", -1.0), ("maq.router.cross_attn.in_proj_weight", 0.5)] {
        let before = logits(None)?;
        maq::params::set_var(&var(name), &(var(name).as_tensor() * scale)?)?;
        let after = logits(None)?;
        assert!(!close(&after, &before), "the inference pass kept {name} from before the change");
        assert!(close(&after, &logits(Some(0))?), "after changing {name}, inference and training logits differ");
    }
    Ok(())
}

#[test]
fn low_temperature_approaches_argmax() -> Result<()> {
    let varmap = VarMap::new();
    let mut cfg = MixtureConfig::new(N, routers()[1].clone());
    cfg.temperature = TemperatureSchedule::constant(1e-3);
    let vb = seeded_var_builder(&varmap, 1, DType::F32, &Device::Cpu);
    let maq = MixtureOfActionQueries::new(&cfg, K, D, vb)?;
    let queries = varmap.data().lock().unwrap()["queries"].as_tensor().clone();
    let tokens = seeded_normal(2, &[8, 3, D])?;
    let out = maq.forward(&context(&tokens, None)?)?;
    let routing = out.routing.unwrap();
    let argmax = routing.logits.argmax(1)?.to_vec1::<u32>()?;
    let gates = routing.gates.to_vec2::<f32>()?;
    let logits = routing.logits.to_vec2::<f32>()?;
    for (b, &i) in argmax.iter().enumerate() {
        // softmax(g/τ) puts at least 1 − (N−1)·exp(−margin/τ) on the argmax.
        let mut sorted = logits[b].clone();
        sorted.sort_by(|x, y| y.total_cmp(x));
        let bound = 1.0 - (N as f64 - 1.0) * (-((sorted[0] - sorted[1]) as f64) / 1e-3).exp();
        assert!(bound > 0.9, "sample {b}: the seeded logits are too close to test ({sorted:?})");
        assert!(gates[b][i as usize] as f64 >= bound - 1e-6, "sample {b}: gate of the argmax is {}", gates[b][i as usize]);
        let d = (out.queries.get(b)? - queries.get(i as usize)?)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert!(d < 1e-2, "sample {b}: mixed query is {d} from the argmax query");
    }
    Ok(())
}

#[test]
fn every_variable_of_maq_and_each_router_gets_a_gradient() -> Result<()> {
    for router in routers() {
        let varmap = VarMap::new();
        let maq = mixture(router.clone(), &varmap, 2)?;
        let tokens = seeded_normal(3, &[4, 3, D])?;
        let out = maq.forward(&context(&tokens, Some(0))?)?;
        let weights = seeded_normal(4, &[4, K, D])?;
        let loss = ((out.queries * weights)?.sum_all()? + out.aux_loss.unwrap())?;
        let grads = loss.backward()?;
        let vars = varmap.data().lock().unwrap().clone();
        assert!(vars.len() >= 3, "{router:?} built too few variables");
        for (name, var) in vars {
            let g = grads.get(var.as_tensor()).unwrap_or_else(|| panic!("{router:?}: {name} gets no gradient"));
            let norm = g.abs()?.sum_all()?.to_scalar::<f32>()?;
            assert!(norm > 0.0, "{router:?}: {name} has a zero gradient");
        }
    }
    Ok(())
}

/// Standard-normal data from a seeded RNG, so the training test is deterministic.
fn seeded_normal(seed: u64, shape: &[usize]) -> Result<Tensor> {
    use rand::SeedableRng;
    use rand_distr::Distribution;
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let n = shape.iter().product();
    let data: Vec<f32> = (0..n).map(|_| rand_distr::StandardNormal.sample(&mut rng)).collect();
    Ok(Tensor::from_vec(data, shape, &Device::Cpu)?)
}

/// Four context clusters, each with its own target chunk: the router must learn to tell them apart and the
/// queries to produce the targets. With the balance term on, usage must stay spread.
///
/// Whether one initialization reaches the targets depends on floating-point rounding: seed 4 fell to an L1
/// of 0.003 with the layer norm composed of tensor ops and stalled at 0.58 with the one-op layer norm (the
/// same gradients within 1e-7), and a 0.1 % change of the norm's eps flips it as well. So three seeds: each
/// must fall ≥ 1.5× and two of them ≥ 10×.
fn regression_run(router: &RouterConfig, seed: u64) -> Result<(f32, f32, Vec<f32>)> {
    let dev = Device::Cpu;
    let varmap = VarMap::new();
    let mut cfg = MixtureConfig::new(N, router.clone());
    cfg.temperature = TemperatureSchedule { start: 2.0, end: 0.5, steps: STEPS / 2 };
    cfg.load_balance_weight = 0.1;
    let vb = seeded_var_builder(&varmap, seed, DType::F32, &dev);
    let maq = MixtureOfActionQueries::new(&cfg, K, D, vb)?;

    let clusters = seeded_normal(10, &[4, 3, D])?;
    let targets = seeded_normal(11, &[4, K, D])?;
    let batch = 32;
    let ids: Vec<u32> = (0..batch).map(|i| (i % 4) as u32).collect();
    let ids = Tensor::from_vec(ids, batch, &dev)?;
    let noise = (seeded_normal(12, &[batch, 3, D])? * 0.05)?;
    let tokens = (clusters.index_select(&ids, 0)? + noise)?;
    let target = targets.index_select(&ids, 0)?;

    let vars: Vec<(String, Var)> = varmap.data().lock().unwrap().iter().map(|(k, v)| (k.clone(), v.clone())).collect();
    let mut opt = AdamW::new(vec![ParamGroup { name: "maq".into(), lr: 1e-2, weight_decay: 0.0, vars }], AdamWConfig::default())?;
    let l1 = |step: usize| -> Result<(f32, maq::QueryOutput)> {
        let out = maq.forward(&context(&tokens, Some(step))?)?;
        let l = (&out.queries - &target)?.abs()?.mean_all()?.to_scalar::<f32>()?;
        Ok((l, out))
    };
    let (first, _) = l1(0)?;
    for step in 0..STEPS {
        let out = maq.forward(&context(&tokens, Some(step))?)?;
        let loss = ((&out.queries - &target)?.abs()?.mean_all()? + out.aux_loss.unwrap())?;
        opt.step(&loss.backward()?, 1.0)?;
    }
    let (last, out) = l1(STEPS)?;
    Ok((first, last, out.routing.unwrap().gates.mean(0)?.to_vec1::<f32>()?))
}

#[test]
fn tiny_regression_task_trains_without_collapse() -> Result<()> {
    for router in [routers()[0].clone(), routers()[3].clone()] {
        let mut learned = 0;
        for seed in [1, 2, 3] {
            let (first, last, usage) = regression_run(&router, seed)?;
            assert!(last * 1.5 <= first, "{router:?}, seed {seed}: L1 fell only from {first} to {last}");
            if last * 10.0 <= first {
                learned += 1;
                for (i, u) in usage.iter().enumerate() {
                    assert!(*u > 0.1, "{router:?}, seed {seed}: query {i} is barely used (mean gate {u}; usage {usage:?})");
                }
            }
        }
        assert!(learned >= 2, "{router:?}: only {learned} of 3 seeds fell 10x");
    }
    Ok(())
}

#[test]
fn bad_input_gives_clear_errors() -> Result<()> {
    let dev = Device::Cpu;
    // N = 0.
    let cfg = MixtureConfig::new(0, routers()[1].clone());
    let err = MixtureOfActionQueries::new(&cfg, K, D, VarBuilder::zeros(DType::F32, &dev)).err().unwrap().to_string();
    assert!(err.contains("num_queries = 0"), "{err}");
    // A context group that is not (B, T, D).
    let err = QueryContext::inference().with_group("vision", Tensor::zeros((2, D), DType::F32, &dev)?).unwrap_err().to_string();
    assert!(err.contains("vision") && err.contains("(B, T, D)"), "{err}");
    // Groups that disagree on width.
    let err = QueryContext::inference()
        .with_group("vision", Tensor::zeros((2, 1, D), DType::F32, &dev)?)?
        .with_group("language", Tensor::zeros((2, 1, D + 1), DType::F32, &dev)?)
        .unwrap_err()
        .to_string();
    assert!(err.contains("language") && err.contains("width"), "{err}");
    // A token-preserving router fed the wrong number of tokens.
    let varmap = VarMap::new();
    let maq = mixture(routers()[1].clone(), &varmap, 0)?;
    let ctx = QueryContext::inference().with_group("vision", Tensor::zeros((2, 2, D), DType::F32, &dev)?)?;
    let err = maq.forward(&ctx).err().unwrap().to_string();
    assert!(err.contains("3 context tokens"), "{err}");
    // A mean-pooling router whose group is missing.
    let maq = mixture(routers()[3].clone(), &VarMap::new(), 0)?;
    let err = maq.forward(&ctx).err().unwrap().to_string();
    assert!(err.contains("proprio") || err.contains("language"), "{err}");
    // Width mismatch between context and queries.
    let ctx = QueryContext::inference().with_group("vision", Tensor::zeros((2, 3, D / 2), DType::F32, &dev)?)?;
    let err = maq.forward(&ctx).err().unwrap().to_string();
    assert!(err.contains("width"), "{err}");
    // Checkpoint queries whose K does not match the configuration.
    let mut weights = std::collections::HashMap::new();
    weights.insert("queries".to_string(), Tensor::zeros((N, K + 1, D), DType::F32, &dev)?);
    let vb = VarBuilder::from_tensors(weights, DType::F32, &dev);
    let err = MixtureOfActionQueries::new(&MixtureConfig::new(N, routers()[1].clone()), K, D, vb).err().unwrap().to_string();
    assert!(err.contains("queries"), "{err}");
    // Empty context for a fixed provider.
    let fixed = build_query_provider(&QueryConfig::Fixed, K, D, VarBuilder::zeros(DType::F32, &dev))?;
    assert!(fixed.forward(&QueryContext::inference()).is_err());
    Ok(())
}

#[test]
fn fixed_and_placeholder_providers() -> Result<()> {
    let dev = Device::Cpu;
    let varmap = VarMap::new();
    let vb = seeded_var_builder(&varmap, 0, DType::F32, &dev);
    let fixed = build_query_provider(&QueryConfig::Fixed, K, D, vb.pp("decoder_pos_embed"))?;
    assert_eq!((fixed.kind(), fixed.query_tokens(), fixed.width(), fixed.num_queries()), (maq::QueryKind::Fixed, K, D, 1));
    let ctx = QueryContext::inference().with_group("encoder", Tensor::zeros((3, 7, D), DType::F32, &dev)?)?;
    let q = fixed.forward(&ctx)?;
    let w = varmap.data().lock().unwrap()["decoder_pos_embed.weight"].as_tensor().clone();
    assert_eq!(q.queries.get(2)?.to_vec2::<f32>()?, w.to_vec2::<f32>()?, "every sample gets the same learned query");
    assert!(q.routing.is_none() && q.aux_loss.is_none());

    let zeros = build_query_provider(&QueryConfig::Placeholder { learned_pad: false }, K, D, vb.pp("none"))?;
    let z = zeros.forward(&ctx)?.queries;
    assert_eq!(z.dims(), [3, K, D]);
    assert_eq!(z.abs()?.sum_all()?.to_scalar::<f32>()?, 0.0);
    let pad = build_query_provider(&QueryConfig::Placeholder { learned_pad: true }, K, D, vb.pp("pad"))?;
    let p = pad.forward(&ctx)?.queries;
    let row = varmap.data().lock().unwrap()["pad.weight"].as_tensor().to_vec1::<f32>()?;
    assert_eq!(p.get(1)?.get(K - 1)?.to_vec1::<f32>()?, row, "one pad embedding repeated K times");
    Ok(())
}

#[test]
fn query_config_round_trips_through_json() -> Result<()> {
    let cfg = QueryConfig::Mixture(MixtureConfig::new(8, RouterConfig::latent_pooling_for_width(512)));
    let text = serde_json::to_string(&cfg)?;
    assert!(text.contains("\"kind\":\"maq\"") && text.contains("latent_pooling"), "{text}");
    let back: QueryConfig = serde_json::from_str(&text)?;
    assert_eq!(back, cfg);
    let fixed: QueryConfig = serde_json::from_str(r#"{"kind": "fixed"}"#)?;
    assert_eq!(fixed, QueryConfig::Fixed);
    Ok(())
}
