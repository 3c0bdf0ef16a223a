#!/usr/bin/env python3
"""Side-by-side table for bench/registration.sh.

Reads OUT/<method>-<gap>.score.json (score.py --json), OUT/<method>-<gap>.time (GNU time -v,
optional) and OUT/<method>-<gap>.rc (exit status of the method run, optional), prints one
markdown table per suite and writes OUT/summary.md and OUT/summary.json.

Usage: table.py OUT --suites 50,100,200 --methods gpcr,open3d,kiss
"""
import argparse, json, os, re

PEERS = ("open3d", "kiss")
LABEL = {"gpcr": "gpcr (geometry)", "gpcr-color": "gpcr + colour fusion", "open3d": "Open3D FPFH+RANSAC+ICP (5 cm)", "kiss": "KISS-Matcher + GICP"}


def peak_rss_mb(path):
    try:
        m = re.search(r"Maximum resident set size \(kbytes\):\s*(\d+)", open(path).read())
    except OSError:
        return None
    return int(m.group(1)) / 1024.0 if m else None


def read_rc(path):
    try:
        return int(open(path).read().strip())
    except (OSError, ValueError):
        return None


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("out")
    ap.add_argument("--suites", default="50,100,200")
    ap.add_argument("--methods", default="gpcr,gpcr-color,open3d,kiss")
    a = ap.parse_args()
    suites = [s for s in a.suites.split(",") if s]
    methods = [m for m in a.methods.split(",") if m]
    lines, summary = [], {}
    for g in suites:
        rows = {}
        for m in methods:
            base = os.path.join(a.out, f"{m}-{g}")
            r = {"rc": read_rc(base + ".rc"), "peak_rss_mb": peak_rss_mb(base + ".time")}
            try:
                r.update(json.load(open(base + ".score.json")))
            except (OSError, ValueError):
                r["missing"] = True
            rows[m] = r
        peer_t = [rows[m]["seconds_median"] for m in PEERS
                  if m in rows and rows[m].get("seconds_median")]
        fastest = min(peer_t) if peer_t else None
        n = next((r["pairs"] for r in rows.values() if "pairs" in r), "?")
        title = {"3dm": "3DMatch redkitchen fragments", "3dlm": "3DLoMatch redkitchen fragments"}.get(
            g, f"7s gap {g[1:]}, held-out frames (from frame 10)" if g.startswith("f") else f"7s gap {g}")
        lines.append(f"### {title} ({n} pairs)")
        lines.append("")
        lines.append("| method | Rot@5 | Trans@5 | Trans@10 | RR | median s/pair | x fastest peer | peak RSS MB |")
        lines.append("|---|---|---|---|---|---|---|---|")
        for m in methods:
            r = rows[m]
            name = LABEL.get(m, m)
            if r.get("missing"):
                why = f"failed (exit {r['rc']})" if r["rc"] not in (None, 0) else "no result"
                lines.append(f"| {name} | {why} | | | | | | |")
                continue
            s = r.get("seconds_median")
            ratio = f"{s / fastest:.2f}" if (s and fastest) else "-"
            rss = f"{r['peak_rss_mb']:.0f}" if r["peak_rss_mb"] else "-"
            flag = "" if r["rc"] in (None, 0) else f" (exit {r['rc']})"
            lines.append(f"| {name}{flag} | {r['rot@5']:.1f} | {r['trans@5']:.1f} | {r['trans@10']:.1f} | "
                         f"{r['rr']:.1f} | {('%.3f' % s) if s is not None else '-'} | {ratio} | {rss} |")
            r["ratio_to_fastest_peer"] = (s / fastest) if (s and fastest) else None
        lines.append("")
        summary[g] = rows
    text = "\n".join(lines)
    print(text)
    with open(os.path.join(a.out, "summary.md"), "w") as f:
        f.write(text + "\n")
    with open(os.path.join(a.out, "summary.json"), "w") as f:
        json.dump(summary, f, indent=1)


if __name__ == "__main__":
    main()
