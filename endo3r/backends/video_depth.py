"""Relative-depth pseudo-labels of a sequence, streamed chunk by chunk (the target of the depth loss L_dep).

What the label is: every backend returns **affine-invariant inverse depth** ("disparity" in the Depth Anything
sense): larger = nearer, defined up to one scale and shift per sequence (the loss fits a per-image scale and
shift anyway). Per-frame models (Depth Anything V2) give each frame its own unknown scale and shift, which makes
labels flicker; `align_windows` removes that by fitting, for every frame, the least-squares scale and shift that
best matches the already-aligned frames of a sliding window before it, so the whole sequence shares frame 0's
scale and shift (at a view change, where no positive, well-correlated fit exists, the chain restarts instead of
inverting or flattening every later frame). Backends:

- `depth_anything_v2`: transformers `AutoModelForDepthEstimation` from a local directory (or a hub id when
  online); output resized to the frame size; relative inverse depth.
- `video_depth_anything`: the Video Depth Anything network (github.com/DepthAnything/Video-Depth-Anything, not on
  PyPI) with its checkpoint by path, run over its own overlapping 32-frame windows (`stream_video_windows`);
  relative inverse depth.
- `stereo`: 1 / stereo depth (mm^-1) on valid pixels (metric inverse depth is a special case of the label).
- `none`: no label.

Long videos (10^4-10^5 frames) never sit in memory: every learned backend has `stream(chunks)`, which takes an
iterable of (n, H, W, 3) frame chunks and yields `PseudoDepth` chunks in order while holding only the few frames
its temporal alignment needs. `StreamingMedian` gives the exact sequence median of the labels in two passes of
bounded memory (the stage normalises by it).
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from endo3r.backends import WeightsNotFoundError, require_weights_file
from pipeline.progress import progress_bar

log = logging.getLogger(__name__)

__all__ = [
    "PseudoDepth",
    "fit_scale_shift",
    "ALIGN_MIN_CORR",
    "WindowAligner",
    "align_windows",
    "StreamingMedian",
    "DepthAnythingV2",
    "VDA_INFER_LEN",
    "VDA_OVERLAP",
    "VDA_KEYFRAMES",
    "VDA_INTERP_LEN",
    "vda_net_size",
    "stream_video_windows",
    "VideoDepthAnything",
    "StereoPseudoDepth",
    "make_video_depth_backend",
]


@dataclass
class PseudoDepth:
    """Pseudo-labels of a sequence or of a chunk of consecutive frames."""

    inv_depth: np.ndarray
    """(T, H, W) float32 affine-invariant inverse depth (larger = nearer), 0 where invalid."""
    valid: np.ndarray
    """(T, H, W) bool, pixels carrying a label."""


def _concat(chunks: Iterable[PseudoDepth]) -> PseudoDepth:
    parts = list(chunks)
    if not parts:
        raise ValueError("video_depth: no frames given")
    return PseudoDepth(np.concatenate([p.inv_depth for p in parts]), np.concatenate([p.valid for p in parts]))


def _chunks_of(frames: np.ndarray, size: int) -> Iterator[np.ndarray]:
    frames = np.asarray(frames)
    for i in range(0, len(frames), max(1, size)):
        yield frames[i : i + size]


def _check_frames(frames: np.ndarray) -> np.ndarray:
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise ValueError(f"video_depth: frames must be (T, H, W, 3) uint8 RGB, got {frames.dtype} {frames.shape}")
    return frames


def _fit_stats(
    pred: np.ndarray, target: np.ndarray, mask: np.ndarray | None = None
) -> tuple[float, float, float | None]:
    """`fit_scale_shift` plus the Pearson correlation r of the fitted samples (None where the fit is degenerate,
    i.e. where (1, 0) is returned; 0 when the target is constant: no scale can carry the prediction onto it)."""
    m = np.isfinite(pred) & np.isfinite(target)
    if mask is not None:
        m &= mask
    x = pred[m].astype(np.float64)
    y = target[m].astype(np.float64)
    if x.size < 2:
        return 1.0, 0.0, None
    xm, ym = x.mean(), y.mean()
    var = np.mean((x - xm) ** 2)
    if var < 1e-12 * max(1.0, xm * xm):
        return 1.0, 0.0, None
    cov = np.mean((x - xm) * (y - ym))
    s = float(cov / var)
    var_y = np.mean((y - ym) ** 2)
    r = float(cov / np.sqrt(var * var_y)) if var_y > 1e-12 * max(1.0, ym * ym) else 0.0
    return s, float(ym - s * xm), r


def fit_scale_shift(pred: np.ndarray, target: np.ndarray, mask: np.ndarray | None = None) -> tuple[float, float]:
    """Least-squares s, t minimising sum over mask of (s * pred + t - target)^2.

    Args:
        pred: (...) array.
        target: (...) array of the same shape.
        mask: (...) bool; default all finite pixels.

    Returns:
        (scale, shift); (1, 0) when fewer than 2 distinct samples are available.
    """
    s, t, _ = _fit_stats(pred, target, mask)
    return s, t


# Below this correlation between a frame and the aligned frames of its window, the frame does not continue the chain
# (a cut, the scope pulled out and re-inserted, smoke, a flash) and the chain restarts at it. Why a correlation: the
# least-squares scale is r * spread(target) / spread(pred) (regression dilution), so accepting a fit of correlation
# r multiplies the frame's contrast by r, every later frame inherits it, and r <= 0 (s <= 0) flattens or inverts
# near and far for the rest of the video. Why 0.5: consecutive frames of one view correlate far above it (the
# window's frames are a few frames apart), while at 0.5 one accepted fit would already halve the labels' contrast;
# a restart costs only the frame-to-frame consistency across the cut, which the view change has broken anyway.
ALIGN_MIN_CORR = 0.5


class WindowAligner:
    """`align_windows` one frame at a time: keeps only the last `window - 1` aligned frames and their masks.

    Example:
        aligner = WindowAligner(4)
        aligned = [aligner.push(p, v) for p, v in zip(preds, valid)]  # == align_windows(preds, valid, 4)
    """

    def __init__(self, window: int = 4, min_corr: float = ALIGN_MIN_CORR):
        """
        Args:
            window: frames per window (>= 2); window - 1 previous frames are matched.
            min_corr: restart the chain at a frame whose fit onto its window correlates below this (in [0, 1); a
                fit with scale <= 0 always restarts). See `ALIGN_MIN_CORR`.
        """
        if window < 2:
            raise ValueError(f"align_windows: window must be >= 2, got {window}")
        if not 0.0 <= min_corr < 1.0:
            raise ValueError(f"align_windows: min_corr must be in [0, 1), got {min_corr}")
        self.window = int(window)
        self.min_corr = float(min_corr)
        self._ref: deque[tuple[np.ndarray, np.ndarray]] = deque(maxlen=self.window - 1)
        self.frames = 0
        """Frames pushed so far."""
        self.restarts = 0
        """Frames at which the chain restarted (see `push`)."""

    def push(self, pred: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
        """Align the next frame.

        The frame's least-squares scale and shift onto the aligned frames of its window is applied, unless the fit
        has scale <= 0 or correlation below `min_corr`: then the chain restarts at this frame (the window is
        cleared) and the frame is only rescaled by a positive factor, the ratio of the window's median to its own
        (over valid pixels), so it keeps its own ranking of near and far and the sequence keeps one value range. A
        scale without a shift keeps positive predictions positive (a shift could push part of the frame to <= 0,
        which the labels treat as invalid); where either median is not positive the frame is kept as it is, like
        the first frame.

        Args:
            pred: (H, W) prediction of the next frame.
            valid: (H, W) bool; default all finite.

        Returns:
            (H, W) float32 aligned prediction (the first frame pushed is the anchor and comes back unchanged).
        """
        pred = np.asarray(pred, dtype=np.float32)
        if pred.ndim != 2:
            raise ValueError(f"WindowAligner.push: pred must be (H, W), got {pred.shape}")
        v = np.isfinite(pred) if valid is None else (np.asarray(valid, bool) & np.isfinite(pred))
        if not self._ref:
            out = pred.copy()
        else:
            ref = np.stack([a for a, _ in self._ref])
            ref_valid = np.stack([b for _, b in self._ref])
            s, b, r = _fit_stats(np.broadcast_to(pred, ref.shape), ref, ref_valid & v[None])
            if r is not None and (s <= 0 or r < self.min_corr):
                out = self._restart(pred, v, ref[ref_valid & np.isfinite(ref)])
                log.debug("WindowAligner: chain restarted at frame %d (fit scale %.3g, correlation %.3f)",
                          self.frames, s, r)  # fmt: skip
            else:
                out = s * pred + b
        self._ref.append((out, v))
        self.frames += 1
        return out

    def _restart(self, pred: np.ndarray, valid: np.ndarray, ref_values: np.ndarray) -> np.ndarray:
        self._ref.clear()
        self.restarts += 1
        own = pred[valid]
        med_ref = float(np.median(ref_values)) if ref_values.size else 0.0
        med_own = float(np.median(own)) if own.size else 0.0
        if med_ref > 0 and med_own > 0:
            return (pred * np.float32(med_ref / med_own)).astype(np.float32)
        return pred.copy()


def align_windows(preds: np.ndarray, valid: np.ndarray | None = None, window: int = 4) -> np.ndarray:
    """Remove per-frame scale/shift flicker: align each frame to the aligned frames of the window before it.

    Frame 0 is the anchor. Frame t gets the single least-squares (s_t, b_t) that maps it onto the already-aligned
    frames t-window+1 .. t-1 (pixel-wise, where both are valid); overlapping windows make the chain robust to one
    bad frame. Exact when the scene's inverse depth is static; with motion it follows the slow change. At a view
    change (a fit with scale <= 0 or correlation below `ALIGN_MIN_CORR`) the chain restarts, see
    `WindowAligner.push`. The same computation frame by frame is `WindowAligner`.

    Args:
        preds: (T, H, W) per-frame predictions, each an unknown affine map of the true inverse depth.
        valid: (T, H, W) bool; default all finite.
        window: frames per window (>= 2); window - 1 previous frames are matched.

    Returns:
        (T, H, W) float32 aligned predictions (invalid pixels keep their scaled value; mask them with `valid`).
    """
    preds = np.asarray(preds, dtype=np.float32)
    if preds.ndim != 3:
        raise ValueError(f"align_windows: preds must be (T, H, W), got {preds.shape}")
    aligner = WindowAligner(window)
    out = np.empty_like(preds)
    for t in range(len(preds)):
        out[t] = aligner.push(preds[t], None if valid is None else valid[t])
    return out


def _sortable_keys(values: np.ndarray) -> np.ndarray:
    """uint32 keys whose unsigned order is the float32 order of `values` (negative floats: all bits flipped,
    others: the sign bit set), so an exact order statistic is a radix search on the keys."""
    bits = np.ascontiguousarray(values, dtype=np.float32).reshape(-1).view(np.uint32)
    return np.where(bits & np.uint32(0x80000000), ~bits, bits | np.uint32(0x80000000))


def _key_to_float(key: int) -> np.float32:
    bits = key & 0x7FFFFFFF if key & 0x80000000 else ~key & 0xFFFFFFFF
    return np.array([bits], np.uint32).view(np.float32)[0]


class StreamingMedian:
    """Exact median (the value `np.median` gives) of float32 values fed in two identical passes, in O(1) memory.

    Radix selection on the float32 bit patterns: pass 1 histograms the high 16 bits of every key, which locates the
    bin of each middle order statistic; pass 2 histograms the low 16 bits of the values inside those (at most two)
    bins, which pins each one down exactly. Memory: three 65536-bin histograms, whatever the number of values.

    Example:
        med = StreamingMedian()
        for chunk in chunks(): med.add(chunk)
        med.end_first_pass()
        for chunk in chunks(): med.add(chunk)
        value = med.value()  # None when no values were given
    """

    _BINS = 1 << 16

    def __init__(self):
        self._hi = np.zeros(self._BINS, np.int64)
        self._lo: dict[int, np.ndarray] = {}
        self._targets: list[tuple[int, int]] = []  # (high bin, rank inside it) of each middle order statistic
        self._second = False
        self.count = 0
        """Values seen in the first pass."""
        self._count2 = 0

    def add(self, values: np.ndarray) -> None:
        """Feed finite values (any shape) of the current pass."""
        keys = _sortable_keys(values)
        if not self._second:
            self._hi += np.bincount(keys >> 16, minlength=self._BINS)
            self.count += keys.size
            return
        self._count2 += keys.size
        hi = keys >> 16
        for b in self._lo:
            self._lo[b] += np.bincount(keys[hi == b] & 0xFFFF, minlength=self._BINS)

    def end_first_pass(self) -> None:
        """Locate the bins of the middle order statistics; the next `add` calls are the second pass."""
        if self._second:
            raise RuntimeError("StreamingMedian.end_first_pass called twice")
        self._second = True
        n = self.count
        ranks = [] if n == 0 else ([n // 2] if n % 2 else [n // 2 - 1, n // 2])
        cum = np.cumsum(self._hi)
        for r in ranks:
            b = int(np.searchsorted(cum, r, side="right"))
            self._targets.append((b, r - (int(cum[b - 1]) if b else 0)))
            self._lo.setdefault(b, np.zeros(self._BINS, np.int64))

    def value(self) -> float | None:
        """The exact median (float32 arithmetic like `np.median` on float32), or None when no values were given."""
        if not self._second:
            raise RuntimeError("StreamingMedian.value: call end_first_pass and feed the second pass first")
        if self._count2 != self.count:
            raise ValueError(f"StreamingMedian: the passes saw {self.count} and {self._count2} values; they must match")
        if not self._targets:
            return None
        picked = []
        for b, r in self._targets:
            lo = int(np.searchsorted(np.cumsum(self._lo[b]), r, side="right"))
            picked.append(_key_to_float((b << 16) | lo))
        if len(picked) == 1:
            return float(picked[0])
        # np.median averages the two middle float32 values in float32: (a + b) / 2 rounded twice.
        return float(np.float32(np.float32(picked[0] + picked[1]) / np.float32(2)))


def _check_loading_info(info: dict, src: str) -> None:
    """Raise `WeightsNotFoundError` when transformers' loading info lists missing or wrong-shaped tensors.

    Args:
        info: `from_pretrained(..., output_loading_info=True)`'s dict (missing_keys: names, mismatched_keys:
            (name, checkpoint shape, model shape) tuples).
        src: the model folder or hub id, for the message.
    """
    missing = sorted(info.get("missing_keys") or ())
    mismatched = sorted(info.get("mismatched_keys") or (), key=lambda k: k[0])
    if missing:
        raise WeightsNotFoundError(
            f"Depth Anything V2 model '{src}': {len(missing)} tensor(s) of the network are missing from its weights "
            f"(first: {missing[0]}); the folder is incomplete or belongs to another architecture. Download it again "
            f"({DepthAnythingV2.SOURCE})"
        )
    if mismatched:
        name, got, want = mismatched[0]
        raise WeightsNotFoundError(
            f"Depth Anything V2 model '{src}': {len(mismatched)} tensor(s) have the wrong shape for its config.json "
            f"(first: {name}, weights {tuple(got)} vs network {tuple(want)}); weights and config.json do not belong "
            f"together. Download the folder again ({DepthAnythingV2.SOURCE})"
        )
    if info.get("unexpected_keys"):
        log.debug("Depth Anything V2 model '%s': %d unused tensors in its weights", src, len(info["unexpected_keys"]))


class DepthAnythingV2:
    """Depth Anything V2 (transformers) per-frame relative inverse depth, then `align_windows` (incrementally)."""

    name = "depth_anything_v2"
    SOURCE = (
        "a transformers model directory such as depth-anything/Depth-Anything-V2-Small-hf "
        "(huggingface-cli download ... --local-dir DIR on a machine with internet)"
    )
    MEAN = np.array([0.485, 0.456, 0.406], np.float32)
    STD = np.array([0.229, 0.224, 0.225], np.float32)

    def __init__(
        self,
        model: str,
        input_size: int = 518,
        device: str = "cpu",
        batch_size: int = 4,
        align_window: int = 4,
        online: bool = False,
        progress: bool = True,
    ):
        """Load the model.

        Args:
            model: local model directory, or a hub id (only when `online`).
            input_size: short side of the network input (rounded to a multiple of 14, as the model needs).
            device: torch device.
            batch_size: frames per forward pass.
            align_window: `align_windows` window (0 or 1 disables the alignment).
            online: allow `model` to be a hub id downloaded by transformers.
            progress: show a progress bar over the batches of a long input.
        """
        import torch
        from transformers import AutoConfig, AutoModelForDepthEstimation

        looks_local = Path(model).expanduser().exists() or not online or model.startswith((".", "/", "~"))
        if looks_local:
            path = require_weights_file(model, "Depth Anything V2 model directory", self.SOURCE, directory=True)
            if not (path / "config.json").is_file():
                raise WeightsNotFoundError(
                    f"Depth Anything V2 model directory '{path}' has no config.json; "
                    f"it must be a save_pretrained folder ({self.SOURCE})"
                )
            src = str(path)
        else:
            src = model
        config = AutoConfig.from_pretrained(src, local_files_only=looks_local)
        kind = getattr(config, "depth_estimation_type", "relative")
        if kind != "relative":
            # A metric model outputs depth in metres (larger = farther); stored as inverse depth it would rank every
            # pixel backwards, and nothing downstream could tell.
            raise ValueError(
                f"Depth Anything V2 model '{src}' is a {kind} depth model (config.json depth_estimation_type = "
                f"{kind!r}); video_depth.depth_anything_v2.model needs the relative one, e.g. "
                "depth-anything/Depth-Anything-V2-Small-hf (not the Metric-*-hf models)"
            )
        # ignore_mismatched_sizes: let transformers report wrong-shaped tensors (some versions only warn about them,
        # others raise a generic error) so that one check below names them; left as they are, they and missing
        # tensors would be randomly initialised layers producing plausible-looking garbage labels.
        model, info = AutoModelForDepthEstimation.from_pretrained(
            src, config=config, local_files_only=looks_local, output_loading_info=True, ignore_mismatched_sizes=True
        )
        _check_loading_info(info, src)
        self.model = model.to(device).eval()
        self.weights_path = Path(src) if looks_local else None
        self.patch = int(getattr(self.model.config, "patch_size", 14))
        self.input_size = int(input_size)
        self.device = torch.device(device)
        self.batch_size = max(1, int(batch_size))
        self.align_window = int(align_window)
        self.progress = bool(progress)
        self.align_restarts = 0
        """Alignment chain restarts (view changes) in the video `stream` is labelling or labelled last."""

    def _net_size(self, h: int, w: int) -> tuple[int, int]:
        s = self.input_size / min(h, w)
        p = self.patch
        return max(p, int(round(h * s / p)) * p), max(p, int(round(w * s / p)) * p)

    def predict_frames(self, frames: np.ndarray) -> np.ndarray:
        """Raw per-frame predictions (T, H, W) float32 at the frames' size (unaligned), `batch_size` per pass."""
        import torch
        import torch.nn.functional as F

        frames = _check_frames(frames)
        T, h, w = frames.shape[:3]
        nh, nw = self._net_size(h, w)
        out = np.empty((T, h, w), np.float32)
        with torch.inference_mode():
            for i in progress_bar(
                range(0, T, self.batch_size), desc="depth_anything_v2", leave=False, disable=not self.progress or T < 8
            ):
                batch = [
                    cv2.resize(f, (nw, nh), interpolation=cv2.INTER_CUBIC) for f in frames[i : i + self.batch_size]
                ]
                x = (np.stack(batch).astype(np.float32) / 255.0 - self.MEAN) / self.STD
                x = torch.from_numpy(x).permute(0, 3, 1, 2).to(self.device)
                d = self.model(pixel_values=x).predicted_depth  # (B, nh, nw) relative inverse depth
                d = F.interpolate(d[:, None].float(), size=(h, w), mode="bilinear", align_corners=False)[:, 0]
                out[i : i + len(batch)] = d.cpu().numpy()
        return out

    def stream(self, chunks: Iterable[np.ndarray], area: np.ndarray | None = None) -> Iterator[PseudoDepth]:
        """Aligned labels of a video given as consecutive (n, H, W, 3) uint8 chunks, one `PseudoDepth` per chunk.

        Holds one chunk and the last `align_window - 1` aligned frames, so memory does not grow with the video.
        Chunks of `batch_size` frames make the network see exactly the batches `__call__` gives it. `area` (H, W)
        bool, the field of view: pixels outside it are invalid and, above all, never enter the frame-to-frame
        scale-and-shift fit (the network's guess for a black surround would pull every frame's alignment).
        """
        aligner = WindowAligner(self.align_window) if self.align_window >= 2 else None
        self.align_restarts = 0
        for frames in chunks:
            raw = self.predict_frames(frames)
            valid = np.isfinite(raw) & (raw > 0)
            if area is not None:
                valid &= np.asarray(area, bool)[None]
            inv = raw if aligner is None else np.stack([aligner.push(r, v) for r, v in zip(raw, valid)])
            valid &= inv > 0
            if aligner is not None:
                self.align_restarts = aligner.restarts
            yield PseudoDepth(np.where(valid, inv, 0).astype(np.float32), valid)
        if aligner is not None and aligner.restarts:
            log.info(
                "depth_anything_v2: the frame-to-frame alignment restarted %d time(s) in %d frames (view changes: "
                "fits with correlation below %.2f)", aligner.restarts, aligner.frames, aligner.min_corr,
            )  # fmt: skip

    def __call__(self, frames: np.ndarray) -> PseudoDepth:
        """Aligned relative inverse depth of a whole (short) sequence of RGB uint8 frames (T, H, W, 3)."""
        return _concat(self.stream(_chunks_of(_check_frames(frames), self.batch_size)))


