#!/usr/bin/env bash
# The GPU figures of BENCHMARKS.md in one short run (meant to fit in 8
# minutes on a 16-core GPU machine with the crates already fetched; not yet
# timed on one): build with libtorch's CUDA backend, then `bench model` and
# `bench train` on `tch-cuda:0`, and burn's own `cuda` backend where it
# builds. Prints one JSON object per line on
# stdout (`{"check": ..., "device": ..., "result": {...}}`); progress and
# errors go to stderr. Nothing in the project depends on it.
#
#   scripts/gpu-check.sh                       # libtorch from the Python on PATH (torch==2.9.0)
#   LIBTORCH=DIR scripts/gpu-check.sh          # or a libtorch 2.9.0 directory (model/README.md)
#   GPU_CHECK_CUDA=1 scripts/gpu-check.sh      # also try burn's `cuda` backend (its first build
#                                              # downloads LLVM: needs internet once)
#
# Exit status: 0 when every check that ran succeeded; 2 when there is no
# GPU or no libtorch (nothing ran); 1 when a check failed.
set -uo pipefail
cd "$(dirname "$0")/.."

say() { echo "gpu-check: $*" >&2; }

if ! command -v nvidia-smi > /dev/null || ! nvidia-smi -L > /dev/null 2>&1; then
    say "no NVIDIA GPU visible (nvidia-smi -L failed): nothing to check"
    exit 2
fi
gpu=$(nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | head -1)
say "GPU: $gpu"

# libtorch: an explicit directory, or the torch wheel of the Python on PATH.
if [ -n "${LIBTORCH:-}" ]; then
    libdir="$LIBTORCH/lib"
else
    torch_dir=$(python3 -c 'import torch, os; print(os.path.dirname(torch.__file__))' 2> /dev/null) || {
        say "no libtorch: set LIBTORCH=DIR or put a Python with torch==2.9.0 first on PATH"
        exit 2
    }
    version=$(python3 -c 'import torch; print(torch.__version__)')
    case "$version" in
        2.9.0*) ;;
        *) say "torch $version found; burn-tch 0.22.1 needs 2.9.0 exactly"; exit 2 ;;
    esac
    export LIBTORCH_USE_PYTORCH=1
    libdir="$torch_dir/lib"
fi
export LD_LIBRARY_PATH="$libdir${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"

target=${CARGO_TARGET_DIR:-target}/gpu-check
status=0

# One check: a name, then the command; its stdout must be one JSON object.
check() {
    local name=$1
    shift
    say "$name: $*"
    local out
    if out=$("$@" 2> "$target/$name.log"); then
        printf '{"check": "%s", "device": "%s", "result": %s}\n' "$name" "$gpu" "$out"
    else
        say "$name failed (log: $target/$name.log)"
        status=1
    fi
}

mkdir -p "$target"
say "building with --features tch"
if ! CARGO_TARGET_DIR="$target/tch" cargo build --release --bin navthinker --features tch \
    > "$target/build-tch.log" 2>&1; then
    say "the tch build failed (log: $target/build-tch.log)"
    exit 1
fi
nt="$target/tch/release/navthinker"
C="--config configs/test-2core.toml --config configs/bench-fast-warmup.toml"
check tch-cuda-model "$nt" bench model --backend tch-cuda:0 --json
# shellcheck disable=SC2086
check tch-cuda-train "$nt" $C bench train --backend tch-cuda:0 --updates 5 --json
# The same step on this machine's CPU cores, for the ratio.
# shellcheck disable=SC2086
check flex-train "$nt" $C bench train --backend flex --updates 5 --json

if [ -n "${GPU_CHECK_CUDA:-}" ]; then
    say "building with --features cuda (burn's CubeCL backend)"
    if CARGO_TARGET_DIR="$target/cuda" cargo build --release --bin navthinker --features cuda \
        > "$target/build-cuda.log" 2>&1; then
        nc="$target/cuda/release/navthinker"
        check cuda-model "$nc" bench model --backend cuda:0 --json
        # shellcheck disable=SC2086
        check cuda-train "$nc" $C bench train --backend cuda:0 --updates 5 --json
    else
        say "burn's cuda backend does not build here (log: $target/build-cuda.log)"
        status=1
    fi
fi
exit $status
