"""gym-aloha benchmark for `maq` policies: scripted demonstrations, served rollouts, the ACT vs MAQ-ACT table.

    benchmark.py demos --task transfer-cube|insertion --episodes N --seed S [--image HxW [--no-env-state]] --out F.mcap
    benchmark.py eval  --maq BIN --checkpoint DIR --task transfer-cube|insertion --episodes 50 --seed S
                       [--temporal-ensemble M | --n-action-steps K] [--json OUT]
    benchmark.py table --maq BIN [--out runs/aloha] ...   (the per-task study: demos → train → eval → table)
    benchmark.py joint --maq BIN [--out runs/aloha-joint] ...   (the paper's protocol: joint training, seeds,
                       both execution modes, return, routing by stage; see joint_study.py)
    benchmark.py serve-timing --maq BIN --checkpoint DIR [--requests 50]
    benchmark.py replay-routing --maq BIN --checkpoint DIR --task T [--episodes 10]   (MAQ gates per expert phase)

Seeds: episode i of `eval --seed S` uses object-pose seed S + i, exactly as
`gym.make(<gym id>).reset(seed=S + i)` would; episode i of `demos --seed S` uses 1,000,000 + S + i, so
demonstrations and evaluations never share an initial state (eval refuses seeds that would reach the
demonstration range).
"""

import argparse
import json
import math
import os
import signal
import subprocess
import sys
import time
import urllib.request

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
os.environ.setdefault("MUJOCO_GL", "egl")

import aloha_sim  # noqa: E402
import episodes_mcap  # noqa: E402

DEMO_SEED_BASE = 1_000_000
# Demonstrations the router is replayed along (replay-routing): the held-out ones of the joint study.
REPLAY_DEMO_SEED = 5000
FPS = 50


def parse_image(text):
    try:
        h, w = (int(v) for v in text.lower().split("x"))
        if h <= 0 or w <= 0:
            raise ValueError
    except ValueError:
        raise argparse.ArgumentTypeError(f"--image must be HxW with positive integers, e.g. 120x160, got '{text}'")
    return h, w


def positive_int(text):
    try:
        v = int(text)
    except ValueError:
        v = 0
    if v <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got '{text}'")
    return v


def progress(done, total, label, started):
    rate = done / max(time.time() - started, 1e-9)
    eta = (total - done) / rate if rate > 0 else 0
    print(f"\r{label}: {done}/{total} ({rate:.2f}/s, {eta:.0f} s left)", end="" if done < total else "\n", file=sys.stderr, flush=True)


# --- demos ------------------------------------------------------------------------------------------


def cmd_demos(args):
    spec = aloha_sim.TASKS[args.task]
    features = [("observation.state", "STATE", [14])]
    if args.joint and args.no_env_state:
        sys.exit("demos: --joint lays out the environment state for both tasks; it cannot go with --no-env-state")
    if not args.no_env_state:
        features.append(("observation.environment_state", "ENV", [aloha_sim.JOINT_ENV_STATE_DIM if args.joint else spec["env_state_dim"]]))
    if args.image:
        features.append(("observation.images.top", "VISUAL", [3, *args.image]))
    features.append(("action", "ACTION", [14]))
    kept, attempts, started = [], 0, time.time()
    seed = DEMO_SEED_BASE + args.seed
    while len(kept) < args.episodes:
        if attempts >= 2 * args.episodes + 10:
            sys.exit(f"demos: only {len(kept)} of {attempts} expert replays succeeded on {args.task}; giving up")
        demo = aloha_sim.record_demo(args.task, seed + attempts, camera=args.image)
        attempts += 1
        if demo["max_reward"] == aloha_sim.MAX_REWARD:
            env_state = aloha_sim.joint_env_state(args.task, demo["env_state"]) if args.joint else demo["env_state"]
            frames = {"observation.state": demo["state"], "observation.environment_state": env_state, "action": demo["action"]}
            if args.image:
                frames["observation.images.top"] = demo["top"]
            if args.max_frames:
                frames = {k: v[: args.max_frames] for k, v in frames.items()}
            kept.append({"task": spec["instruction"], "frames": frames})
        progress(len(kept), args.episodes, f"{args.task} demos", started)
    n = episodes_mcap.write_episodes(args.out, features, kept, FPS)
    summary = {"task": args.task, "episodes": n, "attempts": attempts, "failed": attempts - n, "frames": sum(len(ep["frames"]["action"]) for ep in kept), "seconds": round(time.time() - started, 1), "out": args.out}
    print(f"{args.task}: {n} expert episodes ({attempts - n} of {attempts} replays failed and were dropped), wrote {args.out} in {summary['seconds']} s")
    return summary


