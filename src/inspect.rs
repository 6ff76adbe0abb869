//! `maq inspect`: look inside what a run recorded. `maq inspect routing` draws a routing trace as PNG plots;
//! `maq inspect metrics` draws training curves (training and validation L1) from runs' metrics.csv.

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
    /// Plot training curves: the training L1 (smoothed) and the validation L1 of one or several runs
    #[command(long_about = "Plot the training curves of one or several runs (each a `maq train --out` directory's metrics.csv) \
        on one log-scale PNG, --out/loss_curves.png: the training L1 as a trailing mean over --window steps, thin, and the \
        validation L1 (`maq train --val-dataset`), thick with markers, one colour per run. Prints per run its steps, the \
        final training L1, the best and final validation L1 and the step from which the validation L1 is flat (the first \
        validation within --flat-tolerance of the run's best).")]
    Metrics(MetricsArgs),
}

#[derive(Args)]
pub struct MetricsArgs {
    /// A run's metrics.csv (or its `maq train --out` directory); repeat it to overlay runs
    #[arg(long, required = true)]
    metrics: Vec<PathBuf>,
    /// Legend label of each run, in --metrics order [default: each run directory's name]
    #[arg(long)]
    label: Vec<String>,
    /// Folder to write loss_curves.png into (created if missing)
    #[arg(long)]
    out: PathBuf,
    /// Smooth the training curve over this many steps (trailing mean)
    #[arg(long, default_value_t = 100, value_parser = clap::value_parser!(u64).range(1..))]
    window: u64,
    /// The validation L1 is flat from the first validation within this fraction of the best
    #[arg(long, default_value_t = 0.05)]
    flat_tolerance: f64,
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
        InspectCommand::Metrics(args) => metrics(args),
    }
}

fn metrics(args: MetricsArgs) -> anyhow::Result<()> {
    if !args.label.is_empty() && args.label.len() != args.metrics.len() {
        anyhow::bail!("{} --label for {} --metrics: give one label per run, or none", args.label.len(), args.metrics.len());
    }
    if args.flat_tolerance.is_nan() || args.flat_tolerance < 0.0 {
        anyhow::bail!("--flat-tolerance must be a non-negative fraction, got {}", args.flat_tolerance);
    }
    crate::args::check_output_dir(&args.out).context("--out")?;
    let mut curves = Vec::new();
    for (i, path) in args.metrics.iter().enumerate() {
        let csv = if path.is_dir() { path.join("metrics.csv") } else { path.clone() };
        // A run's metrics.csv is labelled by its run directory; a file of another name, by its own stem.
        let labelled = match csv.file_name().is_some_and(|n| n == "metrics.csv") {
            true => csv.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new(".")).canonicalize().ok(),
            false => Some(csv.with_extension("")),
        };
        let default_label =
            labelled.and_then(|p| p.file_name().map(|n| n.to_string_lossy().into_owned())).unwrap_or_else(|| csv.display().to_string());
        let label = args.label.get(i).cloned().unwrap_or(default_label);
        curves.push(maq_eval::TrainingCurve::read_csv(&csv, &label)?);
    }
    std::fs::create_dir_all(&args.out).with_context(|| format!("cannot create {}", args.out.display()))?;
    let png = args.out.join("loss_curves.png");
    let window = args.window as usize;
    maq_eval::plot_training_curves(&curves, window, &png)?;
    println!("{}", png.display());
    for c in &curves {
        let s = c.summary(window, args.flat_tolerance);
        let val = match (s.best_val, s.final_val, s.flat_step) {
            (Some((bs, bv)), Some((fs, fv)), Some(flat)) => {
                format!(
                    "; validation L1 best {bv:.4} at step {bs}, final {fv:.4} at step {fs}, flat (within {:.0} % of best) from step {flat}",
                    100.0 * args.flat_tolerance
                )
            }
            _ => "; no validation L1 (train with --val-dataset)".to_string(),
        };
        eprintln!(
            "{}: {} steps, training {} {:.4} (mean of the last {}){val}",
            c.label,
            s.steps,
            c.train_column,
            s.final_train,
            window.min(c.train.len())
        );
    }
    Ok(())
}

fn routing(args: RoutingArgs) -> anyhow::Result<()> {
    crate::args::check_output_dir(&args.out).context("--out")?;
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
