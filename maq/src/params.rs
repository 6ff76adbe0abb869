//! Variable builders: a shape-recording one for parameter audits and a seeded one for reproducible training.

use std::collections::{BTreeMap, HashMap};
use std::sync::{Arc, Mutex};

use candle_core::{DType, Device, Shape, Tensor, Var};
use candle_nn::init::{FanInOut, NormalOrUniform};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, StandardNormal};

use crate::Result;

/// The count behind [`parameter_epoch`].
static PARAMETER_EPOCH: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

/// The parameter epoch: a count of in-place parameter updates in this process, so that values derived
/// from a `Var`'s contents (e.g. a convolution kernel in Winograd form) can be cached ([`EpochCache`]) and
/// known to be stale: a `Var` keeps its identity when updated in place, and candle keeps no version of it.
/// A value cached from a `Var` at epoch `e` is valid while this still returns `e`. So every in-place update of
/// parameter values goes through one API that bumps it: [`set_var`] (and [`crate::train::AdamW::step`],
/// which updates in place and calls [`parameters_changing`]). Code that writes a `Var` by any other path
/// (`Var::set`, an in-place op) must call [`parameters_changing`] first.
pub fn parameter_epoch() -> u64 {
    PARAMETER_EPOCH.load(std::sync::atomic::Ordering::Acquire)
}

/// Marks every parameter-derived cache stale; call before parameters are updated in place.
pub fn parameters_changing() {
    PARAMETER_EPOCH.fetch_add(1, std::sync::atomic::Ordering::AcqRel);
}

/// Values derived from parameters (a kernel in Winograd form, a folded batch norm or attention), one per
/// key (a dtype, a tile size, `()`), kept while the [`parameter_epoch`] they were made at is current. Clones
/// share the values, as clones of a model share its parameters.
#[derive(Debug)]
pub struct EpochCache<K, V> {
    kept: Arc<Mutex<EpochValues<K, V>>>,
}

/// The values of an [`EpochCache`], by key, and the epoch they were made at.
#[derive(Debug)]
struct EpochValues<K, V> {
    epoch: u64,
    values: Vec<(K, V)>,
}

impl<K, V> Clone for EpochCache<K, V> {
    fn clone(&self) -> Self {
        Self { kept: self.kept.clone() }
    }
}

impl<K, V> Default for EpochCache<K, V> {
    fn default() -> Self {
        Self { kept: Arc::new(Mutex::new(EpochValues { epoch: 0, values: Vec::new() })) }
    }
}

impl<K: PartialEq, V: Clone> EpochCache<K, V> {
    /// The value for `key` made at the current epoch, made by `make` if there is none. The epoch is read
    /// before `make` runs, so a value made while parameters change is kept under the older epoch, and so
    /// remade at its next use.
    pub fn get_or_insert_with<E>(&self, key: K, make: impl FnOnce() -> std::result::Result<V, E>) -> std::result::Result<V, E> {
        let epoch = parameter_epoch();
        let mut kept = self.kept.lock().expect("parameter-derived cache poisoned");
        if kept.epoch != epoch {
            kept.epoch = epoch;
            kept.values.clear();
        }
        if let Some((_, value)) = kept.values.iter().find(|(k, _)| *k == key) {
            return Ok(value.clone());
        }
        let value = make()?;
        kept.values.push((key, value.clone()));
        Ok(value)
    }
}

/// Writes `value` into `var` in place, marking parameter-derived caches stale: the way to change a
/// parameter outside the optimizer.
pub fn set_var(var: &Var, value: &Tensor) -> Result<()> {
    parameters_changing();
    var.set(value)?;
    Ok(())
}

/// Every tensor a model asked for while being built, by name, with its shape.
///
/// Built by running the model's real constructor on a [`VarBuilder`] whose backend records each request and
/// hands back a broadcast zero scalar, so a 7 B-parameter model is counted without allocating its weights.
#[derive(Debug, Clone, Default)]
pub struct ParamCount {
    shapes: BTreeMap<String, Vec<usize>>,
}

