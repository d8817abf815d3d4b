#!/usr/bin/env bash
# GPU benchmark of the online loop (issue 5): full configuration at 320x256, bf16 autocast, batch 1, frame by
# frame through Reconstructor.step (network + cameras + the memory policy's check), within a time budget.
#
# Steps, most valuable first; each runs under `timeout` with what is left of the budget, and one that fails or runs
# out of time never costs the others' JSONs (stream, train_step and gpu_checks write their JSON as they go and on
# SIGTERM, through bench/_results.py's install_stop_handler, which imports pycolmap before it sets the handler:
# pycolmap's glog installs an aborting SIGTERM handler at import; cameras, seconds long, writes at its end):
#   main      gpu.json: the paper's `endo3r` memory, eager, without a flow network (uncertainty check off), with
#             DIS flow (OpenCV, CPU) and with RAFT on the GPU (RAFT_WEIGHTS=<raft_large .pth>; default `random`:
#             random weights saved and loaded through the real loading path, timing only); Gauss-Newton cameras
#             on the GPU. fps end to end and of the network alone, time in cameras and in the memory check, peak
#             GPU memory; then 5 profiled steps per run (top kernels, launches per step).
#   compiled  gpu_compiled.json (and compiled_pipeline, gpu_compiled_pipeline.json, after variants, pipelined):
#             the network's fixed-shape parts
#             as CUDA graphs (Endo3R.compile_static, compile=reduce-overhead), the run the 60 fps goal rests on;
#             each in its own process, so CUDA-graph pools inflate no other run's peak memory (CUDA only: inductor
#             needs many minutes for the full model on a CPU).
#   cameras   cameras_cuda.json: every camera backend on a realistic pointmap (random weights are RANSAC's worst
#             case, so the stream's pycolmap times are an upper bound).
#   train     train_step_cuda.json: the real training step (full model, bf16-mixed, batch 2 of 8-frame 320x256
#             clips of the prepared synthetic mix), seconds per step and peak memory.
#   variants  gpu_variants.json: eager `endo3r` with pycolmap RANSAC cameras (CPU), `spann3r`, and pipelined
#             (cameras + memory check of frame t-1 on a CPU worker while the GPU runs frame t+1).
#   checks    gpu_checks_cuda.json: the host syncs of one frame (torch.cuda.set_sync_debug_mode) by source line,
#             and the CUDA-graph network against the eager one on the same frames.
# gpu_steps.json records every step's status (ok / failed / timeout / skipped: budget), exit status, wall and limit
# seconds, and the `environment` of bench/_results.py; it is rewritten before and after each step. Logs of each step go to a temp folder (a
# failed step prints its last lines), so a long log cannot push the step lines out of the device tool's output tail
# and the JSONs are the only files under $DEVICE_OUT (the device tool brings back at most 8).
# FRAMES=120 per stream: the first F/6 = 20 frames are warm-up (compilation and CUDA-graph recording included),
# fps is over the other 100; the flatness check compares frames [20, 60) with the last 40 (bench/stream.py).
# Results go under $DEVICE_OUT when set (the device tool's $OUT; copy them into bench/results/ after), else under
# bench/results/, with _dryrun_<device> in the names off CUDA. BUDGET (default 500 s on CUDA, 1800 s for the CPU
# dry run) bounds the whole script; RESERVE (20 s) is kept for the last writes and the copy back. On an H100 expect
# about 1 min for main, 1.5-4 min per compiled step (the second reuses the first's inductor cache), under 10 s for
# cameras, 1-2 min for train and 1-2 min for variants: checks is the first step the budget drops, then
# compiled_pipeline.
#
#   bench/gpu_wheels.sh                   # here, once: wheels of what the GPU image lacks, into .whl/
#   DEVICE_OUT=$OUT bash bench/gpu.sh     # on the GPU machine: device tool `run`, carry [".whl"], timeout_s 540
#   bench/gpu.sh --device cpu --frames 2  # dry run of the whole script on the CPU (a few minutes)
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
[ -x "$PY" ] || PY=python3
DEVICE=cuda
FRAMES=${FRAMES:-120}
RAFT_WEIGHTS=${RAFT_WEIGHTS:-random}
GPU_SH_ARGV=("$0" "$@")  # for gpu_steps.json's environment: the loop below consumes "$@"
while [ $# -gt 0 ]; do
  case "$1" in
    --device) DEVICE=$2; shift 2 ;;
    --frames) FRAMES=$2; shift 2 ;;
    --raft-weights) RAFT_WEIGHTS=$2; shift 2 ;;
    *) echo "usage: bench/gpu.sh [--device cuda|cpu] [--frames N] [--raft-weights FILE|random]" >&2; exit 2 ;;
  esac
