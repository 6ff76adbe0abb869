//! `maq`, the command, as a library: train, fine-tune, evaluate, serve, infer, inspect and audit
//! action-chunking robot policies whose action queries are pluggable (fixed, placeholder, or a Mixture of
//! Action Queries), for whichever backbones the caller registers.
//!
//! ```ignore
//! fn main() -> std::process::ExitCode {
//!     maq_cli::main(&[&maq_act::Act, &my_backbone::MyBackbone])
//! }
//! ```
//!
//! Every subcommand is written once over [`maq::Backbone`] and `Box<dyn maq::Policy>`; each lives in its
//! own module and stays thin: parse, wire, report. Nothing here names a backbone: the `maq` binary's
//! main.rs is the registry of the built-in ones.

mod args;
mod audit;
mod data;
mod demo;
mod eval;
mod infer;
mod inspect;
mod launch;
mod process;
mod progress;
mod registry;
mod serve;
mod train;

use std::ffi::OsString;
use std::process::ExitCode;

use clap::{Arg, ArgAction, ArgMatches, CommandFactory, FromArgMatches, Parser, Subcommand};
use maq::{Backbone, BackboneOptions, OptionKind};

pub use registry::Registry;

/// The process settings the `maq` binary runs with (mimalloc never purging, one element-wise thread
/// pool), for benchmarks that should time what the command runs; [`main`] makes them itself.
pub fn configure_process() {
    process::configure();
}

#[derive(Parser)]
#[command(name = "maq", version, about, long_about = None, propagate_version = true)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Train a policy of any registered backbone from demonstrations
    #[command(long_about = "Train a policy of any registered backbone (default: ACT) on an episode file, from scratch or from \
        --checkpoint (fine-tuning), every weight or with --lora: AdamW with the backbone's parameter groups and \
        reference recipe (the flags override it), gradient clipping and accumulation, the backbone's losses plus \
        load balancing for MAQ, the router temperature annealed over the run, a metrics CSV, atomic checkpoints in \
        the backbone's layout (ACT: LeRobot's, which LeRobot loads as is), --resume to the same result as an \
        uninterrupted run, and --world-size N for data parallelism (one process per GPU through NCCL, or CPU \
        processes).")]
    Train(train::TrainArgs),
    /// Fine-tune a policy with LoRA on a frozen base (`maq train --lora`), e.g. OpenVLA-OFT
    #[command(
        long_about = "Fine-tune a backbone that declares LoRA targets (OpenVLA-OFT: every linear layer of the vision \
        towers, projector and LLM) while its base weights stay frozen; the modules the backbone trains in full \
        (OpenVLA-OFT: the proprio projector, the L1 head, FiLM) and the action queries (placeholders, or a Mixture \
        of Action Queries with --queries maq) train with them. `maq finetune --backbone NAME --lora` is `maq train \
        --backbone NAME --lora` (both flags required, so that the command says what it trains): the same trainer, \
        progress, metrics, atomic checkpoints (with a PEFT-format lora_adapter/), --resume and --world-size; --merge \
        also writes the base with LoRA folded in as safetensors shards (OpenVLA-OFT).",
        after_help = "Example:\n  maq data generate --env builtin:all --episodes 20 --image 64x80 --out demos.mcap\n  \
        maq finetune --backbone openvla-oft --lora --preset tiny --dataset demos.mcap --out runs/oft --steps 200 --batch-size 4"
    )]
    Finetune(train::TrainArgs),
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
        gates) with a checkpoint of any registered backbone (LeRobot ACT policy directories, OpenVLA-OFT \
        checkpoints in the Hugging Face layout, maq's own), and write them to a safetensors file.")]
    Infer(infer::InferArgs),
    /// Count a backbone's parameters and what its query provider adds
    Audit(audit::AuditArgs),
    /// Generate demos, train a backbone's own queries and MAQ, evaluate both and write a report
    #[command(long_about = "The end-to-end demo, with nothing downloaded: generate scripted-expert demonstrations in \
        the built-in simulator (transfer-cube, insertion), train the backbone (default ACT) with its own query and \
        with a Mixture of Action Queries on the same budget, evaluate both with temporal ensembling and write \
        report.md (success table with intervals, settings, timings) and the routing plots into --out. The README \
        gives the time it took on a 2-core machine.")]
    Demo(demo::DemoArgs),
    /// Inspect, convert and generate datasets
    Data(data::DataArgs),
    /// Inspect what a run recorded: plot routing traces and training curves
    #[command(long_about = "Inspect what a run recorded. `maq inspect routing --trace TRACE --out DIR` draws a routing \
        trace (CSV or JSON) as PNG plots: the mean gate per task/stage and query, and each query's gate over the \
        steps of an episode with the expert's stages as bands, to see which query the policy uses when. \
        `maq inspect metrics --metrics RUN --out DIR` draws the training and validation L1 of one or several runs \
        and says from which step the validation L1 is flat.")]
    Inspect(inspect::InspectArgs),
}