struct ShapeRecorder {
    shapes: Arc<Mutex<BTreeMap<String, Vec<usize>>>>,
}

impl SimpleBackend for ShapeRecorder {
    fn get(&self, s: Shape, name: &str, _h: Init, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        let mut shapes = self.shapes.lock().expect("shape recorder lock");
        if let Some(prev) = shapes.get(name) {
            if prev.as_slice() != s.dims() {
                candle_core::bail!("{name} requested twice with different shapes: {prev:?} and {:?}", s.dims())
            }
        }
        shapes.insert(name.to_string(), s.dims().to_vec());
        // One element, broadcast: stride-0 views cost nothing whatever the shape.
        Tensor::zeros((), dtype, dev)?.broadcast_as(s)
    }

    fn get_unchecked(&self, name: &str, _dtype: DType, _dev: &Device) -> candle_core::Result<Tensor> {
        candle_core::bail!("parameter audit: {name} was requested without a shape, so it cannot be counted")
    }

    fn contains_tensor(&self, _name: &str) -> bool {
        // Optional weights must be decided by the config, not by what a file happens to hold.
        false
    }
}

impl ParamCount {
    /// Runs `build` on a shape-recording builder and returns what it built and every tensor it requested.
    pub fn record<T>(dtype: DType, build: impl FnOnce(VarBuilder) -> Result<T>) -> Result<(T, ParamCount)> {
        let shapes = Arc::new(Mutex::new(BTreeMap::new()));
        let vb = VarBuilder::from_backend(Box::new(ShapeRecorder { shapes: shapes.clone() }), dtype, Device::Cpu);
        let built = build(vb)?;
        let shapes = shapes.lock().expect("shape recorder lock").clone();
        Ok((built, ParamCount { shapes }))
    }

    pub fn from_shapes(shapes: impl IntoIterator<Item = (String, Vec<usize>)>) -> Self {
        Self { shapes: shapes.into_iter().collect() }
    }

    /// Tensors by name, sorted.
    pub fn shapes(&self) -> &BTreeMap<String, Vec<usize>> {
        &self.shapes
    }

    /// Total number of elements.
    pub fn total(&self) -> usize {
        self.shapes.values().map(|s| s.iter().product::<usize>()).sum()
    }

    /// Elements of the tensors at or under module path `prefix` (`prefix` itself or `prefix.*`).
    pub fn under(&self, prefix: &str) -> usize {
        self.shapes.iter().filter(|(name, _)| is_under(name, prefix)).map(|(_, s)| s.iter().product::<usize>()).sum()
    }

    /// Keeps only the tensors for which `keep(name)` holds (e.g. to drop non-trainable buffers).
    pub fn filter(&self, keep: impl Fn(&str) -> bool) -> ParamCount {
        ParamCount { shapes: self.shapes.iter().filter(|(n, _)| keep(n)).map(|(n, s)| (n.clone(), s.clone())).collect() }
    }
}

/// One row of a parameter audit.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct AuditComponent {
    pub name: String,
    pub params: usize,
    pub trainable: bool,
}

/// A model's parameters by component, with its query provider and router broken out.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Audit {
    pub backbone: String,
    /// Which query provider was audited (`fixed`, `placeholder`, `maq`).
    pub queries: String,
    pub components: Vec<AuditComponent>,
    pub total_params: usize,
    pub trainable_params: usize,
    /// The query provider, its router included.
    pub query_params: usize,
    pub router_params: usize,
    /// The query parameters of the backbone's own (default) provider.
    pub default_query_params: usize,
    /// `(query_params − default_query_params) / total_params × 100`.
    pub overhead_percent: f64,
}

