#!/usr/bin/env python3
"""Writes ACT parity fixtures from LeRobot's own ACT (PyTorch CPU) for the maq-act tests.

For each tiny configuration (cameras, pre-norm, gelu, decoder layers, env state, no cameras, no VAE) it
writes fixtures/act/<name>/:
- config.json: LeRobot's ACTConfig as save_pretrained writes it;
- weights.safetensors: the model's state_dict (model.* keys, buffers included) *without* the ResNet18
  backbone: a random ResNet18 is 45 MB, so its weights are instead synthesized by `synth()` below, a
  closed-form formula the Rust test reproduces bit for bit;
- policy_{pre,post}processor*.json/.safetensors (LeRobot >= 0.4 normalizer files) with random dataset stats,
  and e2e.safetensors: a raw observation batch (images in [0, 1]) and the un-normalized chunk that LeRobot's
  preprocessor -> predict_action_chunk -> postprocessor produces;
- io.safetensors: a normalized observation batch, the eval-mode chunk `actions`, and for training the
  target chunk, its padding, the VAE noise, LeRobot's (mu, log_sigma_x2), its l1/kld/total loss.

and temporal_ensemble.safetensors: LeRobot's ACTTemporalEnsembler over random chunks (ENSEMBLE_CASES).

Run from the repository root:
    .venv-ref/bin/python scripts/gen_act_fixtures.py                   # everything
    .venv-ref/bin/python scripts/gen_act_fixtures.py --ensemble-only   # temporal_ensemble.safetensors only
"""
import json
import shutil
import sys
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import save_file

from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.act.configuration_act import ACTConfig
from lerobot.policies.act.modeling_act import ACTPolicy, ACTTemporalEnsembler
from lerobot.policies.act.processor_act import make_act_pre_post_processors

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "fixtures/act"


def synth(name: str, shape) -> torch.Tensor:
    """Deterministic backbone weights: sin of an arithmetic progression, seeded by the key's bytes."""
    n = int(np.prod(shape))
    seed = sum(name.encode()) % 997
    base = np.sin(np.arange(n, dtype=np.float64) * 0.7311 + seed * 0.013)
    if len(shape) == 1:  # frozen batch norm
        if name.endswith("running_var"):
            v = 0.5 + base**2
        elif name.endswith("weight"):
            v = 1.0 + 0.1 * base
        else:
            v = 0.1 * base
    else:  # conv: kaiming-normal scale (fan_out), sin has variance 1/2
        fan_out = shape[0] * int(np.prod(shape[2:]))
        v = base * np.sqrt(2.0) * np.sqrt(2.0 / fan_out)
    return torch.from_numpy(v.astype(np.float32).reshape(shape))


def feature(kind, shape):
    return PolicyFeature(type=kind, shape=tuple(shape))


CONFIGS = {
    "camera_postnorm_relu": dict(state=4, env=None, cams={"observation.images.top": (3, 64, 64)},
                                 pre_norm=False, act="relu", dec=1, vae=True),
    "two_cameras_prenorm_gelu": dict(state=4, env=None,
                                     cams={"observation.images.left": (3, 64, 64), "observation.images.wrist": (3, 48, 80)},
                                     pre_norm=True, act="gelu", dec=2, vae=True),
    "env_state_camera": dict(state=5, env=3, cams={"observation.images.top": (3, 32, 64)},
                             pre_norm=False, act="relu", dec=3, vae=True),
    "no_camera": dict(state=4, env=6, cams={}, pre_norm=False, act="gelu", dec=1, vae=True),
    "no_vae": dict(state=4, env=None, cams={"observation.images.top": (3, 64, 64)},
                   pre_norm=True, act="relu", dec=1, vae=False),
}


