//! The README's "Add a backbone" example, complete: the out-of-tree backbone in examples/custom_backbone
//! (its very source, so the two cannot drift apart) implements `Policy` and `Backbone` with an injected
//! `QueryProvider`; built for a dataset it trains with fixed and MAQ queries, saves and reloads through
//! its `Backbone`. (examples/custom_backbone/tests/cli.rs runs it through the whole command.)

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};
use maq::train::{AdamW, AdamWConfig, ParamGroup};
use maq::{
    Backbone, Batch, DatasetSummary, Feature, FeatureKind, LoadRequest, Mode, QueryChoice, QueryKind, Runtime, TrainRequest, NO_OPTIONS,
};

#[path = "../../examples/custom_backbone/src/lib.rs"]
mod custom_backbone;

fn features() -> Vec<Feature> {
    vec![
        Feature { name: "observation.state".into(), kind: FeatureKind::State, shape: vec![3] },
        Feature { name: "action".into(), kind: FeatureKind::Action, shape: vec![2] },
    ]
}

fn stats() -> HashMap<String, Tensor> {
    let dev = Device::Cpu;
    [("observation.state", 3), ("action", 2)]
        .into_iter()
        .flat_map(|(n, d)| {
            [
                (format!("{n}.mean"), Tensor::zeros(d, DType::F32, &dev).unwrap()),
                (format!("{n}.std"), Tensor::ones(d, DType::F32, &dev).unwrap()),
            ]
        })
        .collect()
}

#[test]
fn an_external_backbone_trains_saves_and_reloads() -> Result<(), Box<dyn std::error::Error>> {
    let dev = Device::Cpu;
    let state = Tensor::new(&[[1f32, 0., 0.], [0., 1., 0.], [0., 0., 1.], [1., 1., 0.]], &dev)?;
    let target = (state.sum_keepdim(1)?.unsqueeze(2)?.broadcast_as((4, 10, 2))? * 0.3)?.contiguous()?;
    let (features, stats, runtime) = (features(), stats(), Runtime::cpu());
    for kind in [QueryKind::Fixed, QueryKind::Maq] {
        let model = maq::ModelRequest { queries: QueryChoice { kind: Some(kind), ..Default::default() }, ..Default::default() };
        let request = TrainRequest {
            model,
            dataset: DatasetSummary { name: "in memory", features: &features, stats: &stats },
            init: None,
            lora: None,
            steps: Some(200),
            seed: 0,
            runtime: &runtime,
        };
        let policy = custom_backbone::TinyMlp.build(&request)?;
        let batch = Batch::new().with("observation.state", state.clone()).with("action", target.clone());
        let vars = policy.trainable_groups().into_iter().flat_map(|g| g.vars).collect();
        let mut opt = AdamW::new(vec![ParamGroup { name: "all".into(), lr: 1e-2, weight_decay: 0.0, vars }], AdamWConfig::default())?;
        let first = policy.forward(&batch, Mode::Train { step: 0, seed: 0 })?.total_loss()?.to_scalar::<f32>()?;
        for step in 0..200 {
            let loss = policy.forward(&batch, Mode::Train { step, seed: 0 })?.total_loss()?;
            opt.step(&loss.backward()?, 1.0)?;
        }
        let last = policy.forward(&batch, Mode::Train { step: 200, seed: 0 })?.total_loss()?.to_scalar::<f32>()?;
        assert!(last < first / 4.0, "{kind}: loss fell only from {first} to {last}");

        let observation = Batch::new().with("observation.state", state.clone());
        let eval = policy.forward(&observation, Mode::Eval)?;
        assert!(eval.losses.is_empty() && eval.total_loss().is_err(), "no targets, no loss");
        assert_eq!(eval.routing.is_some(), kind == QueryKind::Maq);

        let dir = tempfile::tempdir()?;
        policy.save(dir.path())?;
        let reloaded = custom_backbone::TinyMlp.load(dir.path(), &LoadRequest { runtime: &runtime, options: &NO_OPTIONS })?;
        assert_eq!(reloaded.query_provider().kind(), kind);
        let (a, b) = (policy.predict(&observation)?.actions, reloaded.predict(&observation)?.actions);
        let d = (a - b)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert!(d < 1e-6, "reloaded policy differs by {d}");
    }
    Ok(())
}
