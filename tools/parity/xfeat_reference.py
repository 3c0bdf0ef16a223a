#!/usr/bin/env python3
"""onnxruntime reference of XFeat (Potje et al., CVPR 2024) on the ONNX file itself.

The file's graph ends in keypoint extraction (NMS, top-k, grid sampling); the dense maps gpcr
computes are intermediate tensors of that graph, which this script adds as extra graph outputs
(nothing else in the model changes):
  descriptors  `/Div_output_0`                 (1, 64, H/8, W/8), L2-normalised per cell
  reliability  `.../heatmap_head.3/Sigmoid...` (1, 1, H/8, W/8)
  keypoints    `.../keypoint_head.3/Conv...`   (1, 65, H/8, W/8), logits of the 8x8 cell + dustbin
The input is fixed at (1, 3, 640, 360), i.e. 640 rows x 360 columns, RGB in [0, 1]; the graph
resizes it (bilinear, half-pixel) to 640 x 352 first.

    /tmp/pyl/bin/python tools/parity/xfeat_reference.py fixtures   # writes tests/fixtures/learned/xfeat
    /tmp/pyl/bin/python tools/parity/xfeat_reference.py bench --threads 2   # one JSON line
"""
import argparse, json, os, sys, time

import numpy as np
import onnx
import onnxruntime as ort

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(os.path.dirname(HERE))
MODEL = os.path.join(REPO, "..", "shared", "models", "xfeat", "xfeat_2048_640x360.onnx")
DENSE = {
    "descriptors": "/Div_output_0",
    "reliability": "/net/heatmap_head/heatmap_head.3/Sigmoid_output_0",
    "keypoints": "/net/keypoint_head/keypoint_head.3/Conv_output_0",
}
ROWS, COLS = 640, 360


def session(path, threads, dense=True, device="cpu"):
    m = onnx.load(path)
    if dense:
        for name in DENSE.values():
            m.graph.output.append(onnx.helper.make_tensor_value_info(name, onnx.TensorProto.FLOAT, None))
    o = ort.SessionOptions()
    o.intra_op_num_threads, o.inter_op_num_threads = threads, 1
    # On a GPU, onnxruntime's CUDA provider where this onnxruntime has one (the plain wheel has
    # only the CPU's: the bench then says which provider ran).
    gpu = device != "cpu" and "CUDAExecutionProvider" in ort.get_available_providers()
    providers = ["CUDAExecutionProvider", "CPUExecutionProvider"] if gpu else ["CPUExecutionProvider"]
    return ort.InferenceSession(m.SerializeToString(), o, providers=providers)


def to_input(rgb):
    """HxWx3 uint8 -> (1, 3, H, W) float32 in [0, 1] (XFeat's `/ 255`)."""
    return (rgb.astype(np.float32) / 255.0).transpose(2, 0, 1)[None].copy()


def portrait(path):
    """A 640x480 colour frame as the file's 640-row x 360-column input: rotated a quarter turn
    clockwise (480 x 640) and centre-cropped to 360 columns."""
    from PIL import Image

    img = Image.open(path).convert("RGB").transpose(Image.Transpose.ROTATE_270)
    x0 = (img.width - COLS) // 2
    return img.crop((x0, 0, x0 + COLS, ROWS))


def fixtures(args):
    from PIL import Image
    from safetensors.numpy import save_file

    out = os.path.join(REPO, "tests", "fixtures", "learned", "xfeat")
    os.makedirs(out, exist_ok=True)
    data = os.path.join(REPO, "..", "shared", "data", "7scenes-redkitchen", "frames")
    s = session(args.model, 1)
    names = [o.name for o in s.get_outputs()]
    tensors, meta = {}, {"onnxruntime": ort.__version__}
    for i, frame in enumerate(args.frames):
        name = f"frame{frame}_{COLS}x{ROWS}.png"
        portrait(os.path.join(data, f"frame-{frame:06d}.color.jpg")).save(os.path.join(out, name))
        meta[name] = f"frame-{frame:06d}.color.jpg rotated 90 deg clockwise, centre-cropped to {COLS}x{ROWS}"
        rgb = np.asarray(Image.open(os.path.join(out, name)).convert("RGB"))
        res = dict(zip(names, s.run(None, {"images": to_input(rgb)})))
        tensors[f"frame{frame}/descriptors"] = res[DENSE["descriptors"]][0]
        tensors[f"frame{frame}/reliability"] = res[DENSE["reliability"]][0, 0]
        # The 65 keypoint logits of one frame only (another 0.9 MB per frame).
        if i == 0:
            tensors[f"frame{frame}/keypoint_logits"] = res[DENSE["keypoints"]][0]
    save_file({k: np.ascontiguousarray(v) for k, v in tensors.items()},
              os.path.join(out, "reference.safetensors"), metadata=meta)
    print(json.dumps({k: list(v.shape) for k, v in tensors.items()}))


def bench(args):
    s = session(args.model, args.threads, dense=False, device=args.device)
    x = np.random.default_rng(0).random((1, 3, ROWS, COLS), dtype=np.float32)
    times = []
    for i in range(args.warmup + args.repeat):
        t0 = time.perf_counter()
        s.run(None, {"images": x})
        if i >= args.warmup:
            times.append(time.perf_counter() - t0)
    print(json.dumps({"model": "xfeat", "impl": f"onnxruntime {ort.__version__}", "threads": args.threads,
                      "device": args.device, "providers": s.get_providers(),
                      "size": [COLS, ROWS], "seconds": min(times), "median": float(np.median(times))}))


def main():
    ap = argparse.ArgumentParser()
    sub = ap.add_subparsers(dest="cmd", required=True)
    f = sub.add_parser("fixtures")
    f.add_argument("--frames", type=int, nargs="+", default=[100, 150])
    f.add_argument("--model", default=MODEL)
    b = sub.add_parser("bench")
    b.add_argument("--model", default=MODEL)
    b.add_argument("--threads", type=int, default=2)
    b.add_argument("--warmup", type=int, default=2)
    b.add_argument("--repeat", type=int, default=5)
    b.add_argument("--device", default="cpu")
    b.add_argument("--dtype", default="f32", help="accepted for the bench's sake: the ONNX file is f32")
    a = ap.parse_args()
    fixtures(a) if a.cmd == "fixtures" else bench(a)


if __name__ == "__main__":
    sys.exit(main())
