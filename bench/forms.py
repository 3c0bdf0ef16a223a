#!/usr/bin/env python3
"""The same registration pairs in every form a user sends them (issue 20's input-form matrix).

Reads a suite written by shared/bench/rgbd_pairs.py (pairs.tsv; per pair source.ply/target.ply
in each camera's frame with colour, *.depth.png, camera.json, gt.txt) or by fragment_pairs.py
(no camera) and writes one suite per form under OUT/<form>/, each with its own pairs.tsv and
gt.txt, so shared/bench/score.py scores every form alike:

  png          depth PNG + camera.json (intrinsics): the path that carries the sensor model
  ply          binary PLY, x y z only, camera coordinates, no camera.json
  ply-normals  the same with normals (PCA over 30 neighbours, facing the camera, as Open3D writes)
  world        each cloud moved by its own random rigid pose (a SLAM export); gt moves with them
  pcd          binary PCD of the ply form's points
  xyz          "x y z" text
  thin4        every 4th point of the ply form (file order)
  rgb          binary PLY with per-point colour, no camera.json

Forms a suite cannot have are skipped (a fragment suite has no depth PNG). Files that a form
shares with another (gt.txt) are written, not linked, so a form folder stands alone.
World poses come from --seed and the pair id: rotation uniform on SO(3), translation uniform
in a +-3 m box; gt_world = Q gt P^-1 for the source pose P and the target pose Q, both kept
in the pair folder (source_pose.txt, target_pose.txt) for bench/unmove.py.

Usage: forms.py SUITE_DIR OUT_DIR [--forms png,ply,...] [--seed 20]
Needs numpy (and scipy for ply-normals).
"""
import argparse, json, os, shutil, sys
import numpy as np

ALL_FORMS = ["png", "ply", "ply-normals", "world", "pcd", "xyz", "thin4", "rgb"]


def read_ply(path):
    """Binary little-endian PLY vertex element with float x y z and optional uchar colour."""
    with open(path, "rb") as f:
        data = f.read()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").splitlines()
    n = 0
    props = []
    for line in header:
        parts = line.split()
        if parts[:2] == ["element", "vertex"]:
            n = int(parts[2])
        elif parts and parts[0] == "property":
            props.append((parts[2], {"float": "<f4", "uchar": "u1", "double": "<f8"}[parts[1]]))
    rec = np.frombuffer(data[end:], dtype=np.dtype(props), count=n)
    xyz = np.stack([rec["x"], rec["y"], rec["z"]], 1).astype(np.float32)
    names = [p[0] for p in props]
    rgb = np.stack([rec["red"], rec["green"], rec["blue"]], 1) if "red" in names else None
    return xyz, rgb


def write_ply(path, xyz, normals=None, rgb=None):
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if normals is not None:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    if rgb is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    rec = np.zeros(len(xyz), dtype=fields)
    rec["x"], rec["y"], rec["z"] = xyz.T
    if normals is not None:
        rec["nx"], rec["ny"], rec["nz"] = normals.T
    if rgb is not None:
        rec["red"], rec["green"], rec["blue"] = rgb.T
    kind = {"<f4": "float", "u1": "uchar"}
    props = "".join(f"property {kind[t]} {name}\n" for name, t in fields)
    header = f"ply\nformat binary_little_endian 1.0\nelement vertex {len(xyz)}\n{props}end_header\n"
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(rec.tobytes())


def write_pcd(path, xyz):
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\n"
        f"COUNT 1 1 1\nWIDTH {len(xyz)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(xyz)}\nDATA binary\n"
    )
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(xyz.astype("<f4").tobytes())


def write_xyz(path, xyz):
    np.savetxt(path, xyz, fmt="%.5f")


def camera_normals(xyz, k=30):
    """PCA normals over k neighbours, flipped toward the camera at the origin."""
    from scipy.spatial import cKDTree

    _, nb = cKDTree(xyz).query(xyz, k, workers=-1)
    q = xyz[nb] - xyz[nb].mean(1, keepdims=True)
    _, vecs = np.linalg.eigh(np.einsum("nki,nkj->nij", q, q))
    n = vecs[:, :, 0]
    flip = np.einsum("ij,ij->i", n, -xyz) < 0
    n[flip] *= -1
    return n.astype(np.float32)


