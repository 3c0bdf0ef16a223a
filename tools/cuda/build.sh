#!/usr/bin/env bash
# Build `gpcr --features cuda` on a machine without a CUDA toolkit or a GPU (this project's CI,
# a laptop): the toolkit comes from NVIDIA's PyPI wheels, pinned to ONE CUDA release (13.0 U2,
# what driver 580 runs: PTX from a newer nvcc is refused by an older driver, and mixed releases
# make PTX the wheels' own ptxas refuses), installed once into a cache folder. candle links the
# CUDA libraries dynamically and needs libcuda.so at link time: the driver is not installed here,
# so a stub libcuda.so (as the toolkit's lib64/stubs has one; the wheels do not) is generated
# from the driver symbols cudarc declares. The binary then loads the real libcuda.so.1 and the
# libraries below from the machine it runs on.
#
#   tools/cuda/build.sh [cargo build args...]     e.g. tools/cuda/build.sh --release
#   GPCR_CUDA_CACHE   toolchain cache (default ~/.cache/gpcr-cuda-13.0)
#   GPCR_CUDA_TARGET  cargo target folder (default: in the cache, shared by every clone on this
#                     machine, so CI's fresh clones rebuild only the workspace's own crates, not
#                     candle's kernels: ~20 min cold on 2 cores, most of it nvcc)
#   CUDA_COMPUTE_CAP  GPU architecture of the kernels (default 90: H100/H200)
#   GPCR_CUDA_ONLY_TOOLCHAIN=1  install the toolchain and print its environment, build nothing
set -euo pipefail
cd "$(dirname "$0")/../.."

cache="${GPCR_CUDA_CACHE:-${HOME:-/root}/.cache/gpcr-cuda-13.0}"
wheels=(
    nvidia-cuda-nvcc==13.0.88 nvidia-nvvm==13.0.88 nvidia-cuda-crt==13.0.88
    nvidia-cuda-runtime==13.0.96 nvidia-cuda-cccl==13.0.85 nvidia-cuda-nvrtc==13.0.88
    nvidia-cublas==13.0.2.14 nvidia-curand==10.4.0.35
)
stamp="$cache/installed-$(printf '%s\n' "${wheels[@]}" | sha256sum | cut -c1-16)"
root="$cache/nvidia/cu13"

if [ ! -e "$stamp" ]; then
    echo "tools/cuda/build.sh: installing the CUDA 13.0 wheels into $cache" >&2
    rm -rf "$cache"
    mkdir -p "$cache"
    python3 -m pip install --quiet --disable-pip-version-check --no-deps --target "$cache" "${wheels[@]}"
    # The linker's names (-lcublas ...) beside the wheels' versioned sonames.
    for lib in "$root"/lib/lib*.so.*; do
        name="$(basename "$lib")"
        ln -sf "$name" "$root/lib/${name%%.so.*}.so"
    done
    # The driver stub: every cu* function cudarc's driver bindings declare, doing nothing
    # (never run: the real driver's libcuda.so.1 is loaded at run time).
    cudarc="$(cargo metadata --format-version 1 --locked --features cuda 2>/dev/null |
        python3 -c 'import json,sys; print(next(p["manifest_path"] for p in json.load(sys.stdin)["packages"] if p["name"] == "cudarc"))')"
    mkdir -p "$root/lib/stubs"
    grep -oE '^\s+fn cu[A-Za-z0-9_]+\(' "$(dirname "$cudarc")/src/driver/sys/mod.rs" |
        sed -E 's/^\s+fn (cu[A-Za-z0-9_]+)\(/void \1(void) {}/' | sort -u >"$root/lib/stubs/libcuda.c"
    cc -shared -fPIC -o "$root/lib/stubs/libcuda.so" -Wl,-soname,libcuda.so.1 "$root/lib/stubs/libcuda.c"
    touch "$stamp"
fi

export CUDA_ROOT="$root" CUDA_HOME="$root" CUDA_PATH="$root"
export PATH="$root/bin:$PATH"
export CUDA_COMPUTE_CAP="${CUDA_COMPUTE_CAP:-90}"
# candle-kernels' build includes <cuda_fp16.h> and friends: the headers of every wheel.
export NVCC_PREPEND_FLAGS="${NVCC_PREPEND_FLAGS:-} -I$root/include"
export LIBRARY_PATH="$root/lib:$root/lib/stubs${LIBRARY_PATH:+:$LIBRARY_PATH}"
if [ "${GPCR_CUDA_ONLY_TOOLCHAIN:-0}" = 1 ]; then
    echo "export CUDA_ROOT=$root CUDA_HOME=$root CUDA_PATH=$root PATH=$root/bin:\$PATH CUDA_COMPUTE_CAP=$CUDA_COMPUTE_CAP LIBRARY_PATH=$LIBRARY_PATH"
    exit 0
fi
nvcc --version | tail -1 >&2
exec cargo build --locked --features cuda -p gpcr --target-dir "${GPCR_CUDA_TARGET:-$cache/target}" "$@"