# --- eval -------------------------------------------------------------------------------------------


def wilson_interval(successes, n, z=1.959964):
    """95 % Wilson score interval for a binomial proportion."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


class Server:
    """`maq serve` as a subprocess on a free port: started, waited for (`GET /healthz`), stopped with SIGTERM."""

    def __init__(self, maq, checkpoint, execution_args):
        cmd = [maq, "serve", "--checkpoint", checkpoint, "--port", "0", "--quiet", *execution_args]
        env = {**os.environ, "RAYON_NUM_THREADS": os.environ.get("RAYON_NUM_THREADS", "1")}
        try:
            self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        except OSError as e:
            sys.exit(f"cannot start {maq}: {e}")
        line = self.proc.stdout.readline()
        if "ws://127.0.0.1:" not in line:
            self.proc.kill()
            err = self.proc.stderr.read().strip()
            sys.exit(f"maq serve did not start ({' '.join(cmd)}): {err or line.strip() or 'no output'}")
        self.port = int(line.split("ws://127.0.0.1:")[1].split()[0])
        deadline = time.time() + 30
        while True:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{self.port}/healthz", timeout=2) as r:
                    if r.status == 200:
                        break
            except OSError:
                pass
            if time.time() > deadline or self.proc.poll() is not None:
                self.stop()
                sys.exit(f"maq serve on port {self.port} never answered /healthz")
            time.sleep(0.05)

    def stop(self):
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        return self.proc.returncode


def policy_camera(inputs):
    """(H, W) of the policy's top camera, None without cameras; other cameras cannot be served by this env."""
    camera = None
    for name, shape in inputs.items():
        if name == "observation.images.top":
            camera = (int(shape[1]), int(shape[2]))
        elif name.startswith("observation.images."):
            sys.exit(f"the policy reads camera '{name}'; the gym-aloha benchmark renders only observation.images.top")
        elif name not in ("observation.state", "observation.environment_state"):
            sys.exit(f"the policy reads '{name}' {shape}, which the gym-aloha benchmark does not provide")
    return camera


def request(obs, inputs, camera, task=None, layout="task"):
    out = {"observation.state": np.asarray(obs["qpos"], dtype=np.float32)}
    if "observation.environment_state" in inputs:
        env_state = aloha_sim.joint_env_state(task, obs["env_state"]) if layout == "joint" else obs["env_state"]
        out["observation.environment_state"] = np.asarray(env_state, dtype=np.float32)
    if camera is not None:
        out["observation.images.top"] = obs["top"]  # uint8 (H, W, 3); the server scales and transposes it
    return out


def stage_label(max_reward_so_far):
    """The stage of a request: the highest reward level the episode has reached so far (see STAGES)."""
    return STAGES[int(max_reward_so_far)]


# Stage labels from gym-aloha's reward levels, named as the primitive both tasks share at that level:
# 0 nothing touched yet; 1 grasped (cube: the right gripper touches it; insertion: both grippers touch their
# object); 2 lifted (off the table); 3 the two meet (cube: the left gripper touches it; insertion: the peg
# touches the socket). Level 4 is success, after which the episode stops. The scripted experts go from 2 to 4
# in one step (the objects meet at the moment of success), so "meet" marks a first contact that missed.
STAGES = ["reach", "grasp", "lift-carry", "meet"]


