#!/usr/bin/env python3
"""Reference fixtures for the OpenVLA-OFT adapter (adapters/openvla-oft/tests/parity.rs).

Runs the reference blocks on PyTorch CPU with the tiny geometry of `OftConfig::tiny()`:
- the real timm classes (timm 0.9.16, the version Prismatic pins) for DINOv2-reg4 and SigLIP, built with
  `timm.create_model(<the 7B model id>, img_size=28, embed_dim=..., depth=3, ...)` and read the way
  Prismatic reads them (`get_intermediate_layers(n={depth - 2})`, LayerScale `gamma` renamed `scale_factor`);
- transformers' `LlamaModel` with a bidirectional, pad-only 4D attention mask (what
  moojink/transformers-openvla-oft changes), eager attention;
- the whole OpenVLA-OFT assembly around them, following prismatic/extern/hf/modeling_prismatic.py
  (`predict_action` with an L1 head): FiLM, the fused projector, the proprio token, BOS + patches +
  prompt + zeroed placeholders + </s>, hidden states read from the last prompt token on, MLPResNet head;
  once with the zero placeholders and once with a Mixture of Action Queries (mean pooling router).

Writes fixtures/openvla_oft/{vit,llama,tiny_model}.safetensors (about 700 KB in all, f32).

Setup (CPU only, never committed):
    python3.11 -m venv .venv-oft
    .venv-oft/bin/pip install torch==2.10.0 timm==0.9.16 transformers==4.57.6 safetensors numpy
    .venv-oft/bin/python scripts/gen_oft_fixtures.py
"""

import json
import math
from pathlib import Path

import timm
import torch
import torch.nn.functional as F
from safetensors.torch import save_file
from timm.models.vision_transformer import LayerScale
from transformers import LlamaConfig, LlamaModel

OUT = Path(__file__).resolve().parent.parent / "fixtures" / "openvla_oft"

# Must equal OftConfig::tiny() (the Rust test compares the geometry stored in the metadata).
TINY = dict(
    image_size=28, patch_size=14,
    dino=dict(width=32, depth=3, heads=2, mlp_hidden=64),
    siglip=dict(width=40, depth=3, heads=2, mlp_hidden=60),
    llm=dict(hidden=32, intermediate=64, layers=2, heads=4, kv_heads=2, vocab=300, rms_eps=1e-5, theta=10000.0),
    num_images=2, proprio_dim=5, chunk=3, action_dim=4, head_hidden=32, head_blocks=2,
    bos=1, stop=2, pad=0, suffix=3,
)
NUM_QUERIES = 3
TAU_INFERENCE = 0.5  # TemperatureSchedule::default().end


def randomize(module: torch.nn.Module, gen: torch.Generator, std: float = 0.1) -> None:
    """Replace every parameter with random values, so that no path hides behind a zero or tiny init:
    norm weights near 1, LayerScale near 0.5, the rest N(0, std) (tokens and position embeddings wider)."""
    with torch.no_grad():
        for module_name, m in module.named_modules():
            is_norm = isinstance(m, torch.nn.LayerNorm) or type(m).__name__ == "LlamaRMSNorm"
            for name, p in m.named_parameters(recurse=False):
                noise = torch.randn(p.shape, generator=gen) * std
                if is_norm and name == "weight":
                    p.copy_(1.0 + noise)
                elif name in ("gamma", "scale_factor"):
                    p.copy_(0.5 + 3 * noise)
                elif name in ("cls_token", "reg_token", "pos_embed"):
                    p.copy_(3 * noise)
                else:
                    p.copy_(noise)


def prismatic_vit(model_id: str, geo: dict, gen: torch.Generator) -> torch.nn.Module:
    vit = timm.create_model(
        model_id, pretrained=False, num_classes=0, img_size=TINY["image_size"], embed_dim=geo["width"],
        depth=geo["depth"], num_heads=geo["heads"], mlp_ratio=geo["mlp_hidden"] / geo["width"],
    )
    assert vit.blocks[0].mlp.fc1.out_features == geo["mlp_hidden"]
    randomize(vit, gen)
    # Prismatic's ls_apply_patch: LayerScale.gamma → scale_factor.
    for m in vit.modules():
        if isinstance(m, LayerScale):
            m.scale_factor = torch.nn.Parameter(m.gamma.detach().clone())
            del m.gamma
            m.forward = (lambda ls: (lambda x: x * ls.scale_factor))(m)
    return vit.eval()


