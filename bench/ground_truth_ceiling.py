"""How far can any method get on a suite? Two measures per pair, from the ground truth alone:

* overlap: the fraction of each cloud (at 2.5 cm) within 5 cm of the other under the ground truth.
  A pair with no overlap cannot be registered from geometry or images of the shared surface.
* refinement from the truth: Open3D's point-to-plane ICP (the Open3D peer's refinement: 0.4 v on
  the clouds at v/2, normals r = 2 v) started AT the ground truth, run to convergence. Where it
  ends is the data's own optimum near the truth; when that is 10 cm away, no refinement that
  converges can score the pair at Trans@10, however right its start.

    /tmp/o3d/bin/python bench/ground_truth_ceiling.py SUITE [--voxel 0.05] [--iterations 100]

Prints one line a pair and the suite's Rot@5 / Trans@5 / Trans@10 of the refined-from-truth poses
(open3d and numpy: the peers' venv).
"""
import argparse
import os

import numpy as np
import open3d as o3d

REG = o3d.pipelines.registration


def errors(est, gt):
    c = (np.trace(est[:3, :3].T @ gt[:3, :3]) - 1) / 2
    return np.degrees(np.arccos(np.clip(c, -1, 1))), 100 * np.linalg.norm(est[:3, 3] - gt[:3, 3])


def overlap(a, b, gt):
    a = o3d.geometry.PointCloud(a).transform(gt)
    near = lambda x, y: float(np.mean(np.asarray(x.compute_point_cloud_distance(y)) < 0.05))
    return near(a, b), near(b, a)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("suite")
    ap.add_argument("--voxel", type=float, default=0.05)
    ap.add_argument("--iterations", type=int, default=100)
    a = ap.parse_args()
    v = a.voxel
    ids = [l.split("\t")[0] for l in open(os.path.join(a.suite, "pairs.tsv")).read().splitlines()[1:] if l.strip()]
    rot, trans = [], []
    for pid in ids:
        gt = np.loadtxt(os.path.join(a.suite, pid, "gt.txt")).reshape(4, 4)
        load = lambda name: o3d.io.read_point_cloud(os.path.join(a.suite, pid, name))
        src, tgt = load("source.ply"), load("target.ply")
        ov = overlap(src.voxel_down_sample(0.025), tgt.voxel_down_sample(0.025), gt)
        s2, t2 = src.voxel_down_sample(v / 2), tgt.voxel_down_sample(v / 2)
        t2.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * v, max_nn=30))
        crit = REG.ICPConvergenceCriteria(max_iteration=a.iterations)
        est = REG.registration_icp(s2, t2, 0.4 * v, gt, REG.TransformationEstimationPointToPlane(), crit).transformation
        re, te = errors(np.asarray(est), gt)
        rot.append(re)
        trans.append(te)
        print(f"{pid} overlap {ov[0]:.2f} / {ov[1]:.2f}   refined from the truth: {re:5.2f} deg {te:5.1f} cm")
    rot, trans = np.array(rot), np.array(trans)
    pct = lambda m: 100.0 * float(np.mean(m))
    print(f"{a.suite}: refined from the truth Rot@5 {pct(rot <= 5):.1f} Trans@5 {pct(trans <= 5):.1f} "
          f"Trans@10 {pct(trans <= 10):.1f} median {np.median(trans):.1f} cm ({len(ids)} pairs)")


if __name__ == "__main__":
    main()
