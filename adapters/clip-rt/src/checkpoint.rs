//! Loading a CLIP-RT+ (or plain OpenCLIP) checkpoint directory as open_clip and CLIP-RT+ write them:
//!
//! - the model config: `open_clip_config.json` (`{"model_cfg", "preprocess_cfg"}` or a bare model config, see
//!   [`crate::open_clip_config`]); without one (a training run's `epoch_N.pt` alone) the geometry is the
//!   preset's ([`ClipRtLoadOptions::preset`], default `libero`), checked against every tensor;
//! - the weights, first found of: `open_clip_model.safetensors`, `open_clip_pytorch_model.bin` (a torch.save
//!   state dict), `epoch_latest.pt` or the highest `epoch_N.pt` (open_clip's training checkpoints,
//!   `{"epoch", "name", "state_dict", "optimizer"}`, DDP's `module.` prefixes stripped), `model.safetensors`;
//!   safetensors are memory-mapped, pickles read tensor by tensor, any float dtype converted when read;
//! - `tokenizer.json` when present, else the bundled CLIP BPE.
//!
//! CLIP-RT+'s `CLIP(use_action_decoder=True)` registers its text towers twice (`text.*` beside the top-level
//! names, `text2.*` beside the `*2` names), so its state dicts hold every text tensor under both spellings;
//! either loads. The action chunk comes from the decoder's tensors (`positional_embedding2` has 2 + K rows,
//! `action_head.fc2` A outputs). A checkpoint without decoder keys (a plain OpenCLIP, where CLIP-RT+
//! fine-tuning starts) loads as the towers, the decoder and head then start fresh. Missing, unexpected,
//! mis-shaped and non-finite tensors are errors naming the file and the key.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use candle_core::pickle::PthTensors;
use candle_core::safetensors::MmapedSafetensors;
use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::VarBuilder;
use maq::params::is_under;
use maq::QueryConfig;

use crate::config::ClipRtConfig;
use crate::model::{is_clip_rt_addition, HEAD_PREFIX, QUERY_PREFIX};
use crate::open_clip_config::{read_open_clip_config, OPEN_CLIP_CONFIG_FILE};
use crate::tokenizer::ClipTokenizer;
use crate::{Error, Result};

pub const OPEN_CLIP_SAFETENSORS: &str = "open_clip_model.safetensors";
pub const OPEN_CLIP_PICKLE: &str = "open_clip_pytorch_model.bin";
pub const TOKENIZER_FILE: &str = "tokenizer.json";

/// What a directory's files leave open.
#[derive(Debug, Clone, Default)]
pub struct ClipRtLoadOptions {
    /// The geometry when the directory has no `open_clip_config.json`, and the rest of the config (chunk for a
    /// checkpoint without a decoder, prompt, camera); default [`ClipRtConfig::libero`].
    pub preset: Option<ClipRtConfig>,
    /// The query provider (default: CLIP-RT+'s pad tokens). A MAQ provider starts fresh: foreign checkpoints
    /// have none.
    pub queries: Option<QueryConfig>,
    /// The weights file, relative to the directory, when not the first of the usual names.
    pub weights_file: Option<PathBuf>,
}

fn file_error(path: &Path, message: impl std::fmt::Display) -> Error {
    Error::Checkpoint(format!("{}: {message}", path.display()))
}

/// The tensors of one weights file under their canonical names (top-level / `*2`, no `module.`).
enum WeightFile {
    Safetensors(MmapedSafetensors),
    Pickle(PthTensors),
}

pub(crate) struct CheckpointTensors {
    path: PathBuf,
    file: WeightFile,
    /// Canonical name → (stored name, shape).
    names: BTreeMap<String, (String, Vec<usize>)>,
}

/// CLIP-RT+'s alias of a stored name: `text.X` is the top-level `X`; `text2.X` is X's `*2` name.
fn canonical_name(stored: &str) -> String {
    if let Some(rest) = stored.strip_prefix("text.") {
        return rest.to_string();
    }
    if let Some(rest) = stored.strip_prefix("text2.") {
        for part in ["token_embedding", "positional_embedding", "transformer", "ln_final", "text_projection"] {
            if rest == part || rest.starts_with(&format!("{part}.")) {
                return format!("{part}2{}", &rest[part.len()..]);
            }
        }
    }
    stored.to_string()
}

/// Tensor names and shapes as a file stores them.
type StoredNames = Vec<(String, Vec<usize>)>;

