#!/bin/bash
# A fine-tuning variant of the multi-object (staged-mixed) recipe's joint CV, and its fold models on the scene sets.
#
#   scripts/joint_finetune_variant.sh NAME [--link] GRASP-CV-FLAGS...
#
# Runs grasp-cv with the recipe's joint-CV arguments (make default-model --print-cv-args) plus GRASP-CV-FLAGS
# (later flags win)
# into runs/NAME, exports every fold's model (grasp-export) and scores both development scene sets of
# runs/scenes (grasp-scenes build --out runs/scenes) with --fold-models, roi=full, into runs/NAME/scenes_*.json.
# --link: reuse each fold's pretraining and warm-up from runs/joint-staged-lite0 (the recipe's own joint CV), so
# that only the fine-tuning differs and runs (about 1.5 min a fold on 2 cores).
set -euo pipefail
cd "$(dirname "$0")/.."
NAME=$1; shift
OUT=runs/$NAME
DST=$OUT/efficientnet_lite0_dense+cls/joint
if [ "${1:-}" = --link ]; then
  shift
  SRC=runs/joint-staged-lite0/efficientnet_lite0_dense+cls/joint
  for k in 0 1 2 3 4; do
    mkdir -p "$DST/fold$k"
    ln -sfn "$(realpath "$SRC/fold$k/pretrain")" "$DST/fold$k/pretrain"
    ln -sfn "$(realpath "$SRC/fold$k/warmup")" "$DST/fold$k/warmup"
  done
fi
T0=$(date +%s)
# The recipe's own joint-CV arguments, from the code that runs them (make default-model --cv).
mapfile -t CV < <(.venv/bin/python -m export.default_model --print-cv-args --no-progress)
.venv/bin/grasp-cv "${CV[@]}" --out "$OUT" "$@"
echo "cv seconds $(( $(date +%s) - T0 ))"
for k in 0 1 2 3 4; do
  test -f "$DST/fold$k/onnx/fp32.onnx" || .venv/bin/grasp-export "$DST/fold$k/last.pt" \
    --out "$DST/fold$k/onnx/fp32.onnx" --parity-data ../shared/data/cornell
done
for s in offcentre pairs; do
  .venv/bin/grasp-scenes score "runs/scenes/$s" --fold-models "$DST"/fold{0,1,2,3,4}/onnx/fp32.onnx --roi full \
    --no-progress --json "$OUT/scenes_$s.json"
done
echo "all seconds $(( $(date +%s) - T0 ))"
