//! Training utilities candle lacks: AdamW with parameter groups, global-norm gradient clipping and the
//! masked L1 loss of action chunks. (Learning-rate schedules are in [`crate::schedule`].)

use std::cell::RefCell;
use std::collections::{HashMap, HashSet};

use candle_core::backprop::GradStore;
use candle_core::{CpuStorage, DType, InplaceOp1, InplaceOp2, Layout, Storage, Tensor, Var};
use rayon::prelude::*;

use crate::nn::cpu::{f32_values, f32_values_mut, run_on_widest_lanes, LaneKernel};

use crate::{Error, Result};

/// Variables optimized with one learning rate and weight decay (e.g. ACT's backbone vs the rest).
#[derive(Debug, Clone)]
pub struct ParamGroup {
    pub name: String,
    pub lr: f64,
    pub weight_decay: f64,
    /// `(name, var)`; names key the optimizer state in checkpoints.
    pub vars: Vec<(String, Var)>,
}

/// AdamW hyper-parameters shared by all groups (PyTorch's defaults).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct AdamWConfig {
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
}

impl Default for AdamWConfig {
    fn default() -> Self {
        Self { beta1: 0.9, beta2: 0.999, eps: 1e-8 }
    }
}

struct ParamState {
    name: String,
    var: Var,
    moments: Moments,
}

/// Adam's two moment estimates of one variable (`exp_avg`, `exp_avg_sq` in PyTorch's names).
enum Moments {
    /// A contiguous f32 CPU variable's, as plain buffers: the variable and both moments are updated in one
    /// pass ([`AdamWStep`]), where three in-place tensor ops (one per buffer, as candle's in-place ops write
    /// only their first operand) read the moments twice.
    Host { exp_avg: Vec<f32>, exp_avg_sq: Vec<f32> },
    /// Any other variable's (a GPU's, another dtype): f32 tensors on its device, updated op by op.
    Tensors { exp_avg: Tensor, exp_avg_sq: Tensor },
}

impl Moments {
    /// Zeros for `var`: buffers of its own where [`AdamWStep`] applies, tensors on its device otherwise.
    fn zeros_for(var: &Var) -> Result<Self> {
        let t = var.as_tensor();
        if t.device().is_cpu() && t.dtype() == DType::F32 && t.is_contiguous() {
            return Ok(Self::Host { exp_avg: vec![0.0; t.elem_count()], exp_avg_sq: vec![0.0; t.elem_count()] });
        }
        // Two allocations: the moments are replaced step by step, never shared.
        let zeros = || Tensor::zeros(t.shape(), DType::F32, t.device());
        Ok(Self::Tensors { exp_avg: zeros()?, exp_avg_sq: zeros()? })
    }
}

struct GroupState {
    lr: f64,
    weight_decay: f64,
    params: Vec<ParamState>,
}

/// AdamW with decoupled weight decay, step for step as `torch.optim.AdamW`: a variable without a gradient
/// in a step is left untouched (its moments too), as PyTorch skips parameters whose `.grad` is `None`.
pub struct AdamW {
    cfg: AdamWConfig,
    groups: Vec<GroupState>,
    step: usize,
}

impl AdamW {
    pub fn new(groups: Vec<ParamGroup>, cfg: AdamWConfig) -> Result<Self> {
        if groups.iter().all(|g| g.vars.is_empty()) {
            return Err(Error::Config(
                "nothing to train: the policy has no trainable variables (a checkpoint loaded as constants?)".into(),
            ));
        }
        let mut seen = HashSet::new();
        let mut states = Vec::with_capacity(groups.len());
        for g in groups {
            if !(g.lr >= 0.0 && g.lr.is_finite() && g.weight_decay >= 0.0) {
                return Err(Error::Config(format!(
                    "parameter group '{}': lr {} and weight decay {} must be finite and non-negative",
                    g.name, g.lr, g.weight_decay
                )));
            }
            let mut params = Vec::with_capacity(g.vars.len());
            for (name, var) in g.vars {
                if !seen.insert(name.clone()) {
                    return Err(Error::Config(format!("variable '{name}' is in more than one parameter group")));
                }
                let moments = Moments::zeros_for(&var)?;
                params.push(ParamState { name, var, moments });
            }
            states.push(GroupState { lr: g.lr, weight_decay: g.weight_decay, params });
        }
        Ok(Self { cfg, groups: states, step: 0 })
    }