done
if [ "$DEVICE" = cuda ]; then BUDGET=${BUDGET:-500}; else BUDGET=${BUDGET:-1800}; fi
RESERVE=${RESERVE:-20}
export PYTHONUNBUFFERED=1
OUTDIR=${DEVICE_OUT:-bench/results}
mkdir -p "$OUTDIR"
# Logs stay outside $DEVICE_OUT: the device tool brings back at most 8 files, and the 8 JSONs fill that.
LOGDIR=$(mktemp -d "${TMPDIR:-/tmp}/endo3r-gpu-sh.XXXXXX")
if [ "$DEVICE" = cuda ]; then
  SUFFIX=""
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv || true
  THREADS=${THREADS:-8}
  PROFILE=${PROFILE:-5}   # torch.profiler over 5 steps after each main stream: top kernels, launches per step
  TRAIN_ARGS="--device cuda --model full --precision bf16-mixed --steps 25 --warmup 5 --workers 4"
  CHECK_ARGS="--device cuda --model full"
else
  SUFFIX="_dryrun_${DEVICE}"
  THREADS=${THREADS:-2}
  PROFILE=${PROFILE:-0}
  TRAIN_ARGS="--device cpu --model tiny --precision 32-true --steps 3 --warmup 1 --workers 0 --frames 12 --size 80x64"
  CHECK_ARGS="--device $DEVICE --model tiny --compile none --frames 4"
fi
name() { echo "$OUTDIR/$1${SUFFIX:-${2:-}}.json"; }  # name BASE [CUDA_SUFFIX]

# ---- the step runner: budget, timeout, gpu_steps.json ---------------------------------------------------------
STEPS_JSON=$(name gpu_steps)
ROWS=()
FAILED=0
write_steps() {  # write_steps CURRENT_STEP|"" : atomically, so a cut-off call still brings back a valid file
  local IFS=,
  local fmt='{"bench": "gpu_steps", "device": "%s", "frames": %s, "budget_s": %s, "reserve_s": %s, "elapsed_s": %s,'
  fmt+=' "running": %s, "steps": [%s], "environment": %s}\n'
  # shellcheck disable=SC2059
  printf "$fmt" "$DEVICE" "$FRAMES" "$BUDGET" "$RESERVE" "$SECONDS" "${1:-null}" "${ROWS[*]-}" "$ENVIRONMENT" \
    > "$STEPS_JSON.tmp"
  mv "$STEPS_JSON.tmp" "$STEPS_JSON"
}
row() {  # row NAME STATUS RC WALL_S LIMIT_S OUT
  printf '{"name": "%s", "status": "%s", "rc": %s, "wall_s": %s, "limit_s": %s, "out": "%s"}' "$@"
}
# step NAME MIN_S CAP_S OUT CMD...: run CMD under `timeout` with min(CAP_S, what is left of the budget) seconds,
# or skip it when less than MIN_S is left (off CUDA CAP_S is ignored: the dry run's CPU times say nothing).
step() {
  local name=$1 min_s=$2 cap_s=$3 out=$4 rc=0 status t0 left limit
  shift 4
  left=$((BUDGET - RESERVE - SECONDS))
  if [ "$left" -lt "$min_s" ]; then
    echo "== $name: skipped: budget (${left}s left, needs ${min_s}s)"
    ROWS+=("$(row "$name" "skipped: budget" null 0 "$left" "$(basename "$out")")")
    write_steps
    return 0
  fi
  limit=$left
  if [ "$DEVICE" = cuda ] && [ "$cap_s" -lt "$limit" ]; then limit=$cap_s; fi
  echo "== $name: up to ${limit}s at ${SECONDS}s of ${BUDGET}s; log $LOGDIR/$name.log"
  write_steps "\"$name\""
  t0=$SECONDS
  # SIGTERM first (the scripts write what they have), SIGKILL 10 s later if one hangs in native code.
  timeout --kill-after=10 "$limit" "$@" > "$LOGDIR/$name.log" 2>&1 || rc=$?
  case $rc in
    0) status=ok ;;
    124 | 137) status=timeout ;;
    *) status=failed ;;
  esac
  [ "$rc" -eq 0 ] || { FAILED=1; tail -n 15 "$LOGDIR/$name.log" | cut -c1-400; }
  echo "== $name: $status (rc $rc, $((SECONDS - t0))s) -> $out"
  ROWS+=("$(row "$name" "$status" "$rc" $((SECONDS - t0)) "$limit" "$(basename "$out")")")
  write_steps
}
skip() {  # skip NAME WHY OUT
  echo "== $1: skipped: $2"
  ROWS+=("$(row "$1" "skipped: $2" null 0 0 "$(basename "$3")")")
  write_steps
}
stream() {  # stream OUT PROFILE_FRAMES RUNS: the command in CMD
  CMD=("$PY" bench/stream.py --model full --device "$DEVICE" --bf16 --frames "$FRAMES" --threads "$THREADS"
    --raft-weights "$RAFT_WEIGHTS" --out "$1" --profile-frames "$2" --runs "$3")
}

