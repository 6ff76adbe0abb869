//! The tensors of a checkpoint as one [`SimpleBackend`]: the memory-mapped safetensors shards, the pickled
//! modules beside them, and the FiLM vision backbone over the shards' own; checked against what a config builds.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::{Path, PathBuf};

use candle_core::safetensors::MmapedSafetensors;
use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use serde_json::Value;

use super::files::{file_error, read_json, INDEX_FILE, SINGLE_WEIGHTS_FILE};
use super::film::{read_film_backbone, FILM_PICKLE};
use super::pickle::{find_pickle, read_pickle};
use crate::config::OftConfig;
use crate::names::is_trained_in_full;
use crate::{Error, Result};

/// The tensors of a checkpoint: the memory-mapped shards plus the (small) pickled modules.
pub(super) struct CheckpointTensors {
    shards: MmapedSafetensors,
    /// Tensor name → the file it is in, for error messages.
    file_of: HashMap<String, PathBuf>,
    pickled: HashMap<String, Tensor>,
    /// The FiLM vision backbone's pickle, where the vision tensors must come from.
    pub(super) film_file: Option<PathBuf>,
}

impl CheckpointTensors {
    pub(super) fn shape(&self, name: &str) -> Option<Vec<usize>> {
        if let Some(t) = self.pickled.get(name) {
            return Some(t.dims().to_vec());
        }
        self.file_of.contains_key(name).then(|| self.shards.get(name).ok().map(|v| v.shape().to_vec())).flatten()
    }

    pub(super) fn names(&self) -> impl Iterator<Item = &String> {
        self.file_of.keys()
    }

    /// `name` on `dev`, in `dtype` for base weights and in f32 for the modules that train in full.
    fn load(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        let dtype = if is_trained_in_full(name) { DType::F32 } else { dtype };
        let t = match self.pickled.get(name) {
            Some(t) => t.clone(),
            None => self.shards.load(name, dev).map_err(|e| e.context(format!("{}: tensor '{name}'", self.file(name))))?,
        };
        t.to_dtype(dtype)?.to_device(dev)
    }

    pub(super) fn file(&self, name: &str) -> String {
        self.file_of.get(name).map(|p| p.display().to_string()).unwrap_or_else(|| "checkpoint".into())
    }
}

impl SimpleBackend for CheckpointTensors {
    fn get(&self, s: Shape, name: &str, _h: candle_nn::Init, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        match self.shape(name) {
            None => candle_core::bail!("the checkpoint has no tensor '{name}'"),
            Some(have) if have != s.dims() => {
                candle_core::bail!("{}: tensor '{name}' has shape {have:?}, the model expects {:?}", self.file(name), s.dims())
            }
            Some(_) => self.load(name, dtype, dev),
        }
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        self.load(name, dtype, dev)
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.pickled.contains_key(name) || self.file_of.contains_key(name)
    }
}

/// Memory-maps the shards the index names (or the single `model.safetensors`).
fn open_shards(dir: &Path) -> Result<(MmapedSafetensors, HashMap<String, PathBuf>)> {
    let index_path = dir.join(INDEX_FILE);
    let (files, expected): (Vec<PathBuf>, Option<BTreeMap<String, String>>) = if index_path.is_file() {
        let index = read_json(&index_path)?;
        let map = index.get("weight_map").and_then(Value::as_object).ok_or_else(|| file_error(&index_path, "no 'weight_map' object"))?;
        let mut weight_map = BTreeMap::new();
        for (name, file) in map {
            let file = file.as_str().ok_or_else(|| file_error(&index_path, format!("weight_map['{name}'] is not a file name")))?;
            weight_map.insert(name.clone(), file.to_string());
        }
        let files: BTreeSet<&String> = weight_map.values().collect();
        (files.into_iter().map(|f| dir.join(f)).collect(), Some(weight_map))
    } else if dir.join(SINGLE_WEIGHTS_FILE).is_file() {
        (vec![dir.join(SINGLE_WEIGHTS_FILE)], None)
    } else {
        return Err(file_error(dir, format!("neither {INDEX_FILE} nor {SINGLE_WEIGHTS_FILE} is there")));
    };
    for f in &files {
        if !f.is_file() {
            return Err(file_error(f, format!("missing (named by {INDEX_FILE})")));
        }
    }
    // SAFETY: the files are only read; a checkpoint changed while it is mapped is the caller's to avoid.
    let shards = unsafe { MmapedSafetensors::multi(&files) }.map_err(|e| Error::Checkpoint(format!("cannot read the weights: {e}")))?;
    let mut file_of = HashMap::new();
    for f in &files {
        // Each shard's header alone, to know which file holds which tensor.
        let single = unsafe { MmapedSafetensors::new(f) }.map_err(|e| file_error(f, e))?;
        for (name, _) in single.tensors() {
            if let Some(previous) = file_of.insert(name.clone(), f.clone()) {
                return Err(file_error(f, format!("tensor '{name}' is also in {}", previous.display())));
            }
        }
    }
    if let Some(weight_map) = expected {
        for (name, file) in &weight_map {
            match file_of.get(name) {
                Some(f) if f.ends_with(file) => {}
                Some(f) => return Err(file_error(&index_path, format!("tensor '{name}' is in {}, the index says {file}", f.display()))),
                None => return Err(file_error(&dir.join(file), format!("tensor '{name}' (listed in {INDEX_FILE}) is missing"))),
            }
        }
        if let Some(extra) = file_of.keys().find(|n| !weight_map.contains_key(*n)) {
            return Err(file_error(&file_of[extra], format!("tensor '{extra}' is not listed in {INDEX_FILE}")));
        }
    }
    Ok((shards, file_of))
}