def rollout(policy, env, seed, inputs, camera, max_steps, task=None, layout="task"):
    """One episode; stops early once reward 4 is reached (it cannot rise further, as gym-aloha terminates
    there too). Returns a dict: max reward, steps, the episode return (per-step rewards summed over
    `max_steps`; after an early stop at success the remaining steps count at reward 4), round-trip and infer
    ms per request, and per request with gates its step, stage and gates."""
    obs = env.reset(seed)
    max_reward, step, pending, total = 0.0, 0, [], 0.0
    round_trip, infer, routing = [], [], []
    first = True
    while step < max_steps:
        if not pending:
            req = request(obs, inputs, camera, task, layout)
            if first:
                req["reset"] = True  # a new episode: the server drops its temporal-ensemble history
                first = False
            t = time.perf_counter()
            reply = policy.infer(req)
            round_trip.append((time.perf_counter() - t) * 1e3)
            infer.append(float(reply.get("server_timing", {}).get("infer_ms", float("nan"))))
            if "gates" in reply:
                routing.append((step, stage_label(max_reward), [float(g) for g in reply["gates"]]))
            pending = list(np.asarray(reply["actions"], dtype=np.float64))
        obs, reward = env.step(pending.pop(0))
        step += 1
        total += reward
        max_reward = max(max_reward, reward)
        if max_reward >= aloha_sim.MAX_REWARD:
            total += aloha_sim.MAX_REWARD * (max_steps - step)
            break
    return {"max_reward": max_reward, "steps": step, "return": total, "round_trip": round_trip, "infer": infer, "routing": routing}


def stage_shares(routing_rows, num_queries, stages=None):
    """Per stage: the requests in it and the share of them each query dominated (argmax of the gates)."""
    out = {}
    for stage in stages or STAGES:
        dominant = [int(np.argmax(g)) for _, st, g in routing_rows if st == stage]
        if dominant:
            out[stage] = {"requests": len(dominant), "dominant_share": [dominant.count(k) / len(dominant) for k in range(num_queries)]}
    return out


def write_routing_csv(path, task, rows):
    """The requests' gates as a `maq inspect routing` trace: episode,step,task,stage,gate_0,… (atomically)."""
    n = len(rows[0][3]) if rows else 0
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        f.write(",".join(["episode", "step", "task", "stage"] + [f"gate_{k}" for k in range(n)]) + "\n")
        for episode, step, stage, gates in rows:
            f.write(f"{episode},{step},{task},{stage}," + ",".join(f"{g:.6g}" for g in gates) + "\n")
    os.replace(tmp, path)


def evaluate(maq, checkpoint, task, episodes, seed, execution_args, label=None, max_steps=aloha_sim.EPISODE_STEPS, trace=None):
    from openpi_client import websocket_client_policy

    if seed < 0 or seed + episodes > DEMO_SEED_BASE:
        sys.exit(f"eval seeds {seed}..{seed + episodes - 1} must lie in [0, {DEMO_SEED_BASE}): higher seeds are the demonstrations'")
    server = Server(maq, checkpoint, execution_args)
    started = time.time()
    try:
        policy = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=server.port)
        meta = policy.get_server_metadata()
        inputs = meta["inputs"]
        camera = policy_camera(inputs)
        env = aloha_sim.BenchmarkEnv(task, camera)
        spec = aloha_sim.TASKS[task]
        layout = "task"
        if "observation.environment_state" in inputs:
            try:
                layout = aloha_sim.env_state_layout(task, int(inputs["observation.environment_state"][0]))
            except ValueError as e:
                sys.exit(str(e))
        results, round_trip, infer, routing = [], [], [], []
        for i in range(episodes):
            ep = rollout(policy, env, seed + i, inputs, camera, max_steps, task, layout)
            results.append({"seed": seed + i, "max_reward": ep["max_reward"], "steps": ep["steps"], "return": ep["return"]})
            round_trip += ep["round_trip"]
            infer += ep["infer"]
            routing += [(i, step, stage, gates) for step, stage, gates in ep["routing"]]
            progress(i + 1, episodes, f"{task} eval", started)
    finally:
        code = server.stop()
    if code != 0:
        sys.exit(f"maq serve exited with status {code}: {server.proc.stderr.read().strip()}")
    rewards = [r["max_reward"] for r in results]
    returns = [r["return"] for r in results]
    successes = sum(r == aloha_sim.MAX_REWARD for r in rewards)
    lo, hi = wilson_interval(successes, episodes)
    queries = meta.get("queries", "fixed")
    summary = {
        "label": label or (f"MAQ-ACT (N = {meta.get('num_queries')})" if queries == "maq" else "ACT (fixed query)"),
        "task": task,
        "gym_id": spec["gym_id"],
        "checkpoint": meta.get("checkpoint", checkpoint),
        "queries": queries,
        "num_queries": meta.get("num_queries"),
        "execution": meta.get("execution"),
        "env_state_layout": layout if "observation.environment_state" in inputs else None,
        "camera": list(camera) if camera else None,
        "episodes": episodes,
        "seeds": [seed, seed + episodes - 1],
        "max_episode_steps": max_steps,
        "successes": successes,
        "success_rate": successes / episodes,
        "success_wilson95": [lo, hi],
        "mean_max_reward": float(np.mean(rewards)),
        "max_reward_histogram": [sum(int(r) == k for r in rewards) for k in range(aloha_sim.MAX_REWARD + 1)],
        "mean_return": float(np.mean(returns)),
        "return_note": f"per-step rewards summed over {max_steps} steps; an episode stopped at success counts its remaining steps at reward {aloha_sim.MAX_REWARD}",
        "requests": len(round_trip),
        "round_trip_ms_median": float(np.median(round_trip)),
        "infer_ms_median": float(np.nanmedian(infer)),
        "wall_s": round(time.time() - started, 1),
        "episodes_detail": results,
    }
    if routing:
        n = int(meta["num_queries"])
        dominant = [int(np.argmax(g)) for _, _, _, g in routing]
        summary["dominant_query_share"] = [dominant.count(k) / len(dominant) for k in range(n)]
        summary["stage_dominant_share"] = stage_shares([(s, st, g) for _, s, st, g in routing], n)
        summary["stage_note"] = "stage of a request = the highest reward level reached before it: " + ", ".join(f"{k} {name}" for k, name in enumerate(STAGES))
        if trace:
            write_routing_csv(trace, task, routing)
    return summary


