"""The gym-aloha study under the MAQ paper's protocol (§4.5, Table 1): one policy per variant trained jointly
on both tasks, several training seeds, both execution modes, success and episode return, routing by stage.

    benchmark.py joint --maq BIN [--out runs/aloha-joint] [--policies act,maq8] [--train-seeds 3] [--steps 12000]

Everything it does is resumable and recorded in OUT/results.json, written after every training and every
evaluation: a run whose training and evaluations are all in results.json is skipped (its directory may be gone),
a run whose final checkpoint exists is not trained again (a cut one resumes from its newest checkpoint), and an
evaluation already in results.json is not redone. `--report` only renders the table of
what results.json holds.

Layout of OUT:
- demos-<task>.mcap (training, demo seed offset 0) and val-<task>.mcap (held out, offset 5000), in the joint
  observation layout (aloha_sim.joint_env_state);
- <policy>-s<seed>/: the `maq train --out` directory (metrics.csv with val_l1, checkpoints/), plots/ (loss
  curves), and for MAQ routing-<task>.csv (temporal-ensemble rollouts: every request's gates and reward stage)
  and replay-routing-<task>.csv (the gates along the held-out expert demonstrations, by waypoint phase);
  <policy>-s<seed>.train.log beside it;
- curves-<policy>.png: the loss curves of a variant's seeds (`maq inspect metrics`);
- results.json, table.md.
"""

import json
import os
import subprocess
import sys
import time

import numpy as np

import aloha_sim
import benchmark

POLICIES, LABELS = benchmark.POLICIES, benchmark.LABELS  # the variants of both studies
# MAQ paper, Table 1 (temporal ensemble, models trained jointly on both tasks): (success, reward), mean ± deviation.
PAPER_TABLE1 = {
    "act": {"insertion": ("0.50 ± 0.02", "392.35 ± 1.54"), "transfer-cube": ("1.00 ± 0.00", "632.40 ± 3.79")},
    "maq4": {"insertion": ("0.58 ± 0.03", "353.29 ± 15.83"), "transfer-cube": ("1.00 ± 0.00", "645.18 ± 14.45")},
    "maq8": {"insertion": ("0.73 ± 0.01", "456.94 ± 1.73"), "transfer-cube": ("0.99 ± 0.01", "645.48 ± 13.46")},
    "maq16": {"insertion": ("0.57 ± 0.01", "413.07 ± 10.28"), "transfer-cube": ("1.00 ± 0.00", "693.88 ± 12.87")},
}
TASKS = list(aloha_sim.TASKS)
VAL_DEMO_SEED = benchmark.REPLAY_DEMO_SEED  # the held-out demos are also those the router is replayed along
MODES = ("te", "open")
MODE_NAMES = {"te": "temporal ensemble", "open": "open-loop chunks"}


def protocol(args):
    """What makes two results comparable; results.json refuses to mix protocols."""
    return {
        "config": args.config,
        "steps": args.steps,
        "batch_size": args.batch_size,
        "demos_per_task": args.demos,
        "val_demos_per_task": args.val_demos,
        "val_every": args.val_every,
        "val_stride": args.val_stride,
        "episodes": args.episodes,
        "eval_seed": args.seed,
        "temporal_ensemble": args.temporal_ensemble,
        "env_state": f"joint: object state zero-padded to {aloha_sim.OBJECT_STATE_DIM} + task one-hot ({', '.join(TASKS)})",
    }


def load_results(path, proto):
    if not os.path.exists(path):
        return {"protocol": proto, "runs": {}}
    with open(path) as f:
        results = json.load(f)
    if results.get("protocol") != proto:
        diff = {k: (results.get("protocol", {}).get(k), v) for k, v in proto.items() if results.get("protocol", {}).get(k) != v}
        sys.exit(f"{path} holds results of another protocol (was → now: {diff}); use another --out or the same settings")
    return results


def ensure_demos(args):
    for task in TASKS:
        for prefix, episodes, seed in [("demos", args.demos, 0), ("val", args.val_demos, VAL_DEMO_SEED)]:
            path = os.path.join(args.out, f"{prefix}-{task}.mcap")
            if not os.path.exists(path):
                benchmark.cmd_demos(argparse_namespace(task=task, episodes=episodes, seed=seed, image=None, no_env_state=False, max_frames=None, joint=True, out=path))


