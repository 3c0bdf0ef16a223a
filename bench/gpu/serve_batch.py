#!/usr/bin/env python3
"""Step 4 of bench/gpu/run.sh: N sample pairs posted to a running `gpcr serve` as ONE batch
(POST /v1/batches, generation on), followed to the end; prints one JSON line: jobs per second,
the wall time, each job's generation batch size and seconds, and `gpcr_batch_size` from /metrics.
Standard library only (the GPU machine has no network to install anything).

    python3 bench/gpu/serve_batch.py --server http://127.0.0.1:18090 --pairs DIR/p0 DIR/p1 ...
"""
import argparse, json, sys, time, urllib.request, uuid
from pathlib import Path


def get(url):
    with urllib.request.urlopen(url, timeout=30) as r:
        return r.status, r.read()


def wait_ready(server, seconds, pid):
    end = time.time() + seconds
    while time.time() < end:
        if pid and not Path(f"/proc/{pid}").exists():
            sys.exit(f"the server (pid {pid}) exited before it was ready: see its log")
        try:
            if get(f"{server}/readyz")[0] == 200:
                return
        except OSError:
            pass
        time.sleep(0.5)
    sys.exit(f"{server} did not become ready in {seconds} s")


def multipart(fields):
    """(name, filename or None, bytes) parts as multipart/form-data."""
    b = uuid.uuid4().hex
    out = []
    for name, filename, data in fields:
        disp = f'form-data; name="{name}"' + (f'; filename="{filename}"' if filename else "")
        out += [f"--{b}\r\nContent-Disposition: {disp}\r\n\r\n".encode(), data, b"\r\n"]
    out.append(f"--{b}--\r\n".encode())
    return b"".join(out), f"multipart/form-data; boundary={b}"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--server", required=True)
    ap.add_argument("--pairs", nargs="+", required=True, help="folders written by `gpcr sample`")
    ap.add_argument("--ready-timeout", type=float, default=120)
    ap.add_argument("--pid", type=int, help="the server's process: stop waiting if it exits")
    a = ap.parse_args()
    wait_ready(a.server, a.ready_timeout, a.pid)
    fields = []
    camera = json.loads((Path(a.pairs[0]) / "camera.json").read_text())
    for i, p in enumerate(a.pairs):
        for side in ("source", "target"):
            f = Path(p) / f"{side}.depth.png"
            fields.append((f"{side}_{i}", f.name, f.read_bytes()))
    k = camera
    options = {"generation": True, "intrinsics": [k["fx"], k["fy"], k["cx"], k["cy"]],
               "depth_scale": camera.get("depth_scale", 1000.0)}
    fields.append(("options", None, json.dumps(options).encode()))
    body, ctype = multipart(fields)
    t0 = time.time()
    req = urllib.request.Request(f"{a.server}/v1/batches", data=body, headers={"Content-Type": ctype})
    with urllib.request.urlopen(req, timeout=60) as r:
        batch = json.loads(r.read())
    while True:
        view = json.loads(get(f"{a.server}/v1/batches/{batch['id']}")[1])
        if view["done"]:
            break
        time.sleep(0.2)
    wall = time.time() - t0
    jobs = [json.loads(get(f"{a.server}{link}")[1]) for link in view["links"]["jobs"]]
    metrics = get(f"{a.server}/metrics")[1].decode()
    batch_size = [l for l in metrics.splitlines() if l.startswith("gpcr_batch_size")]
    gens = [j.get("generation", {}) for j in jobs]
    print(json.dumps({
        "pairs": len(a.pairs), "wall_seconds": wall, "jobs_per_second": len(a.pairs) / wall,
        "counts": view["counts"],
        "generation_ran": sum(1 for g in gens if g.get("ran")),
        "generation_batch_sizes": [g.get("batch_size") for g in gens],
        "generation_seconds": [g.get("seconds") for g in gens],
        "errors": [j.get("error") for j in jobs if j.get("error")][:3],
        "gpcr_batch_size": batch_size,
    }))


if __name__ == "__main__":
    main()
