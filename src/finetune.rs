//! `maq finetune`: LoRA fine-tuning of OpenVLA-OFT (or MAQ-OFT) on a dataset of demonstrations, with the
//! generic trainer (AdamW, gradient clipping and accumulation, metrics CSV, atomic checkpoints, resume).

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use anyhow::{bail, Context};
use clap::{Args, ValueEnum};
use maq::trainer::{Trainer, TrainerConfig};
use maq::{FeatureKind, LrSchedule, NormMode, Normalizer, QueryConfig};
use maq_data::{compute_stats, ChunkSampler, EpisodeDataset, FeatureStats};
use maq_lora::{LoraConfig, TargetModules};
use maq_openvla_oft::policy::{ACTION_KEY, STATE_KEY};
use maq_openvla_oft::{BaseWeights, FinetuneBatches, OftConfig, OftPolicy};

use crate::backbones::Backbone;

#[derive(Clone, Copy, Debug, PartialEq, ValueEnum)]
pub enum FinetuneQueries {
    /// OpenVLA-OFT's zero placeholder tokens
    Placeholder,
    /// A Mixture of Action Queries with the mean pooling router (MAQ-OFT)
    Maq,
}

#[derive(Args)]
pub struct FinetuneArgs {
    /// Backbone to fine-tune
    #[arg(long, value_enum)]
    backbone: Backbone,
    /// Fine-tune with LoRA (required: the base weights stay frozen; full fine-tuning is not offered)
    #[arg(long)]
    lora: bool,
    /// LoRA rank r
    #[arg(long, default_value_t = 32)]
    lora_rank: usize,
    /// LoRA alpha (the update is scaled by alpha / r)
    #[arg(long, default_value_t = 16.0)]
    lora_alpha: f64,
    #[arg(long, default_value_t = 0.0)]
    lora_dropout: f32,
    /// Hugging Face OpenVLA-OFT checkpoint directory to start from (its weights and tokenizer; with
    /// --preset naming what its files do not store, e.g. the tiny test checkpoint's geometry)
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    /// Start from seeded random weights of a preset geometry: tiny (for trying the pipeline), libero, aloha
    #[arg(long)]
    preset: Option<String>,
    /// Dataset: an MCAP episode file (e.g. from `maq data generate`) or a LeRobot v3.0 dataset directory, with
    /// camera images, observation.state, action and a task instruction per episode
    #[arg(long)]
    dataset: PathBuf,
    /// Frame rate to align a foreign MCAP recording on
    #[arg(long)]
    fps: Option<f64>,
    /// Output directory: metrics.csv, checkpoints/step_N (lora_adapter/ in PEFT's format, the heads, the
    /// normalization stats and the policy config) and, with --merge, merged/
    #[arg(long)]
    out: PathBuf,
    /// Action queries
    #[arg(long, value_enum, default_value = "placeholder")]
    queries: FinetuneQueries,
    /// Number of mixed queries N (with --queries maq)
    #[arg(long, default_value_t = 10)]
    num_queries: usize,
    /// Actions per chunk (default: the preset's)
    #[arg(long)]
    chunk_size: Option<usize>,
    /// Optimizer steps
    #[arg(long, default_value_t = 150_000)]
    steps: usize,
    /// Samples per micro-batch
    #[arg(long, default_value_t = 8)]
    batch_size: usize,
    /// Micro-batches whose gradients add up to one optimizer step
    #[arg(long, default_value_t = 1)]
    grad_accum: usize,
    /// Learning rate (OpenVLA-OFT: 5e-4)
    #[arg(long, default_value_t = 5e-4)]
    lr: f64,
    /// Multiply the learning rate by 0.1 every this many steps (OpenVLA-OFT: once, at 100k); 0 = constant
    #[arg(long, default_value_t = 100_000)]
    lr_decay_every: usize,
    /// AdamW weight decay (PyTorch's AdamW default)
    #[arg(long, default_value_t = 0.01)]
    weight_decay: f64,
    /// Clip the global gradient norm to this value
    #[arg(long, default_value_t = 1.0)]
    grad_clip: f64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Save a checkpoint every this many steps (and after the last)
    #[arg(long, default_value_t = 10_000)]
    save_every: usize,
    /// Continue from the newest checkpoint in --out, to the same result as an uninterrupted run
    #[arg(long)]
    resume: bool,
    /// After training, also write the base weights with LoRA folded in as safetensors shards (+ index) in OUT/merged
    #[arg(long)]
    merge: bool,
    #[command(flatten)]
    runtime: crate::backbones::DeviceArgs,
}