def argparse_namespace(**kw):
    import argparse

    return argparse.Namespace(**kw)


def run_name(policy, seed):
    return f"{policy}-s{seed}"


def train_command(args, policy, seed, run_dir):
    data = [flag for task in TASKS for flag in ("--dataset", os.path.join(args.out, f"demos-{task}.mcap"))]
    data += [flag for task in TASKS for flag in ("--val-dataset", os.path.join(args.out, f"val-{task}.mcap"))]
    data += ["--val-every", str(args.val_every), "--val-stride", str(args.val_stride)]
    return benchmark.train_command(args, policy, seed, run_dir, data, args.checkpoint_every)


def read_metrics(run_dir):
    """(steps trained, sum of per-step seconds, [(step, val_l1)], [(step, train l1)]) from metrics.csv."""
    with open(os.path.join(run_dir, "metrics.csv")) as f:
        header = f.readline().strip().split(",")
        rows = [line.strip().split(",") for line in f if line.strip()]
    col = {name: i for i, name in enumerate(header)}
    val = [(int(r[0]) + 1, float(r[col["val_l1"]])) for r in rows if "val_l1" in col and len(r) > col["val_l1"] and r[col["val_l1"]]]
    train_l1 = [(int(r[0]) + 1, float(r[col["l1"]])) for r in rows] if "l1" in col else []
    return len(rows), sum(float(r[col["seconds"]]) for r in rows), val, train_l1


def flat_step(val, tolerance):
    """The first validated step whose L1 is within `tolerance` (relative) of the run's best."""
    if not val:
        return None
    best = min(v for _, v in val)
    return next(s for s, v in val if v <= best * (1 + tolerance))


def finished(entry, policy, steps):
    """Whether results.json holds a run's whole training and every evaluation: such a run is not redone, even where
    its working directory (checkpoints, metrics.csv) is gone, as on a fresh machine."""
    if entry is None or entry["training"].get("steps") != steps:
        return False
    wanted = [f"{task}/{mode}" for task in TASKS for mode in MODES]
    replays = [f"{task}/replay" for task in TASKS] if POLICIES[policy][0] == "maq" else []
    return all(k in entry["evals"] for k in wanted) and all("mean_max_gate" in entry["evals"].get(k, {}) for k in replays)


def train(args, policy, seed, results, results_path):
    name = run_name(policy, seed)
    run_dir = os.path.join(args.out, name)
    entry = results["runs"].setdefault(name, {"policy": policy, "train_seed": seed, "training": {"wall_s": None}, "evals": {}})
    final = os.path.join(run_dir, "checkpoints", f"step_{args.steps:08d}")
    if not os.path.isdir(final):
        cmd = train_command(args, policy, seed, run_dir)
        print(f"[{time.strftime('%H:%M:%S')}] training {name}: {' '.join(cmd)}", file=sys.stderr, flush=True)
        env = {**os.environ, "RAYON_NUM_THREADS": os.environ.get("RAYON_NUM_THREADS", "1")}
        started = time.time()
        with open(os.path.join(args.out, f"{name}.train.log"), "a") as log:
            code = subprocess.call(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)
        # Wall time of this harness's training invocations (None: trained outside it).
        entry["training"]["wall_s"] = round((entry["training"]["wall_s"] or 0.0) + time.time() - started, 1)
        benchmark.write_json(results_path, results)
        if code != 0:
            sys.exit(f"training {name} failed (status {code}); see {os.path.join(args.out, name + '.train.log')}")
    steps, seconds, val, _ = read_metrics(run_dir)
    entry["training"].update({
        "steps": steps,
        "step_seconds": round(seconds, 1),
        "val_l1": val,
        "val_l1_best": min((v for _, v in val), default=None),
        "val_l1_final": val[-1][1] if val else None,
        "flat_step": flat_step(val, args.flat_tolerance),
        "flat_tolerance": args.flat_tolerance,
    })
    plots = os.path.join(run_dir, "plots")
    subprocess.run([args.maq, "inspect", "metrics", "--metrics", os.path.join(run_dir, "metrics.csv"), "--label", name, "--out", plots], check=False, capture_output=True)
    benchmark.write_json(results_path, results)
    return final


