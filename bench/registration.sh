#!/usr/bin/env bash
# One command: run gpcr and both peers (Open3D, KISS-Matcher) on the shared 7-Scenes suites, score
# everything with the shared score.py and print a side-by-side table per suite.
#
#   bench/registration.sh [--suites 50,100,200] [--methods gpcr,gpcr-color,open3d,kiss] [--forms all]
#                         [--gpcr-args "..."] [--out DIR]
#
# Suites: a number N = 7-Scenes frame pairs N frames apart (stride 25); fN = the same from frame 10
# on (held-out frames, `rgbd_pairs.py --first 10`); 3dm / 3dlm = the 3DMatch / 3DLoMatch
# benchmark's fused-fragment pairs of the redkitchen test scene (`fragment_pairs.py`, no camera);
# lidar = the shared LiDAR scan pair (one pair; its transform is a reference, not ground truth).
# Methods: gpcr = geometry only (--image-source none); gpcr-color = gpcr with the pairs' colour
# images fused (its default, --image-source auto); open3d, kiss = the peers.
# Forms (--forms png,ply,ply-normals,world,pcd,xyz,thin4,rgb or all): each suite also in every
# form a user sends the same frames in (bench/forms.py, into <suite>-forms/<form>/); the world
# form's results are scored in the cameras' frames (bench/unmove.py) and every gpcr run gets
# success precision / recall (bench/success.py). The peers read source.ply's points only (they
# estimate their own normals and use no colour): on the png, pcd, xyz, ply-normals and rgb forms
# (the ply form's points in other files or with more fields) the table shows their ply-form run.
#
# Environment:
#   GPCR_SHARED      shared folder (default: <repo>/../shared); its bench/ and data/ are read-only
#   GPCR_BENCH_VENV  python venv with open3d/kiss-matcher/small_gicp (default /tmp/o3d; made if missing)
#   GPCR_PAIRS       where the suites live (default /tmp/pairs; built if missing)
#   GPCR_CRATE       the gpcr crate to build (default: <repo>)
#   GPCR_BIN         an already built gpcr binary to measure instead (skips the build)
#   OMP_NUM_THREADS  threads for the peers (default 2)
#
# Outputs in DIR: <method>-<gap>.jsonl (results), .log (stderr), .time (GNU time -v),
# .score.json / .score.txt (score.py), summary.md, summary.json.
# Timings are wall times per pair as the methods report them; compare ratios within one run only.
set -euo pipefail

REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
SHARED="${GPCR_SHARED:-$REPO/../shared}"
BENCH="$SHARED/bench"
DATA="$SHARED/data/7scenes-redkitchen"
VENV="${GPCR_BENCH_VENV:-/tmp/o3d}"
PAIRS="${GPCR_PAIRS:-/tmp/pairs}"
CRATE="${GPCR_CRATE:-$REPO}"
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-2}"

SUITES="50,100,200"
METHODS="gpcr,gpcr-color,open3d,kiss"
GPCR_ARGS=""
FORMS=""
OUT=""

die() { echo "registration.sh: $*" >&2; exit 1; }
usage() { sed -n '2,23p' "${BASH_SOURCE[0]}" | sed 's/^# \{0,1\}//'; }

while [ $# -gt 0 ]; do
  case "$1" in
    --suites) SUITES="${2:?--suites needs a value}"; shift 2 ;;
    --suites=*) SUITES="${1#*=}"; shift ;;
    --methods) METHODS="${2:?--methods needs a value}"; shift 2 ;;
    --methods=*) METHODS="${1#*=}"; shift ;;
    --forms) FORMS="${2:?--forms needs a value}"; shift 2 ;;
    --forms=*) FORMS="${1#*=}"; shift ;;
    --gpcr-args) GPCR_ARGS="${2-}"; shift 2 ;;
    --gpcr-args=*) GPCR_ARGS="${1#*=}"; shift ;;
    --out) OUT="${2:?--out needs a value}"; shift 2 ;;
    --out=*) OUT="${1#*=}"; shift ;;
    -h|--help) usage; exit 0 ;;
    *) usage >&2; die "unknown argument: $1" ;;
  esac
done
OUT="${OUT:-/tmp/gpcr-bench/$(date +%Y%m%d-%H%M%S)}"

