#!/usr/bin/env python3
"""Reference fixtures for the CLIP-RT+ adapter (adapters/clip-rt/tests/) and its bundled tokenizer.

Runs the reference on PyTorch CPU: `open_clip_torch==2.24.0` (the open_clip CLIP-RT+ vendors), with the tiny
geometry of `ClipRtConfig::tiny()`:
- the towers are open_clip's own `CLIP(embed_dim=32, quick_gelu=True, vision_cfg=..., text_cfg=...)`, its text
  tower built as a `TextTransformer` and attached the way `CLIP(use_action_decoder=True)` attaches it (the
  module is registered as `text` *and* its parts at the top level), so that the state dict holds every text
  tensor under both spellings, as CLIP-RT+ checkpoints do;
- the action decoder is open_clip's public `TextTransformer(context_length=2 + K, no_causal_mask=True,
  pool_type='none', act_layer=QuickGELU)`, attached as `text2` and as the `*2` names, used as CLIP-RT+'s
  `decode_action` uses it: [img_feat, inst_feat, token_embedding2(pad_id 0) × K] + positional_embedding2 →
  transformer2 → ln_final2 → @ text_projection2, positions 2.. → (B, chunk, action_dim · D) → MLPResNet;
- a Mixture of Action Queries (N = 4, token preserving router: [img_feat, inst_feat] flattened → linear →
  softmax(g / τ) → Σ p_i Q_i) in place of the pad tokens, for the MAQ path (CLIP-RT+ has no public MAQ code).

Writes
- fixtures/clip_rt/checkpoint/: `open_clip_config.json` ({"model_cfg", "preprocess_cfg"} as open_clip's
  hub export writes it), `open_clip_pytorch_model.bin.gz` (the torch.save state dict, gzipped), `tokenizer.json`;
- fixtures/clip_rt/epoch_1.pt.gz: a training checkpoint as open_clip's trainer saves it under DDP
  ({"epoch", "name", "state_dict" with `module.` prefixes, "optimizer"}), gzipped;
- fixtures/clip_rt/expected.safetensors: inputs and open_clip's outputs (image/text features, actions,
  MAQ actions, the MAQ tensors, resize inputs/outputs of torchvision's antialiased bicubic resize);
- fixtures/clip_rt/token_ids.json: open_clip's token ids for the LIBERO prompt of each instruction and for a
  set of ASCII strings;
- adapters/clip-rt/assets/clip_tokenizer.json: the CLIP BPE as a `tokenizers` tokenizer.json (the same bytes
  as the fixture's), generated from open_clip's `bpe_simple_vocab_16e6.txt.gz` (OpenAI CLIP's vocabulary,
  MIT License, Copyright (c) 2021 OpenAI).

The token tables have 49,408 rows; only the rows the fixture's ids read (and row 0 of the decoder's) are
kept random, the rest are zero, so that the gzipped pickles stay small. torch.save writes its zip entries
uncompressed, which is what candle's reader needs: the tests gunzip the files into a temporary directory.

Setup (CPU only, never committed):
    python3.11 -m venv .venv-clip
    .venv-clip/bin/pip install torch open_clip_torch==2.24.0 safetensors
    .venv-clip/bin/python scripts/gen_clip_rt_fixtures.py
"""

import copy
import gzip
import io
import json
import random
import shutil
from pathlib import Path

import open_clip
import torch
import torch.nn.functional as F
import torchvision.transforms.functional as TF
from open_clip.constants import OPENAI_DATASET_MEAN, OPENAI_DATASET_STD
from open_clip.transformer import QuickGELU, TextTransformer
from safetensors.torch import save_file

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "fixtures" / "clip_rt"
ASSET = ROOT / "adapters" / "clip-rt" / "assets" / "clip_tokenizer.json"

# Must equal ClipRtConfig::tiny() (the Rust test compares it with open_clip_config.json).
EMBED_DIM = 32
VISION_CFG = dict(image_size=28, layers=2, width=64, head_width=16, patch_size=14)
TEXT_CFG = dict(context_length=77, vocab_size=49408, width=32, heads=4, layers=2)
CHUNK, ACTION_DIM = 8, 7
K = CHUNK * ACTION_DIM
NUM_QUERIES = 4
TAU_INFERENCE = 0.5  # TemperatureSchedule::default().end
PROMPT = "what motion should the robot arm perform to complete the instruction '{}'?"