def evaluate_run(args, policy, seed, checkpoint, results, results_path):
    name = run_name(policy, seed)
    entry = results["runs"][name]
    for task in TASKS:
        for mode in MODES:
            key = f"{task}/{mode}"
            if key in entry["evals"]:
                continue
            if mode == "te":
                execution = ["--temporal-ensemble", str(args.temporal_ensemble)]
            else:
                execution = ["--n-action-steps", str(chunk_size(args.config))]
            trace = os.path.join(args.out, name, f"routing-{task}.csv") if mode == "te" and POLICIES[policy][0] == "maq" else None
            print(f"[{time.strftime('%H:%M:%S')}] eval {name} {task} {MODE_NAMES[mode]}", file=sys.stderr, flush=True)
            summary = benchmark.evaluate(args.maq, checkpoint, task, args.episodes, args.seed, execution, label=LABELS[policy], trace=trace)
            entry["evals"][key] = summary
            benchmark.write_json(results_path, results)
            print(benchmark.markdown_row(summary), file=sys.stderr, flush=True)
        key = f"{task}/replay"
        # (Replays recorded before mean_max_gate was measured are redone: 10 s each.)
        if POLICIES[policy][0] == "maq" and "mean_max_gate" not in entry["evals"].get(key, {}):
            print(f"[{time.strftime('%H:%M:%S')}] replay-routing {name} {task}", file=sys.stderr, flush=True)
            trace = os.path.join(args.out, name, f"replay-routing-{task}.csv")
            entry["evals"][key] = benchmark.replay_routing(args.maq, checkpoint, task, args.val_demos, trace)
            benchmark.write_json(results_path, results)


def chunk_size(config):
    with open(config) as f:
        return int(json.load(f)["chunk_size"])


def variant_curves(args, policy, results):
    """One PNG per variant with the loss curves of its seeds (`maq inspect metrics`)."""
    runs = [n for n, r in results["runs"].items() if r["policy"] == policy and os.path.exists(os.path.join(args.out, n, "metrics.csv"))]
    if not runs:
        return
    cmd = [args.maq, "inspect", "metrics", "--out", os.path.join(args.out, f"curves-{policy}")]
    for n in sorted(runs):
        cmd += ["--metrics", os.path.join(args.out, n, "metrics.csv"), "--label", n]
    subprocess.run(cmd, check=False, capture_output=True)


# --- the report ------------------------------------------------------------------------------------


def mean_std(values):
    """Mean and sample standard deviation (n − 1; 0 for one value)."""
    values = list(values)
    m = float(np.mean(values))
    s = float(np.std(values, ddof=1)) if len(values) > 1 else 0.0
    return m, s


def pooled(evals):
    succ, n = sum(e["successes"] for e in evals), sum(e["episodes"] for e in evals)
    lo, hi = benchmark.wilson_interval(succ, n)
    return succ, n, lo, hi


def evals_of(results, policy, task, mode):
    runs = sorted((r for r in results["runs"].values() if r["policy"] == policy), key=lambda r: r["train_seed"])
    return [(r["train_seed"], r["evals"][f"{task}/{mode}"]) for r in runs if f"{task}/{mode}" in r["evals"]]


