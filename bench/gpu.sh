#!/usr/bin/env bash
# GPU streaming benchmark of the online loop (issue 5): full configuration at 320x256, bf16 autocast, batch 1,
# frame by frame through Reconstructor.step (network + PnP cameras + the memory policy's check).
# Runs: the paper's `endo3r` memory without a flow network (uncertainty check off), with DIS flow (OpenCV, CPU) and
# with RAFT on the GPU (RAFT_WEIGHTS=<raft_large .pth>; default `random`: random weights saved and loaded through the
# real loading path, timing only), plus `spann3r`. Reports fps end to end and of the network alone, the time in
# cameras and in the memory check, and peak GPU memory (torch.cuda.max_memory_allocated).
# Writes bench/results/gpu.json (CUDA) or bench/results/gpu_dryrun_<device>.json (any other device).
#
#   bench/gpu.sh                          # on a GPU machine: 200 frames per run
#   bench/gpu.sh --device cpu --frames 3  # dry run of the whole script on the CPU
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
[ -x "$PY" ] || PY=python
DEVICE=cuda
FRAMES=${FRAMES:-200}
RAFT_WEIGHTS=${RAFT_WEIGHTS:-random}
while [ $# -gt 0 ]; do
  case "$1" in
    --device) DEVICE=$2; shift 2 ;;
    --frames) FRAMES=$2; shift 2 ;;
    --raft-weights) RAFT_WEIGHTS=$2; shift 2 ;;
    *) echo "usage: bench/gpu.sh [--device cuda|cpu] [--frames N] [--raft-weights FILE|random]" >&2; exit 2 ;;
  esac
done
if [ "$DEVICE" = cuda ]; then
  OUT=${OUT:-bench/results/gpu.json}
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv || true
  THREADS=${THREADS:-8}
else
  OUT=${OUT:-bench/results/gpu_dryrun_${DEVICE}.json}
  THREADS=${THREADS:-2}
fi
# Latency windows scale with the stream: early = frames [F/6, F/2), late = the last F/3 (bench/stream.py).
"$PY" bench/stream.py --config full --device "$DEVICE" --bf16 --frames "$FRAMES" --threads "$THREADS" \
  --raft-weights "$RAFT_WEIGHTS" --runs "endo3r:none,endo3r:dis,endo3r:raft,spann3r:none" --out "$OUT"
echo "wrote $OUT"