impl Audit {
    /// Splits `count` into components: each `(label, prefixes, trainable)` takes the tensors under its
    /// prefixes; tensors under none are reported as `other` so nothing goes uncounted.
    pub fn from_count(
        backbone: &str,
        queries: &str,
        count: &ParamCount,
        components: &[(&str, &[&str], bool)],
        query_prefix: &str,
        router_prefix: &str,
        default_query_params: usize,
    ) -> Self {
        let mut rows: Vec<AuditComponent> = components
            .iter()
            .map(|(label, prefixes, trainable)| AuditComponent {
                name: label.to_string(),
                params: prefixes.iter().map(|p| count.under(p)).sum(),
                trainable: *trainable,
            })
            .filter(|c| c.params > 0)
            .collect();
        let other: usize = count
            .shapes()
            .iter()
            .filter(|(name, _)| !components.iter().any(|(_, ps, _)| ps.iter().any(|p| is_under(name, p))))
            .map(|(_, s)| s.iter().product::<usize>())
            .sum();
        if other > 0 {
            rows.push(AuditComponent { name: "other".into(), params: other, trainable: true });
        }
        let total = count.total();
        let query_params = count.under(query_prefix);
        Audit {
            backbone: backbone.into(),
            queries: queries.into(),
            trainable_params: rows.iter().filter(|c| c.trainable).map(|c| c.params).sum(),
            components: rows,
            total_params: total,
            query_params,
            router_params: count.under(router_prefix),
            default_query_params,
            overhead_percent: (query_params as f64 - default_query_params as f64) / total.max(1) as f64 * 100.0,
        }
    }
}

/// The projected memory of LoRA fine-tuning, from the parameter counts of the real constructor (nothing
/// allocated): frozen base weights in `base_dtype`; LoRA and the modules trained in full in f32 with an
/// f32 gradient and AdamW's two f32 moments each. Activations (which grow with batch and sequence length)
/// are not included.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct FinetuneMemory {
    pub base_params: usize,
    pub lora_params: usize,
    /// The modules trained in full (heads, queries, ...).
    pub trained_in_full_params: usize,
    pub base_dtype: String,
    pub base_bytes: usize,
    pub trainable_weight_bytes: usize,
    pub gradient_bytes: usize,
    pub optimizer_bytes: usize,
    pub total_bytes: usize,
}

impl FinetuneMemory {
    /// The projection for a model of `total_params` of which `lora_params` are LoRA matrices and
    /// `trained_in_full_params` train in full; the rest is frozen base in `base_dtype`.
    pub fn new(total_params: usize, lora_params: usize, trained_in_full_params: usize, base_dtype: DType) -> Self {
        let base_params = total_params - lora_params - trained_in_full_params;
        let trainable = lora_params + trained_in_full_params;
        let base_bytes = base_params * base_dtype.size_in_bytes();
        let (trainable_weight_bytes, gradient_bytes, optimizer_bytes) = (4 * trainable, 4 * trainable, 8 * trainable);
        Self {
            base_params,
            lora_params,
            trained_in_full_params,
            base_dtype: format!("{base_dtype:?}").to_lowercase(),
            base_bytes,
            trainable_weight_bytes,
            gradient_bytes,
            optimizer_bytes,
            total_bytes: base_bytes + trainable_weight_bytes + gradient_bytes + optimizer_bytes,
        }
    }
}

/// Whether `name` is the module path `prefix` or lies under it.
pub fn is_under(name: &str, prefix: &str) -> bool {
    prefix.is_empty() || name == prefix || (name.starts_with(prefix) && name.as_bytes().get(prefix.len()) == Some(&b'.'))
}

/// A [`VarBuilder`] that creates missing variables in `varmap`, drawing their initial values from a RNG
/// seeded with `seed`. Construction order is deterministic, so the same seed gives the same model —
/// candle's own CPU RNG cannot be seeded.
pub fn seeded_var_builder(varmap: &VarMap, seed: u64, dtype: DType, device: &Device) -> VarBuilder<'static> {
    let backend = SeededInit { store: Store::Vars(varmap.clone()), rng: Mutex::new(rand::rngs::StdRng::seed_from_u64(seed)) };
    VarBuilder::from_backend(Box::new(backend), dtype, device.clone())
}