def table_rows(results, policies, mode):
    head = ["policy", "seeds"]
    for t in TASKS:
        head += [f"{t} success (mean ± std)", f"{t} pooled % (95% CI)", f"{t} return (mean ± std)", f"{t} mean max reward"]
    if mode == "te":
        head += ["paper Table 1 (" + " / ".join(TASKS) + "): success; reward"]
    lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for policy in policies:
        per_task = {t: evals_of(results, policy, t, mode) for t in TASKS}
        seeds = sorted({s for t in TASKS for s, _ in per_task[t]})
        if not seeds:
            continue
        cells = [LABELS[policy], ",".join(map(str, seeds))]
        for t in TASKS:
            evals = [e for _, e in per_task[t]]
            if not evals:
                cells += ["–"] * 4
                continue
            sm, ss = mean_std(e["success_rate"] for e in evals)
            rm, rs = mean_std(e["mean_return"] for e in evals)
            succ, n, lo, hi = pooled(evals)
            mr = sum(e["mean_max_reward"] * e["episodes"] for e in evals) / n
            cells += [f"{sm:.2f} ± {ss:.2f}", f"{100 * succ / n:.1f} ({100 * lo:.1f}–{100 * hi:.1f}), {succ}/{n}", f"{rm:.1f} ± {rs:.1f}", f"{mr:.2f}"]
        if mode == "te":
            cells.append(" / ".join(f"{PAPER_TABLE1[policy][t][0]}; {PAPER_TABLE1[policy][t][1]}" for t in TASKS))
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def per_seed_rows(results, policies):
    head = [f"successes / {results['protocol']['episodes']} by training seed"] + [f"{LABELS[p]} {m}" for p in policies for m in ("TE", "open")]
    lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for t in TASKS:
        cells = [t]
        for p in policies:
            for mode in MODES:
                cells.append(", ".join(f"{e['successes']}" for _, e in evals_of(results, p, t, mode)) or "–")
        lines.append("| " + " | ".join(cells) + " |")
    return lines


ROUTING_SOURCES = {
    "te": ("the policy's own rollouts, temporal ensemble; a request's stage is the highest reward level reached before it", benchmark.STAGES),
    "replay": ("the router along the held-out expert demonstrations; a request's stage is the expert's waypoint phase", aloha_sim.PHASE_NAMES),
}


def routing_consistency(run, source):
    """Per stage: each task's dominant query and its share, and the histogram intersection of the two
    tasks' dominant-query distributions (1: the same queries in the same proportions; 0: disjoint)."""
    out = {}
    shares_by_task = {t: run["evals"].get(f"{t}/{source}", {}).get("stage_dominant_share") for t in TASKS}
    if not all(shares_by_task.values()):
        return None
    for stage in ROUTING_SOURCES[source][1]:
        shares = {t: shares_by_task[t].get(stage) for t in TASKS}
        if not all(shares.values()):
            continue
        a, b = (np.array(shares[t]["dominant_share"]) for t in TASKS)
        out[stage] = {
            "requests": {t: shares[t]["requests"] for t in TASKS},
            "top": {t: (int(np.argmax(shares[t]["dominant_share"])), float(np.max(shares[t]["dominant_share"]))) for t in TASKS},
            "same_top": int(np.argmax(a)) == int(np.argmax(b)),
            "overlap": float(np.minimum(a, b).sum()),
        }
    return out


def routing_rows(results, policies, source):
    """Per MAQ variant and stage: the top query's share within each task (mean ± std over seeds), in how many
    seeds both tasks' top query is the same, and the cross-task overlap (mean ± std over seeds). Query
    indices are a seed's own (each seed learns its own order), so seeds are compared only through these."""
    head = ["policy", "stage"] + [f"{t}: top-query share" for t in TASKS] + ["same top query in both tasks (seeds)", "cross-task overlap"]
    lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for policy in policies:
        if POLICIES[policy][0] != "maq":
            continue
        runs = sorted((r for r in results["runs"].values() if r["policy"] == policy), key=lambda r: r["train_seed"])
        per_seed = [c for c in (routing_consistency(r, source) for r in runs) if c]
        for stage in ROUTING_SOURCES[source][1]:
            got = [c[stage] for c in per_seed if stage in c]
            if not got:
                continue
            cells = [LABELS[policy], stage]
            for t in TASKS:
                m, s = mean_std(g["top"][t][1] for g in got)
                cells.append(f"{m:.2f} ± {s:.2f}")
            cells.append(f"{sum(g['same_top'] for g in got)}/{len(got)}")
            m, s = mean_std(g["overlap"] for g in got)
            cells.append(f"{m:.2f} ± {s:.2f}")
            lines.append("| " + " | ".join(cells) + " |")
    return lines


def overall_shares(evaluation):
    """A replay's share of requests each query dominated, over all phases."""
    per_stage = evaluation["stage_dominant_share"].values()
    total = sum(v["requests"] for v in per_stage)
    return np.sum([np.array(v["dominant_share"]) * v["requests"] for v in per_stage], axis=0) / total


