#!/usr/bin/env python3
"""Build the FPFH reference fixture in tests/fixtures/fpfh/ from one real 7-Scenes depth frame.

Open3D is the reference: the Rust FPFH must reproduce fpfh.csv from cloud.ply (points and normals).

Pipeline
  1. frame-000000.depth.png (fx=fy=585, cx=320, cy=240, depth scale 1000), every 4th pixel in u and v
  2. Open3D voxel_down_sample(0.05)
  3. crop to an axis-aligned box (a few hundred points), then round the points to float32 so the
     ascii PLY ("float" properties) round-trips bit-exactly; everything below runs on those values
  4. estimate_normals(KDTreeSearchParamHybrid(normal_radius, normal_max_nn)) (Open3D default
     fast_normal_computation=True), orient_normals_towards_camera_location([0,0,0]);
     the normals are rounded to float32 as well and written back into the cloud
  5. compute_fpfh_feature(KDTreeSearchParamHybrid(fpfh_radius, fpfh_max_nn)) on exactly the
     stored points and stored (rounded) normals

Tie-breaking: Open3D's hybrid search is a kNN search of max_nn truncated to d^2 < r^2. If a
point has more than max_nn points within r, which ones are kept depends on kNN tie handling, so
max_nn is raised above the largest in-radius count (values recorded in params.json).

The script also re-derives normals and FPFH with an independent numpy implementation written from
bench/NOTES-open3d-fpfh.md and fails if they disagree with Open3D, and it records how close the
fixture comes to the fragile spots (radius boundary, histogram bin edges).

Usage:  /tmp/o3d/bin/python bench/make_fpfh_fixture.py [--data DIR] [--out DIR]
"""
import argparse, json, os, sys
import numpy as np
import open3d as o3d
from PIL import Image

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(HERE)

FX = FY = 585.0
CX, CY = 320.0, 240.0
DEPTH_SCALE = 1000.0
PIXEL_STEP = 4
VOXEL = 0.05
NORMAL_RADIUS, NORMAL_MAX_NN = 0.1, 30
FPFH_RADIUS, FPFH_MAX_NN = 0.25, 100
# box in the camera frame (metres): x, y limits, all depths
BOX_LO = np.array([-0.5, -0.2, 0.0])
BOX_HI = np.array([0.3, 0.25, 10.0])


def backproject(path):
    d = np.asarray(Image.open(path)).astype(np.float64) / DEPTH_SCALE
    h, w = d.shape
    v, u = np.mgrid[0:h:PIXEL_STEP, 0:w:PIXEL_STEP]
    z = d[0:h:PIXEL_STEP, 0:w:PIXEL_STEP]
    ok = z > 0
    z, u, v = z[ok], u[ok], v[ok]
    return np.stack([(u - CX) * z / FX, (v - CY) * z / FY, z], 1)


def in_radius_counts(P, r):
    """Per point: number of points (itself included) with squared distance < r^2, and the
    smallest |d^2 - r^2| over all pairs (how close any pair is to the radius boundary)."""
    D2 = ((P[:, None, :] - P[None, :, :]) ** 2).sum(-1)
    counts = (D2 < r * r).sum(1)
    margin = float(np.abs(D2 - r * r).min())
    return counts, margin, D2


# ---------------- independent numpy re-derivation (from NOTES-open3d-fpfh.md) ----------------

def neighbours(D2, i, r, max_nn):
    order = np.argsort(D2[i], kind="stable")[:max_nn]
    return order[D2[i][order] < r * r]


def ref_normals(P, D2, r, max_nn):
    N = np.zeros_like(P)
    for i in range(len(P)):
        nb = neighbours(D2, i, r, max_nn)
        if len(nb) >= 3:
            Q = P[nb]
            C = (Q.T @ Q) / len(nb) - np.outer(Q.mean(0), Q.mean(0))
        else:
            C = np.eye(3)
        w, V = np.linalg.eigh(C)
        n = V[:, 0]
        if np.dot(n, -P[i]) < 0:  # orient towards the camera at the origin
            n = -n
        N[i] = n
    return N


def pair_feature(p1, n1, p2, n2):
    d = p2 - p1
    dn = np.linalg.norm(d)
    if dn == 0.0:
        return np.zeros(4)
    a1, a2 = n1 @ d / dn, n2 @ d / dn
    if abs(a1) < abs(a2):
        n1, n2, d, f2 = n2, n1, -d, -a2
    else:
        f2 = a1
    v = np.cross(d, n1)
    vn = np.linalg.norm(v)
    if vn == 0.0:
        return np.zeros(4)
    v = v / vn
    w = np.cross(n1, v)
    return np.array([np.arctan2(w @ n2, n1 @ n2), v @ n2, f2, dn])


