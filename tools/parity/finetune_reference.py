#!/usr/bin/env python3
"""One fine-tuning step of the tiny ControlNet in PyTorch/diffusers, for tests/finetune.rs (made
ONCE, never in CI; torch is not installed there):

    /tmp/torch/bin/python tools/parity/finetune_reference.py

The step gpcr's `generate::train` takes (the paper's Eq. 5): the coupled latent x0 (the generate
fixture's VAE-encoded canvas), noise drawn here with a fixed seed, timestep 389, noised with
DDPM's schedule (`add_noise`), ControlNet residuals into the frozen UNet, loss = MSE(eps_hat,
noise); backward; gradient norm; one `torch.optim.AdamW` step (lr 1e-3, weight decay 1e-2, the
rest default). Writes tests/fixtures/finetune/reference.safetensors: the inputs (noise,
timestep), the loss, the ControlNet's global gradient norm, and for a few named tensors their
gradient and their value after the step (every gradient would be 2.7 MB).
"""
import json, os
import torch
import diffusers
from diffusers import ControlNetModel, DDPMScheduler, UNet2DConditionModel
from safetensors.torch import load_file, save_file

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..")
GEN = os.path.join(ROOT, "tests/fixtures/generate")
OUT = os.path.join(ROOT, "tests/fixtures/finetune")
T = 389
KEPT = [
    "controlnet_cond_embedding.conv_in.weight",
    "controlnet_down_blocks.0.weight",
    "controlnet_mid_block.bias",
    "conv_in.weight",
    "time_embedding.linear_1.bias",
    "down_blocks.0.attentions.0.transformer_blocks.0.attn1.to_q.weight",
    "down_blocks.0.attentions.0.transformer_blocks.0.norm1.weight",
    "mid_block.resnets.0.conv1.bias",
]


def main():
    torch.manual_seed(0)
    torch.set_num_threads(2)
    ref = load_file(os.path.join(GEN, "reference.safetensors"))
    unet = UNet2DConditionModel.from_pretrained(os.path.join(GEN, "tiny/sd"), subfolder="unet", variant="fp16",
                                                torch_dtype=torch.float32).eval()
    cn = ControlNetModel.from_pretrained(os.path.join(GEN, "tiny/controlnet"), variant="fp16",
                                         torch_dtype=torch.float32).train()
    sched = DDPMScheduler.from_pretrained(os.path.join(GEN, "tiny/sd"), subfolder="scheduler")
    for p in unet.parameters():
        p.requires_grad_(False)
    x0 = ref["vae_encoded"].float()
    cond = ref["cn_cond_u8"][0:1].permute(0, 3, 1, 2).float() / 255.0
    ctx = ref["text_embeddings"][0:1].float()
    noise = torch.randn(x0.shape, generator=torch.Generator().manual_seed(5))
    t = torch.tensor([T])
    noisy = sched.add_noise(x0, noise, t)
    down, mid = cn(noisy, t, encoder_hidden_states=ctx, controlnet_cond=cond, conditioning_scale=1.0,
                   return_dict=False)
    eps = unet(noisy, t, encoder_hidden_states=ctx, down_block_additional_residuals=down,
               mid_block_additional_residual=mid).sample
    loss = torch.nn.functional.mse_loss(eps, noise)
    loss.backward()
    named = dict(cn.named_parameters())
    norm = torch.sqrt(sum((p.grad.double() ** 2).sum() for p in named.values() if p.grad is not None))
    out = {"noise": noise, "timestep": t.to(torch.int64), "context": ctx, "loss": loss.detach().reshape(1),
           "grad_norm": norm.float().reshape(1)}
    for k in KEPT:
        out[f"grad/{k}"] = named[k].grad.detach().clone()
    opt = torch.optim.AdamW(cn.parameters(), lr=1e-3, weight_decay=1e-2)
    opt.step()
    for k in KEPT:
        out[f"after/{k}"] = named[k].detach().clone()
    os.makedirs(OUT, exist_ok=True)
    meta = {"torch": torch.__version__, "diffusers": diffusers.__version__, "timestep": str(T),
            "kept": json.dumps(KEPT), "with_grad": str(sum(p.grad is not None for p in named.values())),
            "parameters": str(len(named))}
    save_file({k: v.contiguous() for k, v in out.items()}, os.path.join(OUT, "reference.safetensors"), metadata=meta)
    print(json.dumps({"loss": loss.item(), "grad_norm": norm.item(), **meta}))


if __name__ == "__main__":
    main()