/// Like [`seeded_var_builder`], but the tensors are constants, not variables: frozen random base weights
/// (a LoRA fine-tuning run from a random-weight preset), which no optimizer sees and backward never tracks.
/// The same seed and construction order give the same tensors.
pub fn seeded_frozen_builder(seed: u64, dtype: DType, device: &Device) -> VarBuilder<'static> {
    let backend = SeededInit { store: Store::Frozen(Mutex::new(HashMap::new())), rng: Mutex::new(rand::rngs::StdRng::seed_from_u64(seed)) };
    VarBuilder::from_backend(Box::new(backend), dtype, device.clone())
}

/// Like [`seeded_frozen_builder`], but drawn by `device`'s own random generator directly on the device and
/// stored in `dtype`: for benchmarks of a 7 B geometry on a GPU, where drawing 7.5 B values on the host
/// takes minutes and passes through host memory. Nothing is drawn or kept on the host beyond one tensor's
/// f32 draw on the device before its cast. Not reproducible (candle's generators cannot be seeded), so
/// never the base of a run that is saved and rebuilt.
pub fn device_random_frozen_builder(dtype: DType, device: &Device) -> VarBuilder<'static> {
    VarBuilder::from_backend(Box::new(DeviceRandomInit { store: Mutex::new(HashMap::new()) }), dtype, device.clone())
}

/// The distribution an [`Init`] draws from for a tensor of `shape` (Kaiming's spread resolved).
enum Draw {
    Const(f64),
    Normal { mean: f64, std: f64 },
    Uniform { lo: f64, up: f64 },
}

impl Draw {
    fn of(shape: &Shape, init: Init) -> Self {
        match init {
            Init::Const(c) => Draw::Const(c),
            Init::Randn { mean, stdev } => Draw::Normal { mean, std: stdev },
            Init::Uniform { lo, up } => Draw::Uniform { lo, up },
            Init::Kaiming { dist, fan, non_linearity } => {
                let fan = match fan {
                    FanInOut::FanIn => FanInOut::FanIn.for_shape(shape),
                    FanInOut::FanOut => FanInOut::FanOut.for_shape(shape),
                };
                let std = non_linearity.gain() / (fan.max(1) as f64).sqrt();
                match dist {
                    NormalOrUniform::Normal => Draw::Normal { mean: 0.0, std },
                    NormalOrUniform::Uniform => {
                        let bound = 3f64.sqrt() * std;
                        Draw::Uniform { lo: -bound, up: bound }
                    }
                }
            }
        }
    }
}

struct DeviceRandomInit {
    store: Mutex<HashMap<String, Tensor>>,
}

impl SimpleBackend for DeviceRandomInit {
    fn get(&self, s: Shape, name: &str, h: Init, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        let mut store = self.store.lock().expect("device random store lock");
        if let Some(t) = store.get(name) {
            if t.shape() != &s {
                candle_core::bail!("{name}: shape mismatch, the tensor has {:?} but {:?} was requested", t.dims(), s.dims())
            }
            return t.to_dtype(dtype);
        }
        let t = match Draw::of(&s, h) {
            Draw::Const(c) => Tensor::ones(s, dtype, dev)?.affine(c, 0.0)?,
            // candle's CUDA generator draws f32 (and f64) only: draw f32, then cast.
            Draw::Normal { mean, std } => Tensor::randn(mean as f32, std as f32, s, dev)?.to_dtype(dtype)?,
            Draw::Uniform { lo, up } => Tensor::rand(lo as f32, up as f32, s, dev)?.to_dtype(dtype)?,
        };
        store.insert(name.to_string(), t.clone());
        Ok(t)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, _dev: &Device) -> candle_core::Result<Tensor> {
        match self.store.lock().expect("device random store lock").get(name) {
            Some(t) => t.to_dtype(dtype),
            None => candle_core::bail!("{name} does not exist and has no shape to initialize it with"),
        }
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.store.lock().expect("device random store lock").contains_key(name)
    }
}

