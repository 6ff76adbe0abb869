//! Chunk sampling (padding, determinism, datasets read on demand), statistics and dataset validation.

use std::sync::Arc;

use maq::{Feature, FeatureKind};
use maq_data::{
    compute_stats, open_mcap, read_lerobot, write_mcap, ChunkSampler, Episode, EpisodeDataset, FeatureStats, FrameValues, InMemoryDataset,
    LeRobotDataset, LeRobotOptions, ReadOptions, SampleRead, SampleValues,
};

fn features() -> Vec<Feature> {
    vec![
        Feature { name: "observation.state".into(), kind: FeatureKind::State, shape: vec![1] },
        Feature { name: "observation.images.top".into(), kind: FeatureKind::Visual, shape: vec![2, 1, 2] },
        Feature { name: "action".into(), kind: FeatureKind::Action, shape: vec![1] },
    ]
}

/// Episode `e` of `n` frames: state = 100e + t, action = 100e + t + 0.5, image pixels = t (u8).
fn episode(e: usize, n: usize) -> Episode {
    let state: Vec<f32> = (0..n).map(|t| (100 * e + t) as f32).collect();
    let action: Vec<f32> = state.iter().map(|s| s + 0.5).collect();
    let image: Vec<u8> = (0..n).flat_map(|t| [t as u8, t as u8, 255, 255]).collect();
    Episode {
        frames: n,
        task: Some(format!("task {e}")),
        stages: None,
        values: vec![
            ("observation.state".into(), FrameValues::F32(state)),
            ("observation.images.top".into(), FrameValues::U8(image)),
            ("action".into(), FrameValues::F32(action)),
        ],
    }
}

#[test]
fn chunks_are_consistent_padded_and_deterministic() -> Result<(), Box<dyn std::error::Error>> {
    let ds = Arc::new(InMemoryDataset::new(features(), 50.0, vec![episode(0, 3), episode(1, 7), episode(2, 7)])?);
    let sampler = ChunkSampler::new(ds, 4, 16, 9)?;
    assert_eq!(sampler.total_frames(), 17);
    let b = sampler.sample(5)?;
    let state = b.get("observation.state")?.to_vec2::<f32>()?;
    let action = b.get("action")?.to_vec3::<f32>()?;
    let pad = b.get("action_is_pad")?.to_vec2::<u8>()?;
    let image = b.get("observation.images.top")?.flatten_from(1)?.to_vec2::<f32>()?; // (B, C·H·W)
    assert_eq!(b.get("action")?.dims(), [16, 4, 1]);
    for i in 0..16 {
        let s = state[i][0] as usize;
        let (e, t) = (s / 100, s % 100);
        let len = if e == 0 { 3 } else { 7 };
        assert_eq!(b.instructions[i], format!("task {e}"));
        assert!((image[i][0] - t as f32 / 255.0).abs() < 1e-6 && image[i][3] == 1.0);
        for k in 0..4 {
            let frame = (t + k).min(len - 1);
            assert_eq!(action[i][k][0], (100 * e + frame) as f32 + 0.5, "sample {i} step {k}");
            assert_eq!(pad[i][k], (t + k >= len) as u8);
        }
    }
    assert_eq!(sampler.sample(5)?.get("action")?.to_vec3::<f32>()?, action, "same step, same batch");
    assert_ne!(sampler.sample(6)?.get("observation.state")?.to_vec2::<f32>()?, state);
    Ok(())
}

