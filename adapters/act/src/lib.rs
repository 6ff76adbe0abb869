//! ACT (Action Chunking Transformer) adapter for maq, LeRobot checkpoint compatible
//!
//! Not built yet: this crate is an empty placeholder until issue 3 (ACT adapter) lands. It exports nothing, so nothing
//! can mistake it for a working implementation.