# Video Depth Anything's inference settings (its video_depth.py: "do not change"): windows of 32 frames, a new
# window every 22; the first 10 inputs of a window are keyframes of the previous one (its inputs 0, 12, 24..31),
# so each window sees the video's first frame and a far keyframe; the window's scale and shift come from its
# outputs at inputs 0 and 1 fitted to the aligned references there, and the 8 overlapping frames 24..31 are
# blended linearly from the previous window's values to the new ones.
VDA_INFER_LEN = 32
VDA_OVERLAP = 10
VDA_KEYFRAMES = (0, 12, 24, 25, 26, 27, 28, 29, 30, 31)
VDA_INTERP_LEN = 8
# float64, as the package normalises (its mean/std are Python lists) before casting the input to float32.
_VDA_MEAN = np.array([0.485, 0.456, 0.406], np.float64)
_VDA_STD = np.array([0.229, 0.224, 0.225], np.float64)


def vda_net_size(h: int, w: int, input_size: int = 518) -> tuple[int, int]:
    """Network input (height, width) of Video Depth Anything for (h, w) frames.

    Its preprocessing: inputs narrower than 16:9 keep `input_size`, wider ones shrink it (by 1.777 / aspect,
    rounded to a multiple of 14); then the aspect-keeping scale that makes *both* sides at least `input_size`
    ("lower_bound"), each side rounded to a multiple of 14 and never below `input_size`.
    """
    ratio = max(h, w) / min(h, w)
    if ratio > 1.78:
        input_size = round(int(input_size * 1.777 / ratio) / 14) * 14
    scale = max(input_size / h, input_size / w)

    def side(x: float) -> int:
        y = int(np.round(x / 14) * 14)
        return int(np.ceil(x / 14) * 14) if y < input_size else y

    return side(scale * h), side(scale * w)


