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
                Some((dir, _)) => Error::Adapter { path: dir.clone(), message: format!("module '{path}' ({in_dim} → {out_dim}, r = {r}): {e}") },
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

    /// Forward pass; `rng` (training passes) enables the adapter dropout.
    pub fn forward_t(&self, xs: &Tensor, rng: Option<&maq::nn::TrainRng>) -> candle_core::Result<Tensor> {
        let y = self.base.forward(xs)?;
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
