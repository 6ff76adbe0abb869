//! Access to the values of contiguous f32 CPU storage, for the custom ops (candle's `CustomOp*` /
//! `InplaceOp*` CPU kernels) of `maq` and its adapters.

use candle_core::{CpuStorage, Layout, Result, Storage};

/// The values of a contiguous f32 tensor's CPU storage; `op` names the kernel in the error.
pub fn f32_values<'a>(storage: &'a CpuStorage, layout: &Layout, op: &str) -> Result<&'a [f32]> {
    match (storage, layout.contiguous_offsets()) {
        (CpuStorage::F32(data), Some((start, end))) => Ok(&data[start..end]),
        (CpuStorage::F32(_), None) => candle_core::bail!("{op}: the input must be contiguous"),
        _ => candle_core::bail!("{op}: only f32 is supported"),
    }
}

/// [`f32_values`] of a tensor's storage (from `Tensor::storage_and_layout`), for a kernel that reads tensors
/// besides its op arguments (e.g. in a custom op's backward); an error unless it is on the CPU.
pub fn storage_f32_values<'a>(storage: &'a Storage, layout: &Layout, op: &str) -> Result<&'a [f32]> {
    match storage {
        Storage::Cpu(storage) => f32_values(storage, layout, op),
        _ => candle_core::bail!("{op}: the tensor is not on the CPU"),
    }
}

/// [`f32_values`], writable (for in-place ops).
pub fn f32_values_mut<'a>(storage: &'a mut CpuStorage, layout: &Layout, op: &str) -> Result<&'a mut [f32]> {
    match (storage, layout.contiguous_offsets()) {
        (CpuStorage::F32(data), Some((start, end))) => Ok(&mut data[start..end]),
        (CpuStorage::F32(_), None) => candle_core::bail!("{op}: the input must be contiguous"),
        _ => candle_core::bail!("{op}: only f32 is supported"),
    }
}