/// Largest merged shard (Hugging Face's default `max_shard_size` is 5 GB; OpenVLA ships four ~4 GB shards).
const MERGED_SHARD_BYTES: usize = 4_000_000_000;

/// The base's geometry with the dataset's cameras, proprio and action width, and the requested queries.
fn config_for_dataset(mut cfg: OftConfig, dataset: &dyn EpisodeDataset, args: &FinetuneArgs) -> anyhow::Result<OftConfig> {
    let features = dataset.features();
    let cameras: Vec<String> = features.iter().filter(|f| f.kind == FeatureKind::Visual).map(|f| f.name.clone()).collect();
    if cameras.is_empty() {
        bail!(
            "{}: the dataset has no camera feature (observation.images.*); OpenVLA-OFT needs 1–3 camera images (generate demos with --image HxW)",
            args.dataset.display()
        );
    }
    if cameras.len() > 3 {
        bail!("{}: OpenVLA-OFT takes at most 3 cameras, the dataset has {}: {cameras:?}", args.dataset.display(), cameras.len());
    }
    let action = features.iter().find(|f| f.name == ACTION_KEY).with_context(|| {
        format!("{}: the dataset has no '{ACTION_KEY}' feature (has {:?})", args.dataset.display(), features.iter().map(|f| &f.name).collect::<Vec<_>>())
    })?;
    cfg.cameras = cameras;
    cfg.action_dim = action.shape.iter().product();
    cfg.proprio_dim = features.iter().find(|f| f.name == STATE_KEY).map(|f| f.shape.iter().product());
    if let Some(k) = args.chunk_size {
        cfg.chunk_size = k;
    }
    cfg.queries = match args.queries {
        FinetuneQueries::Placeholder => QueryConfig::Placeholder { learned_pad: false },
        FinetuneQueries::Maq => {
            let mut q = cfg.mixture_of_action_queries(args.num_queries);
            if let QueryConfig::Mixture(m) = &mut q {
                m.temperature.steps = args.steps; // anneal over the whole run
            }
            q
        }
    };
    cfg.validate()?;
    Ok(cfg)
}

/// OpenVLA-OFT's normalization: state and actions to [-1, 1] by their 1st/99th percentiles (BOUNDS_Q99);
/// the towers normalize the images themselves.
fn oft_norm_map() -> BTreeMap<String, NormMode> {
    [("STATE", NormMode::Quantiles), ("ACTION", NormMode::Quantiles), ("VISUAL", NormMode::Identity)].into_iter().map(|(k, v)| (k.to_string(), v)).collect()
}

/// On --resume, the saved run must have the geometry this dataset implies.
fn check_resumable(out: &std::path::Path, cfg: &OftConfig) -> anyhow::Result<()> {
    let Some((_, dir)) = maq::trainer::latest_checkpoint(out)? else { return Ok(()) };
    let saved = OftPolicy::saved_config(&dir)?;
    let what = [
        ("action dim", saved.action_dim.to_string(), cfg.action_dim.to_string()),
        ("proprio dim", format!("{:?}", saved.proprio_dim), format!("{:?}", cfg.proprio_dim)),
        ("chunk size", saved.chunk_size.to_string(), cfg.chunk_size.to_string()),
        ("cameras", format!("{:?}", saved.cameras), format!("{:?}", cfg.cameras)),
    ];
    for (name, was, now) in what {
        if was != now {
            bail!("--resume: {} was trained with {name} {was}, but this dataset and these flags give {now}", dir.display());
        }
    }
    Ok(())
}

