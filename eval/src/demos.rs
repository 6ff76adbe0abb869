//! Expert demonstrations from the built-in simulator, as a `maq-data` dataset: per step the observation,
//! the expert's action, its stage label, and the task instruction per episode.

use maq::{Feature, FeatureKind};
use maq_data::{Episode, FrameValues, InMemoryDataset};

use crate::sim::{Env, Expert, Observation, Task, ACTION_DIM, ENV_STATE_DIM, STATE_DIM};
use crate::Result;

pub const STATE: &str = "observation.state";
pub const ENV_STATE: &str = "observation.environment_state";
pub const TOP_CAMERA: &str = "observation.images.top";
pub const ACTION: &str = "action";

/// The features of simulator episodes, with the top camera when images are rendered.
pub fn sim_features(image_size: Option<(usize, usize)>) -> Vec<Feature> {
    let mut features = vec![
        Feature { name: STATE.into(), kind: FeatureKind::State, shape: vec![STATE_DIM] },
        Feature { name: ENV_STATE.into(), kind: FeatureKind::Env, shape: vec![ENV_STATE_DIM] },
    ];
    if let Some((h, w)) = image_size {
        features.push(Feature { name: TOP_CAMERA.into(), kind: FeatureKind::Visual, shape: vec![3, h, w] });
    }
    features.push(Feature { name: ACTION.into(), kind: FeatureKind::Action, shape: vec![ACTION_DIM] });
    features
}

/// Which stream of initial states a seed draws from: demonstrations and evaluation never share one.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SeedStream {
    Demos = 1,
    Eval = 2,
}

/// The environment seed of episode `index` of `task` (SplitMix64 over the inputs, so nearby seeds give
/// unrelated initial states).
pub fn episode_seed(stream: SeedStream, seed: u64, task: Task, index: usize) -> u64 {
    let mut z = seed
        .wrapping_mul(0x9e37_79b9_7f4a_7c15)
        .wrapping_add((stream as u64) << 56)
        .wrapping_add((task as u64) << 48)
        .wrapping_add(index as u64);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

#[derive(Debug, Clone)]
pub struct DemoConfig {
    pub tasks: Vec<Task>,
    pub episodes_per_task: usize,
    pub seed: u64,
    pub image_size: Option<(usize, usize)>,
}

/// The largest camera side [`DemoConfig::validate`] accepts, in pixels.
pub const MAX_IMAGE_SIDE: usize = 4096;
/// The most episodes per task.
pub const MAX_EPISODES_PER_TASK: usize = 100_000;
/// The most camera bytes one generation may hold in memory (demos are kept in memory until written).
pub const MAX_IMAGE_BYTES: u64 = 32 << 30;

impl DemoConfig {
    /// Sizes a generation can run with: at least one task and episode, camera sides in
    /// `1..=`[`MAX_IMAGE_SIDE`], and all the episodes' images within [`MAX_IMAGE_BYTES`] (they stay in
    /// memory until the dataset is written) — checked before anything is simulated or allocated.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(crate::Error::Sim(format!("demo generation: {m}")));
        if self.tasks.is_empty() || !(1..=MAX_EPISODES_PER_TASK).contains(&self.episodes_per_task) {
            return bad(format!(
                "need at least one task and 1..={MAX_EPISODES_PER_TASK} episodes per task, got {} tasks × {}",
                self.tasks.len(),
                self.episodes_per_task
            ));
        }
        let Some((h, w)) = self.image_size else { return Ok(()) };
        if !(1..=MAX_IMAGE_SIDE).contains(&h) || !(1..=MAX_IMAGE_SIDE).contains(&w) {
            return bad(format!("camera image {h}x{w}: each side must be between 1 and {MAX_IMAGE_SIDE} pixels"));
        }
        let frames: u64 = self.tasks.iter().map(|t| (self.episodes_per_task * t.episode_len()) as u64).sum();
        let bytes = frames.saturating_mul(3 * h as u64 * w as u64);
        if bytes > MAX_IMAGE_BYTES {
            return bad(format!(
                "{frames} frames of {h}x{w} camera images are {:.1} GiB, over the {} GiB held in memory: fewer episodes or smaller images",
                bytes as f64 / (1u64 << 30) as f64,
                MAX_IMAGE_BYTES >> 30
            ));
        }
        Ok(())
    }
}

/// How generation went: per task, successful episodes kept over attempts.
#[derive(Debug, Clone, PartialEq)]
pub struct DemoSummary {
    pub per_task: Vec<(Task, usize, usize)>,
}

/// One expert episode as simulated: what it saw, did, and in which stage.
pub struct ExpertRun {
    pub task: Task,
    pub observations: Vec<Observation>,
    pub actions: Vec<[f32; ACTION_DIM]>,
    pub stages: Vec<&'static str>,
    pub success: bool,
}

/// Runs the expert on one seeded episode.
pub fn run_expert(task: Task, env_seed: u64, image_size: Option<(usize, usize)>) -> ExpertRun {
    let mut env = Env::new(task, env_seed, image_size);
    let mut expert = Expert::new(&env, env_seed);
    let n = task.episode_len();
    let (mut observations, mut actions, mut stages) = (Vec::with_capacity(n), Vec::with_capacity(n), Vec::with_capacity(n));
    for _ in 0..n {
        observations.push(env.observation());
        let (action, stage) = expert.act(&env);
        env.step(&action);
        actions.push(action);
        stages.push(stage);
    }
    ExpertRun { task, observations, actions, stages, success: env.success() }
}

