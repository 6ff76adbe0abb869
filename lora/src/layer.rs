//! The LoRA linear layer and the builder that decides, per module path, whether a layer gets an adapter.

use std::collections::BTreeSet;
use std::sync::Mutex;

use candle_core::{Module, Tensor};
use candle_nn::{Init, Linear, VarBuilder};

use crate::config::{LoraConfig, LoraInit};
use crate::peft::PeftAdapter;
use crate::{Error, Result};

/// Hands out adapters to the linear layers a model builds.
///
/// Fresh: `A`/`B` are created (and trained) in the builder's store, e.g. a `VarMap`. Loaded from a PEFT
/// adapter: every targeted layer must find its weights in the file, and [`LoraBuilder::finish`] checks that
/// every adapter in the file was used, so a mismatched adapter fails loudly instead of silently doing nothing.
pub struct LoraBuilder<'a> {
    config: LoraConfig,
    vb: VarBuilder<'a>,
    /// Module paths present in a loaded adapter file (`None` for a fresh adapter).
    loaded: Option<(std::path::PathBuf, BTreeSet<String>)>,
    used: Mutex<BTreeSet<String>>,
}

impl<'a> LoraBuilder<'a> {
    /// A new adapter whose weights `vb` creates (use a `VarMap`-backed builder to train them).
    pub fn fresh(config: LoraConfig, vb: VarBuilder<'a>) -> Result<Self> {
        config.validate()?;
        Ok(Self { config, vb, loaded: None, used: Mutex::new(BTreeSet::new()) })
    }

    /// The adapter read from PEFT files, with its weights as constants.
    pub fn from_adapter(adapter: &PeftAdapter, dtype: candle_core::DType, device: &candle_core::Device) -> Result<Self> {
        let vb = VarBuilder::from_tensors(adapter.tensors.clone(), dtype, device);
        Ok(Self {
            config: adapter.config.clone(),
            vb,
            loaded: Some((adapter.dir.clone(), adapter.module_paths())),
            used: Mutex::new(BTreeSet::new()),
        })
    }

    pub fn config(&self) -> &LoraConfig {
        &self.config
    }

    /// Module paths that received an adapter so far.
    pub fn adapted_modules(&self) -> Vec<String> {
        self.used.lock().expect("lora builder lock").iter().cloned().collect()
    }

    fn adapter_for(&self, path: &str, in_dim: usize, out_dim: usize) -> Result<Option<Adapter>> {
        if !self.config.targets_path(path)? {
            return Ok(None);
        }
        if let Some((dir, present)) = &self.loaded {
            if !present.contains(path) {
                return Err(Error::Adapter {
                    path: dir.clone(),
                    message: format!("the adapter config targets module '{path}' but the file has no lora_A/lora_B for it"),
                });
            }
        }
        let r = self.config.r;
        let a_init = match self.config.init {
            LoraInit::Gaussian => Init::Randn { mean: 0.0, stdev: 1.0 / r as f64 },
            LoraInit::Kaiming => {
                let bound = 1.0 / (in_dim as f64).sqrt();
                Init::Uniform { lo: -bound, up: bound }
            }
        };
        let vb = self.vb.pp(path);
        let shape_error = |e: candle_core::Error| -> Error {
            match &self.loaded {
                Some((dir, _)) => {
                    Error::Adapter { path: dir.clone(), message: format!("module '{path}' ({in_dim} → {out_dim}, r = {r}): {e}") }
                }
                None => Error::Candle(e),
            }
        };
        let a = vb.pp("lora_A").get_with_hints((r, in_dim), "weight", a_init).map_err(shape_error)?;
        let b = vb.pp("lora_B").get_with_hints((out_dim, r), "weight", Init::Const(0.0)).map_err(shape_error)?;
        self.used.lock().expect("lora builder lock").insert(path.to_string());
        Ok(Some(Adapter { a: Linear::new(a, None), b: Linear::new(b, None), scale: self.config.scale(), dropout: self.config.dropout }))
    }

    /// For a loaded adapter: errors if the file holds adapters for modules the model never built.
    pub fn finish(&self) -> Result<()> {
        if let Some((dir, present)) = &self.loaded {
            let used = self.used.lock().expect("lora builder lock");
            let unused: Vec<&String> = present.iter().filter(|p| !used.contains(*p)).collect();
            if !unused.is_empty() {
                return Err(Error::Adapter {
                    path: dir.clone(),
                    message: format!("the adapter has weights for modules this model does not have or does not target: {unused:?}"),
                });
            }
        }
        Ok(())
    }
}