/// Where a seeded builder keeps what it created, so that asking twice gives the same tensor.
enum Store {
    Vars(VarMap),
    Frozen(Mutex<HashMap<String, Tensor>>),
}

impl Store {
    fn get(&self, name: &str) -> Option<Tensor> {
        match self {
            Store::Vars(vm) => vm.data().lock().expect("varmap lock").get(name).map(|v| v.as_tensor().clone()),
            Store::Frozen(m) => m.lock().expect("frozen store lock").get(name).cloned(),
        }
    }

    /// Stores freshly drawn values and returns the tensor the model uses.
    fn insert(&self, name: &str, values: Tensor) -> candle_core::Result<Tensor> {
        match self {
            Store::Vars(vm) => {
                let var = Var::from_tensor(&values)?;
                let tensor = var.as_tensor().clone();
                vm.data().lock().expect("varmap lock").insert(name.to_string(), var);
                Ok(tensor)
            }
            Store::Frozen(m) => {
                m.lock().expect("frozen store lock").insert(name.to_string(), values.clone());
                Ok(values)
            }
        }
    }
}

struct SeededInit {
    store: Store,
    rng: Mutex<rand::rngs::StdRng>,
}

impl SeededInit {
    fn sample(&self, shape: &Shape, init: Init) -> Vec<f32> {
        let n = shape.elem_count();
        let mut rng = self.rng.lock().expect("init rng lock");
        let normal = |rng: &mut rand::rngs::StdRng, mean: f64, std: f64| -> Vec<f32> {
            (0..n)
                .map(|_| {
                    let z: f64 = StandardNormal.sample(rng);
                    (mean + std * z) as f32
                })
                .collect()
        };
        let uniform =
            |rng: &mut rand::rngs::StdRng, lo: f64, up: f64| -> Vec<f32> { (0..n).map(|_| rng.random_range(lo..=up) as f32).collect() };
        match Draw::of(shape, init) {
            Draw::Const(c) => vec![c as f32; n],
            Draw::Normal { mean, std } => normal(&mut rng, mean, std),
            Draw::Uniform { lo, up } => uniform(&mut rng, lo, up),
        }
    }
}

