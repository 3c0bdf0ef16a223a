#!/usr/bin/env python3
"""Markdown table of bench/fusion/run.sh: one row per suite x combination.

Reads OUT/runs.txt (gap|name|flags) and OUT/<tag>.score.json (score.py --json) and
OUT/<tag>.jsonl (which match set won each pair); prints the table and writes OUT/table.md.
"""
import json, os, re, sys
from collections import Counter


def tag(name, gap):
    return re.sub(r"[^a-zA-Z0-9]", "_", name) + f"-{gap}"


def main():
    out = sys.argv[1]
    rows = [l.rstrip("\n").split("|", 2) for l in open(os.path.join(out, "runs.txt")) if l.strip()]
    lines = [
        "| suite | combination | RR | Rot@5 | Trans@5 | Trans@10 | s/pair (median) | winning sets |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for gap, name, _flags in rows:
        t = tag(name, gap)
        s = json.load(open(os.path.join(out, t + ".score.json")))
        won = Counter()
        for l in open(os.path.join(out, t + ".jsonl")):
            r = json.loads(l)
            won[r.get("match_set", "error")] += 1
        sets = ", ".join(f"{k} {v}" for k, v in sorted(won.items()))
        lines.append(
            f"| 7s gap {gap} ({s['pairs']}) | {name} | {s['rr']:.1f} | {s['rot@5']:.1f} | {s['trans@5']:.1f} "
            f"| {s['trans@10']:.1f} | {s['seconds_median']:.3f} | {sets} |"
        )
    text = "\n".join(lines)
    print(text)
    open(os.path.join(out, "table.md"), "w").write(text + "\n")


if __name__ == "__main__":
    main()
