"""Data-prep backend benchmark: frames/s per backend at 320x256 and cache bytes per frame (one JSON line).

Usage: .venv/bin/python bench/prepare.py [--frames N] [--workers K] [--repeats R] [--learned]
Writes bench/results/prepare.json. Targets (issue 4): rectify + SGBM + DIS >= 25 frames/s on the 2-core development
machine; depth + flow + mask as float16 compressed HDF5 <= 200 KB per frame.

Timing: the machine is shared, so wall time depends on everyone else's load. The primary figure is CPU time per
frame of this process (`time.process_time`, OpenCV on one thread), best of `--repeats` passes:
`*_cpu_fps` = 1 / CPU seconds per frame on one core, and `rectify_sgbm_dis_cpu_fps_2cores` = twice that, what two
free cores give with frame-level parallelism (OpenCV releases the GIL, so threads scale). `*_wall_fps` are the
measured wall-clock rates (one thread; and `rectify_sgbm_dis_wall_fps_pool` with `--workers` threads, each with its
own backend instances and single-threaded BLAS / OpenCV kernels, as the stages run them); `loadavg` is the
1-minute load when timing started. "before" = the settings of the first
version of the backends (SGBM right view at full resolution, DIS at pyramid level 0, flow quantised to 1/64 px),
"after" = the current defaults, both timed in the same run with the same code otherwise.
"""

from __future__ import annotations

import argparse
import logging
import os
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np
from _results import write_result  # noqa: E402  (bench/ is on sys.path when a script runs)
from threadpoolctl import threadpool_limits

from endo3r.backends.h5io import FLOW_QUANTUM_PX, write_frames_h5
from endo3r.backends.optical_flow import make_flow_backend
from endo3r.backends.rectify import Rectifier
from endo3r.backends.stereo_depth import make_stereo_backend
from endo3r.data.synthetic import SyntheticConfig, generate

log = logging.getLogger(__name__)

PROFILES = {
    "before": {
        "sgbm": {"lr_right_scale": 1, "lr_max_diff": 1.0},
        "dis": {"finest_scale": 0, "mask_erode_px": 0},
        "flow_quantum": 1 / 64,
    },
    "after": {"sgbm": {}, "dis": {}, "flow_quantum": FLOW_QUANTUM_PX},
}


def best_time(fn, items, repeats: int) -> tuple[float, float]:
    """Best (CPU seconds, wall seconds) per item of `fn` over `items` across `repeats` passes."""
    cpu, wall = float("inf"), float("inf")
    for _ in range(repeats):
        c0, w0 = time.process_time(), time.perf_counter()
        for it in items:
            fn(it)
        cpu = min(cpu, time.process_time() - c0)
        wall = min(wall, time.perf_counter() - w0)
    return cpu / len(items), wall / len(items)


def pool_wall(make_fn, items, workers: int, repeats: int) -> tuple[float, float]:
    """Best (CPU s, wall s) per item running `make_fn()`'s function on `items` in a thread pool."""
    local = threading.local()

    def run(it):
        if not hasattr(local, "fn"):
            local.fn = make_fn()  # OpenCV matchers keep state: one set per thread
        local.fn(it)

    # As stages._io.imap_frames runs them: single-threaded BLAS / OpenCV kernels inside the pool.
    with threadpool_limits(limits=1), ThreadPoolExecutor(workers) as ex:
        list(ex.map(run, items[:workers]))  # build per-thread backends outside the timed passes
        return best_time(lambda _: list(ex.map(run, items)), [None], repeats) if items else (0.0, 0.0)


