#!/usr/bin/env python3
"""PyTorch side of `gpcr bench finetune`: one training step of the ControlNet (batch 1) on a
coupled canvas (VIEW wide, 2*VIEW high) with diffusers on the same folders: the example made the
same way (VAE posterior mean x scaling of a canvas, CLIP text embedding, the control image),
then noise at a fixed timestep, ControlNet residuals into the frozen UNet, MSE, backward,
gradient clipping to 1, torch.optim.AdamW; with --dtype f16/bf16 the frozen models in that
precision and the step under autocast (f32 master weights, a GradScaler for f16), as diffusers'
ControlNet training script does with --mixed_precision. Prints one JSON line: the best of --repeat steps after
one warm-up, and peak RSS (VmHWM, peak_memory.py).
"""
import argparse, json, time
import numpy as np
import torch
import diffusers
from diffusers import AutoencoderKL, ControlNetModel, DDPMScheduler, UNet2DConditionModel
from transformers import CLIPTextModel, CLIPTokenizer
from peak_memory import peak_rss_bytes


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sd", required=True)
    ap.add_argument("--controlnet", required=True)
    ap.add_argument("--view", type=int, default=512)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--dtype", default="f32", choices=["f32", "f16", "bf16"])
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    dev = a.device
    wd = {"f32": torch.float32, "f16": torch.float16, "bf16": torch.bfloat16}[a.dtype]
    mixed = wd != torch.float32
    scaler = torch.amp.GradScaler(dev.split(":")[0], enabled=wd == torch.float16)
    unet = UNet2DConditionModel.from_pretrained(a.sd, subfolder="unet", torch_dtype=wd).to(dev).eval().requires_grad_(False)
    vae = AutoencoderKL.from_pretrained(a.sd, subfolder="vae", torch_dtype=wd).to(dev).eval().requires_grad_(False)
    text = CLIPTextModel.from_pretrained(a.sd, subfolder="text_encoder", torch_dtype=wd).to(dev).eval().requires_grad_(False)
    tok = CLIPTokenizer.from_pretrained(a.sd, subfolder="tokenizer")
    cn = ControlNetModel.from_pretrained(a.controlnet, torch_dtype=torch.float32).to(dev).train()
    sched = DDPMScheduler.from_pretrained(a.sd, subfolder="scheduler")
    w, h = a.view, 2 * a.view
    y, x = np.mgrid[0:h, 0:w]
    canvas = np.stack([x % 256, y % 256, np.full_like(x, 128)], 0).astype(np.float32) / 255.0
    v = ((x + y) % 256).astype(np.float32) / 255.0
    cond = torch.from_numpy(np.stack([v, v, v], 0))[None].to(dev)
    with torch.no_grad():
        x0 = vae.encode(torch.from_numpy(canvas)[None].to(dev, wd) * 2 - 1).latent_dist.mean.float() * vae.config.scaling_factor
        ids = tok(["two views of one room"], padding="max_length", max_length=77, truncation=True,
                  return_tensors="pt").input_ids.to(dev)
        ctx = text(ids)[0].float()
    opt = torch.optim.AdamW(cn.parameters(), lr=1e-5, weight_decay=1e-2)
    gen = torch.Generator().manual_seed(0)

    def step():
        noise = torch.randn(x0.shape, generator=gen).to(dev)
        t = torch.tensor([389], device=dev)
        noisy = sched.add_noise(x0, noise, t)
        with torch.autocast(dev.split(":")[0], dtype=wd, enabled=mixed):
            down, mid = cn(noisy, t, encoder_hidden_states=ctx, controlnet_cond=cond, return_dict=False)
            eps = unet(noisy.to(wd), t, encoder_hidden_states=ctx.to(wd),
                       down_block_additional_residuals=[d.to(wd) for d in down],
                       mid_block_additional_residual=mid.to(wd)).sample
        loss = torch.nn.functional.mse_loss(eps.float(), noise)
        opt.zero_grad(set_to_none=True)
        scaler.scale(loss).backward()
        scaler.unscale_(opt)
        torch.nn.utils.clip_grad_norm_(cn.parameters(), 1.0)
        scaler.step(opt)
        scaler.update()
        if dev != "cpu":
            torch.cuda.synchronize()
        return loss.item()

    step()
    steps = []
    for _ in range(max(1, a.repeat)):
        t0 = time.perf_counter()
        step()
        steps.append(time.perf_counter() - t0)
    print(json.dumps({"impl": f"diffusers {diffusers.__version__} / torch {torch.__version__}",
                      "attention": type(next(iter(unet.attn_processors.values()))).__name__,
                      "device": dev, "dtype": a.dtype, "canvas": [h, w], "threads": a.threads, "seconds": min(steps), "step_seconds": steps,
                      "peak_device_bytes": torch.cuda.max_memory_allocated() if dev != "cpu" else None,
                      "trainable_parameters": sum(p.numel() for p in cn.parameters()),
                      "peak_rss_bytes": peak_rss_bytes()}))


if __name__ == "__main__":
    main()
