#!/usr/bin/env bash
# The accelerator checks of issue 21 in one run, everything into one JSON file:
#   1. parity on the device: the tiny generator, ALIKE, XFeat and DINOv2 against the committed
#      CPU/PyTorch fixtures in f32, f16, bf16 (`gpcr bench parity`); then ALIKE-T, XFeat and a
#      random DINOv2 ViT-S/14 timed against PyTorch / onnxruntime on the same device
#      (`gpcr bench features`);
#   2. one guided step of SD 1.5-shaped UNet + ControlNet (random weights) on a 1024x512 canvas
#      in f16, against diffusers on the same GPU (`gpcr bench generation`);
#   3. batched coupled generation, 20 DDIM steps, batches 1, 2, 4, 8, against diffusers'
#      pipeline with the same batches (`gpcr bench pipeline`);
#   3b. one fine-tuning step of that ControlNet (batch 1, 1024x512, bf16 mixed precision)
#      against diffusers' step under autocast (`gpcr bench finetune`);
#   4. `gpcr serve` on the device with the SD 1.5-shaped generator, 16 pairs posted as one
#      batch (bench/gpu/serve_batch.py): jobs per second and `gpcr_batch_size`.
# A step that fails or runs past its time is recorded with its output's tail; the others run.
#
# On a borrowed GPU machine (no Rust, no network): run bench/gpu/prepare.sh here first (the
# cuda build, stripped and xz'd, the trained weights and the wheels the machine lacks, all in
# .gpu/), then there:   bench/gpu/run.sh --out "$OUT/gpu.json"      (carry .gpu)
# Here, the same steps on the CPU with the tiny models (under a minute):
#                       bench/gpu/run.sh --dry-run [--out FILE]
set -uo pipefail
root=$(cd "$(dirname "$0")/../.." && pwd)
cd "$root"
dry=0
out=""
while [ $# -gt 0 ]; do
  case "$1" in
    --dry-run) dry=1 ;;
    --out) out="$2"; shift ;;
    *) echo "usage: bench/gpu/run.sh [--dry-run] [--out FILE]" >&2; exit 2 ;;
  esac
  shift
done
work=$(mktemp -d /tmp/gpcr-gpu.XXXXXX)
out=${out:-$work/gpu.json}
mkdir -p "$work/steps"

# --- the binary, its libraries, Python -------------------------------------------------------
gpcr=${GPCR_BIN:-}
if [ -z "$gpcr" ]; then
  if [ -f .gpu/gpcr.xz ] && [ "$dry" = 0 ]; then
    xz -dc .gpu/gpcr.xz > "$work/gpcr" && chmod +x "$work/gpcr" && gpcr="$work/gpcr"
  else
    gpcr="$root/target/release/gpcr"
  fi
fi
python=${PYTHON:-python3}
if [ -d .gpu/wheels ] && ! "$python" -c "import diffusers" 2>/dev/null; then
  "$python" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade \
    --target "$work/site" .gpu/wheels/*.whl && export PYTHONPATH="$work/site${PYTHONPATH:+:$PYTHONPATH}"
fi
# The CUDA libraries gpcr links (cuBLAS, cuRAND, the runtime) from PyTorch's nvidia wheels, and
# the driver's folder where the image keeps it.
if [ "$dry" = 0 ]; then
  libs=$("$python" - <<'EOF' 2>/dev/null
import glob, os, nvidia
base = os.path.dirname(list(nvidia.__path__)[0])
print(":".join(sorted({os.path.dirname(p) for p in glob.glob(base + "/nvidia/**/lib*.so*", recursive=True)})))
EOF
)
  export LD_LIBRARY_PATH="${libs}${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
  [ -d /usr/local/nvidia/lib64 ] && export LD_LIBRARY_PATH="$LD_LIBRARY_PATH:/usr/local/nvidia/lib64"
fi
models=${GPCR_GPU_MODELS:-}
[ -z "$models" ] && { [ -d .gpu/models ] && models="$root/.gpu/models" || models="$root/../shared/models"; }
export GPCR_REQUIRE_CUDA=$((1 - dry))
# The PyTorch sides need torch, diffusers, transformers and onnxruntime; without them (a CI
# machine's dry run) gpcr's sides run alone and the JSON says so.
py_ref=()
if "$python" -c "import torch, diffusers, transformers, onnxruntime" 2>/dev/null; then
  py_ref=(--python "$python")
else
  echo "note: $python lacks torch/diffusers/transformers/onnxruntime: gpcr's sides only" >&2
fi

if [ "$dry" = 1 ]; then
  device=cpu; half=f16; all_dtypes=f32,f16; view=64; steps=4; batches=1,2; pairs=4; tiny=1; rep=1
else
  device=cuda; half=f16; all_dtypes=f32,f16,bf16; view=512; steps=20; batches=1,2,4,8; pairs=16; tiny=0; rep=5
fi
threads=$(nproc)

# step NAME SECONDS COMMAND...: stdout's last line (JSON) to steps/NAME.json, or an error record.
step() {
  local name=$1 limit=$2; shift 2
  echo "== $name (at most ${limit} s): $*" >&2
  local t0=$SECONDS
  timeout "$limit" "$@" > "$work/steps/$name.out" 2> "$work/steps/$name.err"
  local rc=$?
  echo "   rc $rc in $((SECONDS - t0)) s" >&2
  "$python" - "$work/steps/$name" "$rc" "$((SECONDS - t0))" <<'EOF'
import json, sys
base, rc, secs = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
lines = [l for l in open(base + ".out").read().splitlines() if l.strip()]
rec = {"rc": rc, "seconds": secs}
try:
    rec["result"] = json.loads(lines[-1])
except (IndexError, ValueError):
    rec["result"] = None
if rc != 0 or rec["result"] is None:
    rec["error"] = ("timed out; " if rc == 124 else "") + open(base + ".err").read()[-3000:]
json.dump(rec, open(base + ".json", "w"))
EOF
}

