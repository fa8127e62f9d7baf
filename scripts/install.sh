#!/usr/bin/env bash
# Create (or update) a virtual environment with reflectdepth, its web page (the [web] extra:
# gradio) and its test tools.
# torch/torchvision are pinned here only (the package metadata gives ranges): on the
# project's machines these releases are on local disk, elsewhere pip fetches them.
set -euo pipefail
VENV="${1:-.venv}"
PY="${PYTHON:-python3}"
[ -x "$VENV/bin/python" ] || "$PY" -m venv "$VENV"
"$VENV/bin/python" -m pip install -q --upgrade pip
if ! "$VENV/bin/python" -c "import torch, torchvision" 2>/dev/null; then
    "$VENV/bin/python" -m pip install -q "torch==2.14.1" "torchvision==0.29.1" \
        || "$VENV/bin/python" -m pip install -q "torch>=2.2" "torchvision>=0.17"
fi
"$VENV/bin/python" -m pip install -q -e ".[dev,web]"
