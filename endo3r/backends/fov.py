"""The endoscope's field of view: which pixels of a video ever see the scene.

Endoscopic video is often black outside a circle or rounded rectangle (the scope's image circle on a wider
sensor, the letterbox of a capture card, the empty corners of a rectified or undistorted frame). Those pixels
carry no scene: labels there (flow, pseudo-depth) teach the network nothing true, and pointmap predictions
there must not reach the focal estimate, the PnP or the point cloud.

Rule: a pixel is outside the field of view when its (lightly blurred) grey level stayed below `dark_dn` in every
frame seen so far *and* it is connected to the image border through such pixels. The border condition is what
separates the black surround from dark tissue: a cavity in the middle of the view can be dark in every frame, but
it is enclosed by lit tissue, while the surround always reaches the frame's edge. Of what remains, only the largest
connected region is the view (lit islands in the surround, such as on-screen text, are not). It is then shrunk by
`margin_px` so the soft rim of the image circle counts as outside. Evidence only accumulates (the running maximum
never decreases), so the mask only grows as a moving camera lights more of the frame (once the view is bright
enough to be told at all: until then, below `min_inside_fraction`, the whole frame counts as inside); online use
(`FovEstimator.update` per frame) and offline use (`detect_fov` over a sequence) give the same mask.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from dataclasses import dataclass

import cv2
import numpy as np

logger = logging.getLogger(__name__)

__all__ = ["FovParams", "FovEstimator", "detect_fov"]


@dataclass
class FovParams:
    """How the field of view is told from the dark surround."""

    dark_dn: float = 28.0
    """Grey level (0-255) below which a pixel counts as unlit. Clean black surrounds sit at 0-8, but read noise lifted
    by the gamma curve puts a noisy one at 15-25 after the blur and the running maximum (synthetic read noise 2-4 DN
    + JPEG: 12 and 20 failed there, 28 held over 24 frames); lit tissue stays far above (1st percentile ~60)."""
    blur_px: int = 5
    """Box-blur size (px, odd) before thresholding, so sensor noise and JPEG ringing do not light single pixels."""
    margin_px: int = 2
    """Pixels the inside is eroded by: blur_px // 2 undoes the blur's spread of a sharp rim (3 lost a 1 px ring of
    the inside, IoU 0.95 on a 44 px circle); larger counts more of a soft rim as outside."""
    min_outside_fraction: float = 0.002
    """If less than this fraction of the frame is outside, the whole frame is taken as inside (no surround)."""
    min_inside_fraction: float = 0.05
    """If less than this fraction is inside (a video too dark everywhere to tell view from surround), the whole frame
    is taken as inside, with a warning, rather than silently dropping every label and every point of it."""
    blank_spread_dn: float = 8.0
    """A frame whose grey levels spread less than this (99th - 1st percentile, 0-255) is blank (a no-signal screen, a
    saturating flash) and is skipped: it shows nothing of the view, and one bright blank frame would otherwise light
    the surround in the running maximum for the rest of the video. 0 = never skip."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.dark_dn < 255.0:
            raise ValueError(f"FovParams.dark_dn: expected a grey level in [0, 255), got {self.dark_dn!r}")
        if self.blur_px < 1 or self.blur_px % 2 == 0:
            raise ValueError(f"FovParams.blur_px: expected an odd size >= 1, got {self.blur_px!r}")
        if self.margin_px < 0:
            raise ValueError(f"FovParams.margin_px: expected >= 0, got {self.margin_px!r}")
        if not 0.0 <= self.min_outside_fraction < 1.0:
            raise ValueError(f"FovParams.min_outside_fraction: expected [0, 1), got {self.min_outside_fraction!r}")
        if not 0.0 <= self.min_inside_fraction < 1.0:
            raise ValueError(f"FovParams.min_inside_fraction: expected [0, 1), got {self.min_inside_fraction!r}")
        if not 0.0 <= self.blank_spread_dn <= 255.0:
            raise ValueError(
                f"FovParams.blank_spread_dn: expected a grey-level spread in [0, 255], got {self.blank_spread_dn!r}"
            )