def _vda_prepare(frame: np.ndarray, nh: int, nw: int):
    """(3, nh, nw) float32 tensor: [0, 1] RGB, bicubic resize, ImageNet normalisation (the package's order)."""
    import torch

    x = cv2.resize(frame.astype(np.float32) / 255.0, (nw, nh), interpolation=cv2.INTER_CUBIC)
    return torch.from_numpy(np.ascontiguousarray(((x - _VDA_MEAN) / _VDA_STD).transpose(2, 0, 1)).astype(np.float32))


def _vda_fit(pred: np.ndarray, target: np.ndarray) -> tuple[np.float32, np.float32]:
    """Scale and shift of Video Depth Anything's window alignment: the 2x2 normal equations of least squares,
    summed in float32 over all pixels as the package does, so its numbers are reproduced; (1, 0) if singular."""
    p, t = np.asarray(pred, np.float32), np.asarray(target, np.float32)
    a00, a01, a11 = np.sum(p * p), np.sum(p), np.float32(p.size)
    b0, b1 = np.sum(p * t), np.sum(t)
    det = a00 * a11 - a01 * a01
    if det == 0:
        return np.float32(1.0), np.float32(0.0)
    return (a11 * b0 - a01 * b1) / det, (-a01 * b0 + a00 * b1) / det


