//! Checkpoint plumbing every adapter shares: a safetensors file's header read on its own (names, dtypes,
//! shapes, without a byte of tensor data), the comparison of a model's expected shapes with what a file
//! holds, a finiteness check over loaded tensors, and loaded tensors turned into trainable `f32` variables.
//!
//! Loaders use them in this order: read the header, compare it with the shapes the config builds (recorded
//! by [`crate::ParamCount`], which allocates nothing), and only then read the data, check it is finite and
//! build. A config that asks for a 128 GB table, or a file whose header lies about its tensors, is refused
//! before anything of that size is allocated.
//!
//! The safetensors layout: an 8-byte little-endian header length `N`, `N` bytes of JSON
//! `{"<name>": {"dtype": "F32", "shape": [..], "data_offsets": [begin, end]}, "__metadata__": {..}}`, then
//! the data, whose offsets are relative to its start and must tile it exactly, in order.

use std::collections::{BTreeMap, HashMap};
use std::io::Read;
use std::path::Path;

use candle_core::{DType, Tensor, Var};
use candle_nn::VarMap;
use safetensors::Dtype;
use serde::Deserialize;

use crate::{Error, Result};

/// The largest JSON header read (the safetensors crate's own limit).
pub const MAX_HEADER_BYTES: u64 = 100_000_000;

/// One tensor as a header describes it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TensorInfo {
    pub dtype: Dtype,
    pub shape: Vec<usize>,
    /// `[begin, end)` within the data section.
    pub data_offsets: (u64, u64),
}

/// A safetensors header, checked against the length of the file it came from.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SafetensorsHeader {
    pub tensors: BTreeMap<String, TensorInfo>,
    /// The free-form `__metadata__` map.
    pub metadata: BTreeMap<String, String>,
    /// Bytes of tensor data after the header.
    pub data_len: u64,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawEntry {
    dtype: Dtype,
    shape: Vec<usize>,
    data_offsets: (u64, u64),
}

impl SafetensorsHeader {
    /// Reads the header of the safetensors file at `path` (its first `8 + N` bytes only).
    pub fn read(path: &Path) -> Result<Self> {
        let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
        let len = file.metadata().map_err(|e| Error::io(path, e))?.len();
        Self::from_reader(file, len).map_err(|m| Error::file(path, format!("not a valid safetensors file: {m}")))
    }

    /// Parses the header of a whole safetensors file held in memory.
    pub fn parse(bytes: &[u8]) -> std::result::Result<Self, String> {
        Self::from_reader(bytes, bytes.len() as u64)
    }

    /// Parses the header from `reader`, the start of a file of `file_len` bytes. Nothing larger than the
    /// header the file can actually hold is allocated, whatever its length field says.
    pub fn from_reader(mut reader: impl Read, file_len: u64) -> std::result::Result<Self, String> {
        let mut n = [0u8; 8];
        reader.read_exact(&mut n).map_err(|_| format!("{file_len} bytes, shorter than the 8-byte header length"))?;
        let n = u64::from_le_bytes(n);
        let available = file_len.checked_sub(8).ok_or_else(|| format!("{file_len} bytes, shorter than the 8-byte header length"))?;
        if n > available || n > MAX_HEADER_BYTES {
            return Err(format!("the header claims {n} bytes; the file has {available} after the length field (truncated?)"));
        }
        let mut json = Vec::with_capacity(n as usize);
        reader.take(n).read_to_end(&mut json).map_err(|e| format!("cannot read the header: {e}"))?;
        if json.len() as u64 != n {
            return Err(format!("the file ends inside its {n}-byte header"));
        }
        Self::from_json(&json, available - n)
    }

    fn from_json(json: &[u8], data_len: u64) -> std::result::Result<Self, String> {
        let entries: BTreeMap<String, serde_json::Value> =
            serde_json::from_slice(json).map_err(|e| format!("the header is not a JSON map: {e}"))?;
        let mut header = SafetensorsHeader { data_len, ..Default::default() };
        for (name, value) in entries {
            if name == "__metadata__" {
                header.metadata = serde_json::from_value(value).map_err(|e| format!("__metadata__ is not a map of strings: {e}"))?;
                continue;
            }
            let raw: RawEntry = serde_json::from_value(value).map_err(|e| format!("tensor '{name}': {e}"))?;
            header.tensors.insert(name, TensorInfo { dtype: raw.dtype, shape: raw.shape, data_offsets: raw.data_offsets });
        }
        header.check_offsets()?;
        Ok(header)
    }

