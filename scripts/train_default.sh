#!/usr/bin/env bash
# Reproduce the shipped default model (`make weights`): synthetic data, the CPU-sized
# segmentation and depth runs on generator version 1's scenes, both fine-tuned on the mix of
# versions 1 and 2 (canals, taller towns, bridges, boats, more trees, mountains: a prior that
# has seen more kinds of scene), then one merged export at src/reflectdepth/weights/default.*
# (float16 storage). The depth run is supervised by the generator's ground truth
# (configs/cpu_gt.yaml: depth and water plane); configs/cpu.yaml is the paper's
# self-supervised recipe, which does not yet beat a constant depth on these scenes. Both
# default-model configs train on photometric variants of the photos (photometric_aug: 0.8),
# for robustness to photos and renderers that are not our generator.
# Each step resumes or is skipped when its output exists, so an interrupted run continues.
set -euo pipefail
cd "$(dirname "$0")/.."
BIN="${VENV:-.venv}/bin"
DATA="${DATA:-data/synth}"
DATA2="${DATA2:-data/synth_v2}"
MIX="${MIX:-data/mix}"
RUNS="${RUNS:-runs}"

[ -f "$DATA/splits/train.txt" ] || "$BIN/reflectdepth" synth "$DATA" --num 2300 --size 256x128 --seed 0
[ -f "$DATA2/splits/train.txt" ] ||
    "$BIN/reflectdepth" synth "$DATA2" --num 2300 --size 256x128 --seed 1 --generator 2

train() {  # train KIND DATA RUN CONFIG [OVERRIDES]: start, or resume an interrupted run
    local kind="$1" data="$2" run="$3" config="$4"
    shift 4
    if [ -f "$run/model.safetensors" ]; then return; fi
    if [ -f "$run/last.ckpt" ]; then
        "$BIN/reflectdepth" "$kind" --data "$data" --out "$run" --resume
    else
        "$BIN/reflectdepth" "$kind" --data "$data" --out "$run" --config "$config" "$@"
    fi
}
train train-seg "$DATA" "$RUNS/default_seg" configs/seg_cpu.yaml
train train-depth "$DATA" "$RUNS/default_depth" configs/cpu_gt.yaml
"$BIN/python" scripts/mix_datasets.py "$MIX" "$DATA" "$DATA2"
train train-seg "$MIX" "$RUNS/default_seg_v2" configs/seg_cpu_finetune.yaml \
    "init_weights=$RUNS/default_seg/model.safetensors"
train train-depth "$MIX" "$RUNS/default_depth_v2" configs/cpu_gt_finetune.yaml \
    "init_weights=$RUNS/default_depth/model.safetensors"

mkdir -p src/reflectdepth/weights
"$BIN/python" -c "
from reflectdepth.training.export import merge_exports
import json, pathlib
out = merge_exports('src/reflectdepth/weights/default',
                    ['$RUNS/default_seg_v2/model.safetensors', '$RUNS/default_depth_v2/model.safetensors'],
                    storage_dtype='float16')
# the shipped prediction defaults: reflection plane, stereo level, stereo fusion (BENCHMARKS.md)
meta = pathlib.Path(out).with_suffix('.json')
config = json.loads(meta.read_text())
config['predict'] = {'plane': 'reflection', 'level': 'stereo', 'fuse': 'stereo'}
meta.write_text(json.dumps(config, indent=2) + '\\n')
print(out)
"
"$BIN/reflectdepth" evaluate --data "$DATA" --split test --json "$RUNS/default_eval.json"
"$BIN/reflectdepth" evaluate --data "$DATA2" --split test --json "$RUNS/default_eval_v2.json"
