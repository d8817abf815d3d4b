"""Online reconstruction of a video / image folder / live source with a trained Endo3R model.

API: `Reconstructor(model, policy).step(image)` frame by frame, `run(source)` over a video or folder, `save(...)`.
CLI: ``python -m endo3r.reconstruct input=clip.mp4 ckpt=endo3r.pth out=outputs/clip [model=full policy=spann3r]``
writes depth maps (npy + png16), a TUM trajectory, K, a fused PLY point cloud and meta.json, frame by frame (a
live source, `input=0` or `input=rtsp://...`, runs until it ends, max_frames or Ctrl-C, which finishes the folder with
the frames so far, in bounded memory), plus the input frames (images/); `export=[colmap,nerfstudio]` then writes a
COLMAP model / transforms.json (`endo3r.export.scene`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import logging
import sys
import time
import weakref
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path, PurePosixPath
from typing import NamedTuple

import numpy as np
import torch

from endo3r.backends.fov import FovEstimator, FovParams
from endo3r.backends.rectify import crop_intrinsics
from endo3r.cli import Stopped, next_command
from endo3r.data._common import check_K, pinhole_K
from endo3r.export.staging import CARRY, RUN, check_not_cwd
from endo3r.export.writer import ResultWriter, check_point_options, classify_entry, output_names, save_results
from endo3r.frames import (
    IMAGE_SUFFIXES,
    STREAM_PREFIXES,
    VIEWS,
    FrameSource,
    as_rgb_frame,
    check_stride,
    crop_kept_fraction,
    fit_image,
    iter_frames,
    open_frames,
    source_fps,
)
from endo3r.geometry.camera import UNRECORDED_PRINCIPAL_POINT
from endo3r.model.cameras import (
    check_pnp_options,
    depth_from_global,
    intrinsics_from_pointmap,
    pose_from_pointmap,
)
from endo3r.model.endo3r import Endo3R, StepOutput, normalize_image
from endo3r.model.memory import FrameState, MemoryPolicy, ObserveJob, build_policy
from endo3r.model.memory_endo3r import Endo3RMemory
from endo3r.options import (
    AMP_DTYPES,
    ReconstructorOptions,
    build_reconstructor,
    load_model,
    load_network,
    parse_options,
    run_cli,
)
from pipeline import stop
from pipeline.progress import progress_bar

logger = logging.getLogger(__name__)

MIN_CROP_KEPT = 0.6
"""A first frame whose centre crop to the model's aspect keeps less of its area than this is warned about: a 2:1
frame (a stereo pair stacked or side by side) would be cut across the seam between its views."""

# The frame sources, the writer and the options live in their own modules; they stay importable from here, where
# user code and the README have always found them.
__all__ = [
    "AMP_DTYPES",
    "IMAGE_SUFFIXES",
    "STREAM_PREFIXES",
    "FrameResult",
    "ReconstructConfig",
    "Reconstructor",
    "ReconstructorOptions",
    "ResultWriter",
    "build_reconstructor",
    "fit_image",
    "iter_frames",
    "load_model",
    "main",
    "parse_options",
    "save_results",
    "source_fps",
]


@dataclass
class FrameResult:
    """Everything recovered for one frame, at the model resolution (H, W) = `model.cfg.img_size`.

    Every array is at the model resolution, not the input's: the input frame was centre-cropped to the model's
    aspect ratio and resized (`endo3r.frames.fit_image`); `intrinsics_at_input()` gives `K` at the input size.
    Units are the model's: millimetres for a model trained with metric supervision, else an arbitrary scale. Within
    one stream (from `reset()` / `run` to the next) every frame shares that scale and the frame-0 coordinates, so
    depths and camera centres are comparable across frames; a new stream has its own scale and its own world.
    """

    index: int
    """0-based frame index in the stream (counts every frame fed to `step` since the last `reset()`)."""
    pts3d_world: np.ndarray
    """(H, W, 3) float32 pointmap in world coordinates = frame 0's camera (OpenCV axes: x right, y down, z forward),
    in model units (mm for a metric model); defined everywhere, also outside `fov`."""
    conf: np.ndarray
    """(H, W) float32 confidence of the pointmap: >= 1 (DUSt3R's 1 + exp), relative, not a probability; higher is
    more reliable (the point cloud keeps conf > `conf_thresh`, 1.5 by default); 0 outside the field of view `fov`."""
    depth: np.ndarray
    """(H, W) float32 z-depth along this frame's optical axis (the pointmap moved into its camera by `T_wc`), in
    model units (mm for a metric model), scale-consistent over the stream; NaN outside the field of view `fov`."""
    K: np.ndarray
    """(3, 3) float64 intrinsics at the model resolution (H, W), pixel centres at integers: the given `intrinsics`
    carried through the crop and resize, else the Weiszfeld focal of frame 0 (fx = fy) with the principal point of
    the network's convention (`ModelConfig.principal_point`, read when K is estimated: ((W-1)/2, (H-1)/2) for this
    project's networks, (W/2, H/2) for the public checkpoints' and for a network whose config names none,
    `UNRECORDED_PRINCIPAL_POINT`). The same for every frame of a stream."""
    T_wc: np.ndarray
    """(4, 4) float64 camera-to-world of this frame: x_world = T_wc @ [x_cam, 1], world = frame 0's camera as the
    network predicted it (frame 0's own T_wc is estimated by PnP too, so it is near, not exactly, the identity)."""
    image: np.ndarray
    """(H, W, 3) uint8 RGB input as the model saw it (cropped and resized; a copy, never the caller's buffer)."""
    pose_ok: bool = True
    """False when PnP failed and `T_wc` was carried over from the previous frame (identity for frame 0): the frame's
    depth is then computed with that stale camera, so treat its `T_wc` and `depth` as unknown."""
    fov: np.ndarray | None = None
    """(H, W) bool field-of-view mask as it stood when this frame arrived (True = the scope sees the scene there);
    None when the Reconstructor runs with fov=False."""
    input_hw: tuple[int, int] | None = None
    """(H, W) of the frame as fed to `step`, before the crop and resize; None where unknown."""
    provisional: bool = False
    """True for the last frame's result as `flush()` gives it (its target-branch prediction): if the stream goes on,
    the next `step` returns this frame again, final; if it ends here, this is the frame's final result."""

    def intrinsics_at_input(self) -> np.ndarray:
        """(3, 3) float64 `K` at the input frame's resolution `input_hw` (the inverse of the centre crop and resize).

        Only the cropped centre of the input was seen, so the principal point is offset by the crop.

        Raises:
            ValueError: `input_hw` is unknown.
        """
        if self.input_hw is None:
            raise ValueError(f"frame {self.index}: input_hw unknown, so K cannot be mapped to the input resolution")
        h, w = self.input_hw
        th, tw = self.image.shape[:2]
        # the same crop as endo3r.backends.rectify.crop_resize / crop_intrinsics, undone
        cw, ch = (round(h * tw / th), h) if h * tw < w * th else (w, round(w * th / tw))
        sx, sy = tw / cw, th / ch
        K = np.asarray(self.K, np.float64).copy()
        K[0, 0] /= sx
        K[1, 1] /= sy
        K[0, 2] = (K[0, 2] + 0.5) / sx - 0.5 + (w - cw) // 2
        K[1, 2] = (K[1, 2] + 0.5) / sy - 0.5 + (h - ch) // 2
        return K


def _intrinsics_matrix(intrinsics) -> np.ndarray:
    """(3, 3) float64 K from [fx, fy, cx, cy] or a 3x3 matrix; ValueError unless a valid pinhole camera."""
    K = np.asarray(intrinsics, dtype=np.float64)
    if K.shape == (4,):
        return pinhole_K(K, "intrinsics")
    if K.shape != (3, 3):
        raise ValueError(f"intrinsics: expected [fx, fy, cx, cy] or a 3x3 matrix, got shape {K.shape}")
    return check_K(K, "intrinsics")


def _scale_hint(K: np.ndarray, w: int, h: int) -> str:
    """'; calibrated at 1920x1080? scale K by 1/3' when one calibration size, (w, h) times a simple factor, puts
    the principal point near that size's centre; '' when none does."""
    # a calibrated principal point sits near the centre of the image it was calibrated on: (2cx + 1, 2cy + 1) is
    # that image's size, give or take the lens's decentring
    sx, sy = (2 * K[0, 2] + 1) / w, (2 * K[1, 2] + 1) / h
    if not (sx > 0 and sy > 0 and abs(sx / sy - 1) < 0.1):
        return ""
    s = Fraction((sx + sy) / 2).limit_denominator(4)
    cal_w, cal_h = w * s, h * s
    if s <= 0 or s == 1 or cal_w.denominator != 1 or cal_h.denominator != 1:
        return ""
    inv = 1 / s
    factor = f"1/{s.numerator}" if s.denominator == 1 else f"{inv.numerator}/{inv.denominator}"
    return f"; calibrated at {cal_w}x{cal_h}? scale K by {factor} for these frames (fx, fy, cx + 0.5, cy + 0.5)"


def _check_intrinsics(K: np.ndarray, hw: tuple[int, int]) -> None:
    """Refuse given intrinsics that cannot belong to a frame of size `hw` (H, W); warn of an off-centre one.

    Raises:
        ValueError: the principal point lies outside the frame, or a focal length is below 0.1 or above 10 times the
            frame's longer side (fields of view of about 157 and 6 degrees), naming `intrinsics` and the frame size.
    """
    h, w = hw
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    given = f"intrinsics=[{fx:g}, {fy:g}, {cx:g}, {cy:g}]"
    problems = []
    if not (-0.5 < cx < w - 0.5 and -0.5 < cy < h - 0.5):  # pixel centres at integers: the frame spans -0.5..w-0.5
        problems.append(f"the principal point ({cx:g}, {cy:g}) lies outside the {w}x{h} input frame")
    side = max(w, h)
    if not (0.1 * side <= min(fx, fy) and max(fx, fy) <= 10 * side):
        problems.append(
            f"focal lengths fx={fx:g}, fy={fy:g} are implausible for a {w}x{h} input frame (expected 0.1 to 10 times "
            f"its {side} px longer side)"
        )
    if problems:
        raise ValueError(
            f"{given}: {'; '.join(problems)}; expected [fx, fy, cx, cy] in pixels of the frames as read (with view=, "
            f"of the chosen half){_scale_hint(K, w, h)}"
        )
    if abs(cx - (w - 1) / 2) > w / 4 or abs(cy - (h - 1) / 2) > h / 4:
        logger.warning(
            "%s: the principal point is far from the centre of the %dx%d input frame (K of another resolution?)%s",
            given, w, h, _scale_hint(K, w, h),
        )  # fmt: skip


def _hand_cameras(
    frame: FrameState, K: torch.Tensor, T_wc: torch.Tensor, pose_ok: bool, device: torch.device | str, dtype
) -> None:
    """Give the memory's frame state its cameras, on its device and dtype, for the policy's check. A kept (stale)
    camera (`pose_ok` False) is not handed on: the check must not judge tokens by it."""
    frame.T_wc = T_wc.to(device, dtype) if pose_ok else None
    frame.K = K.to(device, dtype)


def _crop_warning(hw: tuple[int, int], size_hw: tuple[int, int], index: int) -> None:
    kept = crop_kept_fraction(hw, size_hw)
    if kept < MIN_CROP_KEPT:
        logger.warning(
            "frame %d: the centre crop of the %dx%d frame to the model's %dx%d aspect keeps only %.0f%% of it; a "
            "stereo pair stacked or side by side? reconstruct one of its views with view=top|bottom|left|right "
            "(open_frames(view=...) in the API); if view= was given, check it against how the pair is laid out (a "
            "frame that is not a stereo pair needs view=full)",
            index, hw[1], hw[0], size_hw[1], size_hw[0], 100 * kept,
        )  # fmt: skip


def _mask_outside(fov: np.ndarray | None, conf: np.ndarray, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """conf 0 and depth NaN outside the field of view, in place: both are the result's own arrays (`_owned_numpy`)."""
    if fov is not None and not fov.all():
        conf[~fov], depth[~fov] = 0.0, np.nan
    return conf, depth


def _owned_numpy(t: torch.Tensor, dtype: torch.dtype | None = None) -> np.ndarray:
    """`t` (any device) as a numpy array of `dtype` (None: its own) that shares memory with no tensor: one copy.

    `.cpu().numpy()` of a CPU tensor is a view of it, and the memory policy and the Reconstructor keep the tensors a
    result is made of; a result edited in place (an overlay, a unit change) must not change later frames. The
    transfer off a GPU or a dtype conversion is that one copy, so nothing is copied twice.
    """
    return t.detach().to("cpu", dtype or t.dtype, copy=True).numpy()


def _fov_params(params: dict | None) -> FovParams:
    """`FovParams` from a plain dict (the `fov_params` option), naming a misspelt key and the valid ones."""
    valid = [f.name for f in dataclasses.fields(FovParams)]
    unknown = sorted(set(params or {}) - set(valid))
    if unknown:
        raise ValueError(f"fov_params: unknown key(s) {unknown}; valid keys are {valid}")
    try:
        return FovParams(**dict(params or {}))
    except ValueError as err:  # "FovParams.dark_dn: ..." names the class; the user typed fov_params={dark_dn: ...}
        raise ValueError(str(err).replace("FovParams.", "fov_params.", 1)) from err


# Which live Reconstructor holds each policy object (by id; the Reconstructor keeps its policy alive): one policy
# fed by two streams would interleave their tokens in one memory.
_POLICY_OWNERS: weakref.WeakValueDictionary[int, Reconstructor] = weakref.WeakValueDictionary()


def _same_device(a: torch.device, b: torch.device) -> bool:
    """`cuda` and `cuda:0` are the same place for a model; torch.device equality says they differ."""
    return a.type == b.type and (a.index is None or b.index is None or a.index == b.index)


@dataclass
class _Finished:
    """What the pipeline's worker computed for one frame (everything on the CPU)."""

    index: int  # stream index
    pts3d: torch.Tensor  # (1, H, W, 3) CPU copy of the pointmap
    conf: torch.Tensor  # (1, H, W) CPU copy of the confidence
    K: torch.Tensor  # (1, 3, 3) the stream's K (estimated on frame 0)
    T_wc: torch.Tensor  # (1, 4, 4) float64
    depth: torch.Tensor  # (1, H, W)
    pose_ok: bool
    observe: object  # the policy's check result for `apply_observe` (None without a job)
    cameras_s: float  # worker seconds in the cameras
    observe_s: float  # worker seconds in the policy's check
    fov: np.ndarray | None = None  # (H, W) bool field of view captured with the frame (None with fov=False)


class _Cameras(NamedTuple):
    """What `Reconstructor._cameras` computed for one frame."""

    K: torch.Tensor  # (1, 3, 3) the stream's K: estimated from frame 0's pointmap (or given), then kept
    T_wc: torch.Tensor  # (1, 4, 4) float64 camera-to-world (the previous one's copy when the fit failed)
    depth: torch.Tensor  # (1, H, W) z of the pointmap in this camera
    pose_ok: bool  # False when the fit failed


def check_max_frames(max_frames, what: str = "max_frames") -> int | None:
    """`max_frames` as an int >= 2, or None (every frame); ValueError naming `what` otherwise."""
    if max_frames is None:
        return None
    if isinstance(max_frames, bool) or not isinstance(max_frames, int | np.integer) or max_frames < 1:
        raise ValueError(f"{what}={max_frames!r}: expected an integer >= 2 (frames to reconstruct), or null for all")
    if max_frames == 1:
        raise ValueError(
            f"{what}=1: a reconstruction needs at least 2 frames (the network works on pairs); expected {what} >= 2 "
            "or null for all"
        )
    return int(max_frames)


class StreamInputError(ValueError):
    """Frames a stream cannot reconstruct, whatever the model: fewer than 2 of them, or sizes that differ. A caller
    that reconstructs many streams (evaluation) records it as that stream's failure and goes on with the others."""


class FrameSizeError(StreamInputError):
    """A frame whose size differs from its stream's first frame (`Reconstructor.step`)."""

    def __init__(self, index: int, hw: tuple[int, int], first_hw: tuple[int, int], message: str):
        super().__init__(message)
        self.index = index
        """The frame's index in the stream."""
        self.hw = hw
        """Its (H, W)."""
        self.first_hw = first_hw
        """(H, W) of the stream's first frame."""


class Reconstructor:
    """Streaming reconstruction: feed frames one at a time.

    The loop needs frame t to finalise frame t-1 (Spann3R/Endo3R predict the reference frame of each pair), so
    `step(frame t)` returns the result of frame t-1 (None for the first frame) and `flush()` returns the last
    frame's result (its target-branch prediction). `run` does both. `flush()` does not end the stream: a `step`
    after it goes on and returns the flushed frame again, final (see `flush`).

    Pipelined (`pipeline=True`): the cameras, depth and the policy's check of frame t-1 run on one worker thread
    while the caller goes on to the network step of frame t+1 (on a GPU the network is queued kernels, the cameras
    and the flow are CPU work that releases the GIL). `step(frame t)` then returns frame t-2's result (None for
    the first two calls) and the stream ends with two results, each from one `flush()` call (call it until it
    returns None; `stream` / `run` do). Results are the same frames in the same order. Memory semantics: the
    check that `observe(frame t-1)` makes (it judges frame t-2's tokens with the flow t-2 -> t-1) is applied to the
    memory after the network step of frame t+1 instead of before it, i.e. before the memory read of frame t+2, one
    frame later than sequentially. A policy that does not change the memory in `observe` (`spann3r`,
    `append_all`, `endo3r_released`) is unaffected. `endo3r` applies a removal only when the frame leaves the
    temporal buffer, and holds the oldest frame there (one extra at most) until its check has landed; with
    `temporal_frames >= 2` that wait absorbs the delay, so every read sees the same tokens as sequentially and the
    results are identical. With `temporal_frames = 1` frames would leave the temporal buffer unchecked (warned)
    and enter the spatial buffer with all their tokens. The worker computes on CPU copies of the pointmap,
    images and cameras (taken on the calling thread, as the results need them anyway), so it never synchronises
    the device queue the main thread fills; the memory is only mutated on the calling thread
    (`MemoryPolicy.prepare_observe` / `apply_observe`). An exception raised on the worker is raised again by the
    next `step` / `flush`, after which the stream must be `reset()`.

    Integrating a live source:

    - Frames are RGB uint8 (H, W, 3), numpy or torch (see `step`); OpenCV captures give BGR, so convert first. Any
      input size works (centre crop to the model's aspect, then resize), but one stream keeps one size: a frame of
      another size (a scope or capture-mode switch is a new camera) is refused until `reset()`.
    - `step` copies what it keeps, so the caller may refill its capture buffer at once.
    - A refused frame (ValueError) leaves the stream as it was: the next valid frame continues it.
    - One stream per Reconstructor. Several Reconstructors may share one model (interleaved on one thread, or one
      per thread: each has its own memory), on one device: the model is moved to `device`. Each needs its own
      policy; a policy object already held by another live Reconstructor is refused.
    - Blank frames (no signal, a saturating flash) go through the network like any other and their tokens enter
      the memory; drop them before `step` if the source produces them (the field-of-view estimate skips them,
      `FovParams.blank_spread_dn`).
    """

    def __init__(
        self,
        model: Endo3R,
        policy: MemoryPolicy | str = "endo3r",
        policy_params: dict | None = None,
        device: str | torch.device = "cpu",
        pnp: dict | None = None,
        flow: str | Callable | None = "dis",
        flow_params: dict | None = None,
        amp_dtype: torch.dtype | None = None,
        compile: str | None = None,
        pipeline: bool = False,
        fov: bool = True,
        fov_params: dict | None = None,
        intrinsics: Sequence[float] | np.ndarray | None = None,
    ):
        """
        Args:
            model: the network (put in eval mode here).
            policy: a `MemoryPolicy` or a registered name.
            policy_params: parameters when `policy` is a name.
            device: where the network runs.
            pnp: keyword arguments of `endo3r.model.cameras.pose_from_pointmap`: `backend` "pycolmap" (default,
                RANSAC on the CPU), "opencv", or "gauss_newton" (robust Gauss-Newton on the model's device,
                warm-started from the previous frame: no CPU round trip), plus that backend's options.
            flow: optical flow for a policy's uncertainty check: a backend name of `endo3r.backends.optical_flow`
                ('dis', 'raft'), a callable `(img0, img1) -> (H, W, 2)`, or None. Only used by policies that
                take a flow function (`endo3r`, `endo3r_released`); the same backends as the `optical_flow` stage.
            flow_params: keyword arguments of the flow backend (e.g. `weights` for RAFT).
            amp_dtype: autocast dtype of the network (e.g. torch.bfloat16 on a GPU); None runs it in fp32. The DPT
                heads, cameras and memory checks stay in fp32 either way.
            compile: a `torch.compile` mode for the network's fixed-shape parts (`Endo3R.compile_static`; on CUDA
                "reduce-overhead" replays them as CUDA graphs), or None for eager. The first frames pay the
                compilation.
            pipeline: run the cameras and the policy's check on a worker thread, overlapping the next network step
                (see the class docstring: results two frames behind, the memory check one frame later).
            fov: track the endoscope's field of view (`endo3r.backends.fov.FovEstimator`, fed every fitted frame)
                and keep the pixels outside it (the black surround of the scope's image circle) out of the focal
                estimate, the PnP / Gauss-Newton camera fit, the depth (NaN) and the confidence (0, so no point
                cloud); each frame uses the mask as it stood when that frame arrived. False: every pixel counts.
            fov_params: `endo3r.backends.fov.FovParams` fields (dark_dn, blur_px, margin_px, ...).
            intrinsics: a calibrated camera: [fx, fy, cx, cy] (or a 3x3 K) in pixels of the frames as fed to `step`
                (pixel centres at integers, OpenCV's convention). It is carried through the centre crop and resize
                to the working size and used instead of the Weiszfeld focal / centred principal point for every
                frame's PnP and depth; every frame of a stream must then have the size of the first. The first frame
                refuses a K whose principal point lies outside it or whose focal lengths are implausible for its size
                (K of another resolution: the error suggests the scale). None: estimated.

        Attributes:
            timings: seconds spent in the last `step` / `flush`: 'network' (encode, memory read, decode, heads,
                memory write), 'cameras' (focal, PnP, depth) and 'memory_observe' (the policy's check, including
                its optical flow). On CUDA each phase ends with a synchronize, so the split is exact. Pipelined,
                'cameras' and 'memory_observe' are the worker's seconds for the returned frame (they overlapped the
                network step), and 'pipeline_wait' is how long the calling thread waited for the worker. With
                fov=True, 'fov' is the field-of-view update of the fed frame.
        """
        self.model = model.eval().to(device)
        if compile is not None:
            self.model.compile_static(compile)
        self.device = torch.device(device)
        self.policy = build_policy(policy, policy_params) if isinstance(policy, str) else policy
        owner = _POLICY_OWNERS.get(id(self.policy))
        if owner is not None and owner.policy is self.policy:
            raise ValueError(
                f"policy: this {type(self.policy).__name__} object is already the memory of another live "
                "Reconstructor; "
                "two streams would write into one memory: give each Reconstructor its own policy (a name, or a new "
                "instance), or close() the other first"
            )
        _POLICY_OWNERS[id(self.policy)] = self
        if hasattr(self.policy, "set_flow_fn") and getattr(self.policy, "flow_fn", None) is None and flow is not None:
            if isinstance(flow, str):
                from endo3r.backends.optical_flow import make_flow_backend

                flow = make_flow_backend(flow, **dict(flow_params or {}))
            self.policy.set_flow_fn(flow)
        self.pnp = check_pnp_options(pnp)
        self.size_hw = tuple(model.cfg.img_size)
        self.amp_dtype = amp_dtype
        self.timings: dict[str, float] = {}
        self.fov = bool(fov)
        self.fov_params = _fov_params(fov_params)
        self.intrinsics = None if intrinsics is None else _intrinsics_matrix(intrinsics)
        self.pipeline = bool(pipeline)
        self._worker = ThreadPoolExecutor(1, thread_name_prefix="endo3r-cameras") if self.pipeline else None
        self._pending: Future | None = None
        self._pending_frame: FrameState | None = None
        self._failed: BaseException | None = None
        p = getattr(self.policy, "params", None)
        if self.pipeline and isinstance(self.policy, Endo3RMemory) and p.uncertainty_check and p.temporal_frames < 2:
            logger.warning(
                "pipeline=true with memory policy endo3r temporal_frames=%d: frames leave the temporal buffer before "
                "their uncertainty check lands (needs temporal_frames >= 2)",
                p.temporal_frames,
            )
        self.reset()

    def _clock(self) -> float:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        return time.perf_counter()

    def reset(self) -> None:
        """Start a new stream (empties the memory; waits for and discards the pipeline's in-flight frame)."""
        self._discard_pending()
        self._failed = None
        self.state = self.model.init_stream(self.policy)
        self.K: torch.Tensor | None = None
        self._K_given: np.ndarray | None = (
            None  # `intrinsics` at the working size, once the first frame's size is known
        )
        self._input_hw: tuple[int, int] | None = None
        self._last_T_wc = torch.eye(4, dtype=torch.float64)[None]
        self._images: dict[int, np.ndarray] = {}
        self._fov_est = FovEstimator(self.fov_params) if self.fov else None
        self._fov_masks: dict[int, np.ndarray] = {}  # per stream index, captured when the frame arrived
        self._flushed_index: int | None = None  # the frame whose provisional result `flush` gave last

    def close(self) -> None:
        """Stop the pipeline's worker thread, discarding its in-flight frame (the memory is kept, for inspection),
        and release the policy for another Reconstructor; a pipelined reconstructor cannot step after it."""
        self._discard_pending()
        if self._worker is not None:
            self._worker.shutdown(wait=True)
        if _POLICY_OWNERS.get(id(self.policy)) is self:  # the policy may now serve another Reconstructor
            del _POLICY_OWNERS[id(self.policy)]

    def _discard_pending(self) -> None:
        """Wait for the pipeline's in-flight frame, if any, and drop it."""
        if self._pending is not None:
            with contextlib.suppress(BaseException):  # the discarded frame's error belongs to the old stream
                self._pending.result()
        self._pending, self._pending_frame = None, None

    def _cameras(
        self, index: int, pts3d: torch.Tensor, conf: torch.Tensor | None = None, fov: np.ndarray | None = None
    ) -> _Cameras:
        """Focal (frame 0), `T_wc` by PnP and depth of one frame, from the stream's K and previous camera.

        Pure: reads `K` / `_last_T_wc` and sets neither (`_keep_cameras` does, for a final result), so a provisional
        result (`flush`) and the pipeline's worker thread leave the stream's state alone. Only pixels inside `fov`
        ((H, W) bool, None = all) constrain K and T_wc; the depth covers every pixel.
        """
        fit = pts3d
        if fov is not None and not fov.all():
            # NaN is what the Weiszfeld focal, both RANSAC PnP backends and Gauss-Newton already skip
            inside = torch.from_numpy(fov).to(pts3d.device)[None, :, :, None]
            fit = torch.where(inside, pts3d, torch.full_like(pts3d, float("nan")))
        K = self.K
        if K is None and self._K_given is not None:
            K = torch.from_numpy(self._K_given)[None].to(fit.device)
        elif K is None:  # focal from frame 0's pointmap, which is in frame 0's own camera
            # read now, not when the Reconstructor was built: a checkpoint loaded since (`load_checkpoint`) brings
            # its own convention in a new `cfg`
            convention = getattr(self.model.cfg, "principal_point", UNRECORDED_PRINCIPAL_POINT)
            K = intrinsics_from_pointmap(fit.float(), principal_point=convention)
        pose_ok = True
        try:
            # Streams move smoothly: the previous camera is the Gauss-Newton backend's start (RANSAC ignores it).
            warm = {"T_wc_init": self._last_T_wc} if self.pnp.get("backend") == "gauss_newton" else {}
            # the network's own say on which points to trust: `pnp.conf_thresh` drops the points below it and
            # Gauss-Newton weights by it (RANSAC's subset stays uniform: `geometry.pnp._select` says why)
            c = None if conf is None else conf.float()
            T_wc = pose_from_pointmap(fit.float(), K, conf=c, **self.pnp, **warm)
        except ValueError as err:
            # A live stream must not stop on one bad frame; the flag lets evaluation count these.
            logger.warning("frame %d: %s; keeping the previous camera", index, err)
            T_wc, pose_ok = self._last_T_wc.to(pts3d.device, copy=True), False
        return _Cameras(K, T_wc, depth_from_global(pts3d, T_wc), pose_ok)

    def _keep_cameras(self, K: torch.Tensor, T_wc: torch.Tensor) -> None:
        """Make a final result's K and camera the stream's: the next frame's fit starts from them."""
        self.K, self._last_T_wc = K, T_wc

    def _finish(self, index: int, pts3d: torch.Tensor, conf: torch.Tensor, provisional: bool = False) -> FrameResult:
        """Cameras, the policy's check and the result of frame `index` (sequential loop, and `flush`).

        provisional: the last frame's target-branch result for `flush`; the stream stays as it was (the K and the
        previous camera the next frame's fit starts from, the frame's image and mask, the memory), so the frame's
        final result from the next `step` is the one a run without the flush gives.
        """
        t0 = self._clock()
        fov = self._fov_masks.get(index) if provisional else self._fov_masks.pop(index, None)
        K, T_wc, depth, pose_ok = self._cameras(index, pts3d, conf, fov)
        t1 = self._clock()
        frame = None if provisional else self.state.extras.get("last_frame_state")
        if provisional:
            # the final result hands out the same image and mask (the memory's `valid` is a view of the mask on CPU)
            image, fov = self._images[index].copy(), None if fov is None else fov.copy()
        else:
            self._keep_cameras(K, T_wc)
            image = self._images.pop(index)
        if frame is not None and frame.index == index:
            # `frame` holds the tensors on the model's device; the cameras come back to it from the CPU
            _hand_cameras(frame, K, T_wc, pose_ok, pts3d.device, pts3d.dtype)
            self.policy.observe(frame)
        self.timings["cameras"], self.timings["memory_observe"] = t1 - t0, self._clock() - t1
        # depth is a fresh tensor (float64 -> float32); the rest are kept by the memory or by this Reconstructor
        arrays = (_owned_numpy(t[0], torch.float32) for t in (pts3d, conf))
        return self._result(index, *arrays, depth[0].float().cpu().numpy(), K, T_wc, image, pose_ok, fov, provisional)

    def _result(
        self,
        index: int,
        pts3d: np.ndarray,
        conf: np.ndarray,
        depth: np.ndarray,
        K: torch.Tensor,
        T_wc: torch.Tensor,
        image: np.ndarray,
        pose_ok: bool,
        fov: np.ndarray | None,
        provisional: bool = False,
    ) -> FrameResult:
        """The `FrameResult` of one frame (sequential and pipelined loops alike), conf and depth masked outside its
        field of view; `pts3d`, `conf`, `depth` are the result's own arrays, (H, W[, 3]); `K`, `T_wc` (1, 3, 3) and
        (1, 4, 4) are copied (the next frame's fit starts from `T_wc`)."""
        conf, depth = _mask_outside(fov, conf, depth)
        return FrameResult(
            index=index,
            pts3d_world=pts3d,
            conf=conf,
            depth=depth,
            K=_owned_numpy(K[0]),
            T_wc=_owned_numpy(T_wc[0]),
            image=image,
            input_hw=self._input_hw,
            pose_ok=pose_ok,
            fov=fov,
            provisional=provisional,
        )

    # ---- the pipeline --------------------------------------------------------------------------------------
    def _submit(self, index: int, pts3d: torch.Tensor, conf: torch.Tensor) -> None:
        """Hand frame `index` to the worker; the CPU copies and the policy's job are taken here, on this thread."""
        frame = self.state.extras.get("last_frame_state")
        frame = frame if frame is not None and frame.index == index else None
        # copies, never views (on CPU `.cpu()` is one): the result hands them out and the memory keeps `pts3d`
        pts_cpu, conf_cpu = pts3d.to("cpu", torch.float32, copy=True), conf.to("cpu", torch.float32, copy=True)
        job, frame_cpu = None, None
        if frame is not None:
            job = self.policy.prepare_observe(frame, device="cpu")
            if job is not None:
                image = self._images[index]
                frame_cpu = dataclasses.replace(
                    frame, image=torch.from_numpy(image)[None], pts3d_world=pts_cpu, conf=conf_cpu
                )
        self._pending_frame = frame
        fov = self._fov_masks.pop(index, None)  # this frame's own mask: later frames only add to their own copies
        self._pending = self._worker.submit(self._work, index, pts_cpu, conf_cpu, job, frame_cpu, pts3d.dtype, fov)

    @torch.no_grad()  # grad mode is per thread
    def _work(
        self,
        index: int,
        pts3d: torch.Tensor,
        conf: torch.Tensor,
        job: ObserveJob | None,
        frame: FrameState | None,
        dtype: torch.dtype,
        fov: np.ndarray | None = None,
    ) -> _Finished:
        # Worker thread: CPU tensors only; no device synchronise (it would wait for the main thread's kernels).
        t0 = time.perf_counter()
        cams = self._cameras(index, pts3d, conf, fov)
        t1 = time.perf_counter()
        result = None
        if job is not None:
            _hand_cameras(frame, cams.K, cams.T_wc, cams.pose_ok, "cpu", dtype)
            result = job(frame)
        return _Finished(
            index, pts3d, conf, cams.K, cams.T_wc, cams.depth, cams.pose_ok, result, t1 - t0,
            time.perf_counter() - t1, fov,
        )  # fmt: skip

    def _collect(self) -> FrameResult:
        """Wait for the worker's frame, apply its check to the memory (on this thread) and build its result."""
        t0 = time.perf_counter()
        future, frame = self._pending, self._pending_frame
        self._pending, self._pending_frame = None, None
        try:
            done: _Finished = future.result()
        except BaseException as err:
            self._failed = err
            raise
        self.timings["pipeline_wait"] = time.perf_counter() - t0
        self.timings["cameras"], self.timings["memory_observe"] = done.cameras_s, done.observe_s
        # here, before the next frame goes to the worker (step collects, then submits): its fit starts from these
        self._keep_cameras(done.K, done.T_wc)
        if frame is not None:
            _hand_cameras(frame, done.K, done.T_wc, done.pose_ok, frame.pts3d_world.device, frame.pts3d_world.dtype)
            self.policy.apply_observe(frame, done.observe)
        arrays = (done.pts3d[0].numpy(), done.conf[0].numpy(), done.depth[0].float().numpy())  # the worker's copies
        image = self._images.pop(done.index)
        return self._result(done.index, *arrays, done.K, done.T_wc, image, done.pose_ok, done.fov)

    def _check_usable(self) -> None:
        if self._failed is not None:
            raise RuntimeError(
                f"the pipeline's worker failed ({type(self._failed).__name__}: {self._failed}); call reset() to "
                "start a new stream"
            ) from self._failed

    @torch.no_grad()
    def step(self, image: np.ndarray | torch.Tensor) -> FrameResult | None:
        """Feed one frame; returns the previous frame's result (None on the first call).

        Pipelined: the result of the frame before the previous one (None on the first two calls).

        Args:
            image: (H, W, 3) uint8 in RGB order, a numpy array (any strides) or a torch tensor (any device). OpenCV
                capture and `imread` give BGR: pass `cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)`; the channel order
                cannot be checked here and BGR gives silently worse output. Grey, RGBA, 16-bit and float frames are
                refused (each has more than one right conversion; the error says how). Any size: it is
                centre-cropped to the model's aspect ratio and resized, the same size for every frame of a stream.
                The frame is copied: the caller may reuse its buffer as soon as `step` returns.

        Raises:
            ValueError: a frame that is not (H, W, 3) uint8, or whose size differs from the stream's first frame
                (call `reset()` to start a stream at the new size), naming the frame index; the stream is left as
                it was, so the next valid frame continues it.
            RuntimeError: the pipeline's worker failed (see the class docstring), or the shared model was moved to
                another device by another Reconstructor.
        """
        if self.pipeline:
            self._check_usable()
        index = self.state.next_index
        raw = as_rgb_frame(image, index)
        hw = tuple(raw.shape[:2])
        if self._input_hw is not None and hw != self._input_hw:
            raise FrameSizeError(
                index,
                hw,
                self._input_hw,
                f"frame {index}: size {hw[1]}x{hw[0]} differs from the stream's first frame "
                f"{self._input_hw[1]}x{self._input_hw[0]}; another size is another camera (a scope or capture-mode "
                "switch), whose K, field of view and memory this stream's do not fit: call reset() to start a new "
                "stream at the new size, or resize the frames to one size before step",
            )
        param = next(self.model.parameters(), None)
        if param is not None and not _same_device(param.device, self.device):
            raise RuntimeError(
                f"frame {index}: the model is on {param.device}, this Reconstructor runs on {self.device}: another "
                "Reconstructor over the same model moved it; Reconstructors sharing a model must use one device"
            )
        if self._input_hw is None:  # a stream's first frame: its size fixes the crop (and the given K's mapping)
            if self.intrinsics is not None:
                _check_intrinsics(self.intrinsics, hw)  # before anything changes: a refused frame leaves the stream
                src, dst = (hw[1], hw[0]), (self.size_hw[1], self.size_hw[0])
                self._K_given = crop_intrinsics(self.intrinsics, src, dst)
            _crop_warning(hw, self.size_hw, index)
        image = fit_image(raw, self.size_hw, index)
        self._input_hw = hw
        self._images[index] = image
        self.timings = {}
        valid = None  # what the memory is told of this frame's field of view (None: every pixel)
        if self._fov_est is not None:  # the mask as it stands with this frame, before any later frame grows it
            t_fov = time.perf_counter()
            # blank frames (no signal, a flash) leave the mask as it stood (FovParams.blank_spread_dn)
            mask = self._fov_masks[index] = self._fov_est.update(image).copy()
            if not mask.all():
                valid = torch.from_numpy(mask)[None].to(self.device)
            self.timings["fov"] = time.perf_counter() - t_fov
        t0 = self._clock()
        # the network's own copy (on a GPU the transfer is it): the memory keeps this tensor for its later checks,
        # and `image` itself goes out as FrameResult.image, which the caller may draw on
        img_u8 = torch.from_numpy(image)[None].to(self.device, copy=True)
        amp = (
            torch.autocast(device_type=self.device.type, dtype=self.amp_dtype)
            if self.amp_dtype is not None
            else contextlib.nullcontext()
        )
        with amp:
            out: StepOutput | None = self.model.stream_step(self.state, normalize_image(img_u8), img_u8, valid)
        self.timings["network"] = self._clock() - t0
        if not self.pipeline:
            return None if out is None else self._finish(out.index, out.pts3d, out.conf)
        result = self._collect() if self._pending is not None else None
        if out is not None:
            self._submit(out.index, out.pts3d, out.conf)
        return result

    @torch.no_grad()
    def flush(self) -> FrameResult | None:
        """Result of the last fed frame (from the last pair's target branch); None if fewer than 2 frames, or when
        it was already given and no frame came since.

        Pipelined, each call returns the oldest result not yet returned (the in-flight frame, then the last one)
        and None once none is left.

        flush does not end the stream: a live display may flush to show the newest frame and go on with `step`.
        The last frame's result is then provisional (its target-branch prediction; the flush leaves the stream as
        it was): the next `step` (pipelined: the one after) returns that frame again, final, from its own pair's
        reference branch, and every result from then on is the one a run without the flush gives. Pipelined, the
        flush applies the in-flight frame's memory check before the next network step, as a sequential loop does
        (see the class docstring for the policies and settings where that changes nothing). At the end of a stream
        the provisional result is the final one. Call `reset()` to start a new stream.
        """
        if self.pipeline:
            self._check_usable()
            if self._pending is not None:
                self.timings = {"network": 0.0}
                return self._collect()
        last = self.state.last_target
        if last is None or last["index"] == self._flushed_index:
            return None
        self.timings = {"network": 0.0}
        self._flushed_index = last["index"]
        return self._finish(last["index"], last["pts3d"], last["conf"], provisional=True)

    def stream(
        self, source: str | Path | FrameSource | Iterable[np.ndarray], max_frames: int | None = None
    ) -> Iterator[FrameResult]:
        """Reconstruct a video / image folder / live source (a path, URL or device index, or a `FrameSource` the
        caller opened, e.g. to read its fps first) or an iterable of frames from scratch, yielding each frame's
        result as soon as it is final (one frame behind the input, two with `pipeline=true`), so an arbitrarily long
        or live source runs in bounded memory. A source opened here is released when the stream ends or is closed.

        Raises:
            ValueError: `max_frames` is not None and not an integer >= 2 (a reconstruction needs a pair of frames).
        """
        check_max_frames(max_frames)
        self.reset()
        with contextlib.ExitStack() as opened:
            if isinstance(source, str | Path):
                source = opened.enter_context(open_frames(source))
            if isinstance(source, FrameSource):
                yield from self._stream(iter(source), source.count, max_frames, source)
            else:
                yield from self._stream(iter(source), len(source) if hasattr(source, "__len__") else None, max_frames)

    def _stream(
        self, frames: Iterator, total: int | None, max_frames: int | None, source: FrameSource | None = None
    ) -> Iterator[FrameResult]:
        if total is not None and max_frames is not None:
            total = min(total, max_frames)
        produced = 0
        if max_frames is not None:  # cut before the loop: a frame past max_frames is never read (nor counted read)
            frames = itertools.islice(frames, max_frames)
        seen = 0
        for i, image in enumerate(progress_bar(frames, desc="reconstruct", unit="frame", total=total)):
            seen = i + 1
            try:
                res = self.step(image)
            except FrameSizeError as err:
                if source is None:
                    raise
                # a file or folder: say so in its terms (which file, which frame), not step()'s reset() advice
                raise StreamInputError(source.size_error(i, err.hw, err.first_hw)) from err
            if res is not None:
                produced += 1
                yield res
        while (res := self.flush()) is not None:
            produced += 1
            yield res
        if not produced:
            name = source.source if source is not None else "the input frames"
            stride = getattr(source, "stride", 1)
            given = f" (stride={stride} kept {seen} of its {source.frames_read} frames)" if stride != 1 else ""
            raise StreamInputError(f"{name}: needs at least 2 frames to reconstruct{given}")

    def run(
        self, source: str | Path | FrameSource | Iterable[np.ndarray], max_frames: int | None = None
    ) -> list[FrameResult]:
        """Every frame's result of `stream(source)` as a list (holds them all in memory)."""
        return list(self.stream(source, max_frames))


@dataclass
class ReconstructConfig(ReconstructorOptions):
    """Command-line options of `python -m endo3r.reconstruct`."""

    input: str = "???"
    """Video file, folder of images, capture device index (0 = /dev/video0) or stream URL (rtsp://...)."""
    out: str = "outputs/reconstruct"
    """Output folder."""
    max_frames: int | None = None
    """Stop after this many frames (counted after stride; at least 2); null = every frame."""
    stride: int = 1
    """Keep every stride-th frame (5: 5 fps of a 25 fps video); trajectory timestamps are index * stride / fps."""
    view: str = "full"
    """full, or one view of stereo frames: top / bottom (stacked), left / right (side by side); intrinsics= its own."""
    conf_thresh: float = 1.5
    """Confidence threshold of the fused point cloud."""
    ply_voxel: float | None = None
    """Voxel size (model units, e.g. mm) of points.ply: one confidence-weighted mean point per voxel; null = every
    confident point (thinned uniformly beyond 2M). Choose several times the depth noise (see endo3r.export.writer)."""
    ply_min_views: int = 1
    """With ply_voxel: drop voxels seen in fewer frames (3 removes most one-frame outliers on long videos)."""
    ply_min_neighbors: int = 0
    """With ply_voxel: drop voxels with fewer occupied voxels among their 26 neighbours (isolated outliers); 0 = off."""
    fps: float | None = None
    """Frame rate of the input (before stride) for the trajectory timestamps and preview.mp4; null = the video's own
    (1 for an image folder)."""
    preview: bool = True
    """Write preview.mp4 (input | colour-mapped depth)."""
    images: bool = True
    """Write each input frame as images/{index:06d}.png at the model resolution (needed by `export`)."""
    export: list[str] = field(default_factory=list)
    """Formats to export the finished folder to (endo3r.export.scene): colmap, nerfstudio; [] = none."""


def _check_input_outside_out(input: str, out: str) -> None:
    """ValueError when the input is out= itself or lies where a run writes: in a hidden folder beside its files (a
    staging folder), or on an entry `classify_entry` calls the run's (images/000001.png, preview.mp4) or a folder
    the run writes into (images/, depth/): a rerun from a previous run's frames into the same folder would replace
    them as it reads. The user's own entries (`CARRY`, e.g. out=/frames/) are carried over by the swap: accepted."""
    if input.isdigit() or input.startswith(STREAM_PREFIXES):
        return
    src, dst = Path(input).resolve(), Path(out).resolve()
    if src != dst and dst not in src.parents:
        return
    parts = src.relative_to(dst).parts
    refuse = "is out= itself" if not parts else None
    rel = PurePosixPath()
    for depth, part in enumerate(parts):
        rel /= part
        kind = "dir" if depth < len(parts) - 1 or (dst / rel).is_dir() else "file"
        verdict = RUN if part.startswith(".") else classify_entry(rel, kind)
        if verdict == CARRY:
            return
        if verdict == RUN or depth == len(parts) - 1:  # a CONTAINER itself: the run writes into it
            refuse = f"lies in {rel.as_posix()}/ of out=" if depth < len(parts) - 1 else f"is {rel.as_posix()} of out="
            break
    raise ValueError(
        f"endo3r.reconstruct: input={input} {refuse} {out}, which this run rewrites: out= would overwrite the "
        "input frames; choose another out= (or copy the input elsewhere first)"
    )


def main(argv: list[str] | None = None, prog: str = "endo3r.reconstruct") -> dict:
    """CLI entry: key=value options (see `ReconstructConfig`); returns the folder's meta dict. `prog` is the command
    as its --help, option and checkpoint errors name it (`endo3r reconstruct` from the front end); its own checks
    name the module, a name the front end drops from their printed line (`endo3r.cli.error_line`).

    Ctrl-C or SIGTERM after the first frame finishes the folder with the frames so far (meta.json `interrupted`),
    then raises `Stopped` (a KeyboardInterrupt) whose message says where they are; `cli` exits 130 / 143 with it.
    A full disk (or a read-only one) at a frame keeps the frames before it, unfinished, beside out=
    (`ResultWriter.give_up`) and raises the OSError with where they are; `cli` exits 1 with it.
    """
    with stop.sigterm_as_ctrl_c():
        return _main(argv, prog)


def _main(argv: list[str] | None, prog: str) -> dict:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    cfg = parse_options(ReconstructConfig, list(argv or []), prog)
    if Path(cfg.out).exists() and not Path(cfg.out).is_dir():  # before the video runs, not at its first result
        raise ValueError(f"endo3r.reconstruct: out={cfg.out}: is a file, expected a folder (new or a previous run's)")
    check_not_cwd(cfg.out)  # now, not at the first result (the writer's staging refuses it too)
    _check_input_outside_out(cfg.input, cfg.out)  # before anything in out= is removed
    check_max_frames(cfg.max_frames)
    check_stride(cfg.stride)
    if cfg.view not in VIEWS:
        raise ValueError(f"endo3r.reconstruct: view={cfg.view!r}: expected one of {', '.join(VIEWS)}")
    if cfg.export:
        from endo3r.export.scene import check_formats

        # fail on a misspelt format or images=false now, not after the whole video has run
        check_formats(cfg.export, "endo3r.reconstruct: export")
        if not cfg.images:
            raise ValueError(f"endo3r.reconstruct: export={cfg.export} needs the frames: set images=true")
    if cfg.fps is not None and not cfg.fps > 0:
        raise ValueError(f"endo3r.reconstruct: fps={cfg.fps}: expected a positive frame rate (or null: the video's)")
    # the writer checks them too, but only once the model has loaded
    check_point_options(
        cfg.conf_thresh, cfg.ply_voxel, cfg.ply_min_views, cfg.ply_min_neighbors, prog="endo3r.reconstruct",
        names={"voxel": "ply_voxel", "min_views": "ply_min_views", "min_neighbors": "ply_min_neighbors"},
    )  # fmt: skip
    _fov_params(cfg.fov_params)
    # one open for the frames, the progress bar's count and the fps; before the model, so a missing file, an absent
    # camera or an unreadable video is reported without waiting for a checkpoint to load
    source = open_frames(cfg.input, view=cfg.view, stride=cfg.stride)
    try:
        error = source.open_error(cfg.max_frames)
        if error is not None:
            raise error
        loaded = load_network(cfg, prog)  # the checkpoint's one read
        rec = build_reconstructor(loaded.model, cfg)
    except BaseException:
        source.close()
        raise
    metric = loaded.metric  # meta.json's `units`: mm only when the file says so
    # the folder's frames are every stride-th of the source's: their own rate gives t = index * stride / fps
    fps = (cfg.fps if cfg.fps is not None else (source.fps or 1.0)) / cfg.stride
    writer: ResultWriter | None = None
    stop_signal: KeyboardInterrupt | None = None  # the Ctrl-C / SIGTERM that ended the stream early
    last = -1  # the index of the last frame written
    try:
        for r in rec.stream(source, max_frames=cfg.max_frames):
            if writer is None:  # at the first result (a run that fails leaves out= as it was: the writer stages)
                writer = ResultWriter(
                    cfg.out, conf_thresh=cfg.conf_thresh, fps=fps, preview=cfg.preview, images=cfg.images,
                    voxel=cfg.ply_voxel, min_views=cfg.ply_min_views, min_neighbors=cfg.ply_min_neighbors,
                    metric=metric,
                )  # fmt: skip
            writer.add(r)
            last = r.index
            stop.check()  # a SIGTERM whose exception a finalizer swallowed (see pipeline.stop)
    except KeyboardInterrupt as err:
        # Ctrl-C is how a live source (a capture card) is stopped: the frames so far still make a complete folder.
        if writer is None or writer.frames == 0:
            if writer is not None:
                writer.abort()
            raise
        stop_signal = err
        logger.warning("interrupted: finishing %s with the %d frames written so far", cfg.out, writer.frames)
    except BaseException as err:
        if writer is None:
            raise
        # a full disk at a frame keeps the frames written (unfinished, beside out=), else out= keeps the previous
        # run; give_up sets the cause of the error it restates (`from err` would make `err` its own cause)
        raise writer.give_up(err)  # noqa: B904
    finally:
        source.close()
        rec.close()
    # source frames (before stride) the container declared and the run decoded: a truncated file shows here
    counts = {"frames_read": source.frames_read, "frames_declared": source.frames_declared}
    extra = {**counts, "stride": cfg.stride, "view": cfg.view}
    try:
        meta = writer.close(interrupted=stop_signal is not None, extra=extra)
    except KeyboardInterrupt as err:  # a second Ctrl-C while the folder was finished: the writer kept the frames
        if writer.folder == writer.out:  # it came after the swap: the run is in place (trajectory.png not drawn)
            raise _stopped(err, f"{cfg.out}/ holds the finished reconstruction of {writer.frames} frames") from err
        kept = writer.kept or "its staging folder beside it"
        what = f"interrupted while finishing {cfg.out}: its {writer.frames} frames are kept in {kept}"
        raise _stopped(err, f"{what}; {cfg.out} is as it was") from err
    outputs = ", ".join(output_names(meta))
    try:
        try:
            from endo3r.data.stereomis import read_tum
            from endo3r.export.plot import axis_units, plot_trajectory

            plot_trajectory(
                read_tum(Path(cfg.out) / "trajectory.txt", 1.0)[1], Path(cfg.out) / "trajectory.png",
                units=axis_units(meta["units"]),
            )  # fmt: skip
            outputs += ", trajectory.png"
        except ImportError as err:  # the figure is optional (matplotlib: the viz extra)
            logger.info("%s; no trajectory.png", err)
    except KeyboardInterrupt as err:  # the folder is finished and in place (meta.json does not name the figure)
        (Path(cfg.out) / "trajectory.png.tmp").unlink(missing_ok=True)
        what = f"{cfg.out}/ holds the finished reconstruction of {meta['frames']} frames ({outputs}), without it"
        raise _stopped(err, f"interrupted while drawing trajectory.png: {what}") from err
    print(f"reconstruction of {meta['frames']} frames in {cfg.out}/: {outputs}")
    if cfg.export:
        from endo3r.export.scene import export_scene, mask_notes

        try:
            written = export_scene(cfg.out, cfg.export)
        except KeyboardInterrupt as err:
            what = f"{cfg.out}/ holds the finished reconstruction; export it with `{next_command('export', cfg.out)}`"
            raise _stopped(err, f"interrupted while exporting: {what}") from err
        for fmt, path in written.items():
            print(f"exported {fmt}: {path}")
        for line in mask_notes(cfg.out, written):
            print(line)
        meta = {**meta, "exported": {fmt: str(path) for fmt, path in written.items()}}
    elif stop_signal is None:
        print(
            f"next: look at it in 3D with `{next_command('view', cfg.out)}`, or export it with "
            f"`{next_command('export', cfg.out)}`"
        )
    if stop_signal is not None:  # the folder is written: now the status a stopped command has (make stops here)
        what = f'the {meta["frames"]} frames so far are in {cfg.out}/ (meta.json "interrupted": true)'
        raise _stopped(stop_signal, f"interrupted after frame {last}: {what}") from stop_signal
    return meta


def _stopped(err: KeyboardInterrupt, what: str) -> Stopped:
    """The `Stopped` of reconstruct's Ctrl-C / SIGTERM `err`, whose last line says `what` was kept and where."""
    how = "SIGTERM" if isinstance(err, stop.Terminated) else "Ctrl-C"
    return Stopped(f"endo3r.reconstruct: {how}: {what}", sigterm=isinstance(err, stop.Terminated))


def cli(argv: list[str] | None = None) -> int:
    """`python -m endo3r.reconstruct` (`make reconstruct`): `main`, with input errors printed as one line (exit
    status 2), as `endo3r reconstruct` and `make eval` print them."""
    return run_cli(main, "endo3r.reconstruct", argv)


if __name__ == "__main__":
    sys.exit(cli())
