//! `maq train`: train ACT or MAQ-ACT on a dataset of demonstrations with the generic trainer.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use anyhow::{bail, Context};
use candle_core::Device;
use clap::{Args, ValueEnum};
use maq::trainer::{Trainer, TrainerConfig};
use maq::{BatchSource, NormMode, Normalizer, Policy, QueryConfig};
use maq_act::{ActConfig, ActPolicy};
use maq_data::{compute_stats, ChunkSampler, EpisodeDataset, FeatureStats};

use crate::backbones::Backbone;

#[derive(Clone, Copy, Debug, PartialEq, ValueEnum)]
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
    /// Dataset: an MCAP episode file (ROS 2 schemas, as `maq data generate` writes them or recorded on a robot)
    /// or a LeRobot v3.0 dataset directory
    #[arg(long)]
    dataset: PathBuf,
    /// Frame rate to align a foreign MCAP recording on (files written by maq and LeRobot datasets carry theirs)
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

/// One ACT / MAQ-ACT training run, as the command line and the demo describe it.
pub struct ActTraining {
    /// Architecture (features are taken from the dataset).
    pub cfg: ActConfig,
    pub queries: TrainQueries,
    pub num_queries: usize,
    pub steps: usize,
    pub batch_size: usize,
    pub lr: Option<f64>,
    pub lr_backbone: Option<f64>,
    pub weight_decay: Option<f64>,
    pub chunk_size: Option<usize>,
    pub seed: u64,
    pub checkpoint_every: usize,
    pub resume: bool,
    pub out: PathBuf,
}

/// What a run did.
pub struct Trained {
    /// The newest checkpoint (a policy directory).
    pub checkpoint: PathBuf,
    /// Steps done and the last loss in this invocation (`None` when it had nothing left to do).
    pub last: Option<(usize, f64)>,
    pub seconds: f64,
}

/// Trains ACT or MAQ-ACT on `dataset` into `job.out`, with a progress bar labelled `label`.
pub fn train_act(dataset: Arc<dyn EpisodeDataset>, job: &ActTraining, label: &str) -> anyhow::Result<Trained> {
    let mut cfg = job.cfg.clone();
    cfg.set_features(dataset.features());
    if let Some(k) = job.chunk_size {
        cfg.chunk_size = k;
    }
    cfg.n_action_steps = cfg.n_action_steps.min(cfg.chunk_size);
    cfg.queries = match job.queries {
        TrainQueries::Fixed => QueryConfig::Fixed,
        TrainQueries::Maq => {
            let mut q = ActConfig::maq_queries(job.num_queries, cfg.dim_model);
            if let QueryConfig::Mixture(m) = &mut q {
                m.temperature.steps = job.steps; // anneal over the whole run
            }
            q
        }
    };
    cfg.validate()?;
    if let (Some(weights), false) = (&cfg.pretrained_backbone_weights, cfg.image_features().is_empty()) {
        eprintln!(
            "warning: the config names pretrained backbone weights ({weights}), which maq does not download: the \
             ResNet18 starts from random weights (set \"pretrained_backbone_weights\": null to say so)"
        );
    }

    let stats = FeatureStats::flat(&compute_stats(dataset.as_ref())?)?;
    let norm_map = match cfg.extra.get("normalization_mapping") {
        Some(v) => serde_json::from_value(v.clone()).context("normalization_mapping in the config")?,
        None => default_norm_map(),
    };
    let normalizer = Normalizer::new(1e-8, norm_map, &maq_act::checkpoint::normalized_features(&cfg), &stats)?;
    let device = Device::Cpu;
    let policy = ActPolicy::new(cfg.clone(), normalizer, job.seed, &device)?;
    let mut sampler = ChunkSampler::new(dataset, cfg.chunk_size, job.batch_size, job.seed)?;
    let trainer_cfg = TrainerConfig {
        steps: job.steps,
        seed: job.seed,
        lr: job.lr.unwrap_or(cfg.optimizer_lr),
        group_lr: [("backbone".to_string(), job.lr_backbone.unwrap_or(cfg.optimizer_lr_backbone))].into_iter().collect(),
        weight_decay: job.weight_decay.unwrap_or(cfg.optimizer_weight_decay),
        grad_clip_norm: Some(10.0),
        lr_schedule: maq::LrSchedule::Constant,
        checkpoint_every: job.checkpoint_every,
        grad_accum: 1,
    };
    let trainer = Trainer::new(trainer_cfg, &job.out, &device)?;
    let started = Instant::now();
    let (_, last) = run_with_progress(&trainer, policy, &mut sampler, job.steps, job.resume, label)?;
    let (_, checkpoint) = trainer.latest_checkpoint()?.context("training wrote no checkpoint")?;
    Ok(Trained { checkpoint, last, seconds: started.elapsed().as_secs_f64() })
}