# The `environment` entry every bench record has (bench/_results.py), with torch imported so that its version and
# the GPUs are in it; argv is this script's command line. Taken before the first write: it needs only torch and the
# standard library (not the wheels installed below), and the tree is not yet dirtied by this run's own records.
# Failing to get it costs the entry, never a step.
ENVIRONMENT=$(timeout 60 "$PY" -c '
import json, sys
import torch
sys.path.insert(0, "bench")
from _results import environment
device, sys.argv = sys.argv[1], sys.argv[2:]
print(json.dumps(environment(device)))' "$DEVICE" "${GPU_SH_ARGV[@]}" 2>/dev/null) || ENVIRONMENT=null
[ -n "$ENVIRONMENT" ] || ENVIRONMENT=null
# The GPU image has torch, torchvision, Lightning, OpenCV, numpy, h5py, tqdm but not pycolmap / omegaconf /
# webdataset: install the carried wheels (bench/gpu_wheels.sh) beside it, never over its torch. Every step needs
# them, so a failure here ends the script (recorded in gpu_steps.json).
write_steps
if ! "$PY" -c "import pycolmap, omegaconf, webdataset" 2>/dev/null; then
  if ! ls .whl/*.whl >/dev/null 2>&1; then
    echo "pycolmap / omegaconf / webdataset missing and no .whl/ folder: run bench/gpu_wheels.sh first" >&2
    ROWS+=("$(row install "failed: no .whl/ folder" null 0 0 "")"); write_steps; exit 1
  fi
  step install 0 120 "/tmp/endo3r_site" "$PY" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir \
    --upgrade --target /tmp/endo3r_site .whl/*.whl
  [ "$FAILED" -eq 0 ] || exit 1
  export PYTHONPATH=/tmp/endo3r_site${PYTHONPATH:+:$PYTHONPATH}
fi

# ---- the runs ---------------------------------------------------------------------------------------------------
# pnp.backend=gauss_newton: cameras on the GPU, off the CPU critical path; pipeline=true: cameras + memory check on
# a CPU worker overlapping the next network step (with pycolmap cameras, where the overlap matters most).
GN="pnp.backend=gauss_newton"
MAIN="endo3r:none:$GN,endo3r:dis:$GN,endo3r:raft:$GN"
VARIANTS="endo3r:none,spann3r:none:$GN,endo3r:dis:pipeline=true"
OUT=$(name gpu); stream "$OUT" "$PROFILE" "$MAIN"; step main 60 240 "$OUT" "${CMD[@]}"
# The compiled (CUDA-graph) run right after the eager numbers: it is the one expected to reach the 60 fps goal, so
# it must not be the step the budget drops; in its own process, so its graph trees cannot inflate later peaks.
if [ "$DEVICE" = cuda ]; then
  OUT=$(name gpu_compiled)
  stream "$OUT" 0 "endo3r:dis:$GN;compile=reduce-overhead"; step compiled 120 240 "$OUT" "${CMD[@]}"
else
  skip compiled "cuda only" "$(name gpu_compiled)"
fi
OUT=$(name cameras _cuda); step cameras 20 60 "$OUT" "$PY" bench/cameras.py --device "$DEVICE" --threads 1 --out "$OUT"
# shellcheck disable=SC2086
OUT=$(name train_step _cuda); step train 60 150 "$OUT" "$PY" bench/train_step.py $TRAIN_ARGS --out "$OUT"
OUT=$(name gpu_variants); stream "$OUT" 0 "$VARIANTS"; step variants 60 150 "$OUT" "${CMD[@]}"
if [ "$DEVICE" = cuda ]; then
  OUT=$(name gpu_compiled_pipeline)
  stream "$OUT" 0 "endo3r:dis:pipeline=true;compile=reduce-overhead"; step compiled_pipeline 90 180 "$OUT" "${CMD[@]}"
else
  skip compiled_pipeline "cuda only" "$(name gpu_compiled_pipeline)"
fi
# shellcheck disable=SC2086
OUT=$(name gpu_checks _cuda); step checks 90 240 "$OUT" "$PY" bench/gpu_checks.py $CHECK_ARGS --out "$OUT"
write_steps
echo "gpu.sh: done in ${SECONDS}s of ${BUDGET}s; steps in $STEPS_JSON, logs in $LOGDIR"
exit "$FAILED"
