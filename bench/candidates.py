"""Which candidate would have been right? Every candidate of every pair of a `gpcr eval` result
file against the ground truth, with the scores the selection ranks them by.

    python bench/candidates.py SUITE RESULTS.jsonl [--failing]

A line a pair: the chosen pose's errors (RE deg / TE cm, OK when RR counts it), then every
candidate: estimator, match set, RE/TE, fitness, inliers, free-space ratio/score, and the
free-space search's figures where it ran. `--failing` prints only pairs whose chosen pose is
wrong while some candidate is right (selection failures), then a count of each kind of pair.
(numpy only)
"""
import json
import sys

import numpy as np


def errors(est, gt):
    r = est[:3, :3].T @ gt[:3, :3]
    re = np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1)))
    return re, 100 * np.linalg.norm(est[:3, 3] - gt[:3, 3])


def ok(re, te):
    return re <= 15 and te <= 30


def main(suite, results, failing):
    kinds = {"right": 0, "selection": 0, "no candidate": 0}
    for line in open(results):
        r = json.loads(line)
        if "transform" not in r:
            continue
        gt = np.loadtxt(f"{suite}/{r['id']}/gt.txt").reshape(4, 4)
        re, te = errors(np.array(r["transform"]), gt)
        rows, any_ok = [], False
        for c in r.get("candidates", []):
            if not c.get("ok"):
                continue
            cre, cte = errors(np.array(c["transform"]), gt)
            any_ok |= ok(cre, cte)
            vis = c.get("visibility") or {}
            fs = (c.get("stats") or {}).get("free_space_search") if isinstance(c.get("stats"), dict) else None
            fs_txt = ""
            if isinstance(fs, dict):
                fs_txt = f" fs[{fs['shift']:.2f}m {fs['score_here']:.0f}->{fs['score_best']:.0f} a {fs['agree_here']}->{fs['agree_best']}{' T' if fs['taken'] else ''}]"
            rows.append(
                f"    {c['estimator']:<10} {str(c['match_set']):<22} {cre:6.1f} {cte:6.1f} {'OK ' if ok(cre, cte) else 'BAD'}"
                f" fit {c['fitness']:.3f} inl {c['inliers']:4d} vis {vis.get('ratio', float('nan')):.2f}/{vis.get('score', float('nan')):.0f}{fs_txt}"
            )
        kind = "right" if ok(re, te) else ("selection" if any_ok else "no candidate")
        kinds[kind] += 1
        if failing and kind != "selection":
            continue
        print(f"{r['id']} chosen {r.get('estimator')} {re:5.1f} deg {te:6.1f} cm {'OK ' if ok(re, te) else 'BAD'} success={r.get('success')}")
        print("\n".join(rows))
    print(f"{results}: " + ", ".join(f"{k} {v}" for k, v in kinds.items()))


if __name__ == "__main__":
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    main(args[0], args[1], "--failing" in sys.argv)
