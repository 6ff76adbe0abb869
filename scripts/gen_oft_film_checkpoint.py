#!/usr/bin/env python3
"""A tiny OpenVLA-OFT+ (FiLM) checkpoint in exactly the layout moojink/openvla-oft's finetune.py writes with
`--use_film True`, plus the reference's actions for it (adapters/openvla-oft/tests/checkpoint.rs).

fixtures/openvla_oft_film_ckpt/checkpoint/ holds what scripts/gen_oft_checkpoint.py's checkpoint holds
(config.json, bf16 shards + index, the two .pt heads, dataset_statistics.json, tokenizer files) and
`vision_backbone--150000_checkpoint.pt`, made the way finetune.py makes them:
- LoRA (r = 17, lora_alpha = min(r, 16) as finetune.py and openvla_utils.py set it, so that α / r ≠ 1) is put on
  every linear layer with get_peft_model, and *then* the vision backbone is wrapped for FiLM:
  `vla.model.vision_backbone = FiLMedPrismaticVisionBackbone(vla.model.vision_backbone)`, which keeps the
  backbone as `.vision_backbone`, replaces each tower's `blocks` with an nn.Sequential of wrappers holding the
  timm block as `.block` and the FiLM projections as `.scale` / `.shift` (nn.Linear(llm_dim, vision_dim)).
  The wrapper classes here are written anew with those attribute names (prismatic/models/film_vit_wrapper.py);
- vision_backbone--*.pt is `torch.save(vla.module.vision_backbone.state_dict())` of that wrapper: keys
  `vision_backbone.{featurizer,fused_featurizer}.blocks.N.block.attn.qkv.base_layer.weight`,
  `….lora_A.default.weight`, `….lora_B.default.weight`, `….blocks.N.scale.weight`, …; base tensors bf16 (the
  model trains in bf16), LoRA bf16 (kept small here; the loader reads either), FiLM f32 (nn.Linear's dtype);
- the shards are what finetune.py's merge gives: the adapter saved beside the wrapped model, loaded with
  PeftModel.from_pretrained into the unwrapped base and merge_and_unload'ed. The vision modules' paths
  differ (`….blocks.N.block.…`), so their LoRA does not load and the shards' vision backbone is the base's
  (asserted below). The adapter itself is not committed (the loader never needs it for merged shards).

reference.safetensors: the actions as openvla_utils.get_vla + _apply_film_to_vla compute them: the merged
shards loaded, a fresh get_peft_model (r, α = min(r, 16), dropout 0), the FiLM wrapper, the .pt loaded
strictly (f32 compute from the stored values), then predict_action with use_film.

The towers are narrower than TINY's (16 wide) to keep the fixture small; the Rust side reads widths from
the tensors and the head counts from `OftConfig::tiny()`.

Setup: the venv of scripts/gen_oft_checkpoint.py (.venv-oft), then
    .venv-oft/bin/python scripts/gen_oft_film_checkpoint.py
"""

import shutil
import sys
import tempfile
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

sys.path.insert(0, str(Path(__file__).resolve().parent))
import gen_oft_checkpoint as base  # noqa: E402
from gen_oft_fixtures import TINY, MLPResNet, linear, randomize  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent / "fixtures" / "openvla_oft_film_ckpt"
CKPT = ROOT / "checkpoint"
LORA_R = 17
LORA_ALPHA = min(LORA_R, 16)
PICKLE = "vision_backbone--150000_checkpoint.pt"


class FilmBlock(torch.nn.Module):
    """A timm block under `.block` with FiLM's `scale` / `shift`: x + attn, then (1 + γ) x + β, then + mlp."""

    def __init__(self, block, vision_dim, llm_dim):
        super().__init__()
        self.block = block
        self.scale = torch.nn.Linear(llm_dim, vision_dim)
        self.shift = torch.nn.Linear(llm_dim, vision_dim)

    def forward(self, x, language):
        b = self.block
        gamma, beta = self.scale(language)[:, None], self.shift(language)[:, None]
        x = x + b.drop_path1(b.ls1(b.attn(b.norm1(x))))
        x = x * (1 + gamma) + beta
        return x + b.drop_path2(b.ls2(b.mlp(b.norm2(x))))


class FilmBackbone(torch.nn.Module):
    """The backbone kept as `.vision_backbone`, both towers' blocks FiLM-wrapped."""

    def __init__(self, vision_backbone, llm_dim):
        super().__init__()
        self.vision_backbone = vision_backbone
        for vit in (vision_backbone.featurizer, vision_backbone.fused_featurizer):
            vit.blocks = torch.nn.Sequential(*[FilmBlock(b, vit.num_features, llm_dim) for b in vit.blocks])


def lora_config():
    from peft import LoraConfig

    return LoraConfig(r=LORA_R, lora_alpha=LORA_ALPHA, lora_dropout=0.0, target_modules=base.LINEAR_REGEX,
                      init_lora_weights="gaussian")


