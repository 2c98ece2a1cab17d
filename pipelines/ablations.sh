#!/usr/bin/env bash
# The paper's ablation grid (Tables 3 and 4) on simulated data, open loop and closed loop:
#   corpus (every scenario) -> one split, codebook, dataset -> for every seed, five variants:
#   decision none | query | ar (flow residual) and flow full | deterministic (decision ar) ->
#   eval (test split) and drive (held-out episodes) per run -> one table (compare).
#   Stage 1 is trained once where variants share it: ar/full and ar/deterministic start from
#   ar/residual's (stage 2 freezes what stage 1 trained), none/residual from query/residual's
#   (decision none trains the query head in stage 1, as query does).
# Usage: pipelines/ablations.sh OUT [--size small|full] [--seeds N] [--device cpu|cuda]
#                               [--workers N]
#   --size small: a few minutes end to end (tiny corpus and model; what the tests run);
#   --size full: the ablation corpus (324 episodes of 60 s), recovery rows in the train split
#   (make-dataset --augment shift) and the default model.
#   --workers N: runs trained side by side (each gets cores / N threads).
#   env: STAGE1_EPOCHS, STAGE2_EPOCHS, HIDDEN, DRIVE_EPISODES, VARIANTS (decision:flow list),
#   DATASET_ARGS (make-dataset's extra flags; full: --augment shift, "" for none),
#   NONE_CANDIDATES (decision none's stage 2 trains on this many sampled candidates of its K,
#   train --candidate-sample; default 12, 0 for all K: docs/ablations.md has both measured).
# Re-running resumes: complete stages, runs and reports are skipped, a partial run resumes.
set -euo pipefail
HERE=$(cd "$(dirname "$0")" && pwd)
OUT=${1:?usage: pipelines/ablations.sh OUT [--size small|full] [--seeds N] [--device cpu|cuda] [--workers N]}
shift
SIZE=small SEEDS=3 DEVICE=cpu LANES=1
while [ $# -gt 0 ]; do
  case $1 in
    --size) SIZE=$2; shift 2 ;;
    --seeds) SEEDS=$2; shift 2 ;;
    --device) DEVICE=$2; shift 2 ;;
    --workers) LANES=$2; shift 2 ;;
    *) echo "error: unknown option $1" >&2; exit 2 ;;
  esac
done
case $SIZE in
  small) SIM=(--episodes 9 --duration 20); K=${K:-16}
         E1=${STAGE1_EPOCHS:-1}; E2=${STAGE2_EPOCHS:-1}; HID=${HIDDEN:-32}
         DRIVE=${DRIVE_EPISODES:-2}; DRIVE_LIMIT=(--time-limit 20)
         DATASET_ARGS=${DATASET_ARGS-} ;;
  full)  SIM=(--preset ablation); K=${K:-100}
         E1=${STAGE1_EPOCHS:-5}; E2=${STAGE2_EPOCHS:-5}; HID=${HIDDEN:-128}
         DRIVE=${DRIVE_EPISODES:-18}; DRIVE_LIMIT=()
         DATASET_ARGS=${DATASET_ARGS---augment shift} ;;
  *) echo "error: --size must be small or full, got $SIZE" >&2; exit 2 ;;
esac
VARIANTS=${VARIANTS:-"none:residual query:residual ar:residual ar:full ar:deterministic"}
NONE_CANDIDATES=${NONE_CANDIDATES:-12}
WORKERS=${WORKERS:-2}
# the machine's cores (GNU nproc would count OMP_NUM_THREADS instead where it is set)
CORES=$(env -u OMP_NUM_THREADS -u OMP_THREAD_LIMIT nproc 2>/dev/null || echo 2)
THREADS=$(( CORES / LANES > 0 ? CORES / LANES : 1 ))
export SDL_VIDEODRIVER=${SDL_VIDEODRIVER:-dummy} MPLBACKEND=${MPLBACKEND:-Agg}
# shellcheck source=pipelines/_stages.sh
. "$HERE/_stages.sh"

mkdir -p "$OUT/runs"
start=$(date +%s)
stage "$OUT/sim" anchortools simulate -o "$OUT/sim" --scenario all "${SIM[@]}" --seed 0 \
  --workers "$WORKERS" --no-camera
stage "$OUT/logs" anchortools ingest "$OUT/sim" -o "$OUT/logs" --workers "$WORKERS"
run_from_logs "$OUT/logs"
# the reference drivers once, on the episodes every run drives
stage "$OUT/runs/reference.drive" anchortools drive -o "$OUT/runs/reference.drive" \
  --planner expert --planner constant-velocity --episodes "$DRIVE" --workers "$WORKERS" \
  "${DRIVE_LIMIT[@]}"

trained() {  # run: its training finished
  [ -f "$1/manifest.json" ] && grep -q '"complete": true' "$1/manifest.json"
}

