//! `maq eval`: roll a checkpoint out in the built-in simulator and report success with intervals, the
//! routing of every chunk, and how well the dominant query tracks the expert's stage.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use clap::Args;
use maq::Policy;
use maq_eval::rollout::{rollout, routing_on_expert_episodes};
use maq_eval::sim::Task;
use maq_eval::{Execution, RolloutConfig, RoutingTrace, StageAgreement, TaskReport};
use serde::Serialize;

use crate::args::{at_least_one, RuntimeArgs};
use crate::progress::Progress;
use crate::Invocation;

#[derive(Args)]
pub struct EvalArgs {
    /// Policy directory of any registered backbone (or a `maq train` / `maq finetune` output directory: its
    /// newest checkpoint is used)
    #[arg(long)]
    checkpoint: PathBuf,
    /// Environment: builtin:transfer-cube, builtin:insertion, builtin:all, or a comma-separated list; or
    /// aloha:transfer-cube / aloha:insertion for the real gym-aloha benchmark (MuJoCo), which runs the
    /// Python harness eval/aloha/benchmark.py against this policy served by `maq serve`
    #[arg(long, default_value = "builtin:all")]
    env: String,
    /// Python of the gym-aloha harness venv (see the README's gym-aloha section; the default is relative to
    /// the directory maq runs in, the repository's root)
    #[arg(long, env = "MAQ_ALOHA_PYTHON", default_value = ".venv-sim/bin/python")]
    aloha_python: PathBuf,
    /// The gym-aloha harness script (the default is relative to the repository's root)
    #[arg(long, env = "MAQ_ALOHA_HARNESS", default_value = "eval/aloha/benchmark.py")]
    aloha_harness: PathBuf,
    /// Evaluation episodes per task (each from its own seeded initial state)
    #[arg(long, default_value_t = 50, value_parser = at_least_one)]
    episodes: usize,
    /// Seed of the evaluation initial states (never those of `maq data generate`)
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Evaluate over this many seeds (seed, seed + 1, ...), --episodes each; the report pools them and
    /// lists each seed's success rate
    #[arg(long, default_value_t = 1, value_parser = at_least_one)]
    seeds: usize,
    /// Temporal ensembling with this coefficient m (weights exp(−m·i), ACT's 0.01); the default. The
    /// checkpoint's own execution settings are not read: LeRobot's defaults (open loop over 100 actions) are
    /// --n-action-steps 100
    #[arg(long, conflicts_with = "n_action_steps", value_parser = crate::args::finite_number)]
    temporal_ensemble: Option<f64>,
    /// Execute the first K actions of each chunk open loop instead of ensembling (1 ≤ K ≤ the chunk size)
    #[arg(long, value_parser = at_least_one)]
    n_action_steps: Option<usize>,
    /// Held-out expert episodes per task on which the router's dominant query is compared with the
    /// expert's stage labels (NMI, purity); 0 to skip
    #[arg(long, default_value_t = 10)]
    stage_episodes: usize,
    /// Episodes simulated together (one batched forward per control step)
    #[arg(long, default_value_t = 50, value_parser = at_least_one)]
    parallel: usize,
    /// Directory for eval.json, routing.csv (gates of every rollout chunk) and routing_stages.csv
    #[arg(long)]
    out: Option<PathBuf>,
    /// Print the report as JSON instead of a table
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    runtime: RuntimeArgs,
}

/// How an evaluation runs.
#[derive(Debug, Clone, Serialize)]
pub struct EvalSettings {
    pub tasks: Vec<String>,
    /// Episodes per task and seed.
    pub episodes: usize,
    pub seeds: Vec<u64>,
    pub execution: Execution,
    pub stage_episodes: usize,
    pub parallel: usize,
}

#[derive(Serialize)]
pub struct EvalReport {
    pub checkpoint: PathBuf,
    pub settings: EvalSettings,
    pub tasks: Vec<TaskReport>,
    /// Dominant query vs stage over all tasks' labelled expert episodes (stage names are per task).
    pub stage_agreement_all_tasks: Option<StageAgreement>,
    pub seconds: f64,
    #[serde(skip)]
    pub rollout_trace: RoutingTrace,
    #[serde(skip)]
    pub stage_trace: RoutingTrace,
}

