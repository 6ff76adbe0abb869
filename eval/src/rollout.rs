//! Rollouts of a policy in the built-in simulator, many episodes in lockstep so that each control step is
//! one batched forward pass; success rates with intervals; and the routing on held-out expert episodes,
//! whose stage labels say how well the dominant query tracks the primitive being executed.

use candle_core::{Device, Tensor};
use maq::{Batch, Feature, Policy};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::Serialize;

use crate::demos::{episode_seed, run_expert, SeedStream, ENV_STATE, STATE, TOP_CAMERA};
use crate::executor::{ChunkExecutor, OpenLoopExecutor, TemporalEnsembler};
use crate::sim::{Env, Observation, Task, ACTION_DIM};
use crate::trace::{RoutingTrace, StageAgreement, TraceRow};
use crate::{Error, Result};

/// How chunks become actions.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub enum Execution {
    /// A chunk every step, averaged with weights `exp(−m·i)` (ACT's temporal ensembling).
    TemporalEnsemble(f64),
    /// The first K actions of each chunk, then a new chunk.
    OpenLoop(usize),
}

impl std::fmt::Display for Execution {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Execution::TemporalEnsemble(m) => write!(f, "temporal ensembling (m = {m})"),
            Execution::OpenLoop(k) => write!(f, "open-loop chunks ({k} actions each)"),
        }
    }
}

impl Execution {
    fn executor(self, chunk_size: usize) -> Result<Box<dyn ChunkExecutor>> {
        Ok(match self {
            Execution::TemporalEnsemble(m) => Box::new(TemporalEnsembler::new(m, chunk_size)?),
            Execution::OpenLoop(k) => Box::new(OpenLoopExecutor::new(chunk_size, k)?),
        })
    }
}

/// The rendered image size the policy's top camera needs, checking that the simulator provides every
/// feature the policy reads.
pub fn sim_inputs(inputs: &[Feature]) -> Result<Option<(usize, usize)>> {
    let mut image = None;
    for f in inputs {
        match f.name.as_str() {
            STATE | ENV_STATE => {
                let want = if f.name == STATE { crate::sim::STATE_DIM } else { crate::sim::ENV_STATE_DIM };
                if f.shape != [want] {
                    return Err(Error::Sim(format!("the policy reads '{}' of shape {:?}; the simulator gives [{want}]", f.name, f.shape)));
                }
            }
            TOP_CAMERA if f.shape.len() == 3 && f.shape[0] == 3 => image = Some((f.shape[1], f.shape[2])),
            // The task's instruction, which every batch carries.
            _ if f.kind == maq::FeatureKind::Language => {}
            _ => {
                return Err(Error::Sim(format!(
                "the policy reads '{}' {:?}, which the built-in simulator does not provide (it gives {STATE}, {ENV_STATE}, {TOP_CAMERA})",
                f.name, f.shape
            )))
            }
        }
    }
    Ok(image)
}

/// A batch of the features `inputs` names from simulator observations (images scaled to [0, 1]), with
/// `task`'s instruction for every observation (what language-conditioned policies read).
pub fn observation_batch(inputs: &[Feature], observations: &[&Observation], task: Task) -> Result<Batch> {
    let b = observations.len();
    let mut batch = Batch::new();
    batch.instructions = vec![task.instruction().to_string(); b];
    for f in inputs.iter().filter(|f| f.kind != maq::FeatureKind::Language) {
        let tensor = match f.name.as_str() {
            STATE => Tensor::from_vec(observations.iter().flat_map(|o| o.state).collect::<Vec<f32>>(), (b, f.shape[0]), &Device::Cpu)?,
            ENV_STATE => {
                Tensor::from_vec(observations.iter().flat_map(|o| o.env_state).collect::<Vec<f32>>(), (b, f.shape[0]), &Device::Cpu)?
            }
            _ => {
                let mut pixels = Vec::with_capacity(b * f.shape.iter().product::<usize>());
                for o in observations {
                    let image =
                        o.image.as_ref().ok_or_else(|| Error::Sim("the policy reads the top camera but rendering is off".into()))?;
                    pixels.extend(image.iter().map(|p| *p as f32 / 255.0));
                }
                Tensor::from_vec(pixels, (b, f.shape[0], f.shape[1], f.shape[2]), &Device::Cpu)?
            }
        };
        batch = batch.with(f.name.clone(), tensor);
    }
    Ok(batch)
}