/// The subcommands that build or load policies, which take the backbones' options and `--backbone`.
const POLICY_COMMANDS: [&str; 7] = ["train", "finetune", "eval", "serve", "infer", "audit", "demo"];

/// What every subcommand gets besides its own arguments.
pub(crate) struct Invocation<'a> {
    pub registry: Registry<'a>,
    /// The backbone options given on the command line.
    pub options: BackboneOptions,
}

/// Runs the command for `backbones` (the process's arguments) and exits with its status.
pub fn main(backbones: &[&dyn Backbone]) -> ExitCode {
    process::configure();
    match run(backbones, std::env::args_os()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", error_chain(&e));
            ExitCode::FAILURE
        }
    }
}

/// The error and its causes, each said once: an error that prints its source in its own message (a file's
/// path with the OS error, as `maq::Error::Io` does) would otherwise repeat it in anyhow's `{:#}`.
fn error_chain(e: &anyhow::Error) -> String {
    let mut text = String::new();
    for cause in e.chain() {
        let part = cause.to_string();
        if text.is_empty() {
            text = part;
        } else if !text.contains(&part) {
            text = format!("{text}: {part}");
        }
    }
    text
}

/// Every option's value may start with a minus (`--lr -1`), so that the value's own check names the option
/// at fault, where clap would read `-1` as an unknown flag.
fn negative_numbers_as_values(cmd: clap::Command) -> clap::Command {
    cmd.mut_args(|a| if a.get_action().takes_values() { a.allow_negative_numbers(true) } else { a })
        .mut_subcommands(negative_numbers_as_values)
}

/// Runs the command for `backbones` on `args` (the program name first), as [`main`] does.
pub fn run(backbones: &[&dyn Backbone], args: impl IntoIterator<Item = impl Into<OsString> + Clone>) -> anyhow::Result<()> {
    let registry = Registry::new(backbones)?;
    let matches = command(&registry)?.try_get_matches_from(args).unwrap_or_else(|e| e.exit());
    let options = backbone_options(&registry, &matches);
    let cli = Cli::from_arg_matches(&matches).unwrap_or_else(|e| e.exit());
    match cli.command {
        Command::Serve(_) => process::return_freed_memory(),
        _ => process::exit_quietly_on_closed_stdout(),
    }
    let ctx = Invocation { registry, options };
    match cli.command {
        Command::Train(args) => train::run(args, &ctx, false),
        Command::Finetune(args) => train::run(args, &ctx, true),
        Command::Eval(args) => eval::run(args, &ctx),
        Command::Serve(args) => serve::run(args, &ctx),
        Command::Infer(args) => infer::run(args, &ctx),
        Command::Audit(args) => audit::run(args, &ctx),
        Command::Demo(args) => demo::run(args, &ctx),
        Command::Data(args) => data::run(args),
        Command::Inspect(args) => inspect::run(args),
    }
}

/// The clap command with what the registry contributes: `--backbone`'s names and each backbone option
/// on the subcommands that build or load policies.
fn command(registry: &Registry) -> anyhow::Result<clap::Command> {
    let names = registry.names();
    let listing: Vec<String> = registry.iter().map(|b| listing_entry(b.name(), b.description())).collect();
    let mut cmd = negative_numbers_as_values(Cli::command()).after_help(format!(
        "Backbones:\n{}\n\nStart with `maq audit --backbone {} --queries maq` to see what MAQ adds to a backbone.",
        listing.join("\n"),
        names[0]
    ));
    for sub in POLICY_COMMANDS {
        let helps = registry_helps(registry, sub);
        let own = cmd.find_subcommand(sub).map(|c| c.get_arguments().filter_map(|a| a.get_long()).map(str::to_string).collect::<Vec<_>>());
        if let Some(clash) = registry.options().iter().find(|(o, _)| own.iter().flatten().any(|l| l == o.name)) {
            anyhow::bail!("backbone {} declares the option --{}, which `maq {sub}` already has", clash.1.join(", "), clash.0.name);
        }
        cmd = cmd.mut_subcommand(sub, |mut c| {
            if c.get_arguments().any(|a| a.get_id() == "backbone") {
                c = c.mut_arg("backbone", |a| a.value_parser(clap::builder::PossibleValuesParser::new(names.clone())));
            }
            for (id, help) in &helps {
                if c.get_arguments().any(|a| a.get_id() == *id) {
                    c = c.mut_arg(*id, |a| a.help(help.clone()));
                }
            }
            for (option, owners) in registry.options() {
                c = c.arg(option_arg(&option, &owners));
            }
            c
        });
    }
    Ok(cmd)
}

