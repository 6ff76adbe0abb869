//! `maq demo`: the whole job on the built-in default, with nothing downloaded — generate expert demos,
//! train ACT and MAQ-ACT with the same budget, evaluate both with temporal ensembling, and write a report
//! with the routing plots.

use std::fmt::Write as _;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use anyhow::Context;
use candle_core::Device;
use clap::Args;
use maq_act::ActConfig;
use maq_data::EpisodeDataset;
use maq_eval::demos::DemoConfig;
use maq_eval::sim::Task;
use maq_eval::Execution;

use crate::data::{parse_image_size, ImageSize};
use crate::eval::{evaluate, table, write_outputs, EvalReport, EvalSettings};
use crate::train::{train_act, ActTraining, TrainQueries};

#[derive(Args)]
pub struct DemoArgs {
    /// Output directory: demos.mcap, act/ and maq-act/ (checkpoints, metrics, eval), plots/, report.md
    #[arg(long, default_value = "runs/demo")]
    out: PathBuf,
    /// A short version (fewer demos, steps and evaluation episodes; about 1.5 minutes) to try the pipeline out;
    /// its success rates mean little
    #[arg(long)]
    quick: bool,
    /// Tasks: builtin:transfer-cube, builtin:insertion or builtin:all (one policy learns all of them)
    #[arg(long, default_value = "builtin:all")]
    env: String,
    /// Expert demonstrations per task [default: 200, --quick 20]
    #[arg(long)]
    episodes: Option<usize>,
    /// Training steps of each policy [default: 6000, --quick 400]
    #[arg(long)]
    steps: Option<usize>,
    #[arg(long, default_value_t = 32)]
    batch_size: usize,
    /// Number of mixed queries N of MAQ-ACT
    #[arg(long, default_value_t = 8)]
    num_queries: usize,
    /// Evaluation episodes per task and policy [default: 50, --quick 10]
    #[arg(long)]
    eval_episodes: Option<usize>,
    /// Seed of the demos, the training runs and the evaluation
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Also feed the policies the top camera at HxW (e.g. 64x80); much slower on a CPU
    #[arg(long, value_parser = parse_image_size)]
    camera: Option<ImageSize>,
}

/// The demo's ACT (configs/act_builtin_sim.json): LeRobot's architecture at a CPU-sized width (64, 4
/// heads, feed-forward 256, 2 encoder layers, 1 decoder layer, 1 VAE encoder layer), chunks of 20 steps
/// (0.4 s), every input standardized (the object state too), and a learning rate suited to a few thousand
/// steps.
pub fn demo_act_config() -> ActConfig {
    serde_json::from_str(include_str!("../configs/act_builtin_sim.json")).expect("configs/act_builtin_sim.json is an ACT config")
}

struct PolicyRun {
    name: &'static str,
    train_seconds: f64,
    final_loss: Option<f64>,
    report: EvalReport,
}

/// The 1-minute load average (Linux), so that timings can be read against what else the machine ran.
fn load_average() -> Option<f64> {
    std::fs::read_to_string("/proc/loadavg").ok()?.split_whitespace().next()?.parse().ok()
}

