//! `nn.Linear`, and adding / scaling by a vector repeated over rows, with backward passes that sum over
//! rows in one pass.
//!
//! On the CPU a linear layer with a bias is one op ([`LinearWithBias`]): candle's product followed by a bias
//! add would keep the product before the bias in the graph until the backward pass ends, a full-size map
//! per layer that nothing reads.
//!
//! Why not candle-nn's `Linear` and `broadcast_add`: a broadcast's backward sums the gradient over the
//! broadcast (leading) dimensions with candle's generic reduction, which does two divisions per element;
//! bias, layer-norm and embedding gradients and the batch-broadcast weight of candle's 3-D `Linear` spent
//! ~17 % of an ACT training step there. Here the leading dimensions are flattened into one matrix product,
//! and the row sums of the other gradients are a plain accumulation over contiguous rows.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, CustomOp3, DType, Layout, Module, Result, Shape, Tensor};
use candle_nn::{Init, VarBuilder};

use super::cpu::{
    f32_values, for_each_chunk_mut, matmul_append, matmul_weight_t, storage_f32_values, vec_by_chunks, MatRef, VALUES_PER_TASK,
};
use super::{HashedDropout, TrainRng};

/// Whole rows of `row_len` values, about [`VALUES_PER_TASK`] in all: a task's chunk for a row-wise pass.
fn rows_chunk(row_len: usize) -> usize {
    let row_len = row_len.max(1);
    VALUES_PER_TASK.div_ceil(row_len) * row_len
}

/// Sums a contiguous f32 `(n, m)` buffer over its rows into `(m)`.
struct RowSum {
    m: usize,
}

impl CustomOp1 for RowSum {
    fn name(&self) -> &'static str {
        "row-sum"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let data = f32_values(storage, layout, self.name())?;
        let mut acc = vec![0f32; self.m];
        for row in data.chunks_exact(self.m) {
            for (a, x) in acc.iter_mut().zip(row) {
                *a += x;
            }
        }
        Ok((CpuStorage::F32(acc), Shape::from(self.m)))
    }
}

/// `grad` summed over every dimension it has beyond `like`'s, reshaped to `like`'s shape.
fn sum_rows_like(grad: &Tensor, like: &Tensor) -> Result<Tensor> {
    let m = like.elem_count();
    grad.contiguous()?.apply_op1_no_bwd(&RowSum { m })?.reshape(like.shape())
}

#[derive(Clone, Copy)]
enum RowOp {
    Add,
    Mul,
}

/// `x ∘ v` for a contiguous f32 `x` whose trailing elements `v` covers (`x.elem_count() % v.elem_count() == 0`).
impl CustomOp2 for RowOp {
    fn name(&self) -> &'static str {
        match self {
            RowOp::Add => "add-rows",
            RowOp::Mul => "mul-rows",
        }
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let (x, v) = (f32_values(s1, l1, self.name())?, f32_values(s2, l2, self.name())?);
        let (row_len, chunk) = (v.len().max(1), rows_chunk(v.len()));
        let out = vec_by_chunks(x.len(), chunk, |i, dst| {
            for (row, x) in dst.chunks_exact_mut(row_len).zip(x[i * chunk..].chunks_exact(row_len)) {
                for ((o, &x), &v) in row.iter_mut().zip(x).zip(v) {
                    *o = match self {
                        RowOp::Add => x + v,
                        RowOp::Mul => x * v,
                    };
                }
            }
        });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(&self, x: &Tensor, v: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        Ok(match self {
            RowOp::Add => (Some(grad.clone()), Some(sum_rows_like(grad, v)?)),
            RowOp::Mul => (Some(mul_rows(grad, &v.detach())?), Some(sum_rows_like(&(grad * x.detach())?, v)?)),
        })
    }
}

/// Applies `op` when `v` is `x`'s trailing shape (leading 1s allowed) on a CPU f32 tensor; otherwise
/// candle's broadcasting op.
fn row_op(x: &Tensor, v: &Tensor, op: RowOp) -> Result<Tensor> {
    let trailing: Vec<usize> = v.dims().iter().copied().skip_while(|d| *d == 1).collect();
    let dims = x.dims();
    let repeats_rows = trailing.len() <= dims.len() && dims[dims.len() - trailing.len()..] == trailing[..];
    if repeats_rows && x.device().is_cpu() && x.dtype() == DType::F32 && v.dtype() == DType::F32 {
        x.contiguous()?.apply_op2(&v.contiguous()?, op)
    } else {
        match op {
            RowOp::Add => x.broadcast_add(v),
            RowOp::Mul => x.broadcast_mul(v),
        }
    }
}

/// `x + v` with `v` broadcast over `x`'s leading dimensions.
pub fn add_rows(x: &Tensor, v: &Tensor) -> Result<Tensor> {
    row_op(x, v, RowOp::Add)
}

