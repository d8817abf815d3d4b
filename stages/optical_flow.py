"""Stage `optical_flow`: forward and backward flow of the rectified left view, with validity.

For each stride s in `strides`, the flow between frames t and t+s in both directions, and a validity mask from
forward-backward consistency, the image border (occluded or leaving pixels are invalid) and rectify's
`valid_area` (the field of view): a correspondence is valid only when its source pixel and its target p + flow
(bilinear coverage >= 0.5) both see the scene, so the black surround of a scope's image circle never supervises.
Backends: `dis` (OpenCV DIS; needs nothing downloaded) and `raft` (torchvision RAFT from a local weights file,
whose sha256 enters the cache key). The memory's uncertainty check uses the same backends
(`endo3r.backends.optical_flow`).

Output per unit: `optical_flow.h5` with, for stride 1, `flow_fwd` / `flow_bwd` (T-1,H,W,2) float16 px and
`valid_fwd` / `valid_bwd` (T-1,H,W) bool; other strides add the suffix `_s<stride>` (T-s frames).
`flow_fwd[t]` maps frame t to t+s, `flow_bwd[t]` maps frame t+s back to t.
"""

from __future__ import annotations

import functools
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

from endo3r.backends.h5io import FLOW_QUANTUM_PX, FramesH5Writer
from endo3r.backends.optical_flow import DISParams, RAFTFlow, make_flow_backend
from pipeline import StageSpec, UnitContext
from stages._io import imap_frames, upstream_h5, weights_path

NAME = "optical_flow"


@dataclass
class RaftParams:
    """Keyed parameters of the RAFT backend (device and batch size are runtime knobs)."""

    model: str = "raft_large"
    """raft_large | raft_small."""
    weights: str = ""
    """Local state_dict file of the chosen model (torchvision's raft_large_C_T_SKHT_V2 weights, e.g.)."""
    num_flow_updates: int = 12
    """Recurrent refinement iterations (12..20)."""
    fb_alpha: float = 0.01
    """Forward-backward test relative tolerance."""
    fb_beta: float = 0.5
    """Forward-backward test absolute tolerance, px^2."""


@dataclass
class Params:
    """Keyed parameters of `optical_flow`."""

    backend: str = "dis"
    """dis | raft."""
    strides: list[int] = field(default_factory=lambda: [1])
    """Frame gaps to compute flow for; must include every `pack.stride` a mix uses."""
    dis: DISParams = field(default_factory=DISParams)
    """OpenCV DIS settings."""
    raft: RaftParams = field(default_factory=RaftParams)
    """torchvision RAFT settings."""


@dataclass
class Runtime:
    """Runtime knobs of `optical_flow` (never keyed)."""

    device: str = "cpu"
    """Torch device of the raft backend."""
    batch_size: int = 4
    """Image pairs per RAFT forward pass."""
    threads: int = 2
    """DIS pairs computed in parallel (OpenCV releases the GIL; one DIS instance per thread)."""


def check_params(p: Params) -> None:
    """Refuse, naming the key, a backend or strides no unit can run with (when the dataset is planned)."""
    if p.backend not in ("dis", "raft"):
        raise ValueError(f"stages.optical_flow.params.backend must be 'dis' or 'raft', got {p.backend!r}")
    if not p.strides or any(not isinstance(s, int) or isinstance(s, bool) or s < 1 for s in p.strides):
        raise ValueError(f"stages.optical_flow.params.strides must be positive integers, got {list(p.strides)}")


def build_backend(params: Params, runtime: Runtime):
    """The configured flow backend."""
    if params.backend == "dis":
        return make_flow_backend("dis", **asdict(params.dis))
    if params.backend == "raft":
        return make_flow_backend("raft", **asdict(params.raft), device=runtime.device, batch_size=runtime.batch_size)
    raise ValueError(f"stages.optical_flow.params.backend must be 'dis' or 'raft', got {params.backend!r}")


def hashed_files(params: Params) -> list[Path]:
    if params.backend != "raft":
        return []
    return [weights_path("optical_flow", "raft.weights", params.raft.weights, "RAFT state_dict", RAFTFlow.SOURCE)]


def suffix(stride: int) -> str:
    """Array-name suffix of a stride ('' for 1)."""
    return "" if stride == 1 else f"_s{stride}"


