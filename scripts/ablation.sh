#!/usr/bin/env bash
# `make ablation`: the paper's ablation on the demo's budget: compositional re-estimation with
# r = 1 versus r = 2 steps (3-frame snippets), same world, same seed, same number of steps.
# Each arm is a full scripts/demo.sh run (without the trajectory plot); then one row per arm.
#
# Knobs (environment): ABLATION_OUT [runs/ablation_YYYY-MM-DD_HHMMSS], ABLATION_STEPS_LIST
# ["1 2"], and every DEMO_* knob of scripts/demo.sh (DEMO_WORLD, DEMO_SEED, DEMO_STEPS,
# DEMO_PRESET, DEMO_TRAIN_ARGS, DEMO_EVAL_ARGS, DEMO_QUIET, VO).
set -euo pipefail
cd "$(dirname "$0")/.."

VO=${VO:-${CARGO_TARGET_DIR:-target}/release/vo}
export VO
OUT=${ABLATION_OUT:-runs/ablation_$(date -u +%Y-%m-%d_%H%M%S)}
read -r -a ARMS <<<"${ABLATION_STEPS_LIST:-1 2}"
START=$SECONDS

INPUTS=()
for R in "${ARMS[@]}"; do
    printf '\n######## ablation arm r = %s\n' "$R"
    DEMO_OUT="$OUT/r$R" DEMO_PLOT=0 \
        DEMO_TRAIN_ARGS="${DEMO_TRAIN_ARGS:-} --reest-steps $R --frames 3" \
        bash scripts/demo.sh
    for f in train pose_09.json pose_10.json depth_eigen.json; do
        INPUTS+=("r$R=$OUT/r$R/$f")
    done
done

printf '\n######## ablation: r = %s, the same world, seed and budget\n' "${ARMS[*]}"
"$VO" report --title "vo ablation: re-estimation steps r (3 frames), seed ${DEMO_SEED:-0}" \
    --json "$OUT/ablation.json" "${INPUTS[@]}" | tee "$OUT/ablation.txt"
echo
echo "ablation finished in $((SECONDS - START)) s; per-arm results in $OUT/r*/results.txt," \
    "the comparison in $OUT/ablation.txt"
