"""The TorchScript stereo backend judges the disparity sign until the first frame with enough support, then never:
a wrong convention still fails on that frame, and a run of many frames runs the check's heavy part once."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from endo3r.backends import stereo_depth
from endo3r.backends.stereo_depth import make_stereo_backend

H, W = 24, 32
FOCAL, BASELINE = 100.0, 5.0
DISP = 8.0


class ColourDisparity(torch.nn.Module):
    """Disparity +8 px where the left view is green, -8 px where it is red, 0 on black (nothing to judge)."""

    def __init__(self, disparity: float):
        super().__init__()
        self.disparity = disparity

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        return self.disparity * (left[:, 1:2] - left[:, 0:1]) + 0.0 * right[:, :1]


@pytest.fixture(scope="module")
def colour_net(tmp_path_factory) -> str:
    path = tmp_path_factory.mktemp("net") / "colour.pt"
    torch.jit.save(torch.jit.script(ColourDisparity(DISP)), str(path))
    return str(path)


def _frame(rgb: tuple[int, int, int]) -> np.ndarray:
    return np.broadcast_to(np.array(rgb, np.uint8), (H, W, 3)).copy()


BLACK, GREEN, RED = _frame((0, 0, 0)), _frame((0, 255, 0)), _frame((255, 0, 0))


@pytest.fixture
def judged(monkeypatch) -> list[bool]:
    """What each call of the sign check returned (True: the frame was judged), in order."""
    calls = []
    real = stereo_depth.check_disparity_sign

    def counted(*args, **kwargs):
        calls.append(real(*args, **kwargs))
        return calls[-1]

    monkeypatch.setattr(stereo_depth, "check_disparity_sign", counted)
    return calls


def test_a_wrong_sign_is_caught_on_the_first_judged_frame(colour_net, judged):
    be = make_stereo_backend("torchscript", weights=colour_net, pad_multiple=8)
    for _ in range(2):  # blank frames: too little support to say anything
        res = be(BLACK, BLACK, FOCAL, BASELINE)
        assert not res.valid.any()
    with pytest.raises(ValueError, match=r"100% .* negative.*torchscript\.disparity_sign=-1 \(it is 1\)"):
        be(RED, RED, FOCAL, BASELINE)
    assert judged == [False, False]  # the third call raised


def test_many_frames_run_the_check_once_it_has_judged(colour_net, judged):
    be = make_stereo_backend("torchscript", weights=colour_net, pad_multiple=8)
    be(BLACK, BLACK, FOCAL, BASELINE)
    res = be(GREEN, GREEN, FOCAL, BASELINE)  # the first judged frame: right sign
    np.testing.assert_allclose(res.depth_mm, FOCAL * BASELINE / DISP, rtol=1e-6)
    for _ in range(6):
        assert be(GREEN, GREEN, FOCAL, BASELINE).valid.all()
    # a later frame the check would flag (a hard frame with mostly negative disparities) no longer stops the run:
    # its pixels are simply invalid
    assert not be(RED, RED, FOCAL, BASELINE).valid.any()
    assert judged == [False, True]
    with pytest.raises(ValueError, match="negative"):  # the same frame on its own is what the check rejects
        stereo_depth.check_disparity_sign(-DISP * np.ones((H, W)), None, "x")
