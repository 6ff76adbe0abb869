//! # maq — Mixture of Action Queries
//!
//! Action-chunking robot policies decode a chunk of K actions from a query: ACT uses one learned K×D
//! embedding, decoder-only VLAs use K placeholder tokens. MAQ (the paper in `shared/seeds/maq-paper.txt`)
//! replaces it with a router-weighted mixture of N learned queries, `Q_t = Σ_i p_i Q_i`, which improves
//! precise manipulation and shows, chunk by chunk, which primitive skill the policy uses.
//!
//! This crate holds the contract every backbone adapter is written against:
//! - [`QueryProvider`] with [`FixedQueries`], [`PlaceholderQueries`] and [`MixtureOfActionQueries`];
//! - routers ([`router`]): latent pooling (Perceiver), token preserving and mean pooling;
//! - the temperature schedule and load-balancing loss;
//! - the [`Policy`] trait and the [`Backbone`] trait an adapter crate exports once (the command's registry);
//! - shared, differentiable model blocks in [`nn`], training utilities in [`train`], parameter audits and
//!   seeded initialization in [`params`], atomic file writes in [`io`], checkpoint checks (safetensors headers,
//!   expected shapes, finiteness) in [`weights`], seeded mutation fuzzing for the readers' tests in [`fuzzing`].

pub mod backbone;
pub mod balance;
pub mod device;
pub mod error;
pub mod fuzzing;
pub mod io;
pub mod nn;
pub mod normalize;
pub mod parallel;
pub mod params;
pub mod policy;
pub mod query;
pub mod router;
pub mod schedule;
pub mod train;
pub mod trainer;
pub mod weights;

pub use backbone::{
    preset_name, Backbone, BackboneOption, BackboneOptions, DatasetSummary, LoadRequest, LoraRequest, ModelRequest, OptionKind, Preset,
    QueryChoice, QueryDefaults, QueryKind, RouterKind, Runtime, TrainRequest, NO_OPTIONS,
};
pub use device::{device_from_name, ComputeDtype};
pub use error::{Error, Result};
pub use normalize::{NormMode, Normalizer};
pub use params::{Audit, AuditComponent, FinetuneMemory, ParamCount};
pub use policy::{
    check_finite, check_unit_images, input_as_f32, Batch, BatchSource, Feature, FeatureKind, Mode, Policy, PolicyOutput, PolicySpec,
    Prediction, TrainableGroup, TrainingRecipe, ACTION_IS_PAD_KEY, ACTION_KEY,
};
pub use query::{
    build_query_provider, FixedQueries, MixtureConfig, MixtureOfActionQueries, PlaceholderQueries, QueryConfig, QueryContext, QueryOutput,
    QueryProvider, Routing,
};
pub use router::{LatentPoolingRouter, MeanPoolingRouter, Router, RouterConfig, TokenPreservingRouter};
pub use schedule::{LrSchedule, TemperatureSchedule};
pub use weights::SafetensorsHeader;
