//! The `torch.save` state dicts beside the shards (`action_head--*_checkpoint.pt`, ...), found as OpenVLA-OFT
//! finds them.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::Tensor;

use super::files::file_error;
use crate::Result;

/// The one file in `dir` whose name contains `pattern` and `checkpoint` and ends in `.pt`, as
/// OpenVLA-OFT's `find_checkpoint_file` picks it.
pub(super) fn find_pickle(dir: &Path, pattern: &str) -> Result<Option<PathBuf>> {
    let mut found = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(|e| file_error(dir, format!("cannot list: {e}")))? {
        let path = entry.map_err(|e| file_error(dir, e))?.path();
        let name = path.file_name().and_then(|n| n.to_str()).unwrap_or_default();
        if name.contains(pattern) && name.contains("checkpoint") && name.ends_with(".pt") {
            found.push(path);
        }
    }
    found.sort();
    match found.len() {
        0 => Ok(None),
        1 => Ok(found.pop()),
        _ => Err(file_error(dir, format!("several {pattern} checkpoints: {found:?}"))),
    }
}

/// A `torch.save` state dict, DDP's `module.` stripped.
pub(super) fn read_state_dict(path: &Path) -> Result<Vec<(String, Tensor)>> {
    let tensors = candle_core::pickle::read_all(path).map_err(|e| file_error(path, format!("cannot read the PyTorch state dict: {e}")))?;
    if tensors.is_empty() {
        return Err(file_error(path, "holds no tensors"));
    }
    Ok(tensors.into_iter().map(|(name, t)| (name.strip_prefix("module.").map(str::to_string).unwrap_or(name), t)).collect())
}

/// A `torch.save` state dict, DDP's `module.` stripped, under `prefix.`.
pub(super) fn read_pickle(path: &Path, prefix: &str) -> Result<HashMap<String, Tensor>> {
    Ok(read_state_dict(path)?.into_iter().map(|(name, t)| (format!("{prefix}.{name}"), t)).collect())
}
