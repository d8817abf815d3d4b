"""Benchmark of `ResultWriter`'s point cloud over a long stream: per-frame cost and cloud quality (JSON).

Synthetic frames: a camera 50 mm above a wavy tissue surface (320x256, f = 280 px) loops over a 60 x 40 mm field
three times, so the same tissue is seen again and again, as in a long procedure. Each pointmap has Gaussian depth
noise (sigma 0.3 mm) and 0.5% flying pixels (depth off by up to +-5 mm, lower confidence). Every run feeds the same
frames through `ResultWriter.add` (depth npy + png written to a temporary folder; no images, no preview) and reports
ms per frame of the whole `add` and of its point-cloud part alone (`_offer` for voxel=None, `VoxelFusion.add`
otherwise), `close()` time, the points written, and their distance to the true surface (median, 95th percentile,
share beyond 1 mm, and the median of those within 1 mm). Voxel runs also report the cloud at min_views 2 and 3 (the
same grid, filtered), to judge whether dropping rarely seen voxels should be the default.

    python bench/writer.py     # 2000 frames at voxel 0.5 and 1.0 mm, 0.5 capped at 200k voxels; 300 at voxel=None
    python bench/writer.py --frames 200 --none-frames 200 --out bench/results/writer_quick.json

voxel=None runs fewer frames by default: once its cloud holds max_points (2M; after ~100 frames here), every
frame re-samples all of it, and its per-frame cost and point quality are steady from then on.
"""

from __future__ import annotations

import argparse
import functools
import logging
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from _results import write_result  # noqa: E402  (bench/ is on sys.path when a script runs)

from endo3r.export.ply import read_ply  # noqa: E402
from endo3r.export.writer import ResultWriter  # noqa: E402
from endo3r.reconstruct import FrameResult  # noqa: E402

H, W, FOCAL, HEIGHT_MM = 256, 320, 280.0, 50.0