/// `x * v` with `v` broadcast over `x`'s leading dimensions.
pub fn mul_rows(x: &Tensor, v: &Tensor) -> Result<Tensor> {
    row_op(x, v, RowOp::Mul)
}

/// `x` repeated `batch` times along a new leading dimension: `(…) → (batch, …)` (a learned embedding
/// shared by every sample, e.g. ACT's queries or a router's latents).
pub fn repeat_batch(x: &Tensor, batch: usize) -> Result<Tensor> {
    let mut shape = vec![batch];
    shape.extend_from_slice(x.dims());
    add_rows(&Tensor::zeros(shape, x.dtype(), x.device())?, x)
}

/// `x Wᵀ + b` for contiguous f32 `x (rows, in)`, `W (out, in)` and `b (out)`: the bias added in place on the
/// product; the backward reads `x` and `W`. With `relu_dropout`, `dropout(relu(x Wᵀ + b))` in the same pass,
/// whose backward reads the output as well: an element passes gradient exactly where the output is
/// positive (kept and positive before the ReLU), scaled as dropout scaled it.
struct LinearWithBias {
    relu_dropout: Option<Option<HashedDropout>>,
}

impl CustomOp3 for LinearWithBias {
    fn name(&self) -> &'static str {
        "linear-with-bias"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (x, w, b) = (f32_values(s1, l1, self.name())?, f32_values(s2, l2, self.name())?, f32_values(s3, l3, self.name())?);
        let ((rows, inputs), (outputs, weight_inputs)) = (l1.shape().dims2()?, l2.shape().dims2()?);
        if weight_inputs != inputs || b.len() != outputs {
            candle_core::bail!("{}: input {:?}, weight {:?}, bias {:?}", self.name(), l1.shape(), l2.shape(), l3.shape())
        }
        let mut y = Vec::new();
        matmul_weight_t(&mut y, x, w, rows, outputs, inputs)?;
        let chunk = rows_chunk(outputs);
        for_each_chunk_mut(&mut y, chunk, |i, dst| match self.relu_dropout {
            None => dst.chunks_exact_mut(outputs).for_each(|row| row.iter_mut().zip(b).for_each(|(y, b)| *y += b)),
            Some(dropout) => {
                for (r, row) in dst.chunks_exact_mut(outputs).enumerate() {
                    let start = i * chunk + r * outputs;
                    for (j, (y, b)) in row.iter_mut().zip(b).enumerate() {
                        let v = (*y + b).max(0.0);
                        *y = match dropout {
                            Some(d) if d.keeps(start + j) => v * d.scale(),
                            Some(_) => 0.0,
                            None => v,
                        };
                    }
                }
            }
        });
        Ok((CpuStorage::F32(y), Shape::from((rows, outputs))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let through = match self.relu_dropout {
            Some(dropout) => {
                let scale = dropout.map_or(1.0, |d| d.scale());
                grad.contiguous()?.apply_op2_no_bwd(&res.contiguous()?, &PassWherePositive { scale })?
            }
            None => grad.clone(),
        };
        let grad = &through.contiguous()?;
        // The input's gradient only where something upstream needs it (not for a layer reading raw inputs).
        let (grad_x, grad_w) = linear_backward(x, w, grad, (x.track_op(), w.track_op()))?;
        let grad_b = if b.track_op() { Some(sum_rows_like(grad, b)?) } else { None };
        Ok((grad_x, grad_w, grad_b))
    }
}

/// The input and weight gradients of `y = x Wᵀ` (`x (rows, in)`, `W (out, in)`, CPU f32) from `∂y`, each
/// when `needed`: `∂x = ∂y W` and `∂W = ∂yᵀ x`, with maq's products (candle's matmul runs gemm's AVX2
/// kernels also where the CPU has AVX-512: a fifth of an ACT training step at 480×640 was there).
fn linear_backward(x: &Tensor, w: &Tensor, grad: &Tensor, needed: (bool, bool)) -> Result<(Option<Tensor>, Option<Tensor>)> {
    let (x, w) = (x.contiguous()?, w.contiguous()?);
    let ((rows, inputs), outputs) = (x.dims2()?, w.dim(0)?);
    let op = "linear-with-bias backward";
    let ((xs, xl), (ws, wl), (gs, gl)) = (x.storage_and_layout(), w.storage_and_layout(), grad.storage_and_layout());
    let (xv, wv, gv) = (storage_f32_values(&xs, xl, op)?, storage_f32_values(&ws, wl, op)?, storage_f32_values(&gs, gl, op)?);
    let grad = MatRef::row_major(gv, rows, outputs)?;
    let product = |lhs: MatRef, rhs: MatRef, shape: (usize, usize)| -> Result<Tensor> {
        let mut values = Vec::new();
        matmul_append(&mut values, lhs, rhs)?;
        Tensor::from_vec(values, shape, x.device())
    };
    let grad_x = needed.0.then(|| product(grad, MatRef::row_major(wv, outputs, inputs)?, (rows, inputs))).transpose()?;
    let grad_w = needed.1.then(|| product(grad.t(), MatRef::row_major(xv, rows, inputs)?, (outputs, inputs))).transpose()?;
    Ok((grad_x, grad_w))
}

/// `grad · scale` where `out > 0`, else 0: the backward of ReLU (+ dropout) from its output.
struct PassWherePositive {
    scale: f32,
}

impl CustomOp2 for PassWherePositive {
    fn name(&self) -> &'static str {
        "pass-where-positive"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let (g, out) = (f32_values(s1, l1, self.name())?, f32_values(s2, l2, self.name())?);
        if l1.shape() != l2.shape() {
            candle_core::bail!("{}: gradient {:?} and output {:?} differ", self.name(), l1.shape(), l2.shape())
        }
        let passed = vec_by_chunks(g.len(), VALUES_PER_TASK, |i, dst| {
            let at = i * VALUES_PER_TASK;
            for ((d, &g), &o) in dst.iter_mut().zip(&g[at..]).zip(&out[at..]) {
                *d = if o > 0.0 { g * self.scale } else { 0.0 };
            }
        });
        Ok((CpuStorage::F32(passed), l1.shape().clone()))
    }
}

