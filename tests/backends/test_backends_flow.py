"""Optical flow: DIS accuracy and occlusion masks on a layered scene, fb test, RAFT loading from a real file."""

import numpy as np
import pytest
import torch
from backend_scenes import make_flow_scene

from endo3r.backends import WeightsNotFoundError
from endo3r.backends.optical_flow import fb_consistency, make_flow_backend


def test_dis_epe_and_occlusion_mask_on_layered_scene():
    scene = make_flow_scene()
    fwd, bwd, valid_fwd, valid_bwd = make_flow_backend("dis").pair(scene.img0, scene.img1)
    assert fwd.shape == (256, 320, 2) and fwd.dtype == np.float32 and valid_fwd.dtype == bool
    epe = np.linalg.norm(fwd - scene.flow, axis=-1)
    caught = (~valid_fwd[scene.occluded]).mean()
    print(f"DIS EPE unoccluded {epe[~scene.occluded].mean():.3f} px, occlusions caught {caught:.3f}")
    assert epe[~scene.occluded].mean() < 1.5
    assert caught > 0.7
    assert valid_fwd[~scene.occluded].mean() > 0.9
    # __call__ is the forward half of pair.
    np.testing.assert_allclose(make_flow_backend("dis")(scene.img0, scene.img1), fwd, atol=1e-5)


def test_fb_consistency_analytic():
    h, w = 40, 50
    fwd = np.zeros((h, w, 2), np.float32)
    fwd[..., 0] = 3.0
    bwd = -fwd
    v = fb_consistency(fwd, bwd)
    # Consistent everywhere except where x + 3 leaves the image.
    assert v[:, : w - 3].all() and not v[:, w - 3 :].any()
    bad = bwd.copy()
    bad[10:20, 20:30] = (3.0, 0.0)  # inconsistent patch in frame 1, seen from frame-0 x in 17..26
    v2 = fb_consistency(fwd, bad)
    assert not v2[12:18, 18:26].any() and v2[30:, :40].all()
    with pytest.raises(ValueError, match="H, W, 2"):
        fb_consistency(fwd[..., :1], bwd)


@pytest.fixture(scope="module")
def raft_small_file(tmp_path_factory):
    from torchvision.models.optical_flow import raft_small

    torch.manual_seed(0)
    model = raft_small(weights=None)
    path = tmp_path_factory.mktemp("raft") / "raft_small_random.pth"
    torch.save(model.state_dict(), path)
    return path, model


@pytest.mark.parametrize("size", [(64, 80), (60, 78), (128, 144)])
def test_raft_loads_state_dict_file_and_runs(raft_small_file, size):
    path, ref_model = raft_small_file
    be = make_flow_backend("raft", model="raft_small", weights=str(path), num_flow_updates=12)
    for (k, a), b in zip(ref_model.state_dict().items(), be.model.state_dict().values()):
        assert torch.equal(a, b), k
    rng = np.random.default_rng(0)
    h, w = size
    img0 = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
    img1 = np.roll(img0, 2, axis=1)
    pr = be.pair(img0, img1)
    assert pr.fwd.shape == (h, w, 2) and pr.bwd.shape == (h, w, 2) and pr.valid_fwd.shape == (h, w)
    assert np.isfinite(pr.fwd).all()
    # Same numbers as calling torchvision directly on the [-1, 1] normalised, padded input.
    if size == (128, 144):  # no padding needed at this size
        t0 = torch.from_numpy(img0).permute(2, 0, 1)[None].float() / 127.5 - 1
        t1 = torch.from_numpy(img1).permute(2, 0, 1)[None].float() / 127.5 - 1
        with torch.inference_mode():
            ref = ref_model.eval()(t0, t1, num_flow_updates=12)[-1][0].permute(1, 2, 0).numpy()
        np.testing.assert_allclose(pr.fwd, ref, atol=1e-4)


def test_raft_missing_or_wrong_weights(tmp_path):
    with pytest.raises(WeightsNotFoundError, match="raft_large_C_T_SKHT_V2.pth"):
        make_flow_backend("raft", weights=str(tmp_path / "raft_large_C_T_SKHT_V2.pth"))
    with pytest.raises(WeightsNotFoundError, match=r"RAFT \(raft_large\) state_dict: no weights file given"):
        make_flow_backend("raft", weights="")
    bogus = tmp_path / "bogus.pth"
    torch.save({"x": torch.zeros(1)}, bogus)
    with pytest.raises(ValueError, match="not a raft_small state_dict"):
        make_flow_backend("raft", model="raft_small", weights=str(bogus))
    with pytest.raises(ValueError, match="backend"):
        make_flow_backend("farneback")