    /// Each tensor's byte range matches its dtype and shape, and the ranges tile the data section in order.
    fn check_offsets(&self) -> std::result::Result<(), String> {
        let mut by_offset: Vec<(&String, &TensorInfo)> = self.tensors.iter().collect();
        by_offset.sort_by_key(|(_, t)| t.data_offsets);
        let mut end = 0u64;
        for (name, t) in by_offset {
            let (b, e) = t.data_offsets;
            if b != end || e < b {
                return Err(format!("tensor '{name}' has data offsets [{b}, {e}), expected to start at {end}"));
            }
            let bits = t.shape.iter().try_fold(t.dtype.bitsize() as u64, |acc, d| acc.checked_mul(*d as u64));
            match bits {
                Some(bits) if bits % 8 == 0 && bits / 8 == e - b => {}
                _ => return Err(format!("tensor '{name}' ({:?} {:?}) does not fill its {} bytes", t.dtype, t.shape, e - b)),
            }
            end = e;
        }
        if end != self.data_len {
            return Err(format!("the tensors cover {end} bytes of a {}-byte data section", self.data_len));
        }
        Ok(())
    }

    /// Tensor shapes by name.
    pub fn shapes(&self) -> BTreeMap<String, Vec<usize>> {
        self.tensors.iter().map(|(n, t)| (n.clone(), t.shape.clone())).collect()
    }
}

/// Compares what a model builds (`expected`, e.g. [`crate::ParamCount::shapes`]) with what the file at
/// `path` holds (`found`, keyed `prefix` + name). Keys for which `ignore` holds (buffers, statistics) may
/// be in the file without being expected. The error names the file and every missing, unexpected and
/// mis-shaped tensor, by its key in the file.
pub fn compare_shapes(
    path: &Path,
    expected: &BTreeMap<String, Vec<usize>>,
    found: &BTreeMap<String, Vec<usize>>,
    prefix: &str,
    ignore: &dyn Fn(&str) -> bool,
) -> Result<()> {
    let mut problems = Vec::new();
    for (name, shape) in expected {
        let key = format!("{prefix}{name}");
        match found.get(&key) {
            None => problems.push(format!("missing tensor '{key}' {shape:?}")),
            Some(have) if have != shape => problems.push(format!("tensor '{key}' has shape {have:?}, expected {shape:?}")),
            Some(_) => {}
        }
    }
    let is_expected = |key: &str| key.strip_prefix(prefix).is_some_and(|n| expected.contains_key(n));
    for key in found.keys().filter(|k| !is_expected(k) && !ignore(k)) {
        problems.push(format!("unexpected tensor '{key}' (another architecture?)"));
    }
    if problems.is_empty() {
        return Ok(());
    }
    Err(Error::file(path, format!("{} tensor problem(s): {}", problems.len(), problems.join("; "))))
}

/// Fails on the first tensor (in name order) that holds a NaN or an infinity, naming it and `path`.
/// Every floating-point tensor is checked: one NaN in a convolution shifts the actions without making them
/// NaN, so checking only the output would not see it.
pub fn check_finite(path: &Path, tensors: &HashMap<String, Tensor>) -> Result<()> {
    let mut names: Vec<&String> = tensors.keys().collect();
    names.sort();
    for name in names {
        let t = &tensors[name];
        if !t.dtype().is_float() || t.elem_count() == 0 {
            continue;
        }
        // x − x is 0 for finite x and NaN for NaN or ±inf, and a sum of zeros cannot overflow: one pass,
        // no host copy, no false alarm for large finite weights (whose plain sum could overflow).
        let zero_if_finite = t.sub(t)?.to_dtype(DType::F32)?.sum_all()?.to_scalar::<f32>()?;
        if zero_if_finite != 0.0 {
            return Err(Error::file(path, format!("tensor '{name}' {:?} holds NaN or infinite values", t.dims())));
        }
    }
    Ok(())
}