def surface(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Height (mm, along the camera's +z) of the synthetic tissue at world (x, y)."""
    return HEIGHT_MM + 4.0 * np.sin(x / 9.0) * np.cos(y / 7.0) + 1.5 * np.sin(x / 2.5 + y / 3.0)


def frames(n: int, seed: int = 0):
    """`n` FrameResults of the looping camera (world = the first camera's axes)."""
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[:H, :W].astype(np.float64)
    rx, ry = (u - W / 2) / FOCAL, (v - H / 2) / FOCAL
    K = np.array([[FOCAL, 0, W / 2], [0, FOCAL, H / 2], [0, 0, 1]])
    for i in range(n):
        phase = 2 * np.pi * 3 * i / n  # three loops over the field
        cx, cy = 30.0 * np.sin(phase), 20.0 * np.sin(2 * phase)
        # the surface sampled where the rays meet the plane z = 50 (exactly on it), then moved along the ray by
        # the depth error: noiseless points would lie on the surface, so distances measure the cloud's error alone
        x, y = cx + rx * HEIGHT_MM, cy + ry * HEIGHT_MM
        z = surface(x, y)
        err = rng.normal(0, 0.3, z.shape)
        fly = rng.random(z.shape) < 0.005
        err[fly] += rng.uniform(-5, 5, fly.sum())
        conf = rng.uniform(2.0, 12.0, z.shape)
        conf[fly] = rng.uniform(1.6, 4.0, fly.sum())
        step = err / z  # a depth error moves the point along its ray (direction (rx, ry, 1) * z)
        pts = np.stack([x + (x - cx) * step, y + (y - cy) * step, z + err], -1)
        depth = pts[..., 2]
        image = np.stack([128 + 60 * np.sin(x / 3), np.full_like(x, 90.0), 128 + 60 * np.cos(y / 3)], -1)
        T_wc = np.eye(4)
        T_wc[:2, 3] = cx, cy
        yield FrameResult(
            index=i, pts3d_world=pts.astype(np.float32), conf=conf.astype(np.float32), depth=depth.astype(np.float32),
            K=K, T_wc=T_wc, image=image.astype(np.uint8),
        )  # fmt: skip


def _timed(fn, log: list[float]):
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        t0 = time.perf_counter()
        out = fn(*args, **kwargs)
        log.append(time.perf_counter() - t0)
        return out

    return wrapper


def _stats_ms(seconds: list[float]) -> dict:
    ms = 1000 * np.asarray(seconds)
    return {k: round(float(f(ms)), 3) for k, f in (("mean", np.mean), ("median", np.median), ("max", np.max))} | {
        "p99": round(float(np.percentile(ms, 99)), 3)
    }


def _quality(xyz: np.ndarray) -> dict:
    d = np.abs(xyz[:, 2].astype(np.float64) - surface(xyz[:, 0].astype(np.float64), xyz[:, 1].astype(np.float64)))
    return {
        "points": len(xyz),
        "dist_median_mm": round(float(np.median(d)), 4),
        "dist_p95_mm": round(float(np.percentile(d, 95)), 4),
        "beyond_1mm_share": round(float((d > 1.0).mean()), 5),
        # the surface itself: flying-pixel voxels are few in weight but many in number once fused, so the error
        # of the points within 1 mm tells the surface's accuracy apart from the outliers' share
        "within_1mm_points": int((d <= 1.0).sum()),
        "within_1mm_dist_median_mm": round(float(np.median(d[d <= 1.0])), 4),
    }


def run(n: int, voxel: float | None, max_points: int, stride: int) -> dict:
    """One configuration over `n` frames."""
    add_s, cloud_s = [], []
    with tempfile.TemporaryDirectory(prefix="bench_writer_") as tmp:
        writer = ResultWriter(tmp, ply_stride=stride, max_points=max_points, voxel=voxel, preview=False, images=False)
        if writer.fusion is None:
            writer._offer = _timed(writer._offer, cloud_s)
        else:
            writer.fusion.add = _timed(writer.fusion.add, cloud_s)
        peak = 0
        for r in tqdm(frames(n), total=n, desc=f"voxel={voxel} max={max_points}", leave=False):
            t0 = time.perf_counter()
            writer.add(r)
            add_s.append(time.perf_counter() - t0)
            peak = max(peak, writer.fusion.occupied if writer.fusion else writer._n_pts)
        t0 = time.perf_counter()
        meta = writer.close()
        close_s = time.perf_counter() - t0
        xyz, _ = read_ply(Path(tmp) / "points.ply")
        out = {
            "frames": n,
            "voxel": voxel,
            "max_points": max_points,
            "add_ms": _stats_ms(add_s),
            "cloud_ms": _stats_ms(cloud_s),
            "close_s": round(close_s, 3),
            "peak_held": peak,
            "cloud": _quality(xyz),
        }
        if writer.fusion is not None:
            out["voxel_final"] = meta["ply_voxel"]
            out["coarsened"] = meta["ply_voxel_coarsened"]
            for views in (2, 3):
                writer.fusion.min_views = views
                out[f"cloud_min_views_{views}"] = _quality(writer.fusion.result()[0])
    return out


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=2000)
    parser.add_argument("--stride", type=int, default=2)
    parser.add_argument("--none-frames", type=int, default=300, help="frames of the voxel=None run")
    parser.add_argument("--voxels", default="0.5,1.0", help="voxel sizes of the voxel runs (mm), comma-separated")
    parser.add_argument("--cap", type=int, default=200_000, help="max_points of the run that must coarsen")
    parser.add_argument("--out", default="writer.json")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    voxels = [float(v) for v in args.voxels.split(",")]
    runs = [run(args.none_frames, None, 2_000_000, args.stride)]
    runs += [run(args.frames, v, 2_000_000, args.stride) for v in voxels]
    runs.append(run(args.frames, voxels[0], args.cap, args.stride))
    record = {
        "bench": "writer",
        "frames": args.frames,
        "image_hw": [H, W],
        "ply_stride": args.stride,
        "scene": "camera 50 mm over a wavy surface, 3 loops; depth noise 0.3 mm, 0.5% flying pixels (+-5 mm)",
        "runs": runs,
    }
    write_result(record, args.out)
    return record


if __name__ == "__main__":
    main(sys.argv[1:])
