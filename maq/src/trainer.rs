//! The training loop, written once against [`Policy`] and [`BatchSource`]: AdamW with the policy's parameter
//! groups, LR schedule, gradient clipping, a metrics CSV, atomic periodic checkpoints and exact resume.
//!
//! Output directory layout:
//! - `metrics.csv`: one row per step (`step, loss, <loss terms>, lr_factor, grad_norm, seconds`);
//! - `checkpoints/step_<N>/`: the policy as [`Policy::save`] writes it, `optimizer.safetensors` and
//!   `trainer_state.json`; `checkpoints/LATEST` names the newest one.
//!
//! A resumed run reproduces an uninterrupted one exactly: batches and every random draw are functions of
//! (seed, step), and the optimizer state is saved with the weights.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::backprop::GradStore;
use candle_core::Device;
use serde::{Deserialize, Serialize};

use crate::policy::{BatchSource, Mode, Policy};
use crate::schedule::LrSchedule;
use crate::train::{clip_grad_norm, AdamW, AdamWConfig, ParamGroup};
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
    /// Global gradient-norm clip (ACT: 10).
    pub grad_clip_norm: Option<f64>,
    #[serde(default)]
    pub lr_schedule: LrSchedule,
    /// Save a checkpoint every this many steps (and always after the last step); 0 = only at the end.
    pub checkpoint_every: usize,
    /// Micro-batches per optimizer step: their gradients add up (each loss scaled by 1/grad_accum), so one
    /// step sees `grad_accum × batch` samples at the memory of one batch. Micro-batch `m` of step `s` is the
    /// source's batch `s · grad_accum + m`.
    #[serde(default = "one")]
    pub grad_accum: usize,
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
}

#[derive(Debug, Clone, Serialize, Deserialize)]
struct TrainerState {
    step: usize,
    seed: u64,
}

pub struct Trainer {
    cfg: TrainerConfig,
    out: PathBuf,
    device: Device,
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
    let dir = checkpoints.join(name.trim());
    let state: TrainerState = crate::io::read_json(&dir.join(STATE_FILE))?;
    Ok(Some((state.step, dir)))
}

impl Trainer {
    pub fn new(cfg: TrainerConfig, out: &Path, device: &Device) -> Result<Self> {
        if cfg.steps == 0 {
            return Err(Error::Config("training needs at least one step".into()));
        }
        if !(cfg.lr > 0.0) || cfg.group_lr.values().any(|lr| !(*lr >= 0.0)) || !(cfg.weight_decay >= 0.0) {
            return Err(Error::Config(format!("learning rates must be positive and weight decay non-negative ({cfg:?})")));
        }
        if cfg.grad_accum == 0 {
            return Err(Error::Config("grad_accum must be at least 1".into()));
        }
        if cfg.grad_clip_norm.is_some_and(|c| !(c > 0.0)) {
            return Err(Error::Config("grad_clip_norm must be positive".into()));
        }
        cfg.lr_schedule.validate()?;
        Ok(Self { cfg, out: out.to_path_buf(), device: device.clone() })
    }

    fn checkpoints(&self) -> PathBuf {
        self.out.join("checkpoints")
    }

    /// The newest checkpoint: (steps done, directory).
    pub fn latest_checkpoint(&self) -> Result<Option<(usize, PathBuf)>> {
        latest_checkpoint(&self.out)
    }

