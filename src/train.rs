//! `maq train` and `maq finetune`: train any registered backbone on a dataset of demonstrations with the
//! generic trainer (the backbone's reference recipe, overridden by the flags), from scratch or from a
//! checkpoint, in full or with LoRA; `maq finetune` is `maq train` with `--lora` required.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{bail, Context};
use clap::Args;
use maq::trainer::{latest_checkpoint, Start, Trainer, TrainerConfig, Validation};
use maq::{Backbone, DatasetSummary, LoraRequest, LrSchedule, Policy, Runtime, TrainRequest, TrainingRecipe};
use maq_data::{ChunkSampler, EpisodeDataset, FeatureStats};

use crate::args::{at_least_one, non_negative_number, positive_number, ModelArgs, RuntimeArgs};
use crate::launch::Rank;
use crate::progress::Progress;
use crate::Invocation;

#[derive(Args)]
pub struct TrainArgs {
    /// Backbone to train (see `maq --help`) [default: the --checkpoint's; else for `maq train` the first
    /// registered, act, while `maq finetune` needs it named]
    #[arg(long)]
    backbone: Option<String>,
    #[command(flatten)]
    model: ModelArgs,
    /// Checkpoint to start from (fine-tuning): a policy directory of the backbone (LeRobot ACT, OpenVLA-OFT's
    /// Hugging Face layout with --preset naming what its files do not store, ...) or a `maq train` output
    /// directory (its newest checkpoint). Without it the weights are freshly initialized
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    /// Dataset: an MCAP episode file (ROS 2 schemas, as `maq data generate` writes them or recorded on a
    /// robot) or a LeRobot v3.0 dataset directory; repeat it to train on several (same features and fps),
    /// e.g. one demo file per task
    #[arg(long, required = true)]
    dataset: Vec<PathBuf>,
    /// Held-out dataset (same features; repeat it for several files): its L1 in inference mode is measured
    /// every --val-every steps and after the last, as `val_l1` in metrics.csv. The normalization statistics
    /// stay the training set's
    #[arg(long)]
    val_dataset: Vec<PathBuf>,
    /// Measure the validation L1 every this many steps
    #[arg(long, value_name = "N", default_value_t = 500, requires = "val_dataset", value_parser = clap::value_parser!(u64).range(1..))]
    val_every: u64,
    /// Validate on the chunks starting at every K-th frame of each held-out episode (1: every frame)
    #[arg(long, value_name = "K", default_value_t = 1, requires = "val_dataset", value_parser = clap::value_parser!(u64).range(1..))]
    val_stride: u64,
    /// Frame rate to align a foreign MCAP recording on (files written by maq and LeRobot datasets carry theirs)
    #[arg(long)]
    fps: Option<f64>,
    /// Normalize camera images with the dataset's own per-channel mean and std instead of ImageNet's, which
    /// LeRobot's training uses by default (this is its --dataset.use_imagenet_stats=false)
    #[arg(long)]
    dataset_image_stats: bool,
    /// Output directory: metrics.csv and checkpoints/step_N (the backbone's checkpoint layout; LeRobot's for ACT)
    #[arg(long)]
    out: PathBuf,
    /// Training steps [default: the backbone's reference recipe]
    #[arg(long, value_parser = at_least_one)]
    steps: Option<usize>,
    /// Samples per micro-batch
    #[arg(long, default_value_t = 8, value_parser = at_least_one)]
    batch_size: usize,
    /// Micro-batches whose gradients add up to one optimizer step (per process with --world-size)
    #[arg(long, default_value_t = 1, value_parser = at_least_one)]
    grad_accum: usize,
    /// Train data-parallel in N processes that this command starts, their gradients summed every step:
    /// with --device cuda one per GPU from the one --device names (cuda: GPUs 0 … N−1), through NCCL (a
    /// build with `--features nccl`); on the CPU, N processes sharing the cores, summing over local TCP.
    /// Each takes --batch-size samples per micro-batch, so a step sees N × grad-accum × batch-size samples
    /// and is the step of one process with --grad-accum N × grad-accum (either resumes the other). Rank 0
    /// reports and writes the run
    #[arg(long, value_name = "N", default_value_t = 1, value_parser = at_least_one)]
    world_size: usize,
    /// This process's rank in a --world-size run (the launcher sets it)
    #[arg(long, hide = true, requires = "rendezvous")]
    rank: Option<usize>,
    /// The directory the ranks of a --world-size run meet in (the launcher sets it)
    #[arg(long, hide = true, requires = "rank")]
    rendezvous: Option<PathBuf>,
    /// Learning rate [default: the backbone's reference recipe (ACT: the config's optimizer_lr)]
    #[arg(long, value_parser = positive_number)]
    lr: Option<f64>,
    /// Learning rate of the parameter group `backbone` (ACT's vision backbone; 0 freezes it) [default: the
    /// backbone's]
    #[arg(long, value_parser = non_negative_number)]
    lr_backbone: Option<f64>,
    /// AdamW weight decay [default: the backbone's]
    #[arg(long, value_parser = non_negative_number)]
    weight_decay: Option<f64>,
    /// Clip the global gradient norm to this value [default: the backbone's reference recipe]
    #[arg(long, value_parser = positive_number)]
    grad_clip: Option<f64>,
    /// Multiply the learning rate by 0.1 every this many steps; 0 = constant [default: the backbone's
    /// reference schedule]
    #[arg(long)]
    lr_decay_every: Option<usize>,
    /// Actions per chunk [default: the config's]
    #[arg(long, value_parser = at_least_one)]
    chunk_size: Option<usize>,
    /// Seed of the weights' initialization, the batches' order and dropout: the same seed, settings and
    /// data give the same run
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Save a checkpoint every this many steps (and after the last)
    #[arg(long, visible_alias = "save-every", default_value_t = 10_000, value_parser = at_least_one)]
    checkpoint_every: usize,
    /// Continue the run in --out from its newest checkpoint, to the same result as an uninterrupted run
    #[arg(long, conflicts_with = "overwrite")]
    resume: bool,
    /// Start a new run in --out even if it holds one: the old run is moved aside to OUT.replaced-<time>
    #[arg(long)]
    overwrite: bool,
    /// Train LoRA adapters on the frozen base instead of every weight (backbones that declare LoRA targets)
    #[arg(long)]
    lora: bool,
    /// LoRA rank r (with --lora)
    #[arg(long, default_value_t = 32, requires = "lora", value_parser = at_least_one)]
    lora_rank: usize,
    /// LoRA alpha (with --lora; the update is scaled by alpha / r)
    #[arg(long, default_value_t = 16.0, requires = "lora")]
    lora_alpha: f64,
    /// Dropout on the LoRA branch's input in training, in [0, 1) (with --lora)
    #[arg(long, default_value_t = 0.0, requires = "lora")]
    lora_dropout: f32,
    /// After training, also write the base weights with LoRA folded in (safetensors shards + index) in
    /// OUT/merged (refused before training for a backbone that cannot)
    #[arg(long, requires = "lora")]
    merge: bool,
    #[command(flatten)]
    runtime: RuntimeArgs,
}