    /// Steps taken so far.
    pub fn step_count(&self) -> usize {
        self.step
    }

    /// One update; each group's rate is its `lr × lr_factor` (the schedule's multiplier).
    pub fn step(&mut self, grads: &GradStore, lr_factor: f64) -> Result<()> {
        crate::params::parameters_changing();
        self.step += 1;
        let t = self.step as i32;
        let AdamWConfig { beta1, beta2, eps } = self.cfg;
        let bias1 = 1.0 - beta1.powi(t);
        let bias2_sqrt = (1.0 - beta2.powi(t)).sqrt();
        for group in &mut self.groups {
            let lr = group.lr * lr_factor;
            let (decay, step_size) = (1.0 - lr * group.weight_decay, lr / bias1);
            for p in &mut group.params {
                let Some(grad) = grads.get(p.var.as_tensor()) else { continue };
                // Detached: a gradient carries the backward graph, which the moments would otherwise keep
                // alive from step to step.
                let grad = grad.detach();
                match &mut p.moments {
                    Moments::Host { exp_avg, exp_avg_sq } => {
                        // In place, one pass per variable: the op-by-op version below allocates ten
                        // temporaries per variable, which was 12 % of an ACT training step on the CPU.
                        let rates = AdamWRates {
                            beta1: (beta1 as f32, (1.0 - beta1) as f32),
                            beta2: (beta2 as f32, (1.0 - beta2) as f32),
                            decay: decay as f32,
                            step_size: step_size as f32,
                            bias2_sqrt: bias2_sqrt as f32,
                            eps: eps as f32,
                        };
                        let step = AdamWStep { rates, moments: RefCell::new(Some((exp_avg, exp_avg_sq))) };
                        p.var.as_tensor().inplace_op2(&grad.contiguous()?, &step)?;
                    }
                    Moments::Tensors { exp_avg, exp_avg_sq } => {
                        let dtype = p.var.dtype();
                        let grad = grad.to_dtype(DType::F32)?;
                        let theta = (p.var.as_tensor().detach().to_dtype(DType::F32)? * decay)?;
                        *exp_avg = ((&*exp_avg * beta1)? + (&grad * (1.0 - beta1))?)?.detach();
                        *exp_avg_sq = ((&*exp_avg_sq * beta2)? + (grad.sqr()? * (1.0 - beta2))?)?.detach();
                        let denom = ((exp_avg_sq.sqrt()? / bias2_sqrt)? + eps)?;
                        let step = ((&*exp_avg / &denom)? * step_size)?;
                        p.var.set(&(theta - step)?.to_dtype(dtype)?)?;
                    }
                }
            }
        }
        Ok(())
    }

    /// Every optimized variable.
    pub fn vars(&self) -> Vec<Var> {
        self.groups.iter().flat_map(|g| g.params.iter().map(|p| p.var.clone())).collect()
    }

