"""Benchmark of the point-cloud export: COLMAP points3D writing (pycolmap one by one vs numpy) and the voxel cloud's
radius outlier filter (JSON).

COLMAP: one random cloud (Gaussian positions, random colours) and three cameras, written as a binary model the old
way (`build_reconstruction` with the points, i.e. `Reconstruction.add_point3D` per point, then `write_binary`) and
the new way (`write_colmap`: pycolmap for cameras/images/rigs/frames, numpy for points3D.bin), on the same machine
in the same process; and likewise the text model (old: `add_point3D` + `write_text`; new: numpy-formatted
points3D.txt) on a smaller cloud. Each reports seconds and points per second; the new binary model is checked to
be byte-identical to the old one.

Fusion: bench/writer.py's synthetic stream (a camera looping over a wavy surface, 0.3 mm depth noise, 0.5% flying
pixels) fused on a 0.5 mm grid; the same grid's cloud is then taken with `min_neighbors` 0 (off) .. 8, alone and
after `min_views` 3, reporting the points, their distance to the true surface and the time of `result()`.

    python bench/export.py                                   # 2M points (binary), 200k (text), 300 fused frames
    python bench/export.py --points 200000 --fusion-frames 50 --out bench/results/export_quick.json
"""

from __future__ import annotations

import argparse
import filecmp
import logging
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from _results import write_result  # noqa: E402  (bench/ is on sys.path when a script runs)
from writer import H, W, _quality, frames  # noqa: E402  (bench/writer.py's scene, so both benches see the same one)

from endo3r.export.colmap import build_reconstruction, write_colmap  # noqa: E402
from endo3r.export.writer import VoxelFusion  # noqa: E402

K_BENCH = np.array([[280.0, 0, 160.0], [0, 280.0, 128.0], [0, 0, 1]])


def _cloud(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.normal(0, 40, (n, 3)), rng.integers(0, 256, (n, 3)).astype(np.uint8)


def _poses() -> tuple[np.ndarray, list[str]]:
    T_wc = np.stack([np.eye(4)] * 3)
    T_wc[:, 0, 3] = [0.0, 2.0, 4.0]
    return T_wc, [f"{i:06d}.png" for i in range(3)]


def _timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def colmap_run(n: int, text: bool, repeats: int) -> dict:
    """Old vs new COLMAP model of an `n`-point cloud (binary, or text with `text`)."""
    xyz, rgb = _cloud(n)
    T_wc, names = _poses()
    size = (H, W)
    with tempfile.TemporaryDirectory(prefix="bench_export_") as tmp:
        old_dir, new_dir = Path(tmp) / "old", Path(tmp) / "new"

        def old():
            shutil.rmtree(old_dir, ignore_errors=True)
            old_dir.mkdir()
            rec = build_reconstruction(K_BENCH, size, T_wc, names, xyz, rgb)
            (rec.write_text if text else rec.write_binary)(str(old_dir))

        def new():
            write_colmap(new_dir, K_BENCH, size, T_wc, names, xyz, rgb, binary=not text, text=text)

        def empty():  # the fixed cost of the model without points
            write_colmap(Path(tmp) / "empty", K_BENCH, size, T_wc, names, binary=not text, text=text)

        old_s = _timed(old)  # once: it is the slow one
        new_s = min(_timed(new) for _ in range(repeats))
        empty_s = min(_timed(empty) for _ in range(repeats))
        name = "points3D.txt" if text else "points3D.bin"
        identical = filecmp.cmp(old_dir / name, new_dir / name, shallow=False)
    return {
        "format": "text" if text else "binary",
        "points": n,
        "old_s": round(old_s, 3),
        "new_s": round(new_s, 4),
        "no_points_s": round(empty_s, 4),
        "old_points_per_s": round(n / old_s),
        "new_points_per_s": round(n / new_s),
        "speedup": round(old_s / new_s, 1),
        "points3D_identical": identical,
    }


def fusion_run(n_frames: int, voxel: float, stride: int, neighbors: list[int]) -> dict:
    """The radius filter on one fused grid: cloud size, distance to the surface and `result()` time per setting."""
    fusion = VoxelFusion(voxel)
    for r in tqdm(frames(n_frames), total=n_frames, desc=f"fuse voxel={voxel}", leave=False):
        keep = r.conf[::stride, ::stride] > 1.5
        fusion.add(
            r.pts3d_world[::stride, ::stride][keep], r.image[::stride, ::stride][keep],
            r.conf[::stride, ::stride][keep], frame=r.index,
        )  # fmt: skip
    runs = []
    for views in (1, 3):
        for k in neighbors:
            fusion.min_views, fusion.min_neighbors = views, k
            t0 = time.perf_counter()
            xyz, _, below = fusion.result()
            runs.append(
                {
                    "min_views": views,
                    "min_neighbors": k,
                    "result_s": round(time.perf_counter() - t0, 3),
                    "voxels_below_min_views": below,
                    "voxels_isolated": fusion.dropped_isolated,
                    "cloud": _quality(xyz),
                }
            )
    return {"frames": n_frames, "voxel": voxel, "ply_stride": stride, "occupied": fusion.occupied, "runs": runs}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=2_000_000, help="cloud size of the binary COLMAP runs")
    parser.add_argument("--text-points", type=int, default=200_000, help="cloud size of the text COLMAP runs")
    parser.add_argument("--repeats", type=int, default=3, help="best of this many runs of the new writer")
    parser.add_argument("--fusion-frames", type=int, default=300, help="frames fused for the radius filter (0: skip)")
    parser.add_argument("--voxel", type=float, default=0.5)
    parser.add_argument("--stride", type=int, default=2)
    parser.add_argument("--neighbors", default="0,1,2,4,6,8", help="min_neighbors settings, comma-separated")
    parser.add_argument("--out", default="export.json")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    record = {
        "bench": "export",
        "colmap": [colmap_run(args.points, False, args.repeats), colmap_run(args.text_points, True, args.repeats)],
    }
    if args.fusion_frames:
        record["fusion"] = fusion_run(
            args.fusion_frames, args.voxel, args.stride, [int(k) for k in args.neighbors.split(",")]
        )
        record["fusion"]["scene"] = "bench/writer.py: camera 50 mm over a wavy surface; 0.3 mm noise, 0.5% flying px"
    write_result(record, args.out)
    return record


if __name__ == "__main__":
    main(sys.argv[1:])
