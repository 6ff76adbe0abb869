//! The README's "Add a backbone" example, complete: an external policy implements `Policy` with an
//! injected `QueryProvider`, trains with fixed and MAQ queries, saves and reloads.

use std::path::Path;

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{VarBuilder, VarMap};
use maq::params::seeded_var_builder;
use maq::train::{AdamW, AdamWConfig, ParamGroup};
use maq::{
    build_query_provider, Batch, Feature, FeatureKind, MixtureConfig, Mode, Policy, PolicyOutput, PolicySpec, QueryConfig,
    QueryContext, QueryProvider, RouterConfig, TrainableGroup,
};
use serde::{Deserialize, Serialize};

const WIDTH: usize = 16;

#[derive(Serialize, Deserialize, Clone)]
struct SavedConfig {
    spec: PolicySpec,
    queries: QueryConfig,
}

struct MyPolicy {
    spec: PolicySpec,
    queries_cfg: QueryConfig,
    encoder: candle_nn::Linear,
    queries: Box<dyn QueryProvider>,
    head: candle_nn::Linear,
    varmap: VarMap,
}

impl MyPolicy {
    fn build(spec: PolicySpec, queries_cfg: QueryConfig, varmap: VarMap, vb: VarBuilder) -> maq::Result<Self> {
        let state_dim = spec.inputs[0].shape[0];
        Ok(Self {
            encoder: candle_nn::linear(state_dim, WIDTH, vb.pp("encoder"))?,
            queries: build_query_provider(&queries_cfg, spec.chunk_size, WIDTH, vb.pp("queries"))?,
            head: candle_nn::linear(WIDTH, spec.action_dim, vb.pp("head"))?,
            spec,
            queries_cfg,
            varmap,
        })
    }

    fn new(spec: PolicySpec, queries: QueryConfig, seed: u64) -> maq::Result<Self> {
        let varmap = VarMap::new();
        let vb = seeded_var_builder(&varmap, seed, DType::F32, &Device::Cpu);
        Self::build(spec, queries, varmap.clone(), vb)
    }
}

impl Policy for MyPolicy {
    fn spec(&self) -> &PolicySpec {
        &self.spec
    }

    fn query_provider(&self) -> &dyn QueryProvider {
        self.queries.as_ref()
    }

    fn forward(&self, batch: &Batch, mode: Mode) -> maq::Result<PolicyOutput> {
        let tokens = self.encoder.forward(batch.get("observation.state")?)?.unsqueeze(1)?; // (B, 1, D)
        let ctx = match mode {
            Mode::Train { step, .. } => QueryContext::training(step),
            Mode::Eval => QueryContext::inference(),
        };
        let q = self.queries.forward(&ctx.with_group("state", tokens.clone())?)?; // (B, K, D)
        let actions = self.head.forward(&q.queries.broadcast_add(&tokens)?.tanh()?)?; // (B, K, A)
        let mut losses = Vec::new();
        if let Ok(target) = batch.get("action") {
            losses.push(("l1".to_string(), (&actions - target)?.abs()?.mean_all()?));
        }
        if let Some(lb) = q.aux_loss {
            losses.push(("load_balance".to_string(), lb));
        }
        Ok(PolicyOutput { actions, routing: q.routing, losses })
    }

    fn trainable_groups(&self) -> Vec<TrainableGroup> {
        let vars = self.varmap.data().lock().unwrap().iter().map(|(k, v)| (k.clone(), v.clone())).collect();
        vec![TrainableGroup { name: "all".into(), vars }]
    }

    fn save(&self, dir: &Path) -> maq::Result<()> {
        let tensors = self.varmap.data().lock().unwrap().iter().map(|(k, v)| (k.clone(), v.as_tensor().clone())).collect();
        maq::io::save_safetensors(&tensors, &dir.join("model.safetensors"))?;
        maq::io::write_json(&SavedConfig { spec: self.spec.clone(), queries: self.queries_cfg.clone() }, &dir.join("config.json"))
    }

    fn load(dir: &Path, device: &Device) -> maq::Result<Self> {
        let cfg: SavedConfig = maq::io::read_json(&dir.join("config.json"))?;
        let tensors = maq::io::load_safetensors(&dir.join("model.safetensors"), device)?;
        let varmap = VarMap::new();
        let vb = VarBuilder::from_tensors(tensors, DType::F32, device);
        Self::build(cfg.spec, cfg.queries, varmap, vb)
    }
}

fn spec() -> PolicySpec {
    PolicySpec {
        backbone: "my-backbone".into(),
        inputs: vec![Feature { name: "observation.state".into(), kind: FeatureKind::State, shape: vec![3] }],
        action_dim: 2,
        chunk_size: 4,
    }
}

#[test]
fn an_external_backbone_trains_saves_and_reloads() -> Result<(), Box<dyn std::error::Error>> {
    let dev = Device::Cpu;
    let state = Tensor::new(&[[1f32, 0., 0.], [0., 1., 0.], [0., 0., 1.], [1., 1., 0.]], &dev)?;
    let target = (state.sum_keepdim(1)?.unsqueeze(2)?.broadcast_as((4, 4, 2))? * 0.3)?.contiguous()?;
    let mixture = QueryConfig::Mixture(MixtureConfig::new(3, RouterConfig::TokenPreserving { num_tokens: 1, hidden_dim: None }));
    for queries in [QueryConfig::Fixed, mixture] {
        let policy: Box<dyn Policy> = Box::new(MyPolicy::new(spec(), queries.clone(), 0)?);
        let batch = Batch::new().with("observation.state", state.clone()).with("action", target.clone());
        let groups = policy.trainable_groups();
        let vars = groups[0].vars.clone();
        let mut opt = AdamW::new(vec![ParamGroup { name: "all".into(), lr: 1e-2, weight_decay: 0.0, vars }], AdamWConfig::default())?;
        let first = policy.forward(&batch, Mode::Train { step: 0, seed: 0 })?.total_loss()?.to_scalar::<f32>()?;
        for step in 0..200 {
            let loss = policy.forward(&batch, Mode::Train { step, seed: 0 })?.total_loss()?;
            opt.step(&loss.backward()?, 1.0)?;
        }
        let last = policy.forward(&batch, Mode::Train { step: 200, seed: 0 })?.total_loss()?.to_scalar::<f32>()?;
        assert!(last < first / 4.0, "{}: loss fell only from {first} to {last}", queries.kind());

        let eval = policy.forward(&Batch::new().with("observation.state", state.clone()), Mode::Eval)?;
        assert!(eval.losses.is_empty() && eval.total_loss().is_err(), "no targets, no loss");
        assert_eq!(eval.routing.is_some(), queries.kind() == "maq");

        let dir = tempfile::tempdir()?;
        policy.save(dir.path())?;
        let reloaded = MyPolicy::load(dir.path(), &dev)?;
        assert_eq!(reloaded.query_provider().kind(), queries.kind());
        let again = reloaded.forward(&Batch::new().with("observation.state", state.clone()), Mode::Eval)?;
        let d = (again.actions - eval.actions)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert!(d < 1e-6, "reloaded policy differs by {d}");
    }
    Ok(())
}
