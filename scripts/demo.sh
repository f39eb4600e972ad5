#!/usr/bin/env bash
# `make demo`: the whole system on the built-in synthetic world, start to finish:
#   vo synth (once) -> vo train --preset tiny -> vo eval-pose --seq 09 / 10 -> vo eval-depth
#   --split eigen -> vo export-trajectory --seq 09 --plot -> one results table (vo report) and the
#   run report page (vo report --html: OUT/report.html).
# Every command writes --json into the output folder; `vo report` turns them into the table.
#
# Knobs (environment):
#   VO                 the vo binary            [${CARGO_TARGET_DIR:-target}/release/vo]
#   DEMO_WORLD         synthetic world folder   [data/synth/demo]; rendered only if absent
#   DEMO_SYNTH_PRESET  vo synth --preset        [demo]
#   DEMO_SEED          seed of the world and of training [0]
#   DEMO_TRAIN_SEED    seed of training only (repeats on one world) [DEMO_SEED]
#   DEMO_OUT           output folder            [runs/demo_YYYY-MM-DD_HHMMSS]; must not hold a run
#   DEMO_PRESET        vo train --preset        [tiny]
#   DEMO_STEPS         training steps           [the preset's budget]
#   DEMO_TRAIN_ARGS    extra vo train flags, e.g. "--lr 1e-3 --reest-steps 1"
#   DEMO_EVAL_ARGS     extra flags for eval-pose / eval-depth / export-trajectory (e.g. "--batch-size 4")
#   DEMO_PLOT          0 = skip the trajectory export and the figures (scripts/ablation.sh)
#   DEMO_QUIET         1 = no progress bars
set -euo pipefail
cd "$(dirname "$0")/.."

VO=${VO:-${CARGO_TARGET_DIR:-target}/release/vo}
WORLD=${DEMO_WORLD:-data/synth/demo}
SYNTH_PRESET=${DEMO_SYNTH_PRESET:-demo}
SEED=${DEMO_SEED:-0}
TRAIN_SEED=${DEMO_TRAIN_SEED:-$SEED}
OUT=${DEMO_OUT:-runs/demo_$(date -u +%Y-%m-%d_%H%M%S)}
PRESET=${DEMO_PRESET:-tiny}
STEPS=${DEMO_STEPS:-}
QUIET=()
if [[ "${DEMO_QUIET:-0}" == 1 ]]; then QUIET=(--quiet); fi
# Word splitting of the extra-flag knobs is intended.
read -r -a TRAIN_EXTRA <<<"${DEMO_TRAIN_ARGS:-}"
read -r -a EVAL_EXTRA <<<"${DEMO_EVAL_ARGS:-}"

if [[ ! -x "$VO" ]]; then
    echo "demo: $VO not found: build it first (make build, or cargo build --release)" >&2
    exit 1
fi
if [[ -e "$OUT/train/metrics.csv" ]]; then
    echo "demo: $OUT already holds a demo run: choose another DEMO_OUT" >&2
    exit 1
fi
mkdir -p "$OUT/logs"

START=$SECONDS
stage() { printf '\n== [%s, +%ds] %s\n' "$(date -u +%H:%M:%S)" $((SECONDS - START)) "$*"; }
# Runs a vo command with its output in logs/NAME.log; shows the log's tail if it fails.
logged() {
    local name=$1
    shift
    if ! "$VO" "$@" >"$OUT/logs/$name.log" 2>&1; then
        echo "demo: 'vo $*' failed; the end of $OUT/logs/$name.log:" >&2
        tail -n 20 "$OUT/logs/$name.log" >&2
        exit 1
    fi
}

stage "synthetic world ($SYNTH_PRESET, seed $SEED) in $WORLD"
if [[ -f "$WORLD/synth.json" ]]; then
    echo "reusing the world already in $WORLD (delete the folder to render it again)"
else
    "$VO" synth --preset "$SYNTH_PRESET" --seed "$SEED" --out "$WORLD" "${QUIET[@]}"
fi

stage "training (preset $PRESET${STEPS:+, $STEPS steps}, seed $TRAIN_SEED) into $OUT/train"
TRAIN_ARGS=(train --data "$WORLD" --preset "$PRESET" --seed "$TRAIN_SEED" --out "$OUT/train")
if [[ -n "$STEPS" ]]; then TRAIN_ARGS+=(--steps "$STEPS"); fi
"$VO" "${TRAIN_ARGS[@]}" "${TRAIN_EXTRA[@]}" "${QUIET[@]}" | tee "$OUT/logs/train.log"

for SEQ in 09 10; do
    stage "pose evaluation on held-out sequence $SEQ"
    PLOT=()
    if [[ "${DEMO_PLOT:-1}" != 0 ]]; then PLOT=(--plot "$OUT/train/eval/$SEQ"); fi
    logged "eval_pose_$SEQ" eval-pose --seq "$SEQ" --data "$WORLD" --checkpoint "$OUT/train" \
        --json "$OUT/pose_$SEQ.json" "${PLOT[@]}" "${EVAL_EXTRA[@]}"
    echo "wrote $OUT/pose_$SEQ.json${PLOT:+ and the figures in $OUT/train/eval/$SEQ} (table in $OUT/logs/eval_pose_$SEQ.log)"
done

stage "depth evaluation on the world's Eigen-style split"
logged eval_depth eval-depth --split eigen --data "$WORLD" --checkpoint "$OUT/train" \
    --json "$OUT/depth_eigen.json" "${EVAL_EXTRA[@]}"
echo "wrote $OUT/depth_eigen.json (table in $OUT/logs/eval_depth.log)"

if [[ "${DEMO_PLOT:-1}" != 0 ]]; then
    stage "trajectory of sequence 09 and its plot"
    logged export_09 export-trajectory --seq 09 --data "$WORLD" --checkpoint "$OUT/train" \
        --out "$OUT/traj_09.txt" --plot "$OUT/traj_09.png" "${EVAL_EXTRA[@]}"
    echo "wrote $OUT/traj_09.txt and $OUT/traj_09.png"
fi

stage "results"
"$VO" report --title "vo demo: preset $PRESET on the '$SYNTH_PRESET' world, world seed $SEED, training seed $TRAIN_SEED" \
    --json "$OUT/results.json" \
    "$OUT/train" "$OUT/pose_09.json" "$OUT/pose_10.json" "$OUT/depth_eigen.json" \
    | tee "$OUT/results.txt"

stage "run report page"
logged report_html report "$OUT/train" "$OUT/pose_09.json" "$OUT/pose_10.json" \
    "$OUT/depth_eigen.json" --title "vo demo: preset $PRESET on the '$SYNTH_PRESET' world" \
    --html "$OUT/report.html"
echo "wrote $OUT/report.html"

TRAJ="$OUT/traj_09.txt (KITTI format), plot $OUT/traj_09.png"
if [[ "${DEMO_PLOT:-1}" == 0 ]]; then TRAJ="(skipped: DEMO_PLOT=0)"; fi
cat <<EOF

demo finished in $((SECONDS - START)) s. Files:
  world (KITTI layouts)     $WORLD/{odometry,raw,splits}
  training run              $OUT/train (config.json, metrics.csv, validation.csv, checkpoint/)
  pose reports              $OUT/pose_09.json, $OUT/pose_10.json
  depth report              $OUT/depth_eigen.json
  trajectory 09             $TRAJ
  results table             $OUT/results.txt (JSON: $OUT/results.json)
  run report page           $OUT/report.html (open it in a browser; figures in $OUT/train/eval/)
  logs                      $OUT/logs/
EOF
