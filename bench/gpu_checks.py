"""Correctness checks a first GPU session needs (one JSON line): compiled vs eager outputs, host syncs per frame.

Usage:
    python bench/gpu_checks.py --device cuda                    # what bench/gpu.sh runs (full model, bf16)
    python bench/gpu_checks.py --device cpu --model tiny --compile none --frames 4   # CPU dry run

The CUDA-graph path (`Reconstructor(compile="reduce-overhead")`, `Endo3R.compile_static`) that the 60 fps goal
rests on has never run against the eager network on a GPU. This streams the same synthetic frames through two
Reconstructors over identical random weights (seeded), one eager and one compiled, both with the same precision,
and records per frame the relative difference of depth and pointmap and the camera-centre distance, relative
to the scene depth. Then, on CUDA, one more eager frame runs under `torch.cuda.set_sync_debug_mode("warn")`,
which reports every host wait of the step (a `.item()`, a `.cpu()`, a boolean-mask index) with its source
line: what keeps the GPU idle between kernels. Cameras by the Gauss-Newton backend (on the device), memory
`endo3r` without flow, as the main stream run of bench/gpu.sh.

The parts run in their own `try` and the JSON is written after each: first the sync report (eager, cheap), then
the eager stream, then the compiled one (compilation can take minutes, or fail: its error is recorded under
`compile`). SIGTERM (bench/gpu.sh's `timeout`) stops the part in progress; later parts are marked skipped.
"""

from __future__ import annotations

import argparse
import copy
import sys
import time
import traceback
import warnings

import numpy as np
import torch
from _results import install_stop_handler, stop_signal, write_result  # noqa: E402  (bench/ is on sys.path when a script runs)

from endo3r.data.synthetic import SyntheticConfig, generate
from endo3r.model.config import ModelConfig
from endo3r.model.endo3r import Endo3R
from endo3r.reconstruct import Reconstructor


def _reconstructor(model: Endo3R, args, compile_mode: str | None = None) -> Reconstructor:
    """gpu.sh's main stream run: `endo3r` memory without flow, Gauss-Newton cameras on the device."""
    return Reconstructor(
        model,
        policy="endo3r",
        device=args.device,
        pnp={"backend": "gauss_newton"},
        flow=None,
        amp_dtype=torch.bfloat16 if args.bf16 else None,
        compile=compile_mode,
        fov=False,
    )


def _stream(model: Endo3R, frames: list[np.ndarray], args, compile_mode: str | None) -> tuple[list, float]:
    rec = _reconstructor(model, args, compile_mode)
    t0 = time.perf_counter()
    results = list(rec.run(frames))
    return results, time.perf_counter() - t0


def _rel(a: np.ndarray, b: np.ndarray, scale: float) -> float:
    ok = np.isfinite(a) & np.isfinite(b)
    return float(np.abs(a[ok] - b[ok]).max() / scale) if ok.any() else float("nan")


def compare(eager: list, compiled: list) -> dict:
    """Largest per-frame differences, relative to the eager pointmaps' median distance from the origin.

    The pointmap (the network and its memory read, frame-0 coordinates) is what the compiled parts produce; depth
    and camera centres also pass through the camera fit, which on random weights (a pointmap of no real scene)
    amplifies any rounding difference, so read those only with trained weights.
    """
    pairs = list(zip(eager, compiled, strict=True))
    scale = float(np.nanmedian(np.linalg.norm(np.stack([e.pts3d_world for e, _ in pairs]), axis=-1))) or 1.0
    pts = [_rel(e.pts3d_world, c.pts3d_world, scale) for e, c in pairs]
    conf = [_rel(e.conf, c.conf, float(np.nanmedian(np.abs(e.conf))) or 1.0) for e, c in pairs]
    depth = [_rel(e.depth, c.depth, scale) for e, c in pairs]
    centre = [float(np.linalg.norm(e.T_wc[:3, 3] - c.T_wc[:3, 3]) / scale) for e, c in pairs]
    return {
        "frames": len(pairs),
        "scale": round(scale, 6),
        "pts3d_max_rel": max(pts),
        "pts3d_max_rel_per_frame": [round(v, 6) for v in pts],
        "conf_max_rel": max(conf),
        "depth_max_rel_through_cameras": max(depth),
        "camera_centre_max_rel": max(centre),
    }


