#!/usr/bin/env python3
"""PyTorch side of `gpcr bench generation`: one classifier-free-guided step (batch 2) of
diffusers' SD 1.5 UNet + ControlNet with random weights on a coupled canvas (view on top of view),
on `--device` (cpu with `--threads` threads, or cuda) in `--dtype`. Prints one JSON line: seconds,
peak RSS (VmHWM, peak_memory.py) and, on a GPU, peak device memory (torch.cuda.max_memory_reserved); GPU
times are taken after torch.cuda.synchronize().

    /tmp/torch/bin/python bench/generation/bench_torch.py --view 512 --threads 2
    python3 bench/generation/bench_torch.py --view 512 --device cuda --dtype f16
"""
import argparse, json, resource, time
import torch
import diffusers
from diffusers import AutoencoderKL, ControlNetModel, UNet2DConditionModel
from peak_memory import peak_rss_bytes

SD15 = dict(attention_head_dim=8, block_out_channels=[320, 640, 1280, 1280], cross_attention_dim=768,
            down_block_types=["CrossAttnDownBlock2D"] * 3 + ["DownBlock2D"], layers_per_block=2,
            up_block_types=["UpBlock2D"] + ["CrossAttnUpBlock2D"] * 3, norm_num_groups=32, sample_size=64)
TINY = dict(attention_head_dim=[2, 2, 4], block_out_channels=[32, 32, 64], cross_attention_dim=32,
            down_block_types=["CrossAttnDownBlock2D"] * 2 + ["DownBlock2D"], layers_per_block=2,
            up_block_types=["UpBlock2D"] + ["CrossAttnUpBlock2D"] * 2, norm_num_groups=32, sample_size=16)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--view", type=int, default=512)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--tiny", action="store_true")
    ap.add_argument("--unet-only", action="store_true")
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--vae", action="store_true")
    ap.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    ap.add_argument("--dtype", default="f32", choices=["f32", "f16", "bf16"])
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    dev = torch.device(a.device)
    dtype = {"f32": torch.float32, "f16": torch.float16, "bf16": torch.bfloat16}[a.dtype]
    gpu = dev.type == "cuda"
    sync = (lambda: torch.cuda.synchronize(dev)) if gpu else (lambda: None)
    put = lambda t: t.to(device=dev, dtype=dtype)
    cfg = TINY if a.tiny else SD15
    with torch.no_grad():
        unet = UNet2DConditionModel(**cfg).eval().to(device=dev, dtype=dtype)
        cn = None
        if not a.unet_only:
            cn_cfg = {k: v for k, v in cfg.items() if k not in ("up_block_types", "sample_size")}
            cond_ch = [16, 16, 32, 32] if a.tiny else [16, 32, 96, 256]
            cn = ControlNetModel(**cn_cfg, conditioning_embedding_out_channels=cond_ch).eval().to(device=dev, dtype=dtype)
        h, w = 2 * a.view // 8, a.view // 8
        x = put(torch.randn(2, 4, h, w))
        ctx = put(torch.randn(2, 77, cfg["cross_attention_dim"]))
        cond = put(torch.rand(2, 3, 2 * a.view, a.view))
        sync()
        if gpu:
            torch.cuda.reset_peak_memory_stats(dev)
        best, best_cpu = None, float("inf")
        cpu = lambda: sum(resource.getrusage(resource.RUSAGE_SELF)[:2])
        for _ in range(max(1, a.repeat)):
            c0 = cpu()
            t0 = time.perf_counter()
            kw = {}
            if cn is not None:
                down, mid = cn(x, 501, encoder_hidden_states=ctx, controlnet_cond=cond, return_dict=False)
                kw = dict(down_block_additional_residuals=down, mid_block_additional_residual=mid)
            sync()
            t1 = time.perf_counter()
            unet(x, 501, encoder_hidden_states=ctx, **kw).sample.sum().item()
            sync()
            t2 = time.perf_counter()
            best_cpu = min(best_cpu, cpu() - c0)
            if best is None or t2 - t0 < best[0]:
                best = (t2 - t0, t1 - t0, t2 - t1)
    vae_s = None
    if a.vae:
        vcfg = dict(block_out_channels=[32, 32, 32, 32], layers_per_block=1) if a.tiny else dict(
            block_out_channels=[128, 256, 512, 512], layers_per_block=2)
        vae = AutoencoderKL(down_block_types=["DownEncoderBlock2D"] * 4, up_block_types=["UpDecoderBlock2D"] * 4,
                            latent_channels=4, norm_num_groups=32, **vcfg).eval().to(device=dev, dtype=dtype)
        with torch.no_grad():
            sync()
            t0 = time.perf_counter()
            vae.decode(x[:1] / 0.18215).sample.sum().item()
            sync()
            vae_s = time.perf_counter() - t0
    print(json.dumps({
        "impl": f"PyTorch {torch.__version__}, diffusers {diffusers.__version__}",
        "view": a.view, "threads": a.threads, "seconds": best[0], "cpu_seconds": best_cpu, "controlnet_seconds": best[1],
        "unet_seconds": best[2], "vae_decode_seconds": vae_s, "peak_rss_bytes": peak_rss_bytes(),
        "device": str(dev), "dtype": a.dtype,
        # Reserved (what the caching allocator took from the driver: what gpcr's driver-side count
        # compares with); allocated is the tensors' own share of it.
        "peak_device_memory_bytes": torch.cuda.max_memory_reserved(dev) if gpu else None,
        "peak_device_allocated_bytes": torch.cuda.max_memory_allocated(dev) if gpu else None,
    }))


if __name__ == "__main__":
    main()