def vit_features(vit, x, film=None, language=None):
    """Prismatic's featurizer: patch tokens after block depth-2; with FiLM, OFT's FiLMedVisionTransformerBlock."""
    if film is None:
        return vit.get_intermediate_layers(x, n={len(vit.blocks) - 2})[0]
    h = vit.norm_pre(vit.patch_drop(vit._pos_embed(vit.patch_embed(x))))
    for i, blk in enumerate(vit.blocks):
        gamma, beta = film[i][0](language), film[i][1](language)
        h = h + blk.drop_path1(blk.ls1(blk.attn(blk.norm1(h))))
        h = h * (1 + gamma.view(gamma.shape[0], 1, -1)) + beta.view(beta.shape[0], 1, -1)
        h = h + blk.drop_path2(blk.ls2(blk.mlp(blk.norm2(h))))
        if i == len(vit.blocks) - 2:
            return h[:, vit.num_prefix_tokens:]


def tiny_llama(gen):
    g = TINY["llm"]
    cfg = LlamaConfig(
        hidden_size=g["hidden"], intermediate_size=g["intermediate"], num_hidden_layers=g["layers"],
        num_attention_heads=g["heads"], num_key_value_heads=g["kv_heads"], vocab_size=g["vocab"],
        rms_norm_eps=g["rms_eps"], rope_theta=g["theta"], max_position_embeddings=256, attention_bias=False,
        mlp_bias=False, attn_implementation="eager",
    )
    model = LlamaModel(cfg)
    randomize(model, gen, std=0.2)
    return model.eval()


def bidirectional_mask(valid: torch.Tensor) -> torch.Tensor:
    """(B, S) 1/0 → (B, 1, S, S) additive mask: every query sees every non-pad key."""
    b, s = valid.shape
    neg = torch.finfo(torch.float32).min
    return torch.where(valid[:, None, None, :].bool(), 0.0, neg).expand(b, 1, s, s).contiguous()


def llama_hidden(llm, embeds, valid):
    out = llm(inputs_embeds=embeds, attention_mask=bidirectional_mask(valid), position_ids=torch.arange(embeds.shape[1])[None])
    return out.last_hidden_state


def linear(i, o, gen, std=0.1):
    lin = torch.nn.Linear(i, o)
    randomize(lin, gen, std)
    return lin


class MLPResNet(torch.nn.Module):
    """prismatic/models/action_heads.py's MLPResNet (same module names)."""

    def __init__(self, num_blocks, input_dim, hidden_dim, output_dim):
        super().__init__()
        self.layer_norm1 = torch.nn.LayerNorm(input_dim)
        self.fc1 = torch.nn.Linear(input_dim, hidden_dim)
        self.mlp_resnet_blocks = torch.nn.ModuleList(
            [torch.nn.ModuleDict({"ffn": torch.nn.Sequential(torch.nn.LayerNorm(hidden_dim), torch.nn.Linear(hidden_dim, hidden_dim), torch.nn.ReLU())}) for _ in range(num_blocks)]
        )
        self.layer_norm2 = torch.nn.LayerNorm(hidden_dim)
        self.fc2 = torch.nn.Linear(hidden_dim, output_dim)

    def forward(self, x):
        x = torch.relu(self.fc1(self.layer_norm1(x)))
        for block in self.mlp_resnet_blocks:
            x = block["ffn"](x) + x
        return self.fc2(self.layer_norm2(x))


