//! # maq-eval — running policies
//!
//! Chunk executors turn predicted action chunks into one action per control step. The built-in
//! simulator, rollouts, routing traces and the policy server arrive with issue 4 and the server issue.

pub mod executor;

pub use executor::{ChunkExecutor, ExecutorError, OpenLoopExecutor, TemporalEnsembler};
