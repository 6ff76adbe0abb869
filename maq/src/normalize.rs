//! Feature normalization as LeRobot applies it (`NormalizerProcessorStep`): per feature type a mode, per
//! feature its statistics.
//!
//! - `MEAN_STD`: `(x − mean) / (std + eps)`; inverse `x · std + mean` (LeRobot's inverse has no eps).
//! - `MIN_MAX`: `2 (x − min) / (max − min) − 1`; `QUANTILES` / `QUANTILE10` the same with q01/q99, q10/q90;
//!   a zero range is replaced by eps.
//! - `IDENTITY`: unchanged.

use std::collections::{BTreeMap, HashMap};

use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::policy::{Feature, FeatureKind};
use crate::{Error, Result};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "SCREAMING_SNAKE_CASE")]
pub enum NormMode {
    Identity,
    MeanStd,
    MinMax,
    Quantiles,
    Quantile10,
}

impl NormMode {
    /// The statistics this mode reads.
    fn stat_names(&self) -> &'static [&'static str] {
        match self {
            NormMode::Identity => &[],
            NormMode::MeanStd => &["mean", "std"],
            NormMode::MinMax => &["min", "max"],
            NormMode::Quantiles => &["q01", "q99"],
            NormMode::Quantile10 => &["q10", "q90"],
        }
    }
}

/// Normalizes and un-normalizes named features.
#[derive(Debug, Clone)]
pub struct Normalizer {
    eps: f64,
    norm_map: BTreeMap<String, NormMode>,
    /// Feature name → (kind, mode, stats by name).
    features: HashMap<String, (FeatureKind, NormMode, HashMap<String, Tensor>)>,
}

fn kind_key(kind: FeatureKind) -> String {
    serde_json::to_value(kind).ok().and_then(|v| v.as_str().map(str::to_string)).unwrap_or_default()
}

impl Normalizer {
    /// `norm_map` maps feature kinds (`"STATE"`, `"VISUAL"`, ...) to modes; `stats` holds flat keys
    /// `<feature>.<stat>` (LeRobot's normalizer state file). Every feature whose mode is not identity must
    /// have its statistics, shaped to broadcast against one sample of the feature.
    pub fn new(eps: f64, norm_map: BTreeMap<String, NormMode>, features: &[Feature], stats: &HashMap<String, Tensor>) -> Result<Self> {
        let mut out = HashMap::new();
        for f in features {
            let mode = norm_map.get(&kind_key(f.kind)).copied().unwrap_or(NormMode::Identity);
            let mut fs = HashMap::new();
            for stat in mode.stat_names() {
                let key = format!("{}.{stat}", f.name);
                let t = stats.get(&key).ok_or_else(|| {
                    Error::Config(format!("feature '{}' is normalized with {mode:?} but the statistics lack '{key}'", f.name))
                })?;
                let t = t.to_dtype(candle_core::DType::F32)?;
                // Statistics broadcast against the trailing dims of one sample (e.g. (3, 1, 1) for images).
                let sample = &f.shape;
                let ok = t.rank() <= sample.len() && t.dims().iter().rev().zip(sample.iter().rev()).all(|(s, d)| *s == 1 || s == d);
                if !ok {
                    return Err(Error::shape(format!("normalization statistic '{key}'"), format!("broadcastable to {sample:?}"), t.dims()));
                }
                let values = t.flatten_all()?.to_vec1::<f32>()?;
                if values.iter().any(|v| !v.is_finite()) {
                    return Err(Error::Config(format!("normalization statistic '{key}' is not finite")));
                }
                fs.insert(stat.to_string(), t);
            }
            out.insert(f.name.clone(), (f.kind, mode, fs));
        }
        Ok(Self { eps, norm_map, features: out })
    }

    pub fn eps(&self) -> f64 {
        self.eps
    }

    pub fn norm_map(&self) -> &BTreeMap<String, NormMode> {
        &self.norm_map
    }

    fn entry(&self, name: &str) -> Result<&(FeatureKind, NormMode, HashMap<String, Tensor>)> {
        self.features.get(name).ok_or_else(|| Error::Config(format!("no normalization entry for feature '{name}'")))
    }

    fn range(&self, lo: &Tensor, hi: &Tensor) -> Result<Tensor> {
        let range = (hi - lo)?;
        let eps = Tensor::full(self.eps as f32, range.shape(), range.device())?;
        Ok(range.eq(0f32)?.where_cond(&eps, &range)?)
    }

    fn stats(&self, fs: &HashMap<String, Tensor>, mode: NormMode, device: &Device) -> Result<(Tensor, Tensor)> {
        let names = mode.stat_names();
        Ok((fs[names[0]].to_device(device)?, fs[names[1]].to_device(device)?))
    }

    /// Normalizes a batch `(B, ...)` of feature `name`.
    pub fn normalize(&self, name: &str, x: &Tensor) -> Result<Tensor> {
        let (_, mode, fs) = self.entry(name)?;
        if *mode == NormMode::Identity {
            return Ok(x.clone());
        }
        let (a, b) = self.stats(fs, *mode, x.device())?;
        Ok(match mode {
            NormMode::MeanStd => x.broadcast_sub(&a)?.broadcast_div(&(b + self.eps)?)?,
            _ => ((x.broadcast_sub(&a)?.broadcast_div(&self.range(&a, &b)?)? * 2.0)? - 1.0)?,
        })
    }

