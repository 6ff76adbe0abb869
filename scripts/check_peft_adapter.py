#!/usr/bin/env python3
"""Checks that a `lora_adapter/` written by `maq finetune` loads in the real `peft` package.

Builds a PyTorch module tree with an `nn.Linear` at every module path the adapter names (shapes from its
lora_A / lora_B), loads the adapter with `PeftModel.from_pretrained`, and checks that
- peft parses adapter_config.json (r, lora_alpha, target_modules "all-linear") and finds a LoRA layer at
  every path, with no adapter weight left unloaded;
- the loaded lora_A / lora_B equal the file's tensors;
- peft's forward adds exactly (alpha / r) · B A x, the update maq applies and folds in with --merge.

Usage (CPU; peft ≥ 0.11, torch ≥ 2.1):
    python3 -m venv .venv-peft && .venv-peft/bin/pip install torch peft safetensors
    maq finetune --backbone openvla-oft --lora --preset tiny --dataset demos.mcap --out runs/oft --steps 20
    .venv-peft/bin/python scripts/check_peft_adapter.py runs/oft/checkpoints/step_00000020/lora_adapter
"""

import json
import sys
from pathlib import Path

import peft
import torch
from safetensors.torch import load_file

PREFIX = "base_model.model."


def module_tree(shapes):
    """An nn.Module with an nn.Linear(in, out) at each dotted path."""
    root = torch.nn.Module()
    for path, (fan_in, fan_out) in sorted(shapes.items()):
        parent = root
        parts = path.split(".")
        for p in parts[:-1]:
            if not hasattr(parent, p):
                parent.add_module(p, torch.nn.Module())
            parent = getattr(parent, p)
        parent.add_module(parts[-1], torch.nn.Linear(fan_in, fan_out, bias=False))
    return root


def main(adapter_dir):
    adapter_dir = Path(adapter_dir)
    cfg = json.loads((adapter_dir / "adapter_config.json").read_text())
    tensors = load_file(adapter_dir / "adapter_model.safetensors")
    shapes = {}
    for key, t in tensors.items():
        assert key.startswith(PREFIX), key
        path = key[len(PREFIX):]
        if path.endswith(".lora_A.weight"):
            module = path[: -len(".lora_A.weight")]
            b = tensors[f"{PREFIX}{module}.lora_B.weight"]
            shapes[module] = (t.shape[1], b.shape[0])
    torch.manual_seed(0)
    base = module_tree(shapes)
    model = peft.PeftModel.from_pretrained(base, str(adapter_dir))
    lora_config = model.peft_config["default"]
    assert lora_config.r == cfg["r"] and lora_config.lora_alpha == cfg["lora_alpha"], lora_config
    scale = lora_config.lora_alpha / lora_config.r

    state = model.state_dict()
    worst_weight, worst_out = 0.0, 0.0
    for module, (fan_in, fan_out) in shapes.items():
        layer = model.get_submodule(PREFIX + module)
        assert isinstance(layer, peft.tuners.lora.LoraLayer), f"{module}: peft built no LoRA layer ({type(layer)})"
        for m in ("A", "B"):
            loaded = state[f"{PREFIX}{module}.lora_{m}.default.weight"]
            worst_weight = max(worst_weight, (loaded - tensors[f"{PREFIX}{module}.lora_{m}.weight"]).abs().max().item())
        a = tensors[f"{PREFIX}{module}.lora_A.weight"]
        b = tensors[f"{PREFIX}{module}.lora_B.weight"]
        x = torch.randn(3, fan_in)
        with torch.no_grad():
            delta = layer(x) - layer.base_layer(x)
        worst_out = max(worst_out, (delta - scale * x @ a.T @ b.T).abs().max().item())
    nonzero_b = sum(int(tensors[f"{PREFIX}{m}.lora_B.weight"].abs().sum() > 0) for m in shapes)
    print(f"peft {peft.__version__}: loaded {len(shapes)} LoRA modules (r={lora_config.r}, alpha={lora_config.lora_alpha}, "
          f"target_modules={cfg['target_modules']!r}); {nonzero_b} have a trained (non-zero) B")
    print(f"max |loaded - file| = {worst_weight:.3g}; max |peft update - (alpha/r)·B·A·x| = {worst_out:.3g}")
    assert worst_weight == 0.0 and worst_out < 1e-5


if __name__ == "__main__":
    main(sys.argv[1])
