"""Benchmark: stereo depth matched at s x the working resolution and reduced to it (`stereo_depth.params.scale`).

For the working 320x256 grid from 640x512 raw clips (scales 1, 2) and the demo's 80x64 from 320x256 (scales 1, 2, 4),
on a clean clip and with bench/realism.py's "moderate" effects (noise + vignetting + wet highlights), reports SGBM
AbsRel against the exact GT depth on tissue (rectified onto the working grid exactly as the rectify stage does),
coverage of tissue, AbsRel over every GT pixel (instrument edges included) and CPU ms per frame (fine rectification
+ matching + reduction; scale 1 is the stage's path on the stored working pair). `reduce_spread` repeats the
reduction of the same fine matches with other `ReduceParams.max_rel_spread` values (the choice of the default).
Prints one JSON line and writes bench/results/stereo_scale.json. Run: `python bench/stereo_scale.py [--frames N]`.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time
from types import SimpleNamespace

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402
from _results import write_result  # noqa: E402  (bench/ is on sys.path when a script runs)
from realism import SETTINGS  # noqa: E402
from tqdm import tqdm  # noqa: E402

from endo3r.backends.rectify import (  # noqa: E402
    FinePairs,  # noqa: E402
    Rectifier,
    RectifyParams,
)
from endo3r.backends.stereo_depth import ReduceParams, SGBMParams, make_stereo_backend, reduce_depth  # noqa: E402
from endo3r.data.synthetic import SyntheticConfig, generate  # noqa: E402
from stages.stereo_depth import fine_sgbm  # noqa: E402

CASES = {
    # name: (working W, H, raw W, H, scales, SGBM num_disparities at the working size)
    "320x256_from_640x512": (320, 256, 640, 512, (1, 2), 64),
    "80x64_from_320x256": (80, 64, 320, 256, (1, 2, 4), 16),
}
REALISM = ("clean", "moderate")
SPREADS = (0.02, 0.05, 0.2, float("inf"))


def measure(clip, work: tuple[int, int], scale: int, num_disparities: int) -> dict:
    """Metrics of SGBM at `scale` on every frame of `clip`, pooled over frames."""
    rect = Rectifier(clip.stereo, RectifyParams(width=work[0], height=work[1]))
    sgbm_p = SGBMParams(num_disparities=num_disparities)
    sgbm = make_stereo_backend("sgbm", **dataclasses.asdict(fine_sgbm(sgbm_p, scale)))
    seq = SimpleNamespace(stereo=clip.stereo, rectified=False, root="synthetic", id="clip")
    fine = FinePairs(seq, None, rect.K_rect, rect.R1, work, scale) if scale > 1 else None
    err, err_all, n_valid, n_tissue, cpu = [], [], 0, 0, 0.0
    spread_err = {s: [] for s in SPREADS}
    spread_valid = dict.fromkeys(SPREADS, 0)
    for i in range(len(clip)):
        gt = rect.rectify_depth(clip.depth[i], clip.K, clip.stereo.dist_left)
        seen = (gt > 0) & rect.valid_left
        tissue = seen & ~(rect.rectify_depth(clip.dynamic[i].astype(np.float32)) > 0)
        if fine is None:
            left, right = rect.rectify_pair(clip.left[i], clip.right[i])  # what the rectify stage stores
            c0 = time.process_time()
            res = sgbm(left, right, rect.K_rect[0, 0], rect.baseline_mm, rect.valid_left)
            depth, valid = res.depth_mm, res.valid
            cpu += time.process_time() - c0
        else:
            c0 = time.process_time()
            left, right = fine.pair(SimpleNamespace(image=clip.left[i], image_right=clip.right[i], index=i))
            res = sgbm(left, right, fine.K[0, 0], rect.baseline_mm, fine.valid)
            depth, valid = reduce_depth(res.depth_mm, res.valid, scale)
            valid &= rect.valid_left
            cpu += time.process_time() - c0
            for s in SPREADS:
                d, v = reduce_depth(res.depth_mm, res.valid, scale, ReduceParams(max_rel_spread=s))
                m = v & tissue
                spread_err[s].append(np.abs(d[m] - gt[m]) / gt[m])
                spread_valid[s] += int(m.sum())
        m = valid & tissue
        err.append(np.abs(depth[m] - gt[m]) / gt[m])
        ma = valid & seen
        err_all.append(np.abs(depth[ma] - gt[ma]) / gt[ma])
        n_valid += int(m.sum())
        n_tissue += int(tissue.sum())
    out = {
        "abs_rel": round(float(np.concatenate(err).mean()), 4),
        "coverage": round(n_valid / n_tissue, 4),
        "abs_rel_with_instrument": round(float(np.concatenate(err_all).mean()), 4),
        "cpu_ms_per_frame": round(1000 * cpu / len(clip), 1),
    }
    if fine is not None:
        out["reduce_spread"] = {
            str(s): {
                "abs_rel": round(float(np.concatenate(spread_err[s]).mean()), 4),
                "coverage": round(spread_valid[s] / n_tissue, 4),
            }
            for s in SPREADS
        }
    return out


def main() -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--frames", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="stereo_scale.json", help="a name under bench/results/, or a path")
    args = p.parse_args()
    cv2.setNumThreads(1)
    t0 = time.perf_counter()
    cases = {}
    for name, (w, h, rw, rh, scales, nd) in CASES.items():
        rows = {}
        for realism in tqdm(REALISM, desc=name, unit="clip"):
            cfg = SyntheticConfig(num_frames=args.frames, width=rw, height=rh, seed=args.seed, **SETTINGS[realism])
            clip = generate(cfg)
            rows[realism] = {f"scale_{s}": measure(clip, (w, h), s, nd) for s in scales}
        cases[name] = {"work": [w, h], "raw": [rw, rh], "num_disparities_work": nd, **rows}
    result = {
        "bench": "stereo_scale",
        "frames": args.frames,
        "seed": args.seed,
        "reduce_default": dataclasses.asdict(ReduceParams()),
        "wall_s": round(time.perf_counter() - t0, 1),
        "cases": cases,
    }
    write_result(result, args.out)
    return result


if __name__ == "__main__":
    main()
