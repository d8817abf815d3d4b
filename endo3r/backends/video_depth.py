"""Relative-depth pseudo-labels for a whole sequence (the target of the depth loss L_dep).

What the label is: every backend returns **affine-invariant inverse depth** ("disparity" in the Depth Anything
sense): larger = nearer, defined up to one scale and shift per sequence (the loss fits a per-image scale and
shift anyway). Per-frame models (Depth Anything V2) give each frame its own unknown scale and shift, which makes
labels flicker; `align_windows` removes that by fitting, for every frame, the least-squares scale and shift that
best matches the already-aligned frames of a sliding window before it, so the whole sequence shares frame 0's
scale and shift. Backends:

- `depth_anything_v2`: transformers `AutoModelForDepthEstimation` from a local directory (or a hub id when
  online); output resized to the frame size; relative inverse depth.
- `video_depth_anything`: the Video Depth Anything package (github.com/DepthAnything/Video-Depth-Anything, not on
  PyPI) with its checkpoint by path; its own temporal windows keep it consistent; relative inverse depth.
- `stereo`: 1 / stereo depth (mm^-1) on valid pixels (metric inverse depth is a special case of the label).
- `none`: no label.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from endo3r.backends import WeightsNotFoundError, require_weights_file

log = logging.getLogger(__name__)

__all__ = [
    "PseudoDepth",
    "fit_scale_shift",
    "align_windows",
    "DepthAnythingV2",
    "VideoDepthAnything",
    "StereoPseudoDepth",
    "make_video_depth_backend",
]


@dataclass
class PseudoDepth:
    """Pseudo-labels of one sequence."""

    inv_depth: np.ndarray
    """(T, H, W) float32 affine-invariant inverse depth (larger = nearer), 0 where invalid."""
    valid: np.ndarray
    """(T, H, W) bool, pixels carrying a label."""


def fit_scale_shift(pred: np.ndarray, target: np.ndarray, mask: np.ndarray | None = None) -> tuple[float, float]:
    """Least-squares s, t minimising sum over mask of (s * pred + t - target)^2.

    Args:
        pred: (...) array.
        target: (...) array of the same shape.
        mask: (...) bool; default all finite pixels.

    Returns:
        (scale, shift); (1, 0) when fewer than 2 distinct samples are available.
    """
    m = np.isfinite(pred) & np.isfinite(target)
    if mask is not None:
        m &= mask
    x = pred[m].astype(np.float64)
    y = target[m].astype(np.float64)
    if x.size < 2:
        return 1.0, 0.0
    xm, ym = x.mean(), y.mean()
    var = np.mean((x - xm) ** 2)
    if var < 1e-12 * max(1.0, xm * xm):
        return 1.0, 0.0
    s = float(np.mean((x - xm) * (y - ym)) / var)
    return s, float(ym - s * xm)


def align_windows(preds: np.ndarray, valid: np.ndarray | None = None, window: int = 4) -> np.ndarray:
    """Remove per-frame scale/shift flicker: align each frame to the aligned frames of the window before it.

    Frame 0 is the anchor. Frame t gets the single least-squares (s_t, b_t) that maps it onto the already-aligned
    frames t-window+1 .. t-1 (pixel-wise, where both are valid); overlapping windows make the chain robust to one
    bad frame. Exact when the scene's inverse depth is static; with motion it follows the slow change.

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
    if window < 2:
        raise ValueError(f"align_windows: window must be >= 2, got {window}")
    valid = np.isfinite(preds) if valid is None else (np.asarray(valid, bool) & np.isfinite(preds))
    out = preds.copy()
    for t in range(1, len(preds)):
        lo = max(0, t - window + 1)
        ref = out[lo:t]
        m = valid[lo:t] & valid[t][None]
        s, b = fit_scale_shift(np.broadcast_to(preds[t], ref.shape), ref, m)
        out[t] = s * preds[t] + b
    return out