def main():
    from peft import PeftModel, get_peft_model

    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(8765)
    TINY["dino"].update(width=16, mlp_hidden=32)
    TINY["siglip"].update(width=16, mlp_hidden=32)
    if CKPT.exists():
        shutil.rmtree(CKPT)
    CKPT.mkdir(parents=True)
    T = TINY
    d = T["llm"]["hidden"]

    tokenizer = base.train_tokenizer()
    vocab = (len(tokenizer) + 63) // 64 * 64
    tokenizer.save_pretrained(CKPT)
    (CKPT / "chat_template.jinja").unlink(missing_ok=True)
    suffix_id = tokenizer.convert_tokens_to_ids("▁")

    vla, llm_cfg = base.build_base(vocab, gen)
    base.bf16_round(vla)  # the base finetune.py loads is bf16
    base_state = {n: t.clone() for n, t in vla.state_dict().items()}
    proprio_proj = [linear(T["proprio_dim"], d, gen, 0.3), linear(d, d, gen)]
    head = MLPResNet(T["head_blocks"], d * T["action_dim"], T["head_hidden"], T["action_dim"])
    randomize(head, gen, 0.2)
    for m in [head, *proprio_proj]:
        base.bf16_round(m)

    # --- Training's structure: LoRA first, then the FiLM wrapper (finetune.py's order); "trained" values.
    peft_model = get_peft_model(vla, lora_config())
    peft_model.model.vision_backbone = FilmBackbone(peft_model.model.vision_backbone, d)
    with torch.no_grad():
        for n, p in peft_model.named_parameters():
            if "lora_B" in n:
                p.copy_(torch.randn(p.shape, generator=gen) * 0.1)
            elif "lora_A" in n:
                p.copy_((torch.randn(p.shape, generator=gen) * 0.3).to(torch.bfloat16).float())
            elif n.split(".")[-2] in ("scale", "shift") and ".blocks." in n:
                p.copy_(torch.randn(p.shape, generator=gen) * 0.3)
            if "lora_" in n:
                p.copy_(p.to(torch.bfloat16).float())
    vision = peft_model.model.vision_backbone.state_dict()
    film = {n for n in vision if n.split(".")[-2] in ("scale", "shift")}
    assert film and all(".blocks." in n for n in film)
    torch.save({n: (t if n in film else t.to(torch.bfloat16)).contiguous() for n, t in vision.items()}, CKPT / PICKLE)

    # --- The shards: the saved adapter merged into the unwrapped base, as finetune.py does.
    with tempfile.TemporaryDirectory() as tmp:
        peft_model.save_pretrained(Path(tmp) / "lora_adapter")
        unwrapped, _ = base.build_base(vocab, torch.Generator().manual_seed(0))
        unwrapped.load_state_dict(base_state, strict=True)
        merged = PeftModel.from_pretrained(unwrapped, Path(tmp) / "lora_adapter").merge_and_unload()
    state = merged.state_dict()
    vision_names = [n for n in state if n.startswith("vision_backbone.")]
    assert all(torch.equal(state[n], base_state[n]) for n in vision_names), "the shards' vision backbone is the base's"
    assert any(not torch.equal(state[n], base_state[n]) for n in state if n.startswith("language_model.")), "the LLM's LoRA is merged"
    base.write_shards(state, 2, CKPT)
    stats = base.write_config_and_statistics(tokenizer, llm_cfg, gen, CKPT)
    base.save_heads(head, proprio_proj, CKPT)

    # --- Inference as openvla_utils.get_vla + _apply_film_to_vla: shards, fresh LoRA, FiLM wrapper, strict load.
    stored = {}
    for f in sorted(CKPT.glob("model-*.safetensors")):
        stored.update({n: t.float() for n, t in load_file(f).items()})
    infer, _ = base.build_base(vocab, torch.Generator().manual_seed(0))
    infer.load_state_dict(stored, strict=True)
    infer = get_peft_model(infer, lora_config())
    infer.model.vision_backbone = FilmBackbone(infer.model.vision_backbone, d)
    pickled = torch.load(CKPT / PICKLE, weights_only=True)
    infer.model.vision_backbone.load_state_dict({n: t.float() for n, t in pickled.items()}, strict=True)
    vla_inf = infer.model.eval()

    s = T["image_size"]
    raw = (torch.rand(len(base.INSTRUCTIONS), T["num_images"], 3, s, s, generator=gen) * 255).round() / 255
    dino_mean, dino_std = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1), torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    pixel_values = torch.cat([torch.cat([(raw[:, i] - dino_mean) / dino_std, (raw[:, i] - 0.5) / 0.5], 1) for i in range(T["num_images"])], 1)
    st = stats[base.UNNORM_KEY]
    proprio = torch.randn(len(base.INSTRUCTIONS), T["proprio_dim"], generator=gen) * 0.8
    ref = {"raw_images": raw, "proprio": proprio}
    actions, without_film = [], []
    for b, instruction in enumerate(base.INSTRUCTIONS):
        prompt = f"In: What action should the robot take to {instruction.lower()}?\nOut:"
        ids = tokenizer(prompt).input_ids
        pn = base.normalize_proprio(proprio[b], st["proprio"])
        a = base.predict(vla_inf, proprio_proj, head, pixel_values[b:b + 1], pn, ids, suffix_id, film=True)
        actions.append(base.unnormalize(a, st["action"]))
        # The shards alone (no FiLM, base vision): what ignoring the .pt would give.
        plain, _ = base.build_base(vocab, torch.Generator().manual_seed(0))
        plain.load_state_dict(stored, strict=True)
        without_film.append(base.unnormalize(base.predict(plain, proprio_proj, head, pixel_values[b:b + 1], pn, ids, suffix_id), st["action"]))
    ref["actions"] = torch.stack(actions)
    gap = (ref["actions"] - torch.stack(without_film)).abs().max().item()
    assert gap > 1e-2, f"FiLM and the vision LoRA must change the actions ({gap})"
    import json

    save_file({k: v.contiguous() for k, v in ref.items()}, ROOT / "reference.safetensors",
              metadata={"instructions": json.dumps(base.INSTRUCTIONS), "unnorm_key": base.UNNORM_KEY, "lora_rank": str(LORA_R)})
    base.print_sizes(ROOT, f"; FiLM + vision LoRA move the actions by up to {gap:.3f}")


if __name__ == "__main__":
    main()