/// Flags that override the backbone's recipe.
#[derive(Debug, Clone, Copy, Default)]
pub struct RecipeOverrides {
    pub lr: Option<f64>,
    pub lr_backbone: Option<f64>,
    pub weight_decay: Option<f64>,
    pub grad_clip: Option<f64>,
    pub lr_decay_every: Option<usize>,
}

impl RecipeOverrides {
    fn apply(&self, mut recipe: TrainingRecipe) -> TrainingRecipe {
        recipe.lr = self.lr.unwrap_or(recipe.lr);
        if let Some(lr) = self.lr_backbone {
            recipe.group_lr.insert("backbone".into(), lr);
        }
        recipe.weight_decay = self.weight_decay.unwrap_or(recipe.weight_decay);
        recipe.grad_clip_norm = self.grad_clip.or(recipe.grad_clip_norm);
        match self.lr_decay_every {
            Some(0) => recipe.lr_schedule = LrSchedule::Constant,
            Some(step_size) => recipe.lr_schedule = LrSchedule::StepDecay { step_size, gamma: 0.1 },
            None => {}
        }
        recipe
    }
}

/// One training run, as `maq train`, `maq finetune` and `maq demo` describe it.
pub struct TrainJob<'a> {
    pub backbone: &'a dyn Backbone,
    pub model: maq::ModelRequest<'a>,
    pub dataset: Arc<dyn EpisodeDataset>,
    /// Where the dataset came from, for messages and the run's settings.
    pub dataset_name: String,
    pub init: Option<&'a Path>,
    pub lora: Option<LoraRequest>,
    pub runtime: Runtime,
    pub steps: Option<usize>,
    pub batch_size: usize,
    pub grad_accum: usize,
    pub seed: u64,
    pub checkpoint_every: usize,
    pub resume: bool,
    pub overrides: RecipeOverrides,
    pub out: PathBuf,
    /// A held-out set to measure during the run.
    pub validation: Option<ValidationJob>,
    /// Normalize 3-channel cameras with ImageNet's mean and std, as LeRobot trains, instead of the dataset's.
    pub imagenet_image_stats: bool,
    /// This process's rank in a data-parallel run (`--world-size`).
    pub rank: Option<Rank>,
}

