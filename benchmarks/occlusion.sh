#!/usr/bin/env bash
# Occlusion-aware photometric loss, A/B (issue 4, findings §9): the ablation's passim+l1 /
# mirror recipe (configs/cpu.yaml, STEPS steps) with the z-buffer visibility in the warp
# (`occlusion=true`), with it and the truncated loss (`pe_cap=auto`, so that hiding a pixel
# costs the no-match level instead of lowering the loss), the plain recipe and `pe_cap=auto`
# alone, and occlusion + cap with the PoseNet on Adam (lr 2e-4, as in findings §6) instead
# of the paper's SGD; each scored by `reflectdepth evaluate` on the whole test split (GT-mask
# oracle rows beside the shipped segmentation's), plus the constant-depth baseline.
#
#   bash benchmarks/occlusion.sh          # RUNS=runs/occlusion STEPS=500 DATA=data/synth
#   python benchmarks/ablation_table.py runs/occlusion --names passim+l1_mirror \
#       passim+l1_mirror_occ passim+l1_mirror_occcap passim+l1_mirror_cap \
#       passim+l1_mirror_occcap_adam
#
# Skips runs whose eval.json exists and resumes interrupted ones. One run at a time.
set -euo pipefail
cd "$(dirname "$0")/.."
BIN="${VENV:-.venv}/bin"
DATA="${DATA:-data/synth}"
RUNS="${RUNS:-runs/occlusion}"
STEPS="${STEPS:-500}"
SEG="${SEG:-src/reflectdepth/weights/default.safetensors}"
mkdir -p "$RUNS"

run_one() {
    local run="$RUNS/$1"; shift
    [ -f "$run/eval.json" ] && return
    if [ ! -f "$run/model.safetensors" ]; then
        if [ -f "$run/last.ckpt" ]; then
            "$BIN/reflectdepth" train-depth --data "$DATA" --out "$run" --resume
        else
            "$BIN/reflectdepth" train-depth --data "$DATA" --out "$run" \
                --config configs/cpu.yaml loss=passim+l1 pose=mirror max_steps="$STEPS" \
                limit_val_batches=20 val_check_interval=250 check_val_every_n_epoch=null \
                num_sanity_val_steps=0 progress_bar=false tensorboard=false "$@"
        fi
    fi
    "$BIN/reflectdepth" evaluate --data "$DATA" --split test --gt-mask --no-progress \
        --weights "$SEG" --weights "$run/model.safetensors" --json "$run/eval.json"
}

[ -f "$RUNS/constant.json" ] || "$BIN/reflectdepth" evaluate --data "$DATA" --split test \
    --baseline constant --no-progress --json "$RUNS/constant.json"
run_one passim+l1_mirror_occ occlusion=true
run_one passim+l1_mirror_occcap occlusion=true pe_cap=auto
run_one passim+l1_mirror
run_one passim+l1_mirror_cap pe_cap=auto
run_one passim+l1_mirror_occcap_adam occlusion=true pe_cap=auto pose_optimizer=adam pose_lr=2e-4
"$BIN/python" benchmarks/ablation_table.py "$RUNS" --names passim+l1_mirror \
    passim+l1_mirror_occ passim+l1_mirror_occcap passim+l1_mirror_cap passim+l1_mirror_occcap_adam
