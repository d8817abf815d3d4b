"""Writing an online reconstruction to a folder, frame by frame, in bounded memory.

`ResultWriter` takes each `endo3r.reconstruct.FrameResult` as the stream produces it and writes its depth map
(npy + 16-bit png), its trajectory line (TUM, camera-to-world), optionally its input frame (images/) and a frame of
preview.mp4, and keeps a uniformly thinned sample of its confident points; `close()` writes K.txt, the fused PLY and
meta.json. `save_results` does all of it for an iterable of results. This is the folder layout that
`endo3r.export.scene` reads. OpenCV and numpy only (no torch).
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from endo3r.data._common import rotation_to_quat as rotation_to_quaternion
from endo3r.export.ply import write_ply

if TYPE_CHECKING:  # the results' type only; endo3r.reconstruct imports this module
    from endo3r.reconstruct import FrameResult

logger = logging.getLogger(__name__)

__all__ = ["ResultWriter", "save_results"]


class ResultWriter:
    """Writes a reconstruction frame by frame, so memory does not grow with the video.

    Per frame: depth/{i:06d}.npy (float32, exact) and .png (uint16, `depth = png / depth_png_scale`), a line of
    trajectory.txt (TUM: t tx ty tz qx qy qz qw, camera-to-world). On `close()`: K.txt, points.ply (confident
    points of every `ply_stride`-th pixel, at most `max_points`, a uniform sample of them beyond that) and
    meta.json. The PNG scale is fixed by the first frame (its 99.9th depth percentile maps to 1/`png_headroom` of
    the range), since later frames are not known yet; deeper values saturate in the PNG only. With `preview`,
    preview.mp4 shows each input beside its depth (turbo colour map over the first frame's 1st-99th percentile
    range, so colours mean the same depth in every frame). With `images`, images/{i:06d}.png holds each input frame
    as the model saw it (RGB at the model resolution, the one K belongs to), so `endo3r.export.scene` can hand the
    folder to COLMAP / nerfstudio / Gaussian-splatting tools.
    """

    def __init__(
        self,
        out: str | Path,
        conf_thresh: float = 1.5,
        ply_stride: int = 2,
        fps: float = 1.0,
        max_points: int = 2_000_000,
        png_headroom: float = 4.0,
        seed: int = 0,
        preview: bool = True,
        images: bool = True,
    ):
        self.out = Path(out)
        (self.out / "depth").mkdir(parents=True, exist_ok=True)
        self.images = bool(images)
        self._fov_inside: float | None = None
        if self.images:
            (self.out / "images").mkdir(exist_ok=True)
        self.conf_thresh, self.ply_stride, self.fps = conf_thresh, ply_stride, fps
        self.max_points, self.png_headroom = int(max_points), float(png_headroom)
        self._rng = np.random.default_rng(seed)
        self._traj = open(self.out / "trajectory.txt", "w")
        self._pts: list[np.ndarray] = []
        self._cols: list[np.ndarray] = []
        self._n_pts = 0  # points currently held
        self._keep_p = 1.0  # probability with which every offered point is held
        self.scale: float | None = None
        self.K: np.ndarray | None = None
        self.frames = 0
        self.image_size_hw: tuple[int, int] | None = None
        self.preview = preview
        self._video = None
        self._range: tuple[float, float] | None = None

    def add(self, r: FrameResult) -> None:
        """Write one frame's depth and camera, and offer its confident points to the point cloud."""
        finite = r.depth[np.isfinite(r.depth)]
        if self.scale is None:
            top = float(np.percentile(finite, 99.9)) if finite.size else 1.0
            self.scale = 65535.0 / max(top * self.png_headroom, 1e-6)
            self.K, self.image_size_hw = r.K, tuple(r.depth.shape)
        np.save(self.out / "depth" / f"{r.index:06d}.npy", r.depth.astype(np.float32))
        png = np.clip(np.nan_to_num(r.depth, nan=0.0) * self.scale, 0, 65535).round().astype(np.uint16)
        cv2.imwrite(str(self.out / "depth" / f"{r.index:06d}.png"), png)
        if self.images:
            path = self.out / "images" / f"{r.index:06d}.png"
            if not cv2.imwrite(str(path), cv2.cvtColor(r.image, cv2.COLOR_RGB2BGR)):
                raise OSError(f"{path}: OpenCV could not write the frame image")
        q, t = rotation_to_quaternion(r.T_wc[:3, :3]), r.T_wc[:3, 3]
        self._traj.write(f"{r.index / self.fps:.6f} " + " ".join(f"{v:.9g}" for v in (*t, *q)) + "\n")
        self._traj.flush()
        if self.preview:
            self._write_preview(r, finite)
        s = self.ply_stride
        keep = r.conf[::s, ::s] > self.conf_thresh
        self._offer(r.pts3d_world[::s, ::s][keep], r.image[::s, ::s][keep])
        self.frames += 1
        self._fov_inside = None if r.fov is None else float(r.fov.mean())  # masks only grow: the last is the widest

    def _offer(self, pts: np.ndarray, cols: np.ndarray) -> None:
        # Every confident point ever offered is held with the same probability `_keep_p`: new points are thinned to
        # it, and when the cloud outgrows `max_points` all held points are thinned further (and `_keep_p` with them).
        if self._keep_p < 1.0:
            take = self._rng.random(len(pts)) < self._keep_p
            pts, cols = pts[take], cols[take]
        self._pts.append(pts.astype(np.float32))
        self._cols.append(cols)
        self._n_pts += len(pts)
        if self._n_pts > self.max_points:
            P, C = np.concatenate(self._pts), np.concatenate(self._cols)
            take = np.sort(self._rng.choice(len(P), size=self.max_points, replace=False))  # a uniform subset
            self._keep_p *= self.max_points / len(P)
            self._pts, self._cols, self._n_pts = [P[take]], [C[take]], self.max_points

    def _write_preview(self, r: FrameResult, finite: np.ndarray) -> None:
        if self._range is None:
            lo, hi = np.percentile(finite, [1, 99]) if finite.size else (0.0, 1.0)
            self._range = (float(lo), float(max(hi, lo + 1e-6)))
        if self._video is None:
            h, w = r.depth.shape
            path = str(self.out / "preview.mp4")
            self._video = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"mp4v"), max(self.fps, 1.0), (2 * w, h))
            if not self._video.isOpened():
                logger.warning("%s: OpenCV cannot write mp4v video here; no preview", path)
                self.preview, self._video = False, None
                return
        lo, hi = self._range
        d = np.nan_to_num(r.depth, nan=hi)
        grey = np.clip(255.0 * (d - lo) / (hi - lo), 0, 255).astype(np.uint8)
        colour = cv2.applyColorMap(255 - grey, cv2.COLORMAP_TURBO)  # near = red, far = blue
        self._video.write(np.hstack([cv2.cvtColor(r.image, cv2.COLOR_RGB2BGR), colour]))

    def close(self) -> dict:
        """Finish the files; returns the meta dict (also written as meta.json)."""
        self._traj.close()
        if self._video is not None:
            self._video.release()
        if self.frames == 0:
            raise ValueError(f"{self.out}: no frame was written")
        np.savetxt(self.out / "K.txt", self.K)
        write_ply(self.out / "points.ply", np.concatenate(self._pts), np.concatenate(self._cols))
        meta = {
            "frames": self.frames,
            "image_size_hw": list(self.image_size_hw),
            "depth_png_scale": self.scale,
            "depth_png_note": "depth = png / depth_png_scale (model units); the npy files hold exact values",
            "conf_thresh_ply": self.conf_thresh,
            "ply_points": self._n_pts,
            "fov_inside_fraction": self._fov_inside,
            "preview": "preview.mp4 (input | depth, turbo: near red, far blue)" if self.preview else None,
            "preview_depth_range": list(self._range) if self._range else None,
            "fps": self.fps,
            "trajectory_note": "trajectory.txt timestamp = frame index / fps",
            "images": "images/{index:06d}.png (RGB input at image_size_hw, K's resolution)" if self.images else None,
        }
        (self.out / "meta.json").write_text(json.dumps(meta, indent=2))
        return meta


def save_results(
    results: Iterable[FrameResult],
    out: str | Path,
    conf_thresh: float = 1.5,
    ply_stride: int = 2,
    fps: float = 1.0,
    images: bool = True,
) -> dict:
    """Write results (a list, or `Reconstructor.stream(...)` for bounded memory) with a `ResultWriter`: depth maps,
    trajectory.txt (TUM, camera-to-world), K.txt, points.ply, meta.json and (with `images`) the input frames under
    `out`. Returns the meta dict."""
    writer = ResultWriter(out, conf_thresh=conf_thresh, ply_stride=ply_stride, fps=fps, images=images)
    for r in results:
        writer.add(r)
    return writer.close()
