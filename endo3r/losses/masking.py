"""Masking helpers shared by the loss terms: picking supervised samples and NaN-free masked means."""

from __future__ import annotations

import torch

__all__ = ["graph_zero", "masked_mean", "sample_mask"]


def graph_zero(*tensors: torch.Tensor) -> torch.Tensor:
    """An exact scalar 0 attached to the graph of `tensors`, so backward runs and every input gets a zero grad.

    Args:
        *tensors: prediction tensors (any shape).

    Returns:
        () tensor equal to 0.
    """
    out = tensors[0].new_zeros(())
    for t in tensors:
        # the sum of zeros, not 0 * t.sum(): 0 * inf would be NaN if the network ever produced an inf
        out = out + (t * 0.0).nan_to_num(0.0, 0.0, 0.0).sum()
    return out


def masked_mean(values: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean of `values` over `mask`, exactly 0 (and NaN-free in backward) when the mask is empty.

    Masked-out entries are replaced before the sum, so a NaN or inf there never reaches the result; the gradient
    stays finite as long as the ops that produced `values` have finite derivatives there, which is why the terms
    substitute safe inputs (z = 1, zero flow) at invalid pixels before any division.

    Args:
        values: (...) per-element losses.
        mask: (...) bool, same shape.

    Returns:
        mean () and count () (int64).
    """
    n = mask.sum()
    total = torch.where(mask, values, torch.zeros_like(values)).sum()
    return total / n.clamp_min(1).to(values.dtype), n


def sample_mask(flags, batch_size: int, device: torch.device, name: str) -> torch.Tensor:
    """Per-sample supervision flags as a (B,) bool tensor.

    Args:
        flags: (B,) bool tensor, list of bools, or None (all samples supervised).
        batch_size: B.
        device: device of the result.
        name: the flag's name for error messages (e.g. "sup.flow").

    Returns:
        (B,) bool tensor.
    """
    if flags is None:
        return torch.ones(batch_size, dtype=torch.bool, device=device)
    m = torch.as_tensor(flags, device=device)
    if m.shape != (batch_size,):
        raise ValueError(f"{name} must have shape ({batch_size},), got {tuple(m.shape)}")
    return m.bool()