/// The validation set: every `stride`-th start of every episode, in order, in batches of the batch size
/// (the last one short), padded like training chunks, and independent of the seed.
#[test]
fn every_chunk_is_a_fixed_ordered_set() -> Result<(), Box<dyn std::error::Error>> {
    let ds = Arc::new(InMemoryDataset::new(features(), 50.0, vec![episode(0, 3), episode(1, 7)])?);
    let batches = ChunkSampler::new(ds.clone(), 4, 3, 9)?.every_chunk(2)?;
    // Starts: episode 0 at 0, 2; episode 1 at 0, 2, 4, 6 → 6 chunks in batches of 3.
    assert_eq!(batches.len(), 2);
    let mut states: Vec<f32> = Vec::new();
    for b in &batches {
        states.extend(b.get("observation.state")?.flatten_all()?.to_vec1::<f32>()?);
    }
    assert_eq!(states, [0.0, 2.0, 100.0, 102.0, 104.0, 106.0]);
    let last = &batches[1];
    assert_eq!(last.get("action")?.dims(), [3, 4, 1]);
    // Episode 1 starting at 6 (its last frame): one real action, then padding that repeats it.
    assert_eq!(last.get("action")?.to_vec3::<f32>()?[2], [[106.5], [106.5], [106.5], [106.5]]);
    assert_eq!(last.get("action_is_pad")?.to_vec2::<u8>()?[2], [0, 1, 1, 1]);
    let short = ChunkSampler::new(ds.clone(), 4, 4, 1)?.every_chunk(2)?;
    let sizes: Vec<usize> = short.iter().map(|b| b.get("action").map(|a| a.dims()[0])).collect::<Result<_, _>>()?;
    assert_eq!(sizes, [4, 2], "the last batch is short");
    let other_seed = ChunkSampler::new(ds.clone(), 4, 3, 1234)?.every_chunk(2)?;
    assert_eq!(other_seed[0].get("observation.state")?.flatten_all()?.to_vec1::<f32>()?, [0.0, 2.0, 100.0], "the seed does not matter");
    assert!(ChunkSampler::new(ds, 4, 3, 9)?.every_chunk(0).unwrap_err().to_string().contains("stride"));
    Ok(())
}

/// The batch source prepares the next step's batch on a worker thread; whatever order the steps come in
/// (a resumed run jumps), each step gets exactly its own batch.
#[test]
fn prefetched_batches_equal_sampled_ones() -> Result<(), Box<dyn std::error::Error>> {
    use maq::BatchSource;
    let ds = Arc::new(InMemoryDataset::new(features(), 50.0, vec![episode(0, 3), episode(1, 7)])?);
    let mut source = ChunkSampler::new(ds, 4, 8, 3)?;
    for step in [0, 1, 2, 7, 8, 3, 3] {
        let prefetched = source.batch(step)?;
        let direct = source.sample(step)?;
        for key in ["observation.state", "action"] {
            assert_eq!(
                prefetched.get(key)?.flatten_all()?.to_vec1::<f32>()?,
                direct.get(key)?.flatten_all()?.to_vec1::<f32>()?,
                "step {step}, {key}"
            );
        }
    }
    Ok(())
}

/// Batch sizes the dataset cannot fill, and batches too large to hold, are refused with the sizes named
/// (batch size 0 used to surface as candle's "empty tensor for reduce" in the trainer).
#[test]
fn impossible_batch_sizes_are_refused_clearly() {
    let ds = Arc::new(InMemoryDataset::new(features(), 50.0, vec![episode(0, 3), episode(1, 7)]).unwrap());
    let e = ChunkSampler::new(ds.clone(), 4, 100_000, 0).err().expect("100000 > 10 frames").to_string();
    assert!(e.contains("batch size 100000") && e.contains("10 frames") && e.contains("at most 10"), "{e}");
    assert!(ChunkSampler::new(ds.clone(), 4, 10, 0).is_ok(), "as many samples as frames");
    let e = ChunkSampler::new(ds.clone(), 4, 0, 0).err().expect("batch 0").to_string();
    assert!(e.contains("batch size (0)") && e.contains("at least 1"), "{e}");
    let e = ChunkSampler::new(ds, 1_000_000_000, 8, 0).err().expect("chunk 10^9").to_string();
    assert!(e.contains("'action'") && e.contains("1000000000"), "{e}");
}

#[test]
fn statistics() -> Result<(), Box<dyn std::error::Error>> {
    let ds = InMemoryDataset::new(features(), 50.0, vec![episode(0, 5)])?;
    let stats = compute_stats(&ds, &mut || {})?;
    let s = &stats["observation.state"];
    assert_eq!((s.mean[0], s.min[0], s.max[0]), (2.0, 0.0, 4.0));
    assert!((s.std[0] - 2f32.sqrt()).abs() < 1e-6);
    assert!((s.q01[0] - 0.04).abs() < 1e-6 && (s.q99[0] - 3.96).abs() < 1e-5);
    let img = &stats["observation.images.top"];
    assert_eq!(img.shape, vec![2, 1, 1], "per-channel image statistics");
    assert_eq!(img.max[1], 1.0);
    let flat = FeatureStats::flat(&stats)?;
    assert_eq!(flat["observation.images.top.mean"].dims(), [2, 1, 1]);
    Ok(())
}

