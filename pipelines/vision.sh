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
#   env: IMAGE_SIZE (224x224), SEED (0), WORKERS (2: simulate, ingest, drive), LANES (1: runs
#        trained one by one; 3: side by side), DRIVE_EPISODES, STAGE1_EPOCHS, STAGE2_EPOCHS,
#        HIDDEN, VARIANTS (name:vision:scene list).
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

train_one() {  # name vision scene
  local run="$OUT/runs/$1"
  if [ -f "$run/manifest.json" ] && grep -q '"complete": true' "$run/manifest.json"; then
    echo "== $1: complete, skipped"
  elif [ -d "$run" ]; then
    echo "== $1: resume"
    anchortools train "$OUT/dataset" -o "$run" --resume
  else
    echo "== $1: train --vision $2 --scene $3"
    anchortools train "$OUT/dataset" -o "$run" --vision "$2" --scene "$3" --seed "$SEED" \
      "${TRAIN[@]}"
  fi
}

# the runs train side by side with LANES > 1 (each on cores / LANES threads), one by one else
LANES=${LANES:-1}
CORES=$(nproc 2>/dev/null || echo 2)
THREADS=$(( CORES / LANES > 0 ? CORES / LANES : 1 ))
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-$THREADS} MKL_NUM_THREADS=${OMP_NUM_THREADS:-$THREADS}
pids=()
for v in $VARIANTS; do
  IFS=: read -r name vision scene <<<"$v"
  if [ "$LANES" -gt 1 ]; then
    train_one "$name" "$vision" "$scene" > "$OUT/runs/$name.train.log" 2>&1 &
    pids+=($!)
  else
    train_one "$name" "$vision" "$scene"
  fi
done
for p in "${pids[@]}"; do wait "$p"; done

REPORTS=()
for v in $VARIANTS; do
  IFS=: read -r name _ _ <<<"$v"
  run="$OUT/runs/$name"
  stage "$run.eval" anchortools eval "$run" --dataset "$OUT/dataset" --split test -o "$run.eval"
  stage "$run.drive" anchortools drive "$run" -o "$run.drive" --episodes "$DRIVE" \
    --workers "$WORKERS" "${DRIVE_LIMIT[@]}"
  REPORTS+=("$run.eval" "$run.drive")
done
stage "$OUT/compare" anchortools compare "${REPORTS[@]}" -o "$OUT/compare"
NAMES=$(for v in $VARIANTS; do printf '%s,' "${v%%:*}"; done)
python "$HERE/vision_report.py" "$OUT" --runs "${NAMES%,}" > "$OUT/closed_loop.md"
echo
echo "table: $OUT/compare/summary.md"
echo "episode ends, DS against constant velocity: $OUT/closed_loop.md"
