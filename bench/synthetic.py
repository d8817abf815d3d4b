"""Benchmark: frames per second of the synthetic generator (stereo pair + all ground truth) on one core.

Prints one JSON line and writes bench/results/synthetic.json. Run: `python bench/synthetic.py [--frames N]`.
"""

from __future__ import annotations

import argparse
import os
import time

# One core, as the target says: BLAS pools must be sized before numpy loads.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import cv2  # noqa: E402
import torch  # noqa: E402
from _results import write_result  # noqa: E402  (bench/ is on sys.path when a script runs)

from endo3r.data.synthetic import SyntheticConfig, iter_frames  # noqa: E402


def main() -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--frames", type=int, default=40)
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=256)
    p.add_argument("--out", default="synthetic.json", help="a name under bench/results/, or a path")
    args = p.parse_args()
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    cfg = SyntheticConfig(num_frames=args.frames, width=args.width, height=args.height)
    wall0 = time.perf_counter()
    frames = iter_frames(cfg)
    next(frames)  # scene setup + first two renders
    wall1, cpu1 = time.perf_counter(), time.process_time()
    n = 1 + sum(1 for _ in frames)
    wall2, cpu2 = time.perf_counter(), time.process_time()
    steady = n - 1
    result = {
        "bench": "synthetic",
        "width": cfg.width,
        "height": cfg.height,
        "frames": n,
        "setup_s": round(wall1 - wall0, 3),
        "fps_wall": round(steady / (wall2 - wall1), 2),
        # CPU time is the better single-core figure on a shared machine (wall time includes waiting for a core).
        "fps_cpu": round(steady / (cpu2 - cpu1), 2),
        "fps_wall_incl_setup": round(n / (wall2 - wall0), 2),
        "target_fps": 8.0,
    }
    write_result(result, args.out)
    return result


if __name__ == "__main__":
    main()