def main():
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(1234)
    OUT.mkdir(parents=True, exist_ok=True)
    T = TINY
    s, d = T["image_size"], T["llm"]["hidden"]

    dino = prismatic_vit("vit_large_patch14_reg4_dinov2", T["dino"], gen)
    siglip = prismatic_vit("vit_so400m_patch14_siglip_224", T["siglip"], gen)
    assert dino.num_prefix_tokens == 5 and siglip.num_prefix_tokens == 0 and siglip.attn_pool is not None
    llm = tiny_llama(gen)

    # --- Block fixtures: each ViT tower alone, and the bidirectional Llama alone (inputs and outputs only:
    # their weights are the tiny model's, stored once in tiny_model.safetensors).
    images = torch.randn(2, 3, s, s, generator=gen)
    with torch.no_grad():
        vit = {
            "input": images, "dino.output": vit_features(dino, images), "siglip.output": vit_features(siglip, images),
        }
    vit = {k: v.contiguous() for k, v in vit.items()}
    save_file(vit, OUT / "vit.safetensors")

    lengths = [7, 5]
    seq = max(lengths)
    embeds = torch.randn(2, seq, d, generator=gen)
    valid = torch.tensor([[1.0 if j < l else 0.0 for j in range(seq)] for l in lengths])
    with torch.no_grad():
        hidden = llama_hidden(llm, embeds, valid)
        causal = llm(inputs_embeds=embeds, attention_mask=valid.long()).last_hidden_state
    assert (hidden - causal)[0, :-1].abs().max() > 1e-3, "the bidirectional mask must change the result"
    llama = {"input": embeds, "valid": valid, "output": hidden.contiguous()}
    save_file(llama, OUT / "llama.safetensors")

    # --- The whole tiny OpenVLA-OFT, FiLM on, 2 images, proprio, batch of 2 prompts of different lengths.
    vision_dim = T["dino"]["width"] + T["siglip"]["width"]
    film = {name: [(linear(d, geo["width"], gen, 0.05), linear(d, geo["width"], gen, 0.05)) for _ in range(geo["depth"])] for name, geo in (("dino", T["dino"]), ("siglip", T["siglip"]))}
    proj = [linear(vision_dim, 4 * vision_dim, gen), linear(4 * vision_dim, d, gen), linear(d, d, gen)]
    proprio_proj = [linear(T["proprio_dim"], d, gen, 0.3), linear(d, d, gen)]
    embed_tokens = llm.embed_tokens
    lm_head = torch.randn(T["llm"]["vocab"], d, generator=gen) * 0.1  # in the checkpoint, unused
    head = MLPResNet(T["head_blocks"], d * T["action_dim"], T["head_hidden"], T["action_dim"])
    randomize(head, gen, 0.2)
    k = T["chunk"] * T["action_dim"]
    maq_queries = torch.randn(NUM_QUERIES, k, d, generator=gen)
    router = linear(2 * d, NUM_QUERIES, gen, 0.5)

    dino_mean, dino_std = torch.tensor([0.485, 0.456, 0.406]), torch.tensor([0.229, 0.224, 0.225])
    raw = torch.rand(2, T["num_images"], 3, s, s, generator=gen)  # two cameras in [0, 1]
    norm = lambda x, m, sd: (x - m.view(1, 3, 1, 1)) / sd.view(1, 3, 1, 1)
    pixel_values = torch.cat([torch.cat([norm(raw[:, i], dino_mean, dino_std), (raw[:, i] - 0.5) / 0.5], 1) for i in range(T["num_images"])], 1)
    proprio = torch.randn(2, T["proprio_dim"], generator=gen)
    # Prompts start with BOS; the suffix token (Llama's "▁" after "Out:") is appended when missing, as in predict_action.
    prompts = [[T["bos"], 17, 42, 99, 7, 250], [T["bos"], 64, 128, T["suffix"]]]

    def run(queries_fn):
        with torch.no_grad():
            with_suffix = [p if p[-1] == T["suffix"] else p + [T["suffix"]] for p in prompts]
            text = [embed_tokens(torch.tensor(p)) for p in with_suffix]
            stop = embed_tokens(torch.tensor([T["stop"]]))
            # Mean of the non-action text embeddings (BOS, prompt, stop): FiLM's and the router's language.
            language = torch.stack([torch.cat([t, stop]).mean(0) for t in text])
            feats = []
            for i in range(T["num_images"]):
                img = pixel_values[:, 6 * i: 6 * i + 6]
                a = vit_features(dino, img[:, :3], film["dino"], language)
                b = vit_features(siglip, img[:, 3:], film["siglip"], language)
                feats.append(torch.cat([a, b], 2))
            x = torch.cat(feats, 1)
            x = proj[2](F.gelu(proj[1](F.gelu(proj[0](x)))))
            prop = proprio_proj[1](F.gelu(proprio_proj[0](proprio))).unsqueeze(1)
            vision = torch.cat([x, prop], 1)
            placeholders = queries_fn(vision, language)  # (B, K, D)
            rows, lens = [], []
            for bi, t in enumerate(text):
                rows.append(torch.cat([t[:1], vision[bi], t[1:], placeholders[bi], stop]))
                lens.append(rows[-1].shape[0])
            s_max = max(lens)
            pad = embed_tokens(torch.tensor([T["pad"]]))
            emb = torch.stack([torch.cat([r, pad.expand(s_max - r.shape[0], -1)]) for r in rows])
            valid = torch.tensor([[1.0 if j < l else 0.0 for j in range(s_max)] for l in lens])
            hid = llama_hidden(llm, emb, valid)
            nv = vision.shape[1]
            # predict_action: hidden states from NUM_PATCHES + NUM_PROMPT_TOKENS (the last prompt token) on.
            act_h = torch.stack([hid[bi, nv + len(p) - 1: nv + len(p) - 1 + k] for bi, p in enumerate(with_suffix)])
            actions = head(act_h.reshape(2, T["chunk"], -1))
            return actions, act_h

    zero = lambda vision, language: torch.zeros(vision.shape[0], k, d)

    def mixture(vision, language):
        pooled = torch.cat([vision.mean(1), language], 1)  # vision+proprio → one token, language → one token
        gates = torch.softmax(router(pooled) / TAU_INFERENCE, 1)
        return (gates @ maq_queries.reshape(NUM_QUERIES, -1)).reshape(-1, k, d)

    actions, act_h = run(zero)
    maq_actions, _ = run(mixture)

    weights = {}
    weights.update({f"vision_backbone.featurizer.{n}": v for n, v in dino.state_dict().items()})
    weights.update({f"vision_backbone.fused_featurizer.{n}": v for n, v in siglip.state_dict().items()})
    for tower, key in (("dino", "featurizer"), ("siglip", "fused_featurizer")):
        for i, (sc, sh) in enumerate(film[tower]):
            for nm, lin in (("scale", sc), ("shift", sh)):
                weights[f"vision_backbone.{key}.blocks.{i}.{nm}.weight"] = lin.weight
                weights[f"vision_backbone.{key}.blocks.{i}.{nm}.bias"] = lin.bias
    for i, lin in enumerate(proj):
        weights[f"projector.fc{i + 1}.weight"], weights[f"projector.fc{i + 1}.bias"] = lin.weight, lin.bias
    for i, lin in enumerate(proprio_proj):
        weights[f"proprio_projector.fc{i + 1}.weight"], weights[f"proprio_projector.fc{i + 1}.bias"] = lin.weight, lin.bias
    weights.update({f"language_model.model.{n}": v for n, v in llm.state_dict().items()})
    weights["language_model.lm_head.weight"] = lm_head
    weights.update({f"action_head.model.{n}": v for n, v in head.state_dict().items()})
    weights = {n: v.detach().contiguous().float() for n, v in weights.items()}
    maq = {"action_queries.queries": maq_queries, "action_queries.router.head.fc.weight": router.weight.detach(), "action_queries.router.head.fc.bias": router.bias.detach()}

    io = {"raw_images": raw, "proprio": proprio, "actions": actions, "action_hidden_states": act_h, "maq_actions": maq_actions}
    for i, p in enumerate(prompts):
        io[f"prompt.{i}"] = torch.tensor(p, dtype=torch.int64)
    tensors = {**{f"weights.{n}": v for n, v in weights.items()}, **{f"maq.{n}": v.contiguous() for n, v in maq.items()}, **{f"io.{n}": v.contiguous() for n, v in io.items()}}
    save_file(tensors, OUT / "tiny_model.safetensors", metadata={"geometry": json.dumps(TINY), "num_queries": str(NUM_QUERIES)})
    for f in sorted(OUT.glob("*.safetensors")):
        print(f"{f.name}: {f.stat().st_size / 1024:.0f} KB")


if __name__ == "__main__":
    main()
