#!/usr/bin/env bash
# The pipeline on your own driving logs (any format `anchortools ingest` reads):
#   ingest -> normalize -> build-codebook -> residual-stats -> make-dataset
# Usage: pipelines/own_logs.sh INPUT_DIR [OUT]   (env: K, WORKERS, ON_ERROR=fail|skip)
set -euo pipefail
HERE=$(cd "$(dirname "$0")" && pwd)
IN=${1:?usage: pipelines/own_logs.sh INPUT_DIR [OUT]}
OUT=${2:-out/own_logs}
K=${K:-100}
WORKERS=${WORKERS:-2}
ON_ERROR=${ON_ERROR:-skip}
export MPLBACKEND=${MPLBACKEND:-Agg}
# shellcheck source=pipelines/_stages.sh
. "$HERE/_stages.sh"

mkdir -p "$OUT"
stage "$OUT/logs" anchortools ingest "$IN" -o "$OUT/logs" --workers "$WORKERS" --on-error "$ON_ERROR"
run_from_logs "$OUT/logs"
