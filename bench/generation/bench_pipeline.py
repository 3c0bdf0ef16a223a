#!/usr/bin/env python3
"""diffusers' side of `gpcr bench pipeline`: StableDiffusionControlNetPipeline on the same model
folders, device, precision, canvas (VIEW wide, 2*VIEW high), DDIM steps, guidance and batch sizes,
output as 8-bit images (PIL) as gpcr's are. Prints one JSON line: per batch size the best of
`--repeat` timed runs after one warm-up (times after torch.cuda.synchronize() on a GPU), pairs per
second, and the allocator's peak.

    python3 bench/generation/bench_pipeline.py --sd M/sd --controlnet M/controlnet \\
        --view 512 --steps 20 --batch 1 2 4 8 --device cuda --dtype f16
"""
import argparse, json, time
import numpy as np
import torch
from PIL import Image
import diffusers
from diffusers import ControlNetModel, DDIMScheduler, StableDiffusionControlNetPipeline

DTYPES = {"f32": torch.float32, "f16": torch.float16, "bf16": torch.bfloat16}
PROMPT = "a photo of a room, consistent views"


def condition(view, i):
    """gpcr's bench condition: (x + y + 17 i) mod 256 as grey, VIEW wide, 2*VIEW high."""
    y, x = np.mgrid[0 : 2 * view, 0:view]
    v = ((x + y + 17 * i) % 256).astype(np.uint8)
    return Image.fromarray(np.stack([v, v, v], -1))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sd", required=True)
    ap.add_argument("--controlnet", required=True)
    ap.add_argument("--view", type=int, default=512)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--batch", type=int, nargs="+", default=[1, 2, 4, 8])
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--dtype", choices=list(DTYPES), default="f32")
    a = ap.parse_args()
    gpu = a.device.startswith("cuda")
    dtype = DTYPES[a.dtype]
    cn = ControlNetModel.from_pretrained(a.controlnet, torch_dtype=dtype)
    pipe = StableDiffusionControlNetPipeline.from_pretrained(
        a.sd, controlnet=cn, safety_checker=None, feature_extractor=None, torch_dtype=dtype
    )
    pipe.scheduler = DDIMScheduler.from_config(pipe.scheduler.config)
    pipe = pipe.to(a.device)
    pipe.set_progress_bar_config(disable=True)

    def sync():
        if gpu:
            torch.cuda.synchronize()

    def run(n, steps):
        g = [torch.Generator(a.device).manual_seed(i) for i in range(n)]
        images = [condition(a.view, i) for i in range(n)]
        sync()
        t0 = time.perf_counter()
        out = pipe(prompt=[PROMPT] * n, image=images, height=2 * a.view, width=a.view,
                   num_inference_steps=steps, guidance_scale=7.5, controlnet_conditioning_scale=1.0,
                   generator=g, output_type="pil")
        sync()
        assert len(out.images) == n
        return time.perf_counter() - t0

    run(1, 2)  # warm-up
    rows = []
    for n in a.batch:
        if gpu:
            torch.cuda.reset_peak_memory_stats()
        best = min(run(n, a.steps) for _ in range(max(1, a.repeat)))
        rows.append({"batch": n, "seconds": best, "pairs_per_second": n / best, "latency_seconds": best,
                     "peak_device_memory_bytes": torch.cuda.max_memory_reserved() if gpu else None,
                     "peak_device_allocated_bytes": torch.cuda.max_memory_allocated() if gpu else None})
    print(json.dumps({"impl": f"diffusers {diffusers.__version__} / torch {torch.__version__}",
                      "attention": type(pipe.unet.attn_processors[next(iter(pipe.unet.attn_processors))]).__name__,
                      "device": a.device, "dtype": a.dtype, "canvas": [2 * a.view, a.view], "steps": a.steps,
                      "rows": rows}))


if __name__ == "__main__":
    main()
