#!/usr/bin/env python3
"""A world-form run's results in the cameras' own frames, to score against the original suite.

The world form (forms.py) moves each cloud by its own pose P (source) or Q (target), so a
method's estimate T_world should be Q T P^-1. Scoring T_world against the moved ground truth
is fair for rotation but not for translation: the error's translation part is taken at the
source frame's origin, metres from the points once they are moved, so one rotation error
costs more centimetres there (1 deg at 5 m = 8.7 cm). This writes T = Q^-1 T_world P per pair,
which score.py and success.py then compare with the camera-frame ground truth, the same
yardstick as every other form.

Usage: unmove.py WORLD_SUITE RESULTS.jsonl OUT.jsonl
"""
import json, os, sys
import numpy as np


def main():
    if len(sys.argv) != 4:
        sys.exit(__doc__)
    suite, results, out = sys.argv[1:]
    with open(results) as f, open(out, "w") as g:
        for line in f:
            r = json.loads(line)
            if "transform" in r:
                d = os.path.join(suite, r["id"])
                p = np.loadtxt(os.path.join(d, "source_pose.txt"))
                q = np.loadtxt(os.path.join(d, "target_pose.txt"))
                r["transform"] = (np.linalg.inv(q) @ np.array(r["transform"], float) @ p).tolist()
            g.write(json.dumps(r) + "\n")


if __name__ == "__main__":
    main()