IFS=, read -r -a SUITE_LIST <<< "$SUITES"
IFS=, read -r -a METHOD_LIST <<< "$METHODS"
[ ${#SUITE_LIST[@]} -gt 0 ] || die "no suites given"
[ ${#METHOD_LIST[@]} -gt 0 ] || die "no methods given"
for g in "${SUITE_LIST[@]}"; do
  [[ "$g" =~ ^f?[0-9]+$ || "$g" = 3dm || "$g" = 3dlm || "$g" = lidar ]] \
    || die "suite must be N, fN, 3dm, 3dlm or lidar, got '$g'"
done
# The folder a suite lives in.
suite_dir() {
  case "$1" in
    3dm) echo "$PAIRS/3dm-frag" ;;
    3dlm) echo "$PAIRS/3dlm-frag" ;;
    lidar) echo "$PAIRS/lidar" ;;
    f*) echo "$PAIRS/7s-first10-gap${1#f}" ;;
    *) echo "$PAIRS/7s-gap$1" ;;
  esac
}
for m in "${METHOD_LIST[@]}"; do
  case "$m" in gpcr|gpcr-color|open3d|kiss) ;; *) die "unknown method '$m' (gpcr, gpcr-color, open3d, kiss)" ;; esac
done
ALL_FORMS="png,ply,ply-normals,world,pcd,xyz,thin4,rgb"
[ "$FORMS" = all ] && FORMS="$ALL_FORMS"
FORM_LIST=()
if [ -n "$FORMS" ]; then
  IFS=, read -r -a FORM_LIST <<< "$FORMS"
  for f in "${FORM_LIST[@]}"; do
    [[ ",$ALL_FORMS," = *",$f,"* ]] || die "unknown form '$f' (one of $ALL_FORMS, or all)"
  done
fi
has_method() { local m; for m in "${METHOD_LIST[@]}"; do [ "$m" = "$1" ] && return 0; done; return 1; }

[ -f "$BENCH/score.py" ] || die "shared bench kit not found at $BENCH (set GPCR_SHARED)"
mkdir -p "$OUT"
OUT="$(cd "$OUT" && pwd)"
echo "== output: $OUT" >&2

# ---------------------------------------------------------------- tools
apt_install() {
  command -v apt-get >/dev/null || die "need to install $* but apt-get is not available"
  echo "== apt-get install $*" >&2
  if [ "$(id -u)" = 0 ]; then SUDO=""; else SUDO="sudo"; fi
  $SUDO apt-get update -qq >&2 && $SUDO apt-get install -y -qq "$@" >&2
}

TIME=/usr/bin/time
if [ ! -x "$TIME" ]; then apt_install time || true; fi
[ -x "$TIME" ] || { echo "== /usr/bin/time unavailable: no peak-memory column" >&2; TIME=""; }

# ---------------------------------------------------------------- (a) python venv
PY="$VENV/bin/python"
py_ok() { "$PY" -c 'import numpy, scipy, PIL, open3d, kiss_matcher, small_gicp' >/dev/null 2>&1; }
if ! { [ -x "$PY" ] && py_ok; }; then
  if [ ! -x "$PY" ]; then
    echo "== making venv $VENV" >&2
    python3 -m venv "$VENV" >&2 || { apt_install python3-venv && python3 -m venv "$VENV" >&2; } \
      || die "cannot create venv $VENV"
  fi
  "$VENV/bin/pip" install -q numpy pillow scipy open3d-cpu==0.20.0 kiss-matcher==1.0.2 small_gicp==1.0.1 >&2 \
    || die "pip install into $VENV failed"
  if ! "$PY" -c 'import open3d' >/dev/null 2>&1; then
    apt_install libusb-1.0-0 || die "open3d import fails and libusb-1.0-0 could not be installed"
  fi
  py_ok || { "$PY" -c 'import numpy, scipy, PIL, open3d, kiss_matcher, small_gicp' >&2 || true; die "venv $VENV still cannot import the peers' packages"; }
fi

