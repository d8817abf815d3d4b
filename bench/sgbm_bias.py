"""Benchmark: is SGBM disparity biased, and where does the bias come from?

Signed disparity error (px, SGBM minus the exact f * B / Z of the renderer) and the median depth ratio pred / GT on
valid pixels, for the default `SGBMParams` and variants (left-right check flip / internal / none, the flip check at
full resolution, the Gaussian pre-filter always / never, OpenCV's bare output), at 320x256 and 160x128 over a few
seeds of the ideal (already rectified) synthetic rig, so rectification plays no part. Errors are also split by the
fractional part of the GT disparity: pixel locking (sub-pixel estimates pulled to integers) shows as an error that
is negative for frac(d) just below 0.5 and positive just above it.

Three controls tell a systematic offset of our code from SGBM's own behaviour:
- `renderer_offset_px`: the shift of the right view that best explains the left view given the GT disparity
  (photometric, parabola through the cost minimum); 0 means the renderer's GT follows the pixel-centre convention.
- `constant_shift`: pairs whose right view is the left view shifted by a constant disparity 12 + k / 16 px
  (band-limited Fourier shift, so the GT is exact): the error per k is SGBM's sub-pixel behaviour alone.
- `raw_rig` (the distorted, rotated rig through `Rectifier`) and `mp4v` (both views through the mp4v codec, as the
  synthetic SCARED / StereoMIS layouts store them): what rectification and lossy video add.

Prints one JSON line and writes bench/results/sgbm_bias.json.
Run: `python bench/sgbm_bias.py [--seeds 0 1 2] [--frames 2]`.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import tempfile
import time
from pathlib import Path

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402
from _results import write_result  # noqa: E402  (bench/ is on sys.path when a script runs)
from tqdm import tqdm  # noqa: E402

from endo3r.backends.rectify import Rectifier, RectifyParams  # noqa: E402
from endo3r.backends.stereo_depth import SGBMParams, SGBMStereo  # noqa: E402
from endo3r.data._video import iter_video, write_video  # noqa: E402
from endo3r.data.synthetic import SyntheticClip, SyntheticConfig, generate  # noqa: E402

SIZES = ((320, 256), (160, 128))
# SGBMParams overrides; "default" is the stage's configuration.
VARIANTS = {
    "default": {},
    "lr_none": {"lr_check": "none"},
    "lr_internal": {"lr_check": "internal"},
    "lr_flip_full_res": {"lr_right_scale": 1, "lr_max_diff": 1.0},
    "denoise_always": {"denoise_min_noise_dn": 0.0},
    "denoise_off": {"denoise_sigma": 0.0},
    "opencv_bare": {"lr_check": "none", "clahe_clip": 0.0, "median_ksize": 0, "denoise_sigma": 0.0},
}
# Sensor noise of bench/realism.py: the level at which the automatic pre-filter switches on.
NOISE = {"noise_photons": 1000.0, "read_noise_dn": 2.0}
FRAC_BINS = 8
INLIER_PX = 1.0
"""Errors below this (px) count as inliers: the sub-pixel behaviour without gross mismatches (occlusions)."""


def gt_disparity(depth_mm: np.ndarray, focal_px: float, baseline_mm: float) -> np.ndarray:
    """(H, W) float64 GT disparity f * B / Z, 0 where the depth is unknown."""
    z = np.asarray(depth_mm, np.float64)
    return np.where(z > 0, focal_px * baseline_mm / np.where(z > 0, z, 1.0), 0.0)


def summarise(err: np.ndarray, gt: np.ndarray, n_gt: int) -> dict:
    """Signed error statistics of pooled valid pixels.

    Args:
        err: (N,) predicted minus GT disparity, px.
        gt: (N,) GT disparity of the same pixels, px.
        n_gt: pixels with GT (the coverage denominator).

    Returns:
        Medians / means of the error (all and inliers), median depth ratio pred / GT (= gt / pred disparity), the
        median error per fractional-part bin of the GT disparity and the coverage.
    """
    inl = np.abs(err) < INLIER_PX
    frac = gt - np.floor(gt)
    idx = np.minimum((frac * FRAC_BINS).astype(int), FRAC_BINS - 1)
    by_frac = [float(np.median(err[idx == b])) if np.any(idx == b) else None for b in range(FRAC_BINS)]
    return {
        "median_px": round(float(np.median(err)), 4),
        "mean_px": round(float(np.mean(err)), 4),
        "inlier_median_px": round(float(np.median(err[inl])), 4),
        "inlier_mean_px": round(float(np.mean(err[inl])), 4),
        "median_depth_ratio": round(float(np.median(gt / (gt + err))), 4),
        "coverage": round(err.size / max(n_gt, 1), 4),
        "by_frac_median_px": [None if v is None else round(v, 3) for v in by_frac],
    }


def clip_errors(clip: SyntheticClip, params: SGBMParams, pairs=None, rect: Rectifier | None = None):
    """Pooled (err, gt, n_gt) of SGBM on every frame of a clip of the ideal rig (or of `rect`'s raw rig).

    Args:
        clip: synthetic clip with exact depth.
        params: SGBM settings.
        pairs: optional replacement (left, right) images per frame (e.g. after a codec round trip).
        rect: rectifier of a raw rig; None = the clip is already rectified (GT disparity from its K and baseline).
    """
    sgbm = SGBMStereo(params)
    if rect is None:
        focal, base = float(clip.K[0, 0]), float(np.linalg.norm(clip.stereo.T))
    else:
        focal, base = float(rect.K_rect[0, 0]), rect.baseline_mm
    errs, gts, n_gt = [], [], 0
    for i in range(len(clip)):
        left, right = (clip.left[i], clip.right[i]) if pairs is None else pairs[i]
        depth = clip.depth[i]
        if rect is not None:
            left, right = rect.rectify_pair(left, right)
            depth = rect.rectify_depth(depth, clip.K, clip.stereo.dist_left)
        gt = gt_disparity(depth, focal, base)
        has = gt > 0 if rect is None else (gt > 0) & rect.valid_left
        # The stage's own output: disparity > 0 and the depth range checks of `disparity_to_depth` included.
        res = sgbm(left, right, focal, base)
        m = res.valid & has
        errs.append(res.disparity[m] - gt[m])
        gts.append(gt[m])
        n_gt += int(has.sum())
    return np.concatenate(errs), np.concatenate(gts), n_gt


def renderer_offset(clip: SyntheticClip, step: float = 0.05, reach: float = 0.5) -> float:
    """Shift (px) added to the GT disparity that best matches the right view to the left one (0 = exact GT).

    The right view sampled at x - d_gt(x) - delta (bilinear) is compared with the left view on textured pixels
    (horizontal grey gradient of at least 2 levels per px); the mean absolute difference of the best 90 % (occluded
    pixels and view-dependent highlights are the rest) is minimised over delta, with a parabola through the best
    three samples.
    """
    focal, base = float(clip.K[0, 0]), float(np.linalg.norm(clip.stereo.T))
    deltas = np.arange(-reach, reach + step / 2, step)
    cost = np.zeros(deltas.size)
    for i in range(len(clip)):
        gl = cv2.cvtColor(clip.left[i], cv2.COLOR_RGB2GRAY).astype(np.float32)
        gr = cv2.cvtColor(clip.right[i], cv2.COLOR_RGB2GRAY).astype(np.float32)
        gt = gt_disparity(clip.depth[i], focal, base)
        h, w = gt.shape
        xs, ys = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
        textured = (gt > 0) & (np.abs(cv2.Sobel(gl, cv2.CV_32F, 1, 0, ksize=1)) >= 4.0)  # central difference x 2
        for j, dl in enumerate(deltas):
            mx = (xs - gt - dl).astype(np.float32)
            warped = cv2.remap(gr, mx, ys, cv2.INTER_LINEAR)
            ok = textured & (mx >= 1) & (mx <= w - 2)
            diff = np.sort(np.abs(warped[ok] - gl[ok]))
            cost[j] += diff[: int(0.9 * diff.size)].mean()
    k = int(np.clip(np.argmin(cost), 1, deltas.size - 2))
    c0, c1, c2 = cost[k - 1 : k + 2]
    curv = c0 + c2 - 2 * c1
    return float(deltas[k] + (0.5 * step * (c0 - c2) / curv if curv > 0 else 0.0))


def fourier_shift(img: np.ndarray, shift_px: float) -> np.ndarray:
    """Image content moved left by `shift_px` (right view of a constant disparity), band-limited and exact.

    The image is mirrored horizontally first so it is periodic without a jump, then shifted by a linear phase.

    Args:
        img: (H, W, 3) uint8.
        shift_px: disparity in px (any real value).

    Returns:
        (H, W, 3) uint8 with out(x) = img(x + shift_px).
    """
    w = img.shape[1]
    ext = np.concatenate([img, img[:, ::-1]], axis=1).astype(np.float64)
    freq = np.fft.fftfreq(2 * w)[None, :, None]
    moved = np.real(np.fft.ifft(np.fft.fft(ext, axis=1) * np.exp(2j * np.pi * freq * shift_px), axis=1))
    return np.clip(np.rint(moved[:, :w]), 0, 255).astype(np.uint8)


def constant_shift_curve(left: np.ndarray, params: SGBMParams, base_px: int = 12, steps: int = 16) -> dict:
    """Median SGBM error per sub-pixel step of a constant disparity base_px + k / steps (k = 0 .. steps-1)."""
    sgbm = SGBMStereo(params)
    margin = 2 * base_px + params.block_size  # columns where the mirror seam or the image edge is in the block
    med = []
    for k in range(steps):
        d0 = base_px + k / steps
        disp, valid = sgbm.disparity(left, fourier_shift(left, d0))
        valid[:, :margin] = False
        valid[:, -margin:] = False
        med.append(float(np.median(disp[valid] - d0)))
    return {
        "disparity_px": [round(base_px + k / steps, 4) for k in range(steps)],
        "median_error_px": [round(v, 4) for v in med],
        "mean_over_frac_px": round(float(np.mean(med)), 4),
    }


def mp4v_pairs(clip: SyntheticClip, folder: Path) -> list[tuple[np.ndarray, np.ndarray]]:
    """Both views through the mp4v codec, stacked left over right as the SCARED / StereoMIS layouts write them."""
    path = write_video(folder / "stacked.mp4", (np.vstack([lf, rt]) for lf, rt in zip(clip.left, clip.right)), 25.0)
    h = clip.left.shape[1]
    return [(f[:h], f[h:]) for f in iter_video(path)]


def pooled(rows: list[tuple[np.ndarray, np.ndarray, int]]) -> dict:
    """`summarise` of errors pooled over seeds, plus the per-seed medians (their spread is the scene dependence)."""
    err = np.concatenate([r[0] for r in rows])
    gt = np.concatenate([r[1] for r in rows])
    out = summarise(err, gt, sum(r[2] for r in rows))
    out["median_px_per_seed"] = [round(float(np.median(r[0])), 4) for r in rows]
    return out


def summary(row: dict) -> dict:
    """The few numbers that decide the question, derived from one size's row (px unless named otherwise)."""
    d = row["variants"]["default"]
    bins = [v for v in d["by_frac_median_px"] if v is not None]
    return {
        "default_median_px": d["median_px"],
        "default_inlier_mean_px": d["inlier_mean_px"],
        "default_median_depth_ratio": d["median_depth_ratio"],
        "pixel_locking_amplitude_px": round((max(bins) - min(bins)) / 2, 4),
        "lr_check_shift_px": round(d["median_px"] - row["variants"]["lr_none"]["median_px"], 4),
        "mp4v_shift_px": round(row["mp4v"]["default"]["median_px"] - d["median_px"], 4),
        "renderer_offset_px": row["renderer_offset_px"],
        "constant_shift_mean_over_frac_px": row["constant_shift"]["default"]["mean_over_frac_px"],
    }


def main() -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--frames", type=int, default=2)
    ap.add_argument("--out", default="sgbm_bias.json", help="a name under bench/results/, or a path")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    t0 = time.perf_counter()
    result = {"bench": "sgbm_bias", "seeds": args.seeds, "frames": args.frames, "sizes": {}}
    for w, h in SIZES:
        base = SyntheticConfig(num_frames=args.frames, width=w, height=h, rig="rectified")
        clips = {s: generate(dataclasses.replace(base, seed=s)) for s in args.seeds}
        noisy = {s: generate(dataclasses.replace(base, seed=s, **NOISE)) for s in args.seeds}
        row = {"variants": {}, "noise": {}}
        for name, over in tqdm(VARIANTS.items(), desc=f"sgbm variants {w}x{h}", unit="variant"):
            params = SGBMParams(**over)
            row["variants"][name] = {"params": over, **pooled([clip_errors(c, params) for c in clips.values()])}
            if name in ("default", "denoise_always", "denoise_off", "lr_none"):
                row["noise"][name] = pooled([clip_errors(c, params) for c in noisy.values()])
        row["renderer_offset_px"] = round(float(np.mean([renderer_offset(c) for c in clips.values()])), 4)
        first = clips[args.seeds[0]].left[0]
        row["constant_shift"] = {
            "default": constant_shift_curve(first, SGBMParams()),
            "lr_none": constant_shift_curve(first, SGBMParams(lr_check="none")),
        }
        with tempfile.TemporaryDirectory() as tmp:
            row["mp4v"] = {
                "default": pooled([clip_errors(c, SGBMParams(), mp4v_pairs(c, Path(tmp))) for c in clips.values()])
            }
        if (w, h) == SIZES[0]:
            raw = [generate(dataclasses.replace(base, seed=s, rig="raw")) for s in args.seeds]
            rows = []
            for c in raw:
                rect = Rectifier(c.stereo, RectifyParams(width=w, height=h))
                rows.append(clip_errors(c, SGBMParams(), rect=rect))
            row["raw_rig"] = {"default": pooled(rows)}
        result["sizes"][f"{w}x{h}"] = row
    result["summary"] = {size: summary(row) for size, row in result["sizes"].items()}
    result["wall_s"] = round(time.perf_counter() - t0, 1)
    write_result(result, args.out)
    return result


if __name__ == "__main__":
    main()