class DepthAnythingV2:
    """Depth Anything V2 (transformers) per-frame relative inverse depth, then `align_windows`."""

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
    ):
        """Load the model.

        Args:
            model: local model directory, or a hub id (only when `online`).
            input_size: short side of the network input (rounded to a multiple of 14, as the model needs).
            device: torch device.
            batch_size: frames per forward pass.
            align_window: `align_windows` window (0 or 1 disables the alignment).
            online: allow `model` to be a hub id downloaded by transformers.
        """
        import torch
        from transformers import AutoModelForDepthEstimation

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
        self.model = AutoModelForDepthEstimation.from_pretrained(src, local_files_only=looks_local).to(device).eval()
        self.weights_path = Path(src) if looks_local else None
        self.patch = int(getattr(self.model.config, "patch_size", 14))
        self.input_size = int(input_size)
        self.device = torch.device(device)
        self.batch_size = max(1, int(batch_size))
        self.align_window = int(align_window)

    def _net_size(self, h: int, w: int) -> tuple[int, int]:
        s = self.input_size / min(h, w)
        p = self.patch
        return max(p, int(round(h * s / p)) * p), max(p, int(round(w * s / p)) * p)

    def predict_frames(self, frames: np.ndarray) -> np.ndarray:
        """Raw per-frame predictions (T, H, W) float32 at the frames' size (unaligned)."""
        import torch
        import torch.nn.functional as F

        frames = np.asarray(frames)
        if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
            raise ValueError(f"video_depth: frames must be (T, H, W, 3) uint8 RGB, got {frames.dtype} {frames.shape}")
        T, h, w = frames.shape[:3]
        nh, nw = self._net_size(h, w)
        out = np.empty((T, h, w), np.float32)
        with torch.inference_mode():
            for i in tqdm(range(0, T, self.batch_size), desc="depth_anything_v2", leave=False, disable=T < 8):
                batch = [
                    cv2.resize(f, (nw, nh), interpolation=cv2.INTER_CUBIC) for f in frames[i : i + self.batch_size]
                ]
                x = (np.stack(batch).astype(np.float32) / 255.0 - self.MEAN) / self.STD
                x = torch.from_numpy(x).permute(0, 3, 1, 2).to(self.device)
                d = self.model(pixel_values=x).predicted_depth  # (B, nh, nw) relative inverse depth
                d = F.interpolate(d[:, None].float(), size=(h, w), mode="bilinear", align_corners=False)[:, 0]
                out[i : i + len(batch)] = d.cpu().numpy()
        return out

    def __call__(self, frames: np.ndarray) -> PseudoDepth:
        """Aligned relative inverse depth of a sequence of RGB uint8 frames (T, H, W, 3)."""
        raw = self.predict_frames(frames)
        valid = np.isfinite(raw) & (raw > 0)
        inv = align_windows(raw, valid, self.align_window) if self.align_window >= 2 else raw
        valid &= inv > 0
        return PseudoDepth(np.where(valid, inv, 0).astype(np.float32), valid)


class VideoDepthAnything:
    """Video Depth Anything (relative) from its own package, checkpoint by path."""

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
    ):
        """Load the checkpoint (encoder inferred from the file name when not given)."""
        import torch

        path = require_weights_file(weights or "<unset>", "Video Depth Anything checkpoint", self.SOURCE)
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

    def __call__(self, frames: np.ndarray, fps: float = 30.0) -> PseudoDepth:
        """Relative inverse depth of (T, H, W, 3) uint8 frames, aligned by the package's own windows."""
        depths, _ = self.model.infer_video_depth(
            np.asarray(frames), fps, input_size=self.input_size, device=self.device, fp32=self.fp32
        )
        inv = np.asarray(depths, np.float32)
        valid = np.isfinite(inv) & (inv > 0)
        return PseudoDepth(np.where(valid, inv, 0).astype(np.float32), valid)


class StereoPseudoDepth:
    """Uses the stereo depth of the sequence as the pseudo-label (inverse depth in 1/mm)."""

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
