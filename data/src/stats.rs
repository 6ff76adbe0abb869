//! Dataset statistics (mean, std, min, max, q01, q99) per feature, the fields of LeRobot's `stats.json`;
//! images get per-channel statistics shaped `(C, 1, 1)`. Mean, std (population), min and max are LeRobot's
//! over all frames (its images are sampled, these use every pixel); q01 / q99 are the quantiles of all frames
//! together (numpy's linear interpolation), as OpenVLA-OFT's dataset statistics, while LeRobot averages
//! per-episode quantiles, which is narrower when episodes differ in level.

use std::collections::HashMap;

use candle_core::{Device, Tensor};
use maq::FeatureKind;

use crate::{EpisodeDataset, FrameValues, Result};

/// Statistics of one feature, each of the per-channel shape.
#[derive(Debug, Clone)]
pub struct FeatureStats {
    pub shape: Vec<usize>,
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
    pub min: Vec<f32>,
    pub max: Vec<f32>,
    pub q01: Vec<f32>,
    pub q99: Vec<f32>,
}

fn quantile(sorted: &[f32], q: f64) -> f32 {
    // Linear interpolation between closest ranks (numpy's default).
    let pos = q * (sorted.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    let w = (pos - lo as f64) as f32;
    sorted[lo] * (1.0 - w) + sorted[hi] * w
}

/// Computes statistics over every frame of every episode. Vector features are reduced per dimension,
/// image features (3 dims) per channel.
pub fn compute_stats(dataset: &dyn EpisodeDataset) -> Result<HashMap<String, FeatureStats>> {
    let mut out = HashMap::new();
    for f in dataset.features() {
        let is_image = f.kind == FeatureKind::Visual;
        let channels = if is_image { f.shape[0] } else { f.shape.iter().product() };
        let per_frame: usize = f.shape.iter().product();
        let mut columns: Vec<Vec<f32>> = vec![Vec::new(); channels];
        for e in 0..dataset.num_episodes() {
            let ep = dataset.episode(e)?;
            let values = &ep.values.iter().find(|(n, _)| *n == f.name).expect("validated feature").1;
            let value = |i: usize| match values {
                FrameValues::F32(v) => v[i],
                FrameValues::U8(v) => v[i] as f32 / 255.0,
            };
            for frame in 0..ep.frames {
                for i in 0..per_frame {
                    let c = if is_image { i / (per_frame / channels) } else { i };
                    columns[c].push(value(frame * per_frame + i));
                }
            }
        }
        let mut s = FeatureStats {
            shape: if is_image { vec![channels, 1, 1] } else { f.shape.clone() },
            mean: vec![],
            std: vec![],
            min: vec![],
            max: vec![],
            q01: vec![],
            q99: vec![],
        };
        for mut col in columns {
            let n = col.len().max(1) as f64;
            let mean = col.iter().map(|v| *v as f64).sum::<f64>() / n;
            let var = col.iter().map(|v| (*v as f64 - mean).powi(2)).sum::<f64>() / n;
            col.sort_by(|a, b| a.total_cmp(b));
            s.mean.push(mean as f32);
            s.std.push(var.sqrt() as f32);
            s.min.push(*col.first().unwrap_or(&0.0));
            s.max.push(*col.last().unwrap_or(&0.0));
            s.q01.push(if col.is_empty() { 0.0 } else { quantile(&col, 0.01) });
            s.q99.push(if col.is_empty() { 0.0 } else { quantile(&col, 0.99) });
        }
        out.insert(f.name.clone(), s);
    }
    Ok(out)
}

/// ImageNet's per-channel mean and std: what LeRobot's training normalizes every camera with instead of the
/// dataset's own (`--dataset.use_imagenet_stats`, on by default), the statistics its pretrained vision
/// backbones were trained with.
pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

impl FeatureStats {
    /// Puts ImageNet's mean and std in place of a 3-channel image's own, keeping its min, max and quantiles
    /// as LeRobot does; `false` (and nothing changed) for other shapes.
    pub fn use_imagenet_mean_std(&mut self) -> bool {
        if self.shape != [3, 1, 1] {
            return false;
        }
        self.mean = IMAGENET_MEAN.to_vec();
        self.std = IMAGENET_STD.to_vec();
        true
    }

    /// Flat `<feature>.<stat>` tensors, the form [`maq::Normalizer`] and LeRobot's normalizer files use.
    pub fn flat(stats: &HashMap<String, FeatureStats>) -> Result<HashMap<String, Tensor>> {
        let mut out = HashMap::new();
        for (name, s) in stats {
            for (stat, v) in [("mean", &s.mean), ("std", &s.std), ("min", &s.min), ("max", &s.max), ("q01", &s.q01), ("q99", &s.q99)] {
                out.insert(format!("{name}.{stat}"), Tensor::from_vec(v.clone(), s.shape.as_slice(), &Device::Cpu)?);
            }
        }
        Ok(out)
    }
}
