"""TetUNet: TetraDiffusion's U-ViT on the A15 grid hierarchy.

    x (B, N_0, 7), logsnr (B,) -> v-prediction (B, N_0, 7)

Layout (per-level lists of `ModelConfig`, fine -> coarse):

    in:          TetraConv(7 -> c_0) at level 0
    encoder l:   num_blocks[l] x [ResBlock(c_l) + (linear) attention], each output saved
                 as a skip; then a strided TetraConv (children table) to level l+1 (c_{l+1})
    bottleneck:  vit_depth transformer blocks (pre-LayerNorm self-attention + MLP)
    decoder l:   num_blocks[l] x [ResBlock(concat(h, skip) -> c_l) + attention] (U-ViT skip
                 concatenation); then a transposed TetraConv (parents table) to level l-1
    out:         GroupNorm, SiLU, TetraConv(c_0 -> 7)

ResBlock: TetraConv - GroupNorm - FiLM (scale, shift from the logSNR embedding) - SiLU -
dropout - TetraConv - GroupNorm - SiLU, plus the input (a linear map when the width changes).
Linear attention: softmax-kernel attention with a (head_dim x head_dim) context per head,
cost linear in N (the paper's levels 0-3); self-attention and the transformer blocks use
torch's scaled_dot_product_attention.

Global operations (GroupNorm statistics, attention keys and values) read the level's `core`
vertices (`Level.core`; all vertices when None). The pruned network relies on this: see
`tetrapipe.diffusion.prune`. Every module that mixes vertices implements the reach protocol
(`tetrapipe.diffusion.reach.Reach`: `reach(needed) -> needed_in`), and `TetUNet.reach` walks
the same graph as `forward` backwards to find which vertices of every level the outputs at
given vertices depend on.

Level blocks (what runs after each resblock of a level) are a registry, `LEVEL_BLOCKS`: a new
one is a class with `from_config(config, level, Level)`, `forward(x (B, N_l, C_l))` of that
shape and `reach`, plus `@register_level_block(name)`; `ModelConfig.level_blocks` names it.

Conditional models (`ModelConfig.condition`, tetrapipe.diffusion.condition): forward also
takes `cond` / `drop`; the condition enters by FiLM (added to the logSNR embedding) and / or
by a cross-attention per level block, added to the block's attention output.
"""
from __future__ import annotations

import abc
import math
from typing import Callable

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.checkpoint import checkpoint

from tetrapipe.diffusion.condition import ConditionEncoder, cross_attention
from tetrapipe.diffusion.config import ModelConfig
from tetrapipe.diffusion.hierarchy import Hierarchy, Level
from tetrapipe.diffusion.reach import require_reach
from tetrapipe.diffusion.tetraconv import TetraConv

#: name -> level block class (see the module docstring); "linear" and "self" are the
#: attentions that ModelConfig's linear_attention / attention flags pick.
LEVEL_BLOCKS: dict[str, type[nn.Module]] = {}


def register_level_block(name: str) -> Callable[[type], type]:
    """Class decorator: LEVEL_BLOCKS[name] = the class, refused (TypeError naming it) without
    the reach protocol or a `from_config` constructor."""
    def register(cls: type) -> type:
        require_reach(cls, where=f"level block {name!r}")
        if not callable(getattr(cls, "from_config", None)):
            raise TypeError(f"level block {name!r}: {cls.__name__} has no "
                            f"from_config(config, level, Level) constructor")
        LEVEL_BLOCKS[name] = cls
        return cls
    return register


def level_block_name(config: ModelConfig, level: int) -> str | None:
    """The registered block after each resblock of `level` (None: none)."""
    if config.level_blocks is not None and config.level_blocks[level] is not None:
        return config.level_blocks[level]
    if config.attention[level]:
        return "self"
    return "linear" if config.linear_attention[level] else None


