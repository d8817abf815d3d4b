"""The DUSt3R backbone (`dust3r.*`): shared ViT encoder, two cross-attending decoders, two DPT heads."""

from __future__ import annotations

from contextlib import nullcontext

import torch
from torch import nn

from endo3r.model.blocks import LN_EPS, Block, DecoderBlock, PatchEmbed
from endo3r.model.config import ModelConfig
from endo3r.model.dpt import DPTHead
from endo3r.model.postprocess import postprocess
from endo3r.model.rope import token_positions


class DUSt3R(nn.Module):
    """Asymmetric CroCo stereo network with the public 512-DPT checkpoint layout (1009 state-dict entries).

    Images are (B, 3, H, W) normalised to [-1, 1]; H, W multiples of the patch size.
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        ce, cd = cfg.enc_embed_dim, cfg.dec_embed_dim
        # Registration order = checkpoint key order (note dec_norm before dec_blocks2).
        # CroCo pretraining leftover, kept for the checkpoint layout; never used, so frozen (plain DDP needs that)
        self.mask_token = nn.Parameter(torch.zeros(1, 1, cd), requires_grad=False)
        self.patch_embed = PatchEmbed(cfg.patch_size, ce)
        self.enc_blocks = nn.ModuleList(
            [Block(ce, cfg.enc_num_heads, cfg.mlp_ratio, cfg.rope_base) for _ in range(cfg.enc_depth)]
        )
        self.enc_norm = nn.LayerNorm(ce, eps=LN_EPS)
        self.decoder_embed = nn.Linear(ce, cd)
        self.dec_blocks = nn.ModuleList(
            [DecoderBlock(cd, cfg.dec_num_heads, cfg.mlp_ratio, cfg.rope_base) for _ in range(cfg.dec_depth)]
        )
        self.dec_norm = nn.LayerNorm(cd, eps=LN_EPS)
        self.dec_blocks2 = nn.ModuleList(
            [DecoderBlock(cd, cfg.dec_num_heads, cfg.mlp_ratio, cfg.rope_base) for _ in range(cfg.dec_depth)]
        )
        dims = [ce, cd, cd, cd]
        self.downstream_head1 = DPTHead(cfg.head, dims, cfg.patch_size)
        self.downstream_head2 = DPTHead(cfg.head, dims, cfg.patch_size)

    def grid(self, image_size: tuple[int, int]) -> tuple[int, int]:
        """Token grid (h, w) of an (H, W) image."""
        return image_size[0] // self.cfg.patch_size, image_size[1] // self.cfg.patch_size

    def encode(self, img: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """img (B, 3, H, W) -> tokens (B, N, enc_dim) after enc_norm, positions (B, N, 2)."""
        x = self.patch_embed(img)
        pos = token_positions(*self.grid(img.shape[-2:]), batch=img.shape[0], device=img.device)
        for blk in self.enc_blocks:
            x = blk(x, pos)
        return self.enc_norm(x), pos

    def decode(self, f1, pos1, f2, pos2) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """Run both decoders in lockstep: block k of each view sees the other view's output of block k-1.

        Args:
            f1, f2: (B, N, enc_dim) encoder-space tokens of view 1 (reference) and view 2 (target).
            pos1, pos2: (B, N, 2) token positions.

        Returns:
            For each view the list [input tokens, block 1 .. block L outputs] (L+1 entries), the last after dec_norm.
        """
        out1, out2 = [f1], [f2]
        x1, x2 = self.decoder_embed(f1), self.decoder_embed(f2)
        for blk1, blk2 in zip(self.dec_blocks, self.dec_blocks2, strict=True):
            x1, x2 = blk1(x1, x2, pos1, pos2), blk2(x2, x1, pos2, pos1)
            out1.append(x1)
            out2.append(x2)
        out1[-1], out2[-1] = self.dec_norm(out1[-1]), self.dec_norm(out2[-1])
        return out1, out2

    def head(self, which: int, tokens: list[torch.Tensor], image_size: tuple[int, int]):
        """DPT head `which` (1 or 2) in fp32 with autocast off -> pts3d (B, H, W, 3), conf (B, H, W)."""
        head = self.downstream_head1 if which == 1 else self.downstream_head2
        dev = tokens[0].device.type
        # a device type without autocast (meta, used by the device-placement tests) cannot even disable it
        no_amp = (
            torch.autocast(device_type=dev, enabled=False) if torch.amp.is_autocast_available(dev) else nullcontext()
        )
        with no_amp:
            return postprocess(head([t.float() for t in tokens], image_size))

    def forward(self, img1: torch.Tensor, img2: torch.Tensor) -> tuple[dict, dict]:
        """Pairwise DUSt3R: view 1 pointmap in its camera, view 2 pointmap in view 1's camera.

        Returns:
            ({'pts3d' (B,H,W,3), 'conf' (B,H,W)}, {'pts3d_in_other_view', 'conf'}).
        """
        if img1.shape == img2.shape:  # one encoder batch for both views
            f, pos = self.encode(torch.cat([img1, img2]))
            (f1, f2), (pos1, pos2) = f.chunk(2), pos.chunk(2)
        else:
            (f1, pos1), (f2, pos2) = self.encode(img1), self.encode(img2)
        d1, d2 = self.decode(f1, pos1, f2, pos2)
        p1, c1 = self.head(1, d1, img1.shape[-2:])
        p2, c2 = self.head(2, d2, img2.shape[-2:])
        return {"pts3d": p1, "conf": c1}, {"pts3d_in_other_view": p2, "conf": c2}
