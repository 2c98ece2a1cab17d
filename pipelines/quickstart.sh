#!/usr/bin/env bash
# The whole pipeline on sample logs made by a traffic simulator (highway-env):
#   simulate -> ingest -> normalize -> build-codebook -> residual-stats
#   -> make-dataset -> train -> eval (open loop, test split) -> drive (closed loop, held-out seeds)
# Usage: pipelines/quickstart.sh [OUT]   (env: EPISODES, DURATION, K, WORKERS, SEED, PRESET, CAMERA,
#   TRAIN, STAGE1_EPOCHS, STAGE2_EPOCHS, HIDDEN, DRIVE_EPISODES)
#   PRESET=ablation: the corpus for the ablations (324 episodes of 60 s, >= 20,000 train windows);
#   EPISODES / DURATION override the preset's; CAMERA=0 simulates without camera frames;
#   TRAIN=0 stops after make-dataset; STAGE1_EPOCHS / STAGE2_EPOCHS / HIDDEN go to train (its
#   defaults otherwise); DRIVE_EPISODES episodes for drive (default 18: two per scenario).
# Re-running skips the stages that are already complete.
set -euo pipefail
HERE=$(cd "$(dirname "$0")" && pwd)
OUT=${1:-out/quickstart}
PRESET=${PRESET:-}
if [ -z "$PRESET" ]; then
  EPISODES=${EPISODES:-96}
  DURATION=${DURATION:-40}
fi
SIZE=()
[ -n "$PRESET" ] && SIZE+=(--preset "$PRESET")
[ -n "${EPISODES:-}" ] && SIZE+=(--episodes "$EPISODES")
[ -n "${DURATION:-}" ] && SIZE+=(--duration "$DURATION")
CAMERA_FLAG=--camera
[ "${CAMERA:-1}" = 0 ] && CAMERA_FLAG=--no-camera
K=${K:-100}
WORKERS=${WORKERS:-2}
SEED=${SEED:-0}
export SDL_VIDEODRIVER=${SDL_VIDEODRIVER:-dummy} MPLBACKEND=${MPLBACKEND:-Agg}
# shellcheck source=pipelines/_stages.sh
. "$HERE/_stages.sh"

mkdir -p "$OUT"
stage "$OUT/sim" anchortools simulate -o "$OUT/sim" --scenario all "${SIZE[@]}" \
  --seed "$SEED" --workers "$WORKERS" "$CAMERA_FLAG"
stage "$OUT/logs" anchortools ingest "$OUT/sim" -o "$OUT/logs" --workers "$WORKERS"
run_from_logs "$OUT/logs"

[ "${TRAIN:-1}" = 0 ] && exit 0
TRAIN_ARGS=()
[ -n "${STAGE1_EPOCHS:-}" ] && TRAIN_ARGS+=(--stage1-epochs "$STAGE1_EPOCHS")
[ -n "${STAGE2_EPOCHS:-}" ] && TRAIN_ARGS+=(--stage2-epochs "$STAGE2_EPOCHS")
[ -n "${HIDDEN:-}" ] && TRAIN_ARGS+=(--hidden "$HIDDEN")
# a run folder that exists is resumed (a finished one: nothing to do)
if [ -f "$OUT/run/manifest.json" ]; then
  echo "== run: anchortools train --resume"
  anchortools train "$OUT/dataset" --codebook "$OUT/codebook" -o "$OUT/run" --resume
else
  echo "== run: anchortools train ${TRAIN_ARGS[*]}"
  anchortools train "$OUT/dataset" --codebook "$OUT/codebook" -o "$OUT/run" "${TRAIN_ARGS[@]}"
fi
stage "$OUT/eval" anchortools eval "$OUT/run" --dataset "$OUT/dataset" --split test -o "$OUT/eval"
stage "$OUT/drive" anchortools drive "$OUT/run" -o "$OUT/drive" \
  --episodes "${DRIVE_EPISODES:-18}" --workers "$WORKERS"
echo
echo "open loop:   $OUT/eval/summary.md"
echo "closed loop: $OUT/drive/summary.md"