/// Adds `tensors` to `varmap` as `f32` variables under their names (or replaces them).
pub fn insert_f32_vars<'a, N: Into<String>>(varmap: &VarMap, tensors: impl IntoIterator<Item = (N, &'a Tensor)>) -> Result<()> {
    let mut data = varmap.data().lock().map_err(|_| Error::Context("a thread panicked while holding the variable map".into()))?;
    for (name, t) in tensors {
        data.insert(name.into(), Var::from_tensor(&t.to_dtype(DType::F32)?)?);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn file_with(tensors: &[(&str, Tensor)]) -> Vec<u8> {
        safetensors::serialize(tensors.iter().map(|(k, v)| (*k, v)), None).unwrap()
    }

    #[test]
    fn header_is_read_without_the_data_and_checked_against_the_file() {
        let dev = Device::Cpu;
        let bytes =
            file_with(&[("a", Tensor::zeros((2, 3), DType::F32, &dev).unwrap()), ("b", Tensor::zeros(4, DType::BF16, &dev).unwrap())]);
        let h = SafetensorsHeader::parse(&bytes).unwrap();
        assert_eq!(h.shapes(), BTreeMap::from([("a".to_string(), vec![2, 3]), ("b".to_string(), vec![4])]));
        assert_eq!(h.tensors["b"].dtype, Dtype::BF16);
        assert_eq!(h.data_len, 24 + 8);
        // Truncated data: the offsets no longer fit the file.
        let e = SafetensorsHeader::parse(&bytes[..bytes.len() - 1]).unwrap_err();
        assert!(e.contains("cover 32 bytes of a 31-byte"), "{e}");
        // A header length of 2^40 in a small file is refused before anything is allocated for it.
        let mut lying = bytes.clone();
        lying[..8].copy_from_slice(&(1u64 << 40).to_le_bytes());
        assert!(SafetensorsHeader::parse(&lying).unwrap_err().contains("claims 1099511627776 bytes"));
        assert!(SafetensorsHeader::parse(&bytes[..5]).unwrap_err().contains("shorter than"));
    }

    #[test]
    fn offsets_must_match_dtype_and_shape_and_tile_the_data() {
        let header = |json: &str, data: usize| -> std::result::Result<SafetensorsHeader, String> {
            let mut bytes = (json.len() as u64).to_le_bytes().to_vec();
            bytes.extend_from_slice(json.as_bytes());
            bytes.extend(std::iter::repeat_n(0u8, data));
            SafetensorsHeader::parse(&bytes)
        };
        assert!(header(r#"{"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]}}"#, 8).is_ok());
        let e = header(r#"{"a":{"dtype":"F32","shape":[3],"data_offsets":[0,8]}}"#, 8).unwrap_err();
        assert!(e.contains("'a'") && e.contains("does not fill"), "{e}");
        let e = header(r#"{"a":{"dtype":"F32","shape":[1],"data_offsets":[4,8]}}"#, 8).unwrap_err();
        assert!(e.contains("start at 0"), "{e}");
        let e = header(r#"{"a":{"dtype":"F32","shape":[4611686018427387904,4],"data_offsets":[0,8]}}"#, 8).unwrap_err();
        assert!(e.contains("does not fill"), "an overflowing shape is refused: {e}");
        let e = header(r#"{"a":{"dtype":"Q9","shape":[1],"data_offsets":[0,1]}}"#, 1).unwrap_err();
        assert!(e.contains("tensor 'a'"), "{e}");
        assert!(header(r#"{"__metadata__":{"format":"pt"}}"#, 0).unwrap().metadata["format"] == "pt");
    }

    #[test]
    fn shape_comparison_names_every_problem_and_the_file() {
        let expected = BTreeMap::from([("w".to_string(), vec![2, 3]), ("b".to_string(), vec![3]), ("gone".to_string(), vec![1])]);
        let found = BTreeMap::from([
            ("model.w".to_string(), vec![3, 2]),
            ("model.b".to_string(), vec![3]),
            ("model.extra".to_string(), vec![1]),
            ("stats.mean".to_string(), vec![1]),
        ]);
        let ignore = |k: &str| k.starts_with("stats.");
        let e = compare_shapes(Path::new("/ckpt/model.safetensors"), &expected, &found, "model.", &ignore).unwrap_err().to_string();
        for part in [
            "/ckpt/model.safetensors",
            "3 tensor problem(s)",
            "missing tensor 'model.gone' [1]",
            "tensor 'model.w' has shape [3, 2], expected [2, 3]",
            "unexpected tensor 'model.extra'",
        ] {
            assert!(e.contains(part), "'{part}' not in: {e}");
        }
        assert!(!e.contains("stats.mean"), "ignored keys are not problems: {e}");
        let good =
            BTreeMap::from([("model.w".to_string(), vec![2, 3]), ("model.b".to_string(), vec![3]), ("model.gone".to_string(), vec![1])]);
        assert!(compare_shapes(Path::new("m"), &expected, &good, "model.", &ignore).is_ok());
    }

    #[test]
    fn non_finite_tensors_are_named() -> Result<()> {
        let dev = Device::Cpu;
        let mut t = HashMap::from([
            ("a".to_string(), Tensor::new(&[f32::MAX, f32::MAX], &dev)?),
            ("ids".to_string(), Tensor::new(&[1u32, 2], &dev)?),
        ]);
        check_finite(Path::new("f"), &t)?; // large finite values and integer tensors are fine
        t.insert("conv1".to_string(), Tensor::new(&[0.0f32, f32::NAN, 1.0], &dev)?.to_dtype(DType::BF16)?);
        t.insert("z".to_string(), Tensor::new(&[f32::INFINITY], &dev)?);
        let e = check_finite(Path::new("/p/model.safetensors"), &t).unwrap_err().to_string();
        assert!(e.contains("/p/model.safetensors") && e.contains("'conv1' [3]"), "the first in name order: {e}");
        t.remove("conv1");
        assert!(check_finite(Path::new("f"), &t).unwrap_err().to_string().contains("'z'"));
        Ok(())
    }

    #[test]
    fn loaded_tensors_become_f32_vars() -> Result<()> {
        let vm = VarMap::new();
        let t = Tensor::new(&[1.5f32, 2.0], &Device::Cpu)?.to_dtype(DType::BF16)?;
        insert_f32_vars(&vm, [("w", &t)])?;
        let data = vm.data().lock().unwrap();
        assert_eq!(data["w"].as_tensor().dtype(), DType::F32);
        assert_eq!(data["w"].as_tensor().to_vec1::<f32>()?, vec![1.5, 2.0]);
        Ok(())
    }
}
