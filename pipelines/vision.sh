#!/usr/bin/env bash
# What the camera changes: the quickstart's corpus with camera frames, one dataset with
# --images, and three runs that differ only in what the backbone reads besides the prompt:
#   agents  --vision none  --scene agents   (the agent list: today's default)
#   camera  --vision patch --scene none     (the simulated camera only)
#   both    --vision patch --scene agents
# each evaluated open loop on the test split and driven closed loop on held-out episodes, then
# one table (compare) with constant velocity, the top-1 anchor and the expert beside them.
# Usage: pipelines/vision.sh OUT [--size small|full]
#   --size small: a few minutes (tiny corpus and model; what the tests run);
#   --size full: the quickstart's corpus (96 episodes of 40 s) and the default model.
#   env: IMAGE_SIZE (224x224), SEED (0), WORKERS (2), DRIVE_EPISODES, STAGE1_EPOCHS,
#        STAGE2_EPOCHS, HIDDEN, VARIANTS (name:vision:scene list).
# Re-running resumes: complete stages and reports are skipped, a partial run resumes.
set -euo pipefail
HERE=$(cd "$(dirname "$0")" && pwd)
OUT=${1:?usage: pipelines/vision.sh OUT [--size small|full]}
shift
SIZE=full
while [ $# -gt 0 ]; do
  case $1 in
    --size) SIZE=$2; shift 2 ;;
    *) echo "error: unknown option $1" >&2; exit 2 ;;
  esac
done
TRAIN=()
case $SIZE in
  small) SIM=(--episodes 6 --duration 20); K=${K:-16}; DRIVE=${DRIVE_EPISODES:-2}
         TRAIN=(--stage1-epochs "${STAGE1_EPOCHS:-1}" --stage2-epochs "${STAGE2_EPOCHS:-1}"
                --hidden "${HIDDEN:-32}")
         DRIVE_LIMIT=(--time-limit 20) ;;
  full)  SIM=(--episodes 96 --duration 40); K=${K:-100}; DRIVE=${DRIVE_EPISODES:-18}
         [ -n "${STAGE1_EPOCHS:-}" ] && TRAIN+=(--stage1-epochs "$STAGE1_EPOCHS")
         [ -n "${STAGE2_EPOCHS:-}" ] && TRAIN+=(--stage2-epochs "$STAGE2_EPOCHS")
         [ -n "${HIDDEN:-}" ] && TRAIN+=(--hidden "$HIDDEN")
         DRIVE_LIMIT=() ;;
  *) echo "error: --size must be small or full, got $SIZE" >&2; exit 2 ;;
esac
VARIANTS=${VARIANTS:-"agents:none:agents camera:patch:none both:patch:agents"}
WORKERS=${WORKERS:-2}
SEED=${SEED:-0}
DATASET_ARGS="--images --image-size ${IMAGE_SIZE:-224x224}"
export SDL_VIDEODRIVER=${SDL_VIDEODRIVER:-dummy} MPLBACKEND=${MPLBACKEND:-Agg}
# shellcheck source=pipelines/_stages.sh
. "$HERE/_stages.sh"

mkdir -p "$OUT/runs"
stage "$OUT/sim" anchortools simulate -o "$OUT/sim" --scenario all "${SIM[@]}" --seed "$SEED" \
  --workers "$WORKERS" --camera
stage "$OUT/logs" anchortools ingest "$OUT/sim" -o "$OUT/logs" --workers "$WORKERS"
run_from_logs "$OUT/logs"

REPORTS=()
for v in $VARIANTS; do
  IFS=: read -r name vision scene <<<"$v"
  run="$OUT/runs/$name"
  if [ -f "$run/manifest.json" ] && grep -q '"complete": true' "$run/manifest.json"; then
    echo "== $name: complete, skipped"
  elif [ -d "$run" ]; then
    echo "== $name: resume"
    anchortools train "$OUT/dataset" -o "$run" --resume
  else
    echo "== $name: train --vision $vision --scene $scene"
    anchortools train "$OUT/dataset" -o "$run" --vision "$vision" --scene "$scene" \
      --seed "$SEED" "${TRAIN[@]}"
  fi
  stage "$run.eval" anchortools eval "$run" --dataset "$OUT/dataset" --split test -o "$run.eval"
  stage "$run.drive" anchortools drive "$run" -o "$run.drive" --episodes "$DRIVE" \
    --workers "$WORKERS" "${DRIVE_LIMIT[@]}"
  REPORTS+=("$run.eval" "$run.drive")
done
stage "$OUT/compare" anchortools compare "${REPORTS[@]}" -o "$OUT/compare"
echo
echo "table: $OUT/compare/summary.md"