#[derive(Debug, Clone, Serialize)]
pub struct EpisodeOutcome {
    /// The evaluation seed the episode's initial state was drawn with.
    pub seed: u64,
    pub episode: usize,
    pub env_seed: u64,
    pub max_reward: u8,
    pub success: bool,
    /// The step at which reward 4 was first reached.
    pub success_step: Option<usize>,
}

#[derive(Debug, Clone)]
pub struct RolloutConfig {
    pub task: Task,
    pub episodes: usize,
    pub seed: u64,
    pub execution: Execution,
    /// Episodes stepped together (one batched forward per step).
    pub parallel: usize,
    /// The number the first episode gets in outcomes and traces (keeps several seeds' episodes apart).
    pub first_episode: usize,
}

/// Rolls `policy` out for `cfg.episodes` seeded episodes; every chunk's gates go into `trace`;
/// `progress` gets the number of episodes finished.
pub fn rollout(
    cfg: &RolloutConfig,
    policy: &dyn Policy,
    trace: &mut RoutingTrace,
    progress: &mut dyn FnMut(usize),
) -> Result<Vec<EpisodeOutcome>> {
    let inputs = policy.spec().inputs.clone();
    let image_size = sim_inputs(&inputs)?;
    let mut outcomes = Vec::with_capacity(cfg.episodes);
    let mut first = 0;
    while first < cfg.episodes {
        let group: Vec<usize> = (first..(first + cfg.parallel.max(1)).min(cfg.episodes)).collect();
        let seeds: Vec<u64> = group.iter().map(|&i| episode_seed(SeedStream::Eval, cfg.seed, cfg.task, i)).collect();
        let mut envs: Vec<Env> = seeds.iter().map(|&s| Env::new(cfg.task, s, image_size)).collect();
        let mut executors = group.iter().map(|_| cfg.execution.executor(policy.spec().chunk_size)).collect::<Result<Vec<_>>>()?;
        let mut success_step = vec![None; group.len()];
        for t in 0..cfg.task.episode_len() {
            let needing: Vec<usize> = (0..envs.len()).filter(|&e| executors[e].needs_chunk()).collect();
            if !needing.is_empty() {
                let observations: Vec<Observation> = needing.iter().map(|&e| envs[e].observation()).collect();
                let batch = observation_batch(&inputs, &observations.iter().collect::<Vec<_>>(), cfg.task)?;
                let prediction = policy.predict(&batch)?;
                let chunks = prediction.actions.to_vec3::<f32>()?;
                let gates = prediction.routing.map(|r| r.gates.to_vec2::<f32>()).transpose()?;
                for (j, &e) in needing.iter().enumerate() {
                    executors[e].push_chunk(&chunks[j])?;
                    if let Some(gates) = &gates {
                        trace.push(TraceRow {
                            episode: cfg.first_episode + group[e],
                            step: t,
                            task: cfg.task.name().into(),
                            stage: None,
                            gates: gates[j].clone(),
                        });
                    }
                }
            }
            for (e, env) in envs.iter_mut().enumerate() {
                let action = executors[e].next_action()?;
                let action: [f32; ACTION_DIM] = action.try_into().map_err(|a: Vec<f32>| {
                    Error::Sim(format!("the policy's actions have {} values; the simulator takes {ACTION_DIM}", a.len()))
                })?;
                env.step(&action);
                if env.success() && success_step[e].is_none() {
                    success_step[e] = Some(t);
                }
            }
        }
        for (e, env) in envs.iter().enumerate() {
            outcomes.push(EpisodeOutcome {
                seed: cfg.seed,
                episode: cfg.first_episode + group[e],
                env_seed: seeds[e],
                max_reward: env.max_reward(),
                success: env.success(),
                success_step: success_step[e],
            });
        }
        first += group.len();
        progress(first);
    }
    Ok(outcomes)
}