/// `nn.Linear`: `x Wᵀ + b` over the last dimension of an input of any rank.
#[derive(Debug, Clone)]
pub struct Linear {
    /// `(out, in)`, PyTorch's layout.
    weight: Tensor,
    bias: Option<Tensor>,
}

impl Linear {
    pub fn new(weight: Tensor, bias: Option<Tensor>) -> Self {
        Self { weight, bias }
    }

    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    pub fn bias(&self) -> Option<&Tensor> {
        self.bias.as_ref()
    }
}

impl Linear {
    /// `dropout(relu(self(x)))` (a transformer's feed-forward hidden layer): on the CPU (f32, with a bias)
    /// one op that keeps only its output for the backward, where candle's ops would keep the product, the
    /// ReLU's output and the dropout's.
    pub fn forward_relu_dropout(&self, x: &Tensor, p: f32, rng: Option<&TrainRng>) -> Result<Tensor> {
        let cpu_f32 = |t: &Tensor| t.device().is_cpu() && t.dtype() == DType::F32;
        match &self.bias {
            Some(b) if cpu_f32(x) && cpu_f32(&self.weight) && cpu_f32(b) => self.forward_with(x, Some(HashedDropout::draw(p, rng))),
            _ => super::dropout(&self.forward(x)?.relu()?, p, rng),
        }
    }

    /// `x Wᵀ + b`, followed by ReLU and dropout when `relu_dropout` is set (CPU f32 layers with a bias).
    fn forward_with(&self, x: &Tensor, relu_dropout: Option<Option<HashedDropout>>) -> Result<Tensor> {
        let (out_dim, in_dim) = self.weight.dims2()?;
        let dims = x.dims();
        let Some((&last, lead)) = dims.split_last() else { candle_core::bail!("linear: a scalar input") };
        if last != in_dim {
            candle_core::bail!("linear: input {dims:?} does not end in the layer's {in_dim} features")
        }
        // All leading dimensions as rows of one matrix: the weight gradient is one gemm.
        let rows: usize = lead.iter().product();
        let x = x.reshape((rows, in_dim))?;
        let cpu_f32 = |t: &Tensor| t.device().is_cpu() && t.dtype() == DType::F32;
        let y = match &self.bias {
            Some(b) if cpu_f32(&x) && cpu_f32(&self.weight) && cpu_f32(b) => {
                x.contiguous()?.apply_op3(&self.weight.contiguous()?, &b.contiguous()?, LinearWithBias { relu_dropout })?
            }
            _ if relu_dropout.is_some() => candle_core::bail!("linear: the fused ReLU + dropout needs a CPU f32 layer with a bias"),
            Some(b) => add_rows(&x.matmul(&self.weight.t()?)?, b)?,
            None => x.matmul(&self.weight.t()?)?,
        };
        let mut shape = lead.to_vec();
        shape.push(out_dim);
        y.reshape(shape)
    }
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_with(x, None)
    }
}

/// `nn.Linear(in_dim, out_dim)` with PyTorch's default initialization (as candle-nn's `linear`).
pub fn linear(in_dim: usize, out_dim: usize, vb: VarBuilder) -> Result<Linear> {
    let weight = vb.get_with_hints((out_dim, in_dim), "weight", candle_nn::init::DEFAULT_KAIMING_NORMAL)?;
    let bound = 1.0 / (in_dim as f64).sqrt();
    let bias = vb.get_with_hints(out_dim, "bias", Init::Uniform { lo: -bound, up: bound })?;
    Ok(Linear::new(weight, Some(bias)))
}

