"""openpi's own client (openpi-client 0.1.2, PyPI) against `maq serve`.

Checks, with the real `openpi_client.websocket_client_policy.WebsocketClientPolicy`:
- the metadata frame (`get_server_metadata()`), the reply's `actions` (float32, (chunk, A)), `gates` for a
  MAQ policy and `server_timing.infer_ms`;
- openpi's ALOHA layout (`state`, `images: {cam_high: uint8 HWC}`) and LeRobot's feature names give the same
  chunk, and it equals the chunk the same server returns again (deterministic);
- `ActionChunkBroker(policy, action_horizon)` replays the chunk row by row (and passes `gates` through);
- a wrong image size (or, for a policy without cameras, state size) comes back as the client's RuntimeError
  naming the key and the shapes, and the server keeps serving a fresh client;
- `GET /healthz` answers 200.

Run (from the repository root; the venv is local and ignored by git):

    python3 -m venv .venv-openpi && .venv-openpi/bin/pip install openpi-client==0.1.2 typing_extensions
    cargo build --release
    .venv-openpi/bin/python eval/aloha/test_openpi_client.py --checkpoint DIR [--maq target/release/maq]

(openpi-client 0.1.2 imports typing_extensions without declaring it.) DIR is any policy directory `maq serve` loads, e.g. the MAQ-ACT of `maq demo --quick --out runs/demo`
(`runs/demo/maq/...`). The script starts `maq serve --port 0` itself, reads the policy's inputs from the
metadata, builds random observations of those shapes and stops the server with SIGTERM at the end (checking
that it exits 0). It prints one line per check and `N passed, 0 failed`; the exit status is non-zero on any
failure.
"""

import argparse
import os
import signal
import subprocess
import sys
import time
import urllib.request

import numpy as np
from openpi_client import action_chunk_broker, websocket_client_policy

RESULTS = {"passed": 0, "failed": 0}


def check(name, ok, detail=""):
    RESULTS["passed" if ok else "failed"] += 1
    print(f"{'ok  ' if ok else 'FAIL'} {name}{': ' + detail if detail and not ok else ''}", flush=True)


def start_server(maq, checkpoint):
    proc = subprocess.Popen(
        [maq, "serve", "--checkpoint", checkpoint, "--port", "0", "--quiet"],
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "RAYON_NUM_THREADS": os.environ.get("RAYON_NUM_THREADS", "1")},
    )
    line = proc.stdout.readline()
    if "ws://" not in line:
        proc.kill()
        sys.exit(f"maq serve did not start: {line!r}")
    port = int(line.split("ws://127.0.0.1:")[1].split()[0])
    proc.stdout.readline()  # the metadata line
    return proc, port


def observations(inputs, rng):
    """The same random observation in openpi's ALOHA layout and with LeRobot's names."""
    openpi, lerobot = {"images": {}}, {}
    for name, shape in inputs.items():
        if name.startswith("observation.images."):
            c, h, w = shape
            hwc = rng.integers(0, 256, size=(h, w, c), dtype=np.uint8)
            cam = name[len("observation.images."):]
            openpi["images"]["cam_high" if cam == "top" else cam] = hwc
            lerobot[name] = (np.transpose(hwc, (2, 0, 1)).astype(np.float32) / 255.0).astype(np.float32)
        else:
            v = rng.normal(size=shape).astype(np.float32)
            openpi["state" if name == "observation.state" else name] = v.astype(np.float64)  # gym-aloha's agent_pos is float64
            lerobot[name] = v
    return openpi, lerobot


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--maq", default="target/release/maq")
    args = ap.parse_args()
    proc, port = start_server(args.maq, args.checkpoint)
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=10) as r:
            check("GET /healthz is 200", r.status == 200)

        policy = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=port)
        meta = policy.get_server_metadata()
        check("metadata frame", isinstance(meta, dict) and "chunk_size" in meta and "inputs" in meta, repr(meta))
        chunk, action_dim, routed = meta["chunk_size"], meta["action_dim"], meta["queries"] == "maq"
        openpi_obs, lerobot_obs = observations(meta["inputs"], np.random.default_rng(0))

        t = time.perf_counter()
        a = policy.infer(openpi_obs)
        rt_ms = (time.perf_counter() - t) * 1e3
        actions = a["actions"]
        check("actions float32 (chunk, A)", isinstance(actions, np.ndarray) and actions.dtype == np.float32 and actions.shape == (chunk, action_dim), f"{type(actions)} {getattr(actions, 'shape', None)}")
        check("server_timing.infer_ms", 0 < a["server_timing"]["infer_ms"] <= rt_ms, repr(a["server_timing"]))
        if routed:
            gates = np.asarray(a["gates"])
            check("gates (N,) sum to 1", gates.shape == (meta["num_queries"],) and abs(gates.sum() - 1) < 1e-4, repr(a.get("gates")))
        else:
            check("no gates for a fixed-query policy", "gates" not in a)

        b = policy.infer(lerobot_obs)
        check("LeRobot names give the same chunk as openpi's layout", np.allclose(b["actions"], actions, atol=1e-5), f"max diff {np.abs(b['actions'] - actions).max()}")
        check("prev_total_ms from the second request on", "prev_total_ms" in b["server_timing"])

        horizon = min(5, chunk)
        broker = action_chunk_broker.ActionChunkBroker(policy, action_horizon=horizon)
        steps = [broker.infer(openpi_obs) for _ in range(horizon + 1)]
        check("ActionChunkBroker replays the chunk row by row", all(np.allclose(s["actions"], actions[i % horizon], atol=1e-5) for i, s in enumerate(steps)))
        if routed:
            check("ActionChunkBroker passes the gates through", all(np.allclose(s["gates"], a["gates"], atol=1e-5) for s in steps))

        # A wrong image size, or for a policy without cameras a state one element short.
        if openpi_obs["images"]:
            bad = dict(openpi_obs, images={k: np.zeros((224, 224, 3), np.uint8) for k in openpi_obs["images"]})
            key, shape = "images.", "(224, 224, 3)"
        else:
            bad = dict(openpi_obs, state=openpi_obs["state"][:-1])
            key, shape = "'state'", f"({len(openpi_obs['state']) - 1})"
        try:
            policy.infer(bad)
            check("a wrong shape is an error", False, "the server answered")
        except RuntimeError as e:
            msg = str(e)
            check("a wrong shape is a RuntimeError naming the key and shapes", shape in msg and key in msg, msg)

        again = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=port)
        c = again.infer(openpi_obs)
        check("a fresh client is served after the error", np.allclose(c["actions"], actions, atol=1e-5))
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            code = proc.wait(timeout=20)
            check("SIGTERM stops the server with status 0", code == 0, f"status {code}")
        except subprocess.TimeoutExpired:
            proc.kill()
            check("SIGTERM stops the server", False, "still running after 20 s")
    print(f"{RESULTS['passed']} passed, {RESULTS['failed']} failed")
    sys.exit(1 if RESULTS["failed"] else 0)


if __name__ == "__main__":
    main()
