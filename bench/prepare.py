"""Data-prep backend benchmark: frames/s per backend at 320x256 and cache bytes per frame (one JSON line).

Usage: .venv/bin/python bench/prepare.py [--frames N] [--threads K] [--learned]
Writes bench/results/prepare.json. Targets (issue 4): rectify + SGBM + DIS >= 25 frames/s on the development
machine; depth + flow + mask as float16 compressed HDF5 <= 200 KB per frame.
"""

from __future__ import annotations

import argparse
import json
import logging
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from endo3r.backends.h5io import write_frames_h5
from endo3r.backends.optical_flow import make_flow_backend
from endo3r.backends.rectify import Rectifier
from endo3r.backends.stereo_depth import make_stereo_backend
from endo3r.data.synthetic import SyntheticConfig, generate

log = logging.getLogger(__name__)


def best_rate(fn, items, repeats: int = 3) -> float:
    """Frames per second of `fn` over `items`, best of `repeats` passes (the machine is shared and noisy)."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for it in items:
            fn(it)
        best = min(best, time.perf_counter() - t0)
    return len(items) / best


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=8, help="synthetic frames to render and process")
    ap.add_argument("--threads", type=int, default=2, help="OpenCV / torch threads")
    ap.add_argument("--learned", action="store_true", help="also time random-weight raft_small / raft_large")
    ap.add_argument("--out", default="bench/results/prepare.json")
    a = ap.parse_args(argv)
    cv2.setNumThreads(a.threads)
    clip = generate(SyntheticConfig(num_frames=a.frames, width=320, height=256), progress=True)
    T = len(clip)
    rect = Rectifier(clip.stereo)
    stereo = make_stereo_backend("sgbm")
    flow = make_flow_backend("dis")
    f, B = rect.K_rect[0, 0], rect.baseline_mm
    idx = list(range(T))
    pairs = [rect.rectify_pair(clip.left[i], clip.right[i]) for i in idx]
    res: dict = {"bench": "prepare", "width": 320, "height": 256, "frames": T, "threads": a.threads}
    res["rectify_fps"] = best_rate(lambda i: rect.rectify_pair(clip.left[i], clip.right[i]), idx)
    res["sgbm_fps"] = best_rate(lambda i: stereo(*pairs[i], f, B, mask=rect.valid_left), idx)
    # DIS per frame = one fwd+bwd pair with its consistency masks (what the optical_flow stage stores per frame).
    res["dis_pair_fps"] = best_rate(lambda i: flow.pair(pairs[i][0], pairs[i + 1][0]), idx[:-1])

    def full(i):
        lr = rect.rectify_pair(clip.left[i], clip.right[i])
        stereo(*lr, f, B, mask=rect.valid_left)
        if i + 1 < T:
            flow.pair(lr[0], pairs[i + 1][0])

    res["rectify_sgbm_dis_fps"] = best_rate(full, idx)
    # Speed profile: OpenCV's internal left-right check and DIS at its preset pyramid level (less accurate masks).
    fast_stereo = make_stereo_backend("sgbm", lr_check="internal", clahe_clip=0.0)
    fast_flow = make_flow_backend("dis", finest_scale=None)

    def fast(i):
        lr = rect.rectify_pair(clip.left[i], clip.right[i])
        fast_stereo(*lr, f, B, mask=rect.valid_left)
        if i + 1 < T:
            fast_flow.pair(lr[0], pairs[i + 1][0])

    res["fast_profile_rectify_sgbm_dis_fps"] = best_rate(fast, idx)
    # Cache bytes per frame: depth + valid (stereo) and fwd/bwd flow + masks, float16, gzip + shuffle.
    depth = np.stack([stereo(*pairs[i], f, B, mask=rect.valid_left).depth_mm for i in idx])
    fl = [flow.pair(pairs[i][0], pairs[i + 1][0]) for i in idx[:-1]]
    with tempfile.TemporaryDirectory() as d:
        sizes = {}
        for name, arrays, quantum in [
            ("depth", {"depth": depth, "valid": depth > 0}, None),
            ("flow", {"flow_fwd": np.stack([p.fwd for p in fl]), "flow_bwd": np.stack([p.bwd for p in fl]),
                      "valid_fwd": np.stack([p.valid_fwd for p in fl]),
                      "valid_bwd": np.stack([p.valid_bwd for p in fl])}, {"flow_fwd": 1 / 64, "flow_bwd": 1 / 64}),
            ("flow_fwd_only", {"flow_fwd": np.stack([p.fwd for p in fl]),
                               "valid_fwd": np.stack([p.valid_fwd for p in fl])}, {"flow_fwd": 1 / 64}),
        ]:
            p = write_frames_h5(Path(d) / f"{name}.h5", arrays, quantum=quantum)
            sizes[name] = p.stat().st_size / len(next(iter(arrays.values())))
        res["cache_bytes_per_frame"] = {k: round(v) for k, v in sizes.items()}
        res["cache_bytes_depth_flow_mask"] = round(sizes["depth"] + sizes["flow"])
    if a.learned:
        import torch
        from torchvision.models import optical_flow as tvflow

        torch.set_num_threads(a.threads)
        with tempfile.TemporaryDirectory() as d:
            for name in ("raft_small", "raft_large"):
                pth = Path(d) / f"{name}.pth"
                torch.save(getattr(tvflow, name)(weights=None).state_dict(), pth)
                be = make_flow_backend("raft", model=name, weights=str(pth), num_flow_updates=12)
                res[f"{name}_pair_fps"] = best_rate(lambda i, be=be: be.pair(pairs[i][0], pairs[i + 1][0]), idx[:2], 1)
    res["targets"] = {"rectify_sgbm_dis_fps>=25": res["rectify_sgbm_dis_fps"] >= 25,
                      "cache_bytes_depth_flow_mask<=200KB": res["cache_bytes_depth_flow_mask"] <= 200_000}
    for k, v in list(res.items()):
        if isinstance(v, float):
            res[k] = round(v, 2)
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2) + "\n")
    print(json.dumps(res))
    return res


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO)
    main()
