"""Stage `video_depth`: relative-depth pseudo-labels for every frame (the L_dep supervision, Endo3R paper §2.3).

Backends: `depth_anything_v2` (transformers; a local model directory, hashed into the cache key), per-frame
predictions aligned across overlapping windows by least-squares scale and shift so they do not flicker;
`video_depth_anything` (its checkpoint by path, when its package is installed); `stereo` (the stereo depth of the
sequence as the label); `none` (no pseudo-label: the dataset gets no depth-loss supervision).

The paper takes its L_dep labels from Video Depth Anything (§2.3, "off-the-shelf video depth model"). It is not the
default because it has no PyPI package and its requirements pin an old stack (torch 2.1.1, numpy 1.24, xformers);
Depth Anything V2 through transformers, window-aligned, stands in. To follow the paper, clone
github.com/DepthAnything/Video-Depth-Anything onto PYTHONPATH and set, in configs/stages/video_depth.yaml,
`backend: video_depth_anything` and `video_depth_anything.weights:` a relative checkpoint
(`video_depth_anything_{vits,vitb,vitl}.pth`; the metric ones are refused). That layer sits below the dataset yamls,
so the GT datasets keep their `backend: none` and training composes the same keys; the command-line form
`stages.video_depth.params.backend=video_depth_anything stages.video_depth.params.video_depth_anything.weights=<pth>`
overrides every dataset of the mix (SCARED's `none` included) and training needs it in `data.prepare_overrides`.

Every backend gives affine-invariant *inverse* depth (larger = nearer); the loss aligns it by scale and shift.
Every backend's `valid` is also restricted to rectify's `valid_area` (the field of view: a network predicts
something in the black surround of a scope's image circle too, and it must not be a label), and the median below
is over those masked values.
Output per unit: `video_depth.h5` with `depth_pseudo` (T,H,W) float16 and `valid` (T,H,W) bool; nothing for `none`.
`depth_pseudo` is divided by the exact median of its valid values over the whole sequence (so float16 never
saturates): the median of the stored labels is 1 up to float16 rounding.

Bounded memory at any video length: frames are read `runtime.batch_size` at a time and the backends stream
(`stream`), holding only the frames their temporal alignment needs. The median is exact (`StreamingMedian`, two
passes); the labels are replayed for its second pass and for the write: the stereo label is recomputed from the
upstream file (cheap), a network's output is kept in a temporary float32 file beside the output (never rerun).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from endo3r.backends.h5io import FramesH5, FramesH5Writer
from endo3r.backends.video_depth import (
    DepthAnythingV2,
    PseudoDepth,
    StreamingMedian,
    VideoDepthAnything,
    make_video_depth_backend,
)
from pipeline import StageSpec, UnitContext
from pipeline.progress import stderr_is_tty
from stages._io import frame_bar, upstream_h5, weights_path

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
    """Frames per forward pass, and frames read from the upstream files at a time."""


def hashed_files(params: Params) -> list[Path]:
    if params.backend == "depth_anything_v2":
        model = params.depth_anything_v2.model
        what = "Depth Anything V2 model directory"
        folder = weights_path("video_depth", "depth_anything_v2.model", model, what, DepthAnythingV2.SOURCE, True)
        return sorted(p for p in folder.iterdir() if p.is_file() and not p.name.startswith("."))
    if params.backend == "video_depth_anything":
        w = params.video_depth_anything.weights
        what = "Video Depth Anything checkpoint"
        return [weights_path("video_depth", "video_depth_anything.weights", w, what, VideoDepthAnything.SOURCE)]
    return []


def _chunks(n: int, size: int) -> list[slice]:
    return [slice(i, min(i + size, n)) for i in range(0, n, size)]


def valid_area(ctx: UnitContext) -> np.ndarray | None:
    """rectify's (H, W) field-of-view mask, or None when every pixel is inside (or an old file lacks it)."""
    rect = upstream_h5(ctx.inputs["rectify"], "rectify")
    if "valid_area" not in rect:
        return None
    area = np.asarray(rect.read("valid_area", 0), bool)
    return None if area.all() else area