class FovEstimator:
    """Running field-of-view mask of one video, updated frame by frame.

    Attributes:
        params: the detection parameters.
        frames: how many frames have been taken into account.
        blank_frames: how many blank frames were skipped (`FovParams.blank_spread_dn`).
    """

    def __init__(self, params: FovParams | None = None):
        self.params = params if params is not None else FovParams()
        self.frames = 0
        self.blank_frames = 0
        self._shape: tuple[int, int] | None = None  # (H, W) of the video, from its first frame (blank or not)
        self._peak: np.ndarray | None = None  # (H, W) float32 running maximum of the blurred grey level
        self._mask: np.ndarray | None = None
        self._dark: np.ndarray | None = None  # (H, W) bool, peak < dark_dn: all the mask depends on
        self._warned_dark = False

    def update(self, image: np.ndarray) -> np.ndarray:
        """Take one frame into account and return the current mask.

        Args:
            image: (H, W, 3) uint8 RGB or (H, W) uint8 grey; every frame of a video has the same size.

        Returns:
            (H, W) bool, True inside the field of view (every pixel while only blank frames were seen).
        """
        image = np.asarray(image)
        if image.dtype != np.uint8 or image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] != 3):
            raise ValueError(
                f"FovEstimator.update: expected (H, W, 3) or (H, W) uint8, got {image.dtype} {image.shape}"
            )
        seen = self.frames + self.blank_frames
        if self._shape is None:
            self._shape = image.shape[:2]
        elif image.shape[:2] != self._shape:
            raise ValueError(
                f"FovEstimator.update: frame {seen} is {image.shape[:2]}, earlier frames were {self._shape}"
            )
        grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
        if self.params.blank_spread_dn > 0:
            # a strided sample is plenty for a spread threshold and keeps this at a fraction of a millisecond
            lo, hi = np.percentile(grey[::4, ::4], (1.0, 99.0))
            if hi - lo < self.params.blank_spread_dn:
                self.blank_frames += 1
                return self.mask
        k = self.params.blur_px
        level = cv2.blur(grey.astype(np.float32), (k, k)) if k > 1 else grey.astype(np.float32)
        if self._peak is None:
            self._peak = level
        else:
            np.maximum(self._peak, level, out=self._peak)
        self.frames += 1
        # The mask depends on the peak only through its dark set, which stops changing once the view is lit: the
        # connected-component work then runs only when a pixel crosses dark_dn, not on every frame of a stream.
        dark = self._peak < self.params.dark_dn
        if self._dark is None or not np.array_equal(dark, self._dark):
            self._dark, self._mask = dark, None
        return self.mask

    @property
    def mask(self) -> np.ndarray:
        """(H, W) bool, True inside the field of view; every pixel while only blank frames were seen (ValueError
        before the first frame)."""
        if self._peak is None:
            if self._shape is None:
                raise ValueError("FovEstimator.mask: no frame seen yet")
            return np.ones(self._shape, bool)
        if self._mask is None:
            mask = _inside(self._dark, self.params)
            if mask.mean() < self.params.min_inside_fraction:
                if not self._warned_dark:  # once per video: the online loop asks every frame
                    logger.warning(
                        "field of view: only %.1f%% of the frame is brighter than dark_dn=%g after %d frame(s); "
                        "taking the whole frame as inside (lower dark_dn for a dim video)",
                        100 * mask.mean(), self.params.dark_dn, self.frames,
                    )  # fmt: skip
                    self._warned_dark = True
                mask = np.ones_like(mask)
            self._mask = mask
        return self._mask


def _inside(dark: np.ndarray, p: FovParams) -> np.ndarray:
    dark = dark.astype(np.uint8)
    h, w = dark.shape
    # Label the dark regions; those touching the frame's edge are the surround.
    _, labels = cv2.connectedComponents(dark, connectivity=4)
    edge = np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
    edge = edge[edge > 0]
    outside = np.isin(labels, edge) & (dark > 0)
    if outside.mean() < p.min_outside_fraction:
        return np.ones((h, w), bool)
    inside = (~outside).astype(np.uint8)
    # The view is one region: lit islands in the surround (on-screen text, a timestamp, a logo) are not scene.
    n, labels, stats, _ = cv2.connectedComponentsWithStats(inside, connectivity=8)
    if n > 2:
        inside = (labels == 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))).astype(np.uint8)
    if p.margin_px > 0:
        size = 2 * p.margin_px + 1
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size))
        # Erosion treats beyond-the-frame as inside, so a view that fills the frame is not eaten at the edges.
        inside = cv2.erode(inside, kernel, borderType=cv2.BORDER_CONSTANT, borderValue=1)
    return inside > 0


def detect_fov(frames: Iterable[np.ndarray], params: FovParams | None = None) -> np.ndarray:
    """Field-of-view mask of a whole sequence (the online estimate after its last frame).

    Args:
        frames: (H, W, 3) uint8 RGB frames (or (H, W) grey), all the same size.
        params: detection parameters.

    Returns:
        (H, W) bool, True inside the field of view.

    Raises:
        ValueError: no frames, or frames of different sizes.
    """
    est = FovEstimator(params)
    for frame in frames:
        est.update(frame)
    if est.frames + est.blank_frames == 0:
        raise ValueError("detect_fov: no frames")
    return est.mask