#[derive(Debug, Clone)]
struct Adapter {
    a: Linear,
    b: Linear,
    scale: f64,
    dropout: f32,
}

/// A linear layer with an optional LoRA adapter: `y = W x + b + scale · B A dropout(x)`.
#[derive(Debug, Clone)]
pub struct LoraLinear {
    base: Linear,
    adapter: Option<Adapter>,
    merged: bool,
}

impl LoraLinear {
    /// Builds the base layer from `vb` (keys `weight`, `bias`) and, when `lora` targets `vb`'s path, its adapter.
    pub fn new(in_dim: usize, out_dim: usize, bias: bool, vb: VarBuilder, lora: Option<&LoraBuilder>) -> Result<Self> {
        let path = vb.prefix();
        let base = if bias { candle_nn::linear(in_dim, out_dim, vb)? } else { candle_nn::linear_no_bias(in_dim, out_dim, vb)? };
        let adapter = match lora {
            Some(l) => l.adapter_for(&path, in_dim, out_dim)?,
            None => None,
        };
        Ok(Self { base, adapter, merged: false })
    }

    /// Wraps an existing layer without an adapter.
    pub fn plain(base: Linear) -> Self {
        Self { base, adapter: None, merged: false }
    }

    pub fn has_adapter(&self) -> bool {
        self.adapter.is_some()
    }

    pub fn is_merged(&self) -> bool {
        self.merged
    }

    pub fn base(&self) -> &Linear {
        &self.base
    }

    /// `scale · B A`, shaped like the base weight.
    fn delta(&self) -> Result<Option<Tensor>> {
        let Some(ad) = &self.adapter else { return Ok(None) };
        let w = self.base.weight();
        Ok(Some((ad.b.weight().matmul(ad.a.weight())? * ad.scale)?.to_dtype(w.dtype())?))
    }

    /// Folds the adapter into the base weight (`W += scale · B A`); the forward pass is then a plain linear.
    pub fn merge(&mut self) -> Result<()> {
        if self.merged {
            return Err(Error::Config("merge: the adapter is already merged".into()));
        }
        if let Some(delta) = self.delta()? {
            self.base = Linear::new((self.base.weight() + delta)?, self.base.bias().cloned());
            self.merged = true;
        }
        Ok(())
    }

    /// Undoes [`LoraLinear::merge`].
    pub fn unmerge(&mut self) -> Result<()> {
        if !self.merged {
            return Err(Error::Config("unmerge: the adapter is not merged".into()));
        }
        if let Some(delta) = self.delta()? {
            self.base = Linear::new((self.base.weight() - delta)?, self.base.bias().cloned());
        }
        self.merged = false;
        Ok(())
    }

    /// `x Wᵀ + b` of the base layer. A frozen (non-`Var`) base weight goes through [`FrozenMatmul`] on
    /// every device and dtype, so that backward computes only the input's gradient: candle's own matmul
    /// backward computes a gradient for both operands, constants included — for a frozen 7 B base,
    /// weight-sized gradients that are never used, and a third of the backward FLOPs. Passes that track no
    /// gradient (inference) take candle's plain linear.
    fn base_forward(&self, xs: &Tensor) -> candle_core::Result<Tensor> {
        let w = self.base.weight();
        if w.is_variable() || !xs.track_op() {
            return self.base.forward(xs);
        }
        if xs.dtype() != w.dtype() {
            candle_core::bail!(
                "lora linear {:?}: the input is {:?} but the base weight is {:?} (cast activations to the base dtype first)",
                w.dims(),
                xs.dtype(),
                w.dtype()
            )
        }
        let (in_dim, out_dim) = (w.dim(1)?, w.dim(0)?);
        let mut out_shape = xs.dims().to_vec();
        let rows = xs.elem_count() / in_dim;
        let x2 = xs.contiguous()?.reshape((rows, in_dim))?;
        let y = x2.apply_op1(FrozenMatmul { weight: w.contiguous()? })?;
        *out_shape.last_mut().expect("rank ≥ 1") = out_dim;
        let y = y.reshape(out_shape)?;
        match self.base.bias() {
            Some(b) => y.broadcast_add(b),
            None => Ok(y),
        }
    }

