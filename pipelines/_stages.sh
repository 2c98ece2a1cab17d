# Shared by the pipelines: run the stages from ingest to make-dataset into one folder, skipping
# every stage whose output is already complete (stages write atomically, so a folder with a
# manifest.json or info.json is a finished one).
# Expects: OUT, K, WORKERS; optional NORMALIZE_ARGS, DATASET_ARGS.

stage() {
  local dir=$1
  shift
  if [ -f "$dir/manifest.json" ] || [ -f "$dir/info.json" ]; then
    echo "== $(basename "$dir"): complete, skipped"
  else
    echo "== $(basename "$dir"): $*"
    "$@"
  fi
}

run_from_logs() {
  local logs=$1
  # shellcheck disable=SC2086
  stage "$OUT/samples" anchortools normalize "$logs" -o "$OUT/samples" --workers "$WORKERS" ${NORMALIZE_ARGS:-}
  stage "$OUT/codebook" anchortools build-codebook "$OUT/samples" -o "$OUT/codebook" -k "$K"
  stage "$OUT/residuals" anchortools residual-stats "$OUT/samples" --codebook "$OUT/codebook" -o "$OUT/residuals"
  # shellcheck disable=SC2086
  stage "$OUT/dataset" anchortools make-dataset "$OUT/samples" --codebook "$OUT/codebook" --residuals "$OUT/residuals" --logs "$logs" -o "$OUT/dataset" ${DATASET_ARGS:-}
  echo
  echo "codebook plot:  $OUT/codebook/fan.png"
  echo "coverage plot:  $OUT/codebook/coverage.png"
  echo "dataset:        $OUT/dataset  (anchortools inspect $OUT/dataset)"
}
