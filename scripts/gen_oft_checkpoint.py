#!/usr/bin/env python3
"""A tiny OpenVLA-OFT checkpoint in exactly the Hugging Face layout, plus the reference's outputs for it
(adapters/openvla-oft/tests/checkpoint.rs).

fixtures/openvla_oft_ckpt/checkpoint/ is laid out as moojink/openvla-7b-oft-finetuned-libero-* is:
- config.json (OpenVLAConfig fields: vision/LLM backbone ids, `text_config`, pad token, norm_stats),
- model-0000{1,2}-of-00002.safetensors in bf16 + model.safetensors.index.json (the *merged* model: OFT's
  finetune.py merges the LoRA into the base before saving the shards),
- lora_adapter/{adapter_config.json, adapter_model.safetensors}, written by real PEFT (relative to the
  unmerged base, as OFT saves it),
- action_head--150000_checkpoint.pt and proprio_projector--150000_checkpoint.pt (torch.save of DDP state
  dicts: keys carry `module.`), bf16,
- dataset_statistics.json with two datasets (so that `unnorm_key` matters) and a gripper mask,
- tokenizer.json (a tiny Llama-style BPE trained here with `tokenizers`: "▁" word prefix, byte fallback,
  <s> prepended), tokenizer_config.json and special_tokens_map.json via LlamaTokenizerFast.save_pretrained.

The geometry is scripts/gen_oft_fixtures.py's TINY (the Rust side passes `OftConfig::tiny()` as the preset for
what an HF checkpoint does not store: ViT head counts, chunk length, cameras), without FiLM.

reference.safetensors: the inputs and the reference's un-normalized actions, computed the way
experiments/robot/openvla_utils.py + modeling_prismatic.predict_action do (BOUNDS_Q99 proprio normalization
with clipping, "▁" appended to the prompt, hidden states from the last prompt token on, L1 head,
un-normalization `0.5 (a + 1)(q99 − q01 + 1e-8) + q01` where the mask is set), from the bf16-rounded weights
read back from the shards, in f32. Also: the actions with the LoRA adapter applied unmerged on top of the
shards (PEFT's forward), and the tokenizer's ids for the prompts.

preprocess.safetensors: the reference image path: tf.image.resize(lanczos3, antialias=True) + round/clip to
uint8 (resize_image_for_policy without its JPEG round trip), then center_crop_image's 90 %-area
tf.image.crop_and_resize back to the size and convert_image_dtype to uint8.

Setup (CPU only, never committed):
    python3.11 -m venv .venv-oft
    .venv-oft/bin/pip install torch==2.10.0 timm==0.9.16 transformers==4.57.6 peft==0.22.0 tokenizers==0.22.2 \
        safetensors numpy tensorflow-cpu==2.22.0
    .venv-oft/bin/python scripts/gen_oft_checkpoint.py
"""

import json
import re
import shutil
import sys
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import load_file, save_file

sys.path.insert(0, str(Path(__file__).resolve().parent))
from gen_oft_fixtures import TINY, MLPResNet, linear, llama_hidden, prismatic_vit, randomize, vit_features  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent / "fixtures" / "openvla_oft_ckpt"
CKPT = ROOT / "checkpoint"
UNNORM_KEY = "libero_spatial_no_noops"
INSTRUCTIONS = ["pick up the black bowl and place it on the plate", "Open the top drawer"]
LORA_R, LORA_ALPHA = 4, 8
LINEAR_REGEX = (r"vision_backbone\.(featurizer|fused_featurizer)\.(blocks\.\d+\.(attn\.(qkv|proj)|mlp\.fc[12])"
                r"|attn_pool\.(q|kv|proj|mlp\.fc[12]))|projector\.fc[123]"
                r"|language_model\.(lm_head|model\.layers\.\d+\.(self_attn\.[qkvo]_proj|mlp\.(gate|up|down)_proj))")


