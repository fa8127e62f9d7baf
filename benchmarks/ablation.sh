#!/usr/bin/env bash
# The paper's loss ablation (issue 4): passim+l1, ssim+l1 and l1, each with the `free` and
# the `mirror` pose head, trained self-supervised with configs/cpu.yaml at an equal budget
# of STEPS optimisation steps (batch 4), then scored with `reflectdepth evaluate` on the
# whole test split (the shipped segmentation network gives the predicted-mask rows;
# --gt-mask adds the oracle rows), plus the constant-depth baseline on the same split.
#
#   bash benchmarks/ablation.sh                  # RUNS=runs/ablation STEPS=500 DATA=data/synth
#
# Each run is skipped when its evaluation JSON exists and resumes from its last checkpoint
# when interrupted. One run at a time: on two cores, parallel runs only slow each other.
set -euo pipefail
cd "$(dirname "$0")/.."
BIN="${VENV:-.venv}/bin"
DATA="${DATA:-data/synth}"
RUNS="${RUNS:-runs/ablation}"
STEPS="${STEPS:-500}"
SEG="${SEG:-src/reflectdepth/weights/default.safetensors}"
mkdir -p "$RUNS"

[ -f "$RUNS/constant.json" ] || "$BIN/reflectdepth" evaluate --data "$DATA" --split test \
    --baseline constant --no-progress --json "$RUNS/constant.json"

for loss in passim+l1 ssim+l1 l1; do
    for pose in mirror free; do
        run="$RUNS/${loss}_${pose}"
        [ -f "$run/eval.json" ] && continue
        if [ ! -f "$run/model.safetensors" ]; then
            if [ -f "$run/last.ckpt" ]; then
                "$BIN/reflectdepth" train-depth --data "$DATA" --out "$run" --resume
            else
                "$BIN/reflectdepth" train-depth --data "$DATA" --out "$run" \
                    --config configs/cpu.yaml loss="$loss" pose="$pose" max_steps="$STEPS" \
                    limit_val_batches=20 val_check_interval=250 check_val_every_n_epoch=null \
                    num_sanity_val_steps=0 progress_bar=false tensorboard=false
            fi
        fi
        "$BIN/reflectdepth" evaluate --data "$DATA" --split test --gt-mask --no-progress \
            --weights "$SEG" --weights "$run/model.safetensors" --json "$run/eval.json"
    done
done
"$BIN/python" benchmarks/ablation_table.py "$RUNS"
