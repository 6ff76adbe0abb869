//! The training loop, written once against [`Policy`] and [`BatchSource`]: AdamW with the policy's parameter
//! groups, LR schedule, gradient clipping, a metrics CSV, atomic periodic checkpoints and exact resume.
//!
//! Output directory layout:
//! - `metrics.csv`: one row per step (`step, loss, <loss terms>, lr_factor, grad_norm, seconds`, and with a
//!   [`Validation`] set `val_l1`, filled on the steps it was measured);
//! - `checkpoints/step_<N>/`: the policy as [`Policy::save`] writes it, `optimizer.safetensors` and
//!   `trainer_state.json`; `checkpoints/LATEST` names the newest one.
//!
//! A resumed run reproduces an uninterrupted one exactly: batches and every random draw are functions of
//! (seed, step), and the optimizer state is saved with the weights. With a data-parallel group
//! ([`Trainer::with_group`]) the ranks share each step's micro-batches and sum their gradients; rank 0
//! alone writes metrics and checkpoints and measures the validation set. A fresh run never writes into a
//! directory that holds another run, and a resumed one refuses settings that differ from the run's.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::backprop::GradStore;
use candle_core::Device;
use serde::{Deserialize, Serialize};

use crate::nn::cpu::on_pool;
use crate::parallel::{broadcast_vars, mean_scalars, sum_gradients, ProcessGroup};
use crate::policy::{Batch, BatchSource, Mode, Policy};
use crate::schedule::LrSchedule;
use crate::train::AdamWConfig;
use crate::train::{clip_grad_norm, AdamW, ParamGroup};
use crate::{Error, Result};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainerConfig {
    pub steps: usize,
    pub seed: u64,
    /// Learning rate of every group not named in `group_lr`.
    pub lr: f64,
    /// Per-group learning rates by [`crate::TrainableGroup`] name (ACT: `backbone` → `lr_backbone`).
    #[serde(default)]
    pub group_lr: BTreeMap<String, f64>,
    pub weight_decay: f64,
    /// Per-group weight decay by group name, for groups that differ from `weight_decay`.
    #[serde(default)]
    pub group_weight_decay: BTreeMap<String, f64>,
    #[serde(default)]
    pub adam: AdamWConfig,
    /// Global gradient-norm clip (ACT: 10).
    pub grad_clip_norm: Option<f64>,
    #[serde(default)]
    pub lr_schedule: LrSchedule,
    /// Save a checkpoint every this many steps (and always after the last step); 0 = only at the end.
    pub checkpoint_every: usize,
    /// Micro-batches per optimizer step and process: their gradients add up (each loss scaled by 1/(grad_accum ×
    /// world size)), so one step sees `grad_accum × world size × batch` samples at the memory of one batch.
    /// Micro-batch `m` of step `s` on rank `r` of `w` is the source's batch `(s · grad_accum + m) · w + r`,
    /// its random draws seeded by `m · w + r`: a step of `w` ranks is the step of one process with
    /// `grad_accum × w` micro-batches.
    #[serde(default = "one")]
    pub grad_accum: usize,
    /// What defines the run besides the policy's own config (batch size, dataset, query choice, ...):
    /// recorded with every checkpoint, and a resumed run must have the same.
    #[serde(default)]
    pub settings: BTreeMap<String, String>,
}

fn one() -> usize {
    1
}

/// What one step did.
#[derive(Debug, Clone)]
pub struct StepReport {
    pub step: usize,
    pub loss: f32,
    pub terms: Vec<(String, f32)>,
    pub lr_factor: f64,
    pub grad_norm: f64,
    pub seconds: f64,
    /// Set when this step wrote a checkpoint.
    pub checkpoint: Option<PathBuf>,
    /// The validation L1 after this step, when it was measured ([`Validation`]).
    pub val_l1: Option<f64>,
}

/// A held-out set the trainer measures every `every` steps and after the last: the mean of the policy's
/// `l1` loss term over `batches` in inference mode (no dropout, no CVAE posterior, the final router
/// temperature), each batch weighted by its size. Fixed batches (e.g. `ChunkSampler::every_chunk` of
/// held-out episodes) make the value comparable from step to step and across runs.
pub struct Validation {
    pub batches: Vec<Batch>,
    pub every: usize,
}

impl Validation {
    fn check(&self) -> Result<()> {
        if self.every == 0 {
            return Err(Error::Config("validation needs a positive interval (every N steps)".into()));
        }
        if self.batches.is_empty() {
            return Err(Error::Config("the validation set has no batches".into()));
        }
        Ok(())
    }