def train_tokenizer():
    """A Llama-2-style tokenizer (SentencePiece BPE conventions as HF's converter writes them) on a few words."""
    from tokenizers import Tokenizer, decoders, models, normalizers, pre_tokenizers, processors, trainers

    tok = Tokenizer(models.BPE(unk_token="<unk>", byte_fallback=True, fuse_unk=True))
    # Trained with pieces that start at "▁" word boundaries, as SentencePiece's do.
    tok.pre_tokenizer = pre_tokenizers.Metaspace(replacement="▁", prepend_scheme="first", split=True)
    tasks = ["pick up the black bowl", "place it on the plate", "open the top drawer", "put the cream cheese in the bowl",
             "turn on the stove", "push the plate to the front", "put the wine bottle on top of the cabinet"]
    corpus = [f"In: What action should the robot take to {t}?\nOut:" for t in tasks] * 5
    # Few merges: common words become one piece, rarer ones stay split, so prompts exercise the BPE.
    trainer = trainers.BpeTrainer(vocab_size=120, special_tokens=["<unk>", "<s>", "</s>"], show_progress=False,
                                  initial_alphabet=["▁"])
    tok.train_from_iterator(corpus, trainer)
    # Then exactly the structure transformers' LlamaConverter gives Llama-2's tokenizer.json: no
    # pre-tokenizer, "▁" prepended and spaces replaced by the normalizer (the merges, learned within words,
    # never cross a "▁"), and the SentencePiece-style decoder.
    tok.normalizer = normalizers.Sequence([normalizers.Prepend("▁"), normalizers.Replace(" ", "▁")])
    tok.pre_tokenizer = None
    tok.decoder = decoders.Sequence([decoders.Replace("▁", " "), decoders.ByteFallback(), decoders.Fuse(), decoders.Strip(" ", 1, 0)])
    tok.post_processor = processors.TemplateProcessing(single="<s> $A", pair="<s> $A <s> $B", special_tokens=[("<s>", 1)])
    from transformers import LlamaTokenizerFast

    hf = LlamaTokenizerFast(tokenizer_object=tok, bos_token="<s>", eos_token="</s>", unk_token="<unk>",
                            add_bos_token=True, add_eos_token=False, legacy=False, padding_side="right")
    hf.add_special_tokens({"pad_token": "<PAD>"})  # OpenVLA adds <PAD> after Llama's vocabulary
    return hf


class Vla(torch.nn.Module):
    """The module tree of OpenVLAForActionPrediction, for the names PEFT and the shards use."""

    def __init__(self, dino, siglip, projector, llm):
        super().__init__()
        self.vision_backbone = torch.nn.Module()
        self.vision_backbone.featurizer, self.vision_backbone.fused_featurizer = dino, siglip
        self.projector = torch.nn.Module()
        for i, lin in enumerate(projector):
            setattr(self.projector, f"fc{i + 1}", lin)
        self.language_model = llm


def build_base(vocab, gen):
    from transformers import LlamaConfig, LlamaForCausalLM

    T = TINY
    dino = prismatic_vit("vit_large_patch14_reg4_dinov2", T["dino"], gen)
    siglip = prismatic_vit("vit_so400m_patch14_siglip_224", T["siglip"], gen)
    g = T["llm"]
    cfg = LlamaConfig(
        hidden_size=g["hidden"], intermediate_size=g["intermediate"], num_hidden_layers=g["layers"],
        num_attention_heads=g["heads"], num_key_value_heads=g["kv_heads"], vocab_size=vocab,
        rms_norm_eps=g["rms_eps"], rope_theta=g["theta"], max_position_embeddings=256, attention_bias=False,
        mlp_bias=False, attn_implementation="eager", pad_token_id=vocab - 64 if vocab > 64 else 0,
    )
    llm = LlamaForCausalLM(cfg)
    randomize(llm, gen, std=0.2)
    d = g["hidden"]
    vision_dim = T["dino"]["width"] + T["siglip"]["width"]
    projector = [linear(vision_dim, 4 * vision_dim, gen), linear(4 * vision_dim, d, gen), linear(d, d, gen)]
    return Vla(dino, siglip, projector, llm.eval()).eval(), cfg


