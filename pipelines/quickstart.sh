#!/usr/bin/env bash
# The whole pipeline on sample logs made by a traffic simulator (highway-env):
#   simulate -> ingest -> normalize -> build-codebook -> soft-targets -> residual-stats -> make-dataset
# Usage: pipelines/quickstart.sh [OUT]   (env: EPISODES, DURATION, K, WORKERS, SEED, PRESET, CAMERA)
#   PRESET=ablation: the corpus for the ablations (324 episodes of 60 s, >= 20,000 train windows);
#   EPISODES / DURATION override the preset's; CAMERA=0 simulates without camera frames.
# Re-running skips the stages that are already complete.
set -euo pipefail
HERE=$(cd "$(dirname "$0")" && pwd)
OUT=${1:-out/quickstart}
PRESET=${PRESET:-}
if [ -z "$PRESET" ]; then
  EPISODES=${EPISODES:-48}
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