#[test]
fn inconsistent_episodes_are_rejected() {
    let mut bad = episode(0, 3);
    bad.values[0].1 = FrameValues::F32(vec![0.0; 2]);
    let e = InMemoryDataset::new(features(), 50.0, vec![bad]).unwrap_err().to_string();
    assert!(e.contains("observation.state") && e.contains("2 values for 3 frames"), "{e}");
    let mut missing = episode(0, 3);
    missing.values.pop();
    assert!(InMemoryDataset::new(features(), 50.0, vec![missing]).unwrap_err().to_string().contains("lacks feature 'action'"));
    assert!(InMemoryDataset::new(features()[..2].to_vec(), 50.0, vec![]).is_err(), "no action feature");
}

/// Every tensor and instruction of the batches two samplers give for the same steps.
fn assert_same_batches(a: &ChunkSampler, b: &ChunkSampler, what: &str) -> Result<(), Box<dyn std::error::Error>> {
    for step in 0..6 {
        let (x, y) = (a.sample(step)?, b.sample(step)?);
        assert_eq!(x.instructions, y.instructions, "{what}, step {step}");
        let mut names: Vec<&String> = x.tensors.keys().collect();
        names.sort();
        let mut other: Vec<&String> = y.tensors.keys().collect();
        other.sort();
        assert_eq!(names, other, "{what}");
        for name in names {
            let values = |b: &maq::Batch| b.tensors[name].to_dtype(candle_core::DType::F32)?.flatten_all()?.to_vec1::<f32>();
            assert_eq!(values(&x)?, values(&y)?, "{what}, step {step}, {name}");
        }
    }
    Ok(())
}

/// The datasets read on demand (LeRobot's directory, an MCAP file) give a sampler the batches of their
/// in-memory reads: the frames a sample takes, its chunk's actions past the episode's end padded, its task.
#[test]
fn datasets_read_on_demand_give_the_batches_of_their_in_memory_reads() -> Result<(), Box<dyn std::error::Error>> {
    let fixture = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures/lerobot_v3/dataset");
    let in_memory = Arc::new(read_lerobot(&fixture, &LeRobotOptions::default())?);
    let dir = tempfile::tempdir()?;
    let mcap = dir.path().join("fixture.mcap");
    write_mcap(&mcap, in_memory.as_ref())?;
    // Chunks of 8 run past the fixture's episodes (5, 8 and 6 frames), so padding is exercised.
    let reference = ChunkSampler::new(in_memory, 8, 5, 11)?;
    let lerobot = Arc::new(LeRobotDataset::open(&fixture, &LeRobotOptions::default())?);
    assert_same_batches(&reference, &ChunkSampler::new(lerobot, 8, 5, 11)?, "LeRobot")?;
    // A cache that keeps one episode: each read of another reads it again.
    let uncached = Arc::new(LeRobotDataset::open(&fixture, &LeRobotOptions { cache_bytes: Some(0), ..Default::default() })?);
    assert_same_batches(&reference, &ChunkSampler::new(uncached, 8, 5, 11)?, "LeRobot, one episode cached")?;
    let on_demand = open_mcap(&mcap, &ReadOptions { fps: None, features: None })?;
    assert_same_batches(&reference, &ChunkSampler::new(on_demand, 8, 5, 11)?, "MCAP")?;
    Ok(())
}

/// A dataset that only answers what a sampler may ask: lengths, tasks and frames, never whole episodes; it
/// records which thread asked about which episode.
struct FramesOnly(InMemoryDataset, std::sync::Mutex<Vec<(std::thread::ThreadId, usize)>>);

