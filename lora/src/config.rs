//! LoRA settings and target selection by module path (PEFT semantics).

use regex::Regex;
use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// How `A` is initialized (`B` always starts at zero).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum LoraInit {
    /// PEFT's `init_lora_weights="gaussian"`: `A ~ N(0, 1/r)`.
    #[default]
    Gaussian,
    /// PEFT's default (`True`): Kaiming-uniform with `a = √5`, i.e. `A ~ U(±1/√in)`.
    Kaiming,
}

/// Which linear layers get an adapter.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TargetModules {
    /// Every linear layer the model builds through a [`crate::LoraBuilder`] (PEFT's `"all-linear"`),
    /// minus [`LoraConfig::exclude`].
    AllLinear,
    /// A module matches when its path equals a name or ends with `.name` (PEFT's list form).
    Names(Vec<String>),
    /// A module matches when the regex matches its whole path (PEFT's string form).
    Regex(String),
}

impl TargetModules {
    pub fn matches(&self, path: &str) -> Result<bool> {
        Ok(match self {
            TargetModules::AllLinear => true,
            TargetModules::Names(names) => names.iter().any(|n| path_matches_name(path, n)),
            TargetModules::Regex(pattern) => full_match(pattern, path)?,
        })
    }
}

fn path_matches_name(path: &str, name: &str) -> bool {
    path == name || path.ends_with(&format!(".{name}"))
}

fn full_match(pattern: &str, path: &str) -> Result<bool> {
    let re =
        Regex::new(&format!("^(?:{pattern})$")).map_err(|e| Error::Config(format!("target_modules regex '{pattern}' is invalid: {e}")))?;
    Ok(re.is_match(path))
}

/// LoRA hyper-parameters (OpenVLA-OFT: r = 32, α = 16, dropout 0, all-linear, gaussian).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LoraConfig {
    pub r: usize,
    pub alpha: f64,
    pub dropout: f32,
    pub init: LoraInit,
    pub targets: TargetModules,
    /// Module names (suffix match) that never get an adapter, e.g. `lm_head`.
    #[serde(default)]
    pub exclude: Vec<String>,
    /// rsLoRA scaling `α/√r` instead of `α/r`.
    #[serde(default)]
    pub use_rslora: bool,
}

impl LoraConfig {
    pub fn new(r: usize, alpha: f64, targets: TargetModules) -> Self {
        Self { r, alpha, dropout: 0.0, init: LoraInit::Gaussian, targets, exclude: Vec::new(), use_rslora: false }
    }

    pub fn validate(&self) -> Result<()> {
        if self.r == 0 {
            return Err(Error::Config("rank r must be at least 1".into()));
        }
        if !(self.alpha.is_finite() && self.alpha > 0.0) {
            return Err(Error::Config(format!("lora_alpha must be positive, got {}", self.alpha)));
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return Err(Error::Config(format!("lora_dropout must be in [0, 1), got {}", self.dropout)));
        }
        if let TargetModules::Regex(p) = &self.targets {
            full_match(p, "")?;
        }
        if let TargetModules::Names(n) = &self.targets {
            if n.is_empty() {
                return Err(Error::Config("target_modules is an empty list".into()));
            }
        }
        Ok(())
    }

    /// The factor on `B A`: `α/r` (or `α/√r` with rsLoRA).
    pub fn scale(&self) -> f64 {
        if self.use_rslora {
            self.alpha / (self.r as f64).sqrt()
        } else {
            self.alpha / self.r as f64
        }
    }

    /// Whether the linear layer at `path` gets an adapter.
    pub fn targets_path(&self, path: &str) -> Result<bool> {
        if self.exclude.iter().any(|n| path_matches_name(path, n)) {
            return Ok(false);
        }
        self.targets.matches(path)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn target_selection_follows_peft() -> Result<()> {
        let names = LoraConfig::new(4, 8.0, TargetModules::Names(vec!["q_proj".into(), "fc1".into()]));
        assert!(names.targets_path("language_model.model.layers.0.self_attn.q_proj")?);
        assert!(names.targets_path("fc1")?);
        assert!(!names.targets_path("language_model.model.layers.0.self_attn.xq_proj")?, "whole segments only");
        let mut all = LoraConfig::new(4, 8.0, TargetModules::AllLinear);
        all.exclude = vec!["lm_head".into()];
        assert!(all.targets_path("projector.fc3")?);
        assert!(!all.targets_path("language_model.lm_head")?);
        let re = LoraConfig::new(4, 8.0, TargetModules::Regex(r".*\.layers\.\d+\.mlp\.(up|down)_proj".into()));
        assert!(re.targets_path("model.layers.3.mlp.up_proj")?);
        assert!(!re.targets_path("model.layers.3.mlp.gate_proj")?);
        assert!(!re.targets_path("x.model.layers.3.mlp.up_proj.extra")?, "the regex must match the whole path");
        Ok(())
    }

    #[test]
    fn bad_configs_are_rejected() {
        assert!(LoraConfig::new(0, 8.0, TargetModules::AllLinear).validate().is_err());
        assert!(LoraConfig::new(4, -1.0, TargetModules::AllLinear).validate().is_err());
        assert!(LoraConfig::new(4, 8.0, TargetModules::Regex("(".into())).validate().is_err());
        assert!(LoraConfig::new(4, 8.0, TargetModules::Names(vec![])).validate().is_err());
        assert_eq!(LoraConfig::new(32, 16.0, TargetModules::AllLinear).scale(), 0.5);
    }
}
