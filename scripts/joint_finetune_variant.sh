#!/bin/bash
# A fine-tuning variant of the multi-object (staged-mixed) recipe's joint CV, and its fold models on the scene sets.
#
#   scripts/joint_finetune_variant.sh NAME [--link] GRASP-CV-FLAGS...
#
# Runs grasp-cv with the recipe's joint-CV command (make default-model --cv) plus GRASP-CV-FLAGS (later flags win)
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
.venv/bin/grasp-cv --protocol joint --mode finetune --models dense+cls \
  --data crops:../shared/data/cornell-crops cornell:../shared/data/cornell jacquard:../shared/data/jacquard \
  --folds 5 --joint-mix 0.5 --joint-pretrain-epochs 3 --joint-warmup-synthetic 600 --joint-warmup-crops 600 \
  --epochs 2 --layout rgd --normalization tflite --depth-mode table --optimizer adamw --lr 0.001 \
  --weight-decay 1e-4 --backbone-lr-scale 0.3 --batch-size 16 --freeze-blocks 3 --precision fp32 \
  --max-rotation 180 --max-translation 50 --no-progress --views 3 --depth-dropout 0.3 --depth-cutout 0.0 \
  --out "$OUT" "$@"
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