/// Evaluates `policy` on every task of `settings`, with a progress bar labelled `label`.
pub fn evaluate(policy: &dyn Policy, checkpoint: &Path, settings: &EvalSettings, label: &str) -> anyhow::Result<EvalReport> {
    let started = Instant::now();
    let tasks: Vec<Task> =
        settings.tasks.iter().map(|t| Task::from_name(t).with_context(|| format!("unknown task {t}"))).collect::<anyhow::Result<_>>()?;
    let per_task = settings.episodes * settings.seeds.len();
    let bar = Progress::new(label, (tasks.len() * per_task) as u64, 0, "episodes");
    let mut rollout_trace = RoutingTrace::default();
    let mut stage_trace = RoutingTrace::default();
    let mut reports = Vec::new();
    for (i, &task) in tasks.iter().enumerate() {
        bar.set_message(task.name().to_string());
        let mut outcomes = Vec::new();
        for (j, &seed) in settings.seeds.iter().enumerate() {
            let cfg = RolloutConfig {
                task,
                episodes: settings.episodes,
                seed,
                execution: settings.execution,
                parallel: settings.parallel,
                first_episode: j * settings.episodes,
            };
            let offset = (i * per_task + j * settings.episodes) as u64;
            outcomes.extend(
                rollout(&cfg, policy, &mut rollout_trace, &mut |done| bar.set_position(offset + done as u64))
                    .with_context(|| format!("rollouts of {} (seed {seed})", task.name()))?,
            );
        }
        routing_on_expert_episodes(task, settings.stage_episodes, settings.seeds[0], policy, &mut stage_trace)?;
        let agreement = stage_trace.stage_agreement(|r| r.task == task.name());
        reports.push(TaskReport::new(task, outcomes, agreement));
    }
    bar.finish();
    // Across tasks the stage names are pooled: "grasp" of the cube and of the peg count as one primitive,
    // as the claim that queries specialize into shared primitives has it.
    let stage_agreement_all_tasks = stage_trace.stage_agreement(|_| true);
    Ok(EvalReport {
        checkpoint: checkpoint.to_path_buf(),
        settings: settings.clone(),
        tasks: reports,
        stage_agreement_all_tasks,
        seconds: started.elapsed().as_secs_f64(),
        rollout_trace,
        stage_trace,
    })
}

fn pct(x: f64) -> String {
    format!("{:.1}", 100.0 * x)
}

/// The report as a Markdown table (also readable as plain text).
pub fn table(report: &EvalReport) -> String {
    let mut out = String::from("| task | episodes | success % | 95% CI | mean max reward (95% CI) | max reward 0/1/2/3/4 | NMI | purity |\n|---|---|---|---|---|---|---|---|\n");
    for t in &report.tasks {
        let (nmi, purity) =
            t.stage_agreement.map(|a| (format!("{:.3}", a.nmi), format!("{:.3}", a.purity))).unwrap_or(("–".into(), "–".into()));
        let counts: Vec<String> = t.max_reward_counts.iter().map(|c| c.to_string()).collect();
        out += &format!(
            "| {} | {} | {} | {}–{} | {:.2} ({:.2}–{:.2}) | {} | {nmi} | {purity} |\n",
            t.task,
            t.episodes,
            pct(t.success_rate),
            pct(t.success_interval.0),
            pct(t.success_interval.1),
            t.mean_max_reward,
            t.mean_max_reward_interval.0,
            t.mean_max_reward_interval.1,
            counts.join("/"),
        );
    }
    out
}

/// Writes eval.json and the routing traces into `dir`.
pub fn write_outputs(report: &EvalReport, dir: &Path) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    maq::io::write_atomic(&dir.join("eval.json"), serde_json::to_string_pretty(report)?.as_bytes())?;
    if !report.rollout_trace.rows.is_empty() {
        report.rollout_trace.write_csv(&dir.join("routing.csv"))?;
        report.stage_trace.write_csv(&dir.join("routing_stages.csv"))?;
    }
    Ok(())
}

pub fn execution(temporal_ensemble: Option<f64>, n_action_steps: Option<usize>) -> Execution {
    match (temporal_ensemble, n_action_steps) {
        (_, Some(k)) => Execution::OpenLoop(k),
        (Some(m), None) => Execution::TemporalEnsemble(m),
        (None, None) => Execution::TemporalEnsemble(0.01),
    }
}