    /// The validation L1 of `policy`.
    pub fn l1(&self, policy: &dyn Policy) -> Result<f64> {
        let (mut sum, mut count) = (0f64, 0usize);
        for batch in &self.batches {
            let batch = policy.spec().select(batch.clone());
            let out = on_pool(policy.device(), || policy.forward(&batch, Mode::Eval))?;
            let l1 = out.losses.iter().find(|(n, _)| n == "l1").ok_or_else(|| {
                let names: Vec<&str> = out.losses.iter().map(|(n, _)| n.as_str()).collect();
                Error::Config(format!("validation needs an 'l1' loss term, but this policy's inference pass gives {names:?} (does the validation set carry actions?)"))
            })?;
            let n = out.actions.dim(0)?;
            sum += l1.1.to_dtype(candle_core::DType::F64)?.to_scalar::<f64>()? * n as f64;
            count += n;
        }
        Ok(sum / count as f64)
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
struct TrainerState {
    step: usize,
    seed: u64,
    #[serde(default)]
    settings: BTreeMap<String, String>,
}

/// What one optimizer step measured: the loss, its named terms, the gradient norm before clipping.
type StepValues = (f32, Vec<(String, f32)>, f64);

/// How a run starts.
pub enum Start {
    /// A new run of this policy; the output directory must not hold another run.
    Fresh(Box<dyn Policy>),
    /// The run in the output directory continues from its newest checkpoint ([`latest_checkpoint`]), with
    /// the policy its backbone loaded from there; the optimizer state and step come from the checkpoint.
    Resume(Box<dyn Policy>),
}

pub struct Trainer {
    cfg: TrainerConfig,
    out: PathBuf,
    device: Device,
    validation: Option<Validation>,
    group: Option<Box<dyn ProcessGroup>>,
}

const OPTIMIZER_FILE: &str = "optimizer.safetensors";
const STATE_FILE: &str = "trainer_state.json";
const METRICS_FILE: &str = "metrics.csv";

/// The newest checkpoint a training run wrote into `out` (`checkpoints/LATEST`): (steps done, directory).
pub fn latest_checkpoint(out: &Path) -> Result<Option<(usize, PathBuf)>> {
    let checkpoints = out.join("checkpoints");
    let latest = checkpoints.join("LATEST");
    if !latest.is_file() {
        return Ok(None);
    }
    let name = std::fs::read_to_string(&latest).map_err(|e| Error::io(&latest, e))?;
    let name = name.trim();
    if name.is_empty() || name.contains(['/', '\\']) || name.starts_with('.') {
        return Err(Error::file(&latest, format!("names no checkpoint ({name:?}); it should hold a directory name like step_00001000")));
    }
    let dir = checkpoints.join(name);
    if !dir.is_dir() {
        return Err(Error::file(&latest, format!("names {name}, but {} does not exist", dir.display())));
    }
    let state: TrainerState = crate::io::read_json(&dir.join(STATE_FILE))?;
    Ok(Some((state.step, dir)))
}

/// Whether `out` holds (part of) a training run: checkpoints or metrics.
pub fn holds_run(out: &Path) -> bool {
    out.join("checkpoints").exists() || out.join(METRICS_FILE).exists()
}

impl Trainer {
    pub fn new(cfg: TrainerConfig, out: &Path, device: &Device) -> Result<Self> {
        if cfg.steps == 0 {
            return Err(Error::Config("training needs at least one step".into()));
        }
        if !(cfg.lr > 0.0 && cfg.lr.is_finite()) {
            return Err(Error::Config(format!("the learning rate must be a finite number above 0, not {}", cfg.lr)));
        }
        if let Some((group, lr)) = cfg.group_lr.iter().find(|(_, lr)| !(**lr >= 0.0 && lr.is_finite())) {
            return Err(Error::Config(format!(
                "parameter group '{group}': the learning rate must be a finite number of 0 or more, not {lr}"
            )));
        }
        if !(cfg.weight_decay >= 0.0 && cfg.weight_decay.is_finite()) {
            return Err(Error::Config(format!("the weight decay must be a finite number of 0 or more, not {}", cfg.weight_decay)));
        }
        if cfg.grad_accum == 0 {
            return Err(Error::Config("grad_accum must be at least 1".into()));
        }
        if cfg.grad_clip_norm.is_some_and(|c| !(c > 0.0)) {
            return Err(Error::Config("grad_clip_norm must be positive".into()));
        }
        if cfg.group_weight_decay.values().any(|wd| !(*wd >= 0.0))
            || !(cfg.adam.eps > 0.0)
            || !(0.0..1.0).contains(&cfg.adam.beta1)
            || !(0.0..1.0).contains(&cfg.adam.beta2)
        {
            return Err(Error::Config(format!(
                "weight decays must be non-negative, AdamW's betas in [0, 1) and eps positive (group weight decays {:?}, {:?})",
                cfg.group_weight_decay, cfg.adam
            )));
        }
        cfg.lr_schedule.validate()?;
        Ok(Self { cfg, out: out.to_path_buf(), device: device.clone(), validation: None, group: None })
    }

    /// Trains as one rank of a data-parallel `group`: every rank runs the same trainer on the same data
    /// source, takes its share of each step's micro-batches ([`TrainerConfig::grad_accum`]), and starts from
    /// rank 0's weights. Only rank 0 writes into the output directory and validates.
    pub fn with_group(mut self, group: Box<dyn ProcessGroup>) -> Self {
        self.group = Some(group);
        self
    }

    /// (rank, world size); (0, 1) without a group.
    fn rank_and_world(&self) -> (usize, usize) {
        self.group.as_ref().map_or((0, 1), |g| (g.rank(), g.world_size()))
    }

    fn writes(&self) -> bool {
        self.rank_and_world().0 == 0
    }

    /// Measures `validation` during the run (a `val_l1` column in metrics.csv and in the step reports).
    pub fn with_validation(mut self, validation: Validation) -> Result<Self> {
        validation.check()?;
        self.validation = Some(validation);
        Ok(self)
    }

    fn checkpoints(&self) -> PathBuf {
        self.out.join("checkpoints")
    }

    /// The newest checkpoint: (steps done, directory).
    pub fn latest_checkpoint(&self) -> Result<Option<(usize, PathBuf)>> {
        latest_checkpoint(&self.out)
    }

    fn save_checkpoint(&self, policy: &dyn Policy, opt: &AdamW, step: usize) -> Result<PathBuf> {
        let name = format!("step_{step:08}");
        let root = self.checkpoints();
        let tmp = root.join(format!(".tmp-{name}"));
        let dir = root.join(&name);
        let _ = std::fs::remove_dir_all(&tmp);
        std::fs::create_dir_all(&tmp).map_err(|e| Error::io(&tmp, e))?;
        policy.save(&tmp)?;
        crate::io::save_safetensors(&opt.state_tensors()?, &tmp.join(OPTIMIZER_FILE))?;
        crate::io::write_json(&TrainerState { step, seed: self.cfg.seed, settings: self.cfg.settings.clone() }, &tmp.join(STATE_FILE))?;
        if dir.exists() {
            std::fs::remove_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
        }
        // The checkpoint appears whole or not at all; LATEST moves only once it is complete.
        std::fs::rename(&tmp, &dir).map_err(|e| Error::io(&dir, e))?;
        crate::io::write_atomic(&root.join("LATEST"), name.as_bytes())?;
        Ok(dir)
    }

    /// Opens `metrics.csv`, keeping on resume only the rows of steps before `start`.
    fn metrics_file(&self, start: usize) -> Result<std::fs::File> {
        let path = self.out.join(METRICS_FILE);
        let kept = if start > 0 && path.is_file() {
            let text = std::fs::read_to_string(&path).map_err(|e| Error::io(&path, e))?;
            let mut lines = text.lines();
            let mut kept: Vec<&str> = lines.next().into_iter().collect();
            kept.extend(lines.filter(|l| l.split(',').next().and_then(|s| s.parse::<usize>().ok()).is_some_and(|s| s < start)));
            kept.join("\n") + "\n"
        } else {
            String::new()
        };
        crate::io::write_atomic(&path, kept.as_bytes())?;
        std::fs::OpenOptions::new().append(true).open(&path).map_err(|e| Error::io(&path, e))
    }

    /// One optimizer step at `step`: the micro-batches' gradients summed, clipped and applied. Returns the
    /// loss, its terms and the gradient norm before clipping.
    fn step(
        &self,
        policy: &dyn Policy,
        opt: &mut AdamW,
        vars: &[candle_core::Var],
        data: &mut dyn BatchSource,
        step: usize,
    ) -> Result<StepValues> {
        let accum = self.cfg.grad_accum;
        let (rank, world) = self.rank_and_world();
        let share = (accum * world) as f64;
        let mut grads: Option<GradStore> = None;
        let mut loss = 0f32;
        let mut terms: Vec<(String, f32)> = Vec::new();
        for micro in 0..accum {
            let slot = micro * world + rank;
            let batch = policy.spec().select(data.batch(step * accum * world + slot)?);
            // Micro-batches after the first draw their dropout from a seed of their own.
            let seed = self.cfg.seed.wrapping_add((slot as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
            let (out, total, g) = on_pool(policy.device(), || -> Result<_> {
                let out = policy.forward(&batch, Mode::Train { step, seed })?;
                let total = out.total_loss()?;
                let scaled = if share == 1.0 { total.clone() } else { (&total / share)? };
                let g = scaled.backward()?;
                Ok((out, total, g))
            })?;
            grads = Some(match grads {
                None => g,
                Some(mut acc) => {
                    for var in vars {
                        if let Some(new) = g.get(var.as_tensor()) {
                            let sum = match acc.get(var.as_tensor()) {
                                Some(old) => (old + new)?,
                                None => new.clone(),
                            };
                            acc.insert(var.as_tensor(), sum);
                        }
                    }
                    acc
                }
            });
            loss += total.to_dtype(candle_core::DType::F32)?.to_scalar::<f32>()? / accum as f32;
            for (i, (n, t)) in out.losses.iter().enumerate() {
                let v = t.to_dtype(candle_core::DType::F32)?.to_scalar::<f32>()? / accum as f32;
                match terms.get_mut(i) {
                    Some((_, acc)) => *acc += v,
                    None => terms.push((n.clone(), v)),
                }
            }
        }
        let mut grads = grads.expect("grad_accum ≥ 1");
        if let Some(group) = &self.group {
            sum_gradients(group.as_ref(), &mut grads, vars)?;
            // Every rank reports (and checks) the step's mean loss over all its micro-batches.
            let local: Vec<f32> = std::iter::once(loss).chain(terms.iter().map(|(_, v)| *v)).collect();
            let mean = mean_scalars(group.as_ref(), &local)?;
            loss = mean[0];
            terms.iter_mut().zip(&mean[1..]).for_each(|((_, v), m)| *v = *m);
        }
        let (max_norm, lr_factor) = (self.cfg.grad_clip_norm.unwrap_or(f64::INFINITY), self.cfg.lr_schedule.factor(step));
        let grad_norm = on_pool(policy.device(), || -> Result<_> {
            let grad_norm = clip_grad_norm(&mut grads, vars, max_norm)?;
            opt.step(&grads, lr_factor)?;
            Ok(grad_norm)
        })?;
        if !loss.is_finite() {
            return Err(Error::Diverged(format!("step {step}: the loss is {loss}; lower the learning rate or check the data")));
        }
        Ok((loss, terms, grad_norm))
    }

    /// The policy and step a run starts from: a fresh one at 0 (refused where another run is), or the
    /// newest checkpoint's, checked against this run's seed and settings.
    fn start(&self, start: Start) -> Result<(Box<dyn Policy>, usize, Option<PathBuf>)> {
        match start {
            Start::Fresh(policy) => {
                if holds_run(&self.out) {
                    return Err(Error::Config(format!(
                        "{} already holds a training run (checkpoints/, metrics.csv): resume it, move it aside, or train into another directory",
                        self.out.display()
                    )));
                }
                Ok((policy, 0, None))
            }
            Start::Resume(policy) => {
                let (step, dir) = self
                    .latest_checkpoint()?
                    .ok_or_else(|| Error::Config(format!("--resume: no checkpoint in {}", self.checkpoints().display())))?;
                let state: TrainerState = crate::io::read_json(&dir.join(STATE_FILE))?;
                if state.seed != self.cfg.seed {
                    return Err(Error::Config(format!("{} was trained with seed {}, not {}", dir.display(), state.seed, self.cfg.seed)));
                }
                let differences: Vec<String> = self
                    .cfg
                    .settings
                    .iter()
                    .filter_map(|(k, now)| match state.settings.get(k) {
                        Some(was) if was != now => Some(format!("{k} was {was}, now {now}")),
                        _ => None,
                    })
                    .collect();
                if !differences.is_empty() {
                    return Err(Error::Config(format!(
                        "--resume: {} was trained with other settings ({}); resume with the run's settings or start a new run",
                        dir.display(),
                        differences.join("; ")
                    )));
                }
                Ok((policy, step, Some(dir)))
            }
        }
    }

    /// Trains from `start` on `data` to `cfg.steps`, reporting every step; returns the trained policy.
    /// Each batch is first reduced to what the policy reads ([`crate::PolicySpec::select`]).
    pub fn run(&self, start: Start, data: &mut dyn BatchSource, on_step: &mut dyn FnMut(&StepReport)) -> Result<Box<dyn Policy>> {
        let (policy, start, resumed_from) = self.start(start)?;
        if self.writes() {
            std::fs::create_dir_all(&self.out).map_err(|e| Error::io(&self.out, e))?;
        }
        let groups = policy.trainable_groups();
        for name in self.cfg.group_lr.keys().chain(self.cfg.group_weight_decay.keys()) {
            if !groups.iter().any(|g| &g.name == name) {
                let have: Vec<&str> = groups.iter().map(|g| g.name.as_str()).collect();
                return Err(Error::Config(format!("a learning rate or weight decay is set for parameter group '{name}', which this policy does not have (its groups: {have:?})")));
            }
        }
        let groups = groups
            .into_iter()
            .map(|g| ParamGroup {
                lr: self.cfg.group_lr.get(&g.name).copied().unwrap_or(self.cfg.lr),
                weight_decay: self.cfg.group_weight_decay.get(&g.name).copied().unwrap_or(self.cfg.weight_decay),
                name: g.name,
                vars: g.vars,
            })
            .collect();
        let mut opt = AdamW::new(groups, self.cfg.adam)?;
        if let Some(dir) = &resumed_from {
            opt.load_state_tensors(&crate::io::load_safetensors(&dir.join(OPTIMIZER_FILE), &self.device)?)?;
        }
        let vars = opt.vars();
        if let Some(group) = &self.group {
            // Ranks built or loaded the same weights; the broadcast makes sure of it (a fresh build on
            // another device could round differently).
            broadcast_vars(group.as_ref(), &vars)?;
        }
        // Opened once the first step has succeeded, so that a run that fails at once leaves no run behind.
        let mut metrics: Option<std::fs::File> = None;
        let metrics_path = self.out.join(METRICS_FILE);
        for step in start..self.cfg.steps {
            let t0 = Instant::now();
            let (loss, terms, grad_norm) = self.step(policy.as_ref(), &mut opt, &vars, data, step)?;
            let lr_factor = self.cfg.lr_schedule.factor(step);
            let done = step + 1;
            if !self.writes() {
                let seconds = t0.elapsed().as_secs_f64();
                on_step(&StepReport { step, loss, terms, lr_factor, grad_norm, seconds, checkpoint: None, val_l1: None });
                continue;
            }
            let file = match &mut metrics {
                Some(file) => file,
                None => metrics.insert(self.metrics_file(start)?),
            };
            if file.metadata().map(|m| m.len() == 0).unwrap_or(false) {
                let header: Vec<String> = ["step", "loss"]
                    .iter()
                    .map(|s| s.to_string())
                    .chain(terms.iter().map(|(n, _)| n.clone()))
                    .chain(["lr_factor", "grad_norm", "seconds"].iter().map(|s| s.to_string()))
                    .chain(self.validation.as_ref().map(|_| "val_l1".to_string()))
                    .collect();
                writeln!(file, "{}", header.join(",")).map_err(|e| Error::io(&metrics_path, e))?;
            }
            let seconds = t0.elapsed().as_secs_f64();
            let val_l1 = match &self.validation {
                Some(v) if done % v.every == 0 || done == self.cfg.steps => Some(v.l1(policy.as_ref())?),
                _ => None,
            };
            let row: Vec<String> = [step.to_string(), loss.to_string()]
                .into_iter()
                .chain(terms.iter().map(|(_, v)| v.to_string()))
                .chain([lr_factor.to_string(), grad_norm.to_string(), format!("{seconds:.4}")])
                .chain(self.validation.as_ref().map(|_| val_l1.map(|v| v.to_string()).unwrap_or_default()))
                .collect();
            writeln!(file, "{}", row.join(",")).map_err(|e| Error::io(&metrics_path, e))?;
            let checkpoint = if done == self.cfg.steps || (self.cfg.checkpoint_every > 0 && done % self.cfg.checkpoint_every == 0) {
                file.flush().map_err(|e| Error::io(&metrics_path, e))?;
                Some(self.save_checkpoint(policy.as_ref(), &opt, done)?)
            } else {
                None
            };
            on_step(&StepReport { step, loss, terms, lr_factor, grad_norm, seconds, checkpoint, val_l1 });
        }
        if let Some(group) = &self.group {
            // No rank returns before rank 0 has written the last checkpoint.
            group.all_reduce_sum(&candle_core::Tensor::zeros(1, candle_core::DType::F32, &Device::Cpu)?)?;
        }
        Ok(policy)
    }
}