def make(name, spec, b=2, chunk=5, action_dim=3):
    torch.manual_seed(sum(name.encode()))
    inputs = {"observation.state": feature(FeatureType.STATE, (spec["state"],))}
    if spec["env"]:
        inputs["observation.environment_state"] = feature(FeatureType.ENV, (spec["env"],))
    for k, shape in spec["cams"].items():
        inputs[k] = feature(FeatureType.VISUAL, shape)
    cfg = ACTConfig(
        input_features=inputs,
        output_features={"action": feature(FeatureType.ACTION, (action_dim,))},
        chunk_size=chunk, n_action_steps=chunk, dim_model=32, n_heads=4, dim_feedforward=48,
        n_encoder_layers=2, n_decoder_layers=spec["dec"], n_vae_encoder_layers=1, latent_dim=6,
        pre_norm=spec["pre_norm"], feedforward_activation=spec["act"], use_vae=spec["vae"],
        dropout=0.0, pretrained_backbone_weights=None, device="cpu",
    )
    policy = ACTPolicy(cfg)
    with torch.no_grad():
        for key, t in policy.model.state_dict().items():
            if key.startswith("backbone."):
                t.copy_(synth("model." + key, tuple(t.shape)))
            elif t.dtype.is_floating_point and key != "vae_encoder_pos_enc":
                t.add_(0.05 * torch.randn_like(t))  # non-zero biases everywhere, so every path is tested

    batch = {"observation.state": torch.randn(b, spec["state"])}
    if spec["env"]:
        batch["observation.environment_state"] = torch.randn(b, spec["env"])
    for k, shape in spec["cams"].items():
        batch[k] = torch.randn(b, *shape)
    model_batch = dict(batch)
    if spec["cams"]:
        model_batch["observation.images"] = [batch[k] for k in spec["cams"]]

    policy.eval()
    with torch.no_grad():
        actions_eval, _ = policy.model(model_batch)

    actions = torch.randn(b, chunk, action_dim)
    is_pad = torch.zeros(b, chunk, dtype=torch.bool)
    is_pad[0, -2:] = True
    noise = torch.randn(b, cfg.latent_dim)
    train_batch = dict(batch, action=actions, action_is_pad=is_pad)
    policy.train()
    captured = {}
    real_randn_like = torch.randn_like
    real_model_forward = policy.model.forward

    def model_forward(b_):
        out = real_model_forward(b_)
        captured["actions_hat"], (captured["mu"], captured["log_sigma_x2"]) = out[0], out[1]
        return out

    torch.randn_like = lambda t, *a, **k: noise.clone()  # the VAE reparameterization noise
    policy.model.forward = model_forward
    try:
        with torch.no_grad():
            loss, loss_dict = policy.forward(dict(train_batch))
    finally:
        torch.randn_like = real_randn_like
        policy.model.forward = real_model_forward

    out_dir = OUT / name
    if out_dir.exists():
        shutil.rmtree(out_dir)
    out_dir.mkdir(parents=True)
    policy.config._save_pretrained(out_dir)  # config.json exactly as LeRobot writes it
    weights = {f"model.{k}": v.contiguous() for k, v in policy.model.state_dict().items() if not k.startswith("backbone.")}
    save_file(weights, out_dir / "weights.safetensors")
    io = dict(batch)
    io.update(actions_eval=actions_eval, action=actions, action_is_pad=is_pad.to(torch.uint8), latent_noise=noise,
              actions_train=captured["actions_hat"], loss=loss.reshape(1),
              l1_loss=torch.tensor([loss_dict["l1_loss"]]))
    if spec["vae"]:
        io.update(mu=captured["mu"], log_sigma_x2=captured["log_sigma_x2"], kld_loss=torch.tensor([loss_dict["kld_loss"]]))
    save_file({k: io[k].contiguous() for k in sorted(io)}, out_dir / "io.safetensors",
              metadata={"generator": "scripts/gen_act_fixtures.py", "lerobot": "0.4.4", "torch": torch.__version__})
    end_to_end(policy, cfg, spec, out_dir, b)
    print(f"{name}: loss {loss.item():.6f}", {k: round(v, 6) for k, v in loss_dict.items()})


def end_to_end(policy, cfg, spec, out_dir, b):
    """Raw observation -> LeRobot preprocessor -> chunk -> postprocessor, with the processors saved."""
    stats = {"observation.state": {"mean": torch.randn(spec["state"]), "std": torch.rand(spec["state"]) + 0.5,
                                   "min": -torch.ones(spec["state"]), "max": torch.ones(spec["state"])},
             "action": {"mean": torch.randn(3), "std": torch.rand(3) + 0.5}}
    if spec["env"]:
        stats["observation.environment_state"] = {"mean": torch.randn(spec["env"]), "std": torch.rand(spec["env"]) + 0.5}
    for k in spec["cams"]:
        stats[k] = {"mean": torch.rand(3, 1, 1) * 0.5 + 0.25, "std": torch.rand(3, 1, 1) * 0.2 + 0.1}
    pre, post = make_act_pre_post_processors(cfg, dataset_stats=stats)
    pre.save_pretrained(out_dir)
    post.save_pretrained(out_dir)
    raw = {"observation.state": stats["observation.state"]["mean"] + torch.randn(b, spec["state"])}
    if spec["env"]:
        raw["observation.environment_state"] = torch.randn(b, spec["env"]) * 2.0
    for k, shape in spec["cams"].items():
        raw[k] = torch.rand(b, *shape)
    policy.eval()
    with torch.no_grad():
        chunk = post(policy.predict_action_chunk(pre(dict(raw))))
    save_file(dict(raw, action=chunk.contiguous()), out_dir / "e2e.safetensors")


# LeRobot's ACTTemporalEnsembler cases: (name, coefficient m, step after which the policy is reset or None).
# m > 0 weighs older predictions more (ACT's 0.01), m < 0 newer ones, m = 0 averages; a reset starts a new episode.
ENSEMBLE_CASES = [("older", 0.3, None), ("newer", -0.2, None), ("uniform", 0.0, None), ("reset", 0.3, 6)]


def ensembler_fixture(steps=12, chunk=5, action_dim=2):
    """LeRobot's online ACTTemporalEnsembler fed one new chunk per step, for each of ENSEMBLE_CASES:
    fixtures/act/temporal_ensemble.safetensors with `<case>.chunks`, `<case>.actions`, `<case>.coeff` and
    `<case>.reset_after` (-1: never)."""
    torch.manual_seed(7)
    tensors = {}
    for name, coeff, reset_after in ENSEMBLE_CASES:
        chunks = torch.randn(steps, 1, chunk, action_dim)
        ens = ACTTemporalEnsembler(coeff, chunk)
        out = []
        for step, c in enumerate(chunks):
            out.append(ens.update(c.clone())[0])
            if step == reset_after:
                ens.reset()  # what ACTPolicy.reset() does between episodes
        tensors[f"{name}.chunks"] = chunks[:, 0].contiguous()
        tensors[f"{name}.actions"] = torch.stack(out).contiguous()
        tensors[f"{name}.coeff"] = torch.tensor([coeff])
        tensors[f"{name}.reset_after"] = torch.tensor([-1 if reset_after is None else reset_after])
    save_file(tensors, OUT / "temporal_ensemble.safetensors")
    print("temporal ensemble:", [name for name, _, _ in ENSEMBLE_CASES])


if __name__ == "__main__":
    # --ensemble-only: rewrite only temporal_ensemble.safetensors.
    if sys.argv[1:] != ["--ensemble-only"]:
        for name, spec in CONFIGS.items():
            make(name, spec)
    ensembler_fixture()
