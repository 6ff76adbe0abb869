#!/usr/bin/env python3
"""LeRobot ACT timings on PyTorch CPU with the same configs as adapters/act/examples/bench_act.rs.

    bench_act_torch.py <default|small> <infer|train> <iters> <batch>   (prints one JSON line)
"""
import json
import resource
import statistics
import sys
import time

import torch

from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.act.configuration_act import ACTConfig
from lerobot.policies.act.modeling_act import ACTPolicy


def config(name):
    cam = (3, 96, 128) if name == "small" else (3, 480, 640)
    kw = dict(chunk_size=50, n_action_steps=50, dim_model=128, n_heads=4, dim_feedforward=512,
              n_encoder_layers=2, n_vae_encoder_layers=1) if name == "small" else {}
    return ACTConfig(
        input_features={"observation.state": PolicyFeature(FeatureType.STATE, (14,)),
                        "observation.images.top": PolicyFeature(FeatureType.VISUAL, cam)},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (14,))},
        pretrained_backbone_weights=None, device="cpu", **kw)


def main():
    name, mode, iters, batch = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
    torch.set_num_threads(int(__import__("os").environ.get("BENCH_THREADS", "2")))
    cfg = config(name)
    policy = ACTPolicy(cfg)
    cam = cfg.input_features["observation.images.top"].shape
    b = {"observation.state": torch.randn(batch, 14), "observation.images.top": torch.randn(batch, *cam)}
    times, phases = [], []  # phases: forward with the loss, backward, clipping, AdamW
    if mode == "train":
        policy.train()
        opt = torch.optim.AdamW(policy.parameters(), lr=1e-5, weight_decay=1e-4)
        b.update(action=torch.randn(batch, cfg.chunk_size, 14), action_is_pad=torch.zeros(batch, cfg.chunk_size, dtype=torch.bool))
        for i in range(iters + 2):
            t0 = time.perf_counter()
            loss, _ = policy.forward(dict(b))
            t1 = time.perf_counter()
            opt.zero_grad()
            loss.backward()
            t2 = time.perf_counter()
            torch.nn.utils.clip_grad_norm_(policy.parameters(), 10.0)
            t3 = time.perf_counter()
            opt.step()
            t4 = time.perf_counter()
            if i >= 2:
                times.append((t4 - t0) * 1e3)
                phases.append([(t1 - t0) * 1e3, (t2 - t1) * 1e3, (t3 - t2) * 1e3, (t4 - t3) * 1e3])
    else:
        policy.eval()
        mb = dict(b, **{"observation.images": [b["observation.images.top"]]})
        with torch.inference_mode():
            for i in range(iters + 2):
                t0 = time.perf_counter()
                policy.model(mb)[0].numpy()
                if i >= 2:
                    times.append((time.perf_counter() - t0) * 1e3)
    row = {"impl": "pytorch", "config": name, "mode": mode, "queries": "fixed", "batch": batch,
           "median_ms": round(statistics.median(times), 3), "threads": torch.get_num_threads(),
           "peak_rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)}
    if phases:
        row["phases_ms"] = {n: round(statistics.median(p[i] for p in phases), 3)
                            for i, n in enumerate(["forward", "backward", "clip", "optimizer"])}
    print(json.dumps(row))


if __name__ == "__main__":
    main()
