"""Stage `stereo_depth` with `scale`: matched on the raw frames rectified at s x the working size, written at the
working size; scale 1 is the working-resolution pair's depth exactly as before."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from endo3r.backends.h5io import FramesH5
from endo3r.backends.stereo_depth import ReduceParams
from endo3r.data import open_dataset
from endo3r.data.synthetic import SyntheticConfig, generate, save_npz
from pipeline import UnitContext, UpstreamUnit
from stages import rectify, stereo_depth
from stages.stereo_depth import build_backend

W, H, FRAMES = 80, 64, 3
LOG = logging.getLogger(__name__)


def _run(stage, params, out_dir, inputs, runtime=None) -> UpstreamUnit:
    out_dir.mkdir(parents=True)
    ctx = UnitContext("synthetic", "unit", params, runtime, out_dir, inputs, LOG)
    info = stage.run_unit(ctx)
    return UpstreamUnit(dir=out_dir, files={p.name: p for p in out_dir.iterdir()}, info=info)


def _prepared(root, rig: str, width: int = 2 * W):
    cfg = SyntheticConfig(num_frames=FRAMES, width=width, height=2 * H, texture_face_px=96, vessel_trees=10, seed=5)
    save_npz(generate(SyntheticConfig(**{**cfg.__dict__, "rig": rig})), root / "raw" / "sequence_0005.npz")
    (seq,) = open_dataset("synthetic_npz", root / "raw", {})
    ups = {"raw": seq, "rectify": _run(rectify, rectify.Params(width=W, height=H), root / "rectify", {"raw": seq})}
    return seq, ups


@pytest.fixture(scope="module", params=["raw", "rectified", "rectified_wide"])
def prepared(request, tmp_path_factory):
    # rectified_wide: a 224x128 rectified pair (Hamlyn's pairs are wider than 5:4), centre-cropped by rectify and,
    # at scale 2, by the fine pairs alike (a fine view resized whole would sit off the working grid's rays)
    rig, width = ("rectified", 2 * W + 64) if request.param == "rectified_wide" else (request.param, 2 * W)
    return _prepared(tmp_path_factory.mktemp(f"scale_{request.param}"), rig, width)


def _depth(up: UpstreamUnit) -> tuple[np.ndarray, np.ndarray]:
    h5 = FramesH5(up.files["stereo_depth.h5"])
    return h5.read("depth_stereo").astype(np.float32), h5.read("valid")


def _abs_rel(depth, valid, gt, area):
    m = valid & (gt > 0) & area
    return float(np.mean(np.abs(depth[m] - gt[m]) / gt[m])), float(m.sum() / ((gt > 0) & area).sum())


def test_scale_two_writes_the_working_grid_and_beats_scale_one(prepared, tmp_path):
    seq, ups = prepared
    rect = FramesH5(ups["rectify"].files["rectify.h5"])
    gt, area = rect.read("depth_gt"), rect.read("valid_area", 0)
    assert rect.attrs["K"][0][0] == pytest.approx(rect.attrs["K"][1][1])  # square pixels, whatever the raw aspect
    one = _run(stereo_depth, stereo_depth.Params(), tmp_path / "s1", ups, stereo_depth.Runtime(threads=1))
    two = _run(stereo_depth, stereo_depth.Params(scale=2), tmp_path / "s2", ups, stereo_depth.Runtime(threads=2))
    d1, v1 = _depth(one)
    d2, v2 = _depth(two)
    assert d2.shape == v2.shape == (FRAMES, H, W)
    assert two.info["scale"] == 2 and two.info["n_frames"] == FRAMES
    assert not v2[:, ~area].any() and np.all(d2[~v2] == 0)
    (e1, c1), (e2, c2) = _abs_rel(d1, v1, gt, area), _abs_rel(d2, v2, gt, area)
    # Measured on these 160x128 clips (AbsRel, coverage): raw rig 0.264 -> 0.071, 0.76 -> 0.78; rectified rig
    # 0.344 -> 0.066, 0.75 -> 0.77.
    assert e2 < 0.5 * e1, (e1, e2)
    assert c2 > 0.9 * c1, (c1, c2)
    # Frames handed to the threads in any order come back in order: one thread gives the same file.
    serial = _run(stereo_depth, stereo_depth.Params(scale=2), tmp_path / "s2t1", ups, stereo_depth.Runtime(threads=1))
    np.testing.assert_array_equal(_depth(serial)[0], d2)


def test_scale_one_is_the_working_pair_matched_as_before(prepared, tmp_path):
    _, ups = prepared
    params = stereo_depth.Params()
    up = _run(stereo_depth, params, tmp_path / "s1", ups, stereo_depth.Runtime(threads=2))
    rect = FramesH5(ups["rectify"].files["rectify.h5"])
    backend = build_backend(params, stereo_depth.Runtime())
    f, B = float(rect.attrs["K"][0][0]), float(rect.attrs["baseline_mm"])
    depth, valid = _depth(up)
    assert "scale" not in up.info
    for t in range(FRAMES):
        res = backend(rect.read("left", t), rect.read("right", t), f, B, rect.read("valid_area", 0))
        np.testing.assert_array_equal(valid[t], res.valid)
        np.testing.assert_array_equal(depth[t], res.depth_mm.astype(np.float16).astype(np.float32))


def test_bad_scale_and_short_raw_are_refused(tmp_path):
    seq, ups = _prepared(tmp_path, "raw")
    with pytest.raises(ValueError, match="stages.stereo_depth.params.scale"):
        _run(stereo_depth, stereo_depth.Params(scale=0), tmp_path / "bad", ups, stereo_depth.Runtime(threads=1))
    bad = stereo_depth.Params(scale=2, reduce=ReduceParams(min_valid_fraction=0.0))
    with pytest.raises(ValueError, match="stages.stereo_depth.params.reduce"):
        _run(stereo_depth, bad, tmp_path / "bad_reduce", ups, stereo_depth.Runtime(threads=1))

    class Short:
        """The raw sequence with its last frame missing."""

        def __getattr__(self, name):
            return getattr(seq, name)

        def frames(self):
            return iter(list(seq.frames())[:-1])

    from endo3r.data.schema import DataError

    with pytest.raises(DataError, match="only 2 frames"):
        short = {**ups, "raw": Short()}
        _run(stereo_depth, stereo_depth.Params(scale=2), tmp_path / "short", short, stereo_depth.Runtime(threads=1))