one_run() {  # decision flow seed [run whose stage 1 this one shares]
  local name="$1_$2_s$3" run="$OUT/runs/$1_$2_s$3" share=() sample=()
  # decision none scores all K candidates: its stage 2 trains on a sampled subset of them
  [ "$1" = none ] && sample=(--candidate-sample "$NONE_CANDIDATES")
  # (cleared at the end: a run that stops early is marked; the path expanded now, as the
  # trap runs after the function has returned)
  trap "touch $(printf %q "$run.failed")" EXIT
  if [ -n "${4:-}" ]; then
    share=(--stage1-from "$4")
    until trained "$4"; do  # its source, started earlier in the queue, is still training
      if [ -f "$4.failed" ]; then
        echo "error: $4 failed, so $name cannot start from its stage 1" >&2
        return 1
      fi
      sleep 10
    done
  fi
  export OMP_NUM_THREADS=$THREADS MKL_NUM_THREADS=$THREADS
  if trained "$run"; then
    echo "== $name: complete, skipped"
  elif [ -d "$run" ]; then
    echo "== $name: resume"
    anchortools train "$OUT/dataset" --codebook "$OUT/codebook" -o "$run" --resume
  else
    echo "== $name: train"
    anchortools train "$OUT/dataset" --codebook "$OUT/codebook" -o "$run" --decision "$1" \
      --flow "$2" --seed "$3" --stage1-epochs "$E1" --stage2-epochs "$E2" --hidden "$HID" \
      --device "$DEVICE" "${share[@]}" "${sample[@]}"
  fi
  stage "$run.eval" anchortools eval "$run" --dataset "$OUT/dataset" --split test -o "$run.eval" \
    --device "$DEVICE" --threads "$THREADS"
  stage "$run.drive" anchortools drive "$run" -o "$run.drive" --planner run --episodes "$DRIVE" \
    --workers 1 --device "$DEVICE" "${DRIVE_LIMIT[@]}"
  trap - EXIT
}

# a variant whose stage 1 another variant trains starts from that run once it is done: the
# flow variants of decision ar from ar/residual (as in the paper, stage 2 freezes what stage 1
# trained), decision none from query with the same flow (none trains the query head in stage 1)
source_of() {  # decision:flow -> the decision:flow whose stage 1 it shares (or nothing)
  local src=""
  case $1 in
    ar:full|ar:deterministic) src=ar:residual ;;
    none:*) src=query:${1##*:} ;;
  esac
  [[ -n $src && " $VARIANTS " == *" $src "* ]] && echo "$src" || true
}
FIRST="" SHARED=""
for v in $VARIANTS; do
  if [ -n "$(source_of "$v")" ]; then SHARED+=" $v"; else FIRST+=" $v"; fi
done
fail=0
launch() {  # decision flow seed [source]
  # appended: a re-run adds to the log of the run it resumes
  { echo "== $(date -u +%FT%TZ) ablations.sh"; one_run "$@"; } >> "$OUT/runs/$1_$2_s$3.log" 2>&1 &
  while [ "$(jobs -rp | wc -l)" -ge "$LANES" ]; do wait -n || fail=1; done
}
# one queue, seed by seed, each source before the runs that share its stage 1 (a sharing run
# waits in its lane until its source has trained, then trains stage 2 only)
rm -f "$OUT"/runs/*.failed  # a failure marks a run for this invocation only
for seed in $(seq 0 $((SEEDS - 1))); do
  for v in $FIRST $SHARED; do
    src=$(source_of "$v")
    launch "${v%%:*}" "${v##*:}" "$seed" ${src:+"$OUT/runs/${src%%:*}_${src##*:}_s$seed"}
  done
done
while [ "$(jobs -rp | wc -l)" -gt 0 ]; do wait -n || fail=1; done
if [ "$fail" != 0 ]; then
  echo "error: a run failed; see $OUT/runs/*.log (re-running resumes)" >&2
  exit 1
fi

# (compare finds `none / residual (candidate_sample=12)` from its bare decision / flow)
ORDER=$(for v in $VARIANTS; do printf '%s / %s,' "${v%%:*}" "${v##*:}"; done)
anchortools compare "$OUT"/runs/*.eval "$OUT"/runs/*.drive -o "$OUT/compare" --order "$ORDER" \
  --overwrite
python "$HERE/paper_orders.py" "$OUT/compare/metrics.json" > "$OUT/compare/orders.md"
echo "wall: $(( $(date +%s) - start )) s on $CORES cores ($SIZE, $SEEDS seed(s), $DEVICE)" \
  | tee "$OUT/compare/wall.txt"
python "$HERE/grid_times.py" "$OUT" > "$OUT/compare/times.md"
echo "table: $OUT/compare/summary.md; the paper's orders: $OUT/compare/orders.md;" \
  "where the time went: $OUT/compare/times.md"