/// A held-out dataset, measured every `every` steps on the chunks starting at every `stride`-th frame.
pub struct ValidationJob {
    pub dataset: Arc<dyn EpisodeDataset>,
    pub name: String,
    pub every: usize,
    pub stride: usize,
}

/// What a run did.
pub struct Trained {
    pub policy: Box<dyn Policy>,
    /// The newest checkpoint (a policy directory).
    pub checkpoint: PathBuf,
    /// Steps done and the last loss in this invocation (`None` when it had nothing left to do).
    pub last: Option<(usize, f64)>,
    pub seconds: f64,
    pub trainer: TrainerConfig,
}

/// A digest of the dataset's statistics (FNV-1a over their f32 bits, stable across builds): what tells one
/// dataset from another in a run's settings, computed anyway for the normalization.
fn statistics_digest(stats: &HashMap<String, FeatureStats>) -> u64 {
    let mut hash = 0xcbf2_9ce4_8422_2325u64;
    let sorted: BTreeMap<&String, &FeatureStats> = stats.iter().collect();
    for (name, s) in sorted {
        let values = [&s.mean, &s.std, &s.min, &s.max].into_iter().flatten().flat_map(|x| x.to_bits().to_le_bytes());
        for byte in name.bytes().chain(values) {
            hash = (hash ^ byte as u64).wrapping_mul(0x0100_0000_01b3);
        }
    }
    hash
}

/// The run's settings a resumed run must share (the policy's own config is in its checkpoint): its data,
/// batches, optimizer and LoRA; not the step count (a run may be resumed to more steps).
fn run_settings(job: &TrainJob, stats: &HashMap<String, FeatureStats>, cfg: &TrainerConfig) -> BTreeMap<String, String> {
    // A step of N ranks is the step of one process accumulating N times as many micro-batches, so what a
    // resumed run must share is their product: either layout resumes the other.
    let world_size = job.rank.as_ref().map_or(1, |r| r.world_size);
    let mut settings = BTreeMap::from([
        ("backbone".to_string(), job.backbone.name().to_string()),
        ("batch_size".to_string(), job.batch_size.to_string()),
        ("grad_accum".to_string(), (job.grad_accum * world_size).to_string()),
    ]);
    settings.insert(
        "lora".into(),
        job.lora.map(|l| format!("r {} alpha {} dropout {}", l.rank, l.alpha, l.dropout)).unwrap_or_else(|| "none".into()),
    );
    let dataset = job.dataset.as_ref();
    let digest = statistics_digest(stats);
    settings.insert("dataset".into(), format!("{} episodes at {} fps, statistics {digest:016x}", dataset.num_episodes(), dataset.fps()));
    settings.insert("lr".into(), format!("{} (groups {:?})", cfg.lr, cfg.group_lr));
    settings.insert("weight_decay".into(), format!("{} (groups {:?})", cfg.weight_decay, cfg.group_weight_decay));
    settings.insert("grad_clip".into(), format!("{:?}", cfg.grad_clip_norm));
    // What --lr-decay-every changes, not a cosine's span and warm-up: those follow the run's length
    // (`TrainingRecipe::for_steps`), and a run may be resumed to more steps.
    let schedule = match cfg.lr_schedule {
        LrSchedule::Constant => "constant".to_string(),
        LrSchedule::Cosine { min_factor, .. } => format!("cosine to ×{min_factor} at the last step"),
        LrSchedule::StepDecay { step_size, gamma } => format!("×{gamma} every {step_size} steps"),
    };
    settings.insert("lr_schedule".into(), schedule);
    // metrics.csv has a val_l1 column exactly when validating, so a resumed run must validate alike.
    let validation = job.validation.as_ref().map(|v| format!("{} every {} stride {}", v.name, v.every, v.stride));
    settings.insert("validation".into(), validation.unwrap_or_else(|| "none".into()));
    if job.dataset.features().iter().any(|f| f.kind == maq::FeatureKind::Visual) {
        settings.insert("camera_stats".into(), if job.imagenet_image_stats { "imagenet" } else { "dataset" }.into());
    }
    settings
}

