#!/usr/bin/env python3
"""PyTorch reference of ALIKE's dense network (Zhao et al., IEEE TMM 2022), written from the
paper's architecture and checked against the authors' state dicts (`load_state_dict(strict=True)`).

The network (paper, Sec. III-A / Fig. 2): a four-block encoder, block 1 two 3x3 conv+BN+ReLU at
full resolution, blocks 2-4 ResNet basic blocks (3x3 conv+BN+ReLU, 3x3 conv+BN, a 1x1 conv with
bias on the skip, ReLU after the sum) after 2x2, 4x4 and 4x4 max pooling (1/2, 1/8, 1/32); each
block's output through a bias-free 1x1 conv to dim/4 channels + ReLU, bilinearly upsampled
(align_corners) back to full resolution and concatenated; ALIKE-L adds a 1x1 conv + ReLU head
before the final bias-free 1x1 conv to dim + 1 channels: dim descriptor channels (L2-normalised
per pixel) and one score channel (sigmoid). Inputs are RGB in [0, 1], zero-padded at the bottom /
right to multiples of 32 and the outputs cropped back.

    /tmp/pyl/bin/python tools/parity/alike_reference.py fixtures   # writes tests/fixtures/learned/alike
    /tmp/pyl/bin/python tools/parity/alike_reference.py bench --size t --threads 2   # one JSON line
"""
import argparse, json, os, sys, time

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

# c1..c4: encoder block widths; dim: descriptor size; two heads for ALIKE-L only.
CONFIGS = {
    "t": dict(c1=8, c2=16, c3=32, c4=64, dim=64, single_head=True),
    "s": dict(c1=8, c2=16, c3=48, c4=96, dim=96, single_head=True),
    "n": dict(c1=16, c2=32, c3=64, c4=128, dim=128, single_head=True),
    "l": dict(c1=32, c2=64, c3=128, c4=128, dim=128, single_head=False),
}
HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(os.path.dirname(HERE))
WEIGHTS = os.path.join(REPO, "..", "shared", "models", "alike")


def conv3(cin, cout):
    return nn.Conv2d(cin, cout, 3, padding=1, bias=False)


def conv1(cin, cout, bias=False):
    return nn.Conv2d(cin, cout, 1, bias=bias)


class Stem(nn.Module):
    """Block 1: (3x3 conv, BN, ReLU) twice."""

    def __init__(self, cin, cout):
        super().__init__()
        self.conv1, self.bn1 = conv3(cin, cout), nn.BatchNorm2d(cout)
        self.conv2, self.bn2 = conv3(cout, cout), nn.BatchNorm2d(cout)

    def forward(self, x):
        return F.relu(self.bn2(self.conv2(F.relu(self.bn1(self.conv1(x))))))


class Basic(nn.Module):
    """A ResNet basic block whose skip is a 1x1 conv with bias (the widths change)."""

    def __init__(self, cin, cout):
        super().__init__()
        self.conv1, self.bn1 = conv3(cin, cout), nn.BatchNorm2d(cout)
        self.conv2, self.bn2 = conv3(cout, cout), nn.BatchNorm2d(cout)
        self.downsample = conv1(cin, cout, bias=True)

    def forward(self, x):
        y = self.bn2(self.conv2(F.relu(self.bn1(self.conv1(x)))))
        return F.relu(y + self.downsample(x))