pub fn run(args: DemoArgs) -> anyhow::Result<()> {
    let started = Instant::now();
    let load_at_start = load_average();
    let tasks = Task::parse_env(&args.env).map_err(anyhow::Error::msg)?;
    let episodes = args.episodes.unwrap_or(if args.quick { 20 } else { 200 });
    let steps = args.steps.unwrap_or(if args.quick { 400 } else { 6000 });
    let eval_episodes = args.eval_episodes.unwrap_or(if args.quick { 10 } else { 50 });
    let image_size = args.camera.and_then(|c| c.0);
    std::fs::create_dir_all(&args.out).with_context(|| format!("cannot create {}", args.out.display()))?;

    eprintln!("1/4 expert demonstrations ({episodes} per task: {})", tasks.iter().map(|t| t.name()).collect::<Vec<_>>().join(", "));
    let t0 = Instant::now();
    let demo_cfg = DemoConfig { tasks: tasks.clone(), episodes_per_task: episodes, seed: args.seed, image_size };
    let dataset = crate::data::generate(&demo_cfg, &args.out.join("demos.mcap"))?;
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
    for (i, (name, queries)) in [("act", TrainQueries::Fixed), ("maq-act", TrainQueries::Maq)].into_iter().enumerate() {
        eprintln!("{}/4 train {name} ({steps} steps, batch {})", i + 2, args.batch_size);
        let job = ActTraining {
            cfg: demo_act_config(),
            queries,
            num_queries: args.num_queries,
            steps,
            batch_size: args.batch_size,
            lr: None,
            lr_backbone: None,
            weight_decay: None,
            chunk_size: None,
            seed: args.seed,
            checkpoint_every: steps,
            resume: false,
            out: args.out.join(name),
        };
        let trained = train_act(dataset.clone() as Arc<dyn EpisodeDataset>, &job, name)?;
        eprintln!("    evaluate {name} ({eval_episodes} episodes per task, temporal ensembling 0.01)");
        let policy = crate::backbones::load_policy(&trained.checkpoint, &Device::Cpu)?;
        let report = evaluate(&mut crate::backbones::AnyPolicy::Act(Box::new(policy)), &trained.checkpoint, &settings, name)?;
        write_outputs(&report, &args.out.join(name).join("eval"))?;
        runs.push(PolicyRun { name, train_seconds: trained.seconds, final_loss: trained.last.map(|(_, l)| l), report });
    }

    eprintln!("4/4 report");
    let maq = runs.iter().find(|r| r.name == "maq-act").expect("maq-act ran");
    // The labelled expert episodes show the gates against the expert's stages; the rollouts show the
    // policy routing on its own.
    let mut plots = maq_eval::plot_routing(&maq.report.stage_trace, None, &args.out.join("plots").join("expert-episodes"), 1)?;
    plots.extend(maq_eval::plot_routing(&maq.report.rollout_trace, None, &args.out.join("plots").join("rollouts"), 1)?);
    let machine = Machine { cores: std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1), load: [load_at_start, load_average()] };
    let report = render_report(&args, &tasks, episodes, frames, steps, demo_seconds, &runs, &plots, &machine, started.elapsed().as_secs_f64());
    let path = args.out.join("report.md");
    maq::io::write_atomic(&path, report.as_bytes())?;
    print!("{}", summary_table(&runs));
    println!("report: {} ({:.0} s in all)", path.display(), started.elapsed().as_secs_f64());
    Ok(())
}

