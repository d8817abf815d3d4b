"""Camera recovery cost on a realistic pointmap, per PnP backend and device (JSON).

`bench/stream.py` runs random weights, whose pointmaps are RANSAC's worst case (almost no inliers: pycolmap then
spends its whole trial budget), so its camera times bound the cost from above. This benchmark times
`endo3r.model.cameras.pose_from_pointmap` on what a trained network gives: a smooth tissue surface at 320x256
(40-120 mm), seen from a known camera, with pixel-scale noise on the 3D points and a share of gross outliers; the
Gauss-Newton backend starts from the previous frame's camera (1 mm and 1 degree away), as in a stream.
Reports the median time per frame and the error of the recovered camera centre / rotation against the truth.

    python bench/cameras.py                          # CPU: pycolmap, opencv, gauss_newton
    python bench/cameras.py --device cuda            # gauss_newton on the GPU too (what gpu.sh runs)
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from _results import write_result  # noqa: E402  (bench/ is on sys.path when a script runs)

from endo3r.geometry.camera import depth_to_pts3d_cam, transform_points  # noqa: E402
from endo3r.model.cameras import pose_from_pointmap  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"


def _rotation(angle_deg: float, axis) -> np.ndarray:
    a = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    kx = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    t = math.radians(angle_deg)
    return np.eye(3) + math.sin(t) * kx + (1 - math.cos(t)) * kx @ kx


def scene(h: int, w: int, noise_mm: float, outliers: float, seed: int):
    """(pts3d_world (1,H,W,3), K (1,3,3), T_wc (1,4,4) truth, T_wc_prev (1,4,4)) as float64 CPU tensors."""
    rng = np.random.default_rng(seed)
    f = 0.9 * w
    K = torch.tensor([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]], dtype=torch.float64)[None]
    v, u = np.mgrid[0:h, 0:w] / np.array([h, w]).reshape(2, 1, 1)
    depth = 80 + 30 * np.sin(3.1 * u + 0.7) * np.cos(2.3 * v) + 10 * u  # a tilted, folded tissue surface
    pts_cam = depth_to_pts3d_cam(torch.as_tensor(depth)[None], K)
    T_wc = np.eye(4)
    T_wc[:3, :3], T_wc[:3, 3] = _rotation(12.0, rng.normal(size=3)), rng.normal(scale=15.0, size=3)
    T_wc = torch.as_tensor(T_wc)[None]
    pts = transform_points(T_wc, pts_cam.reshape(1, -1, 3)).reshape(1, h, w, 3)
    pts = pts + torch.as_tensor(rng.normal(scale=noise_mm, size=pts.shape))
    bad = torch.as_tensor(rng.random((1, h, w)) < outliers)
    pts[bad] += torch.as_tensor(rng.normal(scale=20.0, size=(int(bad.sum()), 3)))
    step = np.eye(4)
    step[:3, :3], step[:3, 3] = _rotation(1.0, rng.normal(size=3)), rng.normal(size=3) / math.sqrt(3)
    return pts, K, T_wc, T_wc @ torch.as_tensor(step)[None]


def _errors(T_est: torch.Tensor, T_true: torch.Tensor) -> tuple[float, float]:
    a, b = T_est[0].cpu().double().numpy(), T_true[0].numpy()
    c = (np.trace(a[:3, :3] @ b[:3, :3].T) - 1) / 2
    return float(np.linalg.norm(a[:3, 3] - b[:3, 3])), float(np.degrees(np.arccos(np.clip(c, -1, 1))))


def time_backend(backend: str, device: str, data, repeats: int) -> dict:
    """Median / mean ms per frame of one backend (first call untimed) and its pose errors."""
    pts, K, T_true, T_prev = data
    pts, K = pts.to(device, torch.float32), K.to(device)
    kwargs = {"T_wc_init": T_prev.to(device)} if backend == "gauss_newton" else {}
    cuda = torch.device(device).type == "cuda"
    times, T = [], None
    for k in range(repeats + 1):
        if cuda:
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        T = pose_from_pointmap(pts, K, backend=backend, **kwargs)
        T_cpu = T.cpu()  # the stream hands each camera to numpy: the copy (and its sync) is part of the cost
        if k:
            times.append(time.perf_counter() - t0)
    centre_mm, rot_deg = _errors(T_cpu, T_true)
    return {
        "backend": backend,
        "device": device,
        "median_ms": 1e3 * float(np.median(times)),
        "mean_ms": 1e3 * float(np.mean(times)),
        "centre_error_mm": centre_mm,
        "rotation_error_deg": rot_deg,
    }


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cpu", help="device of the gauss_newton backend (RANSAC runs on the CPU)")
    p.add_argument("--size", type=int, nargs=2, default=[256, 320], metavar=("H", "W"))
    p.add_argument("--noise-mm", type=float, default=0.2, help="Gaussian noise on every 3D point")
    p.add_argument("--outliers", type=float, default=0.2, help="share of points moved by ~20 mm")
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    p.add_argument("--out", default=None, help="default bench/results/cameras_<device>.json")
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    data = scene(*a.size, a.noise_mm, a.outliers, seed=0)
    runs = [("pycolmap", "cpu"), ("opencv", "cpu"), ("gauss_newton", "cpu")]
    if a.device != "cpu":
        runs.append(("gauss_newton", a.device))
    results = [time_backend(b, d, data, a.repeats) for b, d in runs]
    record = {
        "bench": "cameras",
        "size_hw": a.size,
        "noise_mm": a.noise_mm,
        "outliers": a.outliers,
        "threads": a.threads,
        "results": results,
    }
    write_result(record, a.out or f"cameras_{a.device.replace(':', '')}.json", device=a.device)
    return record


if __name__ == "__main__":
    main()