def cache_bytes(depth: np.ndarray, pairs_flow: list, quantum: float, folder: Path) -> dict:
    """Bytes per frame of the depth and flow caches written as the stages write them (float16, gzip 4, shuffle)."""
    q = {"flow_fwd": quantum, "flow_bwd": quantum}
    flow = {
        "flow_fwd": np.stack([p.fwd for p in pairs_flow]),
        "flow_bwd": np.stack([p.bwd for p in pairs_flow]),
        "valid_fwd": np.stack([p.valid_fwd for p in pairs_flow]),
        "valid_bwd": np.stack([p.valid_bwd for p in pairs_flow]),
    }
    out = {}
    for name, arrays, quantum_map in [("depth", {"depth": depth, "valid": depth > 0}, None), ("flow", flow, q)]:
        c0 = time.process_time()
        path = write_frames_h5(folder / f"{name}.h5", arrays, quantum=quantum_map)
        n = len(next(iter(arrays.values())))
        out[name] = round(path.stat().st_size / n)
        out[f"{name}_write_cpu_ms"] = round((time.process_time() - c0) * 1000 / n, 2)
    out["depth_flow_mask"] = out["depth"] + out["flow"]
    return out


def run_profile(name: str, clip, rect: Rectifier, pairs: list, workers: int, repeats: int, folder: Path) -> dict:
    """Time one settings profile; returns its JSON fields."""
    prof = PROFILES[name]
    f, B = rect.K_rect[0, 0], rect.baseline_mm
    T = len(clip)
    idx = list(range(T))
    stereo = make_stereo_backend("sgbm", **prof["sgbm"])
    flow = make_flow_backend("dis", **prof["dis"])
    res: dict = {}
    cpu, wall = best_time(lambda i: rect.rectify_pair(clip.left[i], clip.right[i]), idx, repeats)
    res["rectify_cpu_fps"], res["rectify_wall_fps"] = 1 / cpu, 1 / wall
    cpu, wall = best_time(lambda i: stereo(*pairs[i], f, B, mask=rect.valid_left), idx, repeats)
    res["sgbm_cpu_fps"], res["sgbm_wall_fps"] = 1 / cpu, 1 / wall
    # DIS per frame = one fwd+bwd pair with its consistency masks (what the optical_flow stage stores per frame).
    cpu, wall = best_time(lambda i: flow.pair(pairs[i][0], pairs[i + 1][0]), idx[:-1], repeats)
    res["dis_pair_cpu_fps"], res["dis_pair_wall_fps"] = 1 / cpu, 1 / wall

    def make_full():
        st = make_stereo_backend("sgbm", **prof["sgbm"])
        fl = make_flow_backend("dis", **prof["dis"])

        def full(i):
            lr = rect.rectify_pair(clip.left[i], clip.right[i])
            st(*lr, f, B, mask=rect.valid_left)
            # Every frame costs one flow pair (the last frame pairs back with its predecessor).
            j = i + 1 if i + 1 < T else i - 1
            fl.pair(lr[0], pairs[j][0])

        return full

    cpu, wall = best_time(make_full(), idx, repeats)
    res["rectify_sgbm_dis_cpu_ms"] = cpu * 1000
    res["rectify_sgbm_dis_cpu_fps"], res["rectify_sgbm_dis_wall_fps"] = 1 / cpu, 1 / wall
    res["rectify_sgbm_dis_cpu_fps_2cores"] = 2 / cpu
    pcpu, pwall = pool_wall(make_full, idx, workers, repeats)
    res["rectify_sgbm_dis_wall_fps_pool"] = T / pwall  # one timed item = the whole clip
    res["rectify_sgbm_dis_pool_cpu_ms"] = pcpu * 1000 / T
    fl_pairs = [flow.pair(pairs[i][0], pairs[i + 1][0]) for i in idx[:-1]]
    depth = np.stack([stereo(*pairs[i], f, B, mask=rect.valid_left).depth_mm for i in idx])
    res["cache_bytes_per_frame"] = cache_bytes(depth, fl_pairs, prof["flow_quantum"], folder)
    res["flow_quantum_px"] = prof["flow_quantum"]
    # Accuracy of the flow on the raw left frames against the generator's flow (same as the tests).
    raw = [flow.pair(clip.left[i], clip.left[i + 1]) for i in idx[:-1]]
    epe = [
        float(np.linalg.norm(p.fwd - clip.flow_fwd[i], axis=-1)[~clip.occlusion[i]].mean()) for i, p in enumerate(raw)
    ]
    caught = [float((~p.valid_fwd[clip.occlusion[i]]).mean()) for i, p in enumerate(raw) if clip.occlusion[i].any()]
    res["dis_epe_unoccluded_px"] = float(np.mean(epe))
    res["dis_occlusions_caught_min"] = float(np.min(caught)) if caught else None
    return res


