#!/usr/bin/env bash
# The trained image features (issue 14) against today's default on the 7-Scenes suites: each
# learned backend x fusion strategy, the default (colour + noisy-AND) and geometry, one after
# another (timings are only comparable within one run), scored by the shared score.py.
#
#   bench/fusion/run_learned.sh [OUT_DIR]          (default /tmp/gpcr-fusion-learned)
# Environment as bench/fusion/run.sh (GPCR, PAIRS, SUITES, COMBOS, PY, GPCR_SHARED), plus
# MODELS (the trained weights, default ../shared/models) and ALIKE_SIZE (default t).
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
repo="$(cd "$here/../.." && pwd)"
out="${1:-/tmp/gpcr-fusion-learned}"
gpcr="${GPCR:-${CARGO_TARGET_DIR:-$repo/target}/release/gpcr}"
pairs="${PAIRS:-/tmp/pairs}"
suites="${SUITES:-50 100 200}"
py="${PY:-/tmp/o3d/bin/python}"
shared="${GPCR_SHARED:-$repo/../shared}"
models="${MODELS:-$shared/models}"
w="--alike $models/alike --alike-size ${ALIKE_SIZE:-t} --xfeat $models/xfeat/xfeat_2048_640x360.onnx"
mkdir -p "$out"
[ -x "$gpcr" ] || { echo "no gpcr binary at $gpcr (cargo build --release)" >&2; exit 2; }

combos=(
  "geometry|--image-source none"
  "color+noisy-and (default)|--image-features color --fusion noisy-and"
  "alike+noisy-and|--image-features alike --fusion noisy-and $w"
  "alike+concat(w=0.5)|--image-features alike --fusion concat $w"
  "xfeat+noisy-and|--image-features xfeat --fusion noisy-and $w"
  "xfeat+concat(w=0.5)|--image-features xfeat --fusion concat $w"
  "color+alike+noisy-and|--image-features color,alike --fusion noisy-and $w"
)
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