class Alike(nn.Module):
    def __init__(self, c1, c2, c3, c4, dim, single_head):
        super().__init__()
        self.block1, self.block2 = Stem(3, c1), Basic(c1, c2)
        self.block3, self.block4 = Basic(c2, c3), Basic(c3, c4)
        self.conv1, self.conv2 = conv1(c1, dim // 4), conv1(c2, dim // 4)
        self.conv3, self.conv4 = conv1(c3, dim // 4), conv1(c4, dim // 4)
        self.single_head = single_head
        if not single_head:
            self.convhead1 = conv1(dim, dim)
        self.convhead2 = conv1(dim, dim + 1)

    def forward(self, image):
        """(B, 3, H, W) in [0, 1] -> descriptors (B, dim, H, W) unit per pixel, scores (B, 1, H, W)."""
        _, _, h, w = image.shape
        ph, pw = (-h) % 32, (-w) % 32
        x = F.pad(image, (0, pw, 0, ph)) if ph or pw else image
        H, W = x.shape[-2:]
        x1 = self.block1(x)
        x2 = self.block2(F.max_pool2d(x1, 2))
        x3 = self.block3(F.max_pool2d(x2, 4))
        x4 = self.block4(F.max_pool2d(x3, 4))
        up = lambda t: F.interpolate(t, size=(H, W), mode="bilinear", align_corners=True)
        feats = [F.relu(self.conv1(x1)), up(F.relu(self.conv2(x2))),
                 up(F.relu(self.conv3(x3))), up(F.relu(self.conv4(x4)))]
        x = torch.cat(feats, 1)
        if not self.single_head:
            x = F.relu(self.convhead1(x))
        x = self.convhead2(x)[:, :, :h, :w]
        return F.normalize(x[:, :-1], p=2, dim=1), torch.sigmoid(x[:, -1:])


def load(size, weights=WEIGHTS):
    m = Alike(**CONFIGS[size])
    sd = torch.load(os.path.join(weights, f"alike-{size}.pth"), map_location="cpu", weights_only=True)
    m.load_state_dict(sd, strict=True)
    return m.eval()


def to_input(rgb):
    """HxWx3 uint8 -> (1, 3, H, W) float32 in [0, 1] (the authors' `/ 255.0`)."""
    return torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1)[None].float() / 255.0


def fixtures(args):
    from PIL import Image
    from safetensors.numpy import save_file

    out = os.path.join(REPO, "tests", "fixtures", "learned", "alike")
    os.makedirs(out, exist_ok=True)
    data = os.path.join(REPO, "..", "shared", "data", "7scenes-redkitchen", "frames")
    # The sizes each fixture image is stored at (W x H): ALIKE-T and -L (the two head layouts)
    # on 64x48, -S and -N on 32x24; 48 and 24 are not multiples of 32, so the padding and crop
    # are exercised too. Full-resolution maps of 128-d descriptors would be megabytes each.
    sizes = {"t": (64, 48), "l": (64, 48), "s": (32, 24), "n": (32, 24)}
    tensors, meta = {}, {}
    for frame in args.frames:
        full = Image.open(os.path.join(data, f"frame-{frame:06d}.color.jpg")).convert("RGB")
        for (w, h) in sorted(set(sizes.values())):
            img = full.resize((w, h), Image.BILINEAR)
            name = f"frame{frame}_{w}x{h}.png"
            img.save(os.path.join(out, name))
            meta[name] = f"frame-{frame:06d}.color.jpg resized to {w}x{h} (PIL bilinear)"
        for size, (w, h) in sizes.items():
            rgb = np.asarray(Image.open(os.path.join(out, f"frame{frame}_{w}x{h}.png")).convert("RGB"))
            with torch.no_grad():
                d, s = load(size)(to_input(rgb))
            tensors[f"alike-{size}/frame{frame}/descriptors"] = d[0].numpy()
            tensors[f"alike-{size}/frame{frame}/scores"] = s[0, 0].numpy()
    meta["torch"] = torch.__version__
    save_file(tensors, os.path.join(out, "reference.safetensors"), metadata=meta)
    print(json.dumps({k: list(v.shape) for k, v in tensors.items()}))


DTYPES = {"f32": torch.float32, "f16": torch.float16, "bf16": torch.bfloat16}


def bench(args):
    torch.set_num_threads(args.threads)
    dtype = DTYPES[args.dtype] if args.device != "cpu" else torch.float32
    m = load(args.size, args.weights).to(args.device, dtype)
    x = torch.rand(1, 3, args.height, args.width, generator=torch.Generator().manual_seed(0))
    x = x.to(args.device, dtype)
    times = []
    with torch.no_grad():
        for i in range(args.warmup + args.repeat):
            t0 = time.perf_counter()
            d, s = m(x)
            s.sum().item()
            if i >= args.warmup:
                times.append(time.perf_counter() - t0)
    print(json.dumps({"model": f"alike-{args.size}", "impl": f"torch {torch.__version__}",
                      "device": args.device, "dtype": str(dtype).replace("torch.", ""),
                      "threads": args.threads, "size": [args.width, args.height],
                      "seconds": min(times), "median": float(np.median(times))}))


def main():
    ap = argparse.ArgumentParser()
    sub = ap.add_subparsers(dest="cmd", required=True)
    f = sub.add_parser("fixtures")
    f.add_argument("--frames", type=int, nargs="+", default=[100, 150])
    b = sub.add_parser("bench")
    b.add_argument("--size", choices=list(CONFIGS), default="t")
    b.add_argument("--weights", default=WEIGHTS)
    b.add_argument("--threads", type=int, default=2)
    b.add_argument("--width", type=int, default=640)
    b.add_argument("--height", type=int, default=480)
    b.add_argument("--warmup", type=int, default=2)
    b.add_argument("--repeat", type=int, default=5)
    b.add_argument("--device", default="cpu")
    b.add_argument("--dtype", choices=list(DTYPES), default="f32", help="on a GPU (the CPU runs f32)")
    a = ap.parse_args()
    fixtures(a) if a.cmd == "fixtures" else bench(a)


if __name__ == "__main__":
    sys.exit(main())
