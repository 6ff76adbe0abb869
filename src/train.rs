//! `maq train`: train ACT or MAQ-ACT on a dataset of demonstrations with the generic trainer.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{bail, Context};
use candle_core::Device;
use clap::{Args, ValueEnum};
use maq::trainer::{Trainer, TrainerConfig};
use maq::{NormMode, Normalizer, QueryConfig};
use maq_act::{ActConfig, ActPolicy};
use maq_data::{compute_stats, ChunkSampler, EpisodeDataset, FeatureStats, ReadOptions};

use crate::backbones::Backbone;

#[derive(Clone, Copy, ValueEnum)]
pub enum TrainQueries {
    /// ACT's own learned query embedding
    Fixed,
    /// A Mixture of Action Queries with the latent pooling router (MAQ-ACT)
    Maq,
}

#[derive(Args)]
pub struct TrainArgs {
    /// Backbone to train
    #[arg(long, value_enum, default_value = "act")]
    backbone: Backbone,
    /// Action queries
    #[arg(long, value_enum, default_value = "fixed")]
    queries: TrainQueries,
    /// Number of mixed queries N (with --queries maq)
    #[arg(long, default_value_t = 8)]
    num_queries: usize,
    /// Episode file (MCAP with ROS 2 schemas, as `maq` writes them or recorded on a robot)
    #[arg(long)]
    dataset: PathBuf,
    /// Frame rate to align a foreign recording on (files written by maq carry theirs)
    #[arg(long)]
    fps: Option<f64>,
    /// Output directory: metrics.csv and checkpoints/step_N (LeRobot policy layout)
    #[arg(long)]
    out: PathBuf,
    /// ACT config (JSON, LeRobot's field names) for the architecture; features come from the dataset.
    /// Without it: LeRobot's defaults
    #[arg(long)]
    config: Option<PathBuf>,
    /// Training steps
    #[arg(long, default_value_t = 100_000)]
    steps: usize,
    #[arg(long, default_value_t = 8)]
    batch_size: usize,
    /// Learning rate (default: the config's optimizer_lr, LeRobot 1e-5)
    #[arg(long)]
    lr: Option<f64>,
    /// Learning rate of the vision backbone (default: the config's optimizer_lr_backbone)
    #[arg(long)]
    lr_backbone: Option<f64>,
    /// AdamW weight decay (default: the config's optimizer_weight_decay)
    #[arg(long)]
    weight_decay: Option<f64>,
    /// Actions per chunk (default: the config's chunk_size)
    #[arg(long)]
    chunk_size: Option<usize>,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Save a checkpoint every this many steps (and after the last)
    #[arg(long, default_value_t = 10_000)]
    checkpoint_every: usize,
    /// Continue from the newest checkpoint in --out, to the same result as an uninterrupted run
    #[arg(long)]
    resume: bool,
}

/// LeRobot's ACT default: images, state and actions standardized; environment state as is.
fn default_norm_map() -> BTreeMap<String, NormMode> {
    [("VISUAL", NormMode::MeanStd), ("STATE", NormMode::MeanStd), ("ACTION", NormMode::MeanStd)].into_iter().map(|(k, v)| (k.to_string(), v)).collect()
}

pub fn run(args: TrainArgs) -> anyhow::Result<()> {
    if !matches!(args.backbone, Backbone::Act) {
        bail!("`maq train` trains ACT; use `maq finetune` for VLA backbones");
    }
    let ext = args.dataset.extension().and_then(|e| e.to_str()).unwrap_or("");
    if ext != "mcap" {
        bail!("{}: only MCAP episode files are read so far (LeRobot v3 datasets arrive with issue 4)", args.dataset.display());
    }
    let dataset = maq_data::read_mcap(&args.dataset, &ReadOptions { fps: args.fps, features: None })?;
    let mut cfg = match &args.config {
        Some(p) => {
            let text = std::fs::read_to_string(p).with_context(|| format!("cannot read {}", p.display()))?;
            serde_json::from_str::<ActConfig>(&text).with_context(|| format!("{} is not an ACT config", p.display()))?
        }
        None => ActConfig::default(),
    };
    cfg.set_features(dataset.features());
    if let Some(k) = args.chunk_size {
        cfg.chunk_size = k;
    }
    cfg.n_action_steps = cfg.n_action_steps.min(cfg.chunk_size);
    cfg.queries = match args.queries {
        TrainQueries::Fixed => QueryConfig::Fixed,
        TrainQueries::Maq => {
            let mut q = ActConfig::maq_queries(args.num_queries, cfg.dim_model);
            if let QueryConfig::Mixture(m) = &mut q {
                m.temperature.steps = args.steps; // anneal over the whole run
            }
            q
        }
    };
    cfg.validate()?;

    let stats = FeatureStats::flat(&compute_stats(&dataset)?)?;
    let norm_map = match cfg.extra.get("normalization_mapping") {
        Some(v) => serde_json::from_value(v.clone()).context("normalization_mapping in the config")?,
        None => default_norm_map(),
    };
    let normalizer = Normalizer::new(1e-8, norm_map, &maq_act::checkpoint::normalized_features(&cfg), &stats)?;
    let device = Device::Cpu;
    let policy = ActPolicy::new(cfg.clone(), normalizer, args.seed, &device)?;
    let mut sampler = ChunkSampler::new(std::sync::Arc::new(dataset), cfg.chunk_size, args.batch_size, args.seed)?;
    let trainer_cfg = TrainerConfig {
        steps: args.steps,
        seed: args.seed,
        lr: args.lr.unwrap_or(cfg.optimizer_lr),
        group_lr: [("backbone".to_string(), args.lr_backbone.unwrap_or(cfg.optimizer_lr_backbone))].into_iter().collect(),
        weight_decay: args.weight_decay.unwrap_or(cfg.optimizer_weight_decay),
        grad_clip_norm: Some(10.0),
        lr_schedule: maq::LrSchedule::Constant,
        checkpoint_every: args.checkpoint_every,
    };
    let trainer = Trainer::new(trainer_cfg, &args.out, &device)?;
    let start = if args.resume { trainer.latest_checkpoint()?.map(|(s, _)| s).unwrap_or(0) } else { 0 };
    let bar = indicatif::ProgressBar::new(args.steps as u64).with_position(start as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} steps  {per_sec}  eta {eta}  {msg}")
            .expect("valid template"),
    );
    let mut last = None;
    trainer.run(policy, &mut sampler, args.resume, &mut |r| {
        let terms: Vec<String> = r.terms.iter().map(|(n, v)| format!("{n} {v:.4}")).collect();
        bar.set_message(format!("loss {:.4} ({})", r.loss, terms.join(", ")));
        bar.inc(1);
        if let Some(dir) = &r.checkpoint {
            bar.println(format!("step {}: checkpoint {}", r.step + 1, dir.display()));
        }
        last = Some((r.step, r.loss));
    })?;
    bar.finish_and_clear();
    match last {
        Some((step, loss)) => eprintln!("trained to step {} (loss {loss:.4}); metrics in {}", step + 1, args.out.join("metrics.csv").display()),
        None => eprintln!("nothing to do: {} already holds step {}", args.out.display(), args.steps),
    }
    Ok(())
}
