//! # maq-data — episodes, datasets, statistics and chunk sampling
//!
//! A dataset is a list of episodes; an episode holds, per feature, one value per frame. Training samples a
//! frame uniformly over all frames, takes the observation there and the next `chunk` actions, padding past
//! the episode end with the last action and marking it in `action_is_pad` (as LeRobot does).
//! Episode files: MCAP with ROS 2 message schemas ([`write_mcap`], [`McapDataset`], [`read_mcap`]) and LeRobot
//! v3.0 dataset directories ([`LeRobotDataset`], [`read_lerobot`], [`write_lerobot`]); both are read on demand,
//! a sampled batch decoding only its samples' frames ([`EpisodeDataset::read_samples`]).

pub mod cdr;
mod concat;
mod lerobot;
mod mcap_file;
mod sampler;
mod stats;
#[cfg(feature = "video")]
mod video;

pub use concat::ConcatDataset;
pub use lerobot::{is_lerobot_dir, lerobot_kind, read_lerobot, write_lerobot, LeRobotDataset, LeRobotOptions};
pub use mcap_file::{open_mcap, read_mcap, read_mcap_bytes, write_mcap, McapDataset, ReadOptions, TopicMap};
pub use sampler::ChunkSampler;
pub use stats::{compute_stats, FeatureStats, IMAGENET_MEAN, IMAGENET_STD};

use std::ops::Range;
use std::sync::Arc;

use maq::{Feature, FeatureKind};

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error("dataset: {0}")]
    Invalid(String),
}

pub type Result<T> = std::result::Result<T, Error>;

/// Per-frame values of one feature: `frames × prod(shape)` values, frame-major.
#[derive(Debug, Clone, PartialEq)]
pub enum FrameValues {
    /// Vectors (state, action) or float images (CHW, in [0, 1]).
    F32(Vec<f32>),
    /// 8-bit images, CHW, scaled to [0, 1] when sampled.
    U8(Vec<u8>),
}

/// Frame `frame` of an image feature `(3, H, W)` (u8, or f32 in [0, 1]) encoded as PNG: the one encoding
/// both episode-file writers (MCAP, LeRobot) store cameras in.
pub(crate) fn frame_png(values: &FrameValues, frame: usize, shape: &[usize]) -> Result<Vec<u8>> {
    let &[3, h, w] = shape else { return Err(Error::Invalid(format!("an image feature has shape {shape:?}, not [3, H, W]"))) };
    let n = 3 * h * w;
    if values.len() < (frame + 1) * n {
        return Err(Error::Invalid(format!("frame {frame} of a {shape:?} image feature is missing")));
    }
    let px = |i: usize| -> u8 {
        match values {
            FrameValues::U8(v) => v[frame * n + i],
            FrameValues::F32(v) => (v[frame * n + i].clamp(0.0, 1.0) * 255.0).round() as u8,
        }
    };
    // CHW → interleaved RGB.
    let mut rgb = vec![0u8; n];
    for c in 0..3 {
        for p in 0..h * w {
            rgb[p * 3 + c] = px(c * h * w + p);
        }
    }
    let img = image::RgbImage::from_raw(w as u32, h as u32, rgb).expect("sized buffer");
    let mut out = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Png).map_err(|e| Error::Invalid(format!("png: {e}")))?;
    Ok(out)
}

impl FrameValues {
    fn len(&self) -> usize {
        match self {
            FrameValues::F32(v) => v.len(),
            FrameValues::U8(v) => v.len(),
        }
    }

    /// Frames `frames` of these values, `per_frame` values a frame; `None` past their end.
    fn frames(&self, per_frame: usize, frames: Range<usize>) -> Option<FrameValues> {
        let range = frames.start.checked_mul(per_frame)?..frames.end.checked_mul(per_frame)?;
        Some(match self {
            FrameValues::F32(v) => FrameValues::F32(v.get(range)?.to_vec()),
            FrameValues::U8(v) => FrameValues::U8(v.get(range)?.to_vec()),
        })
    }
}

/// One recorded episode.
#[derive(Debug, Clone)]
pub struct Episode {
    pub frames: usize,
    /// The task instruction, when the episode has one.
    pub task: Option<String>,
    /// The expert's stage label (approach, grasp, ...) of every frame, when recorded (simulator demos).
    pub stages: Option<Vec<String>>,
    /// Values by feature name, in the dataset's feature order.
    pub values: Vec<(String, FrameValues)>,
}

