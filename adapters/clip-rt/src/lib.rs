//! CLIP-RT+ adapter for maq (OpenCLIP towers + non-causal action decoder)
//!
//! Not built yet: this crate is an empty placeholder until the CLIP-RT+ issue lands. It exports nothing, so nothing
//! can mistake it for a working implementation.
