"""Stage `stereo_depth`: metric depth of the rectified left view from the stereo pair.

Backends: `sgbm` (OpenCV semi-global matching with a left-right check and speckle filter; needs nothing
downloaded) and `torchscript` (a learned stereo network exported with torch.export (.pt2) or TorchScript, e.g.
StereoAnything or RAFT-Stereo, given by path; its sha256 enters the cache key). Depth = f * B / disparity in mm.

`scale` s > 1 matches a finer pair: the raw frames are rectified at (s*W, s*H) with the same rotations and the
working K scaled by the pixel-centre convention (so every fine block of s x s pixels shares its working pixel's
ray), matched there, and the depth is reduced to the working grid (`reduce_depth`: inverse depth averaged over
the agreeing fine pixels, no blending across edges). Disparity error is about a fixed fraction of a pixel, so the
depth error shrinks with s (measured in bench/stereo_scale.py). `raw` is always an input: the StageSpec is static,
and the raw fingerprint already reaches this key through rectify's, so declaring it adds no new invalidation.

SGBM has no systematic offset of its own at the working resolution (bench/sgbm_bias.py, exact synthetic GT: median
signed disparity error -0.003 px at 320x256 and +0.03 px at 160x128, median depth ratio 1.000 / 0.996); what it has
is pixel locking, a sub-pixel error of up to about +-0.1 px signed by frac(d) and near zero-mean over it, plus
OpenCV's truncating rounding of the parabola vertex (at most +1/32 px), so it is reported, not corrected.

Output per unit: `stereo_depth.h5` with `depth_stereo` (T,H,W) float16 mm (0 = invalid) and `valid` (T,H,W) bool.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from endo3r.backends.h5io import FramesH5Writer
from endo3r.backends.rectify import FinePairs
from endo3r.backends.stereo_depth import ReduceParams, SGBMParams, TorchScriptStereo, make_stereo_backend, reduce_depth
from endo3r.data.schema import DataError, Sequence
from pipeline import StageSpec, UnitContext
from stages._io import attr_array, imap_frames, upstream_h5, weights_path

NAME = "stereo_depth"
log = logging.getLogger(__name__)


@dataclass
class TorchScriptParams:
    """Keyed parameters of the TorchScript stereo backend (its device is a runtime knob)."""

    weights: str = ""
    """Path of the exported model (torch.export .pt2, or torch.jit.save); contract: endo3r.backends.stereo_depth."""
    pad_multiple: int = 32
    """Inputs are padded to a multiple of this (8 for RAFT-Stereo, 32 for most others)."""
    min_depth_mm: float = 1.0
    """Depths below this are invalid."""
    max_depth_mm: float = 300.0
    """Depths above this are invalid."""
    disparity_sign: int = 1
    """+1: the model returns disparity x_left - x_right (> 0); -1: it returns the left-to-right x-flow (RAFT-Stereo).
    A frame whose disparities are mostly negative stops the stage with a message naming this key."""
    input_scale: float = 1.0
    """The exported forward takes RGB in [0, input_scale]: 1 for most nets, 255 for RAFT-Stereo's and IGEV's own."""


@dataclass
class Params:
    """Keyed parameters of `stereo_depth`."""

    backend: str = "sgbm"
    """sgbm | torchscript."""
    sgbm: SGBMParams = field(default_factory=SGBMParams)
    """OpenCV SGBM settings."""
    torchscript: TorchScriptParams = field(default_factory=TorchScriptParams)
    """Learned stereo network settings."""
    scale: int = 1
    """Match the pair at scale x the working resolution (rectified from the raw frames), then reduce the depth to
    the working grid; 1 = match the working-resolution pair rectify stored. SGBM settings stay those of the
    working resolution: the disparity range and speckle filter are scaled to the fine grid."""
    reduce: ReduceParams = field(default_factory=ReduceParams)
    """How fine depth is reduced to the working grid (scale > 1 only)."""


@dataclass
class Runtime:
    """Runtime knobs of `stereo_depth` (never keyed)."""

    device: str = "cpu"
    """Torch device of the torchscript backend."""
    threads: int = 2
    """Frames matched in parallel (SGBM releases the GIL; one matcher per thread)."""


def fine_sgbm(p: SGBMParams, scale: int) -> SGBMParams:
    """SGBM settings of the working resolution moved to a grid `scale` times finer: the same depths are searched
    (disparities x s) and the speckle filter removes regions of the same scene area (window x s^2) with the same
    depth variation (range x s). Matching block, penalties per pixel and consistency tolerances stay per pixel."""
    if scale == 1:
        return p
    return replace(
        p,
        num_disparities=p.num_disparities * scale,
        min_disparity=p.min_disparity * scale,
        speckle_window=p.speckle_window * scale * scale,
        speckle_range=p.speckle_range * scale,
    )


def check_params(p: Params) -> None:
    """Refuse, naming the key, a backend or matching scale no unit can run with (when the dataset is planned)."""
    if p.backend not in ("sgbm", "torchscript"):
        raise ValueError(f"stages.stereo_depth.params.backend must be 'sgbm' or 'torchscript', got {p.backend!r}")
    if not isinstance(p.scale, int) or isinstance(p.scale, bool) or p.scale < 1:
        raise ValueError(f"stages.stereo_depth.params.scale must be an integer >= 1, got {p.scale!r}")


def build_backend(params: Params, runtime: Runtime):
    """The configured stereo backend (SGBM settings moved to the matching grid when `scale` > 1)."""
    if params.backend == "sgbm":
        return make_stereo_backend("sgbm", **asdict(fine_sgbm(params.sgbm, params.scale)))
    if params.backend == "torchscript":
        return make_stereo_backend("torchscript", **asdict(params.torchscript), device=runtime.device)
    raise ValueError(f"stages.stereo_depth.params.backend must be 'sgbm' or 'torchscript', got {params.backend!r}")


def hashed_files(params: Params) -> list[Path]:
    if params.backend != "torchscript":
        return []
    w, what = params.torchscript.weights, "TorchScript stereo model"
    return [weights_path("stereo_depth", "torchscript.weights", w, what, TorchScriptStereo.SOURCE)]


class _InOrder:
    """Hands the frames of a sequential iterator out by position to threads that ask in any order.

    Items are submitted in order by `imap_frames`, so when position t is asked for, every earlier position is either
    taken or waiting in a submitted task: the buffer never holds more than the pool's look-ahead window."""

    def __init__(self, frames, where: str):
        self._it = iter(frames)
        self._buf: dict[int, object] = {}
        self._next = 0
        self._lock = threading.Lock()
        self.where = where

    def get(self, t: int):
        with self._lock:
            while t not in self._buf:
                frame = next(self._it, None)
                if frame is None:
                    raise DataError(f"{self.where}: the raw sequence has only {self._next} frames, rectify stored more")
                self._buf[self._next] = frame
                self._next += 1
            return self._buf.pop(t)


