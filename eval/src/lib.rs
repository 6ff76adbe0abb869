//! # maq-eval — running policies
//!
//! The built-in bimanual simulator with scripted experts ([`sim`]), expert demonstrations as datasets
//! ([`demos`]), batched rollouts with success intervals and routing on labelled expert episodes
//! ([`rollout`]), chunk executors (open loop, temporal ensembling), routing traces that measure how well
//! the dominant query tracks the expert's stage, and routing plots as PNG ([`plot`]: gates over time,
//! mean gate per task/stage and query), training curves from a run's metrics.csv ([`curves`]), and the policy
//! server speaking openpi's websocket protocol ([`server`]).

pub mod curves;
pub mod demos;
pub mod executor;
pub mod plot;
pub mod rollout;
pub mod scripted;
pub mod server;
pub mod sim;
pub mod trace;

pub use curves::{plot_training_curves, CurveError, CurveSummary, TrainingCurve};
pub use executor::{ChunkExecutor, ExecutorError, OpenLoopExecutor, TemporalEnsembler};
pub use plot::{
    heat_colour, plot_gates_over_time, plot_query_usage, plot_routing, plot_task_gates_over_time, query_colour, query_usage, stage_colour,
    PlotError, QueryUsage, UsageRow,
};
pub use rollout::{EpisodeOutcome, Execution, RolloutConfig, TaskReport};
pub use scripted::FnPolicy;
pub use server::{CameraMap, PolicyServer, ServeStats, ServerConfig, ServerError, ShutdownHandle};
pub use trace::{RoutingTrace, StageAgreement, TraceRow};

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("simulator: {0}")]
    Sim(String),
    #[error(transparent)]
    Executor(#[from] ExecutorError),
    #[error(transparent)]
    Data(#[from] maq_data::Error),
    #[error(transparent)]
    Maq(#[from] maq::Error),
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error("policy: {0}")]
    Policy(String),
}

pub type Result<T> = std::result::Result<T, Error>;
