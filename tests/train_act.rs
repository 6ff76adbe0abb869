//! Training ACT and MAQ-ACT through the generic trainer on an in-memory dataset: the loss falls,
//! checkpoints are written atomically with the metrics CSV, and a resumed run ends exactly where an
//! uninterrupted one does.

use std::collections::{BTreeMap, HashMap};
use std::sync::Arc;

use candle_core::Device;
use maq::trainer::{Start, Trainer, TrainerConfig};
use maq::{Feature, FeatureKind, NormMode, Normalizer, Policy};
use maq_act::{ActConfig, ActPolicy};
use maq_data::{compute_stats, ChunkSampler, Episode, FeatureStats, FrameValues, InMemoryDataset};

type Result<T> = std::result::Result<T, Box<dyn std::error::Error>>;

/// A reaching task: the state moves toward a target given in the environment state; the action is the
/// next state.
fn dataset() -> Result<Arc<InMemoryDataset>> {
    let features = vec![
        Feature { name: "observation.state".into(), kind: FeatureKind::State, shape: vec![2] },
        Feature { name: "observation.environment_state".into(), kind: FeatureKind::Env, shape: vec![2] },
        Feature { name: "action".into(), kind: FeatureKind::Action, shape: vec![2] },
    ];
    let episodes = (0..6)
        .map(|e| {
            let target = [(e as f32 * 0.7).sin(), (e as f32 * 1.3).cos()];
            let (mut pos, mut state, mut env, mut action) = ([0f32, 0.], vec![], vec![], vec![]);
            for _ in 0..20 {
                state.extend(pos);
                env.extend(target);
                for d in 0..2 {
                    pos[d] += 0.2 * (target[d] - pos[d]);
                }
                action.extend(pos);
            }
            Episode {
                frames: 20,
                task: None,
                stages: None,
                values: vec![
                    ("observation.state".into(), FrameValues::F32(state)),
                    ("observation.environment_state".into(), FrameValues::F32(env)),
                    ("action".into(), FrameValues::F32(action)),
                ],
            }
        })
        .collect();
    Ok(Arc::new(InMemoryDataset::new(features, 50.0, episodes)?))
}

fn policy(ds: &InMemoryDataset, maq: bool) -> Result<ActPolicy> {
    let mut cfg = ActConfig::default();
    cfg.set_features(maq_data::EpisodeDataset::features(ds));
    (cfg.chunk_size, cfg.n_action_steps, cfg.dim_model, cfg.n_heads, cfg.dim_feedforward) = (4, 4, 32, 4, 64);
    (cfg.n_encoder_layers, cfg.n_decoder_layers, cfg.n_vae_encoder_layers, cfg.latent_dim) = (1, 1, 1, 4);
    if maq {
        cfg.queries = maq::QueryConfig::Mixture(maq::MixtureConfig::new(
            3,
            maq::RouterConfig::LatentPooling { num_latents: 2, num_heads: 4, proj_dim: 8, hidden_dim: 16 },
        ));
    }
    let stats = FeatureStats::flat(&compute_stats(ds, &mut || {})?)?;
    let norm_map: BTreeMap<String, NormMode> = [("STATE", NormMode::MeanStd), ("ENV", NormMode::MeanStd), ("ACTION", NormMode::MeanStd)]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect();
    let features = maq_act::checkpoint::normalized_features(&cfg);
    let normalizer = Normalizer::new(1e-8, norm_map, &features, &stats)?;
    Ok(ActPolicy::new(cfg, normalizer, 0, &Device::Cpu)?)
}

fn trainer_config(steps: usize) -> TrainerConfig {
    TrainerConfig {
        steps,
        seed: 5,
        lr: 1e-3,
        group_lr: BTreeMap::new(),
        weight_decay: 1e-4,
        group_weight_decay: BTreeMap::new(),
        adam: Default::default(),
        grad_clip_norm: Some(10.0),
        lr_schedule: maq::LrSchedule::Constant,
        checkpoint_every: 3,
        grad_accum: 1,
        settings: [("batch_size".to_string(), "4".to_string())].into(),
    }
}

fn weights(p: &dyn Policy) -> HashMap<String, Vec<f32>> {
    p.trainable_groups()
        .into_iter()
        .flat_map(|g| g.vars)
        .map(|(n, v)| (n, v.as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap()))
        .collect()
}

#[test]
fn loss_falls_and_checkpoints_are_written() -> Result<()> {
    let ds = dataset()?;
    let out = tempfile::tempdir()?;
    let trainer = Trainer::new(trainer_config(60), out.path(), &Device::Cpu)?;
    let mut sampler = ChunkSampler::new(ds.clone(), 4, 8, 1)?;
    let mut losses = Vec::new();
    let trained = trainer.run(fresh(policy(&ds, true)?), &mut sampler, &mut |r| losses.push(r.terms[0].1))?;
    let first: f32 = losses[..5].iter().sum::<f32>() / 5.0;
    let last: f32 = losses[losses.len() - 5..].iter().sum::<f32>() / 5.0;
    assert!(last < first * 0.6, "L1 fell only from {first} to {last}");
    let csv = std::fs::read_to_string(out.path().join("metrics.csv"))?;
    assert!(csv.starts_with("step,loss,l1,kl,load_balance,lr_factor,grad_norm,seconds"), "{csv}");
    assert_eq!(csv.lines().count(), 61);
    let (step, dir) = trainer.latest_checkpoint()?.expect("a checkpoint");
    assert_eq!(step, 60);
    let reloaded = ActPolicy::load_dir(&dir, &Device::Cpu)?;
    assert_eq!(weights(&reloaded), weights(trained.as_ref()));
    assert!(!std::fs::read_dir(out.path().join("checkpoints"))?.any(|e| e.unwrap().file_name().to_string_lossy().starts_with(".tmp")));
    Ok(())
}