    /// Optimizer state for a checkpoint: `<var>.exp_avg`, `<var>.exp_avg_sq` and `__step__`. Copies, since
    /// the moments change in place at the next step.
    pub fn state_tensors(&self) -> Result<HashMap<String, Tensor>> {
        let mut out = HashMap::new();
        for p in self.groups.iter().flat_map(|g| &g.params) {
            let (exp_avg, exp_avg_sq) = match &p.moments {
                Moments::Host { exp_avg, exp_avg_sq } => {
                    let tensor = |m: &[f32]| Tensor::from_slice(m, p.var.shape(), p.var.device());
                    (tensor(exp_avg)?, tensor(exp_avg_sq)?)
                }
                Moments::Tensors { exp_avg, exp_avg_sq } => (exp_avg.copy()?, exp_avg_sq.copy()?),
            };
            out.insert(format!("{}.exp_avg", p.name), exp_avg);
            out.insert(format!("{}.exp_avg_sq", p.name), exp_avg_sq);
        }
        let device = self.groups.iter().flat_map(|g| &g.params).next().map(|p| p.var.device().clone());
        let device = device.unwrap_or(candle_core::Device::Cpu);
        out.insert("__step__".into(), Tensor::new(&[self.step as i64], &device)?);
        Ok(out)
    }

    /// Restores state written by [`AdamW::state_tensors`]; every variable's moments must be present.
    pub fn load_state_tensors(&mut self, state: &HashMap<String, Tensor>) -> Result<()> {
        let step = state.get("__step__").ok_or_else(|| Error::Config("optimizer state lacks __step__".into()))?;
        let step = step.flatten_all()?.to_vec1::<i64>()?;
        let step = *step.first().ok_or_else(|| Error::Config("optimizer state __step__ is empty".into()))?;
        for p in self.groups.iter_mut().flat_map(|g| &mut g.params) {
            let moment = |suffix: &str| -> Result<Tensor> {
                let key = format!("{}.{suffix}", p.name);
                let t = state.get(&key).ok_or_else(|| Error::Config(format!("optimizer state lacks '{key}'")))?;
                if t.dims() != p.var.dims() {
                    return Err(Error::shape(format!("optimizer state '{key}'"), format!("{:?}", p.var.dims()), t.dims()));
                }
                Ok(t.to_dtype(DType::F32)?.to_device(p.var.device())?)
            };
            let (exp_avg, exp_avg_sq) = (moment("exp_avg")?, moment("exp_avg_sq")?);
            p.moments = match p.moments {
                Moments::Host { .. } => {
                    let values = |t: Tensor| t.flatten_all()?.to_vec1::<f32>();
                    Moments::Host { exp_avg: values(exp_avg)?, exp_avg_sq: values(exp_avg_sq)? }
                }
                // Copies of our own: `to_dtype` / `to_device` may return the caller's storage.
                Moments::Tensors { .. } => Moments::Tensors { exp_avg: exp_avg.copy()?, exp_avg_sq: exp_avg_sq.copy()? },
            };
        }
        self.step = step.max(0) as usize;
        Ok(())
    }
}

/// Below this many elements a tensor is updated on one thread: splitting costs more than it saves.
const PARALLEL_MIN: usize = 1 << 16;

/// The chunk of a tensor of `len` values that one task updates: all of it when small, else one thread's share.
fn task_chunk(len: usize) -> usize {
    if len < PARALLEL_MIN {
        len.max(1)
    } else {
        len.div_ceil(rayon::current_num_threads())
    }
}

/// One AdamW step of a contiguous f32 CPU variable, in place and in one pass over the variable, its
/// gradient and its moments (held by the op, as candle's in-place ops write only their first operand).
/// In three passes (each moment, then the variable) a small ACT training step's AdamW took 25–29 ms on a
/// Zen 1 EPYC, 4–5 % of the step's samples (perf); in one, 20–21 ms.
struct AdamWStep<'a> {
    rates: AdamWRates,
    /// `(m, v)`, taken by the op's one run.
    moments: RefCell<Option<(&'a mut [f32], &'a mut [f32])>>,
}

/// What one AdamW step applies to every value: `m ← β₁·m + (1 − β₁)·g`, `v ← β₂·v + (1 − β₂)·g²`,
/// `θ ← θ·decay − step_size · m / (√v / bias2_sqrt + eps)` (decoupled weight decay; `step_size` is the rate
/// over the first moment's bias correction).
#[derive(Debug, Clone, Copy)]
struct AdamWRates {
    /// `(β, 1 − β)` of each moment, the difference taken in f64 as PyTorch's.
    beta1: (f32, f32),
    beta2: (f32, f32),
    decay: f32,
    step_size: f32,
    bias2_sqrt: f32,
    eps: f32,
}