def _round(obj):
    if isinstance(obj, float):
        return round(obj, 4) if abs(obj) < 1 else round(obj, 2)
    if isinstance(obj, dict):
        return {k: _round(v) for k, v in obj.items()}
    return obj


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=8, help="synthetic frames to render and process")
    ap.add_argument("--workers", type=int, default=2, help="threads of the frame-level pool (wall-time figure)")
    ap.add_argument("--repeats", type=int, default=3, help="timed passes; the best is kept")
    ap.add_argument("--learned", action="store_true", help="also time random-weight raft_small / raft_large")
    ap.add_argument("--out", default="prepare.json", help="a name under bench/results/, or a path")
    a = ap.parse_args(argv)
    if a.frames < 2:
        raise ValueError(f"--frames must be >= 2 (flow needs pairs), got {a.frames}")
    cv2.setNumThreads(1)  # single-threaded kernels: CPU time per frame is then a per-core figure
    clip = generate(SyntheticConfig(num_frames=a.frames, width=320, height=256), progress=True)
    rect = Rectifier(clip.stereo)
    pairs = [rect.rectify_pair(clip.left[i], clip.right[i]) for i in range(len(clip))]
    res: dict = {
        "bench": "prepare",
        "width": 320,
        "height": 256,
        "frames": len(clip),
        "workers": a.workers,
        "opencv_threads": 1,
        "timing": "cpu = time.process_time per frame (primary), wall = perf_counter",
        "loadavg": round(os.getloadavg()[0], 2),
        "cpu_count": os.cpu_count(),
    }
    with tempfile.TemporaryDirectory() as d:
        for name in PROFILES:
            res[name] = run_profile(name, clip, rect, pairs, a.workers, a.repeats, Path(d))
    after = res["after"]
    # Headline fields (the current defaults).
    res["rectify_fps"] = after["rectify_cpu_fps"]
    res["sgbm_fps"] = after["sgbm_cpu_fps"]
    res["dis_pair_fps"] = after["dis_pair_cpu_fps"]
    res["rectify_sgbm_dis_fps"] = after["rectify_sgbm_dis_cpu_fps_2cores"]
    res["rectify_sgbm_dis_wall_fps_pool"] = after["rectify_sgbm_dis_wall_fps_pool"]
    res["cache_bytes_depth_flow_mask"] = after["cache_bytes_per_frame"]["depth_flow_mask"]
    if a.learned:
        import torch
        from torchvision.models import optical_flow as tvflow

        torch.set_num_threads(1)
        with tempfile.TemporaryDirectory() as d:
            for name in ("raft_small", "raft_large"):
                pth = Path(d) / f"{name}.pth"
                torch.save(getattr(tvflow, name)(weights=None).state_dict(), pth)
                be = make_flow_backend("raft", model=name, weights=str(pth), num_flow_updates=12)
                cpu, _ = best_time(lambda i, be=be: be.pair(pairs[i][0], pairs[i + 1][0]), [0], 1)
                res[f"{name}_pair_cpu_fps"] = 1 / cpu
    res["targets"] = {
        "rectify_sgbm_dis_fps>=25 (cpu, 2 cores)": res["rectify_sgbm_dis_fps"] >= 25,
        "rectify_sgbm_dis_wall_fps_pool>=25": res["rectify_sgbm_dis_wall_fps_pool"] >= 25,
        "cache_bytes_depth_flow_mask<=200KB": res["cache_bytes_depth_flow_mask"] <= 200_000,
    }
    res = _round(res)
    write_result(res, a.out)
    return res


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO)
    main()
