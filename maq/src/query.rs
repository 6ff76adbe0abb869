//! The plugin contract: a `QueryProvider` gives the decoder its `(B, K, D)` chunk query for a context.
//!
//! `FixedQueries` is ACT's learned embedding, `PlaceholderQueries` the placeholder tokens of decoder-only
//! VLAs, and `MixtureOfActionQueries` the paper's MAQ: `Q_t = Σ_i softmax(g/τ)_i Q_i` (eq. 5–7, 10–11).

use candle_core::{DType, Device, Tensor};
use candle_nn::{Init, VarBuilder};
use serde::{Deserialize, Serialize};

use crate::backbone::QueryKind;
use crate::balance::load_balance_kl;
use crate::router::{build_router, Router, RouterConfig};
use crate::schedule::TemperatureSchedule;
use crate::{Error, Result};

/// What a provider may condition on: the modality tokens an adapter exposes, as named groups of
/// `(B, T_g, D)` tensors (e.g. `"vision"`, `"proprio"`, `"language"`, or ACT's `"encoder"` memory),
/// plus the training step (for the temperature schedule) and whether this is a training pass.
#[derive(Debug, Clone)]
pub struct QueryContext {
    groups: Vec<(String, Tensor)>,
    step: usize,
    train: bool,
}

impl QueryContext {
    /// A context for inference (temperature at the end of its schedule).
    pub fn inference() -> Self {
        Self { groups: Vec::new(), step: 0, train: false }
    }

    /// A context for the training pass at `step`.
    pub fn training(step: usize) -> Self {
        Self { groups: Vec::new(), step, train: true }
    }

    /// Adds a token group `(B, T, D)`; all groups must agree on `B` and `D`.
    pub fn with_group(mut self, name: impl Into<String>, tokens: Tensor) -> Result<Self> {
        let name = name.into();
        let dims = tokens.dims().to_vec();
        if dims.len() != 3 {
            return Err(Error::shape(format!("context group '{name}'"), "(B, T, D)", &dims));
        }
        if let Some((first, t)) = self.groups.first() {
            let (b, _, d) = t.dims3()?;
            if dims[0] != b || dims[2] != d {
                return Err(Error::Context(format!("group '{name}' has shape {dims:?}, but group '{first}' has batch {b} and width {d}")));
            }
        }
        if self.groups.iter().any(|(n, _)| *n == name) {
            return Err(Error::Context(format!("group '{name}' given twice")));
        }
        self.groups.push((name, tokens));
        Ok(self)
    }

    pub fn groups(&self) -> &[(String, Tensor)] {
        &self.groups
    }

    pub fn group(&self, name: &str) -> Result<&Tensor> {
        self.groups.iter().find(|(n, _)| n == name).map(|(_, t)| t).ok_or_else(|| {
            let have: Vec<&str> = self.groups.iter().map(|(n, _)| n.as_str()).collect();
            Error::Context(format!("no token group named '{name}' (have {have:?})"))
        })
    }

    pub fn step(&self) -> usize {
        self.step
    }

    pub fn is_training(&self) -> bool {
        self.train
    }

    /// Batch size, from the token groups.
    pub fn batch_size(&self) -> Result<usize> {
        match self.groups.first() {
            Some((_, t)) => Ok(t.dim(0)?),
            None => Err(Error::Context("the context has no token groups, so its batch size is unknown".into())),
        }
    }

    /// Width `D` of the tokens.
    pub fn width(&self) -> Result<usize> {
        match self.groups.first() {
            Some((_, t)) => Ok(t.dim(2)?),
            None => Err(Error::Context("the context has no token groups".into())),
        }
    }

    /// All groups concatenated along the token axis: `(B, ΣT_g, D)`.
    pub fn all_tokens(&self) -> Result<Tensor> {
        if self.groups.is_empty() {
            return Err(Error::Context("the context has no token groups".into()));
        }
        let parts: Vec<&Tensor> = self.groups.iter().map(|(_, t)| t).collect();
        Ok(Tensor::cat(&parts, 1)?)
    }
}

