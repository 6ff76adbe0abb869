//! Dataset statistics (mean, std, min, max, q01, q99) per feature, the fields of LeRobot's `stats.json`;
//! images get per-channel statistics shaped `(C, 1, 1)`. Mean, std (population), min and max are LeRobot's
//! over all frames (its images are sampled, these use every pixel; lerobot 0.4.4's image std has overflowed,
//! from squaring uint8 pixels, its issue 3682); q01 / q99 are the quantiles of all frames together (numpy's
//! linear interpolation), as OpenVLA-OFT's dataset statistics, while LeRobot averages per-episode quantiles,
//! which is narrower when episodes differ in level.
//!
//! One pass over the episodes, each decoded once. 8-bit cameras are counted per level (256 counts a
//! channel), which gives the same exact statistics as their values would in constant memory: a camera's
//! values do not fit in memory (ALOHA's 20,000 frames of 480×640 are 18 GB of bytes, 74 GB as floats).
//! Float cameras (only in-memory datasets have them) keep every value, as vectors do.

use std::collections::HashMap;

use candle_core::{Device, Tensor};
use maq::{Feature, FeatureKind};

use crate::{Episode, EpisodeDataset, Error, FrameValues, Result};

/// Statistics of one feature, each of the per-channel shape.
#[derive(Debug, Clone)]
pub struct FeatureStats {
    pub shape: Vec<usize>,
    /// Frames the statistics are over (LeRobot's `count`).
    pub count: usize,
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
    pub min: Vec<f32>,
    pub max: Vec<f32>,
    pub q01: Vec<f32>,
    pub q99: Vec<f32>,
}

/// The values of one channel (a vector's dimension, an image's colour) seen so far.
enum Channel {
    /// Every value, for exact quantiles by sorting: vectors and float images.
    Values(Vec<f32>),
    /// How often each of the 256 levels occurred: 8-bit images.
    Levels(Box<[u64; 256]>),
}

impl Channel {
    fn level_value(level: usize) -> f32 {
        // As the sampler scales a u8 pixel, so that these statistics are of the values training sees.
        level as f32 / 255.0
    }

    fn push_f32(&mut self, values: &[f32]) {
        if let Channel::Levels(counts) = self {
            // A float episode after 8-bit ones (a concatenation of differently stored recordings): the counts
            // become the values they stand for.
            let values = counts.iter().enumerate().flat_map(|(level, &n)| std::iter::repeat_n(Self::level_value(level), n as usize));
            *self = Channel::Values(values.collect());
        }
        let Channel::Values(all) = self else { unreachable!("made Values above") };
        all.extend_from_slice(values);
    }

    fn push_u8(&mut self, values: &[u8]) {
        match self {
            Channel::Levels(counts) => values.iter().for_each(|&v| counts[v as usize] += 1),
            Channel::Values(all) => all.extend(values.iter().map(|&v| Self::level_value(v as usize))),
        }
    }

    /// (mean, std, min, max, q01, q99); zeros when there are no values.
    fn summary(self) -> [f32; 6] {
        match self {
            Channel::Values(mut all) => {
                if all.is_empty() {
                    return [0.0; 6];
                }
                let n = all.len() as f64;
                let mean = all.iter().map(|v| *v as f64).sum::<f64>() / n;
                let var = all.iter().map(|v| (*v as f64 - mean).powi(2)).sum::<f64>() / n;
                all.sort_by(|a, b| a.total_cmp(b));
                let at_rank = |r: usize| all[r];
                [
                    mean as f32,
                    var.sqrt() as f32,
                    all[0],
                    all[all.len() - 1],
                    quantile(all.len(), 0.01, at_rank),
                    quantile(all.len(), 0.99, at_rank),
                ]
            }
            Channel::Levels(counts) => {
                let total: u64 = counts.iter().sum();
                if total == 0 {
                    return [0.0; 6];
                }
                let levels = || counts.iter().enumerate().filter(|(_, &c)| c > 0).map(|(l, &c)| (Self::level_value(l) as f64, c as f64));
                let n = total as f64;
                let mean = levels().map(|(v, c)| v * c).sum::<f64>() / n;
                let var = levels().map(|(v, c)| (v - mean).powi(2) * c).sum::<f64>() / n;
                // The value at rank r of the sorted values: the level whose counts reach past r.
                let at_rank = |r: usize| {
                    let mut seen = 0u64;
                    for (level, &c) in counts.iter().enumerate() {
                        seen += c;
                        if seen > r as u64 {
                            return Self::level_value(level);
                        }
                    }
                    Self::level_value(255)
                };
                let (min, max) = (at_rank(0), at_rank(total as usize - 1));
                [mean as f32, var.sqrt() as f32, min, max, quantile(total as usize, 0.01, at_rank), quantile(total as usize, 0.99, at_rank)]
            }
        }
    }
}