    /// Forward pass; `rng` (training passes) enables the adapter dropout.
    pub fn forward_t(&self, xs: &Tensor, rng: Option<&maq::nn::TrainRng>) -> candle_core::Result<Tensor> {
        let y = self.base_forward(xs)?;
        match (&self.adapter, self.merged) {
            (Some(ad), false) => {
                let dtype = ad.a.weight().dtype();
                let h = maq::nn::dropout(&xs.to_dtype(dtype)?, ad.dropout, rng)?;
                let low = ad.b.forward(&ad.a.forward(&h)?)?;
                let low = (low * ad.scale)?.to_dtype(y.dtype())?;
                y + low
            }
            _ => Ok(y),
        }
    }
}

impl Module for LoraLinear {
    fn forward(&self, xs: &Tensor) -> candle_core::Result<Tensor> {
        self.forward_t(xs, None)
    }
}

/// `x (N, in) ↦ x Wᵀ (N, out)` for a constant `W (out, in)`, whose backward yields only `∂x = ∂y W`.
///
/// The forward kernels are the backends' own matmul (gemm on the CPU — bf16 widened to f32 there — and
/// cuBLAS on CUDA), called on `W`'s storage with a transposed layout, so no transposed copy is made.
struct FrozenMatmul {
    weight: Tensor,
}

impl FrozenMatmul {
    /// `(m, k, n)` and `Wᵀ`'s layout, after checking that `x`'s dtype is the weight's (candle's storage-level
    /// matmul would otherwise fail with a less telling error).
    fn geometry(
        &self,
        x_l: &candle_core::Layout,
        x_dtype: candle_core::DType,
    ) -> candle_core::Result<((usize, usize, usize), candle_core::Layout)> {
        if x_dtype != self.weight.dtype() {
            candle_core::bail!("frozen-matmul: the input is {x_dtype:?}, the weight {:?}", self.weight.dtype())
        }
        let (m, k) = x_l.shape().dims2()?;
        let (n, w_k) = self.weight.dims2()?;
        if w_k != k {
            candle_core::bail!("frozen-matmul: the input has {k} features, the weight ({n}, {w_k}) reads {w_k}")
        }
        Ok(((m, k, n), self.weight.layout().transpose(0, 1)?))
    }
}

