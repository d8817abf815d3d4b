"""Endo3R / Spann3R network: the DUSt3R backbone plus the memory modules, and its online (streaming) loop.

State-dict layout = Spann3R / released Endo3R (1101 entries at the full config): `dust3r.*`, `value_encoder`,
`value_norm`, `value_out`, `pos_patch_embed`, `norm_q/k/v`, `attn_head_1/2`.

Each step decodes a pair (frame t-1 as the reference view, frame t as the target, with the memory read of t-1's
query). Frame t-1's output and its memory entry come from the reference branch of that step, frame t's query from
the target branch, as in Spann3R and the released code; the paper's Eq. 2 reads as if frame i's own decoder output
gave both. Only the last frame of a stream takes its output from a target branch (`forward`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import partial

import torch
from torch import nn

from endo3r.model.blocks import LN_EPS, Block, PatchEmbed
from endo3r.model.config import ModelConfig
from endo3r.model.dust3r import DUSt3R
from endo3r.model.memory import AppendAllMemory, FrameState, MemoryPolicy, memory_attention

COMPILE_MODES = ("default", "reduce-overhead", "max-autotune", "max-autotune-no-cudagraphs")
"""The `torch.compile` modes `Endo3R.compile_static` (the `compile=` option) takes."""


def _key_head(ce: int, cd: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(ce + cd, ce + cd), nn.GELU(), nn.Linear(ce + cd, ce))


@dataclass
class StreamState:
    """Everything the online loop carries from one frame to the next (one stream, one policy)."""

    policy: MemoryPolicy
    """Memory policy holding the key/value tokens."""
    next_index: int = 0
    """Index the next incoming frame will get."""
    feat: torch.Tensor | None = None
    """(B, N, enc_dim) encoder tokens of the last frame (reused as the next step's reference: encode once)."""
    pos: torch.Tensor | None = None
    """(B, N, 2) its token positions."""
    image: torch.Tensor | None = None
    """(B, H, W, 3) uint8 last frame (for the policy's FrameState), or None."""
    valid: torch.Tensor | None = None
    """(B, H, W) bool pixels of the last frame that see the scene (its field of view), or None for all."""
    query: torch.Tensor | None = None
    """(B, N, enc_dim) memory query for the next reference frame (attn_head_2 of the last step), or None."""
    last_target: dict | None = None
    """Target-branch prediction of the last frame ({'pts3d', 'conf'}), its only prediction until the next step."""
    extras: dict = field(default_factory=dict)
    """Free slot for callers."""


@dataclass
class StepOutput:
    """One step of the online loop: the final prediction of reference frame `index`, provisional one of index+1."""

    index: int
    """Reference frame index i."""
    pts3d: torch.Tensor
    """(B, H, W, 3) pointmap of frame i in frame-0 coordinates (reference branch, memory-fused)."""
    conf: torch.Tensor
    """(B, H, W) its confidence."""
    pts3d_next: torch.Tensor
    """(B, H, W, 3) pointmap of frame i+1 in frame-0 coordinates (target branch)."""
    conf_next: torch.Tensor
    """(B, H, W) its confidence."""


class Endo3R(nn.Module):
    """Spann3R-structured online reconstructor: DUSt3R backbone + spatial key/value memory.

    Images enter as (B, 3, H, W) floats normalised to [-1, 1] (`normalize_image`).
    """

    def __init__(self, cfg: ModelConfig | None = None):
        super().__init__()
        cfg = cfg or ModelConfig.full()
        self.cfg = cfg
        ce, cd = cfg.enc_embed_dim, cfg.dec_embed_dim
        self.dust3r = DUSt3R(cfg)
        # No RoPE in the value encoder (Spann3R mem_pos_enc=False).
        self.value_encoder = nn.ModuleList(
            [Block(ce, cfg.value_num_heads, cfg.mlp_ratio, rope_base=None) for _ in range(cfg.value_depth)]
        )
        self.value_norm = nn.LayerNorm(ce, eps=LN_EPS)
        self.value_out = nn.Linear(ce, ce)
        self.pos_patch_embed = PatchEmbed(cfg.patch_size, ce)
        # Spann3R's memory norms use the torch default eps (1e-5), unlike the CroCo blocks.
        self.norm_q = nn.LayerNorm(ce)
        self.norm_k = nn.LayerNorm(ce)
        self.norm_v = nn.LayerNorm(ce)
        self.attn_head_1 = _key_head(ce, cd)
        self.attn_head_2 = _key_head(ce, cd)
        self.mem_dropout = nn.Dropout(cfg.mem_dropout)

    # ---- memory modules ------------------------------------------------------------------------------------
    def encode_value(self, pts3d: torch.Tensor) -> torch.Tensor:
        """Value encoder: pts3d (B, H, W, 3) -> (B, N, enc_dim)."""
        x = self.pos_patch_embed(pts3d.permute(0, 3, 1, 2))
        for blk in self.value_encoder:
            x = blk(x)
        return self.value_out(self.value_norm(x))

    def reader(self):
        """The `MemoryReader` handed to policies: the network's norms, dropout only in training."""
        return partial(
            memory_attention,
            norm_q=self.norm_q,
            norm_k=self.norm_k,
            norm_v=self.norm_v,
            dropout=self.mem_dropout if self.training else None,
        )

    # ---- compilation -----------------------------------------------------------------------------------------
    def compile_static(self, mode: str = "reduce-overhead") -> Endo3R:
        """Compile the parts of a streaming step whose shapes never change with `torch.compile`, in place.

        Per frame the encoder, the two decoders, the DPT heads and the value encoder see the same shapes; only the
        memory read-out (`policy.read`) grows with the memory, so it stays eager. On CUDA, `reduce-overhead` replays
        the fixed parts as CUDA graphs, which removes most of the per-kernel launch cost that dominates a batch-1
        step of small kernels. CUDA graphs reuse their output buffers on the next replay, and the stream keeps a
        frame's features for the next step, so every compiled output is copied out (a few MB per frame).

        Args:
            mode: a `torch.compile` mode: "default", "reduce-overhead" (CUDA graphs), "max-autotune".

        Returns:
            self (for chaining).
        """
        if mode not in COMPILE_MODES:  # torch.compile would fail deep inside, with a traceback
            raise ValueError(f"compile={mode!r}: expected one of {list(COMPILE_MODES)} (or null: eager)")
        done = getattr(self, "_compiled_mode", None)
        if done is not None:  # a second Reconstructor over the same network (e.g. eval's FPS runs)
            if done != mode:
                raise ValueError(f"compile_static: already compiled with mode={done!r}, asked for {mode!r}")
            return self
        self._compiled_mode = mode
        graphs = mode in ("reduce-overhead", "max-autotune")

        def static(fn):
            compiled = torch.compile(fn, mode=mode, dynamic=False)

            def run(*args, **kwargs):
                if graphs:
                    torch.compiler.cudagraph_mark_step_begin()
                out = compiled(*args, **kwargs)
                return torch.utils._pytree.tree_map(lambda t: t.clone() if isinstance(t, torch.Tensor) else t, out)

            return run

        # Instance attributes shadow the methods; the parameters (and so the state dict) are untouched.
        self.dust3r.encode = static(self.dust3r.encode)
        self.dust3r.decode = static(self.dust3r.decode)
        self.dust3r.head = static(self.dust3r.head)
        self.encode_value = static(self.encode_value)
        return self

    # ---- online loop ---------------------------------------------------------------------------------------
    def init_stream(self, policy: MemoryPolicy | None = None) -> StreamState:
        """Start a stream: resets `policy` (default: `append_all`)."""
        policy = policy if policy is not None else AppendAllMemory()
        policy.reset()
        return StreamState(policy=policy)

    def stream_step(
        self,
        state: StreamState,
        img: torch.Tensor,
        image_uint8: torch.Tensor | None = None,
        valid: torch.Tensor | None = None,
    ):
        """Feed one frame; returns the `StepOutput` of the previous frame, or None for the first frame.

        Frame t is encoded once here; the pair (t-1, t) is decoded with the reference tokens of t-1 replaced by the
        memory read-out (frame 0 goes in raw), and frame t-1's key/value are written to `state.policy`.

        Args:
            state: from `init_stream`, updated in place.
            img: (B, 3, H, W) normalised image of frame t.
            image_uint8: optional (B, H, W, 3) uint8 of the same frame, passed on to the policy in `FrameState`.
            valid: optional (B, H, W) bool, the pixels of this frame that see the scene (the endoscope's field of
                view); the memory gets confidence 0 elsewhere, so a policy ranking tokens by confidence drops the
                black surround's first. The returned prediction's `conf` is not changed.
        """
        if img.ndim != 4 or img.shape[1] != 3:
            raise ValueError(f"stream_step expects an image batch (B, 3, H, W), got {tuple(img.shape)}")
        if valid is not None and (valid.dtype != torch.bool or valid.shape != (img.shape[0], *img.shape[-2:])):
            raise ValueError(  # before anything changes: a refused frame leaves the stream as it was
                f"stream_step: valid must be (B, H, W) bool like the image, got {valid.dtype} {tuple(valid.shape)}"
            )
        feat2, pos2 = self.dust3r.encode(img)
        index = state.next_index
        if state.feat is not None and state.feat.shape != feat2.shape:
            # before the index moves on: a refused frame leaves the stream as it was, later frames keep their index
            raise ValueError(
                f"frame {index}: size {tuple(img.shape[-2:])} differs from the stream's earlier frames (tokens "
                f"(B, N, C) {tuple(feat2.shape)}, expected {tuple(state.feat.shape)})"
            )
        state.next_index += 1
        if state.feat is None:
            state.feat, state.pos, state.image, state.valid = feat2, pos2, image_uint8, valid
            return None
        feat1, pos1 = state.feat, state.pos
        fused = feat1 if state.query is None else state.policy.read(state.query, self.reader())
        dec1, dec2 = self.dust3r.decode(fused, pos1, feat2, pos2)
        key = self.attn_head_1(torch.cat([feat1, dec1[-1]], dim=-1))
        query = self.attn_head_2(torch.cat([feat2, dec2[-1]], dim=-1))
        size = tuple(img.shape[-2:])
        pts1, conf1 = self.dust3r.head(1, dec1, size)
        pts2, conf2 = self.dust3r.head(2, dec2, size)
        value = self.encode_value(pts1) + key
        frame = FrameState(
            index=index - 1,
            image=state.image,
            pts3d_world=pts1,
            conf=conf1 if state.valid is None else torch.where(state.valid, conf1, torch.zeros_like(conf1)),
            grid=self.dust3r.grid(size),
        )
        state.policy.write(key, value, frame)
        state.feat, state.pos, state.image, state.query = feat2, pos2, image_uint8, query
        state.valid = valid
        state.last_target = {"index": index, "pts3d": pts2, "conf": conf2}
        state.extras["last_frame_state"] = frame
        return StepOutput(index=index - 1, pts3d=pts1, conf=conf1, pts3d_next=pts2, conf_next=conf2)

    def forward(self, imgs: torch.Tensor, policy: MemoryPolicy | None = None) -> dict:
        """Run the online loop over a clip (training and offline use).

        Args:
            imgs: (B, T, 3, H, W) normalised frames, T >= 2.
            policy: memory policy (default `append_all`, the training memory).

        Returns:
            dict with 'pts3d_world' (B, T, H, W, 3) and 'conf' (B, T, H, W) (frame t < T-1 from the reference
            branch of step t, the last frame from the target branch of the last step), and 'steps': the T-1
            `StepOutput`s (both branches, for losses).
        """
        if imgs.ndim != 5 or imgs.shape[2] != 3 or imgs.shape[1] < 2:
            raise ValueError(f"Endo3R.forward expects (B, T>=2, 3, H, W), got {tuple(imgs.shape)}")
        state = self.init_stream(policy)
        steps = [out for t in range(imgs.shape[1]) if (out := self.stream_step(state, imgs[:, t])) is not None]
        pts = [s.pts3d for s in steps] + [steps[-1].pts3d_next]
        conf = [s.conf for s in steps] + [steps[-1].conf_next]
        return {"pts3d_world": torch.stack(pts, 1), "conf": torch.stack(conf, 1), "steps": steps}


def normalize_image(image_uint8: torch.Tensor) -> torch.Tensor:
    """(B, H, W, 3) uint8 RGB -> (B, 3, H, W) float in [-1, 1] ((x/255 - 0.5) / 0.5)."""
    if image_uint8.dtype != torch.uint8 or image_uint8.ndim != 4 or image_uint8.shape[-1] != 3:
        raise ValueError(f"expected uint8 (B, H, W, 3) RGB, got {image_uint8.dtype} {tuple(image_uint8.shape)}")
    return image_uint8.permute(0, 3, 1, 2).float() / 127.5 - 1.0
