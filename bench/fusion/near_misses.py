"""Why the default's near misses fail: compare the ground truth with gpcr's estimate.

For each pair id: fitness and mean colour difference of inliers under both poses (Open3D,
2.5 cm voxels, 5 cm inlier distance), and how many OpenCV SIFT matches between the colour
images lie near the ground-truth epipolar line.

    python bench/fusion/near_misses.py SUITE RESULTS.jsonl 017,028,029
(needs numpy, open3d, opencv-python; SUITE is a folder from ../shared/bench/rgbd_pairs.py)
"""
import json
import sys

import cv2
import numpy as np
import open3d as o3d

K = np.array([[585.0, 0, 320], [0, 585.0, 240], [0, 0, 1]])
KI = np.linalg.inv(K)


def fit_and_colour(src, tgt, pose, dist=0.05):
    tree = o3d.geometry.KDTreeFlann(tgt)
    sp, sc, tc = np.asarray(src.points), np.asarray(src.colors), np.asarray(tgt.colors)
    moved = sp @ pose[:3, :3].T + pose[:3, 3]
    diffs = []
    for i, p in enumerate(moved):
        _, idx, d2 = tree.search_knn_vector_3d(p, 1)
        if d2[0] < dist * dist:
            diffs.append(np.abs(sc[i] - tc[idx[0]]).mean())
    return len(diffs) / len(moved), (np.mean(diffs) if diffs else float("nan"))


def epipolar_inliers(folder, poses, px=3.0):
    a = cv2.imread(folder + "/source.color.jpg", 0)
    b = cv2.imread(folder + "/target.color.jpg", 0)
    sift = cv2.SIFT_create(4000)
    ka, fa = sift.detectAndCompute(a, None)
    kb, fb = sift.detectAndCompute(b, None)
    pairs = cv2.BFMatcher().knnMatch(fa, fb, k=2)
    good = [m[0] for m in pairs if len(m) == 2 and m[0].distance < 0.8 * m[1].distance]
    if not good:
        return 0, [0 for _ in poses]
    pa = np.array([ka[g.queryIdx].pt for g in good])
    pb = np.array([kb[g.trainIdx].pt for g in good])
    ha, hb = np.c_[pa, np.ones(len(pa))], np.c_[pb, np.ones(len(pb))]
    counts = []
    for pose in poses:
        r, t = pose[:3, :3], pose[:3, 3]
        tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
        f = KI.T @ tx @ r @ KI
        fx, ftx = ha @ f.T, hb @ f
        den = np.sqrt(fx[:, 0] ** 2 + fx[:, 1] ** 2 + ftx[:, 0] ** 2 + ftx[:, 1] ** 2)
        counts.append(int((np.abs(np.sum(hb * fx, 1)) / den < px).sum()))
    return len(good), counts


def main():
    suite, results, ids = sys.argv[1], sys.argv[2], sys.argv[3].split(",")
    by_id = {}
    for line in open(results):
        r = json.loads(line)
        by_id[r["id"]] = r
    print("pair  fit@gt fit@est  colourL1@gt colourL1@est  sift matches  near the epipolar line of GT / estimate")
    for pid in ids:
        folder = f"{suite}/{pid}"
        src = o3d.io.read_point_cloud(folder + "/source.ply").voxel_down_sample(0.025)
        tgt = o3d.io.read_point_cloud(folder + "/target.ply").voxel_down_sample(0.025)
        gt = np.loadtxt(folder + "/gt.txt").reshape(4, 4)
        est = np.array(by_id[pid]["transform"]).reshape(4, 4)
        fg, cg = fit_and_colour(src, tgt, gt)
        fe, ce = fit_and_colour(src, tgt, est)
        n, (ng, ne) = epipolar_inliers(folder, [gt, est])
        print(f"{pid}   {fg:.3f}  {fe:.3f}       {cg:.3f}        {ce:.3f}       {n:4d}          {ng} / {ne}")


if __name__ == "__main__":
    main()