# ---------------------------------------------------------------- (b) suites
FRAGMENT_BENCH="$SHARED/data/3dmatch-fragment-pairs/benchmark"
for g in "${SUITE_LIST[@]}"; do
  d="$(suite_dir "$g")"
  if [ -f "$d/pairs.tsv" ] && [ "$(tail -n +2 "$d/pairs.tsv" | wc -l)" -gt 0 ] \
     && [ -f "$d/$(tail -n 1 "$d/pairs.tsv" | cut -f1)/target.ply" ]; then
    continue
  fi
  [ -d "$DATA/frames" ] || die "data not found at $DATA"
  echo "== building suite $g into $d" >&2
  case "$g" in
    lidar)
      src="$SHARED/data/lidar-small_gicp"
      mkdir -p "$d/000"
      cp "$src/source.ply" "$src/target.ply" "$d/000/"
      cp "$src/T_target_source.txt" "$d/000/gt.txt"
      printf 'id\tsource_frame\ttarget_frame\trot_deg\ttrans_m\n000\t0\t1\t0.72\t0.504\n' > "$d/pairs.tsv" ;;
    3dm|3dlm)
      name=3DMatch; [ "$g" = 3dlm ] && name=3DLoMatch
      # The fragments are the same for both suites: reuse the other suite's if it has them.
      for other in "$PAIRS/3dm-frag" "$PAIRS/3dlm-frag"; do
        if [ -d "$other/fragments" ] && [ ! -d "$d/fragments" ]; then mkdir -p "$d" && cp -r "$other/fragments" "$d/"; fi
      done
      "$PY" "$BENCH/fragment_pairs.py" --data "$DATA" --bench "$FRAGMENT_BENCH/$name/7-scenes-redkitchen" --out "$d" >&2 \
        || die "fragment_pairs.py failed for $g" ;;
    f*)
      "$PY" "$BENCH/rgbd_pairs.py" --data "$DATA" --gap "${g#f}" --stride 25 --first 10 --out "$d" >&2 \
        || die "rgbd_pairs.py failed for $g" ;;
    *)
      "$PY" "$BENCH/rgbd_pairs.py" --data "$DATA" --gap "$g" --stride 25 --out "$d" >&2 \
        || die "rgbd_pairs.py failed for gap $g" ;;
  esac
done

# ---------------------------------------------------------------- (b2) forms
# A case is a suite, or a suite in one form: "100" or "100:world".
CASES=()
for g in "${SUITE_LIST[@]}"; do
  if [ ${#FORM_LIST[@]} -eq 0 ]; then CASES+=("$g"); continue; fi
  d="$(suite_dir "$g")"
  for f in "${FORM_LIST[@]}"; do
    # a fragment suite has no depth PNG: forms.py skips that form, and so do we
    if [ "$f" = png ] && [ ! -f "$d/$(tail -n 1 "$d/pairs.tsv" | cut -f1)/source.depth.png" ]; then continue; fi
    if [ ! -f "$d-forms/$f/pairs.tsv" ]; then
      echo "== writing suite $g as $f into $d-forms/$f" >&2
      "$PY" "$REPO/bench/forms.py" "$d" "$d-forms" --forms "$f" >&2 || die "forms.py failed for $g as $f"
    fi
    CASES+=("$g:$f")
  done
done
case_dir() {  # the folder a case's pairs are in
  case "$1" in *:*) echo "$(suite_dir "${1%%:*}")-forms/${1#*:}" ;; *) suite_dir "$1" ;; esac
}
case_name() { echo "${1/:/-}"; }

# ---------------------------------------------------------------- (c) gpcr build
GPCR_BIN="${GPCR_BIN:-}"
if [ -n "$GPCR_BIN" ]; then
  [ -x "$GPCR_BIN" ] || die "GPCR_BIN=$GPCR_BIN is not an executable"
elif has_method gpcr || has_method gpcr-color; then
  [ -f "$CRATE/Cargo.toml" ] || die "gpcr: no Cargo.toml in $CRATE (set GPCR_CRATE), cannot build"
  command -v cargo >/dev/null || die "gpcr: cargo not found"
  echo "== cargo build --release in $CRATE" >&2
  if ! (cd "$CRATE" && cargo build --release) > "$OUT/gpcr-build.log" 2>&1; then
    tail -n 20 "$OUT/gpcr-build.log" >&2
    die "gpcr: cargo build --release failed (full log: $OUT/gpcr-build.log)"
  fi
  TARGET_DIR="$(cd "$CRATE" && cargo metadata --no-deps --format-version 1 2>/dev/null \
    | "$PY" -c 'import json,sys; print(json.load(sys.stdin)["target_directory"])' 2>/dev/null || echo "$CRATE/target")"
  GPCR_BIN="$TARGET_DIR/release/gpcr"
  [ -x "$GPCR_BIN" ] || die "gpcr: build succeeded but $GPCR_BIN does not exist"
  # the interface is `gpcr eval PAIRS_DIR --out FILE.jsonl [args]`: its help must exist and name --out
  if ! help_txt="$("$GPCR_BIN" eval --help 2>&1)" || ! grep -q -- "--out" <<< "$help_txt"; then
    echo "$help_txt" | head -n 5 >&2
    die "gpcr: $GPCR_BIN has no 'eval' subcommand with --out yet (expected: gpcr eval PAIRS_DIR --out FILE.jsonl ...)"
  fi
