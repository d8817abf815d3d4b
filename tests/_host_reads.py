"""Shared by the tests that count host reads: a fully supervised clip batch, and a counter of the tensor reads
that wait for the device (each one a host-device synchronisation on a GPU)."""

from __future__ import annotations

import traceback

import torch

HOST_READS = ("__bool__", "item", "tolist", "numpy", "__float__", "__int__", "cpu")
"""Every way a tensor's value reaches the host."""


def plane_clip_batch(B: int = 2, T: int = 3, h: int = 32, w: int = 48, seed: int = 0) -> dict:
    """A contract-shaped batch with every term supervised on every clip: a fronto-parallel plane 80 mm away, a
    static camera, calibrated K."""
    K = torch.tensor([[40.0, 0, w / 2], [0, 40.0, h / 2], [0, 0, 1]]).expand(B, 3, 3).clone()
    g = torch.Generator().manual_seed(seed)
    return {
        "rgb": torch.rand(B, T, 3, h, w, generator=g) * 2 - 1,
        "K": K,
        "T_wc": torch.eye(4).expand(B, T, 4, 4).clone(),
        "depth": torch.full((B, T, h, w), 80.0),
        "depth_valid": torch.ones(B, T, h, w, dtype=torch.bool),
        "flow_fwd": torch.zeros(B, T - 1, 2, h, w),
        "flow_valid": torch.ones(B, T - 1, h, w, dtype=torch.bool),
        "depth_pseudo": torch.rand(B, T, h, w, generator=g) + 0.5,
        "depth_pseudo_valid": torch.ones(B, T, h, w, dtype=torch.bool),
        "sup": {k: torch.ones(B, dtype=torch.bool) for k in ("conf", "flow", "depth", "metric")},
        "meta": [{"dataset": "plane", "sequence": f"s{b}", "frames": list(range(T))} for b in range(B)],
    }


def count_located_reads(monkeypatch, names=HOST_READS) -> list[tuple[str, str]]:
    """Patch `torch.Tensor`'s `names` (for the test's duration) to note each call as (name, the endo3r file that
    made it, relative to endo3r/, or 'elsewhere'); returns the list they are appended to."""
    reads: list[tuple[str, str]] = []
    for name in names:
        real = getattr(torch.Tensor, name)

        def counted(self, *args, _real=real, _name=name, **kwargs):
            ours = [f.filename for f in traceback.extract_stack()[:-1] if "/endo3r/" in f.filename]
            reads.append((_name, ours[-1].split("/endo3r/", 1)[1] if ours else "elsewhere"))
            return _real(self, *args, **kwargs)

        monkeypatch.setattr(torch.Tensor, name, counted)
    return reads
