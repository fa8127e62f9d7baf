#!/usr/bin/env bash
# Occlusion-aware photometric loss, A/B (issue 4, findings §9): the ablation's passim+l1 /
# mirror recipe (configs/cpu.yaml, STEPS steps) with the z-buffer visibility in the warp
# (`occlusion=true`); with it and the truncated loss (`pe_cap=auto`, so that hiding a pixel
# costs the no-match level instead of lowering the loss), also with seed 1; the plain recipe;
# `pe_cap=auto` alone; occlusion + cap with the PoseNet on Adam (lr 2e-4, as in findings §6)
# instead of the paper's SGD; and occlusion + cap with the pose supervised by the GT plane
# (findings §6's hybrid; not self-supervised). Each is scored by `reflectdepth evaluate` on
# the whole test split (GT-mask oracle rows beside the shipped segmentation's), plus the
# constant baseline, twice: the run's exported best checkpoint (eval.json) and its final
# state (eval_last.json).
#
#   bash research/occlusion.sh          # RUNS=runs/occlusion STEPS=500 DATA=data/synth
#   (ends by printing both tables with benchmarks/ablation_table.py --checkpoint best|last)
#
# Skips finished steps (exports, evaluation JSONs) and resumes interrupted runs. One run at
# a time: on two cores, parallel runs only slow each other.
set -euo pipefail
cd "$(dirname "$0")/.."
BIN="${VENV:-.venv}/bin"
DATA="${DATA:-data/synth}"
RUNS="${RUNS:-runs/occlusion}"
STEPS="${STEPS:-500}"
SEG="${SEG:-src/reflectdepth/weights/default.safetensors}"
mkdir -p "$RUNS"

evaluate() {  # evaluate WEIGHTS JSON
    [ -f "$2" ] || "$BIN/reflectdepth" evaluate --data "$DATA" --split test --gt-mask \
        --no-progress --weights "$SEG" --weights "$1" --json "$2"
}

export_last() {  # the run's final state as RUN/last/model.safetensors
    [ -f "$1/last/model.safetensors" ] && return
    "$BIN/python" - "$1" <<'PY'
import sys

from reflectdepth.training import export_checkpoint

print("exported", export_checkpoint(sys.argv[1], "last.ckpt"))
PY
}

run_one() {
    local run="$RUNS/$1"; shift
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
    # model.safetensors is the best of the validated checkpoints (GT AbsRel on the first 80
    # test images); last/ is the state after the final step, the one without that choice
    evaluate "$run/model.safetensors" "$run/eval.json"
    export_last "$run"
    evaluate "$run/last/model.safetensors" "$run/eval_last.json"
}

[ -f "$RUNS/constant.json" ] || "$BIN/reflectdepth" evaluate --data "$DATA" --split test \
    --baseline constant --no-progress --json "$RUNS/constant.json"
run_one passim+l1_mirror_occ occlusion=true
run_one passim+l1_mirror_occcap occlusion=true pe_cap=auto
run_one passim+l1_mirror_occcap_s1 occlusion=true pe_cap=auto seed=1
run_one passim+l1_mirror
run_one passim+l1_mirror_cap pe_cap=auto
run_one passim+l1_mirror_occcap_adam occlusion=true pe_cap=auto pose_optimizer=adam pose_lr=2e-4
run_one passim+l1_mirror_occcap_gtpose occlusion=true pe_cap=auto pose_supervision=gt \
    pose_optimizer=adam pose_lr=2e-4
for checkpoint in best last; do
    "$BIN/python" benchmarks/ablation_table.py "$RUNS" --checkpoint "$checkpoint" --names \
        passim+l1_mirror passim+l1_mirror_occ passim+l1_mirror_occcap \
        passim+l1_mirror_occcap_s1 passim+l1_mirror_cap passim+l1_mirror_occcap_adam \
        passim+l1_mirror_occcap_gtpose
done