def _clamp0(x: np.ndarray) -> np.ndarray:
    return np.where(x < 0, np.float32(0), x)


def _iter_frames(chunks: Iterable[np.ndarray]) -> Iterator[np.ndarray]:
    for c in chunks:
        yield from _check_frames(c)


def stream_video_windows(
    forward: Callable,
    chunks: Iterable[np.ndarray],
    input_size: int = 518,
    device: str = "cpu",
    fp32: bool = True,
    progress: bool = True,
) -> Iterator[np.ndarray]:
    """Video Depth Anything's windowed inference over a video streamed in chunks, yielding aligned frames in order.

    The same computation as the package's `infer_video_depth` (see the VDA_* constants): the video is padded at
    the end with copies of its last frame to whole windows; window k covers frames 22k .. 22k+31, its first 10
    inputs replaced by the previous window's keyframe inputs; its output is fitted by scale and shift
    (`_vda_fit`) on inputs 0, 1 to the references (window 0's output at frame 0 and the last window's aligned
    output at its input 12), clamped at 0, and its first 8 new frames blended into the previous window's last 8.
    It holds one window of prepared inputs, the 10 keyframe inputs and 10 output frames, whatever the length.

    Args:
        forward: the network, (1, 32, 3, nh, nw) float tensor -> (1, 32, h', w') relative inverse depth.
        chunks: the video as consecutive (n, H, W, 3) uint8 RGB chunks of any sizes.
        input_size: network input size (see `vda_net_size`).
        device: torch device of the network.
        fp32: False runs the network under autocast (half precision), as the package's `fp32=False`.
        progress: show a progress bar over the frames.

    Yields:
        (n, H, W) float32 chunks of aligned relative inverse depth; all of them together are the T frames.
    """
    import torch
    import torch.nn.functional as F

    step = VDA_INFER_LEN - VDA_OVERLAP
    n_final = VDA_INFER_LEN - VDA_INTERP_LEN  # outputs of a window that the next window leaves alone
    frames = _iter_frames(chunks)
    first = next(frames, None)
    if first is None:
        return
    h, w = first.shape[:2]
    nh, nw = vda_net_size(h, w, input_size)
    dev = torch.device(device)
    buf = [_vda_prepare(first, nh, nw)]  # prepared inputs of frames start, start + 1, ...
    n_real, exhausted, start = 1, False, 0
    keep = ref = tail = None
    emitted = 0
    bar = progress_bar(desc="video_depth_anything", unit="frame", leave=False, disable=not progress)
    try:
        while True:
            while len(buf) < VDA_INFER_LEN and not exhausted:
                f = next(frames, None)
                if f is None:
                    exhausted = True
                elif f.shape[:2] != (h, w):
                    raise ValueError(f"video_depth: frame {n_real} is {f.shape[:2]}, the video's frames are {(h, w)}")
                else:
                    buf.append(_vda_prepare(f, nh, nw))
                    n_real += 1
            if start >= n_real:
                break
            x = torch.stack(buf + [buf[-1]] * (VDA_INFER_LEN - len(buf)))  # pad: the last frame repeated
            if keep is not None:
                x[:VDA_OVERLAP] = keep
            keep = x[list(VDA_KEYFRAMES)].clone()
            with torch.no_grad(), torch.autocast(device_type=dev.type, enabled=not fp32):
                depth = forward(x[None].to(dev))
            depth = F.interpolate(
                depth.float().flatten(0, 1)[:, None], size=(h, w), mode="bilinear", align_corners=True
            )
            raw = list(depth[:, 0].cpu().numpy())
            if ref is None:
                done, tail = raw[:n_final], raw[n_final:]
                ref = [raw[VDA_KEYFRAMES[0]], raw[VDA_KEYFRAMES[1]]]
            else:
                s, b = _vda_fit(np.concatenate(raw[:2]), np.concatenate(ref))
                post = [_clamp0(d * s + b) for d in raw[2:VDA_OVERLAP]]
                wstep = 1.0 / (VDA_INTERP_LEN - 1)
                weights = [0.0] + [i * wstep for i in range(1, VDA_INTERP_LEN - 1)] + [1.0]
                blended = [p * (1 - wt) + q * wt for p, q, wt in zip(tail, post, weights)]
                new = [_clamp0(d * s + b) for d in raw[VDA_OVERLAP:]]
                cut = n_final - VDA_OVERLAP
                done, tail = blended + new[:cut], new[cut:]
                ref = [ref[0], _clamp0(raw[VDA_KEYFRAMES[1]] * s + b)]
            done = done[: max(0, n_real - emitted)] if exhausted else done
            if done:
                emitted += len(done)
                bar.update(len(done))
                yield np.stack(done).astype(np.float32, copy=False)
            buf = buf[step:]
            start += step
        rest = tail[: n_real - emitted]
        if rest:
            bar.update(len(rest))
            yield np.stack(rest).astype(np.float32, copy=False)
    finally:
        bar.close()


