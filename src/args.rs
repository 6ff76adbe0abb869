//! Argument groups several subcommands share, each written once: the query choice, the model a backbone
//! builds, and where a policy runs.

use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::{Args, ValueEnum};
use maq::{BackboneOptions, ComputeDtype, ModelRequest, QueryChoice, QueryKind, RouterKind, Runtime};

/// `--queries`: which action queries the policy decodes its chunk from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum QueriesArg {
    /// The backbone's own learned query embedding (ACT)
    Fixed,
    /// Placeholder tokens (decoder-only VLAs: OpenVLA-OFT's zeros, CLIP-RT+'s learned pad)
    Placeholder,
    /// A Mixture of Action Queries
    Maq,
}

/// `--router`: which router mixes the queries.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum RouterArg {
    /// Perceiver-style latent pooling (MAQ-ACT)
    Latent,
    /// Flatten the context tokens, then linear (CLIP-RT+)
    Token,
    /// Mean per modality, then linear (OpenVLA-OFT)
    Mean,
}

/// The action queries asked for; what is left out takes the backbone's default.
#[derive(Args, Clone, Debug, Default)]
pub struct QueryArgs {
    /// Action queries [default: the backbone's own] (the command lists each backbone's in --help)
    #[arg(long, value_enum)]
    pub queries: Option<QueriesArg>,
    /// Number of mixed queries N, with --queries maq [default: the backbone's (the paper's value)]
    #[arg(long, value_parser = at_least_one)]
    pub num_queries: Option<usize>,
    /// Router of the mixture, with --queries maq [default: the paper's choice for the backbone]
    #[arg(long, value_enum)]
    pub router: Option<RouterArg>,
}

impl QueryArgs {
    pub fn choice(&self) -> QueryChoice {
        QueryChoice {
            kind: self.queries.map(|q| match q {
                QueriesArg::Fixed => QueryKind::Fixed,
                QueriesArg::Placeholder => QueryKind::Placeholder,
                QueriesArg::Maq => QueryKind::Maq,
            }),
            num_queries: self.num_queries,
            router: self.router.map(|r| match r {
                RouterArg::Latent => RouterKind::Latent,
                RouterArg::Token => RouterKind::Token,
                RouterArg::Mean => RouterKind::Mean,
            }),
        }
    }
}

/// The model a backbone builds: its geometry (a config, a checkpoint's, or a preset) and queries.
#[derive(Args, Clone, Debug, Default)]
pub struct ModelArgs {
    /// Backbone config file (JSON; ACT: LeRobot's field names) or checkpoint directory whose geometry to use
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Named geometry of the backbone [default: its first] (the command lists each backbone's in --help)
    #[arg(long)]
    pub preset: Option<String>,
    #[command(flatten)]
    pub queries: QueryArgs,
}

impl ModelArgs {
    pub fn request<'a>(&'a self, options: &'a BackboneOptions, chunk_size: Option<usize>) -> ModelRequest<'a> {
        ModelRequest { config: self.config.as_deref(), preset: self.preset.as_deref(), queries: self.queries.choice(), chunk_size, options }
    }
}

/// Where and in which precision a policy runs.
#[derive(Args, Clone, Debug)]
pub struct RuntimeArgs {
    /// Device: cpu, cuda (GPU 0) or cuda:N. CUDA needs a build with `--features cuda` (every built-in
    /// backbone runs there)
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Dtype of frozen base weights and the activations through them: f32, bf16 (keeps a bf16 checkpoint as
    /// stored, half the memory) or f16. Trainable modules stay f32. ACT: the ResNet18 computes in it (GPU
    /// only), the transformer in f32. Default: f32, or the dtype a fine-tuned policy was trained in
    #[arg(long, value_parser = parse_compute_dtype)]
    pub dtype: Option<ComputeDtype>,
}

fn parse_compute_dtype(s: &str) -> Result<ComputeDtype, String> {
    s.parse().map_err(|e: maq::Error| e.to_string())
}

/// An output file a command writes (its directories made as needed), checked before the work: it ends in
/// `.extension` (any case), is not a directory, lies under no existing file, and replaces an existing file
/// only with `overwrite` (`--overwrite`).
pub fn check_output_file(path: &Path, extension: &str, overwrite: bool) -> anyhow::Result<()> {
    if !path.extension().and_then(|e| e.to_str()).is_some_and(|e| e.eq_ignore_ascii_case(extension)) {
        anyhow::bail!("{}: the output must be a .{extension} file", path.display());
    }
    if path.is_dir() {
        anyhow::bail!("{} is a directory: the output is a .{extension} file", path.display());
    }
    check_no_file_above(path)?;
    if path.exists() && !overwrite {
        anyhow::bail!("{} exists: pass --overwrite to replace it, or choose another output", path.display());
    }
    Ok(())
}

/// Fails when an existing ancestor of `path` (to be created) is a file rather than a directory.
pub fn check_no_file_above(path: &Path) -> anyhow::Result<()> {
    if let Some(file) = path.ancestors().skip(1).find(|a| a.exists()).filter(|a| !a.is_dir()) {
        anyhow::bail!("{}: {} is a file, not a directory", path.display(), file.display());
    }
    Ok(())
}

/// An output directory a command creates or fills (a run, a demo): not an existing file, under no file.
pub fn check_output_dir(path: &Path) -> anyhow::Result<()> {
    if path.exists() && !path.is_dir() {
        anyhow::bail!("{} is a file: the output is a directory", path.display());
    }
    check_no_file_above(path)
}

/// A whole number of at least 1 (counts, sizes).
pub fn at_least_one(text: &str) -> Result<usize, String> {
    match text.parse::<usize>() {
        Ok(n) if n >= 1 => Ok(n),
        _ => Err(format!("'{text}' is not a whole number of at least 1")),
    }
}

/// A finite number (a temporal-ensemble coefficient: 0 weighs a step's predictions alike, a negative one
/// favours the newest).
pub fn finite_number(text: &str) -> Result<f64, String> {
    match text.parse::<f64>() {
        Ok(x) if x.is_finite() => Ok(x),
        _ => Err(format!("'{text}' is not a finite number")),
    }
}

/// Demonstrations per task to generate: 1 to the generator's limit.
pub fn episodes_per_task(text: &str) -> Result<usize, String> {
    let max = maq_eval::demos::MAX_EPISODES_PER_TASK;
    match text.parse::<usize>() {
        Ok(n) if (1..=max).contains(&n) => Ok(n),
        _ => Err(format!("'{text}' is not a whole number from 1 to {max}")),
    }
}

/// A finite number above zero (a learning rate, a clipping norm).
pub fn positive_number(text: &str) -> Result<f64, String> {
    match text.parse::<f64>() {
        Ok(x) if x > 0.0 && x.is_finite() => Ok(x),
        _ => Err(format!("'{text}' is not a finite number above 0")),
    }
}

/// A finite number of 0 or more (a weight decay; a parameter group's learning rate, 0 freezing it).
pub fn non_negative_number(text: &str) -> Result<f64, String> {
    match text.parse::<f64>() {
        Ok(x) if x >= 0.0 && x.is_finite() => Ok(x),
        _ => Err(format!("'{text}' is not a finite number of 0 or more")),
    }
}

impl RuntimeArgs {
    pub fn runtime(&self) -> anyhow::Result<Runtime> {
        Ok(Runtime { device: maq::device_from_name(&self.device).context("--device")?, dtype: self.dtype })
    }
}
