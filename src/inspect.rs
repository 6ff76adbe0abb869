//! `maq inspect`: look inside what a run recorded. `maq inspect routing` draws a routing trace as PNG plots.

use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::{Args, Subcommand};
use maq_eval::RoutingTrace;

#[derive(Args)]
pub struct InspectArgs {
    #[command(subcommand)]
    command: InspectCommand,
}

#[derive(Subcommand)]
enum InspectCommand {
    /// Plot a routing trace: the mean gate per task/stage and query, and gates over time per episode
    #[command(long_about = "Plot a routing trace (the gates of every chunk an evaluation recorded, as CSV or JSON) as PNG files \
        in --out: query_usage.png, a heat map of the mean gate per task and query (and per stage and query when \
        the rows carry the expert's stage labels), and gates_<task>_ep<episode>.png, the gates of each query over \
        the steps of an episode with the stages as coloured bands, for the first --episodes episodes of each task. \
        Prints the paths written and, for labelled traces, how well the dominant query tracks the stage.")]
    Routing(RoutingArgs),
}

#[derive(Args)]
pub struct RoutingArgs {
    /// Routing trace: .csv (episode,step,task,stage,gate_0,…) or .json
    #[arg(long)]
    trace: PathBuf,
    /// Folder to write the PNG files into (created if missing)
    #[arg(long)]
    out: PathBuf,
    /// Query names for the legends, one per line, in query order (default q0, q1, …)
    #[arg(long)]
    names: Option<PathBuf>,
    /// Gates-over-time plots per task: its first K episodes (0: the heat map only)
    #[arg(long, value_name = "K", default_value_t = 1)]
    episodes: usize,
}

fn read_trace(path: &Path) -> anyhow::Result<RoutingTrace> {
    let trace = match path.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase).as_deref() {
        Some("csv") => RoutingTrace::read_csv(path)?,
        Some("json") => RoutingTrace::read_json(path)?,
        _ => anyhow::bail!("{}: a routing trace is a .csv or .json file", path.display()),
    };
    Ok(trace)
}

/// One name per line; blank lines (a trailing newline, a gap) are not names.
fn read_names(path: &Path) -> anyhow::Result<Vec<String>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read query names from {}", path.display()))?;
    Ok(text.lines().map(str::trim).filter(|l| !l.is_empty()).map(str::to_string).collect())
}

pub fn run(args: InspectArgs) -> anyhow::Result<()> {
    match args.command {
        InspectCommand::Routing(args) => routing(args),
    }
}

fn routing(args: RoutingArgs) -> anyhow::Result<()> {
    let trace = read_trace(&args.trace)?;
    let names = args.names.as_deref().map(read_names).transpose()?;
    let paths = maq_eval::plot_routing(&trace, names.as_deref(), &args.out, args.episodes)
        .with_context(|| format!("cannot plot the routing trace {}", args.trace.display()))?;
    for path in &paths {
        println!("{}", path.display());
    }
    for task in maq_eval::query_usage(&trace)?.by_task {
        if let Some(a) = trace.stage_agreement(|r| r.task == task.label) {
            eprintln!("{}: dominant query vs stage over {} chunks: NMI {:.3}, purity {:.3}", task.label, a.steps, a.nmi, a.purity);
        }
    }
    Ok(())
}
