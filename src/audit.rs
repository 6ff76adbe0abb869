//! `maq audit`: build a backbone on a shape-recording var builder (nothing allocated) and report its
//! parameters by component, with the query provider and its router broken out.

use std::path::PathBuf;

use anyhow::bail;
use clap::Args;
use maq::{Audit, FinetuneMemory, ModelRequest};

use crate::args::{at_least_one, QueryArgs};
use crate::Invocation;

#[derive(Args)]
pub struct AuditArgs {
    /// Backbone to audit
    #[arg(long)]
    backbone: String,
    /// Backbone config file (JSON) or checkpoint directory (a `maq train` output directory: its newest
    /// checkpoint; openvla-oft: also the Hugging Face layout, with --preset for what its files do not store)
    /// instead of a preset's geometry
    #[arg(long, visible_alias = "checkpoint")]
    config: Option<PathBuf>,
    /// Named geometry of the backbone [default: its first] (the command lists each backbone's in --help)
    #[arg(long)]
    preset: Option<String>,
    #[command(flatten)]
    queries: QueryArgs,
    /// Print one JSON object instead of a table
    #[arg(long)]
    json: bool,
    /// Also project the memory of LoRA fine-tuning (bf16 base weights; f32 LoRA and the modules trained in
    /// full with their gradients and AdamW state; activations not included), for backbones with LoRA targets
    #[arg(long)]
    memory: bool,
    /// LoRA rank for --memory
    #[arg(long, default_value_t = 32, value_parser = at_least_one)]
    lora_rank: usize,
}

pub fn run(args: AuditArgs, cli: &Invocation) -> anyhow::Result<()> {
    let backbone = cli.registry.get(&args.backbone)?;
    cli.registry.check_options(backbone, &cli.options)?;
    // A `maq train` output directory is audited as its newest checkpoint, as eval, infer and serve read it.
    let config = args.config.as_deref().map(crate::registry::policy_dir).transpose()?;
    if let Some(dir) = config.as_deref().filter(|c| c.is_dir()) {
        cli.registry.check_checkpoint_of(backbone, dir, "--config")?;
    }
    let request = ModelRequest {
        config: config.as_deref(),
        preset: args.preset.as_deref(),
        queries: args.queries.choice(),
        chunk_size: None,
        options: &cli.options,
    };
    let audit = backbone.audit(&request)?;
    let memory = match args.memory {
        true if backbone.lora_targets().is_none() => {
            let with_lora: Vec<&str> = cli.registry.iter().filter(|b| b.lora_targets().is_some()).map(|b| b.name()).collect();
            bail!(
                "--memory projects LoRA fine-tuning, which {} does not offer (backbones with LoRA targets: {})",
                backbone.name(),
                with_lora.join(", ")
            )
        }
        true => Some(backbone.finetune_memory(&request, args.lora_rank, maq::ComputeDtype::Bf16)?),
        false => None,
    };
    if args.json {
        let mut value = serde_json::to_value(&audit)?;
        if let Some(m) = &memory {
            value["finetune_memory"] = serde_json::to_value(m)?;
        }
        println!("{}", serde_json::to_string_pretty(&value)?);
    } else {
        print!("{}", table(&audit));
        if let Some(m) = &memory {
            print!("{}", memory_table(m, args.lora_rank));
        }
    }
    Ok(())
}

fn memory_table(m: &FinetuneMemory, rank: usize) -> String {
    let gib = |b: usize| format!("{:.2} GiB", b as f64 / (1u64 << 30) as f64);
    let trainable = m.lora_params + m.trained_in_full_params;
    let rows = [
        (format!("base weights ({}, frozen)", m.base_dtype), thousands(m.base_params), gib(m.base_bytes)),
        (format!("LoRA r={rank} + modules trained in full (f32)"), thousands(trainable), gib(m.trainable_weight_bytes)),
        ("their gradients (f32)".into(), thousands(trainable), gib(m.gradient_bytes)),
        ("AdamW moments (2 × f32)".into(), thousands(2 * trainable), gib(m.optimizer_bytes)),
    ];
    let mut out = "
projected LoRA fine-tuning memory (activations not included)
"
    .to_string();
    for (name, n, b) in rows {
        out += &format!(
            "  {name:<44} {n:>15}  {b:>10}
"
        );
    }
    out += &format!(
        "  {:<44} {:>15}  {:>10}
",
        "total",
        "",
        gib(m.total_bytes)
    );
    out
}

/// `12345678` → `12,345,678`.
fn thousands(n: usize) -> String {
    let s = n.to_string();
    let mut out = String::new();
    for (i, c) in s.chars().enumerate() {
        if i > 0 && (s.len() - i).is_multiple_of(3) {
            out.push(',');
        }
        out.push(c);
    }
    out
}

fn table(a: &Audit) -> String {
    let mut rows: Vec<(String, String, String)> =
        a.components.iter().map(|c| (c.name.clone(), thousands(c.params), if c.trainable { "yes" } else { "no" }.to_string())).collect();
    rows.push(("total".into(), thousands(a.total_params), thousands(a.trainable_params)));
    let w0 = rows.iter().map(|r| r.0.len()).max().unwrap_or(0).max("component".len());
    let w1 = rows.iter().map(|r| r.1.len()).max().unwrap_or(0).max("parameters".len());
    let mut out = format!("{} backbone, {} queries\n\n", a.backbone, a.queries);
    out += &format!("{:<w0$}  {:>w1$}  trainable\n", "component", "parameters");
    out += &format!("{}  {}  ---------\n", "-".repeat(w0), "-".repeat(w1));
    for (i, (name, params, trainable)) in rows.iter().enumerate() {
        if i + 1 == rows.len() {
            out += &format!("{}  {}  ---------\n", "-".repeat(w0), "-".repeat(w1));
        }
        out += &format!("{name:<w0$}  {params:>w1$}  {trainable}\n");
    }
    out += &format!(
        "\nquery provider: {} parameters (router {}); the backbone's default provider: {}\noverhead: {:+.4}% of the total\n",
        thousands(a.query_params),
        thousands(a.router_params),
        thousands(a.default_query_params),
        a.overhead_percent
    );
    out
}

#[cfg(test)]
mod tests {
    use super::thousands;

    #[test]
    fn thousands_separators() {
        assert_eq!(thousands(0), "0");
        assert_eq!(thousands(999), "999");
        assert_eq!(thousands(1000), "1,000");
        assert_eq!(thousands(51_620_000), "51,620,000");
    }
}