INSTRUCTIONS = [
    "put the bowl on the stove",
    "open the middle drawer of the cabinet",
    "pick up the alphabet soup and place it in the basket",
    "turn on the stove and put the moka pot on it",
    "put both the alphabet soup and the tomato sauce in the basket",
    "KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it",
    "  Put the  wine bottle\ton top of the cabinet ",
    "don't knock over the 2 cups; move 10cm left!",
    "put the black bowl in the bottom drawer of the cabinet and close it " * 3,
]


def clip_tokenizer_json() -> str:
    """open_clip's SimpleTokenizer (which reads bpe_simple_vocab_16e6.txt.gz) as a `tokenizers` JSON: NFC,
    whitespace runs → one space, lowercase; open_clip's split regex; byte-level alphabet; BPE with `</w>`."""
    tok = open_clip.tokenizer.SimpleTokenizer()
    merges = [f"{a} {b}" for (a, b), _ in sorted(tok.bpe_ranks.items(), key=lambda kv: kv[1])]
    special = ["<start_of_text>", "<end_of_text>"]
    split = r"<start_of_text>|<end_of_text>|'s|'t|'re|'ve|'m|'ll|'d|[\p{L}]+|[\p{N}]|[^\s\p{L}\p{N}]+"
    spec = {
        "version": "1.0",
        "truncation": None,
        "padding": None,
        "added_tokens": [
            {"id": tok.encoder[s], "content": s, "single_word": False, "lstrip": False, "rstrip": False,
             "normalized": True, "special": True}
            for s in special
        ],
        "normalizer": {"type": "Sequence", "normalizers": [
            {"type": "NFC"},
            {"type": "Replace", "pattern": {"Regex": r"\s+"}, "content": " "},
            {"type": "Lowercase"},
        ]},
        "pre_tokenizer": {"type": "Sequence", "pretokenizers": [
            {"type": "Split", "pattern": {"Regex": split}, "behavior": "Removed", "invert": True},
            {"type": "ByteLevel", "add_prefix_space": False, "trim_offsets": True, "use_regex": False},
        ]},
        "post_processor": None,
        "decoder": {"type": "BPEDecoder", "suffix": "</w>"},
        "model": {
            "type": "BPE", "dropout": None, "unk_token": None, "continuing_subword_prefix": "",
            "end_of_word_suffix": "</w>", "fuse_unk": False, "byte_fallback": False, "ignore_merges": False,
            "vocab": tok.encoder, "merges": merges,
        },
    }
    assert len(tok.encoder) == 49408 and tok.encoder["<end_of_text>"] == 49407
    return json.dumps(spec, ensure_ascii=False, separators=(",", ":")) + "\n"


def ascii_strings(n: int, rng: random.Random):
    """Mixed-case words, digits, apostrophes, punctuation and odd whitespace (no '&': open_clip unescapes
    HTML entities, which the tokenizer.json does not)."""
    words = ["robot", "Arm", "pick", "PLACE", "the", "mug", "drawer", "isn't", "we'll", "they've", "I'm", "you'd",
             "block-3", "x2", "42", "3.14", "left/right", "(open)", "[close]", "bowl's", "e-mail", "\"quoted\"",
             "semi;colon", "what?!", "a", "zz", "stove", "ketchup", "cabinet", "moka", "#tag", "$5", "100%", "~tilde"]
    seps = [" ", "  ", "\t", "\n", " , ", ". ", "-", ""]
    out = []
    for _ in range(n):
        k = rng.randint(1, 12)
        s = "".join(rng.choice(words) + rng.choice(seps) for _ in range(k))
        if rng.random() < 0.3:
            s = "".join(chr(rng.randint(33, 126)) for _ in range(rng.randint(1, 30))).replace("&", "+")
        out.append(s)
    return out


class MLPResNet(torch.nn.Module):
    """CLIP-RT+'s action head: LN → fc1 → ReLU → blocks × [x + ReLU(Linear(LN(x)))] → LN → fc2."""

    def __init__(self, num_blocks, input_dim, hidden_dim, output_dim):
        super().__init__()
        self.layer_norm1 = torch.nn.LayerNorm(input_dim)
        self.fc1 = torch.nn.Linear(input_dim, hidden_dim)
        self.mlp_resnet_blocks = torch.nn.ModuleList(
            [torch.nn.Module() for _ in range(num_blocks)])
        for b in self.mlp_resnet_blocks:
            b.ffn = torch.nn.Sequential(torch.nn.LayerNorm(hidden_dim), torch.nn.Linear(hidden_dim, hidden_dim), torch.nn.ReLU())
        self.layer_norm2 = torch.nn.LayerNorm(hidden_dim)
        self.fc2 = torch.nn.Linear(hidden_dim, output_dim)

    def forward(self, x):
        x = torch.relu(self.fc1(self.layer_norm1(x)))
        for b in self.mlp_resnet_blocks:
            x = x + b.ffn(x)
        return self.fc2(self.layer_norm2(x))