class VideoDepthAnything:
    """Video Depth Anything (relative) from its own package, checkpoint by path, run by `stream_video_windows`."""

    name = "video_depth_anything"
    SOURCE = (
        "video_depth_anything_{vits,vitb,vitl}.pth from huggingface depth-anything/Video-Depth-Anything-"
        "{Small,Base,Large}"
    )
    CONFIGS = {
        "vits": (64, [48, 96, 192, 384]),
        "vitb": (128, [96, 192, 384, 768]),
        "vitl": (256, [256, 512, 1024, 1024]),
    }

    def __init__(
        self,
        weights: str,
        encoder: str = "",
        input_size: int = 518,
        device: str = "cpu",
        target_fps: float = -1.0,
        fp32: bool = True,
        progress: bool = True,
    ):
        """Load the checkpoint (encoder inferred from the file name when not given); `progress` shows a bar over
        the frames of each video."""
        import torch

        path = require_weights_file(weights or "<unset>", "Video Depth Anything checkpoint", self.SOURCE)
        if path.name.lower().startswith("metric_"):
            # The metric checkpoints output depth in metres (larger = farther), not relative inverse depth; using
            # one needs the package's metric network variant, 1 / depth to meet this module's inverse-depth
            # contract, and the window alignment checked on those values. None of that is implemented, and the
            # encoder guess below would otherwise take metric_..._vits.pth for the relative 'vits' network.
            raise ValueError(
                f"video_depth.video_depth_anything.weights '{path}' is a metric Video Depth Anything checkpoint; "
                "only the relative ones are supported (video_depth_anything_{vits,vitb,vitl}.pth)"
            )
        try:
            from video_depth_anything.video_depth import VideoDepthAnything as VDA
        except ImportError as e:
            raise ImportError(
                "video_depth.backend=video_depth_anything needs the Video Depth Anything package: clone "
                "https://github.com/DepthAnything/Video-Depth-Anything and put it on PYTHONPATH (pip install its "
                f"requirements), or use backend=depth_anything_v2 ({e})"
            ) from e
        enc = encoder or next((k for k in self.CONFIGS if k in path.name), "")
        if enc not in self.CONFIGS:
            raise ValueError(
                f"video_depth.encoder must be one of {sorted(self.CONFIGS)} (could not infer it from '{path.name}')"
            )
        features, out_channels = self.CONFIGS[enc]
        self.model = VDA(encoder=enc, features=features, out_channels=out_channels)
        self.model.load_state_dict(torch.load(str(path), map_location="cpu", weights_only=True), strict=True)
        self.model = self.model.to(device).eval()
        self.weights_path = path
        self.device, self.input_size, self.target_fps, self.fp32 = device, input_size, target_fps, fp32
        self.progress = bool(progress)

    def stream(self, chunks: Iterable[np.ndarray], fps: float = 30.0) -> Iterator[PseudoDepth]:
        """Labels of a video given as consecutive (n, H, W, 3) uint8 chunks, in order (chunking of the output
        follows the windows, not the input). `fps` is accepted for the package's signature; it does not change
        the result."""
        del fps
        for inv in stream_video_windows(
            self.model, chunks, self.input_size, self.device, self.fp32, progress=self.progress
        ):
            valid = np.isfinite(inv) & (inv > 0)
            yield PseudoDepth(np.where(valid, inv, 0).astype(np.float32), valid)

    def __call__(self, frames: np.ndarray, fps: float = 30.0) -> PseudoDepth:
        """Relative inverse depth of a whole (short) sequence of (T, H, W, 3) uint8 frames."""
        return _concat(self.stream([_check_frames(frames)], fps))


