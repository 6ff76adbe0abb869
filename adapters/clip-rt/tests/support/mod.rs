//! Shared helpers of the CLIP-RT+ tests: the reference fixtures (scripts/gen_clip_rt_fixtures.py), unpacked
//! into temporary checkpoint directories, and tensor comparisons.
#![allow(dead_code)]

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};

pub fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/clip_rt").join(name)
}

/// Writes the gunzipped `src` to `dst`: the pickles are committed gzipped (their token tables are mostly
/// zero rows), candle reads torch.save's uncompressed zip.
pub fn gunzip(src: &Path, dst: &Path) {
    let mut reader = flate2::read::GzDecoder::new(std::fs::File::open(src).unwrap_or_else(|e| panic!("{}: {e}", src.display())));
    let mut out = std::fs::File::create(dst).unwrap();
    std::io::copy(&mut reader, &mut out).unwrap();
}

/// The fixture checkpoint as open_clip's hub export lays it out: open_clip_config.json, tokenizer.json and
/// open_clip_pytorch_model.bin (both key spellings, decoder included).
pub fn checkpoint_dir() -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    for f in ["open_clip_config.json", "tokenizer.json"] {
        std::fs::copy(fixture("checkpoint").join(f), dir.path().join(f)).unwrap();
    }
    gunzip(&fixture("checkpoint/open_clip_pytorch_model.bin.gz"), &dir.path().join("open_clip_pytorch_model.bin"));
    dir
}

/// open_clip's inputs and outputs for the fixture model.
pub fn expected() -> HashMap<String, Tensor> {
    candle_core::safetensors::load(fixture("expected.safetensors"), &Device::Cpu).unwrap()
}

pub fn token_ids() -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(fixture("token_ids.json")).unwrap()).unwrap()
}

/// The fixture instructions of the expected batch (prompts 0, 2 and 7).
pub fn batch_instructions() -> Vec<String> {
    let ids = token_ids();
    [0, 2, 7].iter().map(|&i| ids["instructions"][i].as_str().unwrap().to_string()).collect()
}

pub fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
    assert_eq!(a.dims(), b.dims(), "shapes differ");
    (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap()
}

/// `ours` within `tol` of a reference that is not vacuously small; returns max |Δ|.
pub fn assert_close(what: &str, ours: &Tensor, reference: &Tensor, tol: f32) -> f32 {
    let d = max_diff(ours, reference);
    assert!(d <= tol, "{what}: max |Δ| = {d:e} > {tol:e}");
    let scale = reference.abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
    assert!(scale > 1e-3, "{what}: the reference is all ~zero ({scale})");
    eprintln!("{what}: max |Δ| = {d:.2e} (max |ref| {scale:.3})");
    d
}

/// A checkpoint directory holding `tensors` as open_clip_model.safetensors beside the fixture's config.
pub fn safetensors_dir(tensors: &HashMap<String, Tensor>) -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    std::fs::copy(fixture("checkpoint/open_clip_config.json"), dir.path().join("open_clip_config.json")).unwrap();
    candle_core::safetensors::save(tensors, dir.path().join("open_clip_model.safetensors")).unwrap();
    dir
}