def agreement_rows(results, policies):
    """Per MAQ variant along the replayed demonstrations, mean ± std over seeds: per task how well the dominant
    query tracks the expert's phase (NMI and purity, as `maq inspect routing` defines them) and how many
    queries are in use (exp of the entropy of the dominant-query shares: 1 = one query does everything, N =
    all alike) and the mean of the largest gate (1/N: uniform mixtures, 1: one query alone); and the cross-task overlap of the dominant-query shares over all phases, the reference for
    the per-phase overlaps above (phase-specific sharing shows as per-phase overlaps above it)."""
    head = ["policy", "seeds"] + [f"{t}: NMI / purity / queries in use / mean top gate" for t in TASKS] + ["cross-task overlap, all phases"]
    lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for policy in policies:
        runs = [r for r in results["runs"].values() if r["policy"] == policy and all(f"{t}/replay" in r["evals"] for t in TASKS)]
        if POLICIES[policy][0] != "maq" or not runs:
            continue
        cells = [LABELS[policy], str(len(runs))]
        for t in TASKS:
            agree = [r["evals"][f"{t}/replay"]["dominant_vs_stage"] for r in runs]
            (nm, ns), (pm, ps) = mean_std(a["nmi"] for a in agree), mean_std(a["purity"] for a in agree)
            used = mean_std(float(np.exp(-sum(p * np.log(p) for p in overall_shares(r["evals"][f"{t}/replay"]) if p > 0))) for r in runs)
            top = mean_std(r["evals"][f"{t}/replay"].get("mean_max_gate", float("nan")) for r in runs)
            cells.append(f"{nm:.2f} ± {ns:.2f} / {pm:.2f} ± {ps:.2f} / {used[0]:.1f} ± {used[1]:.1f} / {top[0]:.2f} ± {top[1]:.2f}")
        overlap = mean_std(float(np.minimum(*(overall_shares(r["evals"][f"{t}/replay"]) for t in TASKS)).sum()) for r in runs)
        cells.append(f"{overlap[0]:.2f} ± {overlap[1]:.2f}")
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def cost_rows(results, policies):
    head = ["policy", "training steps", "flat step (val L1 within tolerance of best)", "val L1 best / final", "training wall min per run", "sum of step times, min", "eval wall min per run (TE / open, both tasks)"]
    lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for policy in policies:
        runs = sorted((r for r in results["runs"].values() if r["policy"] == policy and "steps" in r["training"]), key=lambda r: r["train_seed"])
        if not runs:
            continue
        tr = [r["training"] for r in runs]
        te = [sum(r["evals"][f"{t}/te"]["wall_s"] for t in TASKS) / 60 for r in runs if all(f"{t}/te" in r["evals"] for t in TASKS)]
        ol = [sum(r["evals"][f"{t}/open"]["wall_s"] for t in TASKS) / 60 for r in runs if all(f"{t}/open" in r["evals"] for t in TASKS)]
        cells = [
            LABELS[policy],
            ", ".join(str(t["steps"]) for t in tr),
            ", ".join(str(t["flat_step"]) for t in tr),
            ", ".join(f"{t['val_l1_best']:.4f} / {t['val_l1_final']:.4f}" for t in tr if t.get("val_l1_best") is not None),
            ", ".join("?" if t["wall_s"] is None else f"{t['wall_s'] / 60:.1f}" for t in tr),
            ", ".join(f"{t['step_seconds'] / 60:.1f}" for t in tr),
            ", ".join(f"{a:.1f} / {b:.1f}" for a, b in zip(te, ol)),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def render(results, policies):
    p = results["protocol"]
    out = [
        f"Joint training on both tasks ({p['demos_per_task']} + {p['demos_per_task']} expert episodes, {p['val_demos_per_task']} + {p['val_demos_per_task']} held out for the validation L1), "
        f"{p['steps']} steps at batch {p['batch_size']}, config {p['config']}; environment state {p['env_state']}.",
        f"Evaluation: {p['episodes']} episodes per task on seeds {p['eval_seed']}–{p['eval_seed'] + p['episodes'] - 1}. "
        "Return = per-step rewards summed over 400 steps; an episode stopped at success counts its remaining steps at reward 4. "
        "Success mean ± std: sample standard deviation across training seeds; pooled: all seeds' episodes with the 95 % Wilson interval.",
        "",
    ]
    for mode in MODES:
        out += [f"**{MODE_NAMES[mode]}**" + (f" (m = {p['temporal_ensemble']})" if mode == "te" else " (a new chunk every chunk-length steps)"), ""]
        out += table_rows(results, policies, mode) + [""]
    out += per_seed_rows(results, policies) + [""]
    for source, (what, stages) in ROUTING_SOURCES.items():
        out += [f"**Routing by stage** ({what}: " + ", ".join(stages) + ")", ""]
        out += routing_rows(results, policies, source) + [""]
    out += ["Dominant query vs expert phase along the replayed demonstrations:", ""] + agreement_rows(results, policies) + [""]
    out += ["**Cost**", ""] + cost_rows(results, policies) + [""]
    return "\n".join(out)


def run(args):
    os.makedirs(args.out, exist_ok=True)
    policies = args.policies.split(",")
    for p in policies:
        if p not in POLICIES:
            sys.exit(f"--policies: unknown policy '{p}' (expected {', '.join(POLICIES)})")
    seeds = list(range(args.train_seeds))
    results_path = os.path.join(args.out, "results.json")
    if args.report:
        # The table of whatever results.json holds, under its own protocol, every variant it has.
        if not os.path.exists(results_path):
            sys.exit(f"--report: {results_path} does not exist yet")
        with open(results_path) as f:
            results = json.load(f)
        policies = [p for p in POLICIES if any(r["policy"] == p for r in results["runs"].values())]
    else:
        results = load_results(results_path, protocol(args))
        ensure_demos(args)
        for seed in seeds:
            for policy in policies:
                if finished(results["runs"].get(run_name(policy, seed)), policy, args.steps):
                    continue
                checkpoint = train(args, policy, seed, results, results_path)
                evaluate_run(args, policy, seed, checkpoint, results, results_path)
                variant_curves(args, policy, results)
    table = render(results, policies)
    with open(os.path.join(args.out, "table.md"), "w") as f:
        f.write(table)
    print(table)


def add_parser(sub):
    j = sub.add_parser("joint", help="the paper's protocol: one policy per variant for both tasks, seeds, both execution modes, return, routing by stage (resumable)")
    j.add_argument("--maq", default="maq", help="the maq binary (default: maq on PATH)")
    j.add_argument("--out", default="runs/aloha-joint", help="working directory: demos, runs, results.json, table.md")
    j.add_argument("--policies", default="act,maq8", help="variants in the order to train them (act, maq4, maq8, maq16)")
    j.add_argument("--train-seeds", type=benchmark.positive_int, default=3, help="training seeds 0 … K−1; each seed trains every policy before the next seed starts")
    j.add_argument("--config", default="configs/act_aloha_state.json")
    j.add_argument("--demos", type=benchmark.positive_int, default=50, help="training episodes per task")
    j.add_argument("--val-demos", type=benchmark.positive_int, default=10, help="held-out episodes per task for the validation L1")
    j.add_argument("--steps", type=benchmark.positive_int, default=12000)
    j.add_argument("--batch-size", type=benchmark.positive_int, default=32)
    j.add_argument("--checkpoint-every", type=benchmark.positive_int, default=1000)
    j.add_argument("--val-every", type=benchmark.positive_int, default=500)
    j.add_argument("--val-stride", type=benchmark.positive_int, default=2)
    j.add_argument("--flat-tolerance", type=float, default=0.05, help="a run is flat from the first validation within this fraction of its best val L1")
    j.add_argument("--episodes", type=benchmark.positive_int, default=50)
    j.add_argument("--seed", type=int, default=0, help="first evaluation seed")
    j.add_argument("--temporal-ensemble", type=float, default=0.01, metavar="M")
    j.add_argument("--report", action="store_true", help="only render table.md from results.json (its protocol and all its variants; the other flags are ignored)")
    j.set_defaults(func=run)
    return j
