"""Stored flow is quantised by rounding to the nearest step: its error stays within half a step and is zero-mean, so
every flow read back from an .h5 carries no bias."""

from __future__ import annotations

import numpy as np

from endo3r.backends.h5io import FLOW_QUANTUM_PX, FramesH5, write_frames_h5


def test_quantised_flow_is_rounded_to_the_nearest_step(tmp_path):
    """h5io's docstring bounds the error quantising adds by half a step (0.016 px at 1/32 px) and says it is
    zero-mean; flooring would double the bound and bias every stored flow by -1/64 px."""
    rng = np.random.default_rng(0)
    flow = rng.uniform(-20, 20, (2, 16, 16, 2)).astype(np.float32)
    path = write_frames_h5(tmp_path / "f.h5", {"flow_fwd": flow}, quantum={"flow_fwd": FLOW_QUANTUM_PX})
    back = FramesH5(path).read("flow_fwd")
    err = back - flow
    assert np.abs(err).max() <= FLOW_QUANTUM_PX / 2 + 1e-3
    assert abs(float(err.mean())) < FLOW_QUANTUM_PX / 20