/// How a mixture routed one batch.
#[derive(Debug, Clone)]
pub struct Routing {
    /// Router logits `g`, `(B, N)`.
    pub logits: Tensor,
    /// Gates `p = softmax(g / τ)`, `(B, N)`; rows sum to one.
    pub gates: Tensor,
    /// The temperature τ used.
    pub temperature: f64,
}

/// What a provider returns for one context.
#[derive(Debug, Clone)]
pub struct QueryOutput {
    /// The chunk query `(B, K, D)`.
    pub queries: Tensor,
    /// Present when the provider routes.
    pub routing: Option<Routing>,
    /// The provider's auxiliary loss (already weighted), e.g. `λ_lb · KL(p̄ ‖ u)`; training passes only.
    pub aux_loss: Option<Tensor>,
}

/// "Give me the K×D query for this context." Adapters take a `Box<dyn QueryProvider>` and use its output
/// where their backbone used a fixed embedding or placeholder tokens.
pub trait QueryProvider: Send + Sync {
    /// Which kind of provider this is (`fixed`, `placeholder` or `maq` in reports).
    fn kind(&self) -> QueryKind;
    /// Number of query tokens K.
    fn query_tokens(&self) -> usize;
    /// Token width D.
    fn width(&self) -> usize;
    /// Number of mixed queries N (1 for providers that do not route).
    fn num_queries(&self) -> usize {
        1
    }
    /// The kind of router that mixes the queries (`None` for providers that do not route).
    fn router(&self) -> Option<crate::RouterKind> {
        None
    }
    /// The chunk query for this context.
    fn forward(&self, ctx: &QueryContext) -> Result<QueryOutput>;
}

/// ACT's query: one learned `(K, D)` embedding (`decoder_pos_embed.weight` in LeRobot), the same for
/// every context.
#[derive(Debug, Clone)]
pub struct FixedQueries {
    weight: Tensor,
}

impl FixedQueries {
    /// Reads `weight (K, D)` under `vb` (initialized N(0, 1) like `nn.Embedding`).
    pub fn new(k: usize, d: usize, vb: VarBuilder) -> Result<Self> {
        let weight = vb.get_with_hints((k, d), "weight", Init::Randn { mean: 0.0, stdev: 1.0 })?;
        Ok(Self { weight })
    }
}

impl QueryProvider for FixedQueries {
    fn kind(&self) -> QueryKind {
        QueryKind::Fixed
    }
    fn query_tokens(&self) -> usize {
        self.weight.dims()[0]
    }
    fn width(&self) -> usize {
        self.weight.dims()[1]
    }
    fn forward(&self, ctx: &QueryContext) -> Result<QueryOutput> {
        let b = ctx.batch_size()?;
        Ok(QueryOutput { queries: crate::nn::repeat_batch(&self.weight, b)?, routing: None, aux_loss: None })
    }
}

/// Placeholder tokens of decoder-only VLAs: K zero vectors (OpenVLA-OFT zeroes the action-token
/// embeddings) or one learned pad embedding repeated K times (CLIP-RT+'s pad token).
#[derive(Debug, Clone)]
pub struct PlaceholderQueries {
    k: usize,
    d: usize,
    pad: Option<Tensor>,
    dtype: DType,
    device: Device,
}

impl PlaceholderQueries {
    pub fn zeros(k: usize, d: usize, dtype: DType, device: &Device) -> Self {
        Self { k, d, pad: None, dtype, device: device.clone() }
    }

    /// A learned pad vector `weight (D)` under `vb`, repeated K times.
    pub fn learned_pad(k: usize, d: usize, vb: VarBuilder) -> Result<Self> {
        let pad = vb.get_with_hints(d, "weight", Init::Randn { mean: 0.0, stdev: 0.02 })?;
        Self::from_pad(k, pad)
    }