def within_area(valid: np.ndarray, flow: np.ndarray, area: np.ndarray) -> np.ndarray:
    """Validity restricted to correspondences that start and end inside `area`.

    Args:
        valid: (H, W) bool validity of `flow` on its source grid.
        flow: (H, W, 2) float px, source pixel p maps to p + flow.
        area: (H, W) bool pixels that see the scene (the same for both frames: the scope does not move on the
            sensor).

    Returns:
        (H, W) bool: `valid` and p inside `area` and p + flow inside it (bilinear coverage >= 0.5; beyond the
        image counts as outside).
    """
    h, w = area.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    mx = u + np.asarray(flow[..., 0], np.float32)
    my = v + np.asarray(flow[..., 1], np.float32)
    cover = cv2.remap(area.astype(np.float32), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return valid & area & (cover >= 0.5)


def run_unit(ctx: UnitContext) -> dict:
    p = ctx.params
    check_params(p)
    rect = upstream_h5(ctx.inputs["rectify"], "rectify")
    n = rect.length("left")
    threads = ctx.runtime.threads if p.backend == "dis" else 1  # RAFT batches on its device instead
    strides = sorted(set(p.strides))
    # Frames are read lazily (a long video never sits in memory); each is needed as t and again as t + s, and
    # imap_frames works in order within a bounded window, so a small cache saves the second decompression.
    frame = functools.lru_cache(maxsize=8 * max(threads, 1) + max(strides, default=1))(lambda t: rect.read("left", t))
    fields = {"flow_fwd": "fwd", "flow_bwd": "bwd", "valid_fwd": "valid_fwd", "valid_bwd": "valid_bwd"}
    quantum = {f"{name}{suffix(s)}": FLOW_QUANTUM_PX for s in strides for name in fields if name.startswith("flow")}
    h, w = frame(0).shape[:2]
    # Read once: the field of view is one mask per sequence. Old rectify outputs without it mean "all inside".
    area = np.asarray(rect.read("valid_area", 0), bool) if "valid_area" in rect else None
    if area is not None and area.shape != (h, w):
        raise ValueError(f"{ctx.dataset}/{ctx.unit}: rectify valid_area is {area.shape}, frames are {(h, w)}")
    area = None if area is None or area.all() else area  # all inside: nothing to mask (and nothing to compute)
    valid_fractions = []
    with FramesH5Writer(ctx.out_dir / f"{NAME}.h5", quantum=quantum) as out:  # frame by frame, bounded memory
        for s in strides:
            valid_px = dict.fromkeys(fields, 0)
            pairs = imap_frames(
                lambda backend, t, s=s: backend.pair(frame(t), frame(t + s)),
                range(max(n - s, 0)),
                threads,
                lambda: build_backend(p, ctx.runtime),
                f"optical_flow {ctx.unit} s={s}",
                ctx.progress,
            )
            for fp in pairs:
                if area is not None:
                    fp = fp._replace(
                        valid_fwd=within_area(fp.valid_fwd, fp.fwd, area),
                        valid_bwd=within_area(fp.valid_bwd, fp.bwd, area),
                    )
                for name, attr in fields.items():
                    arr = getattr(fp, attr)
                    out.append(name + suffix(s), arr[None])
                    if name.startswith("valid"):
                        valid_px[name] += int(arr.sum())
            for name in fields:  # a sequence shorter than the stride still gets its (empty) arrays
                if name + suffix(s) not in out:
                    shape, dtype = ((h, w, 2), np.float32) if name.startswith("flow") else ((h, w), bool)
                    out.append(name + suffix(s), np.zeros((0, *shape), dtype))
            if n > s:
                valid_fractions += [valid_px[k] / ((n - s) * h * w) for k in ("valid_fwd", "valid_bwd")]
    return {
        "n_frames": int(n),
        "strides": strides,
        "valid_fraction": round(float(np.mean(valid_fractions)), 4) if valid_fractions else 0.0,
    }


SPEC = StageSpec(
    name=NAME,
    # 2: validity also requires source and target inside rectify's valid_area (the field of view), so flow in the
    # black surround of a scope's image circle or in rectification corners no longer counts as a label.
    version=2,
    inputs=("rectify",),
    Params=Params,
    Runtime=Runtime,
    run_unit=run_unit,
    hashed_files=hashed_files,
    check_params=check_params,
    code=("endo3r.backends.optical_flow", "endo3r.backends.h5io", "stages._io"),
)