impl SimpleBackend for SeededInit {
    fn get(&self, s: Shape, name: &str, h: Init, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        if let Some(t) = self.store.get(name) {
            if t.shape() != &s {
                candle_core::bail!("{name}: shape mismatch, the variable has {:?} but {:?} was requested", t.dims(), s.dims())
            }
            return t.to_dtype(dtype);
        }
        let values = self.sample(&s, h);
        self.store.insert(name, Tensor::from_vec(values, s, dev)?.to_dtype(dtype)?)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, _dev: &Device) -> candle_core::Result<Tensor> {
        match self.store.get(name) {
            Some(t) => t.to_dtype(dtype),
            None => candle_core::bail!("{name} does not exist and has no shape to initialize it with"),
        }
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.store.get(name).is_some()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn epoch_cache_keeps_a_value_per_key_until_parameters_change() {
        let made = std::cell::Cell::new(0);
        let make = |key: u32| {
            made.set(made.get() + 1);
            Ok::<_, std::convert::Infallible>((key, made.get()))
        };
        // Other tests bump the epoch from their threads; retry until one round ran within one epoch.
        let kept_round = (0..1000).find_map(|_| {
            let cache = EpochCache::default();
            let shared = cache.clone();
            made.set(0);
            let epoch = parameter_epoch();
            let first = cache.get_or_insert_with(1, || make(1)).unwrap();
            let again = shared.get_or_insert_with(1, || make(1)).unwrap();
            let other = cache.get_or_insert_with(2, || make(2)).unwrap();
            (parameter_epoch() == epoch).then_some((cache, first, again, other))
        });
        let (cache, first, again, other) = kept_round.expect("the parameter epoch changed in every round");
        assert_eq!(first, again, "a clone shares the value made for the key");
        assert_eq!((first, other), ((1, 1), (2, 2)), "each key is made once, from its own key");
        parameters_changing();
        assert_eq!(cache.get_or_insert_with(1, || make(1)).unwrap(), (1, 3), "a new epoch remakes the value");
        let failing = EpochCache::<u32, u32>::default();
        assert_eq!(failing.get_or_insert_with(1, || Err("no value")), Err("no value"), "make's error is passed on");
        assert_eq!(failing.get_or_insert_with(1, || Ok::<_, &str>(7)), Ok(7), "and nothing was kept for the key");
    }

    #[test]
    fn recorder_counts_without_allocating() -> Result<()> {
        let (lin, count) = ParamCount::record(DType::F32, |vb| {
            // A 7B-sized matrix would need 200 MB; recorded, it is one scalar.
            let big = candle_nn::linear(8192, 6144, vb.pp("big"))?;
            candle_nn::linear(3, 2, vb.pp("small"))?;
            Ok(big)
        })?;
        assert_eq!(lin.weight().dims(), [6144, 8192]);
        assert_eq!(count.total(), 8192 * 6144 + 6144 + 3 * 2 + 2);
        assert_eq!(count.under("small"), 8);
        assert_eq!(count.under("smal"), 0, "prefixes match whole path segments");
        assert_eq!(count.filter(|n| !n.ends_with("bias")).total(), 8192 * 6144 + 6);
        Ok(())
    }

    /// The device-drawn builder makes tensors in the requested dtype with the init's spread, and hands back
    /// the same tensor when asked twice.
    #[test]
    fn device_random_builder_draws_in_the_dtype_with_the_init_spread() -> Result<()> {
        let vb = device_random_frozen_builder(DType::BF16, &Device::Cpu);
        let w = vb.get_with_hints((256, 1024), "w", candle_nn::init::DEFAULT_KAIMING_NORMAL)?;
        assert_eq!(w.dtype(), DType::BF16);
        let std = w.to_dtype(DType::F32)?.sqr()?.mean_all()?.sqrt()?.to_scalar::<f32>()?;
        let want = 2f32.sqrt() / (1024f32).sqrt(); // candle's default: ReLU gain √2, fan-in 1024
        assert!((std / want - 1.0).abs() < 0.05, "std {std}, expected {want}");
        let ones = vb.get_with_hints(8, "ln", Init::Const(1.0))?;
        assert_eq!(ones.to_dtype(DType::F32)?.to_vec1::<f32>()?, vec![1.0; 8]);
        let again = vb.get_with_hints((256, 1024), "w", Init::Const(0.0))?;
        assert_eq!((again - &w)?.abs()?.to_dtype(DType::F32)?.sum_all()?.to_scalar::<f32>()?, 0.0, "asked twice, the same tensor");
        assert!(vb.get_with_hints((3, 3), "w", Init::Const(0.0)).is_err(), "another shape is an error");
        Ok(())
    }

    #[test]
    fn seeded_builder_is_reproducible() -> Result<()> {
        let build = |seed| -> Result<Vec<f32>> {
            let vm = VarMap::new();
            let vb = seeded_var_builder(&vm, seed, DType::F32, &Device::Cpu);
            let lin = candle_nn::linear(4, 3, vb.pp("l"))?;
            assert_eq!(vm.all_vars().len(), 2);
            Ok(lin.weight().flatten_all()?.to_vec1::<f32>()?)
        };
        assert_eq!(build(7)?, build(7)?);
        assert_ne!(build(7)?, build(8)?);
        Ok(())
    }
}
