//! `maq`: train, fine-tune, evaluate, serve, inspect and audit action-chunking robot policies whose action
//! queries are pluggable (fixed, placeholder, or a Mixture of Action Queries).
//!
//! Each subcommand lives in its own module and stays thin: parse, wire, report. This is the one place that
//! maps a backbone name to its adapter (see `backbones.rs`).

mod process;
mod audit;
mod backbones;
mod data;
mod demo;
mod eval;
mod finetune;
mod infer;
mod inspect;
mod serve;
mod train;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(name = "maq", version, about, long_about = None, propagate_version = true)]
#[command(after_help = "Start with `maq audit --backbone act --queries maq` to see what MAQ adds to a backbone.")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Train a policy (ACT or MAQ-ACT) from demonstrations
    #[command(long_about = "Train ACT or MAQ-ACT on an episode file: AdamW with backbone/other parameter groups, \
        gradient clipping, L1 + KL + load-balancing losses, the router temperature annealed over the run, a metrics \
        CSV, atomic checkpoints in LeRobot's policy layout (fixed-query ones load in LeRobot as is) and --resume to the \
        same result as an uninterrupted run.")]
    Train(train::TrainArgs),
    /// Fine-tune a VLA (OpenVLA-OFT) with LoRA, optionally with a Mixture of Action Queries
    #[command(long_about = "Fine-tune OpenVLA-OFT with LoRA on all linear layers (vision towers, projector, LLM) \
        while the base weights stay frozen; the proprio projector, the L1 action head, FiLM and the action queries \
        (OpenVLA-OFT's zero placeholders, or a Mixture of Action Queries with --queries maq) train in full. L1 loss \
        (+ load balancing for MAQ), AdamW, gradient clipping and accumulation, a progress bar, a metrics CSV, atomic \
        checkpoints with the optimizer state and --resume. Each checkpoint holds a PEFT-format lora_adapter/, the \
        heads, the normalization stats and a config that `maq infer` loads; --merge also writes the base with LoRA \
        folded in as safetensors shards.",
        after_help = "Example:\n  maq data generate --env builtin:all --episodes 20 --image 64x80 --out demos.mcap\n  \
        maq finetune --backbone openvla-oft --lora --preset tiny --dataset demos.mcap --out runs/oft --steps 200 --batch-size 4")]
    Finetune(finetune::FinetuneArgs),
    /// Evaluate a checkpoint in the built-in simulator
    #[command(long_about = "Roll a checkpoint out in the built-in bimanual simulator (transfer-cube, insertion) with \
        temporal ensembling (default, m = 0.01) or open-loop chunks, many episodes in lockstep. Reports per task the \
        success rate with a 95% Wilson interval, the mean max reward with a bootstrap interval and the max-reward \
        distribution; for MAQ policies also the routing of every chunk and, on held-out expert episodes, how well \
        the dominant query tracks the expert's stage (normalized mutual information and purity).")]
    Eval(eval::EvalArgs),
    /// Serve a policy over the openpi websocket protocol
    #[command(long_about = "Serve a checkpoint as an openpi-compatible websocket policy server: a msgpack metadata \
        frame on connect, msgpack observations in (openpi's ALOHA layout or LeRobot feature names), msgpack \
        action chunks out (plus MAQ gates and server timing), errors as a text frame then close 1011, GET /healthz. \
        Raw chunks by default, or server-side open-loop steps or temporal ensembling per connection. Stops \
        cleanly on SIGINT/SIGTERM after answering in-flight requests.")]
    Serve(serve::ServeArgs),
    /// Predict action chunks for a batch of observations
    #[command(long_about = "Read observations from a safetensors file, predict un-normalized action chunks (and MAQ \
        gates) with a LeRobot ACT policy directory, an OpenVLA-OFT checkpoint (Hugging Face layout) or a maq \
        checkpoint, and write them to a safetensors file.")]
    Infer(infer::InferArgs),
    /// Count a backbone's parameters and what its query provider adds
    Audit(audit::AuditArgs),
    /// Generate demos, train ACT and MAQ-ACT, evaluate both and write a report
    #[command(long_about = "The end-to-end demo, with nothing downloaded: generate scripted-expert demonstrations in \
        the built-in simulator (transfer-cube, insertion), train ACT (fixed query) and MAQ-ACT (N = 8) with the same \
        budget, evaluate both with temporal ensembling and write report.md (success table with intervals, settings, \
        timings) and the routing plots into --out. The default took 12.5 minutes on a busy 2-core machine; --quick \
        about 1.5.")]
    Demo(demo::DemoArgs),
    /// Inspect, convert and generate datasets
    Data(data::DataArgs),
    /// Inspect what a run recorded: plot routing traces
    #[command(long_about = "Inspect what a run recorded. `maq inspect routing --trace TRACE --out DIR` draws a routing \
        trace (CSV or JSON) as PNG plots: the mean gate per task/stage and query, and each query's gate over the \
        steps of an episode with the expert's stages as bands, to see which query the policy uses when.")]
    Inspect(inspect::InspectArgs),
}

/// Lets a closed stdout (`maq eval | head`) end the process quietly, as Unix tools do, instead of a panic
/// in `println!`. Not for `maq serve`: there a client hanging up must cost an error on its socket only.
fn exit_quietly_on_closed_stdout() {
    #[cfg(unix)]
    // SAFETY: restoring the default disposition of one signal, before any thread starts.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}

fn main() {
    process::configure();
    let cli = Cli::parse();
    if !matches!(cli.command, Command::Serve(_)) {
        exit_quietly_on_closed_stdout();
    }
    let result = match cli.command {
        Command::Train(args) => train::run(args),
        Command::Finetune(args) => finetune::run(args),
        Command::Eval(args) => eval::run(args),
        Command::Serve(args) => serve::run(args),
        Command::Infer(args) => infer::run(args),
        Command::Audit(args) => audit::run(args),
        Command::Demo(args) => demo::run(args),
        Command::Data(args) => data::run(args),
        Command::Inspect(args) => inspect::run(args),
    };
    if let Err(e) = result {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