def _masked(lab: PseudoDepth, area: np.ndarray | None) -> PseudoDepth:
    """A label chunk with pixels outside `area` invalid (their value 0, as the PseudoDepth contract says)."""
    if area is None:
        return lab
    if lab.valid.shape[1:] != area.shape:
        raise ValueError(f"video_depth: labels are {lab.valid.shape[1:]}, rectify valid_area is {area.shape}")
    valid = lab.valid & area
    return PseudoDepth(np.where(valid, lab.inv_depth, np.float32(0)), valid)


def _stereo_labels(sd: FramesH5, size: int, area: np.ndarray | None) -> Callable[[], Iterator[PseudoDepth]]:
    """Replayable stereo labels: 1 / depth is cheap enough to recompute from the upstream file on every pass."""
    label = make_video_depth_backend("stereo")

    def replay() -> Iterator[PseudoDepth]:
        for sl in _chunks(sd.length("depth_stereo"), size):
            yield _masked(label(sd.read("depth_stereo", sl), sd.read("valid", sl)), area)

    return replay


def _inner_progress(ctx: UnitContext) -> bool:
    """Whether a network backend may draw its own bar: it nests inside the stage's label bar, which is fine on a
    terminal, but into a log (stderr not a tty) its lines would only repeat the count of the stage's bar, which
    counts the same frames."""
    return ctx.progress and stderr_is_tty()


def _frames_bar(labels: Iterator[PseudoDepth], n: int, desc: str, ctx: UnitContext) -> Iterator[PseudoDepth]:
    """`labels` (chunks of frames) with a bar over the `n` frames they hold, so every pass shows `k/n`."""
    with frame_bar(total=n, desc=desc, progress=ctx.progress) as bar:
        for lab in labels:
            yield lab
            bar.update(len(lab.valid))


def _network(ctx: UnitContext):
    p, rt = ctx.params, ctx.runtime
    if p.backend == "depth_anything_v2":
        q = p.depth_anything_v2
        return make_video_depth_backend(
            "depth_anything_v2",
            model=q.model,
            input_size=q.input_size,
            align_window=q.align_window,
            device=rt.device,
            batch_size=rt.batch_size,
            progress=_inner_progress(ctx),
        )
    q = p.video_depth_anything
    return make_video_depth_backend(
        "video_depth_anything",
        weights=q.weights,
        encoder=q.encoder,
        input_size=q.input_size,
        device=rt.device,
        progress=_inner_progress(ctx),
    )


def _network_labels(
    ctx: UnitContext, tmp: Path, size: int, median: StreamingMedian, area: np.ndarray | None
) -> tuple[Callable[[], Iterator[PseudoDepth]], FramesH5, int | None]:
    """Run the network once over the video (the median's first pass on the way) into a float32 temporary file
    (NaN = invalid, so one array holds label and mask); returns a replay of it, the open file and how often the
    backend's frame-to-frame alignment restarted at a view change (None: the backend has no such alignment)."""
    rect = upstream_h5(ctx.inputs["rectify"], "rectify")
    n = rect.length("left")
    net = _network(ctx)
    frames = (rect.read("left", sl) for sl in _chunks(n, size))
    # Depth Anything V2's window alignment is ours and leaves the surround out of its fit; Video Depth Anything's is
    # the package's own computation, kept as published (its labels are masked afterwards, as every backend's).
    labels = net.stream(frames, area) if ctx.params.backend == "depth_anything_v2" else net.stream(frames, fps=30.0)
    # lzf: fast enough not to slow the network down; float32 so the final division sees the network's own values.
    with FramesH5Writer(tmp, float_dtype="float32", compression="lzf") as w:
        for lab in _frames_bar(labels, n, f"video_depth {ctx.unit}", ctx):
            lab = _masked(lab, area)  # before the temporary: its NaNs then already are the masked invalid pixels
            w.append("inv", np.where(lab.valid, lab.inv_depth, np.nan).astype(np.float32))
            median.add(lab.inv_depth[lab.valid])
    store = FramesH5(tmp)
    if store.length("inv") != n:
        raise RuntimeError(f"video_depth {ctx.unit}: the backend labelled {store.length('inv')} of {n} frames")

    def replay() -> Iterator[PseudoDepth]:
        for sl in _chunks(n, size):
            x = store.read("inv", sl)
            valid = ~np.isnan(x)
            yield PseudoDepth(np.where(valid, x, np.float32(0)), valid)

    return replay, store, getattr(net, "align_restarts", None)