"$gpcr" --version > "$work/version.txt" 2>&1 || true
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader > "$work/gpu.txt" 2>/dev/null || echo "no nvidia-smi" > "$work/gpu.txt"

# 1. parity, then the feature nets' time
step parity 60 "$gpcr" bench parity --json --device "$device" --dtype "$all_dtypes" --models "$models"
dino="$work/dinov2-s14"
[ ${#py_ref[@]} -gt 0 ] && "$python" tools/parity/dinov2_reference.py save "$dino" > /dev/null 2>&1 || rm -rf "$dino"
feat_args=(--alike "$models/alike" --alike-sizes t --xfeat "$models/xfeat/xfeat_2048_640x360.onnx")
[ -d "$dino" ] && feat_args+=(--dinov2 "$dino")
step features 60 "$gpcr" bench features --json --device "$device" --dtype f32 --threads "$threads" \
  --repeat "$rep" "${py_ref[@]}" "${feat_args[@]}"

# 2. one guided step at 1024x512 in f16 (random SD 1.5 shapes); the dry run: the tiny model
if [ "$tiny" = 1 ]; then gen_model=(--tiny); else gen_model=(--random-weights); fi
step guided_step 90 "$gpcr" bench generation --json --view "$view" "${gen_model[@]}" --device "$device" \
  --dtype "$( [ "$dry" = 1 ] && echo f32 || echo "$half")" --repeat 3 --vae "${py_ref[@]}"

# 3. batched pipeline: SD 1.5-shaped random folders (the dry run: tiny ones)
m="$work/models"
if [ "$tiny" = 1 ]; then "$gpcr" models init-tiny "$m" > /dev/null; else "$gpcr" models init-random "$m" --shapes sd15 --dtype f16 > /dev/null; fi
pipe_dtype=$( [ "$dry" = 1 ] && echo f32 || echo "$half")
step pipeline 140 "$gpcr" bench pipeline --json --sd "$m/sd" --controlnet "$m/controlnet" --view "$view" \
  --steps "$steps" --batch "$batches" --device "$device" --dtype "$pipe_dtype" "${py_ref[@]}"

# 3b. one fine-tuning step of the SD 1.5-shaped ControlNet at 1024x512 in bf16 (mixed precision:
#     f32 master weights), against diffusers' step under autocast (issue 22)
step finetune 75 "$gpcr" bench finetune --json --sd "$m/sd" --controlnet "$m/controlnet" --view "$view" \
  --repeat 1 --device "$device" --dtype "$( [ "$dry" = 1 ] && echo f32 || echo bf16)" "${py_ref[@]}"

# 4. the server on the device, 16 pairs as one batch
for i in $(seq 0 $((pairs - 1))); do "$gpcr" sample "$work/pairs/p$i" --seed $((i + 1)) > /dev/null 2>&1; done
port=${GPCR_GPU_PORT:-18090}
GPCR_MODELS__SD="$m/sd" GPCR_MODELS__CONTROLNET="$m/controlnet" GPCR_MODELS__DEVICE="$device" \
GPCR_MODELS__DTYPE="$pipe_dtype" GPCR_GENERATION__WIDTH="$view" GPCR_GENERATION__HEIGHT="$view" \
GPCR_GENERATION__STEPS="$steps" GPCR_QUEUE__BATCH_MAX_PAIRS=8 GPCR_QUEUE__BATCH_WINDOW_MS=200 \
  "$gpcr" serve --bind "127.0.0.1:$port" > "$work/serve.log" 2>&1 &
serve=$!
step server 80 "$python" bench/gpu/serve_batch.py --server "http://127.0.0.1:$port" --pid "$serve" \
  --pairs $(for i in $(seq 0 $((pairs - 1))); do echo "$work/pairs/p$i"; done)
kill "$serve" 2>/dev/null; wait "$serve" 2>/dev/null
tail -c 3000 "$work/serve.log" > "$work/steps/serve.log"

"$python" - "$work" "$out" "$dry" "$([ ${#py_ref[@]} -gt 0 ] && echo 1 || echo 0)" <<'EOF'
import json, os, sys
work, out, dry = sys.argv[1], sys.argv[2], sys.argv[3] == "1"
doc = {"dry_run": dry, "references": sys.argv[4] == "1", "gpu": open(f"{work}/gpu.txt").read().strip(),
       "gpcr": open(f"{work}/version.txt").read().strip(), "load_average": os.getloadavg(), "steps": {}}
for name in ["parity", "features", "guided_step", "pipeline", "finetune", "server"]:
    p = f"{work}/steps/{name}.json"
    doc["steps"][name] = json.load(open(p)) if os.path.exists(p) else {"error": "did not run"}
doc["serve_log_tail"] = open(f"{work}/steps/serve.log").read()
json.dump(doc, open(out, "w"), indent=1)
failed = [n for n, s in doc["steps"].items() if s.get("error")]
print(f"wrote {out}; steps failed: {failed or 'none'}")
EOF