    fn save_checkpoint<P: Policy>(&self, policy: &P, opt: &AdamW, step: usize) -> Result<PathBuf> {
        let name = format!("step_{step:08}");
        let root = self.checkpoints();
        let tmp = root.join(format!(".tmp-{name}"));
        let dir = root.join(&name);
        let _ = std::fs::remove_dir_all(&tmp);
        std::fs::create_dir_all(&tmp).map_err(|e| Error::io(&tmp, e))?;
        policy.save(&tmp)?;
        crate::io::save_safetensors(&opt.state_tensors()?, &tmp.join(OPTIMIZER_FILE))?;
        crate::io::write_json(&TrainerState { step, seed: self.cfg.seed }, &tmp.join(STATE_FILE))?;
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

    /// Trains `policy` on `data` to `cfg.steps`; with `resume`, continues from the newest checkpoint in the
    /// output directory instead (the given policy is then replaced by the checkpoint's).
    pub fn run<P: Policy>(
        &self,
        mut policy: P,
        data: &mut dyn BatchSource,
        resume: bool,
        on_step: &mut dyn FnMut(&StepReport),
    ) -> Result<P> {
        std::fs::create_dir_all(&self.out).map_err(|e| Error::io(&self.out, e))?;
        let mut start = 0;
        let mut resumed_from = None;
        if resume {
            let (step, dir) = self.latest_checkpoint()?.ok_or_else(|| {
                Error::Config(format!("--resume: no checkpoint in {}", self.checkpoints().display()))
            })?;
            let state: TrainerState = crate::io::read_json(&dir.join(STATE_FILE))?;
            if state.seed != self.cfg.seed {
                return Err(Error::Config(format!("{} was trained with seed {}, not {}", dir.display(), state.seed, self.cfg.seed)));
            }
            policy = P::load(&dir, &self.device)?;
            start = step;
            resumed_from = Some(dir);
        }
        let groups = policy
            .trainable_groups()
            .into_iter()
            .map(|g| ParamGroup {
                lr: self.cfg.group_lr.get(&g.name).copied().unwrap_or(self.cfg.lr),
                weight_decay: self.cfg.weight_decay,
                name: g.name,
                vars: g.vars,
            })
            .collect();
        let mut opt = AdamW::new(groups, AdamWConfig::default())?;
        if let Some(dir) = &resumed_from {
            opt.load_state_tensors(&crate::io::load_safetensors(&dir.join(OPTIMIZER_FILE), &self.device)?)?;
        }
        let vars = opt.vars();
        let mut metrics = self.metrics_file(start)?;
        let metrics_path = self.out.join(METRICS_FILE);
        for step in start..self.cfg.steps {
            let t0 = Instant::now();
            let accum = self.cfg.grad_accum;
            let mut grads: Option<GradStore> = None;
            let mut loss = 0f32;
            let mut terms: Vec<(String, f32)> = Vec::new();
            for micro in 0..accum {
                let batch = data.batch(step * accum + micro)?;
                // Micro-batches after the first draw their dropout from a seed of their own.
                let seed = self.cfg.seed.wrapping_add(micro as u64 * 0x9E37_79B9_7F4A_7C15);
                let out = policy.forward(&batch, Mode::Train { step, seed })?;
                let total = out.total_loss()?;
                let scaled = if accum == 1 { total.clone() } else { (&total / accum as f64)? };
                let g = scaled.backward()?;
                grads = Some(match grads {
                    None => g,
                    Some(mut acc) => {
                        for var in &vars {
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
            let grad_norm = match self.cfg.grad_clip_norm {
                Some(max) => clip_grad_norm(&mut grads, &vars, max)?,
                None => clip_grad_norm(&mut grads, &vars, f64::INFINITY)?,
            };
            let lr_factor = self.cfg.lr_schedule.factor(step);
            opt.step(&grads, lr_factor)?;
            if !loss.is_finite() {
                return Err(Error::Config(format!("step {step}: the loss is {loss}; lower the learning rate or check the data")));
            }
            if metrics.metadata().map(|m| m.len() == 0).unwrap_or(false) {
                let header: Vec<String> = ["step", "loss"].iter().map(|s| s.to_string()).chain(terms.iter().map(|(n, _)| n.clone())).chain(["lr_factor", "grad_norm", "seconds"].iter().map(|s| s.to_string())).collect();
                writeln!(metrics, "{}", header.join(",")).map_err(|e| Error::io(&metrics_path, e))?;
            }
            let seconds = t0.elapsed().as_secs_f64();
            let row: Vec<String> = [step.to_string(), loss.to_string()]
                .into_iter()
                .chain(terms.iter().map(|(_, v)| v.to_string()))
                .chain([lr_factor.to_string(), grad_norm.to_string(), format!("{seconds:.4}")])
                .collect();
            writeln!(metrics, "{}", row.join(",")).map_err(|e| Error::io(&metrics_path, e))?;
            let done = step + 1;
            let checkpoint = if done == self.cfg.steps || (self.cfg.checkpoint_every > 0 && done % self.cfg.checkpoint_every == 0) {
                metrics.flush().map_err(|e| Error::io(&metrics_path, e))?;
                Some(self.save_checkpoint(&policy, &opt, done)?)
            } else {
                None
            };
            on_step(&StepReport { step, loss, terms, lr_factor, grad_norm, seconds, checkpoint });
        }
        Ok(policy)
    }
}
