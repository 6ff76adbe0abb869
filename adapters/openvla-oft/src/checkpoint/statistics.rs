//! The dataset statistics of a checkpoint (`dataset_statistics.json`, else `config.json`'s `norm_stats`):
//! the action and proprio bounds OpenVLA-OFT normalizes with, and the [`maq::Normalizer`] they make.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use candle_core::{Device, Tensor};
use serde_json::Value;

use super::files::{file_error, read_json, CONFIG_FILE, STATISTICS_FILE};
use crate::config::OftConfig;
use crate::names::{ACTION_KEY, STATE_KEY};
use crate::Result;

/// OpenVLA-OFT's `ACTION_PROPRIO_NORMALIZATION_TYPE`: `x_norm = 2 (x − low) / (high − low + 1e-8) − 1` with
/// `(low, high)` the q01/q99 (`BOUNDS_Q99`: LIBERO, Bridge) or the min/max (`BOUNDS`: ALOHA).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BoundsNormalization {
    Quantiles,
    MinMax,
}

impl BoundsNormalization {
    /// The platform default of `constants.py` for an action width.
    pub fn for_action_dim(action_dim: usize) -> Self {
        if action_dim == 14 {
            BoundsNormalization::MinMax
        } else {
            BoundsNormalization::Quantiles
        }
    }

    /// The statistics' names in `dataset_statistics.json` (and in [`maq::Normalizer`]).
    fn stat_names(self) -> (&'static str, &'static str) {
        match self {
            BoundsNormalization::Quantiles => ("q01", "q99"),
            BoundsNormalization::MinMax => ("min", "max"),
        }
    }

    fn norm_mode(self) -> maq::NormMode {
        match self {
            BoundsNormalization::Quantiles => maq::NormMode::Quantiles,
            BoundsNormalization::MinMax => maq::NormMode::MinMax,
        }
    }
}

/// The bounds of one feature (see [`BoundsNormalization`]), applied where `mask` is set; the other dims
/// (the gripper) pass unchanged.
#[derive(Debug, Clone, PartialEq)]
pub struct BoundsStats {
    pub low: Vec<f32>,
    pub high: Vec<f32>,
    pub mask: Vec<bool>,
}

/// The statistics of the dataset chosen by `unnorm_key`.
#[derive(Debug, Clone)]
pub struct DatasetStatistics {
    pub unnorm_key: String,
    pub normalization: BoundsNormalization,
    pub action: BoundsStats,
    pub proprio: Option<BoundsStats>,
}

impl DatasetStatistics {
    /// A [`maq::Normalizer`] with OpenVLA-OFT's bounds (LeRobot's `QUANTILES` or `MIN_MAX`) for the action
    /// and the state. Unmasked dims (the gripper) get the bounds (−1, 1), on which the formula is the identity,
    /// as OpenVLA-OFT leaves them; OFT's `+ 1e-8` on the range is below f32 resolution for real ranges.
    pub fn normalizer(&self, cfg: &OftConfig, device: &Device) -> Result<maq::Normalizer> {
        let mut stats = HashMap::new();
        let mut insert = |feature: &str, s: &BoundsStats| -> Result<()> {
            let pick =
                |v: &[f32], identity: f32| -> Vec<f32> { v.iter().zip(&s.mask).map(|(x, m)| if *m { *x } else { identity }).collect() };
            let (lo, hi) = self.normalization.stat_names();
            stats.insert(format!("{feature}.{lo}"), Tensor::new(pick(&s.low, -1.0), device)?);
            stats.insert(format!("{feature}.{hi}"), Tensor::new(pick(&s.high, 1.0), device)?);
            Ok(())
        };
        insert(ACTION_KEY, &self.action)?;
        let mode = self.normalization.norm_mode();
        let mut map = BTreeMap::from([("ACTION".to_string(), mode)]);
        if let Some(p) = &self.proprio {
            insert(STATE_KEY, p)?;
            map.insert("STATE".to_string(), mode);
        }
        Ok(maq::Normalizer::new(1e-8, map, &crate::spec::features(cfg), &stats)?)
    }
}

fn bounds_stats(path: &Path, key: &str, v: &Value, normalization: BoundsNormalization) -> Result<BoundsStats> {
    let floats = |stat: &str| -> Result<Vec<f32>> {
        let arr = v.get(stat).and_then(Value::as_array).ok_or_else(|| file_error(path, format!("'{key}.{stat}' is missing")))?;
        arr.iter()
            .map(|x| x.as_f64().map(|f| f as f32).ok_or_else(|| file_error(path, format!("'{key}.{stat}' holds a non-number {x}"))))
            .collect()
    };
    let (lo, hi) = normalization.stat_names();
    let (low, high) = (floats(lo)?, floats(hi)?);
    let mask = match v.get("mask").and_then(Value::as_array) {
        Some(m) => m
            .iter()
            .map(|x| x.as_bool().ok_or_else(|| file_error(path, format!("'{key}.mask' holds a non-boolean {x}"))))
            .collect::<Result<Vec<_>>>()?,
        None => vec![true; low.len()],
    };
    if high.len() != low.len() || mask.len() != low.len() {
        return Err(file_error(
            path,
            format!("'{key}': {lo}, {hi} and mask have {}, {} and {} entries", low.len(), high.len(), mask.len()),
        ));
    }
    if low.iter().chain(&high).any(|x| !x.is_finite()) {
        return Err(file_error(path, format!("'{key}' has a non-finite {lo}/{hi}")));
    }
    Ok(BoundsStats { low, high, mask })
}

/// `dataset_statistics.json` (or `config.json`'s `norm_stats`), the dataset chosen as OpenVLA's
/// `_check_unnorm_key` does.
pub(super) fn read_statistics(
    dir: &Path,
    config: &Value,
    unnorm_key: Option<&str>,
    normalization: BoundsNormalization,
) -> Result<DatasetStatistics> {
    let path = dir.join(STATISTICS_FILE);
    let (path, all) = if path.is_file() {
        let v = read_json(&path)?;
        (path, v)
    } else {
        let p = dir.join(CONFIG_FILE);
        match config.get("norm_stats") {
            Some(v) if v.is_object() => (p, v.clone()),
            _ => return Err(file_error(&path, format!("missing, and {CONFIG_FILE} has no norm_stats: actions cannot be un-normalized"))),
        }
    };
    let datasets = all.as_object().ok_or_else(|| file_error(&path, "not a JSON object of datasets"))?;
    let keys: Vec<&String> = datasets.keys().collect();
    let key = match unnorm_key {
        Some(k) if datasets.contains_key(k) => k.to_string(),
        Some(k) => return Err(file_error(&path, format!("unnorm_key '{k}' is not among the datasets {keys:?}"))),
        None if keys.len() == 1 => keys[0].clone(),
        None => {
            return Err(file_error(
                &path,
                format!("statistics of several datasets: choose one with unnorm_key (`--unnorm-key`) from {keys:?}"),
            ))
        }
    };
    let entry = &datasets[&key];
    let action = entry.get("action").ok_or_else(|| file_error(&path, format!("'{key}' has no 'action' statistics")))?;
    let action = bounds_stats(&path, &format!("{key}.action"), action, normalization)?;
    let proprio = match entry.get("proprio") {
        Some(p) => Some(bounds_stats(&path, &format!("{key}.proprio"), p, normalization)?),
        None => None,
    };
    Ok(DatasetStatistics { unnorm_key: key, normalization, action, proprio })
}
