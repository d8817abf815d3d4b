"""Stage `rectify` on a distorted-lens (COLMAP fisheye) monocular sequence: depth is resampled nearest to the
pinhole view, so a depth step never gains an in-between depth that no surface has."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from endo3r.backends.h5io import FramesH5
from endo3r.data.schema import ColmapCamera, Frame, Sequence
from pipeline import UnitContext
from stages import rectify

LOG = logging.getLogger(__name__)


@dataclass
class _Seq(Sequence):
    items: list = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.items)

    def _iter_frames(self):
        yield from self.items


def test_undistorted_depth_is_resampled_nearest_never_blended(tmp_path):
    """The module docstring: lens frames are resampled to the pinhole view with images bilinear and depth nearest.
    A depth step (tool at 40 mm over tissue at 90 mm) must come out as 40 or 90 (or 0 where unknown), never an
    in-between depth that no surface has."""
    w, h = 160, 128
    cam = ColmapCamera(model="OPENCV_FISHEYE", width=w, height=h, params=(70.0, 70.0, 80.0, 64.0, 0.08, 0.01, 0.0, 0.0))
    K = np.array([[70.0, 0, 79.5], [0, 70.0, 63.5], [0, 0, 1]])
    rng = np.random.default_rng(0)
    image = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
    depth = np.full((h, w), 90.0, np.float32)
    depth[:, : w // 2 + 3] = 40.0
    seq = _Seq(dataset="t", id="fish", root=tmp_path, colmap_camera=cam,
               items=[Frame(index=0, image=image, K=K, depth_gt=depth)])  # fmt: skip
    out = tmp_path / "out"
    out.mkdir()
    ctx = UnitContext("t", "fish", rectify.Params(width=80, height=64, fov=False), None, out, {"raw": seq}, LOG)
    rectify.run_unit(ctx)
    d = FramesH5(out / "rectify.h5").read("depth_gt", 0)
    assert set(np.unique(d).tolist()) <= {0.0, 40.0, 90.0}, np.unique(d)[:10]