/// The policy a run starts from: built for the dataset, or on --resume the run's newest checkpoint (whose
/// queries must be the ones asked for, if any were).
fn starting_policy(job: &TrainJob, summary: DatasetSummary) -> anyhow::Result<(Box<dyn Policy>, bool)> {
    if !job.resume {
        let request = TrainRequest {
            model: job.model,
            dataset: summary,
            init: job.init,
            lora: job.lora,
            steps: job.steps,
            seed: job.seed,
            runtime: &job.runtime,
        };
        let policy = job
            .backbone
            .build(&request)
            .with_context(|| format!("building the {} policy for {}", job.backbone.name(), job.dataset_name))?;
        return Ok((policy, false));
    }
    let (_, dir) = latest_checkpoint(&job.out)?.with_context(|| format!("--resume: {} holds no checkpoint", job.out.display()))?;
    let policy = job.backbone.load(&dir, &maq::LoadRequest { runtime: &job.runtime, options: job.model.options })?;
    let q = job.model.queries;
    let provider = policy.query_provider();
    let asked = q.kind.is_some_and(|k| k != provider.kind())
        || q.num_queries.is_some_and(|n| n != provider.num_queries())
        || q.router.is_some_and(|r| Some(r) != provider.router());
    if asked {
        let router = provider.router().map(|r| format!(", router {r}")).unwrap_or_default();
        bail!(
            "--resume: {} trains {} queries (N = {}{router}), not the ones asked for; drop --queries/--num-queries/--router or start a new run",
            dir.display(),
            provider.kind(),
            provider.num_queries()
        );
    }
    // The model and its weights are the checkpoint's: the files that would give them are not read (said, so
    // that `--resume --preset aloha` on a run of the small sim preset does not seem to grow it), and a chunk
    // size that would change the model cannot apply.
    let not_read: Vec<&str> =
        [("--config", job.model.config.is_some()), ("--preset", job.model.preset.is_some()), ("--checkpoint", job.init.is_some())]
            .into_iter()
            .filter_map(|(flag, given)| given.then_some(flag))
            .collect();
    if !not_read.is_empty() && job.reports() {
        eprintln!("note: --resume continues the model and weights of {}; {} not read", dir.display(), not_read.join(", "));
    }
    if let Some(chunk) = job.model.chunk_size.filter(|c| *c != policy.spec().chunk_size) {
        bail!(
            "--resume: {} predicts chunks of {} actions, not --chunk-size {chunk}; drop it or start a new run",
            dir.display(),
            policy.spec().chunk_size
        );
    }
    Ok((policy, true))
}

/// Every input the policy reads (cameras at any size: adapters resize them) and its action width must be in
/// the dataset, e.g. when a run resumes on another dataset than it started on.
fn check_dataset_fits(policy: &dyn Policy, dataset: &DatasetSummary) -> anyhow::Result<()> {
    let spec = policy.spec();
    let has: Vec<&str> = dataset.features.iter().map(|f| f.name.as_str()).collect();
    for f in spec.tensor_inputs() {
        let Some(d) = dataset.features.iter().find(|d| d.name == f.name) else {
            bail!("{}: the policy reads '{}', which the dataset lacks (it has {has:?})", dataset.name, f.name);
        };
        if f.kind != maq::FeatureKind::Visual && d.shape != f.shape {
            bail!("{}: '{}' has shape {:?} in the dataset, but the policy reads {:?}", dataset.name, f.name, d.shape, f.shape);
        }
    }
    match dataset.features.iter().find(|d| d.name == maq::ACTION_KEY) {
        Some(a) if a.shape.iter().product::<usize>() == spec.action_dim => Ok(()),
        Some(a) => bail!(
            "{}: the dataset's actions have shape {:?}, but the policy has action dim {} (a run resumed on another robot's data?)",
            dataset.name,
            a.shape,
            spec.action_dim
        ),
        None => bail!("{}: the dataset has no '{}' feature to learn from (it has {has:?})", dataset.name, maq::ACTION_KEY),
    }
}

