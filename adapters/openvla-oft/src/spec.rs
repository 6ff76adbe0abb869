//! The features an OpenVLA-OFT config implies: what a policy reads and predicts, and what its normalizer
//! covers. A leaf beside [`crate::names`], so that a checkpoint's statistics build their normalizer without
//! importing the policy.

use maq::{Feature, FeatureKind, PolicySpec};

use crate::config::OftConfig;
use crate::names::{ACTION_KEY, STATE_KEY};

/// The inputs and output a config implies, in LeRobot's vocabulary.
pub(crate) fn spec_of(cfg: &OftConfig) -> PolicySpec {
    let s = cfg.dino.image_size;
    let mut inputs: Vec<Feature> =
        cfg.cameras.iter().map(|c| Feature { name: c.clone(), kind: FeatureKind::Visual, shape: vec![3, s, s] }).collect();
    if let Some(p) = cfg.proprio_dim {
        inputs.push(Feature { name: STATE_KEY.into(), kind: FeatureKind::State, shape: vec![p] });
    }
    inputs.push(Feature { name: "task".into(), kind: FeatureKind::Language, shape: vec![] });
    PolicySpec { backbone: "openvla-oft".into(), inputs, action_dim: cfg.action_dim, chunk_size: cfg.chunk_size }
}

/// The features a policy of `cfg` normalizes, for building its [`maq::Normalizer`].
pub(crate) fn features(cfg: &OftConfig) -> Vec<Feature> {
    let mut f = spec_of(cfg).inputs;
    f.push(Feature { name: ACTION_KEY.into(), kind: FeatureKind::Action, shape: vec![cfg.action_dim] });
    f
}