/// `nn.Linear(in_dim, out_dim, bias=False)`.
pub fn linear_no_bias(in_dim: usize, out_dim: usize, vb: VarBuilder) -> Result<Linear> {
    Ok(Linear::new(vb.get_with_hints((out_dim, in_dim), "weight", candle_nn::init::DEFAULT_KAIMING_NORMAL)?, None))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    fn diff(a: &Tensor, b: &Tensor) -> Result<f32> {
        (a - b)?.abs()?.max_all()?.to_scalar::<f32>()
    }

    /// The fused linear → ReLU → dropout equals the three ops (the same hashed mask from the same stream),
    /// forward and every gradient; without an rng it is linear → ReLU.
    #[test]
    fn fused_relu_dropout_matches_the_three_ops() -> Result<()> {
        let dev = Device::Cpu;
        let x = Var::randn(0f32, 1.0, (3, 40, 16), &dev)?;
        let w = Var::randn(0f32, 0.5, (24, 16), &dev)?;
        let b = Var::randn(0f32, 0.5, 24, &dev)?;
        let layer = Linear::new(w.as_tensor().clone(), Some(b.as_tensor().clone()));
        let target = Tensor::randn(0f32, 1.0, (3, 40, 24), &dev)?;
        for rng in [Some((5u64, 2usize)), None] {
            let draw = || rng.map(|(seed, step)| TrainRng::for_step(seed, step));
            let (r1, r2) = (draw(), draw());
            let fused = layer.forward_relu_dropout(x.as_tensor(), 0.25, r1.as_ref())?;
            let three = super::super::dropout(&layer.forward(x.as_tensor())?.relu()?, 0.25, r2.as_ref())?;
            assert!(diff(&fused, &three)? < 1e-6);
            let zeros = fused.eq(0f32)?.to_dtype(DType::F32)?.mean_all()?.to_scalar::<f32>()?;
            assert!(zeros > 0.3, "ReLU (and dropout) zero part of the output: {zeros}");
            let (ga, gb) = ((&fused * &target)?.sum_all()?.backward()?, (&three * &target)?.sum_all()?.backward()?);
            for v in [&x, &w, &b] {
                let (a, c) = (ga.get(v).expect("gradient"), gb.get(v).expect("gradient"));
                assert!(diff(a, c)? < 1e-4, "gradient differs by {}", diff(a, c)?);
            }
        }
        Ok(())
    }

    /// Same values and gradients as candle-nn's broadcasting versions.
    #[test]
    fn matches_candle_nn_forward_and_backward() -> Result<()> {
        let dev = Device::Cpu;
        let x = Var::from_tensor(&Tensor::randn(0f32, 1.0, (3, 5, 4), &dev)?)?;
        let w = Var::from_tensor(&Tensor::randn(0f32, 1.0, (6, 4), &dev)?)?;
        let b = Var::from_tensor(&Tensor::randn(0f32, 1.0, 6, &dev)?)?;
        let g = Var::from_tensor(&Tensor::randn(0f32, 1.0, (5, 6), &dev)?)?;
        let q = Var::from_tensor(&Tensor::randn(0f32, 1.0, (5, 6), &dev)?)?;
        let ours = mul_rows(&Linear::new(w.as_tensor().clone(), Some(b.as_tensor().clone())).forward(&x)?, &g)?;
        let ours = (ours * repeat_batch(q.as_tensor(), 3)?)?;
        let theirs = candle_nn::Linear::new(w.as_tensor().clone(), Some(b.as_tensor().clone())).forward(&x)?.broadcast_mul(&g)?;
        let theirs = theirs.broadcast_mul(&q.as_tensor().unsqueeze(0)?)?;
        assert!(diff(&ours, &theirs)? < 1e-5);
        let (ga, gb) = (ours.sqr()?.sum_all()?.backward()?, theirs.sqr()?.sum_all()?.backward()?);
        for v in [&x, &w, &b, &g, &q] {
            let (a, b) = (ga.get(v).expect("gradient"), gb.get(v).expect("gradient"));
            assert!(diff(a, b)? < 1e-3 * b.abs()?.max_all()?.to_scalar::<f32>()?.max(1.0), "gradient differs by {}", diff(a, b)?);
        }
        // Shapes that are not a row repeat still broadcast; a wrong input width is an error.
        let col = Tensor::ones((3, 5, 1), DType::F32, &dev)?;
        assert_eq!(add_rows(x.as_tensor(), &col)?.dims(), [3, 5, 4]);
        assert!(Linear::new(w.as_tensor().clone(), None).forward(&Tensor::zeros((2, 3), DType::F32, &dev)?).is_err());
        Ok(())
    }
}