    /// Repeats an existing pad vector `(D)`, e.g. row 0 of a token embedding table.
    pub fn from_pad(k: usize, pad: Tensor) -> Result<Self> {
        let d = pad.dims1().map_err(|_| Error::shape("placeholder pad embedding", "(D)", pad.dims()))?;
        Ok(Self { k, d, dtype: pad.dtype(), device: pad.device().clone(), pad: Some(pad) })
    }
}

impl QueryProvider for PlaceholderQueries {
    fn kind(&self) -> QueryKind {
        QueryKind::Placeholder
    }
    fn query_tokens(&self) -> usize {
        self.k
    }
    fn width(&self) -> usize {
        self.d
    }
    fn forward(&self, ctx: &QueryContext) -> Result<QueryOutput> {
        let b = ctx.batch_size()?;
        let queries = match &self.pad {
            Some(pad) => crate::nn::repeat_batch(&crate::nn::repeat_batch(&pad.reshape(self.d)?, self.k)?, b)?,
            None => Tensor::zeros((b, self.k, self.d), self.dtype, &self.device)?,
        };
        Ok(QueryOutput { queries, routing: None, aux_loss: None })
    }
}

/// Settings of a Mixture of Action Queries.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MixtureConfig {
    /// N, the number of action queries (paper: 8 for ACT, 16 for CLIP-RT+, 10 for OpenVLA-OFT).
    pub num_queries: usize,
    pub router: RouterConfig,
    #[serde(default)]
    pub temperature: TemperatureSchedule,
    /// λ_lb of eq. 11.
    #[serde(default = "default_lb_weight")]
    pub load_balance_weight: f64,
    /// Standard deviation of the queries' normal initialization.
    #[serde(default = "default_query_init_std")]
    pub query_init_std: f64,
}

fn default_lb_weight() -> f64 {
    0.01
}

fn default_query_init_std() -> f64 {
    1.0
}

impl MixtureConfig {
    pub fn new(num_queries: usize, router: RouterConfig) -> Self {
        Self {
            num_queries,
            router,
            temperature: TemperatureSchedule::default(),
            load_balance_weight: default_lb_weight(),
            query_init_std: default_query_init_std(),
        }
    }

    pub fn validate(&self) -> Result<()> {
        if self.num_queries == 0 {
            return Err(Error::Config("a mixture needs at least one action query (num_queries = 0)".into()));
        }
        if !(self.load_balance_weight >= 0.0 && self.load_balance_weight.is_finite()) {
            return Err(Error::Config(format!("load_balance_weight must be >= 0, got {}", self.load_balance_weight)));
        }
        if !(self.query_init_std > 0.0) {
            return Err(Error::Config(format!("query_init_std must be > 0, got {}", self.query_init_std)));
        }
        self.temperature.validate()?;
        self.router.validate()
    }
}

/// MAQ: N learned queries `(N, K, D)` (key `queries`) mixed by a router (keys `router.*`).
pub struct MixtureOfActionQueries {
    queries: Tensor,
    router: Box<dyn Router>,
    router_kind: crate::RouterKind,
    temperature: TemperatureSchedule,
    load_balance_weight: f64,
}

impl MixtureOfActionQueries {
    pub fn new(cfg: &MixtureConfig, k: usize, d: usize, vb: VarBuilder) -> Result<Self> {
        cfg.validate()?;
        if k == 0 || d == 0 {
            return Err(Error::Config(format!("query shape must be non-empty, got K = {k}, D = {d}")));
        }
        let queries = vb.get_with_hints((cfg.num_queries, k, d), "queries", Init::Randn { mean: 0.0, stdev: cfg.query_init_std })?;
        let router = build_router(&cfg.router, d, cfg.num_queries, vb.pp("router"))?;
        let router_kind = cfg.router.kind();
        Ok(Self { queries, router, router_kind, temperature: cfg.temperature, load_balance_weight: cfg.load_balance_weight })
    }

