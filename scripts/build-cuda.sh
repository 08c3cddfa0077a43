#!/usr/bin/env bash
# Compiles and links `navheads` and `navheads-bench` with `--features cuda` on a machine with no GPU
# and no CUDA install: the toolkit comes from PyPI's NVIDIA packages, nothing runs.
#
#   scripts/build-cuda.sh            # release build into target-cuda/ (its own target dir)
#
# - nvcc, the CUDA headers (incl. CCCL's nv/target) and the libraries cudarc links against
#   (cublas, cublasLt, curand, nvrtc) come from `nvidia-cuda-nvcc`, `nvidia-cuda-runtime`,
#   `nvidia-cuda-cccl`, `nvidia-cublas`, `nvidia-curand`, `nvidia-cuda-nvrtc` in a venv under
#   target-cuda/; the wheels ship versioned .so files, so the linker gets unversioned links to them.
# - The driver's libcuda is not on PyPI (it comes with the GPU driver): the link uses a stub with
#   every `cu*` symbol cudarc binds and the SONAME libcuda.so.1, so at run time the real driver's
#   library is the one loaded.
# - cudarc 0.19.10 knows CUDA up to 13.4, so CUDARC_CUDA_VERSION pins 13.4 (the API the bindings
#   use); candle's kernels are compiled for CUDA_COMPUTE_CAP (default 90, the H100/H200).
#
# It takes long: 19 min 41 s here for the release build from an empty target dir (candle's .cu
# kernels through nvcc, the whole dependency tree a second time, ~1 GB of wheels), with other builds
# sharing the 2 cores. That does not fit the few minutes CI can spare per run beside the tests, so
# scripts/test.sh does not call it. Its result: both binaries link, NEEDED libcuda.so.1,
# libcublas.so.13, libcurand.so.10, libcudart.so.13, and run on the CPU (`--device cpu`).
set -euo pipefail
cd "$(dirname "$0")/.."

ROOT="$PWD/target-cuda"
VENV="$ROOT/venv"
TOOLKIT="$ROOT/toolkit"
export CUDA_COMPUTE_CAP="${CUDA_COMPUTE_CAP:-90}"
export CUDARC_CUDA_VERSION="${CUDARC_CUDA_VERSION:-13040}"

if [ ! -x "$VENV/bin/python" ]; then
    python3 -m venv "$VENV"
fi
"$VENV/bin/pip" install --quiet --disable-pip-version-check \
    "nvidia-cuda-nvcc==13.*" "nvidia-cuda-runtime==13.*" "nvidia-cuda-cccl==13.*" \
    "nvidia-cublas==13.*" "nvidia-curand==10.*" "nvidia-cuda-nvrtc==13.*"
NV="$("$VENV/bin/python" -c 'import nvidia, os; print(os.path.join(list(nvidia.__path__)[0], "cu13"))')"

# A toolkit-shaped folder: bin/nvcc, include/, lib64/ with unversioned names and the driver stub.
rm -rf "$TOOLKIT"
mkdir -p "$TOOLKIT/lib64"
ln -s "$NV/bin" "$TOOLKIT/bin"
ln -s "$NV/include" "$TOOLKIT/include"
for lib in cublas cublasLt curand nvrtc cudart; do
    so="$(ls "$NV/lib/lib$lib.so."* | sort | head -n 1)"
    ln -s "$so" "$TOOLKIT/lib64/lib$lib.so"
done
cargo fetch --locked --quiet
CUDARC="$(cargo metadata --format-version 1 --locked --quiet --features navheads-model/cuda | "$VENV/bin/python" -c '
import json, os, sys
pkgs = json.load(sys.stdin)["packages"]
print(next(os.path.dirname(p["manifest_path"]) for p in pkgs if p["name"] == "cudarc"))')"
grep -ohE '^\s+fn cu[A-Za-z0-9_]+\(' "$CUDARC/src/driver/sys/mod.rs" \
    | sed -E 's/^\s+fn (cu[A-Za-z0-9_]+)\(/void \1(void) {}/' | sort -u > "$TOOLKIT/libcuda_stub.c"
cc -shared -fPIC -Wl,-soname,libcuda.so.1 -o "$TOOLKIT/lib64/libcuda.so" "$TOOLKIT/libcuda_stub.c"

export CUDA_ROOT="$TOOLKIT" CUDA_PATH="$TOOLKIT"
export PATH="$TOOLKIT/bin:$PATH"
export CARGO_TARGET_DIR="$ROOT"
nvcc --version | tail -n 2
cargo build --release --locked -p navheads-server -p navheads-bench --features navheads-server/cuda,navheads-bench/cuda
for bin in navheads navheads-bench; do
    echo "$ROOT/release/$bin:"
    # What the binary will ask the dynamic loader for on a GPU machine.
    readelf -d "$ROOT/release/$bin" | grep NEEDED | grep -E 'cuda|cublas|curand|nvrtc' || true
done