def random_pose(rng):
    q = rng.normal(size=4)
    a, b, c, d = q / np.linalg.norm(q)
    r = np.array([
        [a * a + b * b - c * c - d * d, 2 * (b * c - a * d), 2 * (b * d + a * c)],
        [2 * (b * c + a * d), a * a - b * b + c * c - d * d, 2 * (c * d - a * b)],
        [2 * (b * d - a * c), 2 * (c * d + a * b), a * a - b * b - c * c + d * d],
    ])
    t = np.eye(4)
    t[:3, :3] = r
    t[:3, 3] = rng.uniform(-3.0, 3.0, 3)
    return t


def moved(xyz, pose):
    return (xyz.astype(np.float64) @ pose[:3, :3].T + pose[:3, 3]).astype(np.float32)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("suite")
    ap.add_argument("out")
    ap.add_argument("--forms", default=",".join(ALL_FORMS))
    ap.add_argument("--seed", type=int, default=20)
    a = ap.parse_args()
    forms = [f for f in a.forms.split(",") if f]
    for f in forms:
        if f not in ALL_FORMS:
            sys.exit(f"forms.py: unknown form '{f}' (one of {', '.join(ALL_FORMS)})")
    rows = open(os.path.join(a.suite, "pairs.tsv")).read().splitlines()
    ids = [r.split("\t")[0] for r in rows[1:] if r.strip()]
    has_png = all(os.path.exists(os.path.join(a.suite, i, "source.depth.png")) for i in ids)
    for form in forms:
        if form == "png" and not has_png:
            print(f"forms.py: {a.suite} has no depth PNGs: no png form", file=sys.stderr)
            continue
        root = os.path.join(a.out, form)
        os.makedirs(root, exist_ok=True)
        shutil.copy(os.path.join(a.suite, "pairs.tsv"), os.path.join(root, "pairs.tsv"))
        for pid in ids:
            src, dst = os.path.join(a.suite, pid), os.path.join(root, pid)
            os.makedirs(dst, exist_ok=True)
            gt = np.loadtxt(os.path.join(src, "gt.txt"))
            if form == "png":
                for role in ("source", "target"):
                    shutil.copy(os.path.join(src, f"{role}.depth.png"), os.path.join(dst, f"{role}.depth.png"))
                shutil.copy(os.path.join(src, "camera.json"), os.path.join(dst, "camera.json"))
                np.savetxt(os.path.join(dst, "gt.txt"), gt, fmt="%.9f")
                continue
            clouds = {role: read_ply(os.path.join(src, f"{role}.ply")) for role in ("source", "target")}
            if form == "world":
                rng = np.random.default_rng([a.seed, int(pid) if pid.isdigit() else abs(hash(pid)) % 2**31])
                p, q = random_pose(rng), random_pose(rng)
                clouds = {"source": (moved(clouds["source"][0], p), None), "target": (moved(clouds["target"][0], q), None)}
                gt = q @ gt @ np.linalg.inv(p)
                # Kept for scoring in the cameras' frames (unmove.py): a translation error is
                # measured at the source frame's origin, so the same rotation error costs more
                # translation the farther the world origin lies from the points (a lever arm).
                np.savetxt(os.path.join(dst, "source_pose.txt"), p, fmt="%.9f")
                np.savetxt(os.path.join(dst, "target_pose.txt"), q, fmt="%.9f")
            for role, (xyz, rgb) in clouds.items():
                if form in ("ply", "world"):
                    write_ply(os.path.join(dst, f"{role}.ply"), xyz)
                elif form == "ply-normals":
                    write_ply(os.path.join(dst, f"{role}.ply"), xyz, normals=camera_normals(xyz))
                elif form == "rgb":
                    write_ply(os.path.join(dst, f"{role}.ply"), xyz, rgb=rgb)
                elif form == "thin4":
                    write_ply(os.path.join(dst, f"{role}.ply"), xyz[::4])
                elif form == "pcd":
                    write_pcd(os.path.join(dst, f"{role}.pcd"), xyz)
                elif form == "xyz":
                    write_xyz(os.path.join(dst, f"{role}.xyz"), xyz)
            np.savetxt(os.path.join(dst, "gt.txt"), gt, fmt="%.9f")
        print(f"forms.py: {len(ids)} pairs as {form} in {root}", file=sys.stderr)


if __name__ == "__main__":
    main()
