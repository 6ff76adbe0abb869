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
    /// Policy directory: a LeRobot ACT policy (config.json + model.safetensors + processors) or a maq checkpoint
    #[arg(long)]
    checkpoint: PathBuf,
    /// Observation batch keyed by feature name: observation.state (B, S), observation.images.<cam>
    /// (B, 3, H, W) in [0, 1], observation.environment_state (B, E)
    #[arg(long)]
    observation: PathBuf,
    /// Output file: `action` (B, chunk, A) un-normalized, and `gates` (B, N) for MAQ policies
    #[arg(long)]
    out: PathBuf,
    /// Task instruction for language-conditioned policies (OpenVLA-OFT): once for the whole batch, or once
    /// per sample in order
    #[arg(long = "instruction", value_name = "TEXT")]
    instructions: Vec<String>,
}

pub fn run(args: InferArgs) -> anyhow::Result<()> {
    let device = Device::Cpu;
    let observation = maq::io::load_safetensors(&args.observation, &device)?;
    let mut batch = Batch::new();
    for (k, v) in observation {
        batch = batch.with(k, v);
    }
    let context = || format!("observation {}", args.observation.display());
    let (action, routing) = match backbones::policy_type(&args.checkpoint)?.0.as_str() {
        "openvla-oft" => {
            let policy = backbones::load_oft_policy(&args.checkpoint, &device)?;
            let b = batch.batch_size().with_context(context)?;
            batch.instructions = match args.instructions.len() {
                0 => bail!("this is a language-conditioned policy: pass its task with --instruction TEXT"),
                1 => vec![args.instructions[0].clone(); b],
                n if n == b => args.instructions.clone(),
                n => bail!("{n} --instruction values for a batch of {b}: give one for all samples or one per sample"),
            };
            let batch = maq_openvla_oft::prepare_cameras(policy.config(), batch).with_context(context)?;
            policy.predict(&batch).with_context(context)?
        }
        _ => {
            if !args.instructions.is_empty() {
                bail!("--instruction is for language-conditioned policies; {} is not one", args.checkpoint.display());
            }
            backbones::load_policy(&args.checkpoint, &device)?.predict_chunk(&batch).with_context(context)?
        }
    };
    let mut out: HashMap<String, Tensor> = HashMap::new();
    let dims = action.dims().to_vec();
    out.insert("action".into(), action.contiguous()?);
    if let Some(r) = routing {
        out.insert("gates".into(), r.gates.contiguous()?);
    }
    maq::io::save_safetensors(&out, &args.out)?;
    eprintln!("wrote {} ({} × {} × {} actions{})", args.out.display(), dims[0], dims[1], dims[2], if out.contains_key("gates") { ", gates" } else { "" });
    Ok(())
}