impl candle_core::CustomOp1 for FrozenMatmul {
    fn name(&self) -> &'static str {
        "frozen-matmul"
    }

    fn cpu_fwd(
        &self,
        x: &candle_core::CpuStorage,
        x_l: &candle_core::Layout,
    ) -> candle_core::Result<(candle_core::CpuStorage, candle_core::Shape)> {
        use candle_core::backend::BackendStorage;
        let ((m, k, n), wt_l) = self.geometry(x_l, x.dtype())?;
        let (w, _) = self.weight.storage_and_layout();
        let candle_core::Storage::Cpu(w) = &*w else { candle_core::bail!("frozen-matmul: the input is on the CPU, the weight is not") };
        let y = x.matmul(w, (1, m, n, k), x_l, &wt_l)?;
        Ok((y, candle_core::Shape::from((m, n))))
    }

    #[cfg(feature = "cuda")]
    fn cuda_fwd(
        &self,
        x: &candle_core::CudaStorage,
        x_l: &candle_core::Layout,
    ) -> candle_core::Result<(candle_core::CudaStorage, candle_core::Shape)> {
        use candle_core::backend::BackendStorage;
        let ((m, k, n), wt_l) = self.geometry(x_l, x.dtype())?;
        let (w, _) = self.weight.storage_and_layout();
        let candle_core::Storage::Cuda(w) = &*w else {
            candle_core::bail!("frozen-matmul: the input is on a CUDA device, the weight is not")
        };
        let y = x.matmul(w, (1, m, n, k), x_l, &wt_l)?;
        Ok((y, candle_core::Shape::from((m, n))))
    }

    fn bwd(&self, _x: &Tensor, _y: &Tensor, grad_y: &Tensor) -> candle_core::Result<Option<Tensor>> {
        Ok(Some(grad_y.matmul(&self.weight)?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, Var};

    fn weight_sized_grads(grads: &candle_core::backprop::GradStore) -> usize {
        grads.get_ids().filter_map(|id| grads.get_id(*id)).filter(|g| matches!(g.dims(), [5, 7] | [7, 5])).count()
    }

    #[test]
    fn a_frozen_base_gives_the_same_output_and_input_gradient_without_a_weight_gradient() -> candle_core::Result<()> {
        let dev = Device::Cpu;
        let (w, b) = (Tensor::randn(0f32, 1.0, (5, 7), &dev)?, Tensor::randn(0f32, 1.0, 5, &dev)?);
        let x = Var::from_tensor(&Tensor::randn(0f32, 1.0, (2, 3, 7), &dev)?)?;
        let frozen = LoraLinear::plain(Linear::new(w.clone(), Some(b.clone())));
        let y = frozen.forward(x.as_tensor())?;
        let y_ref = Linear::new(w, Some(b)).forward(x.as_tensor())?;
        assert_eq!(y.dims(), [2, 3, 5]);
        assert!((&y - &y_ref)?.abs()?.max_all()?.to_scalar::<f32>()? < 1e-5);
        let grads = y.sqr()?.sum_all()?.backward()?;
        let grads_ref = y_ref.sqr()?.sum_all()?.backward()?;
        let (gx, gx_ref) = (grads.get(x.as_tensor()).expect("input gradient"), grads_ref.get(x.as_tensor()).expect("input gradient"));
        assert!((gx - gx_ref)?.abs()?.max_all()?.to_scalar::<f32>()? < 1e-4);
        assert_eq!(weight_sized_grads(&grads_ref), 1, "candle's matmul backward computes the constant weight's gradient");
        assert_eq!(weight_sized_grads(&grads), 0, "the frozen path must not");
        Ok(())
    }

    /// A bf16 base (f32 adapter) goes through the frozen path too: bf16 output, the input gradient of
    /// candle's own bf16 linear, no weight-sized gradient, and the f32 adapter's gradients in f32.
    #[test]
    fn a_bf16_base_with_an_f32_adapter_has_no_weight_gradient() -> candle_core::Result<()> {
        let dev = Device::Cpu;
        let (w, b) =
            (Tensor::randn(0f32, 1.0, (5, 7), &dev)?.to_dtype(DType::BF16)?, Tensor::randn(0f32, 1.0, 5, &dev)?.to_dtype(DType::BF16)?);
        let x = Var::from_tensor(&Tensor::randn(0f32, 1.0, (2, 3, 7), &dev)?.to_dtype(DType::BF16)?)?;
        let (a_var, b_var) = (Var::randn(0f32, 0.3, (2, 7), &dev)?, Var::randn(0f32, 0.3, (5, 2), &dev)?);
        let adapter = Adapter {
            a: Linear::new(a_var.as_tensor().clone(), None),
            b: Linear::new(b_var.as_tensor().clone(), None),
            scale: 0.5,
            dropout: 0.0,
        };
        let layer = LoraLinear { base: Linear::new(w.clone(), Some(b.clone())), adapter: Some(adapter), merged: false };
        let y = layer.forward(x.as_tensor())?;
        assert_eq!((y.dtype(), y.dims()), (DType::BF16, &[2usize, 3, 5][..]));
        let y_ref = (Linear::new(w, Some(b)).forward(x.as_tensor())?
            + (x.as_tensor()
                .to_dtype(DType::F32)?
                .broadcast_matmul(&a_var.as_tensor().t()?)?
                .broadcast_matmul(&b_var.as_tensor().t()?)?
                * 0.5)?
                .to_dtype(DType::BF16)?)?;
        let to32 = |t: &Tensor| t.to_dtype(DType::F32);
        let scale = to32(&y_ref)?.abs()?.max_all()?.to_scalar::<f32>()?;
        // Both sides round to bf16 (8 significant bits) after f32 accumulation: a few bf16 ulps apart.
        assert!(to32(&(&y - &y_ref)?)?.abs()?.max_all()?.to_scalar::<f32>()? <= scale / 64.0);
        let grads = to32(&y)?.sqr()?.sum_all()?.backward()?;
        assert_eq!(weight_sized_grads(&grads), 0, "no gradient for the frozen bf16 weight");
        let gx = grads.get(x.as_tensor()).expect("input gradient");
        assert_eq!(gx.dtype(), DType::BF16);
        for v in [&a_var, &b_var] {
            let g = grads.get(v.as_tensor()).expect("adapter gradient");
            assert_eq!(g.dtype(), DType::F32);
            assert!(g.abs()?.sum_all()?.to_scalar::<f32>()? > 0.0);
        }
        // An input in another dtype than the base is refused with both dtypes named.
        let err = layer.forward(&Var::randn(0f32, 1.0, (2, 7), &dev)?.as_tensor().clone()).unwrap_err().to_string();
        assert!(err.contains("F32") && err.contains("BF16"), "{err}");
        Ok(())
    }
}