/// Success per policy and task, one row each.
fn summary_table(runs: &[PolicyRun]) -> String {
    let mut out = String::from("| policy | task | success % (95% CI) | mean max reward | stage NMI | stage purity |\n|---|---|---|---|---|---|\n");
    for run in runs {
        for t in &run.report.tasks {
            let (nmi, purity) = t.stage_agreement.map(|a| (format!("{:.3}", a.nmi), format!("{:.3}", a.purity))).unwrap_or(("–".into(), "–".into()));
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

#[allow(clippy::too_many_arguments)]
fn render_report(
    args: &DemoArgs,
    tasks: &[Task],
    episodes: usize,
    frames: usize,
    steps: usize,
    demo_seconds: f64,
    runs: &[PolicyRun],
    plots: &[PathBuf],
    machine: &Machine,
    total_seconds: f64,
) -> String {
    let cfg = demo_act_config();
    let mut r = String::new();
    let _ = writeln!(r, "# maq demo: ACT vs MAQ-ACT in the built-in simulator\n");
    let _ = writeln!(r, "`maq demo{}` (maq {}), {:.0} s in all.\n", if args.quick { " --quick" } else { "" }, env!("CARGO_PKG_VERSION"), total_seconds);
    let _ = writeln!(r, "## Success\n\n{}", summary_table(runs));
    let _ = writeln!(r, "Success = reward 4 reached during the episode; 95% Wilson intervals over the evaluation episodes. Stage NMI / purity: how well MAQ-ACT's dominant query tracks the expert's stage on held-out expert episodes (0 = unrelated, 1 = one query per stage).\n");
    for run in runs {
        let _ = writeln!(r, "### {}\n\n{}", run.name, table(&run.report));
        if let Some(a) = run.report.stage_agreement_all_tasks {
            let _ = writeln!(r, "All tasks pooled: NMI {:.3}, purity {:.3} over {} labelled steps.\n", a.nmi, a.purity, a.steps);
        }
    }
    let _ = writeln!(r, "## Settings\n");
    let _ = writeln!(r, "- Demonstrations: {episodes} successful scripted-expert episodes per task ({}), {frames} frames at 50 fps, seed {}.", tasks.iter().map(|t| t.name()).collect::<Vec<_>>().join(", "), args.seed);
    let inputs = if args.camera.and_then(|c| c.0).is_some() { "arm state (8), object state (8) and the top camera" } else { "arm state (8) and object state (8: object positions and the task one-hot)" };
    let _ = writeln!(r, "- Inputs: {inputs}; actions: the arms' 8 position/gripper targets.");
    let _ = writeln!(
        r,
        "- ACT: width {}, {} heads, feed-forward {}, {} encoder / {} decoder / {} VAE encoder layers, latent {}, chunk {}, dropout {}, KL weight {}.",
        cfg.dim_model, cfg.n_heads, cfg.dim_feedforward, cfg.n_encoder_layers, cfg.n_decoder_layers, cfg.n_vae_encoder_layers, cfg.latent_dim, cfg.chunk_size, cfg.dropout, cfg.kl_weight
    );
    let _ = writeln!(r, "- MAQ-ACT: the same, with N = {} queries and the latent pooling router over the encoder memory; router temperature annealed 2.0 → 0.5 over training, load-balancing weight 0.01.", args.num_queries);
    let _ = writeln!(r, "- Training (each policy): {steps} steps, batch {}, AdamW lr {} (backbone {}), weight decay {}, gradient clip 10, seed {}.", args.batch_size, cfg.optimizer_lr, cfg.optimizer_lr_backbone, cfg.optimizer_weight_decay, args.seed);
    if let Some(run) = runs.first() {
        let s = &run.report.settings;
        let _ = writeln!(r, "- Evaluation: {} episodes per task from seeded initial states disjoint from the demos', temporal ensembling m = 0.01, {} held-out expert episodes per task for the stage agreement.", s.episodes, s.stage_episodes);
    }
    let load = |l: Option<f64>| l.map(|v| format!("{v:.1}")).unwrap_or_else(|| "unknown".into());
    let _ = writeln!(
        r,
        "\n## Timings\n\n{} cores; load average {} at the start, {} at the end (other work on the machine slows every step).\n\n| step | seconds |\n|---|---|\n| demonstrations | {demo_seconds:.1} |",
        machine.cores,
        load(machine.load[0]),
        load(machine.load[1])
    );
    for run in runs {
        let loss = run.final_loss.map(|l| format!(" (final loss {l:.4})")).unwrap_or_default();
        let _ = writeln!(r, "| train {}{loss} | {:.1} |\n| evaluate {} | {:.1} |", run.name, run.train_seconds, run.name, run.report.seconds);
    }
    if !plots.is_empty() {
        let _ = writeln!(r, "\n## Routing (MAQ-ACT)\n\nOn held-out expert episodes (background bands: the expert's stage), then in the policy's own rollouts.\n");
        for p in plots {
            let relative = p.strip_prefix(&args.out).unwrap_or(p);
            let _ = writeln!(r, "![{}]({})\n", relative.display(), relative.display());
        }
    }
    r
}