/// The tensors of a torch pickle (`.bin`, `.pt`, `.pth`) or a safetensors file, with their stored names
/// and shapes.
fn read_weight_file(path: &Path) -> Result<(WeightFile, StoredNames)> {
    let is_pickle = path.extension().and_then(|e| e.to_str()).is_some_and(|e| e == "bin" || e == "pt" || e == "pth");
    if is_pickle {
        // A training checkpoint holds the weights under "state_dict"; a saved state dict is the top level.
        let pth = PthTensors::new(path, Some("state_dict"))
            .or_else(|_| PthTensors::new(path, None))
            .map_err(|e| file_error(path, format!("cannot read the PyTorch pickle: {e}")))?;
        let stored = pth.tensor_infos().iter().map(|(n, i)| (n.clone(), i.layout.dims().to_vec())).collect();
        return Ok((WeightFile::Pickle(pth), stored));
    }
    // SAFETY: the file is only read; a checkpoint changed while it is mapped is the caller's to avoid.
    let st = unsafe { MmapedSafetensors::new(path) }.map_err(|e| file_error(path, format!("not a readable safetensors file: {e}")))?;
    let stored = st.tensors().into_iter().map(|(n, v)| (n, v.shape().to_vec())).collect();
    Ok((WeightFile::Safetensors(st), stored))
}

/// Canonical name → (stored name, shape): DDP's `module.` dropped when every name has it, aliases mapped to
/// the top-level / `*2` names (those read when both are stored; the two must agree in shape).
fn canonical_names(path: &Path, stored: StoredNames) -> Result<BTreeMap<String, (String, Vec<usize>)>> {
    let strip_module = stored.iter().all(|(n, _)| n.starts_with("module."));
    let bare = |name: &str| {
        if strip_module {
            name["module.".len()..].to_string()
        } else {
            name.to_string()
        }
    };
    let mut sorted: Vec<(String, String, Vec<usize>)> = stored.into_iter().map(|(name, shape)| (bare(&name), name, shape)).collect();
    let is_alias = |n: &str| n.starts_with("text.") || n.starts_with("text2.");
    sorted.sort_by(|a, b| (is_alias(&a.0), &a.0).cmp(&(is_alias(&b.0), &b.0)));
    let mut names = BTreeMap::new();
    for (bare, name, shape) in sorted {
        let canonical = canonical_name(&bare);
        match names.get(&canonical) {
            Some((first, s)) if *s != shape => {
                return Err(file_error(path, format!("'{name}' {shape:?} and its alias '{first}' {s:?} disagree")));
            }
            Some(_) => {}
            None => {
                names.insert(canonical, (name, shape));
            }
        }
    }
    Ok(names)
}

impl CheckpointTensors {
    fn open(path: &Path) -> Result<Self> {
        let (file, stored) = read_weight_file(path)?;
        if stored.is_empty() {
            return Err(file_error(path, "holds no tensors"));
        }
        Ok(Self { path: path.to_path_buf(), file, names: canonical_names(path, stored)? })
    }

    pub(crate) fn shape(&self, name: &str) -> Option<&[usize]> {
        self.names.get(name).map(|(_, s)| s.as_slice())
    }

    /// `name` in `dtype` on `dev`, checked finite.
    fn load(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        let Some((stored, _)) = self.names.get(name) else { candle_core::bail!("{}: no tensor '{name}'", self.path.display()) };
        let t = match &self.file {
            WeightFile::Safetensors(st) => st.load(stored, &Device::Cpu)?,
            WeightFile::Pickle(p) => {
                p.get(stored)?.ok_or_else(|| candle_core::Error::Msg(format!("{}: tensor '{stored}' vanished", self.path.display())))?
            }
        };
        // One reduction, not a host copy of the values: the sum is finite only when every value is.
        if !t.to_dtype(DType::F32)?.sum_all()?.to_scalar::<f32>()?.is_finite() {
            candle_core::bail!("{}: tensor '{stored}' has NaN or infinite values", self.path.display())
        }
        t.to_dtype(dtype)?.to_device(dev)
    }
}

impl SimpleBackend for CheckpointTensors {
    fn get(&self, s: Shape, name: &str, _h: candle_nn::Init, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        match self.shape(name) {
            None => candle_core::bail!("{}: no tensor '{name}'", self.path.display()),
            Some(have) if have != s.dims() => {
                candle_core::bail!("{}: tensor '{name}' has shape {have:?}, the model expects {:?}", self.path.display(), s.dims())
            }
            Some(_) => self.load(name, dtype, dev),
        }
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        self.load(name, dtype, dev)
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.names.contains_key(name)
    }
}

/// `epoch_N.pt` → N (`epoch_latest.pt` → the largest).
fn epoch_of(name: &str) -> Option<u64> {
    let n = name.strip_prefix("epoch_")?.strip_suffix(".pt")?;
    if n == "latest" {
        Some(u64::MAX)
    } else {
        n.parse().ok()
    }
}

/// The newest training checkpoint in `dir`, if any.
fn newest_epoch(dir: &Path) -> Option<PathBuf> {
    let entries = std::fs::read_dir(dir).ok()?;
    entries
        .filter_map(|e| e.ok())
        .filter_map(|e| Some((epoch_of(e.file_name().to_str()?)?, e.path())))
        .max_by_key(|(n, _)| *n)
        .map(|(_, p)| p)
}