/// The statistics a new policy normalizes with: the dataset's, with ImageNet's mean and std for its
/// 3-channel cameras when `job.imagenet_image_stats`, as LeRobot's training puts them in.
fn normalization_stats(job: &TrainJob, stats: &HashMap<String, FeatureStats>) -> HashMap<String, FeatureStats> {
    let mut stats = stats.clone();
    if job.imagenet_image_stats {
        for camera in job.dataset.features().iter().filter(|f| f.kind == maq::FeatureKind::Visual) {
            let Some(s) = stats.get_mut(&camera.name) else { continue };
            if !s.use_imagenet_mean_std() && job.reports() {
                eprintln!(
                    "warning: camera '{}' has {} channels, not 3: it is normalized with the dataset's own mean and std, not ImageNet's",
                    camera.name,
                    s.shape.first().copied().unwrap_or(0)
                );
            }
        }
    }
    stats
}

/// Trains `job` with a progress bar labelled `label`.
pub fn train(job: &TrainJob, label: &str) -> anyhow::Result<Trained> {
    if job.overwrite_needed() {
        if latest_checkpoint(&job.out)?.is_none() {
            bail!(
                "{} holds a training run that saved no checkpoint (it stopped before its first), so it cannot be resumed: pass --overwrite to move it aside, or another --out",
                job.out.display()
            );
        }
        bail!(
            "{} already holds a training run: pass --resume to continue it, --overwrite to move it aside, or another --out",
            job.out.display()
        );
    }
    let feature_stats = crate::data::dataset_stats(job.dataset.as_ref(), job.reports())?;
    let stats = FeatureStats::flat(&normalization_stats(job, &feature_stats))?;
    let summary = DatasetSummary { name: &job.dataset_name, features: job.dataset.features(), stats: &stats };
    let (policy, resumed) = starting_policy(job, summary)?;
    check_dataset_fits(policy.as_ref(), &summary)?;
    let recipe = job.overrides.apply(policy.recipe());
    let steps = job.steps.unwrap_or(recipe.steps);
    let recipe = recipe.for_steps(steps);
    let trainer_cfg = TrainerConfig {
        steps,
        seed: job.seed,
        lr: recipe.lr,
        group_lr: recipe.group_lr,
        weight_decay: recipe.weight_decay,
        group_weight_decay: recipe.group_weight_decay,
        adam: recipe.adam,
        grad_clip_norm: recipe.grad_clip_norm,
        lr_schedule: recipe.lr_schedule,
        checkpoint_every: job.checkpoint_every,
        grad_accum: job.grad_accum,
        settings: BTreeMap::new(),
    };
    let trainer_cfg = TrainerConfig { settings: run_settings(job, &feature_stats, &trainer_cfg), ..trainer_cfg };
    let chunk_size = policy.spec().chunk_size;
    let mut sampler = ChunkSampler::new(job.dataset.clone(), chunk_size, job.batch_size, job.seed)?;
    let mut trainer = Trainer::new(trainer_cfg.clone(), &job.out, &job.runtime.device)?;
    let longest = sampler.longest_episode();
    if chunk_size > longest && job.reports() {
        eprintln!(
            "warning: chunks of {chunk_size} actions are longer than every episode of {} (at most {longest} frames): each chunk's targets past its episode's end are padding, which the loss skips",
            job.dataset_name
        );
    }
    if let Some(rank) = &job.rank {
        trainer = trainer.with_group(crate::launch::join(rank, &job.runtime.device)?);
    }
    if let Some(v) = &job.validation {
        check_dataset_fits(policy.as_ref(), &DatasetSummary { name: &v.name, features: v.dataset.features(), stats: &stats })?;
        let batches = ChunkSampler::new(v.dataset.clone(), chunk_size, job.batch_size, 0)?.every_chunk(v.stride)?;
        trainer = trainer.with_validation(Validation { batches, every: v.every })?;
    }
    let start_step = if resumed { latest_checkpoint(&job.out)?.map(|(s, _)| s).unwrap_or(0) } else { 0 };
    // Ranks after the first train silently: rank 0's progress is the run's.
    // A run resumed at or past its last step has nothing to show progress of.
    let progress = (job.reports() && start_step < steps).then(|| Progress::new(label, steps as u64, start_step as u64, "steps"));
    let started = Instant::now();
    let mut last = None;
    let start = if resumed { Start::Resume(policy) } else { Start::Fresh(policy) };
    let policy = trainer.run(start, &mut sampler, &mut |r| {
        last = Some((r.step + 1, r.loss as f64));
        let Some(progress) = &progress else { return };
        let terms: Vec<String> = r.terms.iter().map(|(n, v)| format!("{n} {v:.4}")).collect();
        progress.set_message(format!("loss {:.4} ({})", r.loss, terms.join(", ")));
        progress.inc(1);
        if let Some(v) = r.val_l1 {
            progress.println(format!("{label} step {}: validation L1 {v:.4}", r.step + 1));
        }
        if let Some(dir) = &r.checkpoint {
            progress.println(format!("{label} step {}: checkpoint {}", r.step + 1, dir.display()));
        }
    })?;
    if let Some(progress) = progress {
        progress.finish();
    }
    let (_, checkpoint) = trainer.latest_checkpoint()?.context("training wrote no checkpoint")?;
    Ok(Trained { policy, checkpoint, last, seconds: started.elapsed().as_secs_f64(), trainer: trainer_cfg })
}