pub fn run(args: EvalArgs, cli: &Invocation) -> anyhow::Result<()> {
    if let Some(task) = args.env.strip_prefix("aloha:") {
        return run_aloha(&args, task);
    }
    let tasks = Task::parse_env(&args.env).map_err(anyhow::Error::msg)?;
    if let Some(dir) = &args.out {
        crate::args::check_output_dir(dir).context("--out (the directory for eval.json and the routing traces)")?;
    }
    // Any trained policy; language-conditioned ones read the task's instruction, which every observation
    // batch carries.
    let (policy, _) = cli.registry.load(&args.checkpoint, &args.runtime.runtime()?, &cli.options)?;
    let chunk = policy.spec().chunk_size;
    if let Some(k) = args.n_action_steps.filter(|k| *k > chunk) {
        anyhow::bail!("--n-action-steps {k}: {} predicts chunks of {chunk} actions", args.checkpoint.display());
    }
    let settings = EvalSettings {
        tasks: tasks.iter().map(|t| t.name().to_string()).collect(),
        episodes: args.episodes,
        seeds: (0..args.seeds as u64).map(|i| args.seed + i).collect(),
        execution: execution(args.temporal_ensemble, args.n_action_steps),
        stage_episodes: args.stage_episodes,
        parallel: args.parallel,
    };
    let report = evaluate(policy.as_ref(), &args.checkpoint, &settings, "eval")?;
    if let Some(dir) = &args.out {
        write_outputs(&report, dir)?;
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", table(&report));
        if settings.seeds.len() > 1 {
            for t in &report.tasks {
                let rates: Vec<String> = t.per_seed.iter().map(|(s, _, r)| format!("seed {s}: {}", pct(*r))).collect();
                println!("{} success % per seed: {}", t.task, rates.join(", "));
            }
        }
        if let Some(a) = report.stage_agreement_all_tasks {
            println!("dominant query vs expert stage, all tasks: NMI {:.3}, purity {:.3} over {} steps", a.nmi, a.purity, a.steps);
        }
        println!("{:.1} s; {}", report.seconds, settings.execution);
        if let Some(dir) = &args.out {
            println!("wrote {}", dir.join("eval.json").display());
        }
    }
    Ok(())
}

/// `--env aloha:<task>`: the gym-aloha harness rolls the policy out through `maq serve` (this binary) and
/// reports success and rewards; with `--out` it also writes `DIR/eval.json`.
fn run_aloha(args: &EvalArgs, task: &str) -> anyhow::Result<()> {
    const TASKS: [&str; 2] = ["transfer-cube", "insertion"];
    if task.contains(',') {
        anyhow::bail!(
            "--env {}: gym-aloha runs one task per evaluation (aloha:transfer-cube or aloha:insertion), and takes no list",
            args.env
        );
    }
    if !TASKS.contains(&task) {
        anyhow::bail!("unknown gym-aloha task '{task}': use aloha:transfer-cube or aloha:insertion");
    }
    if args.seeds != 1 {
        anyhow::bail!("--seeds applies to the built-in simulator; for gym-aloha, episode i uses seed --seed + i");
    }
    let venv_hint = "create it with `python3.11 -m venv .venv-sim && .venv-sim/bin/pip install gym-aloha==0.1.5 openpi-client==0.1.2 mcap typing_extensions` \
                     (README, gym-aloha section), or point --aloha-python / MAQ_ALOHA_PYTHON at one";
    if !args.aloha_python.exists() {
        anyhow::bail!("the gym-aloha harness needs its Python venv, and {} does not exist: {venv_hint}", args.aloha_python.display());
    }
    if !args.aloha_harness.is_file() {
        anyhow::bail!("gym-aloha harness {} not found: run from the repository root or pass --aloha-harness", args.aloha_harness.display());
    }
    let maq = std::env::current_exe().context("locating the maq binary for `maq serve`")?;
    let mut cmd = std::process::Command::new(&args.aloha_python);
    cmd.arg(&args.aloha_harness).arg("eval").arg("--maq").arg(&maq).arg("--checkpoint").arg(&args.checkpoint);
    cmd.args(["--task", task, "--episodes", &args.episodes.to_string(), "--seed", &args.seed.to_string()]);
    match (args.n_action_steps, args.temporal_ensemble) {
        (Some(k), _) => cmd.args(["--n-action-steps", &k.to_string()]),
        (None, Some(m)) => cmd.args(["--temporal-ensemble", &m.to_string()]),
        (None, None) => &mut cmd,
    };
    if let Some(dir) = &args.out {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        cmd.arg("--json").arg(dir.join("eval.json"));
    }
    let status = cmd.status().with_context(|| format!("running {} {}", args.aloha_python.display(), args.aloha_harness.display()))?;
    if !status.success() {
        anyhow::bail!("the gym-aloha harness failed ({status})");
    }
    Ok(())
}
