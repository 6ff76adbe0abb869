"""gym-aloha benchmark for `maq` policies: scripted demonstrations, served rollouts, the ACT vs MAQ-ACT table.

    benchmark.py demos --task transfer-cube|insertion --episodes N --seed S [--image HxW] --out F.mcap
    benchmark.py eval  --maq BIN --checkpoint DIR --task transfer-cube|insertion --episodes 50 --seed S
                       [--temporal-ensemble M | --n-action-steps K] [--json OUT]
    benchmark.py table --maq BIN [--out runs/aloha] ...   (the whole study: demos → train → eval → table)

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
FPS = 50


def parse_image(text):
    try:
        h, w = (int(v) for v in text.lower().split("x"))
        if h <= 0 or w <= 0:
            raise ValueError
    except ValueError:
        raise argparse.ArgumentTypeError(f"--image must be HxW with positive integers, e.g. 120x160, got '{text}'")
    return h, w


def progress(done, total, label, started):
    rate = done / max(time.time() - started, 1e-9)
    eta = (total - done) / rate if rate > 0 else 0
    print(f"\r{label}: {done}/{total} ({rate:.2f}/s, {eta:.0f} s left)", end="" if done < total else "\n", file=sys.stderr, flush=True)


# --- demos ------------------------------------------------------------------------------------------


def cmd_demos(args):
    spec = aloha_sim.TASKS[args.task]
    features = [("observation.state", "STATE", [14]), ("observation.environment_state", "ENV", [spec["env_state_dim"]])]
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
            frames = {"observation.state": demo["state"], "observation.environment_state": demo["env_state"], "action": demo["action"]}
            if args.image:
                frames["observation.images.top"] = demo["top"]
            kept.append({"task": spec["instruction"], "frames": frames})
        progress(len(kept), args.episodes, f"{args.task} demos", started)
    n = episodes_mcap.write_episodes(args.out, features, kept, FPS)
    summary = {"task": args.task, "episodes": n, "attempts": attempts, "failed": attempts - n, "frames": n * aloha_sim.EPISODE_STEPS, "seconds": round(time.time() - started, 1), "out": args.out}
    print(f"{args.task}: {n} expert episodes ({attempts - n} of {attempts} replays failed and were dropped), wrote {args.out} in {summary['seconds']} s")
    return summary


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="command", required=True)

    d = sub.add_parser("demos", help="scripted expert demonstrations as a maq MCAP episode file")
    d.add_argument("--task", required=True, choices=list(aloha_sim.TASKS))
    d.add_argument("--episodes", type=int, default=50, help="successful episodes to keep (default 50)")
    d.add_argument("--seed", type=int, default=0, help="first demonstration seed offset (poses use 1,000,000 + seed + i)")
    d.add_argument("--image", type=parse_image, default=None, help="also record the top camera at HxW (e.g. 480x640); default: none")
    d.add_argument("--out", required=True, help="MCAP file to write (atomically)")
    d.set_defaults(func=cmd_demos)

    args = ap.parse_args(argv)
    args.func(args)


if __name__ == "__main__":
    main()