impl TrainJob<'_> {
    /// Whether a fresh run would write into another run's directory.
    fn overwrite_needed(&self) -> bool {
        !self.resume && maq::trainer::holds_run(&self.out)
    }

    /// Whether this process reports (warnings, progress): the only one, or rank 0 of a data-parallel run.
    fn reports(&self) -> bool {
        self.rank.as_ref().is_none_or(|r| r.rank == 0)
    }
}

/// Moves the run in `out` aside to `OUT.replaced-<unix seconds>` (nothing is deleted).
fn move_run_aside(out: &Path) -> anyhow::Result<()> {
    let seconds = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
    let mut aside = out.as_os_str().to_owned();
    aside.push(format!(".replaced-{seconds}"));
    std::fs::rename(out, &aside).with_context(|| format!("--overwrite: cannot move {} aside", out.display()))?;
    eprintln!("--overwrite: moved the earlier run to {}", Path::new(&aside).display());
    Ok(())
}

/// The backbone of the run in `out` (its newest checkpoint's), which `given` (`--backbone`) must name if set.
fn run_backbone<'a>(cli: &Invocation<'a>, out: &Path, given: Option<&str>) -> anyhow::Result<&'a dyn Backbone> {
    let (_, dir) = latest_checkpoint(out)?.with_context(|| format!("--resume: {} holds no checkpoint", out.display()))?;
    let (backbone, _) = cli.registry.backbone_of(&dir)?;
    match given {
        Some(name) if name != backbone.name() => {
            bail!("--resume: {} holds a run of backbone {}, not {name}", out.display(), backbone.name())
        }
        _ => Ok(backbone),
    }
}