def dominant_vs_stage(rows):
    """NMI I(q; s) / sqrt(H(q) H(s)) between the dominant query and the stage, and purity (the share of requests
    whose stage is the most common stage of their dominant query), as `maq inspect routing` reports them."""
    pairs = [(int(np.argmax(g)), st) for _, _, st, g in rows]
    n = len(pairs)
    if n == 0:
        return None
    from collections import Counter

    joint, q, st = Counter(pairs), Counter(p[0] for p in pairs), Counter(p[1] for p in pairs)
    mi = sum(c / n * math.log((c / n) / ((q[a] / n) * (st[b] / n))) for (a, b), c in joint.items())
    h = lambda counts: -sum(c / n * math.log(c / n) for c in counts.values())
    hq, hs = h(q), h(st)
    nmi = mi / math.sqrt(hq * hs) if hq > 0 and hs > 0 else 0.0
    purity = sum(max(c for (a, _), c in joint.items() if a == query) for query in q) / n
    return {"requests": n, "nmi": nmi, "purity": purity}


def replay_routing(maq, checkpoint, task, episodes, trace=None):
    """The router's gates along the scripted expert's own trajectories (the held-out demonstration seeds of
    `joint_study`, offset 5000): each step's observation is sent as a request (chunks are not executed) and
    its gates are labelled with the expert's waypoint phase (aloha_sim.EXPERT_PHASES)."""
    from openpi_client import websocket_client_policy

    server = Server(maq, checkpoint, [])
    started, rows, used, tried = time.time(), [], 0, 0
    try:
        policy = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=server.port)
        meta = policy.get_server_metadata()
        inputs = meta["inputs"]
        if meta.get("queries") != "maq":
            sys.exit("replay-routing: the policy does not route (fixed queries): there are no gates to record")
        if policy_camera(inputs) is not None:
            sys.exit("replay-routing: only state policies (the experts' demonstrations carry no camera here)")
        layout = aloha_sim.env_state_layout(task, int(inputs["observation.environment_state"][0])) if "observation.environment_state" in inputs else "task"
        while used < episodes:
            if tried >= 2 * episodes + 10:
                sys.exit(f"replay-routing: only {used} of {tried} expert replays succeeded on {task}")
            demo = aloha_sim.record_demo(task, DEMO_SEED_BASE + REPLAY_DEMO_SEED + tried)
            tried += 1
            if demo["max_reward"] != aloha_sim.MAX_REWARD:
                continue
            for t in range(len(demo["action"])):
                req = request({"qpos": demo["state"][t], "env_state": demo["env_state"][t]}, inputs, None, task, layout)
                reply = policy.infer(req)
                rows.append((used, t, aloha_sim.expert_phase(task, t), [float(g) for g in reply["gates"]]))
            used += 1
            progress(used, episodes, f"{task} replay", started)
    finally:
        server.stop()
    n = int(meta["num_queries"])
    if trace:
        write_routing_csv(trace, task, rows)
    return {
        "task": task,
        "checkpoint": meta.get("checkpoint", checkpoint),
        "episodes": used,
        "demo_seeds": [DEMO_SEED_BASE + REPLAY_DEMO_SEED, DEMO_SEED_BASE + REPLAY_DEMO_SEED + tried - 1],
        "requests": len(rows),
        "stage_note": "stage of a request = the scripted expert's waypoint phase at that step: " + ", ".join(aloha_sim.PHASE_NAMES),
        "stage_dominant_share": stage_shares([(st, ph, g) for _, st, ph, g in rows], n, aloha_sim.PHASE_NAMES),
        "dominant_vs_stage": dominant_vs_stage(rows),
        # How peaked the mixture is: 1/N for uniform gates, 1 for one query alone.
        "mean_max_gate": float(np.mean([max(g) for _, _, _, g in rows])),
        "wall_s": round(time.time() - started, 1),
    }