class ClipRtLayout(torch.nn.Module):
    """The attribute layout of CLIP-RT+'s `CLIP(use_action_decoder=True)`: `visual`, `text` with its parts also
    at the top level, `text2` with its parts as the `*2` names, `action_head`, `logit_scale`."""

    def __init__(self, clip, text, decoder, head):
        super().__init__()
        self.visual = clip.visual
        self.text = text
        self.transformer = text.transformer
        self.token_embedding = text.token_embedding
        self.positional_embedding = text.positional_embedding
        self.ln_final = text.ln_final
        self.text_projection = text.text_projection
        self.text2 = decoder
        self.transformer2 = decoder.transformer
        self.token_embedding2 = decoder.token_embedding
        self.positional_embedding2 = decoder.positional_embedding
        self.ln_final2 = decoder.ln_final
        self.text_projection2 = decoder.text_projection
        self.action_head = head
        self.logit_scale = clip.logit_scale


def randomize(module, gen, std=0.1):
    """Random values everywhere, so that no path hides behind a zero bias or a unit norm, on a grid of 1/128:
    values with few mantissa bits compress, and the gzipped pickles stay small."""
    with torch.no_grad():
        for _, m in module.named_modules():
            is_norm = isinstance(m, torch.nn.LayerNorm)
            for name, p in m.named_parameters(recurse=False):
                noise = torch.randn(p.shape, generator=gen) * std
                p.copy_(1.0 + noise if is_norm and name == "weight" else p + noise)
                p.copy_(torch.round(p * 128) / 128)


def decode_actions(model, img, inst, queries):
    """CLIP-RT+'s decode_action + action head, with `queries (B, K, D)` where the pad embeddings go."""
    x = torch.cat([img[:, None], inst[:, None], queries], 1) + model.positional_embedding2
    x = model.transformer2(x.permute(1, 0, 2), attn_mask=None).permute(1, 0, 2)  # 2.24 is sequence-first
    x = model.ln_final2(x) @ model.text_projection2
    return model.action_head(x[:, 2:].reshape(x.shape[0], CHUNK, -1))


def write_gz(obj, path):
    buf = io.BytesIO()
    torch.save(obj, buf)
    with open(path, "wb") as raw, gzip.GzipFile(fileobj=raw, mode="wb", compresslevel=9, mtime=0) as f:
        f.write(buf.getvalue())


