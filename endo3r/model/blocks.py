"""Transformer blocks of the CroCo/DUSt3R family: RoPE self-/cross-attention, MLP, encoder and decoder blocks.

Parameter names (`qkv`, `proj`, `projq/k/v`, `norm1/2/3`, `norm_y`, `mlp.fc1/fc2`) follow the public checkpoints.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from endo3r.model.rope import apply_rope2d

LN_EPS = 1e-6  # every CroCo/DUSt3R LayerNorm


class Mlp(nn.Module):
    """fc1 -> GELU (erf) -> fc2."""

    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


def _split_heads(x: torch.Tensor, heads: int) -> torch.Tensor:
    b, n, c = x.shape
    return x.reshape(b, n, heads, c // heads).transpose(1, 2)  # (B, heads, N, D)


def _merge_heads(x: torch.Tensor) -> torch.Tensor:
    b, h, n, d = x.shape
    return x.transpose(1, 2).reshape(b, n, h * d)


class SelfAttention(nn.Module):
    """Multi-head self-attention with a fused qkv projection and optional 2D RoPE on q and k."""

    def __init__(self, dim: int, num_heads: int, rope_base: float | None = 100.0):
        super().__init__()
        self.num_heads = num_heads
        self.rope_base = rope_base
        self.qkv = nn.Linear(dim, dim * 3)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor, pos: torch.Tensor | None) -> torch.Tensor:
        """x (B, N, C), pos (B, N, 2) or None -> (B, N, C)."""
        b, n, c = x.shape
        # qkv rows are [q | k | v], heads contiguous inside each: (B, N, 3, heads, D).
        q, k, v = self.qkv(x).reshape(b, n, 3, self.num_heads, c // self.num_heads).permute(2, 0, 3, 1, 4)
        if self.rope_base is not None and pos is not None:
            q, k = apply_rope2d(q, pos, self.rope_base), apply_rope2d(k, pos, self.rope_base)
        return self.proj(_merge_heads(F.scaled_dot_product_attention(q, k, v)))


class CrossAttention(nn.Module):
    """Multi-head cross-attention (separate projq/projk/projv) with 2D RoPE: q at the query view's positions."""

    def __init__(self, dim: int, num_heads: int, rope_base: float | None = 100.0):
        super().__init__()
        self.num_heads = num_heads
        self.rope_base = rope_base
        self.projq = nn.Linear(dim, dim)
        self.projk = nn.Linear(dim, dim)
        self.projv = nn.Linear(dim, dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, query, key, value, qpos, kpos) -> torch.Tensor:
        """query (B, N, C), key/value (B, M, C), qpos (B, N, 2), kpos (B, M, 2) -> (B, N, C)."""
        q = _split_heads(self.projq(query), self.num_heads)
        k = _split_heads(self.projk(key), self.num_heads)
        v = _split_heads(self.projv(value), self.num_heads)
        if self.rope_base is not None:
            q, k = apply_rope2d(q, qpos, self.rope_base), apply_rope2d(k, kpos, self.rope_base)
        return self.proj(_merge_heads(F.scaled_dot_product_attention(q, k, v)))


class Block(nn.Module):
    """Pre-norm ViT block: x += attn(norm1(x)); x += mlp(norm2(x))."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float = 4.0, rope_base: float | None = 100.0):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=LN_EPS)
        self.attn = SelfAttention(dim, num_heads, rope_base)
        self.norm2 = nn.LayerNorm(dim, eps=LN_EPS)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))

    def forward(self, x: torch.Tensor, pos: torch.Tensor | None = None) -> torch.Tensor:
        x = x + self.attn(self.norm1(x), pos)
        return x + self.mlp(self.norm2(x))


class DecoderBlock(nn.Module):
    """Decoder block: self-attention, cross-attention to the other view (normed by norm_y), MLP; all pre-norm."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float = 4.0, rope_base: float | None = 100.0):
        super().__init__()
        # Registration order = checkpoint key order.
        self.norm1 = nn.LayerNorm(dim, eps=LN_EPS)
        self.attn = SelfAttention(dim, num_heads, rope_base)
        self.cross_attn = CrossAttention(dim, num_heads, rope_base)
        self.norm2 = nn.LayerNorm(dim, eps=LN_EPS)
        self.norm3 = nn.LayerNorm(dim, eps=LN_EPS)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.norm_y = nn.LayerNorm(dim, eps=LN_EPS)

    def forward(self, x, y, xpos, ypos) -> torch.Tensor:
        """x (B, N, C) own tokens, y (B, M, C) other view's tokens -> updated x (B, N, C)."""
        x = x + self.attn(self.norm1(x), xpos)
        y_n = self.norm_y(y)
        x = x + self.cross_attn(self.norm2(x), y_n, y_n, xpos, ypos)
        return x + self.mlp(self.norm3(x))


class PatchEmbed(nn.Module):
    """Conv patchify (kernel = stride = patch) to row-major tokens with their grid positions."""

    def __init__(self, patch_size: int, embed_dim: int, in_chans: int = 3):
        super().__init__()
        self.patch_size = patch_size
        self.proj = nn.Conv2d(in_chans, embed_dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, C_in, H, W), H and W multiples of the patch -> tokens (B, H/p * W/p, embed_dim)."""
        h, w = x.shape[-2:]
        if h % self.patch_size or w % self.patch_size:
            raise ValueError(f"image size {h}x{w} is not a multiple of the patch size {self.patch_size}")
        return self.proj(x).flatten(2).transpose(1, 2)
