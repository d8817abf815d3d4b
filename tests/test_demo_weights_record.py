"""The shipped demo weights record the principal point they run with, and were re-recorded without retraining."""

import hashlib

import torch

from endo3r.demo import demo_weights_path

TRAINED_DIGEST = "c55e880ef274bcd3c8288877a99311f4609c75baba42c50a69583e604e35abb6"
"""sha256 of the tensors `make demo-weights` trained (names, dtypes, shapes, bytes in name order), taken before the
file was re-recorded with `principal_point` (the weights never fitted a camera: exp=demo trains L_conf alone)."""


def _tensors_digest(sd: dict[str, torch.Tensor]) -> str:
    h = hashlib.sha256()
    for k in sorted(sd):
        v = sd[k].contiguous()
        h.update(f"{k}|{v.dtype}|{tuple(v.shape)}".encode())
        h.update(v.view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def test_the_shipped_demo_weights_are_the_trained_ones_recorded_at_pixel_centre():
    from endo3r.model.checkpoint import read_checkpoint

    ckpt = read_checkpoint(demo_weights_path())
    assert ckpt.principal_point == "pixel_centre"
    # a retrain (`make demo-weights`) changes the tensors: take the new digest from its file then
    assert _tensors_digest(ckpt.state_dict) == TRAINED_DIGEST