def main():
    gen = torch.Generator().manual_seed(0)
    torch.manual_seed(0)
    clip = open_clip.model.CLIP(embed_dim=EMBED_DIM, vision_cfg=VISION_CFG, text_cfg=TEXT_CFG, quick_gelu=True)
    # The text tower as a module of its own (CLIP-RT+ registers it as `text`); CLIP's attributes point into it.
    text = TextTransformer(**TEXT_CFG, output_dim=EMBED_DIM, act_layer=QuickGELU)
    for name in ("transformer", "token_embedding", "positional_embedding", "ln_final", "text_projection"):
        setattr(clip, name, getattr(text, name))
    decoder = TextTransformer(context_length=2 + K, vocab_size=TEXT_CFG["vocab_size"], width=TEXT_CFG["width"],
                              heads=TEXT_CFG["heads"], layers=TEXT_CFG["layers"], output_dim=EMBED_DIM,
                              no_causal_mask=True, pool_type="none", act_layer=QuickGELU)
    head = MLPResNet(2, ACTION_DIM * EMBED_DIM, EMBED_DIM, ACTION_DIM)
    model = ClipRtLayout(clip, text, decoder, head).eval()
    randomize(model, gen)

    tokenizer = open_clip.get_tokenizer("ViT-H-14-378-quickgelu")
    prompts = [PROMPT.format(i) for i in INSTRUCTIONS]
    prompt_ids = tokenizer(prompts)  # (n, 77) int64
    strings = ascii_strings(150, random.Random(0))
    string_ids = tokenizer(strings)
    with torch.no_grad():  # only the rows read stay random: the pickles then gzip to little
        used = torch.zeros(TEXT_CFG["vocab_size"], dtype=torch.bool)
        used[prompt_ids.flatten()] = True
        model.token_embedding.weight[~used] = 0
        model.token_embedding2.weight[1:] = 0

    b = 3
    images = torch.rand(b, 3, 28, 28, generator=gen)
    mean = torch.tensor(OPENAI_DATASET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(OPENAI_DATASET_STD).view(1, 3, 1, 1)
    batch_ids = prompt_ids[[0, 2, 7]]
    with torch.no_grad():
        img = clip.encode_image((images - mean) / std, normalize=True)
        inst = clip.encode_text(batch_ids, normalize=True)
        all_text = clip.encode_text(prompt_ids, normalize=True)
        pads = model.token_embedding2(torch.zeros(b, K, dtype=torch.long))  # pad_id 0
        actions = decode_actions(model, img, inst, pads)

        maq_queries = torch.randn(NUM_QUERIES, K, TEXT_CFG["width"], generator=gen)
        router = torch.nn.Linear(2 * EMBED_DIM, NUM_QUERIES)
        randomize(router, gen, std=0.3)
        gates = torch.softmax(router(torch.cat([img, inst], 1)) / TAU_INFERENCE, 1)
        maq_actions = decode_actions(model, img, inst, (gates @ maq_queries.reshape(NUM_QUERIES, -1)).reshape(b, K, -1))

    # torchvision's tensor resize (antialiased bicubic, PIL's kernel) + center crop, down and up.
    resize = {}
    for name, (h, w) in {"down": (40, 52), "up": (20, 17)}.items():
        raw = torch.rand(2, 3, h, w, generator=gen)
        r = TF.resize(raw, 28, interpolation=TF.InterpolationMode.BICUBIC, antialias=True)
        resize[f"resize.{name}.input"] = raw
        resize[f"resize.{name}.output"] = TF.center_crop(r, 28)

    OUT.mkdir(parents=True, exist_ok=True)
    ckpt = OUT / "checkpoint"
    ckpt.mkdir(exist_ok=True)
    model_cfg = {"embed_dim": EMBED_DIM, "quick_gelu": True, "vision_cfg": VISION_CFG, "text_cfg": TEXT_CFG}
    preprocess_cfg = {"mean": list(OPENAI_DATASET_MEAN), "std": list(OPENAI_DATASET_STD),
                      "interpolation": "bicubic", "resize_mode": "shortest"}
    (ckpt / "open_clip_config.json").write_text(json.dumps({"model_cfg": model_cfg, "preprocess_cfg": preprocess_cfg}, indent=2) + "\n")
    state = model.state_dict()
    write_gz(state, ckpt / "open_clip_pytorch_model.bin.gz")
    # Some optimizer state, as the trainer saves it; stepped on a copy, so that the saved weights are the model's.
    stepped = copy.deepcopy(head)
    opt = torch.optim.AdamW(stepped.parameters(), lr=1e-3)
    stepped(torch.randn(1, CHUNK, ACTION_DIM * EMBED_DIM)).sum().backward()
    opt.step()
    write_gz({"epoch": 1, "name": "tiny-clip-rt", "state_dict": {f"module.{k}": v for k, v in state.items()},
              "optimizer": opt.state_dict()}, OUT / "epoch_1.pt.gz")
    tokenizer_json = clip_tokenizer_json()
    (ckpt / "tokenizer.json").write_text(tokenizer_json)
    ASSET.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(ckpt / "tokenizer.json", ASSET)

    expected = {
        "images": images, "token_ids": batch_ids.to(torch.int64), "image_features": img, "text_features": inst,
        "all_text_features": all_text, "actions": actions, "maq_actions": maq_actions, "maq.gates": gates,
        "maq.action_queries.queries": maq_queries, "maq.action_queries.router.head.fc.weight": router.weight,
        "maq.action_queries.router.head.fc.bias": router.bias, **resize,
    }
    save_file({k: v.detach().contiguous() for k, v in expected.items()}, OUT / "expected.safetensors",
              metadata={"num_queries": str(NUM_QUERIES), "tau": str(TAU_INFERENCE), "batch_prompts": "0,2,7"})
    ids = {"template": PROMPT, "instructions": INSTRUCTIONS, "prompt_ids": prompt_ids.tolist(),
           "strings": strings, "string_ids": string_ids.tolist()}
    (OUT / "token_ids.json").write_text(json.dumps(ids) + "\n")
    for f in sorted(list(OUT.rglob("*.*")) + [ASSET]):
        print(f"{f.relative_to(ROOT)}: {f.stat().st_size / 1024:.0f} KB")


if __name__ == "__main__":
    main()
