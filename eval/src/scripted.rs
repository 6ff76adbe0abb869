//! A policy whose chunk is a function of the batch: a scripted baseline, and the stand-in policy of the
//! server's and the rollouts' tests and benchmarks (it has no weights to train or save).

use candle_core::{DType, Device, Tensor};
use maq::{Batch, Feature, Mode, PlaceholderQueries, Policy, PolicyOutput, PolicySpec, QueryProvider, Routing, TrainableGroup};

/// The chunk `(B, K, A)` and, for a routed policy, the gates `(B, N)` of a batch.
pub type ScriptOutput = maq::Result<(Tensor, Option<Tensor>)>;

pub struct FnPolicy<F> {
    spec: PolicySpec,
    /// Stands in for a provider: a scripted policy has no learned queries.
    queries: PlaceholderQueries,
    script: F,
}

impl<F: Fn(&Batch) -> ScriptOutput + Send + Sync> FnPolicy<F> {
    /// A policy reading `inputs` and predicting `chunk_size × action_dim` chunks with `script`.
    pub fn new(inputs: Vec<Feature>, chunk_size: usize, action_dim: usize, script: F) -> Self {
        Self {
            spec: PolicySpec { backbone: "scripted".into(), inputs, action_dim, chunk_size },
            queries: PlaceholderQueries::zeros(chunk_size, 1, DType::F32, &Device::Cpu),
            script,
        }
    }
}

impl<F: Fn(&Batch) -> ScriptOutput + Send + Sync> Policy for FnPolicy<F> {
    fn spec(&self) -> &PolicySpec {
        &self.spec
    }

    fn query_provider(&self) -> &dyn QueryProvider {
        &self.queries
    }

    /// A script runs where its batch is, the host.
    fn device(&self) -> &Device {
        &Device::Cpu
    }

    fn forward(&self, batch: &Batch, _mode: Mode) -> maq::Result<PolicyOutput> {
        let (actions, gates) = (self.script)(batch)?;
        let routing = gates.map(|g| Routing { logits: g.clone(), gates: g, temperature: 1.0 });
        Ok(PolicyOutput { actions, routing, losses: Vec::new() })
    }

    /// The script predicts in the robot's action space.
    fn unnormalize_actions(&self, actions: &Tensor) -> maq::Result<Tensor> {
        Ok(actions.clone())
    }

    fn trainable_groups(&self) -> Vec<TrainableGroup> {
        Vec::new()
    }

    fn save(&self, _dir: &std::path::Path) -> maq::Result<()> {
        Err(maq::Error::Config("a scripted policy has no weights to save".into()))
    }
}
