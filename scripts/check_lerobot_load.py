#!/usr/bin/env python3
"""Loads a policy directory written by maq in LeRobot's own ACTPolicy + processors and compares its chunk
for a raw observation batch with an expected one.

    check_lerobot_load.py <policy dir> <e2e.safetensors>   (exits non-zero when the chunks differ)
"""
import sys

import torch
from safetensors.torch import load_file

from lerobot.policies.act.modeling_act import ACTPolicy
from lerobot.policies.factory import make_pre_post_processors


def main():
    policy_dir, e2e = sys.argv[1], sys.argv[2]
    policy = ACTPolicy.from_pretrained(policy_dir)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=policy_dir)
    data = load_file(e2e)
    expected = data.pop("action")
    policy.eval()
    with torch.no_grad():
        chunk = post(policy.predict_action_chunk(pre(dict(data))))
    diff = (chunk - expected).abs().max().item()
    print(f"LeRobot loaded {policy_dir}: max |chunk - expected| = {diff:.3g}")
    sys.exit(0 if diff <= 1e-4 else 1)


if __name__ == "__main__":
    main()
