//! # maq-data — episodes, datasets, statistics and chunk sampling
//!
//! A dataset is a list of episodes; an episode holds, per feature, one value per frame. Training samples a
//! frame uniformly over all frames, takes the observation there and the next `chunk` actions, padding past
//! the episode end with the last action and marking it in `action_is_pad` (as LeRobot does).
//! Episode files: MCAP with ROS 2 message schemas ([`write_mcap`], [`read_mcap`]) and LeRobot v3.0 dataset
//! directories ([`LeRobotDataset`], [`read_lerobot`], [`write_lerobot`]).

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
pub use mcap_file::{open_mcap, read_mcap, read_mcap_bytes, write_mcap, ReadOptions, TopicMap};
pub use sampler::ChunkSampler;
pub use stats::{compute_stats, FeatureStats, IMAGENET_MEAN, IMAGENET_STD};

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
    /// Episode `index`, decoded (implementations may cache).
    fn episode(&self, index: usize) -> Result<Arc<Episode>>;
    /// Episode `index`'s frame count; a dataset whose index records it answers without decoding the episode.
    fn episode_frames(&self, index: usize) -> Result<usize> {
        Ok(self.episode(index)?.frames)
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
        self.episodes.get(index).cloned().ok_or_else(|| Error::Invalid(format!("no episode {index} (have {})", self.episodes.len())))
    }
}