class StereoPseudoDepth:
    """Uses the stereo depth of the sequence as the pseudo-label (inverse depth in 1/mm); per frame, so any chunk
    of frames can be labelled on its own."""

    name = "stereo"

    def __call__(self, depth_mm: np.ndarray, valid: np.ndarray | None = None) -> PseudoDepth:
        """Args: depth_mm (T, H, W) stereo depth, 0 invalid; valid (T, H, W) bool."""
        depth_mm = np.asarray(depth_mm, np.float32)
        v = np.isfinite(depth_mm) & (depth_mm > 0)
        if valid is not None:
            v &= valid
        with np.errstate(divide="ignore"):
            inv = np.where(v, 1.0 / np.where(v, depth_mm, 1.0), 0.0)
        return PseudoDepth(inv.astype(np.float32), v)


def make_video_depth_backend(name: str, **kw):
    """Build a pseudo-depth backend by name; returns None for 'none'."""
    if name == "none":
        return None
    if name == "depth_anything_v2":
        return DepthAnythingV2(**kw)
    if name == "video_depth_anything":
        return VideoDepthAnything(**kw)
    if name == "stereo":
        return StereoPseudoDepth()
    raise ValueError(
        f"video_depth.backend must be one of depth_anything_v2, video_depth_anything, stereo, none; got {name!r}"
    )