def sync_report(model: Endo3R, frames: list[np.ndarray], args) -> dict:
    """Host waits of one steady-state eager frame, with the source lines that cause them (CUDA only)."""
    rec = _reconstructor(model, args)
    for f in frames[:-1]:
        rec.step(f)
    torch.cuda.synchronize()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        torch.cuda.set_sync_debug_mode("warn")
        try:
            rec.step(frames[-1])
            torch.cuda.synchronize()
        finally:
            torch.cuda.set_sync_debug_mode("default")
    where: dict[str, int] = {}
    for w in caught:
        key = f"{w.filename}:{w.lineno}"
        where[key] = where.get(key, 0) + 1
    top = sorted(where.items(), key=lambda kv: -kv[1])[:25]
    return {"syncs_per_frame": len(caught), "by_line": [{"where": k, "count": n} for k, n in top]}


def _error(err: BaseException) -> dict:
    return {"error": f"{type(err).__name__}: {err}", "traceback_tail": traceback.format_exc().splitlines()[-8:]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--model", default="full", choices=["full", "tiny"], help="model configuration")
    ap.add_argument("--frames", type=int, default=20, help="stream length of the comparison")
    ap.add_argument("--compile", default="reduce-overhead", help="torch.compile mode, or 'none' to skip")
    ap.add_argument("--fp32", action="store_true", help="fp32 instead of bf16 autocast")
    ap.add_argument("--out", default=None, help="result file (default bench/results/gpu_checks_<device>.json)")
    args = ap.parse_args()
    args.bf16 = not args.fp32
    record: dict = {
        "bench": "gpu_checks",
        "device": args.device,
        "model": args.model,
        "bf16": args.bf16,
        "compile_mode": None if args.compile == "none" else args.compile,
    }
    out = args.out or f"gpu_checks_{args.device.split(':')[0]}.json"
    install_stop_handler()
    failed: list[str] = []
    state: dict = {}
    written: list = []  # the path write_result resolved `out` to (a bare name lands under bench/results/)

    def part(key: str, fn, needs: tuple[str, ...] = ()) -> None:
        """record[key] = fn() or its error; the JSON is rewritten after every part (a time limit keeps the rest)."""
        missing = [k for k in needs if k not in state]
        if state.get("stopped"):
            record[key] = {"skipped": "stopped by a time limit"}
        elif missing:
            record[key] = {"skipped": f"needs {missing}, which failed"}
        else:
            try:
                record[key] = fn()
            except Exception as err:  # recorded, so a GPU session still brings back why
                record[key] = _error(err)
                failed.append(key)
                state["stopped"] = stop_signal() is not None
        record["failed"] = failed
        written.append(write_result(record, out, device=args.device))

    def setup() -> dict:
        torch.manual_seed(0)
        cfg = ModelConfig.full() if args.model == "full" else ModelConfig.tiny()
        h, w = cfg.img_size
        clip = generate(SyntheticConfig(num_frames=args.frames, width=w, height=h, seed=100, rig="rectified"))
        state["frames"] = list(clip.left)
        state["base"] = Endo3R(cfg).eval()
        return {"frames": args.frames, "img_size": {"width": w, "height": h}}

    def run_sync() -> dict:
        return sync_report(copy.deepcopy(state["base"]), state["frames"][: min(6, args.frames)], args)

    def run_eager() -> dict:
        results, seconds = _stream(copy.deepcopy(state["base"]), state["frames"], args, None)
        state["eager"] = results
        return {"wall_s": round(seconds, 3), "frames": len(results)}

    def run_compiled() -> dict:
        compiled, seconds = _stream(copy.deepcopy(state["base"]), state["frames"], args, args.compile)
        return {"mode": args.compile, "wall_s_with_compilation": round(seconds, 3), **compare(state["eager"], compiled)}

    part("setup", setup)
    # The cheap eager parts first: a compilation that fails or runs out of time must not cost them.
    if args.device.startswith("cuda"):
        part("sync", run_sync, needs=("base",))
    part("eager", run_eager, needs=("base",))
    if args.compile != "none":
        part("compile", run_compiled, needs=("base", "eager"))
    print(f"bench/gpu_checks.py: wrote {written[-1]}", file=sys.stderr)
    if failed:
        sys.exit(1)


if __name__ == "__main__":
    main()