def run_unit(ctx: UnitContext) -> dict:
    rect = upstream_h5(ctx.inputs["rectify"], "rectify")
    if "right" not in rect:
        raise ValueError(f"{ctx.dataset}/{ctx.unit}: stereo_depth needs a stereo dataset, rectify has no right view")
    check_params(ctx.params)
    scale = ctx.params.scale
    if scale > 1:
        return _run_fine(ctx, rect, scale)
    attrs = rect.attrs
    focal, baseline = float(attrs["K"][0][0]), float(attrs["baseline_mm"])
    area = rect.read("valid_area", 0) if "valid_area" in rect else None
    n = rect.length("left")
    threads = ctx.runtime.threads if ctx.params.backend == "sgbm" else 1  # one GPU model, not one per thread

    def match(backend, t):
        res = backend(rect.read("left", t), rect.read("right", t), focal, baseline, area)
        return res.depth_mm, res.valid

    valid_px = total_px = 0
    with FramesH5Writer(ctx.out_dir / f"{NAME}.h5") as out:  # frame by frame: a long video never sits in memory
        for depth, valid in imap_frames(
            match,
            range(n),
            threads,
            lambda: build_backend(ctx.params, ctx.runtime),
            f"stereo_depth {ctx.unit}",
            ctx.progress,
        ):
            out.append("depth_stereo", depth[None])
            out.append("valid", valid[None])
            valid_px, total_px = valid_px + int(valid.sum()), total_px + valid.size
    return {"n_frames": n, "valid_fraction": round(valid_px / max(total_px, 1), 4)}


def _run_fine(ctx: UnitContext, rect, scale: int) -> dict:
    """`run_unit` for scale > 1: match raw frames rectified at the fine size, reduce to the working grid."""
    red = ctx.params.reduce
    if not 0.0 < red.min_valid_fraction <= 1.0 or not red.max_rel_spread >= 0:
        raise ValueError(
            "stages.stereo_depth.params.reduce: min_valid_fraction must be in (0, 1] and max_rel_spread >= 0, got "
            f"{red.min_valid_fraction}, {red.max_rel_spread}"
        )
    seq: Sequence = ctx.inputs["raw"]
    first = next(seq.frames(), None)
    if first is None:
        raise DataError(f"{seq.root}: sequence {seq.id!r} has no frames")
    K_work = attr_array(rect, "K")
    if K_work is None:
        raise ValueError(f"{ctx.dataset}/{ctx.unit}: rectify stored no K; stereo_depth needs the rectified K")
    h, w = rect.read("left", 0).shape[:2]
    fine = FinePairs(seq, first, K_work, attr_array(rect, "R1"), (w, h), scale)
    focal, baseline = float(fine.K[0, 0]), float(rect.attrs["baseline_mm"])
    area = rect.read("valid_area", 0) if "valid_area" in rect else None
    n = rect.length("left")
    threads = ctx.runtime.threads if ctx.params.backend == "sgbm" else 1
    frames = _InOrder(seq.frames(), f"{seq.root} ({seq.id})")

    def match(backend, t):
        left, right = fine.pair(frames.get(t))
        res = backend(left, right, focal, baseline, fine.valid)
        depth, valid = reduce_depth(res.depth_mm, res.valid, scale, ctx.params.reduce)
        if area is not None:
            valid &= area
        return np.where(valid, depth, 0).astype(np.float32), valid

    valid_px = total_px = 0
    with FramesH5Writer(ctx.out_dir / f"{NAME}.h5") as out:
        desc = f"stereo_depth x{scale} {ctx.unit}"
        for depth, valid in imap_frames(
            match, range(n), threads, lambda: build_backend(ctx.params, ctx.runtime), desc, ctx.progress
        ):
            out.append("depth_stereo", depth[None])
            out.append("valid", valid[None])
            valid_px, total_px = valid_px + int(valid.sum()), total_px + valid.size
    return {"n_frames": n, "valid_fraction": round(valid_px / max(total_px, 1), 4), "scale": scale}


SPEC = StageSpec(
    name=NAME,
    version=1,
    inputs=("rectify", "raw"),
    Params=Params,
    Runtime=Runtime,
    run_unit=run_unit,
    hashed_files=hashed_files,
    check_params=check_params,
    code=(
        "endo3r.backends.stereo_depth",
        "endo3r.backends.rectify",
        "endo3r.backends.h5io",
        "endo3r.data.schema",
        "stages._io",
    ),
)
