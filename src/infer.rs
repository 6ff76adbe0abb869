//! `maq infer`: observations (safetensors) → un-normalized action chunks (and MAQ gates) (safetensors).

use std::collections::HashMap;
use std::path::PathBuf;

use anyhow::{bail, Context};
use candle_core::{Device, Tensor};
use clap::Args;
use maq::Batch;

use crate::args::RuntimeArgs;
use crate::Invocation;

#[derive(Args)]
pub struct InferArgs {
    /// Policy directory of any registered backbone (a LeRobot ACT policy, an OpenVLA-OFT checkpoint in its
    /// Hugging Face layout, a maq checkpoint, or a `maq train` output directory: its newest checkpoint)
    #[arg(long)]
    checkpoint: PathBuf,
    /// Task instruction for language-conditioned policies (OpenVLA-OFT, CLIP-RT+): once for the whole batch,
    /// or once per sample in batch order
    #[arg(long, value_name = "TEXT")]
    instruction: Vec<String>,
    #[command(flatten)]
    runtime: RuntimeArgs,
    /// Observation batch keyed by feature name: observation.state (B, S), observation.images.<cam>
    /// (B, 3, H, W) as f32 in [0, 1] or uint8 in [0, 255] (scaled by 1/255), observation.environment_state (B, E)
    #[arg(long)]
    observation: PathBuf,
    /// Output .safetensors file (replaced if it exists): `action` (B, chunk, A) un-normalized, and `gates`
    /// (B, N) for MAQ policies
    #[arg(long)]
    out: PathBuf,
}

pub fn run(args: InferArgs, cli: &Invocation) -> anyhow::Result<()> {
    // A result file, written again by each run: replaced, but only where it is one (never a dataset's file).
    crate::args::check_output_file(&args.out, "safetensors", true).context("--out")?;
    let (policy, _) = cli.registry.load(&args.checkpoint, &args.runtime.runtime()?, &cli.options)?;
    // Read on the host; the policy moves its inputs to its device.
    let observation = maq::io::load_safetensors(&args.observation, &Device::Cpu)?;
    let mut batch = Batch { tensors: observation.into_iter().collect(), instructions: Vec::new() };
    let context = || format!("observation {}", args.observation.display());
    if policy.spec().reads_language() {
        let b = batch.batch_size().with_context(context)?;
        batch.instructions = match args.instruction.len() {
            0 => bail!("this is a language-conditioned policy: pass its task with --instruction TEXT"),
            1 => vec![args.instruction[0].clone(); b],
            n if n == b => args.instruction.clone(),
            n => bail!("{n} --instruction values for a batch of {b}: give one for all samples or one per sample"),
        };
    } else if !args.instruction.is_empty() {
        bail!("--instruction is for language-conditioned policies; {} is not one", args.checkpoint.display());
    }
    let prediction = policy.predict(&batch).with_context(context)?;
    let mut out: HashMap<String, Tensor> = HashMap::new();
    let dims = prediction.actions.dims().to_vec();
    out.insert("action".into(), prediction.actions.contiguous()?);
    if let Some(routing) = prediction.routing {
        out.insert("gates".into(), routing.gates.contiguous()?);
    }
    maq::io::save_safetensors(&out, &args.out)?;
    eprintln!(
        "wrote {} ({} × {} × {} actions{})",
        args.out.display(),
        dims[0],
        dims[1],
        dims[2],
        if out.contains_key("gates") { ", gates" } else { "" }
    );
    Ok(())
}
