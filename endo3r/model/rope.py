"""2D rotary position embedding (RoPE, base 100) on (row, col) token positions, as in CroCo/DUSt3R."""

from __future__ import annotations

import torch


def token_positions(h: int, w: int, batch: int = 1, device: torch.device | None = None) -> torch.Tensor:
    """Integer (row, col) of each token of an h x w grid, flattened row-major.

    Returns:
        (batch, h*w, 2) long tensor; [..., 0] = row y, [..., 1] = column x.
    """
    ys, xs = torch.meshgrid(torch.arange(h, device=device), torch.arange(w, device=device), indexing="ij")
    return torch.stack([ys.reshape(-1), xs.reshape(-1)], dim=-1)[None].expand(batch, -1, -1)


def _rotate_1d(x: torch.Tensor, pos: torch.Tensor, base: float) -> torch.Tensor:
    """Rotate channel i with channel i + D/2 by angle pos * base^(-2i/D).

    Args:
        x: (B, heads, N, D) with D even.
        pos: (B, N) positions.
    """
    d = x.shape[-1]
    # Angles in at least fp32 even under bf16 autocast: large positions times low frequencies lose precision.
    adt = torch.promote_types(x.dtype, torch.float32)
    inv_freq = base ** (-torch.arange(0, d, 2, device=x.device, dtype=adt) / d)  # (D/2,)
    angle = pos.to(adt)[..., None] * inv_freq  # (B, N, D/2)
    cos, sin = angle.cos()[:, None].to(x.dtype), angle.sin()[:, None].to(x.dtype)  # (B, 1, N, D/2)
    a, b = x[..., : d // 2], x[..., d // 2 :]
    return torch.cat([a * cos - b * sin, b * cos + a * sin], dim=-1)


def apply_rope2d(x: torch.Tensor, pos: torch.Tensor, base: float = 100.0) -> torch.Tensor:
    """Apply 2D RoPE: the first half of each head's channels rotates with the row, the second with the column.

    Args:
        x: (B, heads, N, D) queries or keys, D a multiple of 4.
        pos: (B, N, 2) integer (row, col) positions.
        base: base frequency.

    Returns:
        (B, heads, N, D) rotated tensor, same dtype.
    """
    d = x.shape[-1]
    if d % 4:
        raise ValueError(f"2D RoPE needs a head dim that is a multiple of 4, got {d}")
    if pos.ndim != 3 or pos.shape[1:] != (x.shape[2], 2):
        raise ValueError(f"positions {tuple(pos.shape)} do not match tokens {tuple(x.shape)}")
    pos = pos.expand(x.shape[0], -1, -1)
    y_half, x_half = x[..., : d // 2], x[..., d // 2 :]
    return torch.cat([_rotate_1d(y_half, pos[..., 0], base), _rotate_1d(x_half, pos[..., 1], base)], dim=-1)