def cmd_replay_routing(args):
    summary = replay_routing(args.maq, args.checkpoint, args.task, args.episodes, args.trace)
    if args.json:
        write_json(args.json, summary)
    print(f"{summary['task']}: {summary['requests']} requests over {summary['episodes']} expert episodes; dominant query vs phase: NMI {summary['dominant_vs_stage']['nmi']:.3f}, purity {summary['dominant_vs_stage']['purity']:.3f}")
    print("| phase | requests | top query | its share |\n| --- | --- | --- | --- |")
    for phase, v in summary["stage_dominant_share"].items():
        top = int(np.argmax(v["dominant_share"]))
        print(f"| {phase} | {v['requests']} | q{top} | {v['dominant_share'][top]:.2f} |")


def markdown_header():
    return "| policy | task | success % (95% CI) | mean max reward | max reward 0/1/2/3/4 | mean return |\n| --- | --- | --- | --- | --- | --- |"


def markdown_row(s):
    lo, hi = s["success_wilson95"]
    hist = "/".join(str(c) for c in s["max_reward_histogram"])
    return f"| {s['label']} | {s['task']} | {100 * s['success_rate']:.1f} ({100 * lo:.1f}–{100 * hi:.1f}) | {s['mean_max_reward']:.2f} | {hist} | {s['mean_return']:.1f} |"


def execution_args(args):
    if args.n_action_steps is not None:
        return ["--n-action-steps", str(args.n_action_steps)]
    return ["--temporal-ensemble", str(args.temporal_ensemble)]


def write_json(path, value):
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(value, f, indent=1)
    os.replace(tmp, path)


def cmd_eval(args):
    summary = evaluate(args.maq, args.checkpoint, args.task, args.episodes, args.seed, execution_args(args), trace=args.trace)
    if args.json:
        write_json(args.json, summary)
    print(markdown_header())
    print(markdown_row(summary))
    print(f"{summary['requests']} requests: median round trip {summary['round_trip_ms_median']:.2f} ms, median infer {summary['infer_ms_median']:.2f} ms; {summary['wall_s']} s")
    return summary


# --- serve timing --------------------------------------------------------------------------------


def cmd_serve_timing(args):
    """Round trip vs the server's own `infer_ms` for real observations of the benchmark env."""
    from openpi_client import websocket_client_policy

    server = Server(args.maq, args.checkpoint, [])
    try:
        policy = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=server.port)
        inputs = policy.get_server_metadata()["inputs"]
        camera = policy_camera(inputs)
        env = aloha_sim.BenchmarkEnv(args.task, camera)
        obs = env.reset(args.seed)
        req = request(obs, inputs, camera)
        rows = []
        for i in range(args.warmup + args.requests):
            t = time.perf_counter()
            reply = policy.infer(req)
            rt = (time.perf_counter() - t) * 1e3
            timing = reply["server_timing"]
            if i >= args.warmup:
                rows.append((rt, timing["infer_ms"], timing["decode_ms"]))
    finally:
        server.stop()
    rt, infer, decode = (np.array(c) for c in zip(*rows))
    over = rt - infer
    print(f"{args.requests} requests (after {args.warmup} warm-up), observation: {', '.join(f'{k} {tuple(np.shape(v))} {np.asarray(v).dtype}' for k, v in req.items())}")
    print("| ms | median | p90 | mean |\n| --- | --- | --- | --- |")
    for name, v in [("round trip", rt), ("server infer_ms", infer), ("server decode_ms", decode), ("round trip − infer_ms", over)]:
        print(f"| {name} | {np.median(v):.2f} | {np.percentile(v, 90):.2f} | {np.mean(v):.2f} |")


