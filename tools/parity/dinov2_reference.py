#!/usr/bin/env python3
"""DINOv2 reference timing: transformers' Dinov2Model on random weights of a real config.

Never in CI (the parity fixture is tests/fixtures/dinov2, made by its own make.py).

    /tmp/pyl/bin/pip install transformers          # next to torch (README.md)
    /tmp/pyl/bin/python tools/parity/dinov2_reference.py save /tmp/dinov2-small-random
    /tmp/pyl/bin/python tools/parity/dinov2_reference.py bench --weights /tmp/dinov2-small-random

`save` writes a random transformers Dinov2Model of facebook/dinov2-small's config (ViT-S/14:
hidden 384, 12 layers, 6 heads, 22.06 M parameters, image_size 518, erf GELU, layer_norm_eps 1e-6)
with save_pretrained (f32 safetensors), plus `patch_tokens.safetensors`: the patch tokens
(last_hidden_state[0, 1:]) of the fixed input below, so gpcr can check its full-size output
against transformers (`gpcr bench features --dinov2 DIR`). `bench` loads that folder and prints
one JSON line with the best and median seconds per 518x518 view on --threads threads.
"""
import argparse, json, os, sys, time
import numpy as np
import torch
import transformers
from safetensors.torch import save_file
from transformers import Dinov2Config, Dinov2Model

# facebook/dinov2-small's config.json (the fields that shape the computation).
SMALL = dict(hidden_size=384, num_hidden_layers=12, num_attention_heads=6, mlp_ratio=4,
             hidden_act="gelu", layer_norm_eps=1e-6, image_size=518, patch_size=14,
             num_channels=3, qkv_bias=True, layerscale_value=1.0, use_swiglu_ffn=False)
SIDE = 518


def pixels():
    """The input both sides time: a fixed deterministic image, already normalised.

    gpcr builds the same values from its bench image; for the timing only the shape matters,
    and for the full-size check `save` stores the output of exactly these pixels.
    """
    g = torch.Generator().manual_seed(0)
    return torch.randn(1, 3, SIDE, SIDE, generator=g)


def save(args):
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    model = Dinov2Model(Dinov2Config(**SMALL)).eval()
    with torch.no_grad():
        # Random, at trained-like scales: layer scales ~0.1 (trained ViT-S: 1e-2..1), so the
        # blocks matter; the rest as transformers initialises it.
        for name, p in model.named_parameters():
            if "lambda1" in name:
                p.uniform_(0.05, 0.2)
            elif "norm" in name and name.endswith("bias"):
                p.normal_(0.0, 0.1)
            elif name.endswith("bias"):
                p.normal_(0.0, 0.02)
        model.save_pretrained(args.dir, safe_serialization=True)
        px = pixels()
        out = model(pixel_values=px).last_hidden_state[0, 1:].contiguous()
    save_file({"pixel_values": px[0].contiguous(), "patch_tokens": out},
              os.path.join(args.dir, "patch_tokens.safetensors"),
              metadata={"transformers": transformers.__version__, "torch": torch.__version__})
    n = sum(p.numel() for p in model.parameters())
    print(json.dumps({"dir": args.dir, "parameters": n, "tokens": list(out.shape)}))


DTYPES = {"f32": torch.float32, "f16": torch.float16, "bf16": torch.bfloat16}


def bench(args):
    torch.set_num_threads(args.threads)
    dtype = DTYPES[args.dtype] if args.device != "cpu" else torch.float32
    model = Dinov2Model.from_pretrained(args.weights).eval().to(args.device, dtype)
    px = pixels().to(args.device, dtype)
    times = []
    with torch.no_grad():
        for i in range(args.warmup + args.repeat):
            t0 = time.perf_counter()
            out = model(pixel_values=px).last_hidden_state
            out.sum().item()
            if i >= args.warmup:
                times.append(time.perf_counter() - t0)
    c = model.config
    print(json.dumps({"model": "dinov2", "impl": f"transformers {transformers.__version__} / torch {torch.__version__}",
                      "config": f"hidden {c.hidden_size}, {c.num_hidden_layers} layers, {c.num_attention_heads} heads, {c.hidden_act}",
                      "attn_implementation": getattr(c, "_attn_implementation", None),
                      "device": args.device, "dtype": str(dtype).replace("torch.", ""),
                      "threads": args.threads, "size": [SIDE, SIDE],
                      "seconds": min(times), "median": float(np.median(times))}))


def main():
    ap = argparse.ArgumentParser()
    sub = ap.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("save")
    s.add_argument("dir")
    s.add_argument("--seed", type=int, default=14)
    s.add_argument("--threads", type=int, default=2)
    b = sub.add_parser("bench")
    b.add_argument("--weights", required=True)
    b.add_argument("--threads", type=int, default=2)
    b.add_argument("--warmup", type=int, default=2)
    b.add_argument("--repeat", type=int, default=5)
    b.add_argument("--device", default="cpu")
    b.add_argument("--dtype", choices=list(DTYPES), default="f32", help="on a GPU (the CPU runs f32)")
    a = ap.parse_args()
    save(a) if a.cmd == "save" else bench(a)


if __name__ == "__main__":
    sys.exit(main())
