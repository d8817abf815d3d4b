#!/usr/bin/env bash
# GPU streaming benchmark of the online loop (issue 5): full configuration at 320x256, bf16 autocast, batch 1,
# frame by frame through Reconstructor.step (network + cameras + the memory policy's check).
# Runs the paper's `endo3r` memory without a flow network (uncertainty check off), with DIS flow (OpenCV, CPU) and
# with RAFT on the GPU (RAFT_WEIGHTS=<raft_large .pth>; default `random`: random weights saved and loaded through
# the real loading path, timing only), plus `spann3r`; cameras by pycolmap RANSAC (CPU) and by the Gauss-Newton
# backend on the GPU, pipelined (cameras + memory check overlapping the next network step), and with the network's
# fixed-shape parts compiled (CUDA graphs). Then bench/cameras.py
# times every camera backend on a realistic pointmap (random weights are RANSAC's worst case, so the stream's
# pycolmap times are an upper bound). Each run ends with 5 profiled steps (top kernels, launches per step).
# Reports fps end to end and of the network alone, the time in cameras and in the memory check, and peak GPU
# memory. Between the main runs and the variants, bench/train_step.py times the real training step (full model,
# bf16-mixed, batch 2 of 8-frame 320x256 clips of the prepared synthetic mix) and its peak memory.
# Last, bench/gpu_checks.py compares the CUDA-graph network with the eager one on the same frames and lists the
# host syncs of one frame (torch.cuda.set_sync_debug_mode) with their source lines.
# Writes gpu.json (main runs), train_step_cuda.json, gpu_variants.json, cameras_cuda.json, gpu_checks_cuda.json,
# or the same with _dryrun_<device> (other devices), under bench/results/, or under $DEVICE_OUT when set (the
# device tool's $OUT; copy them into bench/results/ after).
#
#   bench/gpu_wheels.sh                   # here, once: wheels of what the GPU image lacks, into .whl/
#   bench/gpu.sh                          # on the GPU machine (device tool: carry [".whl"], DEVICE_OUT=$OUT)
#   bench/gpu.sh --device cpu --frames 3  # dry run of the whole script on the CPU
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
[ -x "$PY" ] || PY=python3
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
# The GPU image has torch, torchvision, Lightning, OpenCV, numpy, h5py, tqdm but not pycolmap / omegaconf /
# webdataset: install the carried wheels (bench/gpu_wheels.sh) beside it, never over its torch.
if ! "$PY" -c "import pycolmap, omegaconf, webdataset" 2>/dev/null; then
  if ls .whl/*.whl >/dev/null 2>&1; then
    "$PY" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/endo3r_site .whl/*.whl
    export PYTHONPATH=/tmp/endo3r_site${PYTHONPATH:+:$PYTHONPATH}
  else
    echo "pycolmap / omegaconf / webdataset missing and no .whl/ folder: run bench/gpu_wheels.sh first" >&2; exit 1
  fi
fi
export PYTHONUNBUFFERED=1
# With DEVICE_OUT (the device tool's $OUT) results are written there directly, after every run, so a call cut
# short by its time limit still brings back what it measured.
OUTDIR=${DEVICE_OUT:-bench/results}
if [ "$DEVICE" = cuda ]; then
  SUFFIX=""
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv || true
  THREADS=${THREADS:-8}
  PROFILE=${PROFILE:-5}   # torch.profiler over 5 steps after each stream: top kernels, launches per step
  TRAIN_ARGS="--device cuda --model full --precision bf16-mixed --steps 25 --warmup 5 --workers 4"
else
  SUFFIX="_dryrun_${DEVICE}"
  THREADS=${THREADS:-2}
  PROFILE=${PROFILE:-0}
  TRAIN_ARGS="--device cpu --model tiny --precision 32-true --steps 3 --warmup 1 --workers 0 --frames 12 --size 80x64"
fi
RESULT=${RESULT:-$OUTDIR/gpu${SUFFIX}.json}
GN="pnp.backend=gauss_newton"
# The fixed-shape parts as CUDA graphs (Endo3R.compile_static): launch overhead is what a batch-1 step of small
# kernels mostly costs; a failure there is recorded in the JSON and the other runs stand.
# Most telling first (the results are kept run by run): the eager network without flow, the CUDA-graph run that
# the 60 fps goal rests on (not in the CPU dry run: inductor needs many minutes for the full model there), RAFT on
# the GPU, then the variants. pipeline=true: cameras + memory check of frame t-1 on a CPU worker while the GPU
# runs frame t+1 (pycolmap cameras, where the overlap matters most).
MAIN="endo3r:none:$GN"
if [ "$DEVICE" = cuda ]; then
  MAIN="$MAIN,endo3r:dis:$GN;compile=reduce-overhead"
fi
MAIN="$MAIN,endo3r:raft:$GN"
VARIANTS="endo3r:none,endo3r:dis:$GN,spann3r:none:$GN,endo3r:dis:pipeline=true"
if [ "$DEVICE" = cuda ]; then
  VARIANTS="$VARIANTS,endo3r:dis:pipeline=true;compile=reduce-overhead"
fi
# Latency windows scale with the stream: early = frames [F/6, F/2), late = the last F/3 (bench/stream.py).
stream() {
  "$PY" bench/stream.py --model full --device "$DEVICE" --bf16 --frames "$FRAMES" --threads "$THREADS" \
    --raft-weights "$RAFT_WEIGHTS" --out "$1" --profile-frames "$PROFILE" --runs "$2"
  echo "wrote $1"
}
stream "$RESULT" "$MAIN"
# The training step: a failure (out of memory, a device bug) is recorded in its JSON and the variants still run.
TRAIN_RESULT=$(dirname "$RESULT")/train_step${SUFFIX:-_cuda}.json
# shellcheck disable=SC2086
"$PY" bench/train_step.py $TRAIN_ARGS --out "$TRAIN_RESULT" || echo "train_step failed (see $TRAIN_RESULT)"
stream "$(dirname "$RESULT")/gpu_variants${SUFFIX}.json" "$VARIANTS"
CAMERAS=$(dirname "$RESULT")/cameras_${DEVICE}.json
"$PY" bench/cameras.py --device "$DEVICE" --threads 1 --out "$CAMERAS"
echo "wrote $CAMERAS"
# Last: the compiled network against the eager one on the same frames, and the host syncs of one frame.
CHECKS=$(dirname "$RESULT")/gpu_checks${SUFFIX:-_cuda}.json
if [ "$DEVICE" = cuda ]; then CHECK_ARGS="--device cuda --model full"; else
  CHECK_ARGS="--device $DEVICE --model tiny --compile none --frames 4"; fi
# shellcheck disable=SC2086
"$PY" bench/gpu_checks.py $CHECK_ARGS --out "$CHECKS" || echo "gpu_checks failed (see $CHECKS)"