impl AdamWRates {
    /// The step of one value: `θ` and its moments, given its gradient.
    #[inline(always)]
    fn update(self, theta: &mut f32, m: &mut f32, v: &mut f32, g: f32) {
        *m = *m * self.beta1.0 + g * self.beta1.1;
        *v = *v * self.beta2.0 + g * g * self.beta2.1;
        *theta = *theta * self.decay - self.step_size * (*m / (v.sqrt() / self.bias2_sqrt + self.eps));
    }
}

/// [`AdamWRates`] applied to matching chunks of a variable, its moments and its gradient.
struct AdamWChunk<'s> {
    rates: AdamWRates,
    theta: &'s mut [f32],
    m: &'s mut [f32],
    v: &'s mut [f32],
    grad: &'s [f32],
}

impl LaneKernel for AdamWChunk<'_> {
    /// A plain loop over the values, which the compiler vectorizes at the width [`run_on_widest_lanes`]
    /// compiles it for (`L` goes unused: written `L` at a time, the loop was vectorized across the
    /// vectors, with shuffles). The same operations on every value, so every width gives the same results.
    #[inline(always)]
    fn run<const L: usize>(&mut self) {
        let values = self.theta.iter_mut().zip(self.m.iter_mut()).zip(self.v.iter_mut()).zip(self.grad);
        for (((t, m), v), &g) in values {
            self.rates.update(t, m, v, g);
        }
    }
}

impl InplaceOp2 for AdamWStep<'_> {
    fn name(&self) -> &'static str {
        "adamw-step"
    }

    fn cpu_fwd(&self, s1: &mut CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> candle_core::Result<()> {
        let (theta, grad) = (f32_values_mut(s1, l1, self.name())?, f32_values(s2, l2, self.name())?);
        let Some((m, v)) = self.moments.borrow_mut().take() else { candle_core::bail!("{}: run twice", self.name()) };
        if grad.len() != theta.len() || m.len() != theta.len() || v.len() != theta.len() {
            candle_core::bail!(
                "{}: {} parameters for {} gradients and {}/{} moments",
                self.name(),
                theta.len(),
                grad.len(),
                m.len(),
                v.len()
            )
        }
        let chunk = task_chunk(theta.len());
        let chunks = theta.par_chunks_mut(chunk).zip(m.par_chunks_mut(chunk)).zip(v.par_chunks_mut(chunk)).zip(grad.par_chunks(chunk));
        let rates = self.rates;
        chunks.for_each(|(((theta, m), v), grad)| run_on_widest_lanes(&mut AdamWChunk { rates, theta, m, v, grad }));
        Ok(())
    }
}

/// `Σ g²` in f64 of a CPU f32 tensor, without materializing a converted copy; `None` for other tensors.
fn cpu_sum_of_squares(g: &Tensor) -> Result<Option<f64>> {
    if !(g.device().is_cpu() && g.dtype() == DType::F32) {
        return Ok(None);
    }
    let g = g.contiguous()?;
    let (storage, layout) = g.storage_and_layout();
    let Storage::Cpu(storage) = &*storage else { return Ok(None) };
    let values = f32_values(storage, layout, "sum of squares")?;
    Ok(Some(values.par_chunks(PARALLEL_MIN).map(sum_of_squares).sum()))
}

/// `Σ x²` in f64 over eight running sums: one sum is a chain of dependent additions (~4 cycles each),
/// eight independent ones vectorize.
fn sum_of_squares(x: &[f32]) -> f64 {
    let mut lanes = [0f64; 8];
    let chunks = x.chunks_exact(lanes.len());
    let rest: f64 = chunks.remainder().iter().map(|&v| f64::from(v) * f64::from(v)).sum();
    for chunk in chunks {
        for (lane, &v) in lanes.iter_mut().zip(chunk) {
            *lane += f64::from(v) * f64::from(v);
        }
    }
    lanes.iter().sum::<f64>() + rest
}