# --- table: the whole study ---------------------------------------------------------------------


POLICIES = {"act": ("fixed", None), "maq4": ("maq", 4), "maq8": ("maq", 8), "maq16": ("maq", 16)}
PAPER_TABLE1 = {  # MAQ paper, Table 1 (temporal ensemble): success rate, mean ± deviation
    "act": {"insertion": "0.50 ± 0.02", "transfer-cube": "1.00 ± 0.00"},
    "maq4": {"insertion": "0.58 ± 0.03", "transfer-cube": "1.00 ± 0.00"},
    "maq8": {"insertion": "0.73 ± 0.01", "transfer-cube": "0.99 ± 0.01"},
    "maq16": {"insertion": "0.57 ± 0.01", "transfer-cube": "1.00 ± 0.00"},
}
LABELS = {"act": "ACT (fixed query)", "maq4": "MAQ-ACT (N = 4)", "maq8": "MAQ-ACT (N = 8)", "maq16": "MAQ-ACT (N = 16)"}


def run_name(task, policy, train_seed):
    return f"{task}-{'fixed' if policy == 'act' else policy}" + (f"-s{train_seed}" if train_seed else "")


def training_cost(run_dir, steps_wanted):
    """(steps, seconds) from the run's metrics.csv: steps trained up to `steps_wanted` and the sum of their
    per-step times (a run launched for more steps and stopped later counts only its first `steps_wanted`)."""
    path = os.path.join(run_dir, "metrics.csv")
    with open(path) as f:
        header = f.readline().strip().split(",")
        col = header.index("seconds")
        steps, seconds = 0, 0.0
        for line in f:
            fields = line.strip().split(",")
            if int(fields[0]) >= steps_wanted:
                break
            steps, seconds = int(fields[0]) + 1, seconds + float(fields[col])  # steps count from 0
    return steps, seconds


def train_command(args, policy, train_seed, run_dir, data_flags, checkpoint_every=1000):
    """The `maq train` command of one run (`data_flags`: its --dataset / --val-* flags); resumes a started run."""
    queries, n = POLICIES[policy]
    cmd = [args.maq, "train", "--queries", queries, "--config", args.config, "--out", run_dir, "--steps", str(args.steps), "--batch-size", str(args.batch_size), "--seed", str(train_seed), "--checkpoint-every", str(checkpoint_every)]
    cmd += data_flags
    if n:
        cmd += ["--num-queries", str(n)]
    if os.path.exists(os.path.join(run_dir, "checkpoints", "LATEST")):
        cmd.append("--resume")
    return cmd