impl ExpertRun {
    /// The episode a dataset stores (with the top camera when it was rendered).
    pub fn into_episode(self) -> Episode {
        let obs = &self.observations;
        let mut values = vec![
            (STATE.to_string(), FrameValues::F32(obs.iter().flat_map(|o| o.state).collect())),
            (ENV_STATE.to_string(), FrameValues::F32(obs.iter().flat_map(|o| o.env_state).collect())),
        ];
        if obs.iter().all(|o| o.image.is_some()) && !obs.is_empty() {
            values.push((TOP_CAMERA.to_string(), FrameValues::U8(obs.iter().flat_map(|o| o.image.iter().flatten().copied()).collect())));
        }
        values.push((ACTION.to_string(), FrameValues::F32(self.actions.iter().flatten().copied().collect())));
        Episode {
            frames: obs.len(),
            task: Some(self.task.instruction().to_string()),
            stages: Some(self.stages.iter().map(|s| s.to_string()).collect()),
            values,
        }
    }
}

/// `episodes_per_task` successful expert episodes per task (failed attempts are skipped and counted);
/// `progress` is called after each kept episode.
pub fn generate_demos(cfg: &DemoConfig, progress: &mut dyn FnMut()) -> Result<(InMemoryDataset, DemoSummary)> {
    cfg.validate()?;
    let mut episodes = Vec::new();
    let mut per_task = Vec::new();
    for &task in &cfg.tasks {
        let (mut kept, mut attempts) = (0, 0);
        while kept < cfg.episodes_per_task {
            if attempts >= 2 * cfg.episodes_per_task + 10 {
                return Err(crate::Error::Sim(format!("the {} expert failed {} of {attempts} attempts", task.name(), attempts - kept)));
            }
            let run = run_expert(task, episode_seed(SeedStream::Demos, cfg.seed, task, attempts), cfg.image_size);
            attempts += 1;
            if run.success {
                episodes.push(run.into_episode());
                kept += 1;
                progress();
            }
        }
        per_task.push((task, kept, attempts));
    }
    let dataset = InMemoryDataset::new(sim_features(cfg.image_size), crate::sim::FPS, episodes)?;
    Ok((dataset, DemoSummary { per_task }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use maq_data::EpisodeDataset;

    #[test]
    fn demos_carry_observations_actions_stages_and_instructions() {
        let cfg = DemoConfig { tasks: Task::ALL.to_vec(), episodes_per_task: 2, seed: 4, image_size: Some((16, 20)) };
        let mut count = 0;
        let (ds, summary) = generate_demos(&cfg, &mut || count += 1).unwrap();
        assert_eq!((ds.num_episodes(), count), (4, 4));
        assert_eq!(summary.per_task.iter().map(|(_, kept, _)| kept).sum::<usize>(), 4);
        let ep = ds.episode(3).unwrap();
        assert_eq!(ep.task.as_deref(), Some(Task::Insertion.instruction()));
        let stages = ep.stages.as_ref().unwrap();
        assert_eq!(stages.first().map(String::as_str), Some("approach"));
        assert_eq!(stages.last().map(String::as_str), Some("insert"));
        // The action moves the state: the right arm's x target at step 10 is ahead of where it is.
        let (FrameValues::F32(state), FrameValues::F32(action)) = (&ep.values[0].1, &ep.values[3].1) else { panic!("f32 vectors") };
        assert_ne!(state[10 * STATE_DIM + 4], action[10 * ACTION_DIM + 4]);
        // Same seed, same demos; another seed, other initial states.
        let (again, _) = generate_demos(&cfg, &mut || {}).unwrap();
        assert_eq!(again.episode(3).unwrap().values, ep.values);
        let other = generate_demos(&DemoConfig { seed: 5, ..cfg }, &mut || {}).unwrap().0;
        assert_ne!(other.episode(3).unwrap().values, ep.values);
    }

    /// `data generate --image 100000x100000` asked for 30 GB per frame before anything was checked.
    #[test]
    fn absurd_generation_sizes_are_refused_before_simulating() {
        let cfg = DemoConfig { tasks: vec![Task::TransferCube], episodes_per_task: 1, seed: 0, image_size: Some((100_000, 100_000)) };
        let e = generate_demos(&cfg, &mut || panic!("nothing is generated")).unwrap_err().to_string();
        assert!(e.contains("100000x100000") && e.contains("4096"), "{e}");
        let many = DemoConfig { episodes_per_task: 50_000, image_size: Some((2048, 2048)), ..cfg.clone() };
        assert!(many.validate().unwrap_err().to_string().contains("GiB"));
        assert!(DemoConfig { episodes_per_task: 0, ..cfg.clone() }.validate().is_err());
        assert!(DemoConfig { episodes_per_task: usize::MAX, image_size: None, ..cfg.clone() }.validate().is_err());
        assert!(DemoConfig { image_size: Some((480, 640)), ..cfg }.validate().is_ok());
    }
}
