"""2D rotary position embedding (RoPE, base 100) on (row, col) token positions, as in CroCo/DUSt3R.

The cos/sin tables depend only on the positions, the head dim, the base and the dtype, and one frame uses the
same positions in every attention layer (144 calls per frame at the full config), so they are computed once per
positions tensor and kept in a small LRU cache. `token_positions` returns one cached tensor per grid, so the
tables are also shared across frames. While `torch.compile` traces, the cache is bypassed (see `_rope_tables`).
"""

from __future__ import annotations

import functools
from collections import OrderedDict

import torch

_TABLE_CACHE_SIZE = 32
_tables: OrderedDict[tuple, tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = OrderedDict()


@functools.lru_cache(maxsize=16)
def _grid_positions(h: int, w: int, device: torch.device) -> torch.Tensor:
    ys, xs = torch.meshgrid(torch.arange(h, device=device), torch.arange(w, device=device), indexing="ij")
    return torch.stack([ys.reshape(-1), xs.reshape(-1)], dim=-1)[None]


def token_positions(h: int, w: int, batch: int = 1, device: torch.device | None = None) -> torch.Tensor:
    """Integer (row, col) of each token of an h x w grid, flattened row-major.

    The result is a broadcast view of one cached tensor per (h, w, device): treat it as read-only.

    Returns:
        (batch, h*w, 2) long tensor; [..., 0] = row y, [..., 1] = column x.
    """
    dev = torch.device(device if device is not None else "cpu")
    # While compiling the grid is traced inline (dynamo would ignore the lru_cache wrapper anyway, with a warning).
    grid = _grid_positions.__wrapped__ if torch.compiler.is_compiling() else _grid_positions
    return grid(h, w, dev).expand(batch, -1, -1)


def _half_tables(pos: torch.Tensor, d: int, base: float, adt: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
    """cos, sin (B, 1, N, d/2) of the angles pos * base^(-2i/d) for one rotated half of width d."""
    inv_freq = base ** (-torch.arange(0, d, 2, device=pos.device, dtype=adt) / d)  # (d/2,)
    angle = pos.to(adt)[..., None] * inv_freq  # (B, N, d/2)
    return angle.cos()[:, None], angle.sin()[:, None]


def _compute_tables(pos: torch.Tensor, d: int, base: float, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
    """Uncached full-width tables COS, SIN (B, 1, N, d) of `pos` (B, N, 2)."""
    # Angles in at least fp32 even under bf16 autocast: large positions times low frequencies lose precision.
    adt = torch.promote_types(dtype, torch.float32)
    half = d // 2
    cy, sy = _half_tables(pos[..., 0], half, base, adt)
    cx, sx = _half_tables(pos[..., 1], half, base, adt)
    cos = torch.cat([cy, cy, cx, cx], dim=-1).to(dtype)
    sin = torch.cat([-sy, sy, -sx, sx], dim=-1).to(dtype)
    return cos, sin


def _rope_tables(pos: torch.Tensor, d: int, base: float, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
    """Full-width tables COS, SIN (B, 1, N, d) with x_rot = x * COS + swap(x) * SIN (see `apply_rope2d`)."""
    if torch.compiler.is_compiling():
        # Under torch.compile the tables are traced inline: a lookup keyed by data_ptr() breaks the graph, and
        # under CUDA graphs (reduce-overhead) a cached table would be a graph output that the next replay
        # overwrites. Inside a compiled graph the few table ops are fused or constant-folded anyway.
        return _compute_tables(pos, d, base, dtype)
    # Identity of the positions (storage, layout, in-place version) + everything the values depend on. The cache
    # holds a reference to `pos`, so its storage cannot be freed and reused by other positions while cached.
    key = (pos.data_ptr(), tuple(pos.shape), pos.stride(), pos._version, pos.device, d, float(base), dtype)
    hit = _tables.get(key)
    if hit is not None:
        _tables.move_to_end(key)
        return hit[1], hit[2]
    cos, sin = _compute_tables(pos, d, base, dtype)
    _tables[key] = (pos, cos, sin)
    if len(_tables) > _TABLE_CACHE_SIZE:
        _tables.popitem(last=False)
    return cos, sin


def apply_rope2d(x: torch.Tensor, pos: torch.Tensor, base: float = 100.0) -> torch.Tensor:
    """Apply 2D RoPE: the first half of each head's channels rotates with the row, the second with the column.

    Inside each half of width D/2, channel i rotates with channel i + D/4 by the angle pos * base^(-4i/D).

    Args:
        x: (B, heads, N, D) queries or keys, D a multiple of 4.
        pos: (B, N, 2) integer (row, col) positions (batch 1 broadcasts).
        base: base frequency.

    Returns:
        (B, heads, N, D) rotated tensor, same dtype.
    """
    d = x.shape[-1]
    if d % 4:
        raise ValueError(f"2D RoPE needs a head dim that is a multiple of 4, got {d}")
    if pos.ndim != 3 or pos.shape[1:] != (x.shape[2], 2) or pos.shape[0] not in (1, x.shape[0]):
        raise ValueError(f"positions {tuple(pos.shape)} do not match tokens {tuple(x.shape)}")
    cos, sin = _rope_tables(pos, d, base, x.dtype)
    # swap the two quarters inside each half: [a, b | c, e] -> [b, a | e, c]
    swapped = x.unflatten(-1, (2, 2, d // 4)).flip(-2).flatten(-3)
    return x * cos + swapped * sin