/// A dataset of episodes with a fixed feature layout.
pub trait EpisodeDataset: Send + Sync {
    /// Features with their per-frame shapes; actions have kind `ACTION`.
    fn features(&self) -> &[Feature];
    fn fps(&self) -> f64;
    fn num_episodes(&self) -> usize;
    /// Episode `index`, every frame decoded.
    fn episode(&self, index: usize) -> Result<Arc<Episode>>;
    /// Episode `index`'s frame count; a dataset whose index records it answers without decoding the episode.
    fn episode_frames(&self, index: usize) -> Result<usize> {
        Ok(self.episode(index)?.frames)
    }
    /// Episode `index`'s task instruction.
    fn episode_task(&self, index: usize) -> Result<Option<String>> {
        Ok(self.episode(index)?.task.clone())
    }
    /// The values of feature `feature` (its index in [`features`](Self::features)) at frames `frames` of
    /// episode `index`: what a sampler takes (a camera's one frame, a chunk of actions). A dataset read on
    /// demand decodes only those frames; the default cuts them from [`episode`](Self::episode).
    fn feature_frames(&self, index: usize, feature: usize, frames: Range<usize>) -> Result<FrameValues> {
        let f = feature_at(self.features(), feature)?;
        let ep = self.episode(index)?;
        let values = ep.values_of(&f.name).map_err(|m| Error::Invalid(format!("episode {index}: {m}")))?;
        values.frames(f.shape.iter().product(), frames.clone()).ok_or_else(|| frames_error(index, f, &frames, ep.frames))
    }
    /// What each of `samples` reads: its features' values at their frames and its episode's task. The
    /// default reads a sample's features one after another ([`feature_frames`](Self::feature_frames)), then
    /// its task, so that a dataset keeping few episodes reads each sample's episode once; a dataset that
    /// decodes several samples' frames at less cost together (video: one decoder process) reads them together.
    fn read_samples(&self, samples: &[SampleRead]) -> Result<Vec<SampleValues>> {
        samples
            .iter()
            .map(|s| {
                let values = s.frames.iter().enumerate().map(|(i, frames)| self.feature_frames(s.episode, i, frames.clone()));
                Ok(SampleValues { values: values.collect::<Result<_>>()?, task: self.episode_task(s.episode)? })
            })
            .collect()
    }
}

/// What a training sample reads of its episode: per feature (in the dataset's feature order) a frame range.
#[derive(Debug, Clone, PartialEq)]
pub struct SampleRead {
    pub episode: usize,
    pub frames: Vec<Range<usize>>,
}

/// What a [`SampleRead`] read: per feature the values of its frames, and the episode's task.
#[derive(Debug, Clone, PartialEq)]
pub struct SampleValues {
    pub values: Vec<FrameValues>,
    pub task: Option<String>,
}

/// The error for an episode index past the dataset's `have` episodes.
pub(crate) fn no_episode(index: usize, have: usize) -> Error {
    Error::Invalid(format!("no episode {index} (have {have})"))
}

/// Feature `index` of `features`, or an error naming the index.
pub(crate) fn feature_at(features: &[Feature], index: usize) -> Result<&Feature> {
    features.get(index).ok_or_else(|| Error::Invalid(format!("no feature {index} (have {})", features.len())))
}

/// The error for frames asked of an episode that does not have them.
pub(crate) fn frames_error(episode: usize, f: &Feature, frames: &Range<usize>, length: usize) -> Error {
    Error::Invalid(format!("episode {episode} has {length} frames, not frames {frames:?} of '{}'", f.name))
}

impl Episode {
    /// The values of the feature named `name`.
    pub fn values_of(&self, name: &str) -> std::result::Result<&FrameValues, String> {
        self.values.iter().find(|(n, _)| n == name).map(|(_, v)| v).ok_or_else(|| format!("no values of feature '{name}'"))
    }
}

/// Episodes held in memory (simulator output, tests).
#[derive(Debug, Clone)]
pub struct InMemoryDataset {
    features: Vec<Feature>,
    fps: f64,
    episodes: Vec<Arc<Episode>>,
}

impl InMemoryDataset {
    /// Checks that every episode has every feature with `frames × prod(shape)` values.
    pub fn new(features: Vec<Feature>, fps: f64, episodes: Vec<Episode>) -> Result<Self> {
        if !features.iter().any(|f| f.kind == FeatureKind::Action) {
            return Err(Error::Invalid("no ACTION feature".into()));
        }
        if !(fps > 0.0) {
            return Err(Error::Invalid(format!("fps must be positive, got {fps}")));
        }
        for (i, ep) in episodes.iter().enumerate() {
            if ep.frames == 0 {
                return Err(Error::Invalid(format!("episode {i} has no frames")));
            }
            if let Some(stages) = &ep.stages {
                if stages.len() != ep.frames {
                    return Err(Error::Invalid(format!("episode {i}: {} stage labels for {} frames", stages.len(), ep.frames)));
                }
            }
            for f in &features {
                let values = ep
                    .values
                    .iter()
                    .find(|(n, _)| *n == f.name)
                    .map(|(_, v)| v)
                    .ok_or_else(|| Error::Invalid(format!("episode {i} lacks feature '{}'", f.name)))?;
                let per_frame: usize = f.shape.iter().product();
                if values.len() != ep.frames * per_frame {
                    return Err(Error::Invalid(format!(
                        "episode {i}, feature '{}': {} values for {} frames of shape {:?}",
                        f.name,
                        values.len(),
                        ep.frames,
                        f.shape
                    )));
                }
            }
        }
        Ok(Self { features, fps, episodes: episodes.into_iter().map(Arc::new).collect() })
    }
}

impl EpisodeDataset for InMemoryDataset {
    fn features(&self) -> &[Feature] {
        &self.features
    }
    fn fps(&self) -> f64 {
        self.fps
    }
    fn num_episodes(&self) -> usize {
        self.episodes.len()
    }
    fn episode(&self, index: usize) -> Result<Arc<Episode>> {
        self.episodes.get(index).cloned().ok_or_else(|| no_episode(index, self.episodes.len()))
    }
}
