#!/usr/bin/env python3
"""One fine-tuning step of the tiny ControlNet plus LoRA adapters on the tiny UNet's attention,
in PyTorch/diffusers/peft, for tests/finetune.rs (made ONCE, never in CI):

    /tmp/torch/bin/pip install peft
    /tmp/torch/bin/python tools/parity/lora_reference.py
    /tmp/torch/bin/python tools/parity/lora_reference.py --check DIR   # a gpcr-written LoRA

The adapters are peft's (`unet.add_adapter(LoraConfig(r=4, lora_alpha=8, target_modules=
[to_q, to_k, to_v, to_out.0]))`), their up weights drawn non-zero (a fresh adapter's are zero,
which would test nothing), saved with diffusers' `save_lora_weights` (the file users exchange:
tests/fixtures/finetune/lora/pytorch_lora_weights.safetensors). Then the step of
finetune_reference.py on the same inputs, timestep 389, with the adapters trained too: the loss,
the global gradient norm over the ControlNet and the adapters, a few adapters' gradients and
their values after one torch.optim.AdamW step (lr 1e-3, weight decay 1e-2), and the min-SNR
weight (gamma 5) of the timestep, in tests/fixtures/finetune/lora/reference.safetensors.

`--check DIR` loads DIR/pytorch_lora_weights.safetensors (as `gpcr finetune --lora-rank` writes
it) into the tiny UNet with diffusers' own loader and prints what it found, and how far the
adapted UNet's output moves from the plain one's.
"""
import json, os, sys
import torch
import diffusers, peft
from diffusers import ControlNetModel, DDPMScheduler, StableDiffusionPipeline, UNet2DConditionModel
from diffusers.training_utils import _collate_lora_metadata, compute_snr
from diffusers.utils import convert_state_dict_to_diffusers
from peft import LoraConfig
from peft.utils import get_peft_model_state_dict
from safetensors.torch import load_file, save_file

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..")
GEN = os.path.join(ROOT, "tests/fixtures/generate")
OUT = os.path.join(ROOT, "tests/fixtures/finetune/lora")
T = 389
TARGETS = ["to_q", "to_k", "to_v", "to_out.0"]
KEPT = [
    "down_blocks.0.attentions.0.transformer_blocks.0.attn1.to_q",
    "down_blocks.0.attentions.0.transformer_blocks.0.attn2.to_k",
    "mid_block.attentions.0.transformer_blocks.0.attn1.to_out.0",
    "up_blocks.1.attentions.0.transformer_blocks.0.attn2.to_v",
]


def tiny_unet():
    return UNet2DConditionModel.from_pretrained(os.path.join(GEN, "tiny/sd"), subfolder="unet", variant="fp16",
                                                torch_dtype=torch.float32)


def inputs():
    ref = load_file(os.path.join(GEN, "reference.safetensors"))
    x0 = ref["vae_encoded"].float()
    cond = ref["cn_cond_u8"][0:1].permute(0, 3, 1, 2).float() / 255.0
    ctx = ref["text_embeddings"][0:1].float()
    noise = torch.randn(x0.shape, generator=torch.Generator().manual_seed(5))
    return x0, cond, ctx, noise


def check(folder):
    unet = tiny_unet().eval()
    x0, _, ctx, noise = inputs()
    t = torch.tensor([T])
    with torch.no_grad():
        plain = unet(x0, t, encoder_hidden_states=ctx).sample
        # What `pipe.load_lora_weights(folder)` does for the UNet (the header's alpha included).
        state, alphas, meta = StableDiffusionPipeline.lora_state_dict(folder, return_lora_metadata=True)
        unet.load_lora_adapter(state, prefix="unet", network_alphas=alphas, metadata=meta, adapter_name="gpcr")
        cfg = unet.peft_config["gpcr"]
        adapted = unet(x0, t, encoder_hidden_states=ctx).sample
    layers = sum(1 for n, _ in unet.named_modules() if n.endswith(".lora_A"))
    moved = ((adapted - plain).norm() / plain.norm()).item()
    print(json.dumps({"adapted_layers": layers, "r": cfg.r, "lora_alpha": cfg.lora_alpha,
                      "target_modules": sorted(cfg.target_modules), "output_moved_rel_l2": moved}))


def main():
    torch.manual_seed(0)
    torch.set_num_threads(2)
    unet = tiny_unet().eval()
    cn = ControlNetModel.from_pretrained(os.path.join(GEN, "tiny/controlnet"), variant="fp16",
                                         torch_dtype=torch.float32).train()
    sched = DDPMScheduler.from_pretrained(os.path.join(GEN, "tiny/sd"), subfolder="scheduler")
    unet.requires_grad_(False)
    unet.add_adapter(LoraConfig(r=4, lora_alpha=8, init_lora_weights=True, target_modules=TARGETS))
    gen = torch.Generator().manual_seed(11)
    lora = {n: p for n, p in unet.named_parameters() if "lora_" in n}
    with torch.no_grad():
        for n, p in lora.items():
            if "lora_B" in n:
                p.copy_(0.2 * torch.randn(p.shape, generator=gen))
    os.makedirs(OUT, exist_ok=True)
    layers = convert_state_dict_to_diffusers(get_peft_model_state_dict(unet))
    StableDiffusionPipeline.save_lora_weights(OUT, unet_lora_layers=layers, **_collate_lora_metadata({"unet": unet}))

    x0, cond, ctx, noise = inputs()
    t = torch.tensor([T])
    noisy = sched.add_noise(x0, noise, t)
    down, mid = cn(noisy, t, encoder_hidden_states=ctx, controlnet_cond=cond, conditioning_scale=1.0,
                   return_dict=False)
    eps = unet(noisy, t, encoder_hidden_states=ctx, down_block_additional_residuals=down,
               mid_block_additional_residual=mid).sample
    loss = torch.nn.functional.mse_loss(eps, noise)
    loss.backward()
    params = list(cn.parameters()) + list(lora.values())
    norm = torch.sqrt(sum((p.grad.double() ** 2).sum() for p in params if p.grad is not None))
    snr_weight = torch.minimum(compute_snr(sched, t), torch.tensor(5.0)) / compute_snr(sched, t)
    out = {"noise": noise, "timestep": t.to(torch.int64), "context": ctx, "loss": loss.detach().reshape(1),
           "grad_norm": norm.float().reshape(1), "min_snr_weight": snr_weight.float().reshape(1)}
    key = lambda layer, ab: f"{layer}.lora_{ab}.default.weight"  # peft's parameter names
    parts = (("A", "down"), ("B", "up"))
    for layer in KEPT:
        for ab, part in parts:
            out[f"grad/unet.{layer}.lora.{part}.weight"] = lora[key(layer, ab)].grad.detach().clone()
    opt = torch.optim.AdamW(params, lr=1e-3, weight_decay=1e-2)
    opt.step()
    for layer in KEPT:
        for ab, part in parts:
            out[f"after/unet.{layer}.lora.{part}.weight"] = lora[key(layer, ab)].detach().clone()
    meta = {"torch": torch.__version__, "diffusers": diffusers.__version__, "peft": peft.__version__,
            "timestep": str(T), "rank": "4", "alpha": "8", "adapted_tensors": str(len(lora))}
    save_file({k: v.contiguous() for k, v in out.items()}, os.path.join(OUT, "reference.safetensors"), metadata=meta)
    print(json.dumps({"loss": loss.item(), "grad_norm": norm.item(), **meta}))


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--check":
        check(sys.argv[2])
    else:
        main()