/// Runs the policy on every frame of `episodes` held-out expert episodes and records its gates with the
/// expert's stage labels (the demonstrations' seeds are never these).
pub fn routing_on_expert_episodes(task: Task, episodes: usize, seed: u64, policy: &dyn Policy, trace: &mut RoutingTrace) -> Result<()> {
    let inputs = policy.spec().inputs.clone();
    let image_size = sim_inputs(&inputs)?;
    for i in 0..episodes {
        let run = run_expert(task, episode_seed(SeedStream::Eval, seed, task, i), image_size);
        let batch = observation_batch(&inputs, &run.observations.iter().collect::<Vec<_>>(), task)?;
        let Some(routing) = policy.predict(&batch)?.routing else { return Ok(()) };
        let gates = routing.gates;
        for (t, g) in gates.to_vec2::<f32>()?.into_iter().enumerate() {
            trace.push(TraceRow { episode: i, step: t, task: task.name().into(), stage: Some(run.stages[t].into()), gates: g });
        }
    }
    Ok(())
}

/// The 95% Wilson score interval of a binomial proportion.
pub fn wilson_interval(successes: usize, n: usize) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let (p, n, z) = (successes as f64 / n as f64, n as f64, 1.959_963_985);
    let denom = 1.0 + z * z / n;
    let center = (p + z * z / (2.0 * n)) / denom;
    let half = z / denom * (p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt();
    ((center - half).max(0.0), (center + half).min(1.0))
}

/// A 95% percentile-bootstrap interval of the mean (2000 resamples, seeded).
pub fn bootstrap_mean_interval(values: &[f64], seed: u64) -> (f64, f64) {
    if values.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let mut rng = StdRng::seed_from_u64(seed);
    let mut means: Vec<f64> = (0..2000)
        .map(|_| (0..values.len()).map(|_| values[rng.random_range(0..values.len())]).sum::<f64>() / values.len() as f64)
        .collect();
    means.sort_by(f64::total_cmp);
    (means[49], means[1949])
}

/// One task's results.
#[derive(Debug, Clone, Serialize)]
pub struct TaskReport {
    pub task: String,
    pub episodes: usize,
    pub successes: usize,
    pub success_rate: f64,
    /// 95% Wilson interval of the success rate.
    pub success_interval: (f64, f64),
    pub mean_max_reward: f64,
    /// 95% bootstrap interval of the mean max reward.
    pub mean_max_reward_interval: (f64, f64),
    /// Episodes by max reward 0..=4.
    pub max_reward_counts: [usize; 5],
    /// Success rate per evaluation seed (seed, episodes, rate), when several seeds were run.
    pub per_seed: Vec<(u64, usize, f64)>,
    /// Dominant query vs expert stage on held-out expert episodes (routed policies only).
    pub stage_agreement: Option<StageAgreement>,
    pub outcomes: Vec<EpisodeOutcome>,
}

