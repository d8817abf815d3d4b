"""Stage `video_depth`: relative-depth pseudo-labels for every frame (the L_dep supervision, DESIGN §7).

Backends: `depth_anything_v2` (transformers; a local model directory, hashed into the cache key), per-frame
predictions aligned across overlapping windows by least-squares scale and shift so they do not flicker;
`video_depth_anything` (its checkpoint by path, when its package is installed); `stereo` (the stereo depth of the
sequence as the label); `none` (no pseudo-label: the dataset gets no depth-loss supervision).

Every backend gives affine-invariant *inverse* depth (larger = nearer); the loss aligns it by scale and shift.
Output per unit: `video_depth.h5` with `depth_pseudo` (T,H,W) float16 and `valid` (T,H,W) bool; nothing for `none`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from endo3r.backends.h5io import write_frames_h5
from endo3r.backends.video_depth import make_video_depth_backend
from pipeline import StageSpec, UnitContext
from stages._io import upstream_h5

NAME = "video_depth"
BACKENDS = ("none", "stereo", "depth_anything_v2", "video_depth_anything")


@dataclass
class DepthAnythingParams:
    """Keyed parameters of Depth Anything V2."""

    model: str = "${oc.env:ENDO3R_WEIGHTS,weights}/Depth-Anything-V2-Small-hf"
    """Local transformers model directory (save_pretrained / huggingface-cli download of
    depth-anything/Depth-Anything-V2-{Small,Base,Large}-hf)."""
    input_size: int = 518
    """Short side of the network input (multiple of 14)."""
    align_window: int = 4
    """Frames per least-squares alignment window (< 2 disables the alignment)."""


@dataclass
class VideoDepthAnythingParams:
    """Keyed parameters of Video Depth Anything."""

    weights: str = ""
    """Checkpoint video_depth_anything_{vits,vitb,vitl}.pth."""
    encoder: str = ""
    """vits | vitb | vitl; inferred from the file name when empty."""
    input_size: int = 518
    """Network input size."""


@dataclass
class Params:
    """Keyed parameters of `video_depth`."""

    backend: str = "depth_anything_v2"
    """none | stereo | depth_anything_v2 | video_depth_anything."""
    depth_anything_v2: DepthAnythingParams = field(default_factory=DepthAnythingParams)
    """Depth Anything V2 settings."""
    video_depth_anything: VideoDepthAnythingParams = field(default_factory=VideoDepthAnythingParams)
    """Video Depth Anything settings."""


@dataclass
class Runtime:
    """Runtime knobs of `video_depth` (never keyed)."""

    device: str = "cpu"
    """Torch device of the learned backends."""
    batch_size: int = 4
    """Frames per forward pass."""


def hashed_files(params: Params) -> list[Path]:
    if params.backend == "depth_anything_v2":
        folder = Path(params.depth_anything_v2.model)
        if not folder.is_dir():
            raise FileNotFoundError(
                f"stage 'video_depth': model directory {folder} (param depth_anything_v2.model) does not exist; "
                "download depth-anything/Depth-Anything-V2-Small-hf with `huggingface-cli download ... --local-dir` "
                "on a machine with internet, or set stages.video_depth.params.backend=stereo|none"
            )
        return sorted(p for p in folder.iterdir() if p.is_file() and not p.name.startswith("."))
    if params.backend == "video_depth_anything":
        return [Path(params.video_depth_anything.weights)]
    return []


def run_unit(ctx: UnitContext) -> dict:
    p, rt = ctx.params, ctx.runtime
    if p.backend not in BACKENDS:
        raise ValueError(f"stages.video_depth.params.backend must be one of {BACKENDS}, got {p.backend!r}")
    if p.backend == "none":
        return {"backend": "none", "n_frames": 0}
    if p.backend == "stereo":
        if "stereo_depth" not in ctx.inputs:
            raise ValueError(f"{ctx.dataset}: video_depth backend 'stereo' needs the stereo_depth stage in its list")
        sd = upstream_h5(ctx.inputs["stereo_depth"], "stereo_depth")
        label = make_video_depth_backend("stereo")(sd.read("depth_stereo"), sd.read("valid"))
    else:
        frames = upstream_h5(ctx.inputs["rectify"], "rectify").read("left")
        if p.backend == "depth_anything_v2":
            q = p.depth_anything_v2
            net = make_video_depth_backend(
                "depth_anything_v2",
                model=q.model,
                input_size=q.input_size,
                align_window=q.align_window,
                device=rt.device,
                batch_size=rt.batch_size,
            )
            label = net(frames)
        else:
            q = p.video_depth_anything
            net = make_video_depth_backend(
                "video_depth_anything",
                weights=q.weights,
                encoder=q.encoder,
                input_size=q.input_size,
                device=rt.device,
            )
            label = net(frames, fps=30.0)
    inv, valid = np.asarray(label.inv_depth, np.float32), np.asarray(label.valid, bool)
    # Affine-invariant inverse depth has an arbitrary scale; normalise to a median of 1 so float16 never saturates.
    med = float(np.median(inv[valid])) if valid.any() else 1.0
    write_frames_h5(
        ctx.out_dir / f"{NAME}.h5",
        {"depth_pseudo": inv / max(med, 1e-12), "valid": valid},
        attrs={"kind": "inverse_depth", "backend": p.backend},
    )
    return {"backend": p.backend, "n_frames": int(len(inv)), "valid_fraction": round(float(valid.mean()), 4)}


SPEC = StageSpec(
    name=NAME,
    version=1,
    inputs=("rectify",),
    optional_inputs=("stereo_depth",),
    Params=Params,
    Runtime=Runtime,
    run_unit=run_unit,
    hashed_files=hashed_files,
)