def cmd_table(args):
    os.makedirs(args.out, exist_ok=True)
    tasks, policies = args.tasks.split(","), args.policies.split(",")
    for t in tasks:
        if t not in aloha_sim.TASKS:
            sys.exit(f"--tasks: unknown task '{t}' (expected {', '.join(aloha_sim.TASKS)})")
    for p in policies:
        if p not in POLICIES:
            sys.exit(f"--policies: unknown policy '{p}' (expected {', '.join(POLICIES)})")
    # 1. demonstrations (skipped when the file exists)
    for task in tasks:
        path = os.path.join(args.out, f"demos-{task}.mcap")
        if not os.path.exists(path):
            cmd_demos(argparse.Namespace(task=task, episodes=args.demos, seed=0, image=None, no_env_state=False, max_frames=None, joint=False, out=path))
    # 2. training, `--jobs` runs at a time (finished runs are skipped, cut ones resumed)
    runs = [(task, policy, s) for policy in policies for task in tasks for s in range(args.train_seeds)]
    todo = []
    for task, policy, s in runs:
        run_dir = os.path.join(args.out, run_name(task, policy, s))
        if not os.path.isdir(os.path.join(run_dir, "checkpoints", f"step_{args.steps:08d}")):
            todo.append((run_dir, train_command(args, policy, s, run_dir, ["--dataset", os.path.join(args.out, f"demos-{task}.mcap")])))
    env = {**os.environ, "RAYON_NUM_THREADS": os.environ.get("RAYON_NUM_THREADS", "1")}
    running = []
    while todo or running:
        while todo and len(running) < args.jobs:
            run_dir, cmd = todo.pop(0)
            os.makedirs(run_dir, exist_ok=True)
            print("training:", " ".join(cmd), file=sys.stderr, flush=True)
            log = open(run_dir + ".train.log", "a")
            running.append((run_dir, subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env), log))
        time.sleep(2)
        for item in list(running):
            run_dir, proc, log = item
            if proc.poll() is not None:
                log.close()
                running.remove(item)
                if proc.returncode != 0:
                    sys.exit(f"training {run_dir} failed (status {proc.returncode}); see {run_dir}.train.log")
    # 3. evaluation (an existing eval.json for the same protocol is reused)
    results = []
    for task, policy, s in runs:
        run_dir = os.path.join(args.out, run_name(task, policy, s))
        eval_path = os.path.join(run_dir, "eval.json")
        protocol = {"episodes": args.episodes, "seeds": [args.seed, args.seed + args.episodes - 1], "execution": f"temporal_ensemble (m = {args.temporal_ensemble})"}
        summary = None
        if os.path.exists(eval_path):
            with open(eval_path) as f:
                old = json.load(f)
            if all(old.get(k) == v for k, v in protocol.items()):
                summary = old
        if summary is None:
            checkpoint = os.path.join(run_dir, "checkpoints", f"step_{args.steps:08d}")
            summary = evaluate(args.maq, checkpoint, task, args.episodes, args.seed, ["--temporal-ensemble", str(args.temporal_ensemble)], label=LABELS[policy])
            write_json(eval_path, summary)
        summary["policy"], summary["train_seed"] = policy, s
        summary["train_steps"], summary["train_seconds"] = training_cost(run_dir, args.steps)
        results.append(summary)
    write_json(os.path.join(args.out, "results.json"), results)
    table = render_table(results, tasks, policies, args)
    with open(os.path.join(args.out, "table.md"), "w") as f:
        f.write(table)
    print(table)


