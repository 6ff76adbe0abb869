//! `maq infer`: observations (safetensors) → un-normalized action chunks (and MAQ gates) (safetensors).

use std::collections::HashMap;
use std::path::PathBuf;

use anyhow::{bail, Context};
use candle_core::{Device, Tensor};
use clap::Args;
use maq::Batch;

use crate::backbones;

#[derive(Args)]
pub struct InferArgs {
    /// Policy directory: a LeRobot ACT policy (config.json + model.safetensors + processors), an OpenVLA-OFT
    /// checkpoint in its Hugging Face layout, or a maq checkpoint
    #[arg(long)]
    checkpoint: PathBuf,
    /// Task instruction for language-conditioned policies (OpenVLA-OFT): once for the whole batch, or once
    /// per sample in batch order
    #[arg(long, value_name = "TEXT")]
    instruction: Vec<String>,
    #[command(flatten)]
    oft: backbones::OftCheckpointArgs,
    #[command(flatten)]
    runtime: backbones::DeviceArgs,
    /// Observation batch keyed by feature name: observation.state (B, S), observation.images.<cam>
    /// (B, 3, H, W) in [0, 1], observation.environment_state (B, E)
    #[arg(long)]
    observation: PathBuf,
    /// Output file: `action` (B, chunk, A) un-normalized, and `gates` (B, N) for MAQ policies
    #[arg(long)]
    out: PathBuf,
}

pub fn run(args: InferArgs) -> anyhow::Result<()> {
    let policy = backbones::load_any_policy(&args.checkpoint, &args.oft, &args.runtime)?;
    // Read on the host; the policy moves its inputs to its device.
    let observation = maq::io::load_safetensors(&args.observation, &Device::Cpu)?;
    let mut batch = Batch::new();
    for (k, v) in observation {
        batch = batch.with(k, v);
    }
    let context = || format!("observation {}", args.observation.display());
    let language_conditioned = matches!(policy, backbones::AnyPolicy::Oft(_));
    if language_conditioned {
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
    let (action, routing) = policy.predict_chunk(&batch).with_context(context)?;
    let mut out: HashMap<String, Tensor> = HashMap::new();
    let dims = action.dims().to_vec();
    out.insert("action".into(), action.contiguous()?);
    if let Some(gates) = routing {
        out.insert("gates".into(), gates.contiguous()?);
    }
    maq::io::save_safetensors(&out, &args.out)?;
    eprintln!("wrote {} ({} × {} × {} actions{})", args.out.display(), dims[0], dims[1], dims[2], if out.contains_key("gates") { ", gates" } else { "" });
    Ok(())
}
