//! Test support shared by the ACT tests and the `maq` command tests: rebuilding complete LeRobot policy
//! directories from the committed fixtures (fixtures/act, see scripts/gen_act_fixtures.py).
#![allow(dead_code)]

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use maq::ParamCount;
use maq_act::{ActConfig, ActModel};

pub type Result<T> = std::result::Result<T, Box<dyn std::error::Error>>;

pub fn fixtures_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(if env!("CARGO_MANIFEST_DIR").ends_with("act") {
        "../../fixtures/act"
    } else {
        "fixtures/act"
    })
}

/// The generator's closed-form ResNet18 weights (`synth` in scripts/gen_act_fixtures.py).
pub fn synth(name: &str, shape: &[usize]) -> Result<Tensor> {
    let n: usize = shape.iter().product();
    let seed = name.bytes().map(|b| b as u64).sum::<u64>() % 997;
    let values: Vec<f32> = (0..n)
        .map(|i| {
            let b = (i as f64 * 0.7311 + seed as f64 * 0.013).sin();
            let v = if shape.len() == 1 {
                if name.ends_with("running_var") {
                    0.5 + b * b
                } else if name.ends_with("weight") {
                    1.0 + 0.1 * b
                } else {
                    0.1 * b
                }
            } else {
                let fan_out = shape[0] * shape[2..].iter().product::<usize>();
                b * 2f64.sqrt() * (2.0 / fan_out as f64).sqrt()
            };
            v as f32
        })
        .collect();
    Ok(Tensor::from_vec(values, shape, &Device::Cpu)?)
}

/// The full `model.*` state dict of a fixture: its committed weights plus the synthesized backbone.
pub fn full_weights(fixture: &Path) -> Result<(ActConfig, HashMap<String, Tensor>)> {
    let cfg: ActConfig = serde_json::from_str(&std::fs::read_to_string(fixture.join("config.json"))?)?;
    let mut weights = candle_core::safetensors::load(fixture.join("weights.safetensors"), &Device::Cpu)?;
    let (_, shapes) = ParamCount::record(DType::F32, |vb| ActModel::new(&cfg, vb).map_err(|e| maq::Error::Config(e.to_string())))?;
    for (name, shape) in shapes.shapes() {
        if name.starts_with("backbone.") {
            let key = format!("model.{name}");
            weights.insert(key.clone(), synth(&key, shape)?);
        }
    }
    Ok((cfg, weights))
}

/// How normalization statistics are stored.
#[derive(Clone, Copy, PartialEq, Eq)]
pub enum Layout {
    /// LeRobot >= 0.4: processor json + safetensors files.
    Processors,
    /// Older LeRobot: `normalize_inputs.buffer_*` etc. inside model.safetensors.
    Buffers,
}

/// Writes a complete LeRobot policy directory for `fixture` into `out`.
pub fn policy_dir(fixture: &Path, out: &Path, layout: Layout) -> Result<()> {
    let (_, mut weights) = full_weights(fixture)?;
    std::fs::copy(fixture.join("config.json"), out.join("config.json"))?;
    let files = [
        "policy_preprocessor.json",
        "policy_preprocessor_step_3_normalizer_processor.safetensors",
        "policy_postprocessor.json",
        "policy_postprocessor_step_0_unnormalizer_processor.safetensors",
    ];
    match layout {
        Layout::Processors => {
            for f in files {
                std::fs::copy(fixture.join(f), out.join(f))?;
            }
        }
        Layout::Buffers => {
            let stats = candle_core::safetensors::load(fixture.join(files[1]), &Device::Cpu)?;
            for (key, t) in stats {
                let (feature, stat) = key.rsplit_once('.').unwrap();
                let buffer = format!("buffer_{}.{stat}", feature.replace('.', "_"));
                if feature == "action" {
                    weights.insert(format!("normalize_targets.{buffer}"), t.clone());
                    weights.insert(format!("unnormalize_outputs.{buffer}"), t);
                } else {
                    weights.insert(format!("normalize_inputs.{buffer}"), t);
                }
            }
        }
    }
    candle_core::safetensors::save(&weights, out.join("model.safetensors"))?;
    Ok(())
}

/// The raw observation batch of a fixture's end-to-end case, and LeRobot's un-normalized chunk.
pub fn e2e(fixture: &Path) -> Result<(HashMap<String, Tensor>, Tensor)> {
    let mut t = candle_core::safetensors::load(fixture.join("e2e.safetensors"), &Device::Cpu)?;
    let action = t.remove("action").unwrap();
    Ok((t, action))
}
