//! Where a model runs and in which precision: the `--device` and `--dtype` choices of the command line and
//! the benchmarks, parsed in one place so that they fail the same way everywhere.

use std::fmt;
use std::str::FromStr;

use candle_core::{DType, Device};
use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// The device `name` designates: `cpu`, `cuda` (GPU 0) or `cuda:N`.
///
/// A CUDA device in a build without candle's `cuda` feature is a clear error naming the feature, not
/// candle's generic "not compiled with cuda support".
pub fn device_from_name(name: &str) -> Result<Device> {
    let ordinal = match name.trim() {
        "cpu" => return Ok(Device::Cpu),
        "cuda" => 0,
        other => match other.strip_prefix("cuda:").map(str::parse::<usize>) {
            Some(Ok(n)) => n,
            _ => return Err(Error::Config(format!("device '{name}' is not one of cpu, cuda, cuda:N"))),
        },
    };
    if !candle_core::utils::cuda_is_available() {
        return Err(Error::Config(format!(
            "device '{name}': this build has no CUDA support; rebuild with `--features cuda` (needs nvcc at build time)"
        )));
    }
    Device::new_cuda(ordinal).map_err(|e| Error::Config(format!("device '{name}': {e}")))
}

/// The precision of a model's frozen weights and of the activations that flow through them. Trainable
/// parameters stay f32 whatever this is (master weights), and numerically sensitive steps compute in f32.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ComputeDtype {
    #[default]
    F32,
    Bf16,
    F16,
}

impl ComputeDtype {
    pub fn dtype(self) -> DType {
        match self {
            ComputeDtype::F32 => DType::F32,
            ComputeDtype::Bf16 => DType::BF16,
            ComputeDtype::F16 => DType::F16,
        }
    }
}

impl TryFrom<DType> for ComputeDtype {
    type Error = Error;

    fn try_from(dtype: DType) -> Result<Self> {
        match dtype {
            DType::F32 => Ok(ComputeDtype::F32),
            DType::BF16 => Ok(ComputeDtype::Bf16),
            DType::F16 => Ok(ComputeDtype::F16),
            other => Err(Error::Config(format!("{other:?} is not a compute dtype (f32, bf16, f16)"))),
        }
    }
}

impl FromStr for ComputeDtype {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        match s.trim().to_ascii_lowercase().as_str() {
            "f32" | "float32" => Ok(ComputeDtype::F32),
            "bf16" | "bfloat16" => Ok(ComputeDtype::Bf16),
            "f16" | "float16" | "half" => Ok(ComputeDtype::F16),
            _ => Err(Error::Config(format!("dtype '{s}' is not one of f32, bf16, f16"))),
        }
    }
}

impl fmt::Display for ComputeDtype {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            ComputeDtype::F32 => "f32",
            ComputeDtype::Bf16 => "bf16",
            ComputeDtype::F16 => "f16",
        })
    }
}

/// Whether `dtype` is a 16-bit float, whose reductions (sums, means, softmax normalizers) lose too much
/// precision to compute in place: such steps upcast to f32 and cast the result back.
pub fn is_half(dtype: DType) -> bool {
    matches!(dtype, DType::BF16 | DType::F16)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn device_and_dtype_names() {
        assert!(device_from_name("cpu").unwrap().is_cpu());
        let err = device_from_name("gpu0").unwrap_err().to_string();
        assert!(err.contains("cpu, cuda, cuda:N"), "{err}");
        assert!(device_from_name("cuda:x").is_err());
        if !candle_core::utils::cuda_is_available() {
            let err = device_from_name("cuda:1").unwrap_err().to_string();
            assert!(err.contains("--features cuda"), "{err}");
        }
        assert_eq!("bf16".parse::<ComputeDtype>().unwrap(), ComputeDtype::Bf16);
        assert_eq!("F32".parse::<ComputeDtype>().unwrap().dtype(), DType::F32);
        assert!("int8".parse::<ComputeDtype>().is_err());
        assert_eq!(ComputeDtype::F16.to_string(), "f16");
        assert_eq!(ComputeDtype::try_from(DType::BF16).unwrap(), ComputeDtype::Bf16);
        assert!(ComputeDtype::try_from(DType::U8).is_err());
    }
}
