"""A calibrated camera (`intrinsics=`): carried through the crop and resize, used for every frame's PnP and depth.

The network is a stub returning a synthetic clip's ground-truth pointmap, built with an off-centre principal point
(as a real calibration has), which the Weiszfeld estimate (centred principal point) cannot represent.
"""

from types import SimpleNamespace

import cv2
import numpy as np
import pytest
from _gt_model import GroundTruthModel

from endo3r.backends.rectify import crop_intrinsics, scale_intrinsics
from endo3r.data.synthetic import SyntheticConfig, generate
from endo3r.evaluation.evaluate import main as evaluate_main
from endo3r.options import ReconstructorOptions, build_reconstructor
from endo3r.reconstruct import ReconstructConfig, Reconstructor, parse_options

H, W = 64, 80  # working size
K_WORK = np.array([[70.0, 0.0, 44.5], [0.0, 71.0, 28.0], [0.0, 0.0, 1.0]])  # principal point 4.5 / 4 px off centre


@pytest.fixture(scope="module")
def scene():
    clip = generate(SyntheticConfig(num_frames=5, width=W, height=H, rig="rectified", deformation_mm=0.0))
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    pts = []
    for z, T_wc in zip(clip.depth.astype(np.float64), clip.T_wc):
        cam = np.stack([(u - K_WORK[0, 2]) / K_WORK[0, 0] * z, (v - K_WORK[1, 2]) / K_WORK[1, 1] * z, z], -1)
        pts.append(cam @ T_wc[:3, :3].T + T_wc[:3, 3])
    # the "camera" delivers frames at 2x the working size; its calibration is at that size
    frames = [cv2.resize(f, (2 * W, 2 * H), interpolation=cv2.INTER_LINEAR) for f in clip.left]
    K_input = scale_intrinsics(K_WORK, (W, H), (2 * W, 2 * H))
    return SimpleNamespace(T_wc=clip.T_wc, pts=np.stack(pts).astype(np.float32), frames=frames, K_input=K_input)


def _run(scene, frames=None, **kwargs) -> list:
    rec = Reconstructor(GroundTruthModel(scene.pts), "append_all", flow=None, fov=False, **kwargs)
    try:
        return rec.run(scene.frames if frames is None else frames)
    finally:
        rec.close()


def _centre_error_mm(scene, results) -> float:
    return max(float(np.linalg.norm(r.T_wc[:3, 3] - scene.T_wc[r.index][:3, 3])) for r in results)


@pytest.mark.parametrize("pnp", [{}, {"backend": "gauss_newton"}], ids=["pycolmap", "gauss_newton"])
def test_given_intrinsics_reach_every_frame_and_fix_the_cameras(scene, pnp, monkeypatch):
    estimated = _run(scene, pnp=pnp)
    K = scene.K_input
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]

    def never(*args, **kwargs):
        raise AssertionError("the Weiszfeld focal must not run with given intrinsics")

    monkeypatch.setattr("endo3r.reconstruct.intrinsics_from_pointmap", never)
    given = _run(scene, pnp=pnp, intrinsics=[fx, fy, cx, cy])
    for r in given:
        np.testing.assert_allclose(r.K, K_WORK, atol=1e-9)  # input -> working size, pixel centres kept
    assert _centre_error_mm(scene, given) < 1e-4  # exact pointmaps, exact camera: PnP is exact (~1e-7 mm)
    # the estimate puts the principal point at the centre, so the same pointmaps give cameras millimetres off
    assert _centre_error_mm(scene, estimated) > 1.0
    # a 3x3 matrix is the same camera
    same = _run(scene, pnp=pnp, intrinsics=K)
    np.testing.assert_allclose(same[-1].T_wc, given[-1].T_wc, atol=1e-9)


def test_a_frame_of_another_size_is_refused_and_reset_remaps(scene):
    rec = Reconstructor(GroundTruthModel(scene.pts), "append_all", flow=None, fov=False, intrinsics=scene.K_input)
    rec.step(scene.frames[0])
    with pytest.raises(ValueError, match=r"frame 1: size 80x64 differs from the stream's first frame 160x128"):
        rec.step(cv2.resize(scene.frames[1], (W, H)))
    rec.reset()  # a new stream may come at another size: its first frame maps the intrinsics again
    results = rec.run([cv2.resize(f, (4 * W, 4 * H), interpolation=cv2.INTER_LINEAR) for f in scene.frames])
    np.testing.assert_allclose(results[0].K, crop_intrinsics(scene.K_input, (4 * W, 4 * H), (W, H)), atol=1e-9)


@pytest.mark.parametrize(
    "bad, match",
    [([1.0, 2.0, 3.0], r"expected \[fx, fy, cx, cy\] or a 3x3 matrix"), ([0.0, 70.0, 40.0, 32.0], "positive focal")],
)
def test_bad_intrinsics_are_refused(bad, match):
    with pytest.raises(ValueError, match=match):
        Reconstructor(GroundTruthModel(np.zeros((2, H, W, 3), np.float32)), "append_all", flow=None, intrinsics=bad)


def test_options_carry_intrinsics_and_evaluation_refuses_them(scene):
    opts = parse_options(ReconstructConfig, ["input=x.mp4", "intrinsics=[140.0,142.0,89.5,56.5]"], "t")
    assert opts.intrinsics == [140.0, 142.0, 89.5, 56.5]
    rec = build_reconstructor(GroundTruthModel(scene.pts), ReconstructorOptions(intrinsics=opts.intrinsics, fov=False))
    np.testing.assert_allclose(rec.intrinsics, scene.K_input)
    with pytest.raises(ValueError, match="intrinsics= is a reconstruct option"):
        evaluate_main(["dataset=synthetic", "random_init=true", "model=tiny", "intrinsics=[1,1,1,1]"])
