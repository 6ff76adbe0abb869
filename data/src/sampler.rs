//! Training batches: a uniformly random frame, its observation and the next `chunk` actions.

use std::sync::Arc;

use candle_core::{Device, Tensor};
use maq::{Batch, BatchSource, FeatureKind};
use rand::{Rng, SeedableRng};

use crate::{EpisodeDataset, Error, FrameValues, Result, SampleRead, SampleValues};

/// The most values one batch tensor may hold (1 GiB of f32).
pub const MAX_BATCH_VALUES: usize = 1 << 28;

/// Samples `(observation at t, actions t..t+chunk)` batches deterministically from `(seed, step)`. As a
/// [`BatchSource`] it prepares step `s + 1`'s batch on a worker thread while step `s` trains, so episode
/// decoding (images, lazily read datasets) stays off the training thread.
pub struct ChunkSampler {
    core: Arc<SamplerCore>,
    /// The batch being prepared on the worker thread, and its step.
    prefetch: Option<(usize, std::thread::JoinHandle<Result<Batch>>)>,
}

struct SamplerCore {
    dataset: Arc<dyn EpisodeDataset>,
    chunk_size: usize,
    batch_size: usize,
    seed: u64,
    /// Cumulative frame counts, to map a global frame index to (episode, frame).
    offsets: Vec<usize>,
    device: Device,
}

impl ChunkSampler {
    /// Checks the sizes against the dataset first: a batch of at most as many samples as the dataset has
    /// frames (more would only repeat them), and no batch tensor over `MAX_BATCH_VALUES` (2²⁸) values.
    pub fn new(dataset: Arc<dyn EpisodeDataset>, chunk_size: usize, batch_size: usize, seed: u64) -> Result<Self> {
        if chunk_size == 0 || batch_size == 0 {
            return Err(Error::Invalid(format!("chunk size ({chunk_size}) and batch size ({batch_size}) must be at least 1")));
        }
        let mut offsets: Vec<usize> = vec![0];
        for i in 0..dataset.num_episodes() {
            let n = dataset.episode_frames(i)?;
            let end =
                offsets[i].checked_add(n).ok_or_else(|| Error::Invalid(format!("episode {i}'s {n} frames overflow the frame count")))?;
            offsets.push(end);
        }
        let total = offsets[offsets.len() - 1];
        if total == 0 {
            return Err(Error::Invalid("the dataset has no frames".into()));
        }
        if batch_size > total {
            return Err(Error::Invalid(format!(
                "batch size {batch_size} is larger than the dataset's {total} frames ({} episodes): a batch would repeat samples; use at most {total}",
                dataset.num_episodes()
            )));
        }
        for f in dataset.features() {
            let frames = if f.kind == FeatureKind::Action { chunk_size } else { 1 };
            let values = f.shape.iter().try_fold(batch_size.saturating_mul(frames), |n, d| n.checked_mul(*d));
            if values.is_none_or(|v| v > MAX_BATCH_VALUES) {
                return Err(Error::Invalid(format!(
                    "a batch of {batch_size} × {frames} × {:?} values of '{}' is over {MAX_BATCH_VALUES} values: lower the batch or chunk size",
                    f.shape, f.name
                )));
            }
        }
        let core = SamplerCore { dataset, chunk_size, batch_size, seed, offsets, device: Device::Cpu };
        Ok(Self { core: Arc::new(core), prefetch: None })
    }

    pub fn total_frames(&self) -> usize {
        self.core.total_frames()
    }

    /// The longest episode's frame count.
    pub fn longest_episode(&self) -> usize {
        self.core.offsets.windows(2).map(|w| w[1] - w[0]).max().unwrap_or(0)
    }

    /// The batch of `step`.
    pub fn sample(&self, step: usize) -> Result<Batch> {
        self.core.sample(step)
    }

    /// A fixed evaluation set: the chunks starting at frames 0, `stride`, 2·`stride`, … of every episode,
    /// in order, as batches of at most the batch size (the last may be smaller). The same dataset gives the
    /// same batches whatever the seed, so a validation loss computed on them is comparable across steps and runs.
    pub fn every_chunk(&self, stride: usize) -> Result<Vec<Batch>> {
        if stride == 0 {
            return Err(Error::Invalid("the chunk stride must be positive".into()));
        }
        let core = &self.core;
        let picks: Vec<(usize, usize)> = (0..core.offsets.len() - 1)
            .flat_map(|e| (0..core.offsets[e + 1] - core.offsets[e]).step_by(stride).map(move |t| (e, t)))
            .collect();
        picks.chunks(core.batch_size).map(|p| core.batch_of(p)).collect()
    }
}

impl SamplerCore {
    fn total_frames(&self) -> usize {
        self.offsets[self.offsets.len() - 1]
    }

    /// Episode and frame of global frame index `g`.
    fn locate(&self, g: usize) -> (usize, usize) {
        let ep = self.offsets.partition_point(|&o| o <= g) - 1;
        (ep, g - self.offsets[ep])
    }

    fn sample(&self, step: usize) -> Result<Batch> {
        let mut rng = rand::rngs::StdRng::seed_from_u64(self.seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ step as u64);
        let picks: Vec<(usize, usize)> = (0..self.batch_size).map(|_| self.locate(rng.random_range(0..self.total_frames()))).collect();
        self.batch_of(&picks)
    }

