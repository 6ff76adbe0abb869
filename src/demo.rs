//! `maq demo`: the whole job on the built-in default, with nothing downloaded — generate expert demos,
//! train ACT and MAQ-ACT with the same budget, evaluate both with temporal ensembling, and write a report
//! with the routing plots.

use std::fmt::Write as _;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use anyhow::Context;
use clap::Args;
use maq::{Backbone, ModelRequest, QueryChoice, QueryKind, Runtime};
use maq_data::EpisodeDataset;
use maq_eval::demos::DemoConfig;
use maq_eval::sim::Task;
use maq_eval::Execution;

use crate::args::at_least_one;
use crate::data::{parse_image_size, ImageSize};
use crate::eval::{evaluate, table, write_outputs, EvalReport, EvalSettings};
use crate::train::{train, RecipeOverrides, TrainJob};
use crate::Invocation;

#[derive(Args)]
pub struct DemoArgs {
    /// Backbone to compare its own queries with MAQ on [default: the first registered, act]
    #[arg(long)]
    backbone: Option<String>,
    /// The backbone's geometry [default: its preset for the built-in simulator, e.g. act's `sim`]
    #[arg(long)]
    preset: Option<String>,
    /// Output directory: demos.mcap, one directory per policy (checkpoints, metrics, eval), plots/, report.md
    /// (a rerun replaces what an earlier demo wrote there)
    #[arg(long, default_value = "runs/demo")]
    out: PathBuf,
    /// A short version (fewer demos, steps and evaluation episodes) to try the pipeline out; its success
    /// rates mean little
    #[arg(long)]
    quick: bool,
    /// Tasks: builtin:transfer-cube, builtin:insertion or builtin:all (one policy learns all of them)
    #[arg(long, default_value = "builtin:all")]
    env: String,
    /// Expert demonstrations per task [default: 200, --quick 20]
    #[arg(long, value_parser = crate::args::episodes_per_task)]
    episodes: Option<usize>,
    /// Training steps of each policy [default: 6000, --quick 400]
    #[arg(long, value_parser = at_least_one)]
    steps: Option<usize>,
    /// Samples per training batch
    #[arg(long, default_value_t = 32, value_parser = at_least_one)]
    batch_size: usize,
    /// Number of mixed queries N of the MAQ policy [default: the paper's value for the backbone]
    #[arg(long, value_parser = at_least_one)]
    num_queries: Option<usize>,
    /// Evaluation episodes per task and policy [default: 50, --quick 10]
    #[arg(long, value_parser = at_least_one)]
    eval_episodes: Option<usize>,
    /// Seed of the demos, the training runs and the evaluation
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Also feed the policies the top camera at HxW (e.g. 64x80); much slower on a CPU (backbones that read
    /// only images, e.g. openvla-oft, need it)
    #[arg(long, value_parser = parse_image_size)]
    camera: Option<ImageSize>,
}

struct PolicyRun {
    name: String,
    describe: String,
    train_seconds: f64,
    final_loss: Option<f64>,
    trainer: maq::trainer::TrainerConfig,
    report: EvalReport,
}

/// The 1-minute load average (Linux), so that timings can be read against what else the machine ran.
fn load_average() -> Option<f64> {
    std::fs::read_to_string("/proc/loadavg").ok()?.split_whitespace().next()?.parse().ok()
}

/// The two policies the demo compares: the backbone's own queries, and MAQ.
fn variants(backbone: &dyn Backbone, num_queries: Option<usize>) -> [(String, QueryChoice); 2] {
    let own = QueryChoice { kind: Some(backbone.queries().default), ..Default::default() };
    let maq = QueryChoice { kind: Some(QueryKind::Maq), num_queries, router: None };
    [(backbone.name().to_string(), own), (format!("maq-{}", backbone.name()), maq)]
}

pub fn run(args: DemoArgs, cli: &Invocation) -> anyhow::Result<()> {
    let started = Instant::now();
    let load_at_start = load_average();
    let backbone = match &args.backbone {
        Some(name) => cli.registry.get(name)?,
        None => cli.registry.first(),
    };
    cli.registry.check_options(backbone, &cli.options)?;
    let preset = args.preset.clone().unwrap_or_else(|| backbone.sim_preset().to_string());
    // Before the demonstrations are generated (minutes): what would only fail later.
    crate::args::check_output_dir(&args.out).context("--out")?;
    maq::preset_name(backbone, Some(&preset)).with_context(|| format!("--preset {preset}"))?;
    let tasks = Task::parse_env(&args.env).map_err(anyhow::Error::msg)?;
    let episodes = args.episodes.unwrap_or(if args.quick { 20 } else { 200 });
    let steps = args.steps.unwrap_or(if args.quick { 400 } else { 6000 });
    let eval_episodes = args.eval_episodes.unwrap_or(if args.quick { 10 } else { 50 });
    let image_size = args.camera.and_then(|c| c.0);
    std::fs::create_dir_all(&args.out).with_context(|| format!("cannot create {}", args.out.display()))?;

    eprintln!("1/4 expert demonstrations ({episodes} per task: {})", tasks.iter().map(|t| t.name()).collect::<Vec<_>>().join(", "));
    let t0 = Instant::now();
    let demo_cfg = DemoConfig { tasks: tasks.clone(), episodes_per_task: episodes, seed: args.seed, image_size };
    let dataset = crate::data::generate(&demo_cfg, &args.out.join("demos.mcap"), true)?;
    let demo_seconds = t0.elapsed().as_secs_f64();
    let frames = crate::data::total_frames(dataset.as_ref())?;

    let settings = EvalSettings {
        tasks: tasks.iter().map(|t| t.name().to_string()).collect(),
        episodes: eval_episodes,
        seeds: vec![args.seed],
        execution: Execution::TemporalEnsemble(0.01),
        stage_episodes: if args.quick { 2 } else { 10 },
        parallel: 50,
    };
    let mut runs = Vec::new();
    for (i, (name, queries)) in variants(backbone, args.num_queries).into_iter().enumerate() {
        eprintln!("{}/4 train {name} ({steps} steps, batch {})", i + 2, args.batch_size);
        let job = TrainJob {
            backbone,
            model: ModelRequest { config: None, preset: Some(&preset), queries, chunk_size: None, options: &cli.options },
            dataset: dataset.clone() as Arc<dyn EpisodeDataset>,
            dataset_name: args.out.join("demos.mcap").display().to_string(),
            init: None,
            lora: None,
            runtime: Runtime::cpu(),
            steps: Some(steps),
            batch_size: args.batch_size,
            grad_accum: 1,
            seed: args.seed,
            checkpoint_every: steps,
            resume: false,
            overrides: RecipeOverrides::default(),
            out: args.out.join(&name),
            validation: None,
            imagenet_image_stats: true,
            rank: None,
        };
        if maq::trainer::holds_run(&job.out) {
            // The demo owns its output directory: a rerun replaces its own earlier runs.
            std::fs::remove_dir_all(&job.out).with_context(|| format!("cannot replace the earlier demo run {}", job.out.display()))?;
        }
        let trained = train(&job, &name)?;
        eprintln!("    evaluate {name} ({eval_episodes} episodes per task, {})", settings.execution);
        let report = evaluate(trained.policy.as_ref(), &trained.checkpoint, &settings, &name)?;
        write_outputs(&report, &args.out.join(&name).join("eval"))?;
        let describe = trained.policy.describe();
        runs.push(PolicyRun {
            name,
            describe,
            train_seconds: trained.seconds,
            final_loss: trained.last.map(|(_, l)| l),
            trainer: trained.trainer,
            report,
        });
    }

    eprintln!("4/4 report");
    let maq = &runs[1];
    // The labelled expert episodes show the gates against the expert's stages; the rollouts show the
    // policy routing on its own.
    let plots_dir = args.out.join("plots");
    if plots_dir.is_dir() {
        // An earlier demo's plots (of other tasks, say) would otherwise stay beside this one's.
        std::fs::remove_dir_all(&plots_dir).with_context(|| format!("cannot replace the earlier demo's plots {}", plots_dir.display()))?;
    }
    let mut plots = maq_eval::plot_routing(&maq.report.stage_trace, None, &plots_dir.join("expert-episodes"), 1)?;
    plots.extend(maq_eval::plot_routing(&maq.report.rollout_trace, None, &plots_dir.join("rollouts"), 1)?);
    let machine =
        Machine { cores: std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1), load: [load_at_start, load_average()] };
    let setup = Setup { backbone: backbone.name(), preset: &preset, tasks: &tasks, episodes, frames, demo_seconds };
    let report = render_report(&args, &setup, &runs, &plots, &machine, started.elapsed().as_secs_f64());
    let path = args.out.join("report.md");
    maq::io::write_atomic(&path, report.as_bytes())?;
    print!("{}", summary_table(&runs));
    println!("report: {} ({:.0} s in all)", path.display(), started.elapsed().as_secs_f64());
    Ok(())
}