/// The `q` quantile of `n` sorted values, `at_rank(r)` being the value of rank `r`: linear interpolation
/// between the closest ranks (numpy's default).
fn quantile(n: usize, q: f64, at_rank: impl Fn(usize) -> f32) -> f32 {
    let pos = q * (n - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    let w = (pos - lo as f64) as f32;
    at_rank(lo) * (1.0 - w) + at_rank(hi) * w
}

/// Computes statistics over every frame of every episode, calling `on_episode` after each episode (for a
/// progress bar). Vector features are reduced per dimension, image features (3 dims) per channel. The next
/// episode is read on another thread while one is counted, so two are held at most.
pub fn compute_stats(dataset: &dyn EpisodeDataset, on_episode: &mut dyn FnMut()) -> Result<HashMap<String, FeatureStats>> {
    let features = dataset.features();
    let channels_of = |is_image: bool, shape: &[usize]| if is_image { shape[0] } else { shape.iter().product() };
    let mut channels: Vec<Vec<Channel>> = features
        .iter()
        .map(|f| {
            let is_image = f.kind == FeatureKind::Visual;
            // Levels until a float episode says otherwise; vectors are always floats.
            let empty = || if is_image { Channel::Levels(Box::new([0; 256])) } else { Channel::Values(Vec::new()) };
            (0..channels_of(is_image, &f.shape)).map(|_| empty()).collect()
        })
        .collect();
    let mut frames = 0;
    std::thread::scope(|scope| -> Result<()> {
        // The next episode is read (decoded: png, video) while this one is counted; at most two are held.
        let (episodes, received) = std::sync::mpsc::sync_channel(0);
        scope.spawn(move || {
            for e in 0..dataset.num_episodes() {
                let ep = dataset.episode(e);
                let failed = ep.is_err();
                // A send fails once the counting has stopped at an error.
                if episodes.send((e, ep)).is_err() || failed {
                    break;
                }
            }
        });
        for (e, ep) in received {
            let ep = ep?;
            count_episode(e, &ep, features, &mut channels)?;
            frames += ep.frames;
            on_episode();
        }
        Ok(())
    })?;
    let mut out = HashMap::new();
    for (f, feature_channels) in features.iter().zip(channels) {
        let is_image = f.kind == FeatureKind::Visual;
        let mut s = FeatureStats {
            shape: if is_image { vec![feature_channels.len(), 1, 1] } else { f.shape.clone() },
            count: frames,
            mean: vec![],
            std: vec![],
            min: vec![],
            max: vec![],
            q01: vec![],
            q99: vec![],
        };
        for channel in feature_channels {
            let [mean, std, min, max, q01, q99] = channel.summary();
            s.mean.push(mean);
            s.std.push(std);
            s.min.push(min);
            s.max.push(max);
            s.q01.push(q01);
            s.q99.push(q99);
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

/// Adds episode `e`'s values to each feature's channels.
fn count_episode(e: usize, ep: &Episode, features: &[Feature], channels: &mut [Vec<Channel>]) -> Result<()> {
    for (f, feature_channels) in features.iter().zip(channels) {
        let values = ep.values_of(&f.name).map_err(|m| Error::Invalid(format!("episode {e}: {m}")))?;
        let per_frame: usize = f.shape.iter().product();
        if values.len() != ep.frames * per_frame {
            return Err(Error::Invalid(format!(
                "episode {e}: feature '{}' has {} values, not {} frames × {per_frame}",
                f.name,
                values.len(),
                ep.frames
            )));
        }
        // The values of channel `c` in frame `frame`: an image's channels are planes, a vector's are its
        // dimensions.
        let run = per_frame / feature_channels.len().max(1);
        for frame in 0..ep.frames {
            for (c, channel) in feature_channels.iter_mut().enumerate() {
                let at = frame * per_frame + c * run;
                match values {
                    FrameValues::F32(v) => channel.push_f32(&v[at..at + run]),
                    FrameValues::U8(v) => channel.push_u8(&v[at..at + run]),
                }
            }
        }
    }
    Ok(())
}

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

#[cfg(test)]
mod tests {
    use std::sync::atomic::{AtomicUsize, Ordering};
    use std::sync::Arc;

    use maq::Feature;
    use rand::{Rng, SeedableRng};

    use super::*;
    use crate::{Episode, InMemoryDataset};

    const CAMERA: [usize; 3] = [3, 4, 5];

    /// A camera of `shape` and a 2-dimensional action.
    fn features(shape: &[usize]) -> Vec<Feature> {
        vec![
            Feature { name: "cam".into(), kind: FeatureKind::Visual, shape: shape.to_vec() },
            Feature { name: "action".into(), kind: FeatureKind::Action, shape: vec![2] },
        ]
    }

    /// Episodes of skewed random 8-bit pixels (many repeated levels, as camera images have).
    fn pixels(lengths: &[usize]) -> Vec<Vec<u8>> {
        let mut rng = rand::rngs::StdRng::seed_from_u64(7);
        lengths.iter().map(|&n| (0..n * 60).map(|_| (rng.random::<f32>().powi(3) * 255.0) as u8).collect()).collect()
    }

    /// Episodes of the camera values given, with the actions 0, 1, 2, ... (interleaved: 0 and 1 in frame 0).
    fn dataset(shape: &[usize], episodes: Vec<FrameValues>) -> InMemoryDataset {
        let per_frame: usize = shape.iter().product();
        let episodes = episodes
            .into_iter()
            .map(|v| {
                let frames = v.len() / per_frame;
                let action = FrameValues::F32((0..2 * frames).map(|i| i as f32).collect());
                Episode { frames, task: None, stages: None, values: vec![("cam".into(), v), ("action".into(), action)] }
            })
            .collect();
        InMemoryDataset::new(features(shape), 10.0, episodes).unwrap()
    }

    fn as_f32(p: &[u8]) -> FrameValues {
        FrameValues::F32(p.iter().map(|&v| v as f32 / 255.0).collect())
    }

    fn assert_same(a: &FeatureStats, b: &FeatureStats) {
        assert_eq!((&a.shape, a.count), (&b.shape, b.count));
        // The ranks' values are the same floats; the sums only differ in their order.
        assert_eq!((&a.min, &a.max, &a.q01, &a.q99), (&b.min, &b.max, &b.q01, &b.q99));
        for (x, y) in a.mean.iter().chain(&a.std).zip(b.mean.iter().chain(&b.std)) {
            assert!((x - y).abs() <= 1e-6 * y.abs(), "{x} vs {y}");
        }
    }

    #[test]
    fn counted_levels_give_the_statistics_of_the_values() {
        let p = pixels(&[7, 3, 11]);
        let levels = compute_stats(&dataset(&CAMERA, p.iter().map(|e| FrameValues::U8(e.clone())).collect()), &mut || {}).unwrap();
        let values = compute_stats(&dataset(&CAMERA, p.iter().map(|e| as_f32(e)).collect()), &mut || {}).unwrap();
        assert_same(&levels["cam"], &values["cam"]);
        assert_eq!(levels["cam"].count, 21);
        // A float episode among 8-bit ones.
        let mixed = vec![FrameValues::U8(p[0].clone()), as_f32(&p[1]), FrameValues::U8(p[2].clone())];
        assert_same(&compute_stats(&dataset(&CAMERA, mixed), &mut || {}).unwrap()["cam"], &values["cam"]);
    }

    #[test]
    fn quantiles_of_levels_interpolate_between_ranks() {
        // Channel 0 holds the levels 0, 10, 20, 30, 40, 20 pixels each (a frame each): q01 lies at rank 0.99
        // of 0..99, in the first level's pixels, q99 at rank 98.01, in the last's.
        let frames: Vec<u8> = (0..5u8).flat_map(|k| [vec![k * 10; 20], vec![0; 40]].concat()).collect();
        let s = &compute_stats(&dataset(&CAMERA, vec![FrameValues::U8(frames)]), &mut || {}).unwrap()["cam"];
        assert_eq!((s.min[0], s.max[0], s.q01[0], s.q99[0]), (0.0, 40.0 / 255.0, 0.0, 40.0 / 255.0));
        assert!((s.mean[0] - 20.0 / 255.0).abs() < 1e-7);
        assert!((s.std[0] - 200f32.sqrt() / 255.0).abs() < 1e-7);
        // One pixel, levels 0 and 255: q01 and q99 lie 1 % and 99 % of the way between them.
        let s = &compute_stats(&dataset(&[1, 1, 1], vec![FrameValues::U8(vec![255, 0])]), &mut || {}).unwrap()["cam"];
        assert_eq!((s.q01[0], s.q99[0]), (0.01, 0.99));
    }

    /// Counts the episodes decoded; the episode `.2` names fails to decode.
    struct Counting(InMemoryDataset, AtomicUsize, Option<usize>);

    impl EpisodeDataset for Counting {
        fn features(&self) -> &[Feature] {
            self.0.features()
        }
        fn fps(&self) -> f64 {
            self.0.fps()
        }
        fn num_episodes(&self) -> usize {
            self.0.num_episodes()
        }
        fn episode(&self, index: usize) -> Result<Arc<Episode>> {
            self.1.fetch_add(1, Ordering::Relaxed);
            if self.2 == Some(index) {
                return Err(Error::Invalid(format!("episode {index} is corrupt")));
            }
            self.0.episode(index)
        }
    }

    #[test]
    fn each_episode_is_decoded_once() {
        let ds = Counting(dataset(&CAMERA, pixels(&[2, 3]).into_iter().map(FrameValues::U8).collect()), AtomicUsize::new(0), None);
        let mut reported = 0;
        let stats = compute_stats(&ds, &mut || reported += 1).unwrap();
        assert_eq!((ds.1.load(Ordering::Relaxed), reported), (2, 2));
        // Action dimension 0 holds 0, 2 | 0, 2, 4; dimension 1 holds 1, 3 | 1, 3, 5.
        assert_eq!((stats["action"].min.clone(), stats["action"].max.clone()), (vec![0.0, 1.0], vec![4.0, 5.0]));
    }

    #[test]
    fn an_episode_that_does_not_decode_stops_the_pass_with_its_error() {
        let episodes = pixels(&[2, 3, 2, 4, 2]).into_iter().map(FrameValues::U8).collect();
        let ds = Counting(dataset(&CAMERA, episodes), AtomicUsize::new(0), Some(2));
        let mut reported = 0;
        let err = compute_stats(&ds, &mut || reported += 1).unwrap_err().to_string();
        assert!(err.contains("episode 2 is corrupt"), "{err}");
        // The episodes before it were counted; none after it was read.
        assert_eq!((reported, ds.1.load(Ordering::Relaxed)), (2, 3));
    }
}
