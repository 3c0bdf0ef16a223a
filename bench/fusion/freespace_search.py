"""Research probe: can free space pick the right translation where descriptors slid it?

For each pair of a gpcr result file, keep the estimate's rotation and score every translation
at once by 3-D cross-correlation (FFT) of voxel grids (V = 5 cm):
  agree(t)  = overlap of source occupied voxels with target occupied voxels,
  violate(t)= source occupied in target free space + source free space on target occupied,
free space being the voxels along each depth pixel's ray in front of its surface (2 V margin).
score = agree - 2 violate. A line per pair: the estimate's errors, the best translation's, and
agree/violate/score at both. `--rule M` then prints what "replace the translation when the best
score beats the estimate's by more than M and keeps half its agreement" would do to RR.

    python bench/fusion/freespace_search.py SUITE RESULTS.jsonl > probe.txt
    python bench/fusion/freespace_search.py --rule probe.txt
(numpy, opencv-python; about 3 s per pair and up to ~1.5 GiB at 5 cm)
"""
import json
import re
import sys

import cv2
import numpy as np

K = np.array([[585.0, 0, 320], [0, 585.0, 240], [0, 0, 1]])
KI = np.linalg.inv(K)
V = 0.05


def rot_err(r):
    return np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1)))


def rays(depth, step=4):
    v, u = np.mgrid[0 : depth.shape[0] : step, 0 : depth.shape[1] : step]
    z = depth[v, u] / 1000.0
    ok = (z > 0) & (z < 8)  # 65535 mm marks invalid pixels in 7-Scenes
    return np.c_[u[ok], v[ok], np.ones(ok.sum())] @ KI.T, z[ok]


def free_points(dirs, z, margin):
    return np.concatenate([dirs[z - margin > s] * s for s in np.arange(0.3, 6.0, V * 0.7)])


def probe(suite, results):
    for line in open(results):
        r = json.loads(line)
        folder = f"{suite}/{r['id']}"
        ds = cv2.imread(folder + "/source.depth.png", -1)
        dt = cv2.imread(folder + "/target.depth.png", -1)
        gt = np.loadtxt(folder + "/gt.txt").reshape(4, 4)
        est = np.array(r["transform"]).reshape(4, 4)
        rot = est[:3, :3]
        sd, sz = rays(ds)
        td, tz = rays(dt)
        so, sf = (sd * sz[:, None]) @ rot.T, free_points(sd, sz, 2 * V) @ rot.T
        to, tf = td * tz[:, None], free_points(td, tz, 2 * V)
        allp = np.r_[so, sf, to, tf]
        lo = allp.min(0) - V
        n = 2 * np.ceil((allp.max(0) + V - lo) / V).astype(int)  # doubled: linear, not circular

        def grid(p):
            g = np.zeros(n, np.float32)
            i = ((p - lo) / V).astype(int)
            g[i[:, 0], i[:, 1], i[:, 2]] = 1
            return g

        gso, gsf, gto, gtf = map(grid, (so, sf, to, tf))
        gsf, gtf = np.clip(gsf - gso, 0, 1), np.clip(gtf - gto, 0, 1)
        fs = lambda a: np.fft.rfftn(a)
        corr = lambda a, b: np.fft.irfftn(np.conj(fs(a)) * fs(b), s=n, axes=(0, 1, 2))
        agree = corr(gso, gto)
        violate = corr(gso, gtf) + corr(gsf, gto)
        score = agree - 2 * violate

        def at(t):
            k = tuple(np.round(t / V).astype(int) % n)
            return agree[k], violate[k], score[k]

        b = np.array(np.unravel_index(np.argmax(score), n))
        best = np.where(b > n // 2, b - n, b) * V
        re_ = rot_err(rot.T @ gt[:3, :3])
        te, tb = np.linalg.norm(est[:3, 3] - gt[:3, 3]), np.linalg.norm(best - gt[:3, 3])
        ok = lambda e: "OK " if re_ <= 15 and e <= 0.3 else "BAD"
        a, c = at(est[:3, 3]), at(best)
        print(
            f"{r['id']} re {re_:5.1f} est te {te:5.2f} {ok(te)} | best te {tb:5.2f} {ok(tb)} | "
            f"est a/v/s {a[0]:.0f}/{a[1]:.0f}/{a[2]:.0f} best {c[0]:.0f}/{c[1]:.0f}/{c[2]:.0f}",
            flush=True,
        )


def rule(path):
    pat = re.compile(
        r"(\d+) re .* est te\s+[\d.]+ (\S+)\s+\| best te\s+[\d.]+ (\S+)\s+\| "
        r"est a/v/s (-?\d+)/-?\d+/(-?\d+) best (-?\d+)/-?\d+/(-?\d+)"
    )
    rows = [pat.match(line).groups() for line in open(path) if pat.match(line)]
    cells = [f"{path}: {len(rows)} pairs, {sum(r[1] == 'OK' for r in rows)} right"]
    for m in (0, 50, 100, 150, 200):
        right, changed = 0, []
        for pid, est_ok, best_ok, ae, se, ab, sb in rows:
            replace = int(ab) >= 0.5 * int(ae) and int(sb) - int(se) > m
            ok = (best_ok if replace else est_ok) == "OK"
            if ok != (est_ok == "OK"):
                changed.append(("+" if ok else "-") + pid)
            right += ok
        cells.append(f"M {m}: {right} {' '.join(changed)}")
    print(" | ".join(cells))


if __name__ == "__main__":
    if sys.argv[1] == "--rule":
        for p in sys.argv[2:]:
            rule(p)
    else:
        probe(sys.argv[1], sys.argv[2])