/// `maq train` (`lora_required`: `maq finetune`).
pub fn run(mut args: TrainArgs, cli: &Invocation, lora_required: bool) -> anyhow::Result<()> {
    // A resumed run is of the backbone its checkpoints are; a run started from a checkpoint, of the
    // checkpoint's backbone.
    let init_backbone = args.checkpoint.as_deref().and_then(|c| cli.registry.checkpoint_backbone(c));
    let backbone = match (args.resume, &args.backbone, init_backbone, lora_required) {
        (true, given, _, _) => run_backbone(cli, &args.out, given.as_deref())?,
        (false, Some(name), _, _) => cli.registry.get(name)?,
        (false, None, Some(backbone), _) => backbone,
        (false, None, None, false) => cli.registry.first(),
        (false, None, None, true) => bail!("pass --backbone NAME: `maq finetune` fine-tunes a backbone that declares LoRA targets"),
    };
    if let (false, Some(checkpoint)) = (args.resume, &args.checkpoint) {
        cli.registry.check_checkpoint_of(backbone, checkpoint, "--checkpoint")?;
    }
    cli.registry.check_options(backbone, &cli.options)?;
    if lora_required && !args.lora {
        bail!("pass --lora: `maq finetune` trains LoRA adapters on a frozen base (use `maq train` to train every weight)");
    }
    if args.lora && backbone.lora_targets().is_none() {
        bail!("{} declares no LoRA targets: train it in full with `maq train` (without --lora)", backbone.name());
    }
    if args.merge && !backbone.merges_lora() {
        bail!(
            "--merge: {} cannot fold its LoRA adapters into the base; its checkpoints keep them apart in lora_adapter/ (PEFT's format), which maq loads with the base",
            backbone.name()
        );
    }
    // Before the statistics pass (minutes on a large dataset): a preset or query choice the backbone lacks.
    // A resumed run reads neither from the backbone's defaults but from its checkpoint (`starting_policy`).
    if !args.resume {
        args.model.queries.choice().kind_for(backbone.name(), &backbone.queries())?;
        if let Some(preset) = args.model.preset.as_deref() {
            maq::preset_name(backbone, Some(preset)).with_context(|| format!("--preset {preset}"))?;
        }
    }
    crate::args::check_output_dir(&args.out).context("--out (the run's directory)")?;
    let rank = match (args.world_size, args.rank, &args.rendezvous) {
        (_, Some(rank), Some(dir)) if rank < args.world_size => {
            args.runtime.device = crate::launch::rank_device(&args.runtime.device, rank)?;
            Some(Rank { rank, world_size: args.world_size, rendezvous: dir.clone() })
        }
        (world, Some(rank), _) => bail!("--rank {rank} is not below --world-size {world}"),
        (1, None, _) => None,
        (world, None, _) => {
            // The launcher: the ranks do the work; a run to move aside is moved once, here.
            if args.overwrite && maq::trainer::holds_run(&args.out) {
                move_run_aside(&args.out)?;
            }
            return crate::launch::launch(world, &args.runtime.device);
        }
    };
    // Before any work: a device this build or backbone cannot use is the first error.
    let runtime = args.runtime.runtime()?;
    backbone.check_runtime(&runtime)?;
    if args.overwrite && rank.is_none() && maq::trainer::holds_run(&args.out) {
        move_run_aside(&args.out)?;
    }
    // A `maq train` output directory starts from its newest checkpoint, as eval, infer and serve read it.
    let init = args.checkpoint.as_deref().map(crate::registry::policy_dir).transpose()?;
    // Validation on training episodes would measure memorization and be read as generalization.
    for val in &args.val_dataset {
        if let Some(train) = args.dataset.iter().find(|d| crate::data::same_data(val, d).is_some()) {
            bail!(
                "--val-dataset {} holds the same data as the training --dataset {}: validate on held-out episodes \
                 (for built-in demonstrations, `maq data generate` with another --seed)",
                val.display(),
                train.display()
            );
        }
    }
    let dataset = crate::data::open_datasets(&args.dataset, args.fps)?;
    let validation = match args.val_dataset.as_slice() {
        [] => None,
        files => Some(ValidationJob {
            dataset: crate::data::open_datasets(files, args.fps)?,
            name: files.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(" + "),
            every: args.val_every as usize,
            stride: args.val_stride as usize,
        }),
    };
    let job = TrainJob {
        backbone,
        model: args.model.request(&cli.options, args.chunk_size),
        dataset,
        dataset_name: args.dataset.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(" + "),
        init: init.as_deref(),
        lora: args.lora.then_some(LoraRequest { rank: args.lora_rank, alpha: args.lora_alpha, dropout: args.lora_dropout }),
        runtime,
        steps: args.steps,
        batch_size: args.batch_size,
        grad_accum: args.grad_accum,
        seed: args.seed,
        checkpoint_every: args.checkpoint_every,
        resume: args.resume,
        overrides: RecipeOverrides {
            lr: args.lr,
            lr_backbone: args.lr_backbone,
            weight_decay: args.weight_decay,
            grad_clip: args.grad_clip,
            lr_decay_every: args.lr_decay_every,
        },
        out: args.out.clone(),
        validation,
        imagenet_image_stats: !args.dataset_image_stats,
        rank,
    };
    let label = if lora_required { "finetune" } else { "train" };
    let trained = train(&job, label)?;
    if !job.reports() {
        return Ok(());
    }
    match trained.last {
        Some((steps, loss)) => eprintln!(
            "trained to step {steps} (loss {loss:.4}) in {:.0} s; policy in {}; metrics in {}",
            trained.seconds,
            trained.checkpoint.display(),
            args.out.join("metrics.csv").display()
        ),
        None => {
            let held = latest_checkpoint(&args.out)?.map_or(0, |(step, _)| step);
            eprintln!("nothing to do: {} already holds step {held} (--steps {})", args.out.display(), trained.trainer.steps)
        }
    }
    if args.merge {
        let merged = args.out.join("merged");
        let files = trained.policy.write_merged(&merged)?;
        eprintln!("merged base weights (LoRA folded in): {} files in {}", files.len(), merged.display());
    }
    Ok(())
}
