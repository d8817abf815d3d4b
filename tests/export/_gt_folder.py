"""A reconstruction folder whose every frame is a synthetic clip's exact geometry (shared by the export tests)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from endo3r.data.synthetic import SyntheticConfig, generate
from endo3r.export.writer import ResultWriter
from endo3r.reconstruct import FrameResult

H, W = 48, 64


def pointmap(depth: np.ndarray, K: np.ndarray, T_wc: np.ndarray) -> np.ndarray:
    """(H, W, 3) world points of a z-depth map, pixel centres at integers (NaN depth -> NaN points)."""
    v, u = np.mgrid[: depth.shape[0], : depth.shape[1]].astype(np.float64)
    cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1) * depth[..., None]
    return cam @ T_wc[:3, :3].T + T_wc[:3, 3]


def gt_results(fov_circle: bool = False) -> list[FrameResult]:
    """FrameResults of a 3-frame moving-camera clip built from its ground truth (confidence 3). With `fov_circle`,
    pixels outside a scope's image circle have NaN depth and confidence 0, as the online loop leaves them."""
    cfg = SyntheticConfig(
        num_frames=3, width=W, height=H, distortion=False, rig="rectified", instrument=False,
        texture_face_px=32, vessel_trees=2, rotation_deg=15.0, speed_mm_s=60.0, fps=2.0,
    )  # fmt: skip
    clip = generate(cfg)
    v, u = np.mgrid[:H, :W]
    fov = (u - W / 2) ** 2 + (v - H / 2) ** 2 < (0.45 * W) ** 2 if fov_circle else np.ones((H, W), bool)
    results = []
    for i in range(len(clip)):
        depth = np.where(fov, clip.depth[i], np.nan).astype(np.float32)
        results.append(
            FrameResult(
                index=i,
                pts3d_world=pointmap(depth.astype(np.float64), clip.K, clip.T_wc[i]).astype(np.float32),
                conf=np.where(fov, 3.0, 0.0).astype(np.float32),
                depth=depth,
                K=clip.K,
                T_wc=clip.T_wc[i],
                image=clip.left[i],
                fov=fov if fov_circle else None,
            )
        )
    return results


def write_folder(results, out, **kw) -> dict:
    """Write `results` with a ResultWriter (stride 2, no preview, 25 fps); returns its meta."""
    writer = ResultWriter(out, conf_thresh=1.5, ply_stride=2, preview=False, fps=25.0, **kw)
    for r in results:
        writer.add(r)
    return writer.close()


def noise_frames(folder: Path, n: int, seed: int = 0) -> Path:
    """`folder` filled with n random 80x64 PNG frames (000.png, ...): an input for the reconstruct CLI."""
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    for i in range(n):
        cv2.imwrite(str(folder / f"{i:03d}.png"), rng.integers(0, 255, (64, 80, 3), dtype=np.uint8))
    return folder
