//! # maq-eval — running policies
//!
//! Chunk executors turn predicted action chunks into one action per control step; routing traces record
//! the gates of every chunk and measure how well the dominant query tracks the expert's stage. The built-in
//! simulator, rollouts, plots and the policy server arrive with issue 4 and the server issue.

pub mod executor;
pub mod trace;

pub use executor::{ChunkExecutor, ExecutorError, OpenLoopExecutor, TemporalEnsembler};
pub use trace::{RoutingTrace, StageAgreement, TraceRow};