def bf16_round(module):
    with torch.no_grad():
        for p in module.parameters():
            p.copy_(p.to(torch.bfloat16).float())


def write_shards(state, n_shards, ckpt):
    """save_pretrained's layout: model-0000i-of-0000n.safetensors (metadata format=pt) + the index."""
    names = sorted(state)
    per = (len(names) + n_shards - 1) // n_shards
    weight_map, total = {}, 0
    for i in range(n_shards):
        shard = f"model-{i + 1:05d}-of-{n_shards:05d}.safetensors"
        part = {n: state[n].to(torch.bfloat16).contiguous() for n in names[i * per:(i + 1) * per]}
        save_file(part, ckpt / shard, metadata={"format": "pt"})
        for n, t in part.items():
            weight_map[n] = shard
            total += t.numel() * 2
    (ckpt / "model.safetensors.index.json").write_text(json.dumps({"metadata": {"total_size": total}, "weight_map": weight_map}, indent=2))


def stats_entry(dim, gen, mask=None):
    lo = torch.rand(dim, generator=gen) * -1.0 - 0.2
    hi = torch.rand(dim, generator=gen) * 1.0 + 0.2
    e = {
        "mean": ((lo + hi) / 2).tolist(), "std": ((hi - lo) / 4).tolist(), "max": (hi * 1.2).tolist(),
        "min": (lo * 1.2).tolist(), "q01": lo.tolist(), "q99": hi.tolist(),
    }
    if mask is not None:
        e["mask"] = mask
    return e


def unnormalize(a, st):
    lo, hi = torch.tensor(st["q01"]), torch.tensor(st["q99"])
    mask = torch.tensor(st.get("mask", [True] * len(st["q01"])))
    return torch.where(mask, 0.5 * (a + 1) * (hi - lo + 1e-8) + lo, a)


def normalize_proprio(p, st):
    lo, hi = torch.tensor(st["q01"]), torch.tensor(st["q99"])
    mask = torch.tensor(st.get("mask", [True] * len(st["q01"])))
    return torch.clamp(torch.where(mask, 2 * (p - lo) / (hi - lo + 1e-8) - 1, p), -1.0, 1.0)


def film_features(vit, x, language):
    """FiLMedVisionTransformer's features: patch tokens after block depth-2, each FiLM-wrapped block given the
    mean language embedding (B, D_llm)."""
    h = vit.norm_pre(vit.patch_drop(vit._pos_embed(vit.patch_embed(x))))
    for blk in list(vit.blocks)[:len(vit.blocks) - 1]:
        h = blk(h, language)
    return h[:, vit.num_prefix_tokens:]


def predict(vla, proprio_proj, head, pixel_values, proprio_norm, ids, suffix_id, film=False):
    """modeling_prismatic.predict_action with the L1 head, batch 1. `film`: the towers' blocks are FiLM-wrapped
    (scripts/gen_oft_film_checkpoint.py) and take the mean embedding of the non-action tokens (BOS, prompt, stop)."""
    T = TINY
    llm = vla.language_model
    k = T["chunk"] * T["action_dim"]
    if ids[-1] != suffix_id:
        ids = ids + [suffix_id]
    with torch.no_grad():
        emb = llm.get_input_embeddings()
        text = emb(torch.tensor(ids))
        stop = emb(torch.tensor([2]))
        language = torch.cat([text, stop]).mean(0, keepdim=True)
        tower = (lambda vit, x: film_features(vit, x, language)) if film else vit_features
        # FiLMedPrismaticVisionBackbone keeps the towers under its own `vision_backbone`.
        backbone = vla.vision_backbone.vision_backbone if film else vla.vision_backbone
        feats = []
        for i in range(T["num_images"]):
            img = pixel_values[:, 6 * i: 6 * i + 6]
            feats.append(torch.cat([tower(backbone.featurizer, img[:, :3]), tower(backbone.fused_featurizer, img[:, 3:])], 2))
        x = torch.cat(feats, 1)
        p = vla.projector
        x = p.fc3(F.gelu(p.fc2(F.gelu(p.fc1(x)))))
        prop = proprio_proj[1](F.gelu(proprio_proj[0](proprio_norm[None]))).unsqueeze(1)
        vision = torch.cat([x, prop], 1)[0]
        row = torch.cat([text[:1], vision, text[1:], torch.zeros(k, text.shape[1]), stop])[None]
        hid = llama_hidden(llm.model, row, torch.ones(1, row.shape[1]))
        nv = vision.shape[0]
        act_h = hid[:, nv + len(ids) - 1: nv + len(ids) - 1 + k]
        return head(act_h.reshape(1, T["chunk"], -1))[0]


