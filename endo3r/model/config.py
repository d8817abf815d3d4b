"""Typed configuration of the Endo3R network (full = the public checkpoints' structure; tiny = tests, CPU demo)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

from omegaconf import OmegaConf

from endo3r.geometry.camera import PIXEL_CENTRE, check_principal_point
from endo3r.paths import configs_dir


@dataclass
class DPTConfig:
    """DPT head settings (DUSt3R 512-DPT: hooks [0, 6, 9, 12], layer dims [96, 192, 384, 768])."""

    hooks: list[int] = field(default_factory=lambda: [0, 6, 9, 12])
    """Indices into [encoder output, decoder block 1..depth outputs] fed to the four DPT stages."""
    layer_dims: list[int] = field(default_factory=lambda: [96, 192, 384, 768])
    """Channels of the four act_postprocess stages (H/4, H/8, H/16, H/32)."""
    feature_dim: int = 256
    """Channels of the fusion (refinenet) path."""
    last_dim: int = 128
    """Channels of the final head convolutions."""
    out_channels: int = 4
    """xyz + confidence."""


@dataclass
class ModelConfig:
    """Structure of the Endo3R / Spann3R network."""

    img_size: list[int] = field(default_factory=lambda: [256, 320])
    """(H, W) the model runs at; both multiples of `patch_size`."""
    patch_size: int = 16
    """Patch (token) size in pixels."""
    enc_embed_dim: int = 1024
    """Encoder width; also the memory key/value width."""
    enc_depth: int = 24
    """Encoder blocks."""
    enc_num_heads: int = 16
    """Encoder attention heads (head dim must be a multiple of 4 for 2D RoPE)."""
    dec_embed_dim: int = 768
    """Decoder width."""
    dec_depth: int = 12
    """Blocks per decoder."""
    dec_num_heads: int = 12
    """Decoder attention heads."""
    mlp_ratio: float = 4.0
    """MLP hidden width / block width."""
    rope_base: float = 100.0
    """RoPE 2D base frequency (RoPE100)."""
    value_depth: int = 6
    """Blocks of the memory value encoder."""
    value_num_heads: int = 16
    """Attention heads of the value encoder blocks."""
    mem_dropout: float = 0.15
    """Dropout on the memory attention weights in training."""
    head: DPTConfig = field(default_factory=DPTConfig)
    """DPT head settings."""
    principal_point: str = PIXEL_CENTRE
    """Principal point of the cameras estimated from the network's pointmaps, in training (`losses.camera_fit`) and
    at inference (`model.cameras`): "pixel_centre" ((W-1)/2, (H-1)/2) or "half_size" (W/2, H/2, the public
    DUSt3R-family weights'). It belongs to the weights: a checkpoint brings its own (`CheckpointFile.principal_point`),
    so this default is what a new training gets."""

    def __post_init__(self) -> None:
        if isinstance(self.head, dict):
            self.head = DPTConfig(**self.head)
        self.validate()

    def validate(self) -> None:
        """Raise ValueError naming the offending key when the structure is inconsistent."""
        h, w = self.img_size
        if h % self.patch_size or w % self.patch_size:
            raise ValueError(f"model.img_size {self.img_size} must be multiples of patch_size {self.patch_size}")
        for key, dim, heads in (
            ("enc", self.enc_embed_dim, self.enc_num_heads),
            ("dec", self.dec_embed_dim, self.dec_num_heads),
        ):
            if dim % heads or (dim // heads) % 4:
                raise ValueError(f"model.{key}_embed_dim / {key}_num_heads must be a multiple of 4 (2D RoPE)")
        if self.enc_embed_dim % self.value_num_heads:
            raise ValueError("model.enc_embed_dim must be divisible by model.value_num_heads")
        check_principal_point(self.principal_point, "model.principal_point")
        if len(self.head.hooks) != 4 or len(self.head.layer_dims) != 4:
            raise ValueError("model.head.hooks and model.head.layer_dims need 4 entries")
        if max(self.head.hooks) > self.dec_depth or min(self.head.hooks) < 0:
            raise ValueError(f"model.head.hooks {self.head.hooks} must lie in [0, dec_depth={self.dec_depth}]")

    @classmethod
    def full(cls) -> ModelConfig:
        """DUSt3R ViT-L/B 512-DPT + Spann3R memory modules, at 320x256."""
        return cls()

    @classmethod
    def tiny(cls) -> ModelConfig:
        """Same classes, small dims, 64x80 images: for tests and the CPU demo."""
        return cls(
            img_size=[64, 80],
            enc_embed_dim=64,
            enc_depth=2,
            enc_num_heads=2,
            dec_embed_dim=48,
            dec_depth=2,
            dec_num_heads=2,
            value_depth=1,
            value_num_heads=2,
            head=DPTConfig(hooks=[0, 1, 2, 2], layer_dims=[8, 16, 24, 32], feature_dim=16, last_dim=8),
        )

    def to_dict(self) -> dict:
        return asdict(self)


def load_model_config(name_or_path: str | Path = "full", overrides: list[str] | None = None) -> ModelConfig:
    """Read `configs/model/<name>.yaml` (or a YAML path) over the typed schema, then `key=value` overrides.

    Raises:
        ValueError: unknown config name; a misspelt key (omegaconf lists the valid ones).
    """
    path = Path(name_or_path)
    model_dir = configs_dir() / "model"
    if path.suffix not in (".yaml", ".yml"):
        path = model_dir / f"{name_or_path}.yaml"
    if not path.is_file():
        raise ValueError(
            f"model config {name_or_path!r} not found at {path}; available: "
            f"{sorted(p.stem for p in model_dir.glob('*.yaml'))}"
        )
    from pipeline.config import parse_overrides

    given = parse_overrides(list(overrides or []), f"model config {path}", resolve=False)  # names a bad override
    schema = OmegaConf.structured(ModelConfig)
    try:
        merged = OmegaConf.merge(schema, OmegaConf.load(path), given)
    except Exception as err:  # omegaconf's message names the bad key and the valid ones
        raise ValueError(f"model config {path}: {err}") from err
    return ModelConfig(**OmegaConf.to_container(merged, resolve=True))
