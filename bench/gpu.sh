#!/usr/bin/env bash
# GPU streaming benchmark: full config at 320x256, bf16 autocast, batch 1, spann3r memory; fps without and with
# a RAFT pass per frame (the flow network of the uncertainty check), peak GPU memory. Results: bench/results/gpu_*.json
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
FRAMES=${FRAMES:-200}
nvidia-smi --query-gpu=name,memory.total --format=csv || true
$PY bench/stream.py --full-only --full-frames "$FRAMES" --device cuda --bf16 --out bench/results/gpu_noflow.json
$PY bench/stream.py --full-only --full-frames "$FRAMES" --device cuda --bf16 --flow --out bench/results/gpu_flow.json
