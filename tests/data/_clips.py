"""The small synthetic clips the adapter and layout tests share (not a test module)."""

import numpy as np

from endo3r.data.synthetic import SyntheticConfig, generate

H, W, T = 96, 128, 5


def make_clip(seed: int, rig: str = "raw"):
    """A T-frame H x W clip with a cheap texture; `rig="rectified"` for the layouts that need a rectified pair."""
    return generate(
        SyntheticConfig(num_frames=T, width=W, height=H, texture_face_px=64, vessel_trees=8, seed=seed, rig=rig)
    )


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return float(10 * np.log10(255.0**2 / max(mse, 1e-12)))