fi

# ---------------------------------------------------------------- (d) run
timed() {  # timed NAME cmd...   (stderr -> NAME.log, GNU time -> NAME.time, exit code -> NAME.rc)
  local name="$1"; shift
  local rc=0
  if [ -n "$TIME" ]; then
    "$TIME" -v -o "$OUT/$name.time" "$@" 2> "$OUT/$name.log" || rc=$?
  else
    "$@" 2> "$OUT/$name.log" || rc=$?
  fi
  echo "$rc" > "$OUT/$name.rc"
  return 0
}

FAILED=0
for c in "${CASES[@]}"; do
  d="$(case_dir "$c")"
  g="$(case_name "$c")"
  form="${c#*:}"; [ "$form" = "$c" ] && form=""
  for m in "${METHOD_LIST[@]}"; do
    res="$OUT/$m-$g.jsonl"
    rm -f "$res" "$OUT/$m-$g".*.json "$OUT/$m-$g.score.txt"
    if [[ "$m" = open3d || "$m" = kiss ]] && [[ " png pcd xyz ply-normals rgb " = *" $form "* ]]; then
      echo "== $m on $c: the ply form's points (the peers read source.ply's points only), see that run" >&2
      continue
    fi
    echo "== $m on $c" >&2
    t0=$(date +%s)
    case "$m" in
      gpcr)
        # shellcheck disable=SC2086  # GPCR_ARGS is split on purpose
        timed "$m-$g" "$GPCR_BIN" eval "$d" --out "$res" --image-source none $GPCR_ARGS ;;
      gpcr-color)
        # shellcheck disable=SC2086
        timed "$m-$g" "$GPCR_BIN" eval "$d" --out "$res" --image-source auto $GPCR_ARGS ;;
      open3d)
        timed "$m-$g" "$PY" "$BENCH/peer_open3d.py" "$d" "$res" --voxel 0.05 --icp ;;
      kiss)
        timed "$m-$g" "$PY" "$BENCH/peer_kiss.py" "$d" "$res" --gicp ;;
    esac
    rc=$(cat "$OUT/$m-$g.rc")
    echo "   exit $rc, $(( $(date +%s) - t0 )) s wall" >&2
    if [ "$rc" != 0 ]; then
      FAILED=1
      tail -n 5 "$OUT/$m-$g.log" >&2 || true
    fi
    if [ -s "$res" ]; then
      scored="$res"; truth="$d"
      if [ "$form" = world ]; then
        # scored in the cameras' frames, against the suite the world form was made from
        scored="$OUT/$m-$g.camera.jsonl"; truth="$(suite_dir "${c%%:*}")"
        "$PY" "$REPO/bench/unmove.py" "$d" "$res" "$scored" || FAILED=1
      fi
      "$PY" "$BENCH/score.py" "$truth" "$scored" --json > "$OUT/$m-$g.score.json" || FAILED=1
      "$PY" "$BENCH/score.py" "$truth" "$scored" > "$OUT/$m-$g.score.txt" || true
      "$PY" "$REPO/bench/success.py" "$truth" "$scored" --json > "$OUT/$m-$g.success.json" || FAILED=1
    else
      echo "   no results from $m on $c" >&2
      FAILED=1
    fi
  done
done

# ---------------------------------------------------------------- (e) table
"$PY" "$REPO/bench/table.py" "$OUT" --suites "$SUITES" --methods "$METHODS" ${FORMS:+--forms "$FORMS"}
echo "== summary: $OUT/summary.md, $OUT/summary.json" >&2
exit "$FAILED"