#[test]
fn resume_reproduces_an_uninterrupted_run() -> Result<()> {
    let ds = dataset()?;
    let straight_dir = tempfile::tempdir()?;
    let straight = Trainer::new(trainer_config(6), straight_dir.path(), &Device::Cpu)?.run(
        fresh(policy(&ds, false)?),
        &mut sampler(&ds)?,
        &mut |_| {},
    )?;

    let dir = tempfile::tempdir()?;
    // Interrupted after the step-3 checkpoint...
    Trainer::new(trainer_config(4), dir.path(), &Device::Cpu)?.run(fresh(policy(&ds, false)?), &mut sampler(&ds)?, &mut |_| {})?;
    std::fs::write(dir.path().join("checkpoints/LATEST"), "step_00000003")?;
    // ...and resumed from it to the end.
    let mut steps = Vec::new();
    let resumed = Trainer::new(trainer_config(6), dir.path(), &Device::Cpu)?
        .run(latest(dir.path())?, &mut sampler(&ds)?, &mut |r| steps.push(r.step))?;
    assert_eq!(steps, vec![3, 4, 5]);
    let (a, b) = (weights(straight.as_ref()), weights(resumed.as_ref()));
    for (name, v) in &a {
        let d = v.iter().zip(&b[name]).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max);
        assert_eq!(d, 0.0, "{name} differs by {d} after resume");
    }
    let metrics = std::fs::read_to_string(dir.path().join("metrics.csv"))?;
    let straight_metrics = std::fs::read_to_string(straight_dir.path().join("metrics.csv"))?;
    let losses = |csv: &str| csv.lines().skip(1).map(|l| l.split(',').take(2).collect::<Vec<_>>().join(",")).collect::<Vec<_>>();
    assert_eq!(losses(&metrics), losses(&straight_metrics), "the metrics of the resumed run continue the same curve");

    let err = Trainer::new(TrainerConfig { seed: 6, ..trainer_config(6) }, dir.path(), &Device::Cpu)?
        .run(latest(dir.path())?, &mut sampler(&ds)?, &mut |_| {})
        .err()
        .expect("a different seed cannot resume")
        .to_string();
    assert!(err.contains("seed"), "{err}");
    let mut other = trainer_config(6);
    other.settings.insert("batch_size".into(), "8".into());
    let err = Trainer::new(other, dir.path(), &Device::Cpu)?
        .run(latest(dir.path())?, &mut sampler(&ds)?, &mut |_| {})
        .err()
        .expect("another batch size cannot resume")
        .to_string();
    assert!(err.contains("batch_size was 4, now 8"), "{err}");
    Ok(())
}

#[test]
fn a_fresh_run_never_writes_into_another_run() -> Result<()> {
    let ds = dataset()?;
    let dir = tempfile::tempdir()?;
    Trainer::new(trainer_config(3), dir.path(), &Device::Cpu)?.run(fresh(policy(&ds, false)?), &mut sampler(&ds)?, &mut |_| {})?;
    let metrics = std::fs::read_to_string(dir.path().join("metrics.csv"))?;
    let err = Trainer::new(trainer_config(2), dir.path(), &Device::Cpu)?
        .run(fresh(policy(&ds, false)?), &mut sampler(&ds)?, &mut |_| {})
        .err()
        .expect("refused")
        .to_string();
    assert!(err.contains("already holds a training run"), "{err}");
    assert_eq!(std::fs::read_to_string(dir.path().join("metrics.csv"))?, metrics, "the earlier run's metrics are untouched");
    // A LATEST that names nothing says so, instead of naming a missing trainer_state.json.
    std::fs::write(dir.path().join("checkpoints/LATEST"), "")?;
    let err = maq::trainer::latest_checkpoint(dir.path()).unwrap_err().to_string();
    assert!(err.contains("LATEST") && err.contains("names no checkpoint"), "{err}");
    Ok(())
}

fn fresh(p: ActPolicy) -> Start {
    Start::Fresh(Box::new(p))
}

/// The run's newest checkpoint, loaded as `--resume` does.
fn latest(out: &std::path::Path) -> Result<Start> {
    let (_, dir) = maq::trainer::latest_checkpoint(out)?.expect("a checkpoint");
    Ok(Start::Resume(Box::new(ActPolicy::load_dir(&dir, &Device::Cpu)?)))
}

fn sampler(ds: &Arc<InMemoryDataset>) -> Result<ChunkSampler> {
    Ok(ChunkSampler::new(ds.clone(), 4, 4, 1)?)
}
