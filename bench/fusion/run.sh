#!/usr/bin/env bash
# Every image-source x backend x fusion combination of gpcr on the 7-Scenes suites, one after
# another (timings are only comparable within one run), scored by the shared score.py.
#
#   bench/fusion/run.sh [OUT_DIR]          (default /tmp/gpcr-fusion-bench)
# Environment: GPCR (binary, default $CARGO_TARGET_DIR/release/gpcr or target/release/gpcr),
# PAIRS (folder holding 7s-gap50, 7s-gap100, 7s-gap200; default /tmp/pairs),
# SUITES (default "50 100 200"), COMBOS (comma-separated names, default all), PY (python with numpy, default /tmp/o3d/bin/python),
# GPCR_SHARED (the shared kit, default ../shared next to the repository).
# The suites are made by ../shared/bench/rgbd_pairs.py (see ../shared/bench/README.md).
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
repo="$(cd "$here/../.." && pwd)"
out="${1:-/tmp/gpcr-fusion-bench}"
gpcr="${GPCR:-${CARGO_TARGET_DIR:-$repo/target}/release/gpcr}"
pairs="${PAIRS:-/tmp/pairs}"
suites="${SUITES:-50 100 200}"
py="${PY:-/tmp/o3d/bin/python}"
shared="${GPCR_SHARED:-$repo/../shared}"
mkdir -p "$out"
[ -x "$gpcr" ] || { echo "no gpcr binary at $gpcr (cargo build --release)" >&2; exit 2; }

# name | flags (the dinov2/sd backends need weights: listed in the table as not run)
combos=(
  "geometry|--image-source none"
  "keypoints|--image-features keypoints --fusion none"
  "color+concat(w=0.5)|--image-features color --fusion concat --fusion-weight 0.5"
  "color+noisy-and|--image-features color --fusion noisy-and"
  "color+keypoints+concat(w=0.5)|--image-features color,keypoints --fusion concat"
  "color+keypoints+noisy-and|--image-features color,keypoints --fusion noisy-and"
  "color+concat(w=0.85)|--image-features color --fusion concat --fusion-weight 0.85"
  "color+noisy-and,no-fallback|--image-features color --fusion noisy-and --no-fallback"
  "color+noisy-and+concat(w=0.85)|--image-features color --fusion noisy-and,concat --fusion-weight 0.85"
)
# COMBOS="geometry,keypoints,..." keeps only the named ones.
if [ -n "${COMBOS:-}" ]; then
  keep=()
  for c in "${combos[@]}"; do
    case ",$COMBOS," in *",${c%%|*},"*) keep+=("$c") ;; esac
  done
  combos=("${keep[@]}")
fi
for g in $suites; do
  for c in "${combos[@]}"; do
    name="${c%%|*}"; flags="${c#*|}"
    tag="$(echo "$name" | tr -c 'a-zA-Z0-9\n' '_')-$g"
    # shellcheck disable=SC2086
    "$gpcr" eval "$pairs/7s-gap$g" --out "$out/$tag.jsonl" $flags >/dev/null
    "$py" "$shared/bench/score.py" "$pairs/7s-gap$g" "$out/$tag.jsonl" --json >"$out/$tag.score.json"
    echo "$g|$name|$flags" >>"$out/runs.txt.tmp"
    echo "done: gap $g $name" >&2
  done
done
mv "$out/runs.txt.tmp" "$out/runs.txt"
"$py" "$here/table.py" "$out"
