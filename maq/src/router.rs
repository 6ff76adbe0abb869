//! Routers: context → N logits (paper §3.3).
//!
//! - [`LatentPoolingRouter`] (Perceiver style, eq. 8–9; used for ACT): L learned latents attend to
//!   themselves, then cross-attend to all context tokens; a projection to D' < D, flatten, MLP → N.
//! - [`TokenPreservingRouter`] (CLIP-RT+): flatten the few context tokens → linear (or MLP) → N.
//! - [`MeanPoolingRouter`] (OpenVLA-OFT): mean within configured pools of groups, concat → linear → N.

use candle_core::{DType, Module, Tensor};
use candle_nn::{Init, VarBuilder};
use serde::{Deserialize, Serialize};

use crate::nn::{linear, FixedQueryAttention, LayerNorm, Linear, MultiheadAttention};
use crate::params::EpochCache;
use crate::query::QueryContext;
use crate::{Error, Result};

/// Maps a query context to router logits `(B, N)`.
pub trait Router: Send + Sync {
    fn forward(&self, ctx: &QueryContext) -> Result<Tensor>;
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum RouterConfig {
    LatentPooling {
        /// L, the number of learned latent tokens.
        num_latents: usize,
        /// Heads of the latent self- and cross-attention (must divide D).
        num_heads: usize,
        /// D' < D, the width each latent is projected to before flattening.
        proj_dim: usize,
        /// Hidden width of the MLP on the flattened `L·D'` summary.
        hidden_dim: usize,
    },
    TokenPreserving {
        /// The number of context tokens T the router flattens (`T·D` inputs).
        num_tokens: usize,
        /// Optional hidden layer; `None` is a single linear map (as the paper's CLIP-RT+).
        #[serde(default)]
        hidden_dim: Option<usize>,
    },
    MeanPooling {
        /// Each pool is a list of context group names whose tokens are averaged into one token,
        /// e.g. `[["vision", "proprio"], ["language"]]` for OpenVLA-OFT.
        pools: Vec<Vec<String>>,
        #[serde(default)]
        hidden_dim: Option<usize>,
    },
}

impl RouterConfig {
    /// The latent pooling router for width `d` with MAQ-ACT defaults: 4 latents, D' = d/8 (64 at ACT's
    /// d = 512), an MLP of 256, and 8 heads (fewer when 8 does not divide d).
    pub fn latent_pooling_for_width(d: usize) -> Self {
        let num_heads = [8, 4, 2, 1].into_iter().find(|h| d.is_multiple_of(*h)).unwrap_or(1);
        RouterConfig::LatentPooling { num_latents: 4, num_heads, proj_dim: (d / 8).clamp(1, 64), hidden_dim: 256 }
    }

    /// Which kind of router this is (`latent`, `token` or `mean` on the command line).
    pub fn kind(&self) -> crate::RouterKind {
        match self {
            RouterConfig::LatentPooling { .. } => crate::RouterKind::Latent,
            RouterConfig::TokenPreserving { .. } => crate::RouterKind::Token,
            RouterConfig::MeanPooling { .. } => crate::RouterKind::Mean,
        }
    }

    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::Config(m));
        match self {
            RouterConfig::LatentPooling { num_latents, num_heads, proj_dim, hidden_dim } => {
                if *num_latents == 0 || *num_heads == 0 || *proj_dim == 0 || *hidden_dim == 0 {
                    return bad(format!(
                        "latent pooling router needs positive num_latents ({num_latents}), num_heads ({num_heads}), proj_dim ({proj_dim}) and hidden_dim ({hidden_dim})"
                    ));
                }
            }
            RouterConfig::TokenPreserving { num_tokens, hidden_dim } => {
                if *num_tokens == 0 || *hidden_dim == Some(0) {
                    return bad(format!("token preserving router needs num_tokens > 0 (got {num_tokens}) and a non-zero hidden_dim"));
                }
            }
            RouterConfig::MeanPooling { pools, hidden_dim } => {
                if pools.is_empty() || pools.iter().any(|p| p.is_empty()) {
                    return bad("mean pooling router needs at least one pool, each naming at least one context group".into());
                }
                if *hidden_dim == Some(0) {
                    return bad("mean pooling router hidden_dim must be non-zero".into());
                }
            }
        }
        Ok(())
    }
}