/// Success per policy and task, one row each.
fn summary_table(runs: &[PolicyRun]) -> String {
    let mut out =
        String::from("| policy | task | success % (95% CI) | mean max reward | stage NMI | stage purity |\n|---|---|---|---|---|---|\n");
    for run in runs {
        for t in &run.report.tasks {
            let (nmi, purity) =
                t.stage_agreement.map(|a| (format!("{:.3}", a.nmi), format!("{:.3}", a.purity))).unwrap_or(("–".into(), "–".into()));
            let _ = writeln!(
                out,
                "| {} | {} | {:.1} ({:.1}–{:.1}) | {:.2} | {nmi} | {purity} |",
                run.name,
                t.task,
                100.0 * t.success_rate,
                100.0 * t.success_interval.0,
                100.0 * t.success_interval.1,
                t.mean_max_reward
            );
        }
    }
    out
}

struct Machine {
    cores: usize,
    /// Load average at the start and the end.
    load: [Option<f64>; 2],
}

/// What the demo trained on.
struct Setup<'a> {
    backbone: &'a str,
    preset: &'a str,
    tasks: &'a [Task],
    episodes: usize,
    frames: usize,
    demo_seconds: f64,
}

fn render_report(args: &DemoArgs, setup: &Setup, runs: &[PolicyRun], plots: &[PathBuf], machine: &Machine, total_seconds: f64) -> String {
    let mut r = String::new();
    let _ = writeln!(r, "# maq demo: {} vs maq-{} in the built-in simulator\n", setup.backbone, setup.backbone);
    let _ = writeln!(
        r,
        "`maq demo{}` (maq {}), {:.0} s in all.\n",
        if args.quick { " --quick" } else { "" },
        env!("CARGO_PKG_VERSION"),
        total_seconds
    );
    let _ = writeln!(r, "## Success\n\n{}", summary_table(runs));
    let _ = writeln!(r, "Success = reward 4 reached during the episode; 95% Wilson intervals over the evaluation episodes. Stage NMI / purity: how well the MAQ policy's dominant query tracks the expert's stage on held-out expert episodes (0 = unrelated, 1 = one query per stage). The router reads the observation, which changes with the stage, so an untrained router already scores well above 0 (`maq demo --steps 1`): compare policies and training lengths, not against 0.\n");
    for run in runs {
        let _ = writeln!(r, "### {}\n\n{}", run.name, table(&run.report));
        if let Some(a) = run.report.stage_agreement_all_tasks {
            let _ = writeln!(r, "All tasks pooled: NMI {:.3}, purity {:.3} over {} labelled steps.\n", a.nmi, a.purity, a.steps);
        }
    }
    let _ = writeln!(r, "## Settings\n");
    let tasks: Vec<&str> = setup.tasks.iter().map(|t| t.name()).collect();
    let _ = writeln!(
        r,
        "- Demonstrations: {} successful scripted-expert episodes per task ({}), {} frames at 50 fps, seed {}.",
        setup.episodes,
        tasks.join(", "),
        setup.frames,
        args.seed
    );
    let inputs = if args.camera.and_then(|c| c.0).is_some() {
        "arm state (8), object state (8) and the top camera"
    } else {
        "arm state (8) and object state (8: object positions and the task one-hot)"
    };
    let _ = writeln!(r, "- Inputs: {inputs}; actions: the arms' 8 position/gripper targets.");
    for run in runs {
        let t = &run.trainer;
        let groups: Vec<String> = t.group_lr.iter().map(|(g, lr)| format!("{g} {lr}")).collect();
        let groups = if groups.is_empty() { String::new() } else { format!(" ({})", groups.join(", ")) };
        let clip = t.grad_clip_norm.map(|c| format!(", gradient clip {c}")).unwrap_or_default();
        let _ = writeln!(r, "- {} (preset `{}`): {}.", run.name, setup.preset, run.describe);
        let _ = writeln!(
            r,
            "  Training: {} steps, batch {}, AdamW lr {}{groups}, weight decay {}{clip}, {:?} schedule, seed {}.",
            t.steps, args.batch_size, t.lr, t.weight_decay, t.lr_schedule, t.seed
        );
    }
    if let Some(run) = runs.first() {
        let s = &run.report.settings;
        let _ = writeln!(r, "- Evaluation: {} episodes per task from seeded initial states disjoint from the demos', {}, {} held-out expert episodes per task for the stage agreement.", s.episodes, s.execution, s.stage_episodes);
    }
    let load = |l: Option<f64>| l.map(|v| format!("{v:.1}")).unwrap_or_else(|| "unknown".into());
    let _ = writeln!(
        r,
        "\n## Timings\n\n{} cores; load average {} at the start, {} at the end (other work on the machine slows every step).\n\n| step | seconds |\n|---|---|\n| demonstrations | {:.1} |",
        machine.cores,
        load(machine.load[0]),
        load(machine.load[1]),
        setup.demo_seconds
    );
    for run in runs {
        let loss = run.final_loss.map(|l| format!(" (final loss {l:.4})")).unwrap_or_default();
        let _ =
            writeln!(r, "| train {}{loss} | {:.1} |\n| evaluate {} | {:.1} |", run.name, run.train_seconds, run.name, run.report.seconds);
    }
    if !plots.is_empty() {
        let _ = writeln!(r, "\n## Routing (maq-{})\n\nOn held-out expert episodes (background bands: the expert's stage), then in the policy's own rollouts.\n", setup.backbone);
        for p in plots {
            let relative = p.strip_prefix(&args.out).unwrap_or(p);
            let _ = writeln!(r, "![{}]({})\n", relative.display(), relative.display());
        }
    }
    r
}
