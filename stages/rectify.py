"""Stage `rectify`: every sequence to the working resolution, stereo pairs rectified (DESIGN §5).

Raw stereo (SCARED, StereoMIS, EndoVis, synthetic): OpenCV `stereoRectify` + `initUndistortRectifyMap` + `remap`
from the dataset's calibration. Already rectified stereo (Hamlyn): resized. Monocular video: centre-cropped to the
working aspect ratio and resized. Ground truth follows the images: `depth_gt` is moved into the rectified left
frame, `T_wc` is turned by the rectifying rotation R1 and re-based so frame 0's rectified camera is the world.

Output per unit: `rectify.h5` with `left` (T,H,W,3) uint8, `right` (stereo), `depth_gt` (T,H,W) float32 mm,
`T_wc` (T,4,4) float64, `timestamps` (T,), `valid_area` (1,H,W) bool (pixels inside the raw image); attributes
`K` (3x3 at the working size, when known), `baseline_mm`, `R1`, `kind` (stereo / rectified / mono).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from tqdm import tqdm

from endo3r.backends.h5io import write_frames_h5
from endo3r.backends.rectify import Rectifier, RectifyParams, crop_intrinsics, crop_resize
from endo3r.data.schema import DataError, Sequence
from pipeline import StageSpec, UnitContext

NAME = "rectify"


@dataclass
class Params:
    """Keyed parameters of `rectify`."""

    width: int = 320
    """Working width (px), a multiple of 16 for the model and 8 for RAFT."""
    height: int = 256
    """Working height (px)."""
    alpha: float = 0.0
    """`cv2.stereoRectify` free scaling: 0 keeps only valid pixels, 1 keeps every source pixel."""


def _rectifier(seq: Sequence, first, p: RectifyParams) -> Rectifier | None:
    if seq.stereo is not None and not seq.rectified:
        return Rectifier(seq.stereo, p)
    if seq.rectified and first.image_right is not None:
        if first.K is None or not seq.baseline_mm:
            raise DataError(f"{seq.root}: rectified stereo sequence {seq.id!r} needs K and baseline_mm")
        h, w = first.image.shape[:2]
        return Rectifier.already_rectified(first.K, seq.baseline_mm, (w, h), p)
    return None  # monocular


def run_unit(ctx: UnitContext) -> dict:
    seq: Sequence = ctx.inputs["raw"]
    p = ctx.params
    size = (p.width, p.height)
    rp = RectifyParams(width=p.width, height=p.height, alpha=p.alpha)
    frames = seq.frames()
    first = next(frames, None)
    if first is None:
        raise DataError(f"{seq.root}: sequence {seq.id!r} has no frames")
    rect = _rectifier(seq, first, rp)
    out: dict[str, list] = {"left": [], "right": [], "depth_gt": [], "T_wc": [], "timestamps": []}
    K_mono = None
    for frame in tqdm(_chain(first, frames), total=len(seq), desc=f"rectify {seq.id}", unit="frame", leave=False):
        where = f"{seq.root} frame {frame.index}"
        if rect is not None:
            if frame.image_right is None:
                raise DataError(f"{where}: stereo sequence frame has no right image")
            left, right = rect.rectify_pair(frame.image, frame.image_right)
            out["right"].append(right)
            if frame.depth_gt is not None:
                out["depth_gt"].append(rect.rectify_depth(frame.depth_gt))
        else:
            h, w = frame.image.shape[:2]
            left = crop_resize(frame.image, (p.height, p.width), cv2.INTER_AREA)
            if frame.K is not None and K_mono is None:
                K_mono = crop_intrinsics(frame.K, (w, h), size)
            if frame.depth_gt is not None:
                out["depth_gt"].append(crop_resize(frame.depth_gt, (p.height, p.width), cv2.INTER_NEAREST))
        out["left"].append(left)
        if frame.T_wc is not None:
            out["T_wc"].append(np.asarray(frame.T_wc, np.float64))
        if frame.timestamp is not None:
            out["timestamps"].append(frame.timestamp)
    n = len(out["left"])
    for name in ("depth_gt", "T_wc", "timestamps"):
        if out[name] and len(out[name]) != n:
            raise DataError(f"{seq.root}: {name} is given for {len(out[name])} of {n} frames of {seq.id!r}")
    arrays = {k: np.stack(v) if k != "timestamps" else np.asarray(v, np.float64) for k, v in out.items() if v}
    attrs = {"kind": "mono" if rect is None else ("rectified" if rect.identity else "stereo")}
    if rect is not None:
        R1 = np.asarray(rect.R1, np.float64)
        attrs.update(K=rect.K_rect, baseline_mm=rect.baseline_mm, R1=R1)
        arrays["valid_area"] = rect.valid_left[None]
        if "T_wc" in arrays:
            arrays["T_wc"] = rebase_rectified(arrays["T_wc"], R1)
    else:
        R1 = np.eye(3)
        if K_mono is not None:
            attrs["K"] = K_mono
        if "T_wc" in arrays:
            arrays["T_wc"] = rebase_rectified(arrays["T_wc"], R1)
    write_frames_h5(
        ctx.out_dir / f"{NAME}.h5",
        arrays,
        dtypes={"depth_gt": "float32", "T_wc": "float64", "timestamps": "float64"},
        attrs=attrs,
    )
    return {"n_frames": n, "kind": attrs["kind"], "has_depth_gt": "depth_gt" in arrays, "has_T_wc": "T_wc" in arrays}


def rebase_rectified(T_wc: np.ndarray, R1: np.ndarray) -> np.ndarray:
    """Camera-to-world of the rectified cameras, with frame 0's rectified camera as the world.

    X_rect = R1 X_raw, so T_wc_rect = T_wc diag(R1^T, 1); then left-multiplied by frame 0's inverse.

    Args:
        T_wc: (T, 4, 4) raw left camera-to-world.
        R1: (3, 3) rectifying rotation of the left camera.
    """
    M = np.eye(4)
    M[:3, :3] = np.asarray(R1).T
    T = np.asarray(T_wc, np.float64) @ M
    return np.linalg.inv(T[0]) @ T


def _chain(first, rest):
    yield first
    yield from rest


SPEC = StageSpec(name=NAME, version=1, inputs=("raw",), Params=Params, run_unit=run_unit)