def bin_scaled(pf):
    """The three real-valued positions 11*(...) before floor."""
    return np.array([11 * (pf[0] + np.pi) / (2 * np.pi), 11 * (pf[1] + 1) * 0.5, 11 * (pf[2] + 1) * 0.5])


def ref_fpfh(P, N, D2, r, max_nn):
    n = len(P)
    nbs = [neighbours(D2, i, r, max_nn) for i in range(n)]
    spfh = np.zeros((n, 33))
    edge_margin = np.inf
    for i in range(n):
        nb = nbs[i]
        if len(nb) <= 1:
            continue
        inc = 100.0 / (len(nb) - 1)
        for k in nb[1:]:
            s = bin_scaled(pair_feature(P[i], N[i], P[k], N[k]))
            inner = s[(s > 0) & (s < 11)]
            if len(inner):
                edge_margin = min(edge_margin, float(np.abs(inner - np.round(inner)).min()))
            b = np.clip(np.floor(s).astype(int), 0, 10)
            for h in range(3):
                spfh[i, 11 * h + b[h]] += inc
    F = np.zeros((n, 33))
    for i in range(n):
        nb = nbs[i]
        if len(nb) <= 1:
            continue
        acc = np.zeros(33)
        for k in nb[1:]:
            if D2[i, k] == 0.0:
                continue
            acc += spfh[k] / D2[i, k]
        for h in range(3):
            s = acc[11 * h:11 * h + 11].sum()
            if s != 0.0:
                acc[11 * h:11 * h + 11] *= 100.0 / s
        F[i] = acc + spfh[i]
    return F, edge_margin


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=os.path.join(REPO, "..", "shared", "data", "7scenes-redkitchen"))
    ap.add_argument("--out", default=os.path.join(REPO, "tests", "fixtures", "fpfh"))
    a = ap.parse_args()
    frame = "frames/frame-000000.depth.png"
    src = os.path.join(a.data, frame)
    if not os.path.exists(src):
        sys.exit(f"missing {src}")
    os.makedirs(a.out, exist_ok=True)

    full = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(backproject(src)))
    down = np.asarray(full.voxel_down_sample(VOXEL).points)
    keep = np.all((down >= BOX_LO) & (down <= BOX_HI), 1)
    P = down[keep].astype(np.float32).astype(np.float64)
    n = len(P)
    if not 300 <= n <= 600:
        sys.exit(f"crop gave {n} points, want 300-600")

    # neighbour-set checks (brute force, d^2 < r^2 exactly as Open3D's hybrid search truncates)
    cnt_n, margin_n, D2 = in_radius_counts(P, NORMAL_RADIUS)
    cnt_f, margin_f, _ = in_radius_counts(P, FPFH_RADIUS)
    normal_max_nn = max(NORMAL_MAX_NN, int(cnt_n.max()) + 1)
    fpfh_max_nn = max(FPFH_MAX_NN, int(cnt_f.max()) + 1)
    over_n = int((cnt_n > NORMAL_MAX_NN).sum())
    over_f = int((cnt_f > FPFH_MAX_NN).sum())

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=NORMAL_RADIUS, max_nn=normal_max_nn))
    pcd.orient_normals_towards_camera_location(np.zeros(3))
    N64 = np.asarray(pcd.normals).copy()
    N = N64.astype(np.float32).astype(np.float64)
    pcd.normals = o3d.utility.Vector3dVector(N)
    feat = o3d.pipelines.registration.compute_fpfh_feature(
        pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=FPFH_RADIUS, max_nn=fpfh_max_nn))
    F = np.asarray(feat.data).T.copy()  # N x 33
    assert F.shape == (n, 33)

    # FPFH with the unrounded float64 normals: how much float32 rounding of normals moves it
    pcd64 = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
    pcd64.normals = o3d.utility.Vector3dVector(N64)
    F64 = np.asarray(o3d.pipelines.registration.compute_fpfh_feature(
        pcd64, o3d.geometry.KDTreeSearchParamHybrid(radius=FPFH_RADIUS, max_nn=fpfh_max_nn)).data).T

    # independent re-derivation
    Nref = ref_normals(P, D2, NORMAL_RADIUS, normal_max_nn)
    cosang = np.clip(np.abs((Nref * N64).sum(1)), -1, 1)
    normal_max_angle = float(np.degrees(np.arccos(cosang)).max())
    normal_sign_agree = bool(np.all((Nref * N64).sum(1) > 0))
    Fref, edge_margin = ref_fpfh(P, N, D2, FPFH_RADIUS, fpfh_max_nn)
    ref_diff = float(np.abs(Fref - F).max())
    print(f"points {n}; in-radius max count normal {cnt_n.max()} fpfh {cnt_f.max()}; "
          f"over max_nn: normal {over_n} fpfh {over_f}; max_nn used {normal_max_nn}/{fpfh_max_nn}")
    print(f"radius margins |d2-r2| min: normal {margin_n:.3g} fpfh {margin_f:.3g}; bin-edge margin {edge_margin:.3g}")
    print(f"numpy re-derivation: normals max angle {normal_max_angle:.3g} deg (signs agree {normal_sign_agree}), "
          f"FPFH max |diff| {ref_diff:.3g}; f32-vs-f64 normals FPFH max |diff| {np.abs(F - F64).max():.3g}")
    if ref_diff > 1e-9 or not normal_sign_agree or normal_max_angle > 1e-3:
        sys.exit("numpy re-derivation disagrees with Open3D: the notes are wrong somewhere")

    # cloud.ply: ascii, float x y z nx ny nz; %.9g round-trips float32 exactly
    with open(os.path.join(a.out, "cloud.ply"), "w") as f:
        f.write("ply\nformat ascii 1.0\ncomment gpcr FPFH fixture: 7-Scenes redkitchen frame-000000, "
                "see params.json\n")
        f.write(f"element vertex {n}\n")
        for p in ("x", "y", "z", "nx", "ny", "nz"):
            f.write(f"property float {p}\n")
        f.write("end_header\n")
        for p, q in zip(P.astype(np.float32), N.astype(np.float32)):
            f.write(" ".join("%.9g" % x for x in (*p, *q)) + "\n")
    # fpfh.csv: shortest round-trip repr of each float64, zeros as "0"
    with open(os.path.join(a.out, "fpfh.csv"), "w") as f:
        for row in F:
            f.write(",".join("0" if x == 0.0 else repr(float(x)) for x in row) + "\n")

    samples = sorted(set(int(round(t)) for t in np.linspace(0, n - 1, 5)))
    params = {
        "normal_radius": NORMAL_RADIUS, "normal_max_nn": normal_max_nn,
        "fpfh_radius": FPFH_RADIUS, "fpfh_max_nn": fpfh_max_nn,
        "voxel": VOXEL, "open3d_version": o3d.__version__,
        "source_frame": "7scenes-redkitchen/" + frame,
        "points": n,
        "requested_max_nn": {"normal": NORMAL_MAX_NN, "fpfh": FPFH_MAX_NN},
        "max_nn_raised": {"normal": normal_max_nn != NORMAL_MAX_NN, "fpfh": fpfh_max_nn != FPFH_MAX_NN},
        "points_over_requested_max_nn": {"normal": over_n, "fpfh": over_f},
        "max_in_radius_count_incl_self": {"normal": int(cnt_n.max()), "fpfh": int(cnt_f.max())},
        "min_in_radius_count_incl_self": {"normal": int(cnt_n.min()), "fpfh": int(cnt_f.min())},
        "sample_neighbour_counts": [
            {"index": i, "fpfh_radius_count_incl_self": int(cnt_f[i]),
             "normal_radius_count_incl_self": int(cnt_n[i])} for i in samples],
        "camera": {"fx": FX, "fy": FY, "cx": CX, "cy": CY, "depth_scale": DEPTH_SCALE, "pixel_step": PIXEL_STEP},
        "crop_box_min": BOX_LO.tolist(), "crop_box_max": BOX_HI.tolist(),
        "normals": "Open3D estimate_normals (fast_normal_computation=True) then "
                   "orient_normals_towards_camera_location([0,0,0]); points and normals rounded to "
                   "float32 before FPFH, fpfh.csv computed from exactly the stored values",
        "neighbour_rule": "hybrid search = the max_nn nearest, kept while squared distance < radius^2 "
                          "(strict); the query point itself is included (first)",
        "checks": {
            "min_abs_d2_minus_r2_normal": margin_n, "min_abs_d2_minus_r2_fpfh": margin_f,
            "min_bin_edge_margin_scaled": edge_margin,
            "numpy_rederivation_fpfh_max_abs_diff": ref_diff,
            "numpy_eigh_vs_open3d_normal_max_angle_deg": normal_max_angle,
            "fpfh_f32_vs_f64_normals_max_abs_diff": float(np.abs(F - F64).max()),
        },
        "layout": "cloud.ply vertex i <-> fpfh.csv row i; 33 columns = 3 x 11 bins (f0 angle, f1, f2)",
    }
    with open(os.path.join(a.out, "params.json"), "w") as f:
        json.dump(params, f, indent=1)
        f.write("\n")
    sizes = {p: os.path.getsize(os.path.join(a.out, p)) for p in ("cloud.ply", "fpfh.csv", "params.json")}
    print("wrote", a.out, sizes, "total", sum(sizes.values()))


if __name__ == "__main__":
    main()
