"""ModelConfig (the TetUNet's architecture) and TrainConfig (its optimisation), with the
paper's presets and CPU toys. Plain dataclasses: importing this module imports no torch.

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
- `demo`: the toy network with channels [16, 32, 64], for `tetrapipe demo`'s minutes.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field


def _per_level(name: str, values: list, n: int) -> list:
    if len(values) != n:
        raise ValueError(f"ModelConfig.{name} needs {n} values (one per level), got {values}")
    return list(values)


@dataclass
class ModelConfig:
    """Architecture of `tetrapipe.diffusion.unet.TetUNet`.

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
    level_blocks      None, or per level the name of a registered level block run after each
                      resblock (`tetrapipe.diffusion.unet.LEVEL_BLOCKS`; None at a level: its
                      attention / linear_attention flag picks "self" / "linear" or nothing)
    condition         None (unconditional), "label" (a class index < num_labels) or
                      "embedding" (a vector of embedding_dim per shape): tetrapipe.diffusion.condition
    condition_mode    "film" (added to the time embedding), "cross_attention" (in every level
                      block, added to its attention's output) or "film+cross_attention"
    condition_tokens  context tokens the condition is projected to for cross-attention
    The condition fields' defaults build no condition modules: an unconditional model has
    the parameters and state-dict keys it had before they existed.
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
    level_blocks: list[str | None] | None = None
    condition: str | None = None
    num_labels: int = 0
    embedding_dim: int = 0
    condition_mode: str = "film"
    condition_tokens: int = 4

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
        if self.level_blocks is not None:
            self._check_level_blocks(n)
        if any(b < 1 for b in self.num_blocks):
            raise ValueError("num_blocks must be >= 1 per level")
        if any(c % self.group_norm_groups for c in self.channels):
            raise ValueError(f"group_norm_groups={self.group_norm_groups} must divide every "
                             f"channel count {self.channels}")
        if self.vit_depth and self.channels[-1] % self.vit_head_dim:
            raise ValueError(f"vit_head_dim={self.vit_head_dim} must divide {self.channels[-1]}")
        if self.fourier_dim % 2:
            raise ValueError("fourier_dim must be even")
        _check_condition(self)

    def _check_level_blocks(self, n: int) -> None:
        self.level_blocks = _per_level("level_blocks", self.level_blocks, n)
        for l, name in enumerate(self.level_blocks):
            if name is None:
                continue
            if not isinstance(name, str):
                raise ValueError(f"ModelConfig.level_blocks[{l}] must be a block name or None, "
                                 f"got {name!r}")
            if self.attention[l] or self.linear_attention[l]:
                raise ValueError(f"level {l} names the block {name!r} and sets attention / "
                                 f"linear_attention: keep one")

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
    def demo(cls) -> "ModelConfig":
        """The toy network at half its width at R=32 and R=24 (channels [16, 32, 64]) for
        `tetrapipe demo`'s minutes of training: about 1.5x the toy model's steps per second
        on this CPU; the full width at the bottleneck keeps each sample's colours coherent
        (BENCHMARKS.md, "make demo")."""
        return cls(channels=[16, 32, 64])

    @classmethod
    def paper128(cls) -> "ModelConfig":
        return cls(resolutions=[128, 96, 64, 48, 32], **_paper_network())

    @classmethod
    def paper192(cls) -> "ModelConfig":
        return cls(resolutions=[192, 128, 64, 48, 32], **_paper_network())

    def at_resolution(self, resolution: int) -> "ModelConfig":
        """This architecture for data at `resolution`: the level ladder scaled to it
        (`scaled_resolutions`) and the per-level lists cut to the levels kept; itself when
        level 0 already is `resolution`."""
        if self.resolutions[0] == resolution:
            return self
        res = scaled_resolutions(self.resolutions, int(resolution))
        n = len(res)
        d = self.to_dict()
        for name in ("channels", "num_blocks", "linear_attention", "attention", "dropout",
                     "checkpoint"):
            d[name] = d[name][:n]
        d["knn"] = d["knn"][:n - 1]
        if d["level_blocks"] is not None:
            d["level_blocks"] = d["level_blocks"][:n]
        d["resolutions"] = res
        return ModelConfig.from_dict(d)


#: ModelConfig.condition / condition_mode values
CONDITIONS = (None, "label", "embedding")
CONDITION_MODES = ("film", "cross_attention", "film+cross_attention")


def _check_condition(cfg: ModelConfig) -> None:
    if cfg.condition not in CONDITIONS:
        raise ValueError(f"condition must be None, 'label' or 'embedding', got {cfg.condition!r}")
    if cfg.condition_mode not in CONDITION_MODES:
        raise ValueError(f"condition_mode must be one of {CONDITION_MODES}, got "
                         f"{cfg.condition_mode!r}")
    cfg.num_labels, cfg.embedding_dim = int(cfg.num_labels), int(cfg.embedding_dim)
    cfg.condition_tokens = int(cfg.condition_tokens)
    if cfg.condition == "label" and cfg.num_labels < 1:
        raise ValueError("condition 'label' needs num_labels >= 1")
    if cfg.condition == "embedding" and cfg.embedding_dim < 1:
        raise ValueError("condition 'embedding' needs embedding_dim >= 1")
    if cfg.condition_tokens < 1:
        raise ValueError(f"condition_tokens must be >= 1, got {cfg.condition_tokens}")


def scaled_resolutions(resolutions: list[int], resolution: int) -> list[int]:
    """A level ladder like `resolutions` starting at `resolution`: each level scaled by
    resolution / resolutions[0], rounded to a multiple of 4 (at least 4), kept strictly
    decreasing (levels that would repeat are dropped). e.g. [32, 24, 16] at 16 -> [16, 12, 8]."""
    out: list[int] = []
    for r in resolutions:
        q = max(4, int(round(r * resolution / resolutions[0] / 4)) * 4)
        if not out or q < out[-1]:
            out.append(q)
    out[0] = resolution
    return out


def _paper_network() -> dict:
    width = 128
    return dict(channels=[width * m for m in (1, 1, 1, 4, 8)], num_blocks=[2] * 5,
                linear_attention=[True, True, True, True, False],
                attention=[False, False, False, False, True],
                dropout=[0.0, 0.0, 0.0, 0.1, 0.1], vit_depth=4, knn=[16, 8, 8, 8],
                group_norm_groups=32, attention_heads=4, attention_head_dim=32,
                vit_head_dim=64, fourier_dim=1024, checkpoint=[True] * 5)



#: TrainConfig.lr_schedule values
LR_SCHEDULES = ("constant", "cosine")

#: TrainConfig.amp values (tetrapipe.diffusion.train.AMP_DTYPES maps them to autocast dtypes)
AMP_MODES = (None, "bf16")


@dataclass
class TrainConfig:
    """Optimisation settings (the model's are `tetrapipe.diffusion.config.ModelConfig`).

    steps: total optimiser steps of the run (a resumed run continues up to it);
    batch_size: shapes per step, drawn epoch by epoch without replacement;
    lr / weight_decay / betas: AdamW; warmup_steps: linear learning-rate warm-up;
    grad_clip: max global gradient norm; ema_decay: EMA of the weights (sampling uses it);
    checkpoint_every: steps between checkpoints (one is always written at the end);
    log_every: steps between progress reports; seed: batches, noise and initial weights;
    split: dataset split (None: "train" when present, else the only split);
    threads: torch threads (1: the CPU is shared by processes, see DESIGN.md);
    max_seconds: stop (with a checkpoint) after this much training time in this call;
    diffusion: `DiffusionConfig` fields overriding the default for the data resolution;
    preload_max_bytes: keep the normalised split in memory up to this size, else read
    each batch from the memory map;
    prune: None (the full grid), "exact" (tetrapipe.diffusion.prune's receptive-field pruning:
    the output on the training surfaces equals the full network's) or an int r (the core
    dilated by r rings of grid edges, the paper's practice); the network, the data and the
    noise then live on the kept vertices only;
    lr_schedule: "constant" (after the warm-up) or "cosine": a half-cosine from `lr` at the
    end of the warm-up down to `lr * lr_min_ratio` at `steps` (so `steps` must be the
    planned length of the run, not a cap);
    sdf_band: 0 (the sdf target is TetraDiffusion's +-1) or w >= 1: the signed band of
    `tetrapipe.pipeline.dataset.sdf_band` (sign x grid-edge distance to the surface, reaching +-1 at w
    edges), a smooth target with the same sign (sampling reads only the sign);
    standardize: the diffusion runs on per-channel standardised data, (x - mean) / std
    of the training split (`DiffusionConfig.channel_means` / `channel_stds`, kept in the
    checkpoint), so the small-variance channels (deformation, colour) are not left noisy;
    amp: None (float32) or "bf16": the forward pass and loss under a bfloat16 autocast
    (TetraConv, Linear and attention in bfloat16; GroupNorm statistics, the gradient
    accumulation of TetraConv, the weights and the optimiser stay float32): 1.2-1.4x the
    shapes per second on this CPU (bench/train_step.py);
    cond_dropout: a conditional model's (ModelConfig.condition) fraction of training items
    whose condition is replaced by the learned null condition (classifier-free guidance
    needs the unconditional model too); unused by an unconditional model.
    """

    steps: int = 100_000
    batch_size: int = 8
    lr: float = 1e-4
    weight_decay: float = 0.0
    betas: tuple[float, float] = (0.9, 0.999)
    warmup_steps: int = 1000
    grad_clip: float = 1.0
    ema_decay: float = 0.995
    checkpoint_every: int = 1000
    log_every: int = 50
    seed: int = 0
    split: str | None = None
    threads: int | None = 1
    max_seconds: float | None = None
    diffusion: dict = field(default_factory=dict)
    preload_max_bytes: int = 2 << 30
    prune: str | int | None = None
    device: str = "cpu"                  # "auto" | "cpu" | "cuda[:k]" (tetrapipe.pipeline.devices)
    amp: str | None = None
    lr_schedule: str = "constant"
    lr_min_ratio: float = 0.01
    sdf_band: int = 0
    standardize: bool = False
    cond_dropout: float = 0.1

    def __post_init__(self):
        if self.steps < 0 or self.batch_size < 1 or self.checkpoint_every < 1 or self.log_every < 1:
            raise ValueError("steps >= 0, batch_size, checkpoint_every and log_every >= 1")
        if not self.lr > 0 or not 0 <= self.ema_decay < 1 or self.warmup_steps < 0:
            raise ValueError("lr > 0, 0 <= ema_decay < 1, warmup_steps >= 0")
        self.betas = tuple(float(b) for b in self.betas)
        self.diffusion = dict(self.diffusion)
        if not (self.prune is None or self.prune == "exact"
                or (isinstance(self.prune, int) and self.prune >= 0)):
            raise ValueError(f"prune must be None, 'exact' or rings >= 0, got {self.prune!r}")
        if self.lr_schedule not in LR_SCHEDULES or not 0 <= self.lr_min_ratio <= 1:
            raise ValueError(f"lr_schedule must be one of {LR_SCHEDULES} and 0 <= lr_min_ratio "
                             f"<= 1, got {self.lr_schedule!r}, {self.lr_min_ratio!r}")
        if not isinstance(self.sdf_band, int) or self.sdf_band < 0:
            raise ValueError(f"sdf_band must be an int >= 0, got {self.sdf_band!r}")
        if not 0.0 <= self.cond_dropout <= 1.0:
            raise ValueError(f"cond_dropout must be in [0, 1], got {self.cond_dropout!r}")
        if self.amp not in AMP_MODES:
            raise ValueError(f"amp must be one of {[m for m in AMP_MODES if m]} or None, "
                             f"got {self.amp!r}")

    # ------------------------------------------------------------------ presets
    @classmethod
    def paper(cls, **kw) -> "TrainConfig":
        """The paper's optimiser (AdamW 1e-4, clip 1, EMA 0.995); for GPU users."""
        return cls(**kw)

    @classmethod
    def toy(cls, **kw) -> "TrainConfig":
        """CPU-sized: up to 8000 steps of batch 1 at lr 1e-3 (10x the paper's: the toy model
        is small and trained briefly), 100 warm-up steps, EMA 0.995, plain v-MSE (no min-SNR
        weighting), the grid pruned to 1 ring around the training surfaces, checkpoint
        every 500. Meant to be stopped by time (max_seconds).

        Why (bench/memorise.py; BENCHMARKS.md "Diffusion model" has the runs): a batch-4
        step costs 3.2x a batch-1 step, so batch 1 gives ~3x the optimiser steps per minute; 1-ring pruning runs the network on 55% of the toy grid's vertices for the four
        toy shapes (1.56x faster steps); min-SNR-5 weighting gives the high-noise steps,
        where a sample picks its shape, almost no weight, and its samples mixed shapes
        (3 of 8 failed after 10 min) where plain v-MSE memorised all four; lr 2e-3
        diverged on four shapes."""
        base = dict(steps=8000, batch_size=1, lr=1e-3, warmup_steps=100, prune=1,
                    diffusion={"min_snr": None}, checkpoint_every=500, log_every=50)
        base.update(kw)
        return cls(**base)

    @classmethod
    def category(cls, **kw) -> "TrainConfig":
        """CPU-sized, for a procedural category of a few hundred shapes at R=32 (the recipe
        of bench/generalise.py's hours, BENCHMARKS.md "Generalisation"): batch 4, lr 1e-3 with
        200 warm-up steps and a half-cosine to 1e-5 at `steps` (4,400: about an hour of one
        thread on this 2-core VM), EMA 0.999, 1-ring pruning, plain v-MSE (min-SNR-5 gives
        the high-noise steps, where a sample's layout is decided, almost no weight), and the
        sdf as a signed 3-edge band (`sdf_band`) with 3x the loss weight of each other
        channel: the samples then come out in far fewer pieces at the same step."""
        base = dict(steps=4400, batch_size=4, lr=1e-3, warmup_steps=200, ema_decay=0.999,
                    prune=1, lr_schedule="cosine", sdf_band=3, checkpoint_every=500,
                    log_every=100,
                    diffusion={"min_snr": None, "channel_weights": [3.0] + [1.0] * 6})
        base.update(kw)
        return cls(**base)

    @classmethod
    def demo(cls, **kw) -> "TrainConfig":
        """`tetrapipe demo`'s minutes of training on a procedural category at R=32 (with
        `ModelConfig.demo`): the category recipe (batch 4, 1-ring pruning, plain loss, the
        sdf as a 3-edge band with 3x weight) with what makes samples whole and smooth after
        ~1,300 steps rather than ~4,400: the network predicts x instead of v (a briefly
        trained network's output is smooth; with v the noise of z stays in the deformation
        and colour channels), the channels standardised to the split's mean and std, lr
        2e-3 with 100 warm-up steps and a half-cosine to step 1,300 (what 4.5 minutes on 2
        threads of this CPU reach, so the schedule ends inside the demo), EMA 0.995 (0.999 would
        still average in the first minute's weights), and the schedule shifted to more noise
        (noise_d 16 at R=32: logSNR - 1.39, where a sample's layout and colours are decided).
        Pass steps= for a longer run."""
        base = dict(steps=1300, batch_size=4, lr=2e-3, warmup_steps=100, ema_decay=0.995,
                    prune=1, lr_schedule="cosine", sdf_band=3, standardize=True,
                    checkpoint_every=500, log_every=100,
                    diffusion={"min_snr": None, "channel_weights": [3.0] + [1.0] * 6,
                               "prediction": "x", "noise_d": 16.0})
        base.update(kw)
        return cls(**base)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def lr_at(self, step: int) -> float:
        """Learning rate for optimiser step `step` (0-based): linear warm-up, then constant or
        a half-cosine down to lr * lr_min_ratio at step `steps`."""
        if self.warmup_steps and step < self.warmup_steps:
            return self.lr * (step + 1) / self.warmup_steps
        if self.lr_schedule == "constant":
            return self.lr
        span = max(1, self.steps - self.warmup_steps)
        t = min(1.0, (step - self.warmup_steps) / span)
        r = self.lr_min_ratio
        return self.lr * (r + (1.0 - r) * 0.5 * (1.0 + math.cos(math.pi * t)))


__all__ = ["ModelConfig", "TrainConfig", "LR_SCHEDULES", "AMP_MODES", "CONDITIONS",
           "CONDITION_MODES", "scaled_resolutions"]