/// Builds the configured router for context width `d` and `n` queries under `vb`.
pub fn build_router(cfg: &RouterConfig, d: usize, n: usize, vb: VarBuilder) -> Result<Box<dyn Router>> {
    cfg.validate()?;
    Ok(match cfg {
        RouterConfig::LatentPooling { num_latents, num_heads, proj_dim, hidden_dim } => {
            Box::new(LatentPoolingRouter::new(d, n, *num_latents, *num_heads, *proj_dim, *hidden_dim, vb)?)
        }
        RouterConfig::TokenPreserving { num_tokens, hidden_dim } => {
            Box::new(TokenPreservingRouter::new(d, n, *num_tokens, *hidden_dim, vb)?)
        }
        RouterConfig::MeanPooling { pools, hidden_dim } => Box::new(MeanPoolingRouter::new(d, n, pools.clone(), *hidden_dim, vb)?),
    })
}

/// The logit head shared by all routers: `fc` when linear, `fc1 → GELU → fc2` with a hidden layer.
struct LogitHead {
    layers: Vec<Linear>,
}

impl LogitHead {
    fn new(input: usize, hidden: Option<usize>, n: usize, vb: VarBuilder) -> Result<Self> {
        let layers = match hidden {
            None => vec![linear(input, n, vb.pp("fc"))?],
            Some(h) => vec![linear(input, h, vb.pp("fc1"))?, linear(h, n, vb.pp("fc2"))?],
        };
        Ok(Self { layers })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut x = self.layers[0].forward(x)?;
        for layer in &self.layers[1..] {
            x = layer.forward(&x.gelu_erf()?)?;
        }
        Ok(x)
    }
}

/// Perceiver-style latent pooling (eq. 8–9), with pre-norm residual attention for stable training:
/// `R' = R + SelfAttn(LN(R))`, `Ũ = R' + CrossAttn(q = LN(R'), k = v = LN(X))`, `U = proj(Ũ) ∈ R^{L×D'}`,
/// logits = MLP(flatten(U)). Keys: `latents`, `self_norm`, `self_attn`, `query_norm`, `context_norm`,
/// `cross_attn`, `proj`, `head.{fc1,fc2}`.
pub struct LatentPoolingRouter {
    latents: Tensor,
    self_norm: LayerNorm,
    self_attn: MultiheadAttention,
    query_norm: LayerNorm,
    context_norm: LayerNorm,
    cross_attn: MultiheadAttention,
    proj: Linear,
    head: LogitHead,
    num_latents: usize,
    proj_dim: usize,
    /// The router's inference pass folded from the parameters, by dtype, kept while no parameter has changed
    /// in place. For fixed parameters all but the context's norm, the cross-attention's scores and pooling,
    /// and the logit head is constant (the latents and their self-attention, the queries, the value, output
    /// and `proj` maps), so an inference pass makes three products with the context, then the head. At
    /// ACT's small geometry that took the query provider from 0.17 to 0.12 ms (medians of six runs of
    /// `bench_act small infer both 300 1` alternated with keeping only the attended latents, which had
    /// saved 0.06 ms). Training passes compute it all (they need the gradient).
    inference_fold: EpochCache<DType, FixedQueryAttention>,
}

impl LatentPoolingRouter {
    pub fn new(
        d: usize,
        n: usize,
        num_latents: usize,
        num_heads: usize,
        proj_dim: usize,
        hidden_dim: usize,
        vb: VarBuilder,
    ) -> Result<Self> {
        if proj_dim >= d {
            return Err(Error::Config(format!("latent pooling router: proj_dim D' = {proj_dim} must be below the width D = {d}")));
        }
        if !d.is_multiple_of(num_heads) {
            return Err(Error::Config(format!("latent pooling router: width {d} is not divisible by {num_heads} heads")));
        }
        Ok(Self {
            latents: vb.get_with_hints((num_latents, d), "latents", Init::Randn { mean: 0.0, stdev: 0.02 })?,
            self_norm: LayerNorm::new(d, 1e-5, vb.pp("self_norm"))?,
            self_attn: MultiheadAttention::new(d, num_heads, 0.0, vb.pp("self_attn"))?,
            query_norm: LayerNorm::new(d, 1e-5, vb.pp("query_norm"))?,
            context_norm: LayerNorm::new(d, 1e-5, vb.pp("context_norm"))?,
            cross_attn: MultiheadAttention::new(d, num_heads, 0.0, vb.pp("cross_attn"))?,
            proj: linear(d, proj_dim, vb.pp("proj"))?,
            head: LogitHead::new(num_latents * proj_dim, Some(hidden_dim), n, vb.pp("head"))?,
            num_latents,
            proj_dim,
            inference_fold: EpochCache::default(),
        })
    }