/// Scales the gradients of `vars` so that their global L2 norm is at most `max_norm`, exactly as
/// `torch.nn.utils.clip_grad_norm_` (coefficient `max_norm / (norm + 1e-6)`, capped at 1), in place where
/// a gradient is contiguous CPU f32 (another may be replaced by its scaled copy). Returns the norm before
/// clipping.
///
/// CPU f32 gradients are summed on the host in f64. Gradients elsewhere (a GPU) are squared and summed in
/// f32 on their device into one running scalar that is read back once, not once per variable: a LoRA
/// model has hundreds of gradients and each read is a device synchronization.
pub fn clip_grad_norm(grads: &mut GradStore, vars: &[Var], max_norm: f64) -> Result<f64> {
    let mut sum_sq = 0f64;
    let mut on_device: Option<Tensor> = None;
    for v in vars {
        let Some(g) = grads.get(v.as_tensor()) else { continue };
        if let Some(s) = cpu_sum_of_squares(g)? {
            sum_sq += s;
            continue;
        }
        let s = g.to_dtype(DType::F32)?.sqr()?.sum_all()?;
        on_device = Some(match on_device {
            Some(acc) if acc.device().same_device(s.device()) => (acc + s)?,
            Some(acc) => {
                sum_sq += acc.to_scalar::<f32>()? as f64;
                s
            }
            None => s,
        });
    }
    if let Some(acc) = on_device {
        sum_sq += acc.to_scalar::<f32>()? as f64;
    }
    let norm = sum_sq.sqrt();
    let coef = max_norm / (norm + 1e-6);
    if coef < 1.0 {
        for v in vars {
            let Some(g) = grads.get(v.as_tensor()) else { continue };
            if g.device().is_cpu() && g.dtype() == DType::F32 && g.is_contiguous() {
                // In place, as PyTorch's `clip_grad_norm_`: each gradient is a tensor of its own (backward
                // makes every one new) or a disjoint slice of an all-reduced bucket, and a scaled copy cost
                // an allocation and a pass more (clipping a small ACT step's gradients: 21 → 9 ms).
                g.inplace_op1(&ScaleInPlace(coef as f32))?;
            } else {
                let scaled = (g * coef)?;
                grads.insert(v.as_tensor(), scaled);
            }
        }
    }
    Ok(norm)
}

/// `x ← x · c` of a contiguous f32 CPU tensor in rayon's pool (candle's `affine` runs on one thread in
/// the `maq` binary, `CANDLE_NUM_THREADS=1`: scaling every gradient was ~1 % of a small ACT training step).
struct ScaleInPlace(f32);

impl InplaceOp1 for ScaleInPlace {
    fn name(&self) -> &'static str {
        "scale-in-place"
    }

    fn cpu_fwd(&self, storage: &mut CpuStorage, layout: &Layout) -> candle_core::Result<()> {
        let x = f32_values_mut(storage, layout, self.name())?;
        x.par_chunks_mut(task_chunk(x.len())).for_each(|x| x.iter_mut().for_each(|x| *x *= self.0));
        Ok(())
    }
}

/// How the masked L1 loss is averaged.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum L1Reduction {
    /// Sum of valid errors over `B·K·A` (padded steps count as zeros): what LeRobot's ACT computes.
    MeanOverAll,
    /// Sum of valid errors over `(valid steps)·A`: the mean over real actions only.
    MeanOverValid,
}