    /// The batch of the chunks starting at `picks` (episode, frame): per pick the observation at its frame
    /// and the actions of the chunk, read with [`EpisodeDataset::read_samples`] so that a dataset read on
    /// demand decodes only those frames.
    fn batch_of(&self, picks: &[(usize, usize)]) -> Result<Batch> {
        let batch_size = picks.len();
        let features = self.dataset.features();
        let lengths: Vec<usize> = picks.iter().map(|&(e, _)| self.offsets[e + 1] - self.offsets[e]).collect();
        // The frames of feature `i` a pick takes: its observation frame, or its chunk's actions up to the
        // episode's end.
        let window = |k: usize, i: usize| {
            let frames = if features[i].kind == FeatureKind::Action { self.chunk_size } else { 1 };
            picks[k].1..(picks[k].1 + frames).min(lengths[k])
        };
        let reads: Vec<SampleRead> = picks
            .iter()
            .enumerate()
            .map(|(k, &(e, _))| SampleRead { episode: e, frames: (0..features.len()).map(|i| window(k, i)).collect() })
            .collect();
        // Datasets come from any implementation, so what one returns is checked, not assumed.
        let read = |part: &[SampleRead]| -> Result<Vec<SampleValues>> {
            let samples = self.dataset.read_samples(part)?;
            if samples.len() != part.len() {
                return Err(Error::Invalid(format!("the dataset read {} samples of {}", samples.len(), part.len())));
            }
            Ok(samples)
        };
        let samples: Vec<SampleValues> = if features.iter().any(|f| f.kind == FeatureKind::Visual) {
            // A camera frame is decoded when read (png, jpeg, or ffmpeg for video): the samples are read side by
            // side, a share of them per core.
            let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
            let share = batch_size.div_ceil(cores).max(1);
            std::thread::scope(|s| {
                let workers: Vec<_> = reads.chunks(share).map(|part| s.spawn(move || read(part))).collect();
                let parts =
                    workers.into_iter().map(|w| w.join().unwrap_or_else(|_| Err(Error::Invalid("a frame-reading thread panicked".into()))));
                parts.collect::<Result<Vec<_>>>().map(|parts| parts.into_iter().flatten().collect())
            })?
        } else {
            read(&reads)?
        };
        if let Some((k, s)) = samples.iter().enumerate().find(|(_, s)| s.values.len() != features.len()) {
            return Err(Error::Invalid(format!(
                "episode {}: a sample came with {} features' values, not {}",
                picks[k].0,
                s.values.len(),
                features.len()
            )));
        }
        let mut batch = Batch::new();
        for (i, f) in features.iter().enumerate() {
            let per_frame: usize = f.shape.iter().product();
            let frames = if f.kind == FeatureKind::Action { self.chunk_size } else { 1 };
            let mut data = Vec::with_capacity(batch_size * frames * per_frame);
            for (k, sample) in samples.iter().enumerate() {
                let (window, got) = (window(k, i), &sample.values[i]);
                if window.is_empty() || got.len() != window.len() * per_frame {
                    return Err(Error::Invalid(format!(
                        "episode {}: frames {window:?} of '{}' came as {} values, not {} × {per_frame}",
                        picks[k].0,
                        f.name,
                        got.len(),
                        window.len()
                    )));
                }
                let start = data.len();
                match got {
                    FrameValues::F32(v) => data.extend_from_slice(v),
                    FrameValues::U8(v) => data.extend(v.iter().map(|x| *x as f32 / 255.0)),
                }
                // Past the episode end the last frame repeats (and is marked as padding for actions).
                let last = start + (window.len() - 1) * per_frame;
                for _ in window.len()..frames {
                    data.extend_from_within(last..last + per_frame);
                }
            }
            let mut shape = vec![batch_size];
            if f.kind == FeatureKind::Action {
                shape.push(self.chunk_size);
            }
            shape.extend_from_slice(&f.shape);
            batch = batch.with(f.name.clone(), Tensor::from_vec(data, shape, &self.device)?);
            if f.kind == FeatureKind::Action {
                let pad: Vec<u8> = picks
                    .iter()
                    .zip(&lengths)
                    .flat_map(|(&(_, t), &length)| (0..self.chunk_size).map(move |k| (t + k >= length) as u8))
                    .collect();
                batch = batch.with("action_is_pad", Tensor::from_vec(pad, (batch_size, self.chunk_size), &self.device)?);
            }
        }
        batch.instructions = samples.into_iter().map(|s| s.task.unwrap_or_default()).collect();
        Ok(batch)
    }
}

impl BatchSource for ChunkSampler {
    fn batch(&mut self, step: usize) -> maq::Result<Batch> {
        let batch = match self.prefetch.take() {
            Some((s, worker)) if s == step => worker.join().map_err(|_| maq::Error::Context("the batch worker thread panicked".into()))?,
            _ => self.core.sample(step),
        };
        let core = Arc::clone(&self.core);
        self.prefetch = Some((step + 1, std::thread::spawn(move || core.sample(step + 1))));
        batch.map_err(|e| maq::Error::Context(e.to_string()))
    }
}
