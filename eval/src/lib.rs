//! # maq-eval — running policies
//!
//! Chunk executors turn predicted action chunks into one action per control step; routing traces record
//! the gates of every chunk and measure how well the dominant query tracks the expert's stage; routing plots
//! draw them as PNG (gates over time, mean gate per task/stage and query). The built-in simulator, rollouts
//! and the policy server arrive with issue 4 and the server issue.

pub mod executor;
pub mod plot;
pub mod trace;

pub use executor::{ChunkExecutor, ExecutorError, OpenLoopExecutor, TemporalEnsembler};
pub use plot::{
    plot_gates_over_time, plot_query_usage, plot_routing, plot_task_gates_over_time, query_colour, query_usage, heat_colour, stage_colour, PlotError, QueryUsage, UsageRow,
};
pub use trace::{RoutingTrace, StageAgreement, TraceRow};
