#!/usr/bin/env python3
"""How far a method's `success` flag can be trusted: precision and recall against the truth.

A pair is right when its pose is within the registration-recall criterion of the shared scorer
(rotation error <= 15 deg and translation error <= 30 cm against gt.txt). Precision = right
among the pairs called a success; recall = called a success among the right ones. Methods
without a `success` field (the peers) get none. The wrong successes are listed by id with their
errors, since one of them is the defect this table exists to show.

Usage: success.py PAIRS_DIR RESULTS.jsonl [--json]
"""
import argparse, json, os
import numpy as np


def pose_errors(est, gt):
    d = np.linalg.inv(gt) @ est
    c = np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1)
    return float(np.degrees(np.arccos(c))), float(np.linalg.norm(d[:3, 3]) * 100)


def score(pairs_dir, results_path):
    called, right, wrong_ids, right_not_called = 0, 0, [], 0
    n_right, flagged = 0, False
    for line in open(results_path):
        r = json.loads(line)
        gt = np.loadtxt(os.path.join(pairs_dir, r["id"], "gt.txt")).reshape(4, 4)
        ok = False
        if "transform" in r:
            re, te = pose_errors(np.array(r["transform"], float), gt)
            ok = re <= 15 and te <= 30
        succ = r.get("success")
        flagged |= succ is not None
        n_right += ok
        if succ:
            called += 1
            if ok:
                right += 1
            else:
                wrong_ids.append(f"{r['id']} ({re:.1f} deg, {te:.0f} cm)")
        elif ok:
            right_not_called += 1
    if not flagged:
        return {"precision": None, "recall": None, "false_success": []}
    return {
        "precision": right / called if called else None,
        "recall": right / n_right if n_right else None,
        "called": called,
        "false_success": wrong_ids,
    }


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("pairs")
    ap.add_argument("results")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    s = score(a.pairs, a.results)
    if a.json:
        print(json.dumps(s))
    else:
        fmt = lambda v: "-" if v is None else f"{v:.2f}"
        print(f"success precision {fmt(s['precision'])} recall {fmt(s['recall'])}; "
              f"false successes: {', '.join(s['false_success']) or 'none'}")


if __name__ == "__main__":
    main()