def check_params(p: Params) -> None:
    """Refuse, naming the key, a backend this stage does not have (when the dataset is planned)."""
    if p.backend not in BACKENDS:
        raise ValueError(f"stages.video_depth.params.backend must be one of {BACKENDS}, got {p.backend!r}")


def run_unit(ctx: UnitContext) -> dict:
    p, rt = ctx.params, ctx.runtime
    check_params(p)
    if p.backend == "none":
        return {"backend": "none", "n_frames": 0}
    size = max(1, int(rt.batch_size))
    median = StreamingMedian()
    tmp = ctx.out_dir / f".{NAME}.float32.h5"
    store = restarts = None
    area = valid_area(ctx)
    try:
        if p.backend == "stereo":
            if "stereo_depth" not in ctx.inputs:
                raise ValueError(
                    f"{ctx.dataset}: video_depth backend 'stereo' needs the stereo_depth stage in its list"
                )
            sd = upstream_h5(ctx.inputs["stereo_depth"], "stereo_depth")
            n = sd.length("depth_stereo")
            replay = _stereo_labels(sd, size, area)
            for lab in _frames_bar(replay(), n, f"video_depth {ctx.unit} median 1/2", ctx):
                median.add(lab.inv_depth[lab.valid])
        else:
            replay, store, restarts = _network_labels(ctx, tmp, size, median, area)
            n = store.length("inv")
        # Why this way: an exact median (radix selection, StreamingMedian) keeps the stored labels bit-identical to
        # normalising the whole sequence at once (so streaming did not need a version bump); a pixel subsample or a
        # histogram would be approximate and change them. It needs a second look at the values: the stereo label is
        # recomputed, a network's output is replayed from the float32 temporary (4 B/px on disk, deleted below)
        # because running the network twice would double the stage's cost.
        median.end_first_pass()
        for lab in _frames_bar(replay(), n, f"video_depth {ctx.unit} median 2/2", ctx):
            median.add(lab.inv_depth[lab.valid])
        med = median.value()
        med = 1.0 if med is None else med
        n_frames = valid_px = total_px = 0
        with FramesH5Writer(ctx.out_dir / f"{NAME}.h5") as out:
            for lab in _frames_bar(replay(), n, f"video_depth {ctx.unit} write", ctx):
                # Affine-invariant inverse depth has an arbitrary scale; a median of 1 keeps float16 in range.
                out.append("depth_pseudo", lab.inv_depth / max(med, 1e-12))
                out.append("valid", lab.valid)
                n_frames += len(lab.valid)
                valid_px, total_px = valid_px + int(lab.valid.sum()), total_px + lab.valid.size
            out.attrs.update({"kind": "inverse_depth", "backend": p.backend})
    finally:
        if store is not None:
            store.close()
        tmp.unlink(missing_ok=True)  # the unit's files are what is left in out_dir
    info = {"backend": p.backend, "n_frames": n_frames, "valid_fraction": round(valid_px / max(total_px, 1), 4)}
    if restarts is not None:
        info["align_restarts"] = int(restarts)
    return info


SPEC = StageSpec(
    name=NAME,
    # 2: `valid` (and so the median the labels are divided by) leaves out pixels outside rectify's valid_area (the
    # field of view), for every backend; depth_anything_v2's frame-to-frame alignment leaves them out too.
    # 3: depth_anything_v2's alignment restarts at a view change (fit scale <= 0 or correlation < 0.5) instead of
    # inverting / flattening every later frame; clips without such a fit are unchanged. Info: `align_restarts`.
    version=3,
    inputs=("rectify",),
    optional_inputs=("stereo_depth",),
    Params=Params,
    Runtime=Runtime,
    run_unit=run_unit,
    hashed_files=hashed_files,
    check_params=check_params,
    code=("endo3r.backends.video_depth", "endo3r.backends.h5io", "stages._io"),
)