    /// `R' = R + SelfAttn(LN(R))` for the latents `R`, `(1, L, D)` in `dtype`.
    fn attend_latents(&self, dtype: DType) -> Result<Tensor> {
        let r = self.latents.unsqueeze(0)?.to_dtype(dtype)?;
        let rn = self.self_norm.forward(&r)?;
        // Router attention has no dropout.
        Ok((&r + self.self_attn.forward(&rn, &rn, &rn, None, None)?)?)
    }

    /// The cross-attention and `proj` for an inference pass, `xn ↦ proj(R' + CrossAttn(LN(R'), xn, xn))`
    /// folded: kept while no parameter has changed in place.
    fn inference_fold(&self, dtype: DType) -> Result<FixedQueryAttention> {
        self.inference_fold.get_or_insert_with(dtype, || -> Result<_> {
            let r = self.attend_latents(dtype)?.squeeze(0)?; // (L, D)
            let q = self.query_norm.forward(&r)?;
            // proj(R' + a) = proj(a) + R' W_pᵀ: the residual's image is one more constant.
            Ok(self.cross_attn.fold_fixed_queries(&q, Some(&self.proj))?.offset(&r.matmul(&self.proj.weight().t()?)?)?)
        })
    }
}

impl Router for LatentPoolingRouter {
    fn forward(&self, ctx: &QueryContext) -> Result<Tensor> {
        let x = ctx.all_tokens()?; // (B, T, D)
        let (b, _, _) = x.dims3()?;
        let xn = self.context_norm.forward(&x)?;
        let u = if ctx.is_training() {
            // The latents do not depend on the input: their self-attention runs once per pass, then broadcasts.
            let r = crate::nn::repeat_batch(&self.attend_latents(x.dtype())?.squeeze(0)?, b)?; // (B, L, D)
            let q = self.query_norm.forward(&r)?;
            self.proj.forward(&(&r + self.cross_attn.forward(&q, &xn, &xn, None, None)?)?)?
        } else {
            self.inference_fold(x.dtype())?.forward(&xn)?
        }; // (B, L, D')
        self.head.forward(&u.reshape((b, self.num_latents * self.proj_dim))?) // (B, N)
    }
}

/// Flattens all context tokens `(B, T, D)` to `(B, T·D)` and maps them to logits. Keys: `head.*`.
pub struct TokenPreservingRouter {
    num_tokens: usize,
    head: LogitHead,
}

impl TokenPreservingRouter {
    pub fn new(d: usize, n: usize, num_tokens: usize, hidden: Option<usize>, vb: VarBuilder) -> Result<Self> {
        Ok(Self { num_tokens, head: LogitHead::new(num_tokens * d, hidden, n, vb.pp("head"))? })
    }
}

impl Router for TokenPreservingRouter {
    fn forward(&self, ctx: &QueryContext) -> Result<Tensor> {
        let x = ctx.all_tokens()?;
        let (b, t, d) = x.dims3()?;
        if t != self.num_tokens {
            return Err(Error::Context(format!("token preserving router was built for {} context tokens, got {t}", self.num_tokens)));
        }
        self.head.forward(&x.reshape((b, t * d))?)
    }
}

/// Averages the tokens of each pool of groups into one token, concatenates the pooled tokens and maps them
/// to logits. Keys: `head.*`.
pub struct MeanPoolingRouter {
    pools: Vec<Vec<String>>,
    head: LogitHead,
}

impl MeanPoolingRouter {
    pub fn new(d: usize, n: usize, pools: Vec<Vec<String>>, hidden: Option<usize>, vb: VarBuilder) -> Result<Self> {
        let head = LogitHead::new(pools.len() * d, hidden, n, vb.pp("head"))?;
        Ok(Self { pools, head })
    }
}

impl Router for MeanPoolingRouter {
    fn forward(&self, ctx: &QueryContext) -> Result<Tensor> {
        let pooled = self
            .pools
            .iter()
            .map(|pool| {
                let parts = pool.iter().map(|name| ctx.group(name)).collect::<Result<Vec<_>>>()?;
                Ok(Tensor::cat(&parts, 1)?.mean(1)?) // (B, D)
            })
            .collect::<Result<Vec<_>>>()?;
        self.head.forward(&Tensor::cat(&pooled, 1)?) // (B, P·D) → (B, N)
    }
}