/// The weights file of `dir` (see the module doc for the order).
fn weights_file(dir: &Path, options: &ClipRtLoadOptions) -> Result<PathBuf> {
    if let Some(f) = &options.weights_file {
        let path = dir.join(f);
        return if path.is_file() { Ok(path) } else { Err(file_error(&path, "no such weights file")) };
    }
    for name in [OPEN_CLIP_SAFETENSORS, OPEN_CLIP_PICKLE] {
        if dir.join(name).is_file() {
            return Ok(dir.join(name));
        }
    }
    if let Some(p) = newest_epoch(dir) {
        return Ok(p);
    }
    if dir.join("model.safetensors").is_file() {
        return Ok(dir.join("model.safetensors"));
    }
    Err(file_error(dir, format!("no weights: none of {OPEN_CLIP_SAFETENSORS}, {OPEN_CLIP_PICKLE}, epoch_N.pt, model.safetensors")))
}

/// Whether `dir` looks like an open_clip / CLIP-RT+ checkpoint directory (by file names only: cheap, for
/// telling it from the other backbones' layouts and from policies `maq` saved, which have a `config.json`).
pub fn is_clip_rt_checkpoint(dir: &Path) -> bool {
    if !dir.is_dir() {
        return false;
    }
    [OPEN_CLIP_CONFIG_FILE, OPEN_CLIP_SAFETENSORS, OPEN_CLIP_PICKLE].iter().any(|f| dir.join(f).is_file()) || newest_epoch(dir).is_some()
}

/// Number of `prefix.N.*` blocks among the tensor names.
fn count_blocks<'a>(names: impl Iterator<Item = &'a String>, prefix: &str) -> usize {
    names.filter_map(|n| n.strip_prefix(&format!("{prefix}."))?.split('.').next()?.parse::<usize>().ok()).map(|i| i + 1).max().unwrap_or(0)
}

/// The chunk and head of a checkpoint with a decoder, from its tensors' shapes.
fn decoder_geometry(cfg: &mut ClipRtConfig, t: &CheckpointTensors) -> Result<()> {
    let dims = |name: &str| -> Result<Vec<usize>> {
        match t.shape(name) {
            Some(s) if s.len() == 2 => Ok(s.to_vec()),
            Some(s) => Err(file_error(&t.path, format!("'{name}' has shape {s:?}, expected 2-d"))),
            None => Err(file_error(&t.path, format!("has decoder tensors but no '{name}'"))),
        }
    };
    let context = dims("positional_embedding2")?[0];
    let (fc1, fc2) = (dims(&format!("{HEAD_PREFIX}.fc1.weight"))?, dims(&format!("{HEAD_PREFIX}.fc2.weight"))?);
    let action_dim = fc2[0];
    let k = context.saturating_sub(2);
    if action_dim == 0 || k == 0 || k % action_dim != 0 {
        return Err(file_error(
            &t.path,
            format!("positional_embedding2 has {context} rows: 2 + K with K a multiple of the {action_dim} actions expected"),
        ));
    }
    cfg.action_dim = action_dim;
    cfg.chunk_size = k / action_dim;
    cfg.head_hidden_dim = fc1[0];
    cfg.head_blocks = count_blocks(t.names.keys(), &format!("{HEAD_PREFIX}.mlp_resnet_blocks"));
    Ok(())
}

/// Compares the file's tensors with what `cfg` builds: missing (the decoder and head only when the file has
/// any of them), unexpected and mis-shaped names.
fn check_tensors(cfg: &ClipRtConfig, t: &CheckpointTensors, has_decoder: bool, hint: &str) -> Result<()> {
    let expected = crate::audit::count(cfg)?;
    let mut problems = Vec::new();
    for (name, shape) in expected.shapes() {
        let required = !is_under(name, QUERY_PREFIX) && (has_decoder || !is_clip_rt_addition(name));
        match t.shape(name) {
            None if required => problems.push(format!("missing tensor '{name}' {shape:?}")),
            Some(have) if have != shape.as_slice() => {
                problems.push(format!("tensor '{name}' has shape {have:?}, the model expects {shape:?}"))
            }
            _ => {}
        }
    }
    for (name, (stored, _)) in &t.names {
        if !expected.shapes().contains_key(name) || is_under(name, QUERY_PREFIX) {
            problems.push(format!("unexpected tensor '{stored}'"));
        }
    }
    if problems.is_empty() {
        return Ok(());
    }
    let shown = problems.len().min(20);
    let more = if shown < problems.len() { "; …" } else { "" };
    Err(file_error(&t.path, format!("{} tensor problem(s){hint}: {}{more}", problems.len(), problems[..shown].join("; "))))
}

