//! Parity with LeRobot's ACT (fixtures/act, written by scripts/gen_act_fixtures.py from LeRobot 0.4.4 on
//! PyTorch CPU): the eval-mode chunk, and in training mode with the fixture's VAE noise the chunk, the
//! posterior (mu, log σ²) and the L1 + KL loss, for several configurations.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use maq::nn::TrainRng;
use maq::train::{masked_l1_loss, L1Reduction};
use maq_act::{kl_divergence, ActConfig, ActInputs, ActModel};

use support::Result;

mod support;

const TOLERANCE: f32 = 1e-4;

fn fixture_dirs() -> Vec<PathBuf> {
    let mut dirs: Vec<PathBuf> =
        std::fs::read_dir(support::fixtures_root()).expect("fixtures/act").map(|e| e.unwrap().path()).filter(|p| p.is_dir()).collect();
    dirs.sort();
    dirs
}

fn load(dir: &Path) -> Result<(ActConfig, ActModel, HashMap<String, Tensor>)> {
    let (cfg, weights) = support::full_weights(dir)?;
    let weights: HashMap<String, Tensor> =
        weights.into_iter().map(|(k, v)| (k.strip_prefix("model.").expect("model.* keys").to_string(), v)).collect();
    let act = ActModel::new(&cfg, VarBuilder::from_tensors(weights, DType::F32, &Device::Cpu))?;
    let io = candle_core::safetensors::load(dir.join("io.safetensors"), &Device::Cpu)?;
    Ok((cfg, act, io))
}

fn max_diff(a: &Tensor, b: &Tensor) -> Result<f32> {
    assert_eq!(a.dims(), b.dims());
    Ok((a - b)?.abs()?.max_all()?.to_scalar::<f32>()?)
}

fn inputs<'a>(cfg: &ActConfig, io: &'a HashMap<String, Tensor>, train: bool) -> ActInputs<'a> {
    ActInputs {
        state: io.get("observation.state"),
        env_state: io.get("observation.environment_state"),
        images: cfg.image_features().iter().map(|(name, _)| &io[name.as_str()]).collect(),
        actions: if train { io.get("action") } else { None },
        action_is_pad: if train { io.get("action_is_pad") } else { None },
        latent_noise: if train { io.get("latent_noise") } else { None },
    }
}

#[test]
fn eval_chunks_match_lerobot() -> Result<()> {
    let dirs = fixture_dirs();
    assert!(dirs.len() >= 5, "expected the generator's five configurations");
    for dir in dirs {
        let (cfg, act, io) = load(&dir)?;
        let out = act.forward(&inputs(&cfg, &io, false), None, 0)?;
        let d = max_diff(&out.actions, &io["actions_eval"])?;
        assert!(d <= TOLERANCE, "{}: eval chunk differs from LeRobot by {d}", dir.display());
        assert!(out.latent.is_none());
    }
    Ok(())
}

#[test]
fn training_pass_and_loss_match_lerobot() -> Result<()> {
    for dir in fixture_dirs() {
        let (cfg, act, io) = load(&dir)?;
        let out = act.forward(&inputs(&cfg, &io, true), Some(&TrainRng::for_step(0, 0)), 0)?;
        let name = dir.file_name().unwrap().to_string_lossy().to_string();
        let d = max_diff(&out.actions, &io["actions_train"])?;
        assert!(d <= TOLERANCE, "{name}: training chunk differs by {d}");
        let valid = (1.0 - io["action_is_pad"].to_dtype(DType::F32)?)?;
        let l1 = masked_l1_loss(&out.actions, &io["action"], Some(&valid), L1Reduction::MeanOverAll)?.to_scalar::<f32>()?;
        let expect_l1 = io["l1_loss"].to_vec1::<f32>()?[0];
        assert!((l1 - expect_l1).abs() <= TOLERANCE, "{name}: l1 {l1} vs LeRobot {expect_l1}");
        let mut loss = l1;
        match out.latent {
            Some((mu, logvar)) => {
                assert!(cfg.use_vae);
                assert!(max_diff(&mu, &io["mu"])? <= TOLERANCE, "{name}: mu differs");
                assert!(max_diff(&logvar, &io["log_sigma_x2"])? <= TOLERANCE, "{name}: log σ² differs");
                let kld = kl_divergence(&mu, &logvar)?.to_scalar::<f32>()?;
                let expect = io["kld_loss"].to_vec1::<f32>()?[0];
                assert!((kld - expect).abs() <= TOLERANCE * expect.abs().max(1.0), "{name}: kld {kld} vs {expect}");
                loss += cfg.kl_weight as f32 * kld;
            }
            None => assert!(!cfg.use_vae, "{name}: the VAE posterior must run in training"),
        }
        let expect = io["loss"].to_vec1::<f32>()?[0];
        assert!((loss - expect).abs() <= TOLERANCE * expect.abs().max(1.0), "{name}: loss {loss} vs LeRobot {expect}");
    }
    Ok(())
}
