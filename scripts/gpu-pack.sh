#!/usr/bin/env bash
# gpu-pack.sh — builds the `cuda` binaries here and packs what scripts/gpu-check.sh runs on a GPU
# machine (issue 23) into the git-ignored folder .gpu-carry/ (≤ 64 MiB with the working tree):
#   vo.xz                 the vo binary built with --features cuda,nccl
#   vo_kernels_tests.xz   vo-kernels' unit tests (the CUDA-vs-CPU op tests, the AVX-512 tests)
#   vo_train_tests.xz     vo-train's unit tests (the single-rank NCCL group)
#   torch_step.py         the PyTorch anchor (../shared/bench, which does not travel)
#   nvrtc/*.xz            NVRTC 13.0 (its PTX is what a CUDA 13.0 driver can JIT)
#   stubs/libcurand.so.10 a stub for machines without cuRAND (vo links it, never calls it)
# xz, not zstd: the GPU machine's python3 can always unpack xz (lzma), and it may lack zstd.
# Then, with the device tool: run `bash scripts/gpu-check.sh` with carry [".gpu-carry"].
#
# Env: CARGO_TARGET_DIR (default target-cuda, so the CPU build's target/ is untouched),
#      CUDA_COMPUTE_CAP (default 90), VO_PACK_SKIP_BUILD=1 (pack what is built).
set -euo pipefail
cd "$(dirname "$0")/.."
# shellcheck source=scripts/cuda-env.sh
source scripts/cuda-env.sh
export CARGO_TARGET_DIR=${CARGO_TARGET_DIR:-target-cuda}
CARRY=.gpu-carry
LIMIT_MIB=56   # 64 MiB per call minus the working tree (~6 MiB) and a margin

# The test executable of `cargo test --no-run` for one package's library.
test_exe() {
    nice -n 10 cargo test --release -p "$1" --features "$2" --lib --no-run \
        --message-format=json 2>/dev/null |
        python3 -c 'import json,sys
for l in sys.stdin:
    m = json.loads(l)
    if m.get("reason") == "compiler-artifact" and m.get("executable") and m["target"]["name"] == sys.argv[1]:
        print(m["executable"])' "${1//-/_}"
}

if [[ "${VO_PACK_SKIP_BUILD:-0}" != 1 ]]; then
    nice -n 10 cargo build --release -p vo-cli --features cuda,nccl
fi
kt=$(test_exe vo-kernels cuda,nccl)
tt=$(test_exe vo-train nccl)
[[ -x "$kt" && -x "$tt" ]] || { echo "gpu-pack: test binaries not found ($kt, $tt)" >&2; exit 1; }

rm -rf "$CARRY"
mkdir -p "$CARRY"
xz -T2 -6 -c "$CARGO_TARGET_DIR/release/vo" >"$CARRY/vo.xz"
xz -T2 -6 -c "$kt" >"$CARRY/vo_kernels_tests.xz"
xz -T2 -6 -c "$tt" >"$CARRY/vo_train_tests.xz"
cp ../shared/bench/torch_step.py "$CARRY/"
# A libcurand stub, for a GPU machine whose CUDA libraries come from PyTorch's wheels: those of
# PyTorch 2.15 ship no libcurand (135 MB; too big to carry), while the binary links it because
# candle makes a cuRAND generator per device. vo never draws random numbers on the GPU (weights
# are initialised from its seeded CPU generator), so the stub's functions (those the binary
# imports, with the library's symbol version) succeed and do nothing; any generate call would
# return an error. gpu-check.sh uses it only when no real libcurand.so.10 is found.
mkdir -p "$CARRY/stubs"
syms=$(nm -D --undefined-only "$CARGO_TARGET_DIR/release/vo" | awk '{print $NF}' | grep -E '^curand' | sed 's/@.*//' | sort -u)
{
    for s in $syms; do
        case $s in
        curandGenerate*) echo "int $s(void) { return 201; }" ;;
        *) echo "int $s(void) { return 0; }" ;;
        esac
    done
} >"$CARRY/stubs/curand-stub.c"
echo 'libcurand.so.10 { global: *; };' >"$CARRY/stubs/curand.map"
gcc -shared -fPIC -Wl,-soname,libcurand.so.10 -Wl,--version-script="$CARRY/stubs/curand.map" \
    -o "$CARRY/stubs/libcurand.so.10" "$CARRY/stubs/curand-stub.c"
rm -f "$CARRY/stubs/curand.map"
# NVRTC 13.0 (about 30 MiB compressed; see gpu-check.sh): the library vo's kernels are compiled
# with at run time, at the version whose PTX the GPU machines' driver (580, CUDA 13.0) accepts.
mkdir -p "$CARRY/nvrtc"
for l in libnvrtc.so.13 libnvrtc-builtins.so.13.0; do
    xz -T2 -6 -c "$(readlink -f "$CUDA_HOME/lib/$l")" >"$CARRY/nvrtc/$l.xz"
done
git rev-parse HEAD >"$CARRY/commit.txt"
size=$(du -sm "$CARRY" | cut -f1)
ls -l "$CARRY"
if ((size > LIMIT_MIB)); then
    echo "gpu-pack: $CARRY is $size MiB, over the $LIMIT_MIB MiB the device call can carry" >&2
    exit 1
fi
echo "gpu-pack: $CARRY is $size MiB; run scripts/gpu-check.sh on the GPU machine with carry [\"$CARRY\"]"