/// The directory's `tokenizer.json`, else the bundled CLIP BPE; it may not have more tokens than the model
/// embeds.
fn tokenizer_for(dir: &Path, vocab_size: usize) -> Result<ClipTokenizer> {
    let path = dir.join(TOKENIZER_FILE);
    let tokenizer = if path.is_file() { ClipTokenizer::from_file(&path)? } else { ClipTokenizer::bundled()? };
    if tokenizer.vocab_size() > vocab_size {
        return Err(file_error(&path, format!("{} tokens, more than the model's vocabulary of {vocab_size}", tokenizer.vocab_size())));
    }
    Ok(tokenizer)
}

/// A checkpoint directory whose config has been derived and whose tensors have been checked against it.
pub struct ClipRtCheckpoint {
    pub dir: PathBuf,
    pub config: ClipRtConfig,
    pub weights_file: PathBuf,
    /// Whether the weights hold CLIP-RT+'s decoder and head (else: a plain OpenCLIP, decoder to train).
    pub has_decoder: bool,
    pub tokenizer: ClipTokenizer,
    tensors: Arc<CheckpointTensors>,
}

impl ClipRtCheckpoint {
    pub fn open(dir: &Path, options: &ClipRtLoadOptions) -> Result<Self> {
        if !dir.is_dir() {
            return Err(file_error(dir, "not a checkpoint directory"));
        }
        let base = options.preset.clone().unwrap_or_else(ClipRtConfig::libero);
        let config_path = dir.join(OPEN_CLIP_CONFIG_FILE);
        let (mut config, hint) = if config_path.is_file() {
            (read_open_clip_config(&config_path, &base)?, String::new())
        } else {
            (base.clone(), format!(" (no {OPEN_CLIP_CONFIG_FILE} in {}: the geometry is the preset's, {})", dir.display(), base.model_name))
        };
        let weights_file = weights_file(dir, options)?;
        let tensors = CheckpointTensors::open(&weights_file)?;
        let has_decoder = tensors.names.keys().any(|n| is_clip_rt_addition(n) && !is_under(n, QUERY_PREFIX));
        if has_decoder {
            decoder_geometry(&mut config, &tensors)?;
        }
        config.queries = options.queries.clone().unwrap_or_else(ClipRtConfig::placeholder_queries);
        let config_file = if config_path.is_file() { config_path.as_path() } else { dir };
        config.validate().map_err(|e| file_error(config_file, e))?;
        check_tensors(&config, &tensors, has_decoder, &hint)?;
        let tokenizer = tokenizer_for(dir, config.text.vocab_size)?;
        Ok(Self { dir: dir.to_path_buf(), config, weights_file, has_decoder, tokenizer, tensors: Arc::new(tensors) })
    }

    /// The weights as constants in `dtype` on `device`, under the names [`crate::ClipRtModel::new`] reads.
    pub fn var_builder(&self, dtype: DType, device: &Device) -> VarBuilder<'static> {
        VarBuilder::from_backend(Box::new(SharedTensors(self.tensors.clone())), dtype, device.clone())
    }

    /// Every tensor of the file by canonical name, in f32 on `device` (for full fine-tuning).
    pub fn f32_tensors(&self, device: &Device) -> Result<HashMap<String, Tensor>> {
        self.tensors.names.keys().map(|n| Ok((n.clone(), self.tensors.load(n, DType::F32, device)?))).collect()
    }
}

/// A [`CheckpointTensors`] shared by several builders.
struct SharedTensors(Arc<CheckpointTensors>);

impl SimpleBackend for SharedTensors {
    fn get(&self, s: Shape, name: &str, h: candle_nn::Init, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        self.0.get(s, name, h, dtype, dev)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        self.0.load(name, dtype, dev)
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.0.contains_tensor(name)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn aliases_map_to_the_top_level_and_star2_names() {
        assert_eq!(canonical_name("text.transformer.resblocks.3.attn.in_proj_weight"), "transformer.resblocks.3.attn.in_proj_weight");
        assert_eq!(canonical_name("text.positional_embedding"), "positional_embedding");
        assert_eq!(canonical_name("text2.token_embedding.weight"), "token_embedding2.weight");
        assert_eq!(canonical_name("text2.positional_embedding"), "positional_embedding2");
        assert_eq!(canonical_name("text2.ln_final.bias"), "ln_final2.bias");
        assert_eq!(canonical_name("text2.text_projection"), "text_projection2");
        assert_eq!(canonical_name("text2.cls_emb"), "text2.cls_emb", "unknown aliases stay and are reported");
        assert_eq!(canonical_name("visual.proj"), "visual.proj");
        assert_eq!((epoch_of("epoch_12.pt"), epoch_of("epoch_latest.pt"), epoch_of("epoch_x.pt")), (Some(12), Some(u64::MAX), None));
    }
}
