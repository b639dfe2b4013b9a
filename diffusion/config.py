"""ModelConfig: the TetUNet's architecture, with the paper's presets and a CPU toy.

Per-level lists run fine -> coarse (level 0 = the data's grid). `dataclasses.asdict` and
`ModelConfig(**d)` round-trip a config (checkpoints store it that way).

Presets:
- `paper128`: TetraDiffusion's public config.yaml: width 128, channel multipliers
  [1, 1, 1, 4, 8] -> [128, 128, 128, 512, 1024] at cube_res [128, 96, 64, 48, 32], 2
  resblocks per level, dropout [0, 0, 0, 0.1, 0.1], linear attention at levels 0-3,
  self-attention at level 4, 4 transformer blocks (vit_depth) at the bottleneck,
  GroupNorm(32), learned sinusoidal logSNR embedding of dim 1024, gradient checkpointing
  at every level; kNN K=16 for the finest transition ("16 at hi-res"), 8 below.
- `paper192`: the 192 variant; same network on levels [192, 128, 64, 48, 32]: our reading
  of the public repository's tables for it (neighbours at 192, 48, 32; up-sampling from
  128; down-sampling to 64 and 48), five levels to match the five channel multipliers.
- `toy`: trains on this 2-core CPU in minutes: levels [32, 24, 16], channels
  [32, 64, 64], one resblock per level, GroupNorm(8), no attention inside the levels and
  one transformer block (4 heads) at the R=16 bottleneck (790 tokens).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field


def _per_level(name: str, values: list, n: int) -> list:
    if len(values) != n:
        raise ValueError(f"ModelConfig.{name} needs {n} values (one per level), got {values}")
    return list(values)


@dataclass
class ModelConfig:
    """Architecture of `diffusion.unet.TetUNet`.

    resolutions       A15 grid R per level, strictly decreasing (multiples of 4)
    channels          feature channels per level
    num_blocks        resblocks per level (encoder; the decoder has as many, each taking a skip)
    linear_attention  per level: linear attention after each resblock
    attention         per level: full self-attention after each resblock
    dropout           per level, inside the resblocks
    vit_depth         transformer blocks at the bottleneck (coarsest level)
    knn               K of the children / parents tables, per transition (len(levels) - 1)
    group_norm_groups groups of every GroupNorm (must divide every channel count)
    attention_heads / attention_head_dim: the in-level (linear) attention
    vit_head_dim      head width of the bottleneck transformer (heads = channels // it)
    fourier_dim       learned sinusoidal logSNR features; time_dim: the embedding (None: 4 x channels[0])
    logsnr_scale      logSNR is divided by it before the Fourier features
    checkpoint        per level: torch.utils.checkpoint around resblocks (saves GPU memory)
    """

    resolutions: list[int] = field(default_factory=lambda: [32, 24, 16])
    channels: list[int] = field(default_factory=lambda: [32, 64, 64])
    num_blocks: list[int] = field(default_factory=lambda: [1, 1, 1])
    linear_attention: list[bool] = field(default_factory=lambda: [False, False, False])
    attention: list[bool] = field(default_factory=lambda: [False, False, False])
    dropout: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    vit_depth: int = 1
    knn: list[int] = field(default_factory=lambda: [8, 8])
    in_channels: int = 7
    out_channels: int = 7
    group_norm_groups: int = 8
    attention_heads: int = 4
    attention_head_dim: int = 32
    vit_head_dim: int = 16
    mlp_ratio: int = 4
    fourier_dim: int = 64
    time_dim: int | None = None
    logsnr_scale: float = 20.0
    checkpoint: list[bool] = field(default_factory=lambda: [False, False, False])

    def __post_init__(self):
        n = len(self.resolutions)
        if n < 1:
            raise ValueError("ModelConfig.resolutions is empty")
        self.resolutions = [int(r) for r in self.resolutions]
        if any(r <= 0 or r % 4 for r in self.resolutions) or any(
                a <= b for a, b in zip(self.resolutions, self.resolutions[1:])):
            raise ValueError(f"resolutions must be strictly decreasing multiples of 4, got {self.resolutions}")
        self.channels = [int(c) for c in _per_level("channels", self.channels, n)]
        self.num_blocks = [int(c) for c in _per_level("num_blocks", self.num_blocks, n)]
        self.linear_attention = [bool(c) for c in _per_level("linear_attention", self.linear_attention, n)]
        self.attention = [bool(c) for c in _per_level("attention", self.attention, n)]
        self.dropout = [float(c) for c in _per_level("dropout", self.dropout, n)]
        self.checkpoint = [bool(c) for c in _per_level("checkpoint", self.checkpoint, n)]
        self.knn = [int(k) for k in _per_level("knn", self.knn, n - 1)]
        if any(b < 1 for b in self.num_blocks):
            raise ValueError("num_blocks must be >= 1 per level")
        if any(c % self.group_norm_groups for c in self.channels):
            raise ValueError(f"group_norm_groups={self.group_norm_groups} must divide every "
                             f"channel count {self.channels}")
        if self.vit_depth and self.channels[-1] % self.vit_head_dim:
            raise ValueError(f"vit_head_dim={self.vit_head_dim} must divide {self.channels[-1]}")
        if self.fourier_dim % 2:
            raise ValueError("fourier_dim must be even")

    @property
    def num_levels(self) -> int:
        return len(self.resolutions)

    @property
    def time_channels(self) -> int:
        return int(self.time_dim or 4 * self.channels[0])

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})

    # ------------------------------------------------------------------- presets
    @classmethod
    def toy(cls) -> "ModelConfig":
        return cls()

    @classmethod
    def paper128(cls) -> "ModelConfig":
        return cls(resolutions=[128, 96, 64, 48, 32], **_paper_network())

    @classmethod
    def paper192(cls) -> "ModelConfig":
        return cls(resolutions=[192, 128, 64, 48, 32], **_paper_network())

    @classmethod
    def preset(cls, name: str) -> "ModelConfig":
        presets = {"toy": cls.toy, "paper128": cls.paper128, "paper192": cls.paper192}
        if name not in presets:
            raise ValueError(f"unknown model preset {name!r}; choose from {sorted(presets)}")
        return presets[name]()


def _paper_network() -> dict:
    width = 128
    return dict(channels=[width * m for m in (1, 1, 1, 4, 8)], num_blocks=[2] * 5,
                linear_attention=[True, True, True, True, False],
                attention=[False, False, False, False, True],
                dropout=[0.0, 0.0, 0.0, 0.1, 0.1], vit_depth=4, knn=[16, 8, 8, 8],
                group_norm_groups=32, attention_heads=4, attention_head_dim=32,
                vit_head_dim=64, fourier_dim=1024, checkpoint=[True] * 5)


PRESETS = ("toy", "paper128", "paper192")

__all__ = ["ModelConfig", "PRESETS"]