pub fn run(args: FinetuneArgs) -> anyhow::Result<()> {
    if !matches!(args.backbone, Backbone::OpenvlaOft) {
        bail!("`maq finetune` fine-tunes VLA backbones (openvla-oft); use `maq train` for ACT");
    }
    if !args.lora {
        bail!("pass --lora: `maq finetune` trains LoRA adapters on a frozen base (full fine-tuning of a 7B model is not offered)");
    }
    // Before any work: a device this build cannot use is the first error.
    let device = args.runtime.device()?;
    // The base model: seeded random weights of a preset, or a checkpoint (the preset then fills in what
    // its files do not store); it supplies the geometry, the frozen weights and the tokenizer.
    let base = match (&args.checkpoint, &args.preset) {
        (Some(dir), preset) => BaseWeights::Checkpoint { dir: dir.clone(), preset: preset.clone() },
        (None, Some(_)) => BaseWeights::Seeded { seed: args.seed },
        (None, None) => bail!("give --checkpoint DIR or --preset tiny|libero|aloha"),
    };
    let base_cfg = base.config(args.preset.as_deref().unwrap_or_default()).with_context(|| base.name())?;
    let dataset: Arc<dyn EpisodeDataset> = crate::data::open_dataset(&args.dataset, args.fps, &[])?;
    let cfg = config_for_dataset(base_cfg, dataset.as_ref(), &args)?;
    if args.resume {
        check_resumable(&args.out, &cfg)?;
    }
    let stats = FeatureStats::flat(&compute_stats(dataset.as_ref())?)?;
    let normalizer = Normalizer::new(1e-8, oft_norm_map(), &OftPolicy::features(&cfg), &stats)?;
    let lora = LoraConfig { dropout: args.lora_dropout, ..LoraConfig::new(args.lora_rank, args.lora_alpha, TargetModules::AllLinear) };
    let base_dtype = args.runtime.dtype.unwrap_or_default();

    let tokenizer = base.tokenizer(&cfg)?;
    let base_vb = base.var_builder(base_dtype.dtype(), &device).with_context(|| base.name())?;
    let policy = OftPolicy::for_finetuning(cfg.clone(), normalizer, tokenizer, base_vb, base, lora, None, args.seed.wrapping_add(1), &device)?;

    let sampler = ChunkSampler::new(dataset, cfg.chunk_size, args.batch_size, args.seed)?;
    let mut batches = FinetuneBatches::new(Box::new(sampler), &cfg);
    let trainer_cfg = TrainerConfig {
        steps: args.steps,
        seed: args.seed,
        lr: args.lr,
        group_lr: BTreeMap::new(),
        weight_decay: args.weight_decay,
        grad_clip_norm: Some(args.grad_clip),
        lr_schedule: if args.lr_decay_every == 0 { LrSchedule::Constant } else { LrSchedule::StepDecay { step_size: args.lr_decay_every, gamma: 0.1 } },
        checkpoint_every: args.save_every,
        grad_accum: args.grad_accum,
    };
    let trainer = Trainer::new(trainer_cfg, &args.out, &device)?;
    let started = Instant::now();
    let (policy, last) = crate::train::run_with_progress(&trainer, policy, &mut batches, args.steps, args.resume, "finetune")?;
    let (_, checkpoint) = trainer.latest_checkpoint()?.context("fine-tuning wrote no checkpoint")?;
    match last {
        Some((steps, loss)) => eprintln!(
            "fine-tuned to step {steps} (loss {loss:.4}) in {:.0} s; policy in {} (PEFT adapter in {}); metrics in {}",
            started.elapsed().as_secs_f64(),
            checkpoint.display(),
            checkpoint.join(maq_openvla_oft::policy::LORA_DIR).display(),
            args.out.join("metrics.csv").display()
        ),
        None => eprintln!("nothing to do: {} already holds step {}", args.out.display(), args.steps),
    }
    if args.merge {
        let merged = args.out.join("merged");
        let files = maq_openvla_oft::finetune::write_shards(&merged, &policy.merged_base_weights()?, MERGED_SHARD_BYTES)?;
        eprintln!("merged base weights (LoRA folded in): {} files in {}", files.len(), merged.display());
    }
    Ok(())
}
