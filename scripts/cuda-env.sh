#!/usr/bin/env bash
# cuda-env.sh — a CUDA 13.0 toolkit from registry wheels, for building vo's opt-in `cuda` feature
# (issue 23). No system install and no driver are needed to build; the GPU machines run driver 580
# (CUDA 13.0), so nvcc is pinned to 13.0 (the driver JIT-compiles candle's embedded PTX and must not
# be older than the toolkit that wrote it).
#
# Use:   source scripts/cuda-env.sh            # installs once (≈1.5 GB), then exports the env
#        bash scripts/cuda-env.sh              # installs only
# Env:   VO_CUDA_ROOT      where it all lives (default: <repo>/.cuda, git-ignored)
#        CUDA_COMPUTE_CAP  GPU architecture for candle's kernels (default 90: H100 / H200)
#        VO_CUDA_CUDNN=1   also install cuDNN (for `--features cudnn`; ≈0.9 GB more)
# Exports: CUDA_HOME, PATH, CUDA_COMPUTE_CAP, LD_LIBRARY_PATH (run-time libraries, e.g. for the
# NVRTC-only tests that run without a GPU).
#
# Idempotent: each step checks what it would produce and is skipped when it is there.

_vo_cuda_main() {
    local here repo root venv tk cu py
    here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
    repo="$(cd "$here/.." && pwd)"
    root="${VO_CUDA_ROOT:-$repo/.cuda}"
    venv="$root/venv"
    tk="$root/toolkit"
    mkdir -p "$root" || return 1

    # Versions: nvcc/nvvm/crt/nvrtc/runtime/cccl as measured in ../shared/spec/CUDA_NOTES.md;
    # cuBLAS/cuRAND of the 13.0 release; NCCL/cuDNN as in the PyTorch 2.15 venv the GPU machines
    # carry (only the sonames matter for linking: libnccl.so.2, libcudnn.so.9).
    local pkgs=(
        nvidia-cuda-nvcc==13.0.88 nvidia-nvvm==13.0.88 nvidia-cuda-crt==13.0.88
        nvidia-cuda-runtime==13.0.96 nvidia-cuda-nvrtc==13.0.88 nvidia-cuda-cccl==13.0.85
        nvidia-cublas==13.0.2.14 nvidia-curand==10.4.0.35 nvidia-nccl-cu13==2.30.7
    )
    if [ "${VO_CUDA_CUDNN:-0}" = 1 ]; then
        pkgs+=(nvidia-cudnn-cu13==9.26.0.51)
    fi

    if [ ! -x "$venv/bin/python" ]; then
        python3 -m venv "$venv" || return 1
    fi
    local stamp="$root/installed.txt"
    if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "${pkgs[*]}" ]; then
        "$venv/bin/pip" install -q --no-deps "${pkgs[@]}" || return 1
        printf '%s' "${pkgs[*]}" >"$stamp"
    fi

    py="$(ls -d "$venv"/lib/python3.*/site-packages | head -n1)"
    cu="$py/nvidia/cu13"
    [ -x "$cu/bin/nvcc" ] || { echo "cuda-env.sh: no nvcc in $cu/bin" >&2; return 1; }

    # A toolkit-shaped tree (bin, include, nvvm, lib) for candle-kernels' and cudarc's build
    # scripts, which look under $CUDA_HOME.
    mkdir -p "$tk/lib"
    local d f l
    for d in bin include nvvm; do
        [ -e "$tk/$d" ] || ln -s "$cu/$d" "$tk/$d"
    done
    for f in "$cu"/lib/*.so.* "$py"/nvidia/*/lib/*.so.*; do
        [ -e "$f" ] || continue
        [ -e "$tk/lib/$(basename "$f")" ] || ln -s "$f" "$tk/lib/"
    done
    for l in cublas cublasLt nvrtc cudart; do
        [ -e "$tk/lib/lib$l.so" ] || ln -s "$cu/lib/lib$l.so.13" "$tk/lib/lib$l.so"
    done
    [ -e "$tk/lib/libcurand.so" ] || ln -s "$cu/lib/libcurand.so.10" "$tk/lib/libcurand.so"
    if [ ! -e "$tk/lib/libnccl.so" ] && [ -e "$tk/lib/libnccl.so.2" ]; then
        ln -s "$tk/lib/libnccl.so.2" "$tk/lib/libnccl.so"
    fi
    if [ ! -e "$tk/lib/libcudnn.so" ] && [ -e "$tk/lib/libcudnn.so.9" ]; then
        ln -s "$tk/lib/libcudnn.so.9" "$tk/lib/libcudnn.so"
    fi

    # The wheels ship no libcuda (the driver brings it): a stub defining every cu* symbol of
    # cuda.h, each returning CUDA_ERROR_NO_DEVICE (100), so a `cuda` binary links here and, with
    # lib/stubs on LD_LIBRARY_PATH ($VO_CUDA_STUBS), starts here and reports "no device" instead
    # of failing to load. lib/stubs is never exported by default: on a GPU machine the driver's
    # libcuda.so.1 must be the one found.
    mkdir -p "$tk/lib/stubs"
    if [ ! -e "$tk/lib/stubs/libcuda.so" ]; then
        grep -ohE '\bcu[A-Z][A-Za-z0-9_]*' "$cu/include/cuda.h" | sort -u \
            | sed 's/.*/int &(void){return 100;}/' >"$root/libcuda-stub.c"
        gcc -shared -fPIC -o "$tk/lib/stubs/libcuda.so" -Wl,-soname,libcuda.so.1 \
            "$root/libcuda-stub.c" || return 1
    fi
    [ -e "$tk/lib/stubs/libcuda.so.1" ] || ln -s libcuda.so "$tk/lib/stubs/libcuda.so.1"
    [ -e "$tk/lib/libcuda.so" ] || ln -s "stubs/libcuda.so" "$tk/lib/libcuda.so"
    export VO_CUDA_STUBS="$tk/lib/stubs"

    export CUDA_HOME="$tk"
    export CUDA_COMPUTE_CAP="${CUDA_COMPUTE_CAP:-90}"
    case ":$PATH:" in *":$tk/bin:"*) ;; *) export PATH="$tk/bin:$PATH" ;; esac
    case ":${LD_LIBRARY_PATH:-}:" in
        *":$tk/lib:"*) ;;
        *) export LD_LIBRARY_PATH="$tk/lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}" ;;
    esac
    return 0
}

if [ "${BASH_SOURCE[0]}" = "$0" ]; then
    set -euo pipefail
    _vo_cuda_main
    echo "cuda-env.sh: toolkit ready in ${CUDA_HOME}; source this script to export the env" >&2
else
    _vo_cuda_main || echo "cuda-env.sh: setup failed (see the messages above)" >&2
fi
unset -f _vo_cuda_main