/// Runs `trainer` with a progress bar labelled `label` (loss, loss terms, steps/s, checkpoints); returns
/// the trained policy and the steps done and last loss of this invocation (`None`: nothing left to do).
pub fn run_with_progress<P: Policy>(
    trainer: &Trainer,
    policy: P,
    data: &mut dyn BatchSource,
    steps: usize,
    resume: bool,
    label: &str,
) -> anyhow::Result<(P, Option<(usize, f64)>)> {
    let start = if resume { trainer.latest_checkpoint()?.map(|(s, _)| s).unwrap_or(0) } else { 0 };
    let bar = indicatif::ProgressBar::new(steps as u64).with_position(start as u64).with_prefix(label.to_string());
    bar.set_style(
        indicatif::ProgressStyle::with_template("{prefix} {bar:30} {pos}/{len} steps  {per_sec}  eta {eta}  {msg}")
            .expect("valid template"),
    );
    let mut last = None;
    let policy = trainer.run(policy, data, resume, &mut |r| {
        let terms: Vec<String> = r.terms.iter().map(|(n, v)| format!("{n} {v:.4}")).collect();
        bar.set_message(format!("loss {:.4} ({})", r.loss, terms.join(", ")));
        bar.inc(1);
        if let Some(dir) = &r.checkpoint {
            bar.println(format!("{label} step {}: checkpoint {}", r.step + 1, dir.display()));
        }
        last = Some((r.step + 1, r.loss as f64));
    })?;
    bar.finish_and_clear();
    Ok((policy, last))
}

pub fn run(args: TrainArgs) -> anyhow::Result<()> {
    if !matches!(args.backbone, Backbone::Act) {
        bail!("`maq train` trains ACT; use `maq finetune` for VLA backbones");
    }
    let dataset = crate::data::open_dataset(&args.dataset, args.fps, &[])?;
    let cfg = match &args.config {
        Some(p) => {
            let text = std::fs::read_to_string(p).with_context(|| format!("cannot read {}", p.display()))?;
            serde_json::from_str::<ActConfig>(&text).with_context(|| format!("{} is not an ACT config", p.display()))?
        }
        None => ActConfig::default(),
    };
    let job = ActTraining {
        cfg,
        queries: args.queries,
        num_queries: args.num_queries,
        steps: args.steps,
        batch_size: args.batch_size,
        lr: args.lr,
        lr_backbone: args.lr_backbone,
        weight_decay: args.weight_decay,
        chunk_size: args.chunk_size,
        seed: args.seed,
        checkpoint_every: args.checkpoint_every,
        resume: args.resume,
        out: args.out,
    };
    let trained = train_act(dataset, &job, "train")?;
    match trained.last {
        Some((steps, loss)) => eprintln!(
            "trained to step {steps} (loss {loss:.4}) in {:.0} s; policy in {}; metrics in {}",
            trained.seconds,
            trained.checkpoint.display(),
            job.out.join("metrics.csv").display()
        ),
        None => eprintln!("nothing to do: {} already holds step {}", job.out.display(), job.steps),
    }
    Ok(())
}