def _core_buffers(module: nn.Module, core: np.ndarray | None) -> None:
    """Keep the core mask on the host (for `reach`) and its ids as a buffer (for forward)."""
    module.core_mask = None if core is None else np.asarray(core, bool)
    idx = None if core is None else torch.as_tensor(np.flatnonzero(core), dtype=torch.int64)
    module.register_buffer("core", idx, persistent=False)


def _reach_global(module: nn.Module, needed: np.ndarray) -> np.ndarray:
    if module.core_mask is None:
        return np.ones_like(needed, dtype=bool)
    return needed | module.core_mask


class GroupNorm(nn.Module):
    """GroupNorm over (B, N, C) with statistics over the core vertices (all when None)."""

    def __init__(self, groups: int, channels: int, core: np.ndarray | None = None, eps: float = 1e-5):
        super().__init__()
        if channels % groups:
            raise ValueError(f"{groups} groups do not divide {channels} channels")
        self.groups, self.eps = groups, eps
        self.weight = nn.Parameter(torch.ones(channels))
        self.bias = nn.Parameter(torch.zeros(channels))
        _core_buffers(self, core)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, c = x.shape
        g = self.groups
        s = x if self.core is None else x.index_select(1, self.core)
        # statistics in float32 also under a bfloat16 autocast (its 8-bit mantissa would
        # round the variance of wide groups); the output keeps x's dtype
        var, mean = torch.var_mean(s.reshape(b, -1, g, c // g).float(), dim=(1, 3), correction=0,
                                   keepdim=True)
        y = (x.view(b, n, g, c // g).float() - mean) * torch.rsqrt(var + self.eps)
        return torch.addcmul(self.bias, y.view(b, n, c), self.weight).to(x.dtype)

    def reach(self, needed: np.ndarray) -> np.ndarray:
        return _reach_global(self, needed)


class LogSNREmbedding(nn.Module):
    """logsnr (B,) -> (B, time_dim): learned sinusoidal features of logsnr / scale, then an MLP."""

    def __init__(self, fourier_dim: int, time_dim: int, scale: float):
        super().__init__()
        self.scale = float(scale)
        self.freqs = nn.Parameter(torch.randn(fourier_dim // 2))
        self.mlp = nn.Sequential(nn.Linear(fourier_dim + 1, time_dim), nn.SiLU(),
                                 nn.Linear(time_dim, time_dim))

    def forward(self, logsnr: torch.Tensor) -> torch.Tensor:
        u = (logsnr.to(self.freqs.dtype) / self.scale)[:, None]
        f = u * self.freqs[None] * (2.0 * math.pi)
        return self.mlp(torch.cat([u, f.sin(), f.cos()], dim=-1))


class ResBlock(nn.Module):
    """TetraConv-GroupNorm-FiLM-SiLU-dropout-TetraConv-GroupNorm-SiLU + residual, (B, N, C)."""

    uses_time = True

    def __init__(self, cin: int, cout: int, neighbors: np.ndarray, time_dim: int, groups: int,
                 dropout: float = 0.0, core: np.ndarray | None = None):
        super().__init__()
        self.conv1 = TetraConv(cin, cout, neighbors)
        self.norm1 = GroupNorm(groups, cout, core)
        self.film = nn.Linear(time_dim, 2 * cout)
        self.drop = nn.Dropout(dropout)
        self.conv2 = TetraConv(cout, cout, neighbors)
        self.norm2 = GroupNorm(groups, cout, core)
        self.skip = nn.Linear(cin, cout) if cin != cout else nn.Identity()

    def forward(self, x: torch.Tensor, temb: torch.Tensor) -> torch.Tensor:
        h = self.norm1(self.conv1(x))
        scale, shift = self.film(F.silu(temb))[:, None].chunk(2, dim=-1)
        h = self.drop(F.silu(torch.addcmul(shift, h, 1.0 + scale)))
        h = F.silu(self.norm2(self.conv2(h)))
        return h + self.skip(x)

    def reach(self, needed: np.ndarray) -> np.ndarray:
        r = self.conv2.reach(self.norm2.reach(needed))
        return self.conv1.reach(self.norm1.reach(r)) | needed


def _split_heads(t: torch.Tensor, heads: int) -> torch.Tensor:
    b, n, _ = t.shape
    return t.view(b, n, heads, -1).transpose(1, 2)            # (B, H, N, D)


def _attention(q, k, v, core):
    """Softmax attention of all queries over the core keys / values."""
    if core is not None:
        k, v = k.index_select(2, core), v.index_select(2, core)
    return F.scaled_dot_product_attention(q, k, v)


class _HeadAttention(nn.Module, abc.ABC):
    """x + out(attend(q, k, v)) with q, k, v from GroupNorm(x); keys and values come from the
    core vertices only (a pruned grid's halo must not change the kept outputs)."""

    uses_time = False

    def __init__(self, channels: int, heads: int, head_dim: int, groups: int,
                 core: np.ndarray | None = None):
        super().__init__()
        self.heads, self.head_dim = heads, head_dim
        self.norm = GroupNorm(groups, channels, core)
        self.qkv = nn.Linear(channels, 3 * heads * head_dim, bias=False)
        self.out = nn.Linear(heads * head_dim, channels)
        _core_buffers(self, core)

    @classmethod
    def from_config(cls, config: ModelConfig, level: int, lv: Level) -> "_HeadAttention":
        return cls(config.channels[level], config.attention_heads, config.attention_head_dim,
                   config.group_norm_groups, lv.core)

    @abc.abstractmethod
    def attend(self, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """(B, H, N, D) queries, (B, H, M, D) core keys / values -> (B, H, N, D)."""

    def forward(self, x: torch.Tensor, temb: torch.Tensor | None = None) -> torch.Tensor:
        q, k, v = (_split_heads(t, self.heads) for t in self.qkv(self.norm(x)).chunk(3, dim=-1))
        if self.core is not None:
            k, v = k.index_select(2, self.core), v.index_select(2, self.core)
        o = self.attend(q, k, v).transpose(1, 2).reshape(x.shape[0], x.shape[1], -1)
        return x + self.out(o)

    def reach(self, needed: np.ndarray) -> np.ndarray:
        return _reach_global(self, needed)


@register_level_block("linear")
class LinearAttention(_HeadAttention):
    """Linear attention: q softmax over the head dim, k softmax over the (core) vertices;
    context (H, D, D) = sum over core vertices of k v^T."""

    def attend(self, q, k, v):
        q = q.softmax(dim=-1) * self.head_dim ** -0.5
        return q @ (k.softmax(dim=2).transpose(2, 3) @ v)


@register_level_block("self")
class SelfAttention(_HeadAttention):
    """Softmax self-attention over the (core) vertices."""

    def attend(self, q, k, v):
        return F.scaled_dot_product_attention(q, k, v)


class TransformerBlock(nn.Module):
    """Pre-LayerNorm transformer block over the vertices of one level (the bottleneck)."""

    uses_time = False

    def __init__(self, channels: int, head_dim: int, mlp_ratio: int, core: np.ndarray | None = None):
        super().__init__()
        self.heads = channels // head_dim
        self.norm1 = nn.LayerNorm(channels)
        self.qkv = nn.Linear(channels, 3 * channels, bias=False)
        self.proj = nn.Linear(channels, channels)
        self.norm2 = nn.LayerNorm(channels)
        self.mlp = nn.Sequential(nn.Linear(channels, mlp_ratio * channels), nn.GELU(),
                                 nn.Linear(mlp_ratio * channels, channels))
        _core_buffers(self, core)

    def forward(self, x: torch.Tensor, temb: torch.Tensor | None = None) -> torch.Tensor:
        q, k, v = (_split_heads(t, self.heads) for t in self.qkv(self.norm1(x)).chunk(3, dim=-1))
        x = x + self.proj(_attention(q, k, v, self.core).transpose(1, 2).reshape(x.shape))
        return x + self.mlp(self.norm2(x))

    def reach(self, needed: np.ndarray) -> np.ndarray:
        return _reach_global(self, needed)


class LevelBlock(nn.Module):
    """One step of a level: a ResBlock, then the level's block (an attention or another
    `LEVEL_BLOCKS` entry) if it has one."""

    uses_time = True

    def __init__(self, res: ResBlock, attn: nn.Module | None, checkpointed: bool = False,
                 cross: nn.Module | None = None):
        super().__init__()
        self.res, self.attn = res, attn
        self.checkpointed = checkpointed
        self.cross = cross                     # a conditional model's cross-attention

    def forward(self, x: torch.Tensor, temb: torch.Tensor,
                context: torch.Tensor | None = None) -> torch.Tensor:
        h = self.res(x, temb)
        a = h if self.attn is None else self.attn(h)
        return a if self.cross is None else a + self.cross(h, context)

    def reach(self, needed: np.ndarray) -> np.ndarray:
        if self.attn is not None:
            needed = self.attn.reach(needed)
        if self.cross is not None:
            needed = self.cross.reach(needed)
        return self.res.reach(needed)


class OutHead(nn.Module):
    """GroupNorm - SiLU - TetraConv to the output channels."""

    uses_time = False

    def __init__(self, cin: int, cout: int, neighbors: np.ndarray, groups: int,
                 core: np.ndarray | None = None):
        super().__init__()
        self.norm = GroupNorm(groups, cin, core)
        self.conv = TetraConv(cin, cout, neighbors)

    def forward(self, x: torch.Tensor, temb: torch.Tensor | None = None) -> torch.Tensor:
        return self.conv(F.silu(self.norm(x)))

    def reach(self, needed: np.ndarray) -> np.ndarray:
        return self.norm.reach(self.conv.reach(needed))


# --------------------------------------------------------------------------- graph walkers
class _Run:
    """Executes the graph on tensors."""

    def __init__(self, temb: torch.Tensor, context: torch.Tensor | None = None):
        self.temb, self.context = temb, context

    def __call__(self, module: nn.Module, h: torch.Tensor, level: int) -> torch.Tensor:
        if not getattr(module, "uses_time", False):
            return module(h)
        args = (h, self.temb) if self.context is None else (h, self.temb, self.context)
        if getattr(module, "checkpointed", False) and torch.is_grad_enabled():
            return checkpoint(module, *args, use_reentrant=False)
        return module(*args)

    @staticmethod
    def cat(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return torch.cat([a, b], dim=-1)


class _Trace:
    """Records the graph: node 0 is the input; each op makes a node (level, module, inputs)."""

    def __init__(self):
        self.nodes: list[tuple[int, nn.Module | None, tuple[int, ...]]] = [(0, None, ())]

    def __call__(self, module: nn.Module, h: int, level: int) -> int:
        self.nodes.append((level, module, (h,)))
        return len(self.nodes) - 1

    def cat(self, a: int, b: int) -> int:
        self.nodes.append((self.nodes[a][0], None, (a, b)))
        return len(self.nodes) - 1


class TetUNet(nn.Module):
    """The TetraDiffusion network on `hierarchy` (see the module docstring)."""

    def __init__(self, config: ModelConfig, hierarchy: Hierarchy):
        super().__init__()
        if list(hierarchy.resolutions) != list(config.resolutions):
            raise ValueError(f"hierarchy resolutions {hierarchy.resolutions} != config's "
                             f"{config.resolutions}")
        for l, (d, u) in enumerate(zip(hierarchy.down, hierarchy.up)):
            if d.shape[1] != config.knn[l] or u.shape[1] != config.knn[l]:
                raise ValueError(f"transition {l}: hierarchy K={d.shape[1]}/{u.shape[1]}, "
                                 f"config knn={config.knn[l]}: build the hierarchy with "
                                 f"knn=config.knn")
        self.config = config
        cfg, lv = config, hierarchy.levels
        ch, g, td = cfg.channels, cfg.group_norm_groups, cfg.time_channels
        self.num_vertices = [x.num_vertices for x in lv]
        self.time = LogSNREmbedding(cfg.fourier_dim, td, cfg.logsnr_scale)
        self.inp = TetraConv(cfg.in_channels, ch[0], lv[0].neighbors)
        # None for an unconditional config: no parameters, no state-dict keys
        self.condition = ConditionEncoder(cfg) if cfg.condition is not None else None

        def attn(l: int) -> nn.Module | None:
            name = level_block_name(cfg, l)
            if name is None:
                return None
            if name not in LEVEL_BLOCKS:
                raise ValueError(f"level {l}: no level block {name!r} (registered: "
                                 f"{', '.join(sorted(LEVEL_BLOCKS))})")
            return LEVEL_BLOCKS[name].from_config(cfg, l, lv[l])

        def block(l: int, cin: int) -> LevelBlock:
            res = ResBlock(cin, ch[l], lv[l].neighbors, td, g, cfg.dropout[l], lv[l].core)
            return LevelBlock(res, attn(l), cfg.checkpoint[l], cross_attention(cfg, l))

        L = cfg.num_levels
        self.encoder = nn.ModuleList(
            nn.ModuleList(block(l, ch[l]) for _ in range(cfg.num_blocks[l])) for l in range(L))
        self.downs = nn.ModuleList(
            TetraConv(ch[l], ch[l + 1], hierarchy.down[l], num_source=lv[l].num_vertices)
            for l in range(L - 1))
        self.bottleneck = nn.ModuleList(
            TransformerBlock(ch[-1], cfg.vit_head_dim, cfg.mlp_ratio, lv[-1].core)
            for _ in range(cfg.vit_depth))
        self.decoder = nn.ModuleList(
            nn.ModuleList(block(l, 2 * ch[l]) for _ in range(cfg.num_blocks[l])) for l in range(L))
        self.ups = nn.ModuleList(
            TetraConv(ch[l + 1], ch[l], hierarchy.up[l], num_source=lv[l + 1].num_vertices)
            for l in range(L - 1))
        self.out = OutHead(ch[0], cfg.out_channels, lv[0].neighbors, g, lv[0].core)

    def _graph(self, h, ex):
        """The network as calls of `ex(module, h, level)` and `ex.cat(a, b)`: `forward`
        runs it on tensors, `reach` traces it."""
        L = self.config.num_levels
        h = ex(self.inp, h, 0)
        skips = []
        for l in range(L):
            for blk in self.encoder[l]:
                h = ex(blk, h, l)
                skips.append(h)
            if l < L - 1:
                h = ex(self.downs[l], h, l + 1)
        for blk in self.bottleneck:
            h = ex(blk, h, L - 1)
        for l in reversed(range(L)):
            for blk in self.decoder[l]:
                h = ex(blk, ex.cat(h, skips.pop()), l)
            if l > 0:
                h = ex(self.ups[l - 1], h, l - 1)
        return ex(self.out, h, 0)

    def forward(self, x: torch.Tensor, logsnr: torch.Tensor, cond: torch.Tensor | None = None,
                drop: torch.Tensor | None = None) -> torch.Tensor:
        """x (B, N_0, in_channels), logsnr (B,) -> (B, N_0, out_channels). A conditional
        model's cond: (B,) labels or (B, E) embeddings (None: the null condition, the
        unconditional path); drop (B,) bool: those samples get the null condition."""
        if x.ndim != 3 or x.shape[1] != self.num_vertices[0] or x.shape[2] != self.config.in_channels:
            raise ValueError(f"TetUNet expects x of shape (B, {self.num_vertices[0]}, "
                             f"{self.config.in_channels}), got {tuple(x.shape)}")
        logsnr = torch.as_tensor(logsnr, dtype=x.dtype, device=x.device).reshape(-1)
        if logsnr.shape[0] == 1 and x.shape[0] > 1:
            logsnr = logsnr.expand(x.shape[0])
        if logsnr.shape[0] != x.shape[0]:
            raise ValueError(f"logsnr has {logsnr.shape[0]} values for a batch of {x.shape[0]}")
        temb = self.time(logsnr).to(x.dtype)
        if self.condition is None:
            if cond is not None:
                raise ValueError("this TetUNet is unconditional: no cond")
            return self._graph(x, _Run(temb))
        film, tokens = self.condition(cond, drop, x.shape[0], x.device, x.dtype)
        return self._graph(x, _Run(temb if film is None else temb + film, tokens))

    def blocks(self) -> list[nn.Module]:
        """The blocks whose `reach` pruning calls: the graph's nodes (convolutions,
        LevelBlocks, transformer blocks, the head) and the level blocks inside LevelBlocks."""
        tr = _Trace()
        self._graph(0, tr)
        nodes = [m for _, m, _ in tr.nodes if m is not None]
        inner = [b for m in nodes if isinstance(m, LevelBlock) for b in (m.res, m.attn)]
        return nodes + [b for b in inner if b is not None]

    def reach(self, needed: np.ndarray) -> list[np.ndarray]:
        """Per level, (N_l,) bool: the vertices whose features (at any layer) the outputs at
        `needed` (N_0,) bool depend on, including what the global operations read."""
        tr = _Trace()
        out = self._graph(0, tr)
        need: dict[int, np.ndarray] = {out: np.asarray(needed, bool).copy()}
        used = [np.zeros(n, bool) for n in self.num_vertices]
        for node in range(len(tr.nodes) - 1, -1, -1):
            m = need.pop(node, None)
            if m is None:
                continue
            level, module, inputs = tr.nodes[node]
            used[level] |= m
            r = m if module is None else module.reach(m)
            for i in inputs:
                need[i] = need[i] | r if i in need else r.copy()
        return used

    def num_parameters(self) -> int:
        return int(sum(p.numel() for p in self.parameters()))

    def describe(self) -> str:
        """Parameter counts per part and level, and the total."""
        cfg = self.config

        def count(m: nn.Module) -> int:
            return sum(p.numel() for p in m.parameters())

        lines = [f"TetUNet: levels {cfg.resolutions}, vertices {self.num_vertices}, "
                 f"channels {cfg.channels}"]
        lines.append(f"  time embedding {count(self.time):,}; in conv {count(self.inp):,}; "
                     f"out head {count(self.out):,}")
        for l in range(cfg.num_levels):
            name = level_block_name(cfg, l)
            att = {"self": "self-attn", "linear": "linear-attn", None: "-"}.get(name, name)
            extra = ""
            if l < cfg.num_levels - 1:
                extra = f", down {count(self.downs[l]):,}, up {count(self.ups[l]):,}"
            lines.append(f"  level {l} R={cfg.resolutions[l]} c={cfg.channels[l]} "
                         f"{cfg.num_blocks[l]}x blocks ({att}): encoder {count(self.encoder[l]):,}, "
                         f"decoder {count(self.decoder[l]):,}{extra}")
        lines.append(f"  bottleneck {cfg.vit_depth}x transformer: {count(self.bottleneck):,}")
        if self.condition is not None:
            lines.append(f"  condition ({cfg.condition}, {cfg.condition_mode}): encoder "
                         f"{count(self.condition):,}; cross-attention in the level blocks")
        lines.append(f"  total {self.num_parameters():,} parameters")
        return "\n".join(lines)


__all__ = ["LEVEL_BLOCKS", "GroupNorm", "LevelBlock", "LinearAttention", "LogSNREmbedding", "OutHead", "ResBlock",
           "SelfAttention", "TetUNet", "TransformerBlock", "level_block_name",
           "register_level_block"]