def preprocess_fixture(gen):
    import tensorflow as tf

    out = {}
    for name, (h, w, size) in {"down": (37, 45, 24), "up": (16, 20, 24)}.items():
        img = (torch.rand(h, w, 3, generator=gen) * 255).round().to(torch.uint8).numpy()
        resized = tf.image.resize(img, (size, size), method="lanczos3", antialias=True)
        resized = tf.cast(tf.clip_by_value(tf.round(resized), 0, 255), tf.uint8)
        # center_crop_image: uint8 → [0, 1] float, crop_and_resize the sqrt(0.9) box back to size, → uint8.
        f = tf.image.convert_image_dtype(resized, tf.float32)[None]
        # crop_and_resize's box as openvla_utils computes it, in float32.
        side = tf.reshape(tf.clip_by_value(tf.sqrt(0.9), 0, 1), shape=(1,))
        off = (1 - side) / 2
        box = tf.stack([off, off, off + side, off + side], axis=1)
        crop = tf.image.crop_and_resize(f, box, tf.range(1), (size, size))[0]
        crop = tf.image.convert_image_dtype(tf.clip_by_value(crop, 0, 1), tf.uint8, saturate=True)
        out[f"{name}.input"] = torch.from_numpy(img)
        out[f"{name}.resized"] = torch.from_numpy(resized.numpy())
        out[f"{name}.cropped"] = torch.from_numpy(crop.numpy())
    save_file({k: v.contiguous() for k, v in out.items()}, ROOT / "preprocess.safetensors")


def write_config_and_statistics(tokenizer, llm_cfg, gen, ckpt):
    """config.json (OpenVLAConfig's fields, norm_stats included) and dataset_statistics.json; returns the statistics."""
    T = TINY
    config = {
        "architectures": ["OpenVLAForActionPrediction"],
        "auto_map": {"AutoConfig": "configuration_prismatic.OpenVLAConfig", "AutoModelForVision2Seq": "modeling_prismatic.OpenVLAForActionPrediction"},
        "model_type": "openvla", "arch_specifier": "no-align+fused-gelu-mlp", "vision_backbone_id": "dinosiglip-vit-so-224px",
        "llm_backbone_id": "llama2-7b-pure", "hf_llm_id": "meta-llama/Llama-2-7b-hf", "use_fused_vision_backbone": True,
        "image_resize_strategy": "resize-naive", "image_sizes": [T["image_size"], T["image_size"]],
        "timm_model_ids": ["vit_large_patch14_reg4_dinov2.lvd142m", "vit_so400m_patch14_siglip_224"],
        "timm_override_act_layers": [None, None], "llm_max_length": 2048, "n_action_bins": 256,
        "output_projector_states": False, "pad_to_multiple_of": 64, "pad_token_id": tokenizer.pad_token_id,
        "torch_dtype": "bfloat16", "transformers_version": "4.40.1",
        "text_config": {k: v for k, v in llm_cfg.to_dict().items() if k in (
            "model_type", "hidden_size", "intermediate_size", "num_hidden_layers", "num_attention_heads",
            "num_key_value_heads", "rms_norm_eps", "rope_theta", "max_position_embeddings", "vocab_size", "pad_token_id", "torch_dtype")},
    }
    stats = {
        UNNORM_KEY: {"action": stats_entry(T["action_dim"], gen, mask=[True] * (T["action_dim"] - 1) + [False]),
                     "proprio": stats_entry(T["proprio_dim"], gen), "num_transitions": 1000, "num_trajectories": 10},
        "libero_object_no_noops": {"action": stats_entry(T["action_dim"], gen), "proprio": stats_entry(T["proprio_dim"], gen),
                                   "num_transitions": 900, "num_trajectories": 9},
    }
    config["norm_stats"] = stats
    (ckpt / "config.json").write_text(json.dumps(config, indent=2))
    (ckpt / "dataset_statistics.json").write_text(json.dumps(stats, indent=2))
    return stats