    /// The inverse of [`Normalizer::normalize`].
    pub fn unnormalize(&self, name: &str, x: &Tensor) -> Result<Tensor> {
        let (_, mode, fs) = self.entry(name)?;
        if *mode == NormMode::Identity {
            return Ok(x.clone());
        }
        let (a, b) = self.stats(fs, *mode, x.device())?;
        Ok(match mode {
            NormMode::MeanStd => x.broadcast_mul(&b)?.broadcast_add(&a)?,
            _ => ((x + 1.0)? / 2.0)?.broadcast_mul(&self.range(&a, &b)?)?.broadcast_add(&a)?,
        })
    }

    /// Statistics as flat `<feature>.<stat>` tensors, as LeRobot's normalizer state files hold them.
    pub fn flat_stats(&self) -> HashMap<String, Tensor> {
        self.features.iter().flat_map(|(name, (_, _, fs))| fs.iter().map(move |(stat, t)| (format!("{name}.{stat}"), t.clone()))).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn feature(name: &str, kind: FeatureKind, shape: &[usize]) -> Feature {
        Feature { name: name.into(), kind, shape: shape.to_vec() }
    }

    #[test]
    fn modes_round_trip_and_match_lerobot_formulas() -> Result<()> {
        let dev = Device::Cpu;
        let mut stats = HashMap::new();
        stats.insert("s.mean".to_string(), Tensor::new(&[1f32, 2.], &dev)?);
        stats.insert("s.std".to_string(), Tensor::new(&[2f32, 4.], &dev)?);
        stats.insert("a.min".to_string(), Tensor::new(&[0f32, 5.], &dev)?);
        stats.insert("a.max".to_string(), Tensor::new(&[10f32, 5.], &dev)?); // zero range in dim 1
        stats.insert("img.mean".to_string(), Tensor::new(&[0.5f32, 0.5, 0.5], &dev)?.reshape((3, 1, 1))?);
        stats.insert("img.std".to_string(), Tensor::new(&[0.25f32, 0.25, 0.25], &dev)?.reshape((3, 1, 1))?);
        let mut map = BTreeMap::new();
        map.insert("STATE".to_string(), NormMode::MeanStd);
        map.insert("ACTION".to_string(), NormMode::MinMax);
        map.insert("VISUAL".to_string(), NormMode::MeanStd);
        let features = [
            feature("s", FeatureKind::State, &[2]),
            feature("a", FeatureKind::Action, &[2]),
            feature("img", FeatureKind::Visual, &[3, 2, 2]),
            feature("env", FeatureKind::Env, &[1]),
        ];
        let n = Normalizer::new(1e-8, map, &features, &stats)?;
        let s = n.normalize("s", &Tensor::new(&[[3f32, 2.]], &dev)?)?.to_vec2::<f32>()?;
        assert!((s[0][0] - 1.0).abs() < 1e-6 && s[0][1].abs() < 1e-6);
        let a = n.normalize("a", &Tensor::new(&[[[5f32, 5.]]], &dev)?)?.to_vec3::<f32>()?;
        assert!(a[0][0][0].abs() < 1e-6, "mid-range maps to 0");
        assert!((a[0][0][1] + 1.0).abs() < 1e-6, "a zero range maps min to -1");
        let back = n.unnormalize("a", &Tensor::new(&[[[0f32, -1.]]], &dev)?)?.to_vec3::<f32>()?;
        assert!((back[0][0][0] - 5.0).abs() < 1e-5 && (back[0][0][1] - 5.0).abs() < 1e-5);
        let img = Tensor::full(0.75f32, (1, 3, 2, 2), &dev)?;
        let v = n.normalize("img", &img)?.flatten_all()?.to_vec1::<f32>()?;
        assert!(v.iter().all(|x| (x - 1.0).abs() < 1e-5));
        let env = Tensor::new(&[[7f32]], &dev)?;
        assert_eq!(n.normalize("env", &env)?.to_vec2::<f32>()?, vec![vec![7.0]], "no mode for ENV: identity");
        assert!(n.flat_stats().contains_key("img.std"));
        Ok(())
    }

    #[test]
    fn missing_or_misshapen_stats_are_rejected() -> Result<()> {
        let dev = Device::Cpu;
        let mut map = BTreeMap::new();
        map.insert("STATE".to_string(), NormMode::MeanStd);
        let features = [feature("observation.state", FeatureKind::State, &[2])];
        let mut stats = HashMap::new();
        stats.insert("observation.state.mean".to_string(), Tensor::new(&[1f32, 2.], &dev)?);
        let err = Normalizer::new(1e-8, map.clone(), &features, &stats).unwrap_err().to_string();
        assert!(err.contains("observation.state.std"), "{err}");
        stats.insert("observation.state.std".to_string(), Tensor::new(&[1f32, 2., 3.], &dev)?);
        let err = Normalizer::new(1e-8, map, &features, &stats).unwrap_err().to_string();
        assert!(err.contains("observation.state.std") && err.contains("[3]"), "{err}");
        Ok(())
    }
}
