//! Atomic file writes: a crash mid-write leaves the previous file intact, never a truncated one; and the
//! process's own memory figures, for benchmarks.

use std::collections::HashMap;
use std::io::Write;
use std::path::Path;

use candle_core::Tensor;

use crate::{Error, Result};

/// Writes `bytes` to `path` through a temporary file in the same directory, fsynced, then renamed over.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let name = path.file_name().ok_or_else(|| Error::file(path, "not a file path"))?;
    let tmp = dir.join(format!(".{}.tmp-{}", name.to_string_lossy(), std::process::id()));
    let result = (|| -> std::io::Result<()> {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if let Err(e) = result {
        let _ = std::fs::remove_file(&tmp);
        return Err(Error::io(path, e));
    }
    Ok(())
}

/// Saves named tensors as safetensors, atomically.
pub fn save_safetensors(tensors: &HashMap<String, Tensor>, path: &Path) -> Result<()> {
    let bytes = safetensors::serialize(tensors.iter().map(|(k, v)| (k.as_str(), v)), None)
        .map_err(|e| Error::file(path, format!("cannot serialize safetensors: {e}")))?;
    write_atomic(path, &bytes)
}

/// Loads every tensor of a safetensors file, naming the file in any error.
pub fn load_safetensors(path: &Path, device: &candle_core::Device) -> Result<HashMap<String, Tensor>> {
    if !path.is_file() {
        return Err(Error::file(path, "no such file"));
    }
    candle_core::safetensors::load(path, device).map_err(|e| Error::file(path, format!("not a readable safetensors file: {e}")))
}

/// Writes a value as pretty JSON, atomically.
pub fn write_json<T: serde::Serialize>(value: &T, path: &Path) -> Result<()> {
    let text = serde_json::to_string_pretty(value).map_err(|e| Error::file(path, format!("cannot encode JSON: {e}")))?;
    write_atomic(path, format!("{text}\n").as_bytes())
}

/// Reads and decodes a JSON file, naming the file and the problem on failure.
pub fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    serde_json::from_str(&text).map_err(|e| Error::file(path, format!("invalid JSON: {e}")))
}

/// A memory field of `/proc/self/status` in MiB: `VmRSS` (resident now) or `VmHWM` (the peak resident set
/// since start, or since the last write of 5 to `/proc/self/clear_refs`). `None` where there is no procfs.
pub fn process_memory_mib(field: &str) -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let value = status.lines().find_map(|l| l.strip_prefix(field)?.strip_prefix(':'))?;
    Some(value.trim().trim_end_matches("kB").trim().parse::<f64>().ok()? / 1024.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn atomic_write_replaces_and_leaves_no_temp() -> Result<()> {
        let dir = tempfile::tempdir().map_err(|e| Error::io("tempdir", e))?;
        let p = dir.path().join("sub").join("a.json");
        write_json(&vec![1, 2], &p)?;
        write_json(&vec![3], &p)?;
        let back: Vec<i32> = read_json(&p)?;
        assert_eq!(back, vec![3]);
        let names: Vec<_> = std::fs::read_dir(p.parent().unwrap()).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(names.len(), 1, "temporary files left behind: {names:?}");
        std::fs::write(&p, "{not json").unwrap();
        let err = read_json::<Vec<i32>>(&p).unwrap_err().to_string();
        assert!(err.contains("a.json") && err.contains("invalid JSON"), "{err}");
        Ok(())
    }
}
