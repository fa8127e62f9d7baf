#!/usr/bin/env bash
# The ingredients of `reflectdepth adapt` (issue 15), each at an equal budget of STEPS
# optimisation steps on the unlabeled photos PHOTOS, scored with `reflectdepth evaluate` on
# the labeled DEV set (measurement only: nothing here picks a value from it):
#
#   full          the default objective (stereo shape + level, prior distillation)
#   stereo_only   prior_weight=0        (no distillation of the initial model's shape)
#   prior_only    stereo_weight=0       (the control: no reflection signal at all)
#   no_level      stereo_level_weight=0 (the stereo gives the shape only)
#
#   bash benchmarks/adapt_ablation.sh    # PHOTOS=../shared/foreign/pool DEV=../shared/foreign/dev
#                                        # RUNS=runs/adapt_ablation STEPS=500 PREPARED=runs/adapt
#
# PREPARED: a finished adapt run whose prepared photos (masks, prior, stereo depth) are
# copied into each run instead of being computed again (same photos, same settings).
# A run is skipped when its evaluation exists; one run at a time (two cores).
set -euo pipefail
cd "$(dirname "$0")/.."
BIN="${VENV:-.venv}/bin"
PHOTOS="${PHOTOS:-../shared/foreign/pool}"
DEV="${DEV:-../shared/foreign/dev}"
RUNS="${RUNS:-runs/adapt_ablation}"
STEPS="${STEPS:-500}"
PREPARED="${PREPARED:-}"
mkdir -p "$RUNS"

declare -A VARIANTS=(
    [full]=""
    [stereo_only]="prior_weight=0"
    [prior_only]="stereo_weight=0"
    [no_level]="stereo_level_weight=0"
)
for name in full stereo_only prior_only no_level; do
    run="$RUNS/$name"
    [ -f "$run/eval.json" ] && continue
    mkdir -p "$run"
    if [ -n "$PREPARED" ] && [ ! -f "$run/prepared.safetensors" ]; then
        cp "$PREPARED/prepared.safetensors" "$PREPARED/prepared.json" "$run/"
    fi
    if [ ! -f "$run/model.safetensors" ]; then
        resume=""
        [ -f "$run/last.ckpt" ] && resume="--resume"
        # shellcheck disable=SC2086
        "$BIN/reflectdepth" adapt "$PHOTOS" --out "$run" --steps "$STEPS" --no-progress \
            $resume ${VARIANTS[$name]}
    fi
    "$BIN/reflectdepth" evaluate --data "$DEV" --split test --no-progress \
        --weights "$run/model.safetensors" --json "$run/eval.json" --per-image "$run/eval.csv"
done
