//! # maq-eval — running policies
//!
//! The built-in bimanual simulator with scripted experts ([`sim`]), expert demonstrations as datasets
//! ([`demos`]), batched rollouts with success intervals and routing on labelled expert episodes
//! ([`rollout`]), chunk executors (open loop, temporal ensembling) and routing traces that measure how
//! well the dominant query tracks the expert's stage.

pub mod demos;
pub mod executor;
pub mod rollout;
pub mod sim;
pub mod trace;

pub use executor::{ChunkExecutor, ExecutorError, OpenLoopExecutor, TemporalEnsembler};
pub use rollout::{ChunkPolicy, EpisodeOutcome, Execution, RolloutConfig, TaskReport};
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
