#!/usr/bin/env python3
"""Writes the reference fixtures of the `maq` core and `maq-lora` tests from the real implementations.

- fixtures/core/mha.safetensors: torch.nn.MultiheadAttention (PyTorch CPU) weights, inputs and outputs,
  with and without a key padding mask.
- fixtures/peft/: a LoRA adapter written by the real `peft` package (save_pretrained), the base weights,
  an input batch and the PEFT model's outputs before and after merge_and_unload().

Run from the repository root with the reference venv:
    python3 -m venv .venv-ref && .venv-ref/bin/pip install lerobot==0.4.4 peft
    .venv-ref/bin/python scripts/gen_core_fixtures.py
"""
import json
import shutil
from pathlib import Path

import peft
import torch
from safetensors.torch import save_file

ROOT = Path(__file__).resolve().parent.parent


def mha_fixture():
    torch.manual_seed(0)
    d, heads, b, t, s = 32, 4, 2, 5, 7
    mha = torch.nn.MultiheadAttention(d, heads, dropout=0.0)
    with torch.no_grad():  # PyTorch zero-initializes the biases; randomize them so they are tested too
        mha.in_proj_bias.normal_()
        mha.out_proj.bias.normal_()
    mha.eval()
    q, k, v = torch.randn(b, t, d), torch.randn(b, s, d), torch.randn(b, s, d)
    mask = torch.zeros(b, s, dtype=torch.bool)
    mask[1, -3:] = True
    with torch.no_grad():
        seq_first = lambda x: x.transpose(0, 1)
        out, _ = mha(seq_first(q), seq_first(k), seq_first(v))
        out_masked, _ = mha(seq_first(q), seq_first(k), seq_first(v), key_padding_mask=mask)
    tensors = {f"attn.{name}": p.detach().contiguous() for name, p in mha.state_dict().items()}
    tensors.update(
        query=q, key=k, value=v, key_padding_mask=mask.to(torch.uint8),
        output=seq_first(out).contiguous(), output_masked=seq_first(out_masked).contiguous(),
    )
    out_path = ROOT / "fixtures/core/mha.safetensors"
    out_path.parent.mkdir(parents=True, exist_ok=True)
    save_file(tensors, out_path, metadata={"generator": "scripts/gen_core_fixtures.py", "torch": torch.__version__})
    print("wrote", out_path)


class TinyModel(torch.nn.Module):
    """Module paths like a transformer's: encoder.layers.0.{linear1,linear2}, head."""

    def __init__(self):
        super().__init__()
        layer = torch.nn.Module()
        layer.linear1 = torch.nn.Linear(6, 8)
        layer.linear2 = torch.nn.Linear(8, 6)
        self.encoder = torch.nn.Module()
        self.encoder.layers = torch.nn.ModuleList([layer])
        self.head = torch.nn.Linear(6, 3)

    def forward(self, x):
        layer = self.encoder.layers[0]
        return self.head(torch.relu(layer.linear2(torch.relu(layer.linear1(x)))))


def peft_fixture():
    torch.manual_seed(1)
    model = TinyModel().eval()
    base = {k: v.detach().clone().contiguous() for k, v in model.state_dict().items()}
    x = torch.randn(4, 6)
    with torch.no_grad():
        y_base = model(x)
    cfg = peft.LoraConfig(r=4, lora_alpha=8, lora_dropout=0.0, target_modules=["linear1", "linear2"],
                          init_lora_weights="gaussian")
    pm = peft.get_peft_model(model, cfg)
    with torch.no_grad():  # B starts at zero; give it values so the adapter changes the output
        for name, p in pm.named_parameters():
            if "lora_B" in name:
                p.normal_(0.0, 0.5)
    pm.eval()
    with torch.no_grad():
        y_lora = pm(x)
    out_dir = ROOT / "fixtures/peft"
    adapter_dir = out_dir / "adapter"
    if adapter_dir.exists():
        shutil.rmtree(adapter_dir)
    pm.save_pretrained(adapter_dir)
    (adapter_dir / "README.md").unlink(missing_ok=True)  # peft's model card template, not needed
    with torch.no_grad():
        merged = pm.merge_and_unload()
        y_merged = merged(x)
    save_file(base, out_dir / "base.safetensors")
    save_file({"x": x, "y_base": y_base, "y_lora": y_lora, "y_merged": y_merged}, out_dir / "io.safetensors",
              metadata={"peft": peft.__version__, "torch": torch.__version__})
    (out_dir / "README.md").write_text(
        "Written by scripts/gen_core_fixtures.py with peft " + peft.__version__ + " and torch " + torch.__version__
        + ": `adapter/` is peft's save_pretrained output for TinyModel (r=4, alpha=8, targets linear1/linear2),\n"
        "`base.safetensors` the base weights, `io.safetensors` an input and the outputs of the base, PEFT and merged models.\n"
    )
    print("wrote", out_dir, json.loads((adapter_dir / "adapter_config.json").read_text())["target_modules"])


if __name__ == "__main__":
    mha_fixture()
    peft_fixture()
