#!/usr/bin/env bash
# The whole pipeline on sample logs made by a traffic simulator (highway-env):
#   simulate -> ingest -> normalize -> build-codebook -> soft-targets -> residual-stats -> make-dataset
# Usage: pipelines/quickstart.sh [OUT]   (env: EPISODES, DURATION, K, WORKERS, SEED)
# Re-running skips the stages that are already complete.
set -euo pipefail
HERE=$(cd "$(dirname "$0")" && pwd)
OUT=${1:-out/quickstart}
EPISODES=${EPISODES:-48}
DURATION=${DURATION:-40}
K=${K:-100}
WORKERS=${WORKERS:-2}
SEED=${SEED:-0}
export SDL_VIDEODRIVER=${SDL_VIDEODRIVER:-dummy} MPLBACKEND=${MPLBACKEND:-Agg}
# shellcheck source=pipelines/_stages.sh
. "$HERE/_stages.sh"

mkdir -p "$OUT"
stage "$OUT/sim" anchortools simulate -o "$OUT/sim" --scenario all --episodes "$EPISODES" \
  --duration "$DURATION" --seed "$SEED" --workers "$WORKERS" --camera
stage "$OUT/logs" anchortools ingest "$OUT/sim" -o "$OUT/logs" --workers "$WORKERS"
run_from_logs "$OUT/logs"
