#!/usr/bin/env python3
"""Side-by-side table for bench/registration.sh.

Reads OUT/<method>-<gap>.score.json (score.py --json), OUT/<method>-<gap>.time (GNU time -v,
optional) and OUT/<method>-<gap>.rc (exit status of the method run, optional), prints one
markdown table per suite and writes OUT/summary.md and OUT/summary.json. With --forms, one table
per suite with a row per form and method (OUT/<method>-<suite>-<form>.*), and per method how far
its worst form falls from its best. OUT/<method>-<case>.success.json (success.py --json) gives
the success precision / recall columns.

Usage: table.py OUT --suites 50,100,200 --methods gpcr,open3d,kiss [--forms png,ply,...]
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


def read_json(path):
    try:
        return json.load(open(path))
    except (OSError, ValueError):
        return None


def read_row(out, name):
    """One method's run on one case: score, success flag quality, exit status, peak memory."""
    base = os.path.join(out, name)
    r = {"rc": read_rc(base + ".rc"), "peak_rss_mb": peak_rss_mb(base + ".time")}
    score = read_json(base + ".score.json")
    if score is None:
        r["missing"] = True
    else:
        r.update(score)
    r["success"] = read_json(base + ".success.json")
    return r


def fmt_flag(success):
    """precision / recall cells; '-' for a method without a success flag."""
    if not success or success.get("precision") is None and success.get("recall") is None:
        return "-", "-"
    f = lambda v: "-" if v is None else f"{v:.2f}"
    return f(success.get("precision")), f(success.get("recall"))


def cells(r, fastest):
    s = r.get("seconds_median")
    ratio = f"{s / fastest:.2f}" if (s and fastest) else "-"
    rss = f"{r['peak_rss_mb']:.0f}" if r["peak_rss_mb"] else "-"
    prec, rec = fmt_flag(r.get("success"))
    r["ratio_to_fastest_peer"] = (s / fastest) if (s and fastest) else None
    return (f"{r['rot@5']:.1f} | {r['trans@5']:.1f} | {r['trans@10']:.1f} | {r['rr']:.1f} | {prec} | {rec} | "
            f"{('%.3f' % s) if s is not None else '-'} | {ratio} | {rss}")


def fastest_peer(rows):
    peer_t = [rows[m]["seconds_median"] for m in PEERS if m in rows and rows[m].get("seconds_median")]
    return min(peer_t) if peer_t else None


def title_of(g):
    return {"3dm": "3DMatch redkitchen fragments", "3dlm": "3DLoMatch redkitchen fragments",
            "lidar": "LiDAR scan pair (reference transform)"}.get(
        g, f"7s gap {g[1:]}, held-out frames (from frame 10)" if g.startswith("f") else f"7s gap {g}")


HEAD = "| Rot@5 | Trans@5 | Trans@10 | RR | success precision | recall | median s/pair | x fastest peer | peak RSS MB |"
RULE = "|---|---|---|---|---|---|---|---|---|"


def suite_table(out, g, methods, lines):
    rows = {m: read_row(out, f"{m}-{g}") for m in methods}
    fastest = fastest_peer(rows)
    n = next((r["pairs"] for r in rows.values() if "pairs" in r), "?")
    lines += [f"### {title_of(g)} ({n} pairs)", "", "| method " + HEAD, "|---" + RULE]
    for m in methods:
        r, name = rows[m], LABEL.get(m, m)
        if r.get("missing"):
            why = f"failed (exit {r['rc']})" if r["rc"] not in (None, 0) else "no result"
            lines.append(f"| {name} | {why} |" + " |" * 8)
            continue
        flag = "" if r["rc"] in (None, 0) else f" (exit {r['rc']})"
        lines.append(f"| {name}{flag} | {cells(r, fastest)} |")
    lines.append("")
    return rows


# The peers read source.ply's points only: on forms that carry the same points in another file or
# with normals / colour they ran the ply form (registration.sh skips them there).
PLY_TWIN = {"png": "ply", "pcd": "ply", "xyz": "ply", "ply-normals": "ply", "rgb": "ply"}


def forms_table(out, g, forms, methods, lines):
    rows = {}
    for f in forms:
        rows[f] = {}
        for m in methods:
            r = read_row(out, f"{m}-{g}-{f}")
            if r.get("missing") and m in PEERS and f in PLY_TWIN:
                r = dict(read_row(out, f"{m}-{g}-{PLY_TWIN[f]}"), twin=PLY_TWIN[f])
            rows[f][m] = r
    # a form this suite lacks (no depth PNG for fragments) has only the peers' stand-in rows
    present = [f for f in forms if any(not r.get("missing") and not r.get("twin") for r in rows[f].values())]
    if not present:
        return {}
    n = next((r["pairs"] for f in present for r in rows[f].values() if "pairs" in r), "?")
    lines += [f"### {title_of(g)}: every form ({n} pairs)", "", "| form | method " + HEAD, "|---|---" + RULE]
    for f in present:
        fastest = fastest_peer(rows[f])
        for m in methods:
            r, name = rows[f][m], LABEL.get(m, m)
            if r.get("missing"):
                why = f"failed (exit {r['rc']})" if r["rc"] not in (None, 0) else "no result"
                lines.append(f"| {f} | {name} | {why} |" + " |" * 8)
                continue
            note = f" (its {r['twin']} run: same points)" if r.get("twin") else ""
            lines.append(f"| {f} | {name}{note} | {cells(r, fastest)} |")
    # The target: every form within 2 RR points and 3 Trans@10 points of the best form.
    for m in methods:
        got = {f: rows[f][m] for f in present if not rows[f][m].get("missing") and not rows[f][m].get("twin")}
        if len(got) < 2:
            continue
        for key, room in (("rr", 2.0), ("trans@10", 3.0)):
            best = max(got, key=lambda f: got[f][key])
            worst = min(got, key=lambda f: got[f][key])
            gap = got[best][key] - got[worst][key]
            verdict = "within" if gap <= room else "**beyond**"
            lines.append(f"- {LABEL.get(m, m)}, {key}: best {got[best][key]:.1f} ({best}), worst "
                         f"{got[worst][key]:.1f} ({worst}): {gap:.1f} points, {verdict} {room:g}")
        false = sorted({f"{f}: {x}" for f in got for x in (got[f].get("success") or {}).get("false_success", [])})
        if (got[next(iter(got))].get("success") or {}).get("precision") is not None or false:
            lines.append(f"- {LABEL.get(m, m)}, false successes: {'; '.join(false) or 'none'}")
    lines.append("")
    return rows


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("out")
    ap.add_argument("--suites", default="50,100,200")
    ap.add_argument("--methods", default="gpcr,gpcr-color,open3d,kiss")
    ap.add_argument("--forms", default="", help="comma-separated forms (registration.sh --forms)")
    a = ap.parse_args()
    suites = [s for s in a.suites.split(",") if s]
    methods = [m for m in a.methods.split(",") if m]
    forms = [f for f in a.forms.split(",") if f]
    lines, summary = [], {}
    for g in suites:
        summary[g] = forms_table(a.out, g, forms, methods, lines) if forms else suite_table(a.out, g, methods, lines)
    text = "\n".join(lines)
    print(text)
    with open(os.path.join(a.out, "summary.md"), "w") as f:
        f.write(text + "\n")
    with open(os.path.join(a.out, "summary.json"), "w") as f:
        json.dump(summary, f, indent=1)


if __name__ == "__main__":
    main()
