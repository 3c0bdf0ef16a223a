#!/usr/bin/env bash
# Make .gpu/ for bench/gpu/run.sh on a borrowed GPU machine (which has no Rust toolchain and no
# network): the `--features cuda` release build (tools/cuda/build.sh), stripped and xz'd; the
# trained ALIKE/XFeat weights (../shared/models does not travel); and the Python wheels that
# machine lacks (diffusers and importlib_metadata; its PyTorch, transformers, onnxruntime and
# the rest are there). Checks that the tree that travels stays under the 64 MiB limit.
#
#   bench/gpu/prepare.sh        then carry .gpu and run bench/gpu/run.sh --out "$OUT/gpu.json"
set -euo pipefail
cd "$(dirname "$0")/../.."
models=${GPCR_TEST_MODELS:-../shared/models}
mkdir -p .gpu/wheels .gpu/models
tools/cuda/build.sh --release
bin="${GPCR_CUDA_TARGET:-${GPCR_CUDA_CACHE:-$HOME/.cache/gpcr-cuda-13.0}/target}/release/gpcr"
strip -o .gpu/gpcr "$bin"
xz -T0 -6 -f .gpu/gpcr
cp -r "$models/alike" "$models/xfeat" .gpu/models/
# The GPU machine runs Python 3.12 (KINDS.md); pure-Python wheels, pinned.
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  -d .gpu/wheels diffusers==0.43.0 importlib_metadata==8.7.0
size=$(( $(git ls-files -z | xargs -0 du -cb 2>/dev/null | tail -1 | cut -f1) + $(du -sb .gpu | cut -f1) ))
echo "prepared .gpu/: $(du -sh .gpu | cut -f1); tree + .gpu = $((size >> 20)) MiB (limit 64)"
[ "$size" -lt $((64 << 20)) ] || { echo "over the 64 MiB that travels" >&2; exit 1; }