    /// Mixes the queries with given gates `(B, N)`: `Σ_i p_i Q_i`, `(B, K, D)`.
    pub fn mix(&self, gates: &Tensor) -> Result<Tensor> {
        let (n, k, d) = self.queries.dims3()?;
        let (b, gn) = gates.dims2()?;
        if gn != n {
            return Err(Error::shape("gates", format!("(B, {n})"), gates.dims()));
        }
        let flat = self.queries.reshape((n, k * d))?;
        Ok(gates.to_dtype(flat.dtype())?.matmul(&flat)?.reshape((b, k, d))?)
    }

    pub fn temperature(&self) -> &TemperatureSchedule {
        &self.temperature
    }
}

impl QueryProvider for MixtureOfActionQueries {
    fn kind(&self) -> QueryKind {
        QueryKind::Maq
    }
    fn query_tokens(&self) -> usize {
        self.queries.dims()[1]
    }
    fn width(&self) -> usize {
        self.queries.dims()[2]
    }
    fn num_queries(&self) -> usize {
        self.queries.dims()[0]
    }
    fn router(&self) -> Option<crate::RouterKind> {
        Some(self.router_kind)
    }
    fn forward(&self, ctx: &QueryContext) -> Result<QueryOutput> {
        if ctx.width()? != self.width() {
            return Err(Error::Context(format!("context tokens have width {}, the queries have width {}", ctx.width()?, self.width())));
        }
        let logits = self.router.forward(ctx)?; // (B, N)
        let tau = if ctx.is_training() { self.temperature.at(ctx.step()) } else { self.temperature.inference() };
        // Gates in f32 whatever the model dtype: they are probabilities and feed the balance loss.
        let gates = crate::nn::softmax(&(logits.to_dtype(DType::F32)? / tau)?, 1)?;
        let queries = self.mix(&gates)?;
        let aux_loss = if ctx.is_training() && self.load_balance_weight > 0.0 {
            Some((load_balance_kl(&gates)? * self.load_balance_weight)?)
        } else {
            None
        };
        Ok(QueryOutput { queries, routing: Some(Routing { logits, gates, temperature: tau }), aux_loss })
    }
}

/// Which provider an adapter should build.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum QueryConfig {
    Fixed,
    Placeholder {
        /// One learned pad embedding repeated (CLIP-RT+) instead of zeros (OpenVLA-OFT).
        #[serde(default)]
        learned_pad: bool,
    },
    #[serde(rename = "maq")]
    Mixture(MixtureConfig),
}

impl QueryConfig {
    pub fn kind(&self) -> QueryKind {
        match self {
            QueryConfig::Fixed => QueryKind::Fixed,
            QueryConfig::Placeholder { .. } => QueryKind::Placeholder,
            QueryConfig::Mixture(_) => QueryKind::Maq,
        }
    }

    /// Anneals a mixture's router temperature over `steps` training steps (the whole run); other providers
    /// have no temperature.
    pub fn anneal_over(mut self, steps: usize) -> Self {
        if let QueryConfig::Mixture(m) = &mut self {
            m.temperature.steps = steps;
        }
        self
    }

    pub fn validate(&self) -> Result<()> {
        match self {
            QueryConfig::Mixture(m) => m.validate(),
            _ => Ok(()),
        }
    }
}

/// Builds the configured provider for a `(K, D)` query under `vb`.
pub fn build_query_provider(cfg: &QueryConfig, k: usize, d: usize, vb: VarBuilder) -> Result<Box<dyn QueryProvider>> {
    Ok(match cfg {
        QueryConfig::Fixed => Box::new(FixedQueries::new(k, d, vb)?),
        QueryConfig::Placeholder { learned_pad: false } => Box::new(PlaceholderQueries::zeros(k, d, vb.dtype(), vb.device())),
        QueryConfig::Placeholder { learned_pad: true } => Box::new(PlaceholderQueries::learned_pad(k, d, vb)?),
        QueryConfig::Mixture(m) => Box::new(MixtureOfActionQueries::new(m, k, d, vb)?),
    })
}