impl TaskReport {
    pub fn new(task: Task, outcomes: Vec<EpisodeOutcome>, stage_agreement: Option<StageAgreement>) -> Self {
        let n = outcomes.len();
        let successes = outcomes.iter().filter(|o| o.success).count();
        let rewards: Vec<f64> = outcomes.iter().map(|o| o.max_reward as f64).collect();
        let mut max_reward_counts = [0; 5];
        let mut by_seed: std::collections::BTreeMap<u64, (usize, usize)> = Default::default();
        for o in &outcomes {
            max_reward_counts[o.max_reward.min(4) as usize] += 1;
            let entry = by_seed.entry(o.seed).or_default();
            entry.0 += 1;
            entry.1 += o.success as usize;
        }
        let per_seed = by_seed.into_iter().map(|(seed, (n, k))| (seed, n, k as f64 / n as f64)).collect();
        Self {
            task: task.name().into(),
            episodes: n,
            successes,
            success_rate: if n > 0 { successes as f64 / n as f64 } else { 0.0 },
            success_interval: wilson_interval(successes, n),
            mean_max_reward: rewards.iter().sum::<f64>() / n.max(1) as f64,
            mean_max_reward_interval: bootstrap_mean_interval(&rewards, task as u64),
            max_reward_counts,
            per_seed,
            stage_agreement,
            outcomes,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wilson_interval_matches_the_closed_form() {
        // 40 of 50: p = 0.8; the Wilson interval is (0.670, 0.888).
        let (lo, hi) = wilson_interval(40, 50);
        assert!((lo - 0.6696).abs() < 1e-3 && (hi - 0.8876).abs() < 1e-3, "{lo} {hi}");
        let (lo, hi) = wilson_interval(0, 20);
        assert_eq!(lo, 0.0);
        assert!((hi - 0.1611).abs() < 1e-3, "{hi}");
    }

    #[test]
    fn bootstrap_interval_brackets_the_mean_and_shrinks_with_more_data() {
        let small: Vec<f64> = (0..10).map(|i| (i % 5) as f64).collect();
        let large: Vec<f64> = (0..1000).map(|i| (i % 5) as f64).collect();
        let (a, b) = bootstrap_mean_interval(&small, 1);
        let (c, d) = bootstrap_mean_interval(&large, 1);
        assert!(a < 2.0 && 2.0 < b && c < 2.0 && 2.0 < d);
        assert!(d - c < (b - a) / 5.0);
        assert_eq!(bootstrap_mean_interval(&[3.0; 4], 0), (3.0, 3.0));
    }

    /// A policy that commands the arms to stay where they are: chunk = the current state; gates favour
    /// query 1.
    fn hold_still(inputs: Vec<Feature>) -> crate::FnPolicy<impl Fn(&Batch) -> crate::scripted::ScriptOutput + Send + Sync> {
        crate::FnPolicy::new(inputs, 1, ACTION_DIM, |batch: &Batch| {
            let state = batch.get(STATE)?.clone();
            let b = state.dim(0)?;
            Ok((state.unsqueeze(1)?, Some(Tensor::from_vec([0.2f32, 0.8].repeat(b), (b, 2), &Device::Cpu)?)))
        })
    }

    #[test]
    fn a_policy_that_holds_still_fails_and_its_gates_are_traced() {
        let inputs = crate::demos::sim_features(None).into_iter().filter(|f| f.kind != maq::FeatureKind::Action).collect();
        let policy = hold_still(inputs);
        let cfg = RolloutConfig {
            task: Task::TransferCube,
            episodes: 5,
            seed: 0,
            execution: Execution::OpenLoop(1),
            parallel: 2,
            first_episode: 0,
        };
        let mut trace = RoutingTrace::default();
        let mut done = Vec::new();
        let outcomes = rollout(&cfg, &policy, &mut trace, &mut |n| done.push(n)).unwrap();
        assert_eq!(done, [2, 4, 5]);
        assert_eq!(outcomes.len(), 5);
        assert!(outcomes.iter().all(|o| !o.success && o.max_reward == 0));
        assert_eq!(trace.rows.len(), 5 * Task::TransferCube.episode_len());
        assert!(trace.rows.iter().all(|r| r.dominant() == 1 && r.stage.is_none()));
        let report = TaskReport::new(Task::TransferCube, outcomes, None);
        assert_eq!((report.successes, report.max_reward_counts), (0, [5, 0, 0, 0, 0]));

        let mut labelled = RoutingTrace::default();
        routing_on_expert_episodes(Task::TransferCube, 2, 0, &policy, &mut labelled).unwrap();
        assert_eq!(labelled.rows.len(), 2 * Task::TransferCube.episode_len());
        assert_eq!(labelled.rows[0].stage.as_deref(), Some("approach"));
        // One query for every stage: no information about the stage.
        assert_eq!(labelled.stage_agreement(|_| true).unwrap().nmi, 0.0);
    }

    #[test]
    fn features_the_simulator_lacks_are_named() {
        let f = Feature { name: "observation.images.wrist".into(), kind: maq::FeatureKind::Visual, shape: vec![3, 8, 8] };
        assert!(sim_inputs(&[f]).unwrap_err().to_string().contains("observation.images.wrist"));
    }
}
