"""`endo3r.reconstruct`'s intrinsics at the input resolution undo the centre crop and resize exactly (odd crops
too), and given intrinsics that cannot belong to the frame are a ValueError, not a silently wrong camera."""

from __future__ import annotations

import numpy as np
import pytest

from endo3r.backends.rectify import crop_intrinsics
from endo3r.reconstruct import FrameResult, _check_intrinsics


@pytest.mark.parametrize("input_hw", [(480, 641), (720, 540), (256, 320)])
def test_intrinsics_at_input_undoes_the_centre_crop_and_resize(input_hw):
    """FrameResult.intrinsics_at_input is what a user calibrates the raw video against: mapping it forward with the
    crop and resize fit_image applies (crop_intrinsics) must give back the model-resolution K exactly, principal
    point offset by the crop included (odd crops too)."""
    K_model = np.array([[250.0, 0.0, 161.3], [0.0, 251.0, 127.2], [0.0, 0.0, 1.0]])
    z = np.zeros((256, 320), np.float32)
    r = FrameResult(index=0, pts3d_world=np.zeros((256, 320, 3), np.float32), conf=z, depth=z, K=K_model,
                    T_wc=np.eye(4), image=np.zeros((256, 320, 3), np.uint8), input_hw=input_hw)  # fmt: skip
    K_in = r.intrinsics_at_input()
    h, w = input_hw
    np.testing.assert_allclose(crop_intrinsics(K_in, (w, h), (320, 256)), K_model, atol=1e-9)


@pytest.mark.parametrize(
    "K",
    [
        [[300.0, 0, 160.0], [0, 300.0, 300.0], [0, 0, 1]],  # cy below the 320x256 frame
        [[300.0, 0, 160.0], [0, 300.0, -2.0], [0, 0, 1]],  # cy above it
        [[5000.0, 0, 160.0], [0, 5000.0, 128.0], [0, 0, 1]],  # f > 10 x the longer side
    ],
)
def test_given_intrinsics_that_cannot_belong_to_the_frame_are_refused(K):
    """The docstring: a principal point outside the frame (either axis) or a focal beyond 0.1..10 x the longer side
    is a ValueError naming `intrinsics`, not a reconstruction with a silently wrong camera."""
    with pytest.raises(ValueError, match="intrinsics"):
        _check_intrinsics(np.asarray(K), (256, 320))