/// L1 loss of predicted chunks `(B, K, A)` against targets; `valid (B, K)` (non-zero = real action, zero =
/// padding past the episode end) masks padded steps out.
pub fn masked_l1_loss(pred: &Tensor, target: &Tensor, valid: Option<&Tensor>, reduction: L1Reduction) -> Result<Tensor> {
    if pred.dims() != target.dims() {
        return Err(Error::shape("L1 target", format!("{:?} like the prediction", pred.dims()), target.dims()));
    }
    let (b, k, a) = pred.dims3()?;
    let err = (pred - target)?.abs()?;
    let Some(valid) = valid else { return Ok(err.mean_all()?) };
    if valid.dims() != [b, k] {
        return Err(Error::shape("L1 valid mask", format!("({b}, {k})"), valid.dims()));
    }
    let mask = valid.to_dtype(DType::F32)?.ne(0f32)?.to_dtype(err.dtype())?.unsqueeze(2)?; // (B, K, 1)
    let total = err.broadcast_mul(&mask)?.sum_all()?;
    match reduction {
        L1Reduction::MeanOverAll => Ok((total / (b * k * a) as f64)?),
        L1Reduction::MeanOverValid => {
            let count = mask.sum_all()?.to_dtype(DType::F64)?.to_scalar::<f64>()? * a as f64;
            if count == 0.0 {
                return Err(Error::Config("L1 loss: every step of the batch is padding".into()));
            }
            Ok((total / count)?)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// One AdamW step from a hand-computed reference (PyTorch's update rule).
    #[test]
    fn adamw_matches_reference_update() -> Result<()> {
        let dev = Device::Cpu;
        let w = Var::from_vec(vec![1.0f32, -2.0], 2, &dev)?;
        let mut opt = AdamW::new(
            vec![ParamGroup { name: "g".into(), lr: 0.1, weight_decay: 0.5, vars: vec![("w".into(), w.clone())] }],
            AdamWConfig::default(),
        )?;
        // loss = Σ w² → grad 2w.
        for step in 1..=2 {
            let before = w.as_tensor().to_vec1::<f32>()?;
            let grads = w.as_tensor().sqr()?.sum_all()?.backward()?;
            opt.step(&grads, 1.0)?;
            let after = w.as_tensor().to_vec1::<f32>()?;
            if step == 1 {
                // Step 1: m̂ = g, v̂ = g², update = lr·g/(|g|+eps) ≈ lr·sign(g); decay first.
                for (b, a) in before.iter().zip(&after) {
                    let expect = b * (1.0 - 0.1 * 0.5) - 0.1 * b.signum();
                    assert!((a - expect).abs() < 1e-6, "{a} vs {expect}");
                }
            }
        }
        assert_eq!(opt.step_count(), 2);
        let state = opt.state_tensors()?;
        let mut fresh = AdamW::new(
            vec![ParamGroup { name: "g".into(), lr: 0.1, weight_decay: 0.5, vars: vec![("w".into(), w.clone())] }],
            AdamWConfig::default(),
        )?;
        fresh.load_state_tensors(&state)?;
        assert_eq!(fresh.step_count(), 2);
        let reloaded = fresh.state_tensors()?;
        for key in ["w.exp_avg", "w.exp_avg_sq"] {
            let (saved, back) = (state[key].to_vec1::<f32>()?, reloaded[key].to_vec1::<f32>()?);
            assert!(saved.iter().any(|&m| m != 0.0), "{key} was written: {saved:?}");
            assert_eq!(saved, back, "{key} after a round trip");
        }
        Ok(())
    }

    /// The one-pass CPU step gives the same values on the CPU's widest vectors as in the baseline build (the
    /// tail past the last whole vector included), and they are AdamW's (computed in f64 here).
    #[test]
    fn adamw_step_is_the_same_on_the_widest_vectors() {
        let n = 16 * 3 + 5;
        let values = |k: usize, scale: f32| -> Vec<f32> { (0..n).map(|i| ((i * k) % 23) as f32 * scale - 0.6).collect() };
        let (theta, m, grad) = (values(7, 0.05), values(11, 0.03), values(37, 0.07));
        let v: Vec<f32> = values(13, 0.01).iter().map(|x| x * x).collect();
        let rates = AdamWRates {
            beta1: (0.9, 0.1),
            beta2: (0.999, (1.0f64 - 0.999) as f32),
            decay: 0.99,
            step_size: 0.01,
            bias2_sqrt: 0.3,
            eps: 1e-8,
        };
        let run = |widest: bool| {
            let (mut theta, mut m, mut v) = (theta.clone(), m.clone(), v.clone());
            let mut chunk = AdamWChunk { rates, theta: &mut theta, m: &mut m, v: &mut v, grad: &grad };
            if widest {
                run_on_widest_lanes(&mut chunk)
            } else {
                chunk.run::<4>()
            }
            (theta, m, v)
        };
        let one = run(false);
        assert_eq!(run(true), one, "the CPU's widest vectors against the baseline build's");
        for i in 0..n {
            let g = f64::from(grad[i]);
            let m = 0.9 * f64::from(m[i]) + 0.1 * g;
            let v = 0.999 * f64::from(v[i]) + 0.001 * g * g;
            let expect = f64::from(theta[i]) * 0.99 - 0.01 * m / (v.sqrt() / 0.3 + 1e-8);
            assert!((f64::from(one.0[i]) - expect).abs() < 1e-5, "value {i}: {} against {expect}", one.0[i]);
        }
    }

    /// The in-place CPU update (f32) and the op-by-op one (taken for f64) agree over several steps,
    /// with weight decay, two groups, a large tensor (split across threads) and a schedule factor.
    #[test]
    fn in_place_update_equals_op_by_op() -> Result<()> {
        let dev = Device::Cpu;
        let n = PARALLEL_MIN * 2 + 3;
        let init: Vec<f32> = (0..n).map(|i| ((i * 7919) % 1000) as f32 / 500.0 - 0.999).collect();
        let run = |dtype: DType| -> Result<Vec<f32>> {
            let big = Var::from_tensor(&Tensor::new(init.as_slice(), &dev)?.to_dtype(dtype)?)?;
            let small = Var::from_tensor(&Tensor::new(&[0.5f32, -1.5, 2.0], &dev)?.to_dtype(dtype)?)?;
            let mut opt = AdamW::new(
                vec![
                    ParamGroup { name: "a".into(), lr: 0.01, weight_decay: 0.1, vars: vec![("big".into(), big.clone())] },
                    ParamGroup { name: "b".into(), lr: 0.05, weight_decay: 0.0, vars: vec![("small".into(), small.clone())] },
                ],
                AdamWConfig::default(),
            )?;
            for step in 0..4 {
                // loss = Σ sin(θ)·θ + Σ θ³: gradients that change with θ.
                let loss = ((big.as_tensor().sin()? * big.as_tensor())?.sum_all()? + small.as_tensor().powf(3.0)?.sum_all()?)?;
                let grads = loss.backward()?;
                opt.step(&grads, 1.0 - 0.1 * step as f64)?;
            }
            let mut out = big.as_tensor().to_dtype(DType::F32)?.to_vec1::<f32>()?;
            out.extend(small.as_tensor().to_dtype(DType::F32)?.to_vec1::<f32>()?);
            Ok(out)
        };
        let (fused, reference) = (run(DType::F32)?, run(DType::F64)?);
        let worst = fused.iter().zip(&reference).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
        assert!(worst < 1e-5, "in-place and op-by-op AdamW differ by {worst}");
        let moved = fused.iter().zip(init.iter().chain(&[0.5, -1.5, 2.0])).filter(|(a, b)| a != b).count();
        assert_eq!(moved, n + 3, "every parameter moves");
        Ok(())
    }

    #[test]
    fn duplicate_vars_and_missing_state_are_rejected() -> Result<()> {
        let w = Var::zeros(2, DType::F32, &Device::Cpu)?;
        let group = |n: &str| ParamGroup { name: n.into(), lr: 1e-3, weight_decay: 0.0, vars: vec![("w".into(), w.clone())] };
        assert!(AdamW::new(vec![group("a"), group("b")], AdamWConfig::default()).is_err());
        let mut opt = AdamW::new(vec![group("a")], AdamWConfig::default())?;
        let err = opt.load_state_tensors(&HashMap::new()).unwrap_err().to_string();
        assert!(err.contains("__step__"), "{err}");
        Ok(())
    }

    #[test]
    fn clipping_scales_to_max_norm() -> Result<()> {
        let dev = Device::Cpu;
        let a = Var::from_vec(vec![3.0f32], 1, &dev)?;
        let b = Var::from_vec(vec![4.0f32], 1, &dev)?;
        // grads: d/da (a·1) + d/db (b·1)·… → use loss = 3a + 4b so grads are (3, 4), norm 5.
        let loss = ((a.as_tensor() * 3.0)? + (b.as_tensor() * 4.0)?)?.sum_all()?;
        let mut grads = loss.backward()?;
        let norm = clip_grad_norm(&mut grads, &[a.clone(), b.clone()], 1.0)?;
        assert!((norm - 5.0).abs() < 1e-6);
        let ga = grads.get(a.as_tensor()).unwrap().to_vec1::<f32>()?[0];
        let gb = grads.get(b.as_tensor()).unwrap().to_vec1::<f32>()?[0];
        assert!(((ga * ga + gb * gb).sqrt() - 1.0).abs() < 1e-5);
        let norm = clip_grad_norm(&mut grads, &[a, b], 10.0)?;
        assert!((norm - 1.0).abs() < 1e-4, "under the limit nothing changes");
        // The path for gradients that are not CPU f32 (a GPU's, here an f64 one on the CPU) gives the same
        // norm and clips the same way, together with a CPU f32 gradient.
        let c = Var::from_vec(vec![6.0f64, 8.0], 2, &dev)?;
        let d = Var::from_vec(vec![0.0f32], 1, &dev)?;
        let loss = ((c.as_tensor().sqr()? * 0.5)?.sum_all()?.to_dtype(DType::F32)? + (d.as_tensor() * 24.0)?.sum_all()?)?;
        let mut grads = loss.backward()?;
        let norm = clip_grad_norm(&mut grads, &[c.clone(), d.clone()], 13.0)?;
        assert!((norm - 26.0).abs() < 1e-4, "|(6, 8, 24)| = 26, got {norm}");
        let gc = grads.get(c.as_tensor()).unwrap().to_vec1::<f64>()?;
        assert!((gc[0] - 3.0).abs() < 1e-4 && (gc[1] - 4.0).abs() < 1e-4, "halved: {gc:?}");
        Ok(())
    }

    #[test]
    fn masked_l1_reductions() -> Result<()> {
        let dev = Device::Cpu;
        let pred = Tensor::zeros((1, 2, 2), DType::F32, &dev)?;
        let target = Tensor::new(&[[[1f32, 1.], [3., 3.]]], &dev)?;
        let valid = Tensor::new(&[[1u8, 0]], &dev)?;
        let all = masked_l1_loss(&pred, &target, Some(&valid), L1Reduction::MeanOverAll)?.to_scalar::<f32>()?;
        let real = masked_l1_loss(&pred, &target, Some(&valid), L1Reduction::MeanOverValid)?.to_scalar::<f32>()?;
        assert_eq!(all, 0.5);
        assert_eq!(real, 1.0);
        let none = masked_l1_loss(&pred, &target, None, L1Reduction::MeanOverValid)?.to_scalar::<f32>()?;
        assert_eq!(none, 2.0);
        let bad = Tensor::new(&[[1u8, 0, 1]], &dev)?;
        assert!(masked_l1_loss(&pred, &target, Some(&bad), L1Reduction::MeanOverAll).is_err());
        Ok(())
    }
}