def save_heads(head, proprio_proj, ckpt):
    """action_head-- and proprio_projector--150000_checkpoint.pt: torch.save of DDP state dicts (`module.`), bf16."""
    def ddp(prefix_modules):
        return {f"module.{n}": v.to(torch.bfloat16).contiguous() for n, v in prefix_modules.items()}

    torch.save(ddp({"model." + n: v for n, v in head.state_dict().items()}), ckpt / "action_head--150000_checkpoint.pt")
    pp = {}
    for i, lin in enumerate(proprio_proj):
        pp[f"fc{i + 1}.weight"], pp[f"fc{i + 1}.bias"] = lin.weight.detach(), lin.bias.detach()
    torch.save(ddp(pp), ckpt / "proprio_projector--150000_checkpoint.pt")


def print_sizes(root, note=""):
    """Each fixture file's size and the total, to keep the committed fixtures small."""
    total = 0
    for f in sorted(root.rglob("*")):
        if f.is_file():
            total += f.stat().st_size
            print(f"{f.relative_to(root)}: {f.stat().st_size / 1024:.1f} KB")
    print(f"total {total / 1024:.0f} KB{note}")


def main():
    from peft import LoraConfig, PeftModel, get_peft_model

    global CKPT
    # `--memory-probe DIR`: the same layout with a 155M-parameter LLM, written to DIR (never committed), for
    # measuring the loader's peak memory; no reference outputs.
    probe = sys.argv[sys.argv.index("--memory-probe") + 1] if "--memory-probe" in sys.argv else None
    if probe:
        CKPT = Path(probe)
        TINY["llm"].update(hidden=1024, intermediate=2816, layers=12, heads=8, kv_heads=8)
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(4321)
    if CKPT.exists():
        shutil.rmtree(CKPT)
    CKPT.mkdir(parents=True)
    T = TINY

    tokenizer = train_tokenizer()
    vocab = (len(tokenizer) + 63) // 64 * 64  # OpenVLA pads the vocabulary to a multiple of 64
    tokenizer.save_pretrained(CKPT)
    for extra in ("chat_template.jinja",):
        (CKPT / extra).unlink(missing_ok=True)
    suffix_id = tokenizer.convert_tokens_to_ids("▁")
    assert suffix_id != tokenizer.unk_token_id

    vla, llm_cfg = build_base(vocab, gen)
    d = T["llm"]["hidden"]
    proprio_proj = [linear(T["proprio_dim"], d, gen, 0.3), linear(d, d, gen)]
    head = MLPResNet(T["head_blocks"], d * T["action_dim"], T["head_hidden"], T["action_dim"])
    randomize(head, gen, 0.2)
    for m in [head, *proprio_proj]:
        bf16_round(m)

    # LoRA on every linear layer, saved by PEFT relative to the base; B made non-zero so it matters.
    # Every linear layer, by a full-path regex: a list of leaf names ("proj", ...) would also put a LoRA on the
    # towers' patch_embed.proj convolution, which PEFT matches by name whatever the module type.
    linear_paths = [n for n, m in vla.named_modules() if isinstance(m, torch.nn.Linear)]
    targets = LINEAR_REGEX
    assert all(re.fullmatch(targets, n) for n in linear_paths) and not any(
        re.fullmatch(targets, n) for n, m in vla.named_modules() if n and not isinstance(m, torch.nn.Linear))
    lora_cfg = LoraConfig(r=LORA_R, lora_alpha=LORA_ALPHA, lora_dropout=0.0, target_modules=targets, init_lora_weights="gaussian")
    peft_model = get_peft_model(vla, lora_cfg)
    with torch.no_grad():
        for n, p in peft_model.named_parameters():
            if "lora_B" in n:
                p.copy_(torch.randn(p.shape, generator=gen) * 0.05)
    peft_model.save_pretrained(CKPT / "lora_adapter")
    merged = peft_model.merge_and_unload()
    state = {n: t for n, t in merged.state_dict().items()}
    write_shards(state, 2, CKPT)

    stats = write_config_and_statistics(tokenizer, llm_cfg, gen, CKPT)
    save_heads(head, proprio_proj, CKPT)

    if probe:
        size = sum(f.stat().st_size for f in CKPT.rglob("*") if f.is_file())
        print(f"{CKPT}: {size / 1e6:.1f} MB")
        return
    # --- Reference outputs from the weights as stored (bf16 shards read back, f32 compute).
    stored = {}
    for f in sorted(CKPT.glob("model-*.safetensors")):
        stored.update({n: t.float() for n, t in load_file(f).items()})
    base_vla, _ = build_base(vocab, torch.Generator().manual_seed(0))
    base_vla.load_state_dict(stored, strict=True)
    s = T["image_size"]
    raw = (torch.rand(len(INSTRUCTIONS), T["num_images"], 3, s, s, generator=gen) * 255).round() / 255
    dino_mean, dino_std = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1), torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    pixel_values = torch.cat([torch.cat([(raw[:, i] - dino_mean) / dino_std, (raw[:, i] - 0.5) / 0.5], 1) for i in range(T["num_images"])], 1)
    st = stats[UNNORM_KEY]
    # Spread past q01/q99 so that the clip to [-1, 1] matters.
    proprio = torch.randn(len(INSTRUCTIONS), T["proprio_dim"], generator=gen) * 0.8

    # The adapter applied unmerged (PEFT's forward) on top of the shards as the base.
    shards_as_base, _ = build_base(vocab, torch.Generator().manual_seed(0))
    shards_as_base.load_state_dict(stored, strict=True)
    with_adapter = PeftModel.from_pretrained(shards_as_base, CKPT / "lora_adapter").eval()
    ref = {"raw_images": raw, "proprio": proprio}
    actions, actions_lora, norm_actions = [], [], []
    for b, instruction in enumerate(INSTRUCTIONS):
        prompt = f"In: What action should the robot take to {instruction.lower()}?\nOut:"
        ids = tokenizer(prompt).input_ids
        ref[f"prompt_ids.{b}"] = torch.tensor(ids, dtype=torch.int64)
        pn = normalize_proprio(proprio[b], st["proprio"])
        a = predict(base_vla, proprio_proj, head, pixel_values[b:b + 1], pn, ids, suffix_id)
        norm_actions.append(a)
        actions.append(unnormalize(a, st["action"]))
        a2 = predict(with_adapter.base_model.model, proprio_proj, head, pixel_values[b:b + 1], pn, ids, suffix_id)
        actions_lora.append(unnormalize(a2, st["action"]))
    ref["normalized_actions"] = torch.stack(norm_actions)
    ref["actions"] = torch.stack(actions)
    ref["actions_with_lora_adapter"] = torch.stack(actions_lora)
    assert (ref["actions"] - ref["actions_with_lora_adapter"]).abs().max() > 1e-3, "the adapter must change the actions"
    save_file({k: v.contiguous() for k, v in ref.items()}, ROOT / "reference.safetensors",
              metadata={"instructions": json.dumps(INSTRUCTIONS), "unnorm_key": UNNORM_KEY, "suffix_id": str(suffix_id)})

    preprocess_fixture(gen)
    print_sizes(ROOT)


if __name__ == "__main__":
    main()
