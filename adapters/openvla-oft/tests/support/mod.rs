//! Helpers shared by the OpenVLA-OFT integration tests.
#![allow(dead_code)]

use std::collections::{BTreeMap, HashMap};

use maq::Normalizer;
use maq_openvla_oft::{OftConfig, OftPolicy};

/// A normalizer that leaves every feature as it is.
pub fn identity(cfg: &OftConfig) -> Normalizer {
    Normalizer::new(1e-8, BTreeMap::new(), &OftPolicy::features(cfg), &HashMap::new()).unwrap()
}

/// The tiny preset with MAQ (N = 4) in place of the zero placeholders.
pub fn maq_tiny() -> OftConfig {
    let mut cfg = OftConfig::tiny();
    cfg.queries = cfg.mixture_of_action_queries(4);
    cfg
}
