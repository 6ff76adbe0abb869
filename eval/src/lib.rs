//! Evaluation for maq: built-in simulator, rollouts, routing traces and plots, policy server
//!
//! Not built yet: this crate is an empty placeholder until issue 4 (evaluation) lands. It exports nothing, so nothing
//! can mistake it for a working implementation.
