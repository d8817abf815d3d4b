"""DUSt3R output activations: depth_mode ('exp', -inf, inf) for xyz, conf_mode ('exp', 1, inf)."""

from __future__ import annotations

import torch


def postprocess(out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Map the raw head output to a pointmap and a confidence.

    Args:
        out: (B, 4, H, W) raw head output.

    Returns:
        pts3d (B, H, W, 3) = xyz / |xyz| * expm1(|xyz|) (direction kept, norm through exp - 1), and
        conf (B, H, W) = 1 + exp(c) (> 1).
    """
    fmap = out.permute(0, 2, 3, 1)
    xyz = fmap[..., :3]
    d = xyz.norm(dim=-1, keepdim=True)
    pts3d = xyz / d.clamp_min(1e-8) * torch.expm1(d)
    conf = 1 + fmap[..., 3].exp()
    return pts3d, conf