impl FramesOnly {
    fn asked(&self, index: usize) {
        self.1.lock().unwrap().push((std::thread::current().id(), index));
    }
}

impl EpisodeDataset for FramesOnly {
    fn features(&self) -> &[Feature] {
        self.0.features()
    }
    fn fps(&self) -> f64 {
        self.0.fps()
    }
    fn num_episodes(&self) -> usize {
        self.0.num_episodes()
    }
    fn episode(&self, index: usize) -> maq_data::Result<Arc<Episode>> {
        panic!("the sampler decoded all of episode {index}")
    }
    fn episode_frames(&self, index: usize) -> maq_data::Result<usize> {
        self.0.episode_frames(index)
    }
    fn episode_task(&self, index: usize) -> maq_data::Result<Option<String>> {
        self.asked(index);
        self.0.episode_task(index)
    }
    fn feature_frames(&self, index: usize, feature: usize, frames: std::ops::Range<usize>) -> maq_data::Result<FrameValues> {
        self.asked(index);
        self.0.feature_frames(index, feature, frames)
    }
}

#[test]
fn the_sampler_reads_frames_not_episodes() -> Result<(), Box<dyn std::error::Error>> {
    let episodes = || vec![episode(0, 3), episode(1, 7)];
    let reference = ChunkSampler::new(Arc::new(InMemoryDataset::new(features(), 50.0, episodes())?), 4, 6, 2)?;
    let frames_only = Arc::new(FramesOnly(InMemoryDataset::new(features(), 50.0, episodes())?, Default::default()));
    let sampler = ChunkSampler::new(frames_only.clone(), 4, 6, 2)?;
    assert_same_batches(&reference, &sampler, "frames only")?;
    assert_eq!(sampler.every_chunk(3)?.len(), reference.every_chunk(3)?.len());
    // A sample's features and task are asked for one after another, so that a dataset caching few episodes
    // reads each sample's episode once: per thread, the episode asked about changes at most once a sample.
    frames_only.1.lock().unwrap().clear();
    sampler.sample(0)?;
    let asked = frames_only.1.lock().unwrap().clone();
    assert_eq!(asked.len(), 6 * (features().len() + 1), "every feature and the task of 6 samples");
    let threads: std::collections::HashSet<_> = asked.iter().map(|(t, _)| *t).collect();
    let runs: usize = threads
        .iter()
        .map(|t| {
            let episodes: Vec<usize> = asked.iter().filter(|(u, _)| u == t).map(|(_, e)| *e).collect();
            1 + episodes.windows(2).filter(|w| w[0] != w[1]).count()
        })
        .sum();
    assert!(runs <= 6, "{runs} runs of the same episode for 6 samples: {asked:?}");
    Ok(())
}

/// A dataset whose `read_samples` leaves out the last sample, or the last feature of every sample.
struct Misreading(InMemoryDataset, bool);

impl EpisodeDataset for Misreading {
    fn features(&self) -> &[Feature] {
        self.0.features()
    }
    fn fps(&self) -> f64 {
        self.0.fps()
    }
    fn num_episodes(&self) -> usize {
        self.0.num_episodes()
    }
    fn episode(&self, index: usize) -> maq_data::Result<Arc<Episode>> {
        self.0.episode(index)
    }
    fn read_samples(&self, samples: &[SampleRead]) -> maq_data::Result<Vec<SampleValues>> {
        let mut read = self.0.read_samples(samples)?;
        if self.1 {
            read.pop();
        } else {
            read.iter_mut().for_each(|s| drop(s.values.pop()));
        }
        Ok(read)
    }
}

#[test]
fn samples_a_dataset_misreads_are_errors_not_panics() -> Result<(), Box<dyn std::error::Error>> {
    for (drops_a_sample, want) in [(true, "samples of"), (false, "features' values")] {
        let dataset = Misreading(InMemoryDataset::new(features(), 50.0, vec![episode(0, 3), episode(1, 7)])?, drops_a_sample);
        let Err(err) = ChunkSampler::new(Arc::new(dataset), 4, 6, 2)?.sample(0) else { panic!("a misread batch was sampled") };
        assert!(err.to_string().contains(want), "{err}");
    }
    Ok(())
}