def render_table(results, tasks, policies, args):
    """One row per policy: per task success % (95 % Wilson CI), mean max reward and the max-reward histogram
    (pooled over training seeds), the paper's Table 1 success, and each run's training cost."""
    lines = [f"{args.episodes} evaluation episodes per task (seeds {args.seed}–{args.seed + args.episodes - 1}), temporal ensembling m = {args.temporal_ensemble}, {args.train_seeds} training seed(s), config {args.config}, {args.steps} steps at batch {args.batch_size}.", ""]
    head = ["policy"]
    for t in tasks:
        head += [f"{t} success % (95% CI)", f"{t} mean max reward", f"{t} max reward 0/1/2/3/4"]
    head += ["paper Table 1 success (" + " / ".join(tasks) + ")", "training s (" + " / ".join(tasks) + ")"]
    lines += ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for policy in policies:
        cells, costs = [LABELS[policy]], []
        for task in tasks:
            rs = [r for r in results if r["policy"] == policy and r["task"] == task]
            succ, n = sum(r["successes"] for r in rs), sum(r["episodes"] for r in rs)
            lo, hi = wilson_interval(succ, n)
            hist = [sum(r["max_reward_histogram"][k] for r in rs) for k in range(aloha_sim.MAX_REWARD + 1)]
            mean_reward = sum(r["mean_max_reward"] * r["episodes"] for r in rs) / n
            cells += [f"{100 * succ / n:.1f} ({100 * lo:.1f}–{100 * hi:.1f})", f"{mean_reward:.2f}", "/".join(map(str, hist))]
            costs.append(", ".join(f"{r['train_seconds']:.0f}" for r in rs))
        cells += [" / ".join(PAPER_TABLE1[policy][t] for t in tasks), " / ".join(costs)]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="command", required=True)

    d = sub.add_parser("demos", help="scripted expert demonstrations as a maq MCAP episode file")
    d.add_argument("--task", required=True, choices=list(aloha_sim.TASKS))
    d.add_argument("--episodes", type=positive_int, default=50, help="successful episodes to keep (default 50)")
    d.add_argument("--seed", type=int, default=0, help="first demonstration seed offset (poses use 1,000,000 + seed + i)")
    d.add_argument("--image", type=parse_image, default=None, help="also record the top camera at HxW (e.g. 480x640); default: none")
    d.add_argument("--no-env-state", action="store_true", help="leave out observation.environment_state (the object poses): for image-based policies")
    d.add_argument("--max-frames", type=int, default=None, help="keep only each episode's first frames (tiny files for pipeline checks)")
    d.add_argument("--joint", action="store_true", help=f"the environment state in the layout of a policy for both tasks: object state zero-padded to {aloha_sim.OBJECT_STATE_DIM} + task one-hot ({aloha_sim.JOINT_ENV_STATE_DIM} in all)")
    d.add_argument("--out", required=True, help="MCAP file to write (atomically)")
    d.set_defaults(func=cmd_demos)

    e = sub.add_parser("eval", help="roll out a policy served by `maq serve` in the benchmark env")
    e.add_argument("--maq", default="maq", help="the maq binary (default: maq on PATH)")
    e.add_argument("--checkpoint", required=True, help="a policy directory or a `maq train --out` directory (its newest checkpoint)")
    e.add_argument("--task", required=True, choices=list(aloha_sim.TASKS))
    e.add_argument("--episodes", type=positive_int, default=50)
    e.add_argument("--seed", type=int, default=0, help="episode i uses seed S + i, as gym's reset(seed=S + i)")
    ex = e.add_mutually_exclusive_group()
    ex.add_argument("--temporal-ensemble", type=float, default=0.01, metavar="M", help="ACT's temporal ensembling, w_i = exp(-M i) (default 0.01)")
    ex.add_argument("--n-action-steps", type=positive_int, default=None, metavar="K", help="execute K actions of each chunk open loop instead")
    e.add_argument("--json", default=None, help="write the results (and every episode's max reward) here")
    e.add_argument("--trace", default=None, help="MAQ policies: write every request's gates and stage as a routing trace CSV (for `maq inspect routing`)")
    e.set_defaults(func=cmd_eval)

    rr = sub.add_parser("replay-routing", help="MAQ policies: the gates along the scripted expert's trajectories, per expert phase")
    rr.add_argument("--maq", default="maq")
    rr.add_argument("--checkpoint", required=True)
    rr.add_argument("--task", required=True, choices=list(aloha_sim.TASKS))
    rr.add_argument("--episodes", type=positive_int, default=10, help="expert episodes (demo seeds 1,005,000 + i: the joint study's held-out ones)")
    rr.add_argument("--json", default=None)
    rr.add_argument("--trace", default=None, help="write the gates and phases as a routing trace CSV (for `maq inspect routing`)")
    rr.set_defaults(func=cmd_replay_routing)

    st = sub.add_parser("serve-timing", help="time `maq serve` with a real observation: round trip vs the server's infer_ms")
    st.add_argument("--maq", default="maq")
    st.add_argument("--checkpoint", required=True)
    st.add_argument("--task", default="insertion", choices=list(aloha_sim.TASKS))
    st.add_argument("--requests", type=positive_int, default=50)
    st.add_argument("--warmup", type=int, default=3)
    st.add_argument("--seed", type=int, default=0)
    st.set_defaults(func=cmd_serve_timing)

    t = sub.add_parser("table", help="the whole study: demos → train ACT and MAQ-ACT N = 4/8/16 → eval → table.md (skips finished work)")
    t.add_argument("--maq", default="maq", help="the maq binary (default: maq on PATH)")
    t.add_argument("--out", default="runs/aloha", help="working directory: demos, runs, eval.json, results.json, table.md")
    t.add_argument("--tasks", default="transfer-cube,insertion")
    t.add_argument("--policies", default="act,maq4,maq8,maq16")
    t.add_argument("--config", default="configs/act_aloha_state.json", help="ACT architecture (default: the CPU-feasible state + object-state config)")
    t.add_argument("--demos", type=int, default=50, help="expert episodes per task")
    t.add_argument("--steps", type=int, default=3000)
    t.add_argument("--batch-size", type=int, default=32)
    t.add_argument("--train-seeds", type=int, default=1, help="training seeds per policy and task (0, 1, ...)")
    t.add_argument("--jobs", type=int, default=2, help="training runs at a time (each single-threaded)")
    t.add_argument("--episodes", type=positive_int, default=50)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--temporal-ensemble", type=float, default=0.01, metavar="M")
    t.set_defaults(func=cmd_table)

    import joint_study  # the paper's protocol (imports this module, so not at the top)

    joint_study.add_parser(sub)

    args = ap.parse_args(argv)
    args.func(args)


if __name__ == "__main__":
    main()
