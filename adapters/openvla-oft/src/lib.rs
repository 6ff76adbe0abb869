//! OpenVLA-OFT adapter for maq (Prismatic vision + bidirectional Llama-2 + OFT heads)
//!
//! Not built yet: this crate is an empty placeholder until issue 5 (OpenVLA-OFT adapter) lands. It exports nothing, so nothing
//! can mistake it for a working implementation.