/// The checkpoint's tensors: the shards, the action head and proprio projector pickles under their module
/// names, and the FiLM vision backbone when there is one, whose tensors replace the shards' vision backbone.
pub(super) fn open_tensors(dir: &Path) -> Result<CheckpointTensors> {
    let (shards, mut file_of) = open_shards(dir)?;
    let mut pickled = HashMap::new();
    let head_path =
        find_pickle(dir, "action_head")?.ok_or_else(|| file_error(dir, "no action_head--*_checkpoint.pt (the L1 regression head)"))?;
    for (path, prefix) in [(Some(head_path), "action_head"), (find_pickle(dir, "proprio_projector")?, "proprio_projector")] {
        let Some(path) = path else { continue };
        for (name, t) in read_pickle(&path, prefix)? {
            if let Some(other) = file_of.insert(name.clone(), path.clone()) {
                return Err(file_error(&path, format!("tensor '{name}' is also in {}", other.display())));
            }
            pickled.insert(name, t);
        }
    }
    let film_file = find_pickle(dir, FILM_PICKLE)?;
    if let Some(path) = &film_file {
        let vision = read_film_backbone(path)?;
        // The reference loads this state dict strictly over the shards' vision backbone: every vision tensor
        // of the shards must be in it, with the same shape, and the file's replace them.
        let mut shard_vision: Vec<&String> = file_of.keys().filter(|n| n.starts_with("vision_backbone.")).collect();
        shard_vision.sort();
        for name in shard_vision {
            let stored = shards.get(name).map_err(|e| file_error(&file_of[name], e))?.shape().to_vec();
            match vision.get(name) {
                None => {
                    return Err(file_error(path, format!("no tensor for '{name}' (the vision backbone is loaded whole from this file)")))
                }
                Some(t) if t.dims() != stored => {
                    return Err(file_error(
                        path,
                        format!("'{name}' has shape {:?}, {} holds {stored:?}", t.dims(), file_of[name].display()),
                    ))
                }
                Some(_) => {}
            }
        }
        for (name, t) in vision {
            file_of.insert(name.clone(), path.clone());
            pickled.insert(name, t);
        }
    }
    Ok(CheckpointTensors { shards, file_of, pickled, film_file })
}

/// Compares the files' tensors with what `config` builds: missing, unexpected and mis-shaped names.
pub(super) fn check_tensors(config: &OftConfig, tensors: &CheckpointTensors) -> Result<()> {
    let expected = crate::audit::count(config, None)?;
    let mut problems = Vec::new();
    for (name, shape) in expected.shapes() {
        match tensors.shape(name) {
            None => match tensors.film_file.as_ref().filter(|_| name.starts_with("vision_backbone.")) {
                Some(film) => problems.push(format!("{}: missing tensor '{name}' {shape:?}", film.display())),
                None => problems.push(format!("missing tensor '{name}' {shape:?}")),
            },
            Some(have) if &have != shape => {
                problems.push(format!("{}: tensor '{name}' has shape {have:?}, expected {shape:?}", tensors.file(name)))
            }
            Some(_) => {}
        }
    }
    let mut unexpected: Vec<&String> = tensors.names().filter(|n| !expected.shapes().contains_key(*n)).collect();
    unexpected.sort();
    for name in unexpected {
        problems.push(format!("{}: unexpected tensor '{name}'", tensors.file(name)));
    }
    if problems.is_empty() {
        return Ok(());
    }
    let shown = problems.len().min(20);
    Err(Error::Checkpoint(format!(
        "{} tensor problem(s): {}{}",
        problems.len(),
        problems[..shown].join("; "),
        if shown < problems.len() { "; …" } else { "" }
    )))
}
