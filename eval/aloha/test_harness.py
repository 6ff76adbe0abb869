"""Checks of the gym-aloha harness, run by hand with the venv (CI does not install MuJoCo):

- the scripted experts succeed (max reward 4 in the joint-space benchmark env) on a few seeds of both tasks,
  and the recorded demonstration is what the replay saw (first state = the env's reset state, 400 frames);
- the seed → object pose mapping is gym-aloha's own (`gym.make(...).reset(seed)` puts the objects where
  `BenchmarkEnv.reset(seed)` does), and the benchmark env's reward is the task's;
- `benchmark.py demos` writes an MCAP file that `maq data info` reads with the right features and frames,
  with and without the top camera;
- `maq train` runs a few steps on it, and `benchmark.py eval` rolls the result out through `maq serve`
  (a short served rollout: JSON with a histogram that sums to the episode count).

    .venv-sim/bin/python eval/aloha/test_harness.py --maq target/release/maq

It prints one line per check and `N passed, 0 failed`; the exit status is non-zero on any failure.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
os.environ.setdefault("MUJOCO_GL", "egl")

import aloha_sim  # noqa: E402
import benchmark  # noqa: E402

RESULTS = {"passed": 0, "failed": 0}
BENCHMARK = os.path.join(HERE, "benchmark.py")
REPO = os.path.dirname(os.path.dirname(HERE))


def check(name, ok, detail=""):
    RESULTS["passed" if ok else "failed"] += 1
    print(f"{'ok  ' if ok else 'FAIL'} {name}{': ' + detail if detail and not ok else ''}", flush=True)


def run(cmd):
    p = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, env={**os.environ, "RAYON_NUM_THREADS": "1"})
    return p.returncode, p.stdout, p.stderr


def raises(f):
    try:
        f()
    except ValueError:
        return True
    return False


class ReplayPolicy:
    """Stands in for the websocket client: replies to each request with the next expert action and gates that
    name no query in particular (so that every request is recorded with its stage)."""

    def __init__(self, actions):
        self.actions, self.i = actions, 0

    def infer(self, request):
        action = self.actions[self.i]
        self.i += 1
        return {"actions": action[None], "gates": [0.5, 0.5]}


def replay_rewards(task, actions):
    env = aloha_sim.BenchmarkEnv(task)
    env.reset(2_000_000)
    return [env.step(a)[1] for a in actions]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--maq", default="maq")
    ap.add_argument("--seeds", type=int, default=3, help="expert seeds per task (default 3)")
    args = ap.parse_args()

    for task in aloha_sim.TASKS:
        for seed in range(args.seeds):
            demo = aloha_sim.record_demo(task, 2_000_000 + seed)
            check(f"{task} expert succeeds on seed {seed}", demo["max_reward"] == aloha_sim.MAX_REWARD, f"max reward {demo['max_reward']}")
        env = aloha_sim.BenchmarkEnv(task)
        obs = env.reset(7)
        check(f"{task} demo starts at the env's reset state", np.allclose(demo["state"][0], aloha_sim.BenchmarkEnv(task).reset(2_000_000 + args.seeds - 1)["qpos"]))
        check(f"{task} demo shapes", demo["state"].shape == (400, 14) and demo["action"].shape == (400, 14) and demo["env_state"].shape == (400, aloha_sim.TASKS[task]["env_state_dim"]), str({k: getattr(v, "shape", v) for k, v in demo.items()}))
        # gym-aloha's own env, same seed: the same object pose, and standing still earns reward 0.
        import gymnasium as gym
        import gym_aloha  # noqa: F401  (registers the envs)

        genv = gym.make(aloha_sim.TASKS[task]["gym_id"], obs_type="pixels_agent_pos", max_episode_steps=aloha_sim.EPISODE_STEPS)
        gobs, _ = genv.reset(seed=7)
        gym_objects = genv.unwrapped._env.physics.data.qpos[16:].copy()
        check(f"{task} seed 7: object pose and agent_pos equal gym-aloha's", np.allclose(gym_objects, obs["env_state"]) and np.allclose(gobs["agent_pos"], obs["qpos"]), f"{gym_objects} vs {obs['env_state']}")
        _, reward = env.step(obs["qpos"])
        check(f"{task} reward of standing still is 0", reward == 0.0, f"{reward}")

    # The joint layout: the object state zero-padded to 14, then the task one-hot.
    cube = aloha_sim.joint_env_state("transfer-cube", np.arange(7.0))
    ins = aloha_sim.joint_env_state("insertion", np.arange(14.0) + 1)
    check("joint layout of transfer-cube", cube.shape == (16,) and np.array_equal(cube[:7], np.arange(7.0)) and not cube[7:14].any() and list(cube[14:]) == [1, 0], str(cube))
    check("joint layout of insertion", np.array_equal(ins[:14], np.arange(14.0) + 1) and list(ins[14:]) == [0, 1], str(ins))
    check("joint layout refuses another task's width", raises(lambda: aloha_sim.joint_env_state("insertion", np.zeros(7))))
    check("layout of a policy's environment state by width", aloha_sim.env_state_layout("insertion", 14) == "task" and aloha_sim.env_state_layout("transfer-cube", 16) == "joint" and raises(lambda: aloha_sim.env_state_layout("transfer-cube", 14)))

    # The episode return and the stages, on the expert's own actions served by a stand-in policy.
    for task in aloha_sim.TASKS:
        actions = aloha_sim.expert_joint_trajectory(task, 2_000_000, 2_000_000)
        ep = benchmark.rollout(ReplayPolicy(actions), aloha_sim.BenchmarkEnv(task), 2_000_000, {"observation.state": [14]}, None, aloha_sim.EPISODE_STEPS, task)
        rewards = replay_rewards(task, actions[: ep["steps"]])
        want = sum(rewards) + aloha_sim.MAX_REWARD * (aloha_sim.EPISODE_STEPS - ep["steps"])
        check(f"{task}: return = rewards summed + 4 per step left after success", ep["max_reward"] == aloha_sim.MAX_REWARD and ep["steps"] < aloha_sim.EPISODE_STEPS and abs(ep["return"] - want) < 1e-9, f"{ep['return']} vs {want}, {ep['steps']} steps")
        stages = [st for _, st, _ in ep["routing"]]
        order = [benchmark.STAGES.index(st) for st in stages]
        # The expert's objects meet at the step of success (reward 2 → 4), so "meet" (3) shows only in rollouts
        # whose first contact misses (cube dropped by the left hand, peg on the socket but not the pin).
        check(f"{task}: stages run reach → grasp → lift-carry, never back", order == sorted(order) and set(stages) == {"reach", "grasp", "lift-carry"}, str(sorted(set(stages))))

    with tempfile.TemporaryDirectory() as tmp:
        for task, image in [("transfer-cube", None), ("insertion", "24x32")]:
            out = os.path.join(tmp, f"{task}.mcap")
            cmd = [sys.executable, BENCHMARK, "demos", "--task", task, "--episodes", "2", "--out", out] + (["--image", image] if image else [])
            code, _, err = run(cmd)
            check(f"demos {task}{' with camera' if image else ''} exits 0", code == 0, err[-500:])
            code, info, err = run([args.maq, "data", "info", out])
            env_dim = aloha_sim.TASKS[task]["env_state_dim"]
            want = ["2 episodes, 800 frames at 50 fps", "observation.state (State [14])", f"observation.environment_state (Env [{env_dim}])", "action (Action [14])"]
            if image:
                want.append("observation.images.top (Visual [3, 24, 32])")
            missing = [w for w in want if w not in info]
            check(f"maq data info reads the {task} MCAP", code == 0 and not missing, f"missing {missing}; {info[:400]} {err[-300:]}")

        out = os.path.join(tmp, "transfer-cube.mcap")
        run_dir = os.path.join(tmp, "run")
        code, _, err = run([args.maq, "train", "--queries", "maq", "--num-queries", "4", "--dataset", out, "--config", "configs/act_aloha_state.json", "--out", run_dir, "--steps", "3", "--batch-size", "4"])
        check("maq train on the demos", code == 0, err[-500:])
        result = os.path.join(tmp, "eval.json")
        code, stdout, err = run([sys.executable, BENCHMARK, "eval", "--maq", args.maq, "--checkpoint", run_dir, "--task", "transfer-cube", "--episodes", "2", "--seed", "0", "--json", result])
        check("benchmark.py eval through maq serve exits 0", code == 0, err[-500:])
        if code == 0:
            with open(result) as f:
                s = json.load(f)
            check("eval JSON: 2 episodes, histogram sums to 2, gates seen", s["episodes"] == 2 and sum(s["max_reward_histogram"]) == 2 and len(s.get("dominant_query_share", [])) == 4, json.dumps(s)[:400])
            check("eval prints a Markdown row", "| MAQ-ACT (N = 4) | transfer-cube |" in stdout, stdout[:300])
        code, _, err = run([sys.executable, BENCHMARK, "eval", "--maq", args.maq, "--checkpoint", run_dir, "--task", "insertion", "--episodes", "1"])
        check("eval refuses a policy whose environment state does not fit the task", code != 0 and "environment state" in err, err[-300:])
        code, _, err = run([sys.executable, BENCHMARK, "eval", "--maq", args.maq, "--checkpoint", run_dir, "--task", "transfer-cube", "--episodes", "2", "--seed", "999999"])
        check("eval refuses seeds in the demonstrations' range", code != 0 and "demonstrations" in err, err[-300:])

        # One policy for both tasks: joint demos, trained on both files, served on each task.
        joint = []
        for task in aloha_sim.TASKS:
            out = os.path.join(tmp, f"joint-{task}.mcap")
            code, _, err = run([sys.executable, BENCHMARK, "demos", "--task", task, "--joint", "--episodes", "1", "--max-frames", "60", "--out", out])
            code, info, err = run([args.maq, "data", "info", out]) if code == 0 else (code, "", err)
            check(f"demos --joint {task}: a 16-d environment state", code == 0 and "observation.environment_state (Env [16])" in info, info[:300] + err[-300:])
            joint.append(out)
        run_dir = os.path.join(tmp, "joint-run")
        code, _, err = run([args.maq, "train", "--queries", "maq", "--num-queries", "4", "--dataset", joint[0], "--dataset", joint[1], "--val-dataset", joint[1], "--val-every", "2", "--config", "configs/act_aloha_state.json", "--out", run_dir, "--steps", "3", "--batch-size", "4"])
        check("maq train on both tasks' joint demos", code == 0, err[-500:])
        for task in aloha_sim.TASKS:
            result, trace = os.path.join(tmp, f"joint-{task}.json"), os.path.join(tmp, f"joint-{task}.csv")
            code, _, err = run([sys.executable, BENCHMARK, "eval", "--maq", args.maq, "--checkpoint", run_dir, "--task", task, "--episodes", "1", "--json", result, "--trace", trace])
            ok = code == 0
            if ok:
                with open(result) as f:
                    s = json.load(f)
                ok = s["env_state_layout"] == "joint" and s["mean_return"] >= 0 and "stage_dominant_share" in s
                code, _, err = run([args.maq, "inspect", "routing", "--trace", trace, "--out", os.path.join(tmp, f"plots-{task}")])
                ok = ok and code == 0
            check(f"the joint policy is served on {task} (joint layout, return, stages, a trace maq inspect reads)", ok, err[-500:])

    print(f"{RESULTS['passed']} passed, {RESULTS['failed']} failed")
    sys.exit(1 if RESULTS["failed"] else 0)


if __name__ == "__main__":
    main()