/// One backbone of `maq --help`'s listing: its name, then its description wrapped to 80 columns under
/// itself (clap would wrap the long line with no indent).
fn listing_entry(name: &str, description: &str) -> String {
    const INDENT: usize = 17;
    let mut lines = vec![format!("  {name:<14}")];
    for word in description.split_whitespace() {
        let line = lines.last_mut().expect("one line at least");
        if line.chars().count() > INDENT && line.chars().count() + 1 + word.chars().count() > 80 {
            lines.push(" ".repeat(INDENT - 1));
        }
        let line = lines.last_mut().expect("one line at least");
        line.push(' ');
        line.push_str(word);
    }
    lines.join("\n")
}

/// Help texts of subcommand `sub` whose defaults are the registered backbones' own, so that `--help` says
/// what each does.
fn registry_helps(registry: &Registry, sub: &str) -> Vec<(&'static str, String)> {
    let per_backbone = |f: &dyn Fn(&dyn Backbone) -> String| -> String {
        registry.iter().map(|b| format!("{}: {}", b.name(), f(b))).collect::<Vec<_>>().join("; ")
    };
    // Where the model comes from a checkpoint (train's --checkpoint and --resume, a checkpoint as --config),
    // it keeps the checkpoint's queries when no query option is given.
    let from_checkpoint = match sub {
        "train" | "finetune" | "audit" => "with the model from a checkpoint and no query option, the checkpoint's; else ",
        _ => "",
    };
    let num_queries = match sub {
        "demo" => "Number of mixed queries N of the MAQ policy",
        _ => "Number of mixed queries N, with --queries maq",
    };
    vec![
        (
            "queries",
            format!(
                "Action queries [default: {from_checkpoint}the backbone's own ({})]",
                per_backbone(&|b| b.queries().default.to_string())
            ),
        ),
        ("num_queries", format!("{num_queries} [default: {}]", per_backbone(&|b| b.queries().num_queries.to_string()))),
        ("router", format!("Router of the mixture, with --queries maq [default: {}]", per_backbone(&|b| b.queries().router.to_string()))),
        (
            "preset",
            format!(
                "Named geometry of the backbone ({}) [default: {}]",
                per_backbone(&|b| b.presets().iter().map(|p| p.name).collect::<Vec<_>>().join(", ")),
                // The demo trains on the built-in simulator, with each backbone's preset sized for it.
                match sub {
                    "demo" => format!("the one for the built-in simulator ({})", per_backbone(&|b| b.sim_preset().to_string())),
                    _ => "the first".to_string(),
                }
            ),
        ),
    ]
}

fn option_arg(option: &maq::BackboneOption, owners: &[&str]) -> Arg {
    let arg =
        Arg::new(option.name).long(option.name).help(format!("[{}] {}", owners.join(", "), option.help)).help_heading("Backbone options");
    match option.kind {
        OptionKind::Flag => arg.action(ArgAction::SetTrue),
        OptionKind::Value { value_name } => arg.value_name(value_name).action(ArgAction::Set),
        OptionKind::Choice { value_name, values } => {
            arg.value_name(value_name).value_parser(clap::builder::PossibleValuesParser::new(values)).action(ArgAction::Set)
        }
    }
}

/// The backbone options given to the subcommand.
fn backbone_options(registry: &Registry, matches: &ArgMatches) -> BackboneOptions {
    let mut options = BackboneOptions::default();
    let Some((_, sub)) = matches.subcommand() else { return options };
    for (option, _) in registry.options() {
        if !sub.try_contains_id(option.name).unwrap_or(false) {
            continue;
        }
        match option.kind {
            OptionKind::Flag => {
                if sub.get_flag(option.name) {
                    options.set(option.name, "true");
                }
            }
            _ => {
                if let Some(v) = sub.get_one::<String>(option.name) {
                    options.set(option.name, v.clone());
                }
            }
        }
    }
    options
}
