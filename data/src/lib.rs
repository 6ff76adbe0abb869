//! Episodes and datasets for maq (MCAP, LeRobot v3), stats and chunk sampling
//!
//! Not built yet: this crate is an empty placeholder until issue 4 (datasets and simulator) lands. It exports nothing, so nothing
//! can mistake it for a working implementation.
