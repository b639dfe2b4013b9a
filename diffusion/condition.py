"""Conditional TetUNets (the paper's "Conditional generation") and classifier-free guidance.

A conditional model (`ModelConfig.condition`) takes, besides (z, logsnr), a condition per
sample: a class index (B,) int64 ("label", e.g. the synset) or a vector (B, E) float
("embedding", e.g. `tetrapipe.diffusion.embedding`'s image embedding). `ConditionEncoder`
maps it to a vector c (B, D) (D = the time embedding's width): a learned table row for a
label, a two-layer MLP for an embedding. A dropped condition (`drop` True) is replaced by a
learned null vector: row num_labels of the table, or a learned vector for embeddings (not
the zero embedding: the PCA embedding of the mean render is zero, a real condition). c is
then fed
- by FiLM ("film"): Linear(c) is added to the logSNR embedding, so every ResBlock's
  scale / shift sees it;
- by cross-attention ("cross_attention", the paper's): c is projected to
  `condition_tokens` context tokens (B, T, D); each level block gets a `CrossAttention`
  (queries from the LayerNorm of the vertex features, keys / values from the tokens) whose
  output is added to the block's attention output (or to the resblock's when the level has
  no attention). It reads no other vertex, so pruning is unchanged (`reach` = identity).

Classifier-free guidance (Ho & Salimans 2022): training drops the condition of a fraction
`TrainConfig.cond_dropout` of the items (`CondBatches`), so one network is also the
unconditional model; at sampling `Guided(model, cond, s)` returns
out_u + s (out_c - out_u) from one doubled batch, with out = the network's v or x
prediction (both are linear in x_hat and eps_hat, so this is the same mix of those);
s = 1 is the conditional prediction, s = 0 the unconditional one.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from tetrapipe.diffusion.config import ModelConfig

#: condition kinds of a run (the checkpoint's "condition" entry) -> ModelConfig.condition
RUN_KINDS = {"label": "label", "image": "embedding"}


class ConditionEncoder(nn.Module):
    """condition (B,) int64 labels or (B, E) float, drop (B,) bool -> (film (B, D) or None,
    tokens (B, T, D) or None), D = config.time_channels, T = config.condition_tokens."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        d = config.time_channels
        self.kind, self.mode = config.condition, config.condition_mode
        self.num_labels, self.tokens_n = config.num_labels, config.condition_tokens
        if self.kind == "label":
            self.table = nn.Embedding(config.num_labels + 1, d)      # last row: the null label
        else:
            self.proj = nn.Sequential(nn.Linear(config.embedding_dim, d), nn.SiLU(),
                                      nn.Linear(d, d))
            self.null = nn.Parameter(0.02 * torch.randn(d))
        self.film = nn.Linear(d, d) if "film" in self.mode else None
        self.tokens = nn.Linear(d, self.tokens_n * d) if "cross" in self.mode else None

    def vector(self, cond: torch.Tensor | None, drop: torch.Tensor | None, batch: int,
               device, dtype) -> torch.Tensor:
        """(B, D): the condition's vector, the null one where dropped (everywhere when None)."""
        if cond is None:
            drop = torch.ones(batch, dtype=torch.bool, device=device)
        else:
            cond = torch.as_tensor(cond, device=device)
            if cond.shape[0] == 1 and batch > 1:
                cond = cond.expand(batch, *cond.shape[1:])
            if cond.shape[0] != batch:
                raise ValueError(f"{cond.shape[0]} conditions for a batch of {batch}")
        drop = (torch.zeros(batch, dtype=torch.bool, device=device) if drop is None
                else torch.as_tensor(drop, dtype=torch.bool, device=device).reshape(batch))
        if self.kind == "label":
            idx = torch.full((batch,), self.num_labels, dtype=torch.long, device=device)
            if cond is not None:
                lab = cond.reshape(batch).long()
                if bool(((lab < 0) | (lab >= self.num_labels)).any()):
                    raise ValueError(f"labels must be in [0, {self.num_labels}), got "
                                     f"{lab.tolist()}")
                idx = torch.where(drop, idx, lab)
            return self.table(idx).to(dtype)
        null = self.null.to(dtype).expand(batch, -1)
        if cond is None:
            return null
        if cond.ndim != 2:
            raise ValueError(f"embedding conditions must be (B, E), got {tuple(cond.shape)}")
        return torch.where(drop[:, None], null, self.proj(cond.to(dtype)))

    def forward(self, cond, drop, batch: int, device, dtype):
        c = self.vector(cond, drop, batch, device, dtype)
        film = None if self.film is None else self.film(F.silu(c))
        tokens = None if self.tokens is None else self.tokens(F.silu(c)).view(
            batch, self.tokens_n, -1)
        return film, tokens


class CrossAttention(nn.Module):
    """x (B, N, C), context (B, T, D) -> (B, N, C): softmax attention of each vertex's query
    (from LayerNorm(x)) over the T context tokens; the output only (the caller adds it)."""

    def __init__(self, channels: int, context_dim: int, heads: int, head_dim: int):
        super().__init__()
        self.heads = heads
        self.norm = nn.LayerNorm(channels)
        self.q = nn.Linear(channels, heads * head_dim, bias=False)
        self.kv = nn.Linear(context_dim, 2 * heads * head_dim, bias=False)
        self.out = nn.Linear(heads * head_dim, channels)

    def forward(self, x: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        b, n, _ = x.shape
        q = self.q(self.norm(x)).view(b, n, self.heads, -1).transpose(1, 2)
        k, v = (t.view(b, context.shape[1], self.heads, -1).transpose(1, 2)
                for t in self.kv(context.to(x.dtype)).chunk(2, dim=-1))
        o = F.scaled_dot_product_attention(q, k, v)                    # (B, H, N, hd)
        return self.out(o.transpose(1, 2).reshape(b, n, -1))

    def reach(self, needed: np.ndarray) -> np.ndarray:
        return needed                          # per vertex: reads no other vertex


def cross_attention(config: ModelConfig, level: int) -> CrossAttention | None:
    """The cross-attention of a level block of `config` (None without one)."""
    if config.condition is None or "cross" not in config.condition_mode:
        return None
    return CrossAttention(config.channels[level], config.time_channels, config.attention_heads,
                          config.attention_head_dim)


# --------------------------------------------------------------------------- wrappers
class Conditioned:
    """`model(z, logsnr)` with a fixed condition (and drop mask): what `Diffusion` calls.
    cond (B,) / (B, E) or (1, ...) for every sample; drop (B,) bool or None."""

    def __init__(self, model: nn.Module, cond, drop=None):
        self.model, self.cond, self.drop = model, cond, drop

    def __call__(self, z: torch.Tensor, logsnr: torch.Tensor) -> torch.Tensor:
        return self.model(z, logsnr, cond=self.cond, drop=self.drop)


class Guided:
    """Classifier-free guidance: out_u + scale (out_c - out_u), both from one batch of 2B
    (conditional first, then the same z with the condition dropped). cond: (1, ...) or
    (B, ...). scale 0 runs the unconditional pass alone."""

    def __init__(self, model: nn.Module, cond, scale: float):
        self.model, self.cond, self.scale = model, cond, float(scale)

    def __call__(self, z: torch.Tensor, logsnr: torch.Tensor) -> torch.Tensor:
        b = z.shape[0]
        logsnr = torch.as_tensor(logsnr, dtype=z.dtype, device=z.device).reshape(-1).expand(b)
        if self.scale == 0.0:
            return self.model(z, logsnr, cond=None)
        cond = torch.as_tensor(self.cond, device=z.device)
        cond = cond.expand(b, *cond.shape[1:]) if cond.shape[0] == 1 else cond
        drop = torch.arange(2 * b, device=z.device) >= b
        out = self.model(torch.cat([z, z]), torch.cat([logsnr, logsnr]),
                         cond=torch.cat([cond, cond]), drop=drop)
        out_c, out_u = out[:b], out[b:]
        return out_u + self.scale * (out_c - out_u)


def sampler_model(model: nn.Module, cond, scale: float = 1.0):
    """What the sampler calls for a condition (None: the unconditional path, the model
    itself for an unconditional one): the plain conditional model at scale 1, else `Guided`."""
    conditional = getattr(getattr(model, "config", None), "condition", None) is not None
    if cond is None:
        return Conditioned(model, None) if conditional else model
    if not conditional:
        raise ValueError("a condition was given but the model is unconditional")
    return Conditioned(model, cond) if float(scale) == 1.0 else Guided(model, cond, scale)


# --------------------------------------------------------------------------- training
class CondBatches:
    """Per-item conditions of a training split and the condition dropout of each step.

    values: (S,) int64 labels or (S, V, E) float32 embeddings (V views per shape: each step
    takes one view per item, a pure function of (seed, step) as the batches are, so a
    resumed run sees the same conditions); dropout: the fraction of items dropped.
    """

    def __init__(self, values: np.ndarray, dropout: float, seed: int):
        self.values = np.asarray(values)
        self.dropout, self.seed = float(dropout), int(seed)

    def batch(self, indices: np.ndarray, step: int, device) -> tuple[torch.Tensor, torch.Tensor]:
        """(cond (B,) or (B, E), drop (B,) bool) for the dataset indices of step `step`."""
        rng = np.random.default_rng([self.seed, int(step), 0xC0D])
        idx = np.asarray(indices, np.int64)
        drop = rng.random(len(idx)) < self.dropout
        if self.values.ndim == 1:
            cond = torch.as_tensor(self.values[idx], dtype=torch.long)
        else:
            view = rng.integers(0, self.values.shape[1], len(idx))
            cond = torch.as_tensor(self.values[idx, view], dtype=torch.float32)
        return cond.to(device), torch.as_tensor(drop).to(device)


class RunCondition:
    """What a conditional run is conditioned on, for `tetrapipe.diffusion.train.train`.

    kind "label": each record's synset, an index into `labels` (default: the sorted synsets
    of the training split); kind "image": `embeddings` {record key: (V, E) float32} (V
    views per shape), `meta` (how they were made: the checkpoint keeps it for sampling, e.g.
    the encoder's import path or the PCA file in the run folder).
    """

    def __init__(self, kind: str, labels: list[str] | None = None,
                 embeddings: dict[str, np.ndarray] | None = None, meta: dict | None = None):
        if kind not in RUN_KINDS:
            raise ValueError(f"condition kind must be one of {list(RUN_KINDS)}, got {kind!r}")
        if kind == "image" and not embeddings:
            raise ValueError("an image condition needs embeddings per record")
        self.kind, self.labels = kind, None if labels is None else list(labels)
        self.embeddings, self.meta = embeddings, dict(meta or {})

    def check_model(self, config: ModelConfig) -> None:
        """ValueError unless `config` takes this condition (kind, label count, width)."""
        want = RUN_KINDS[self.kind]
        if config.condition != want:
            raise ValueError(f"a {self.kind} condition needs ModelConfig.condition={want!r}, "
                             f"got {config.condition!r}")
        if want == "label" and config.num_labels != len(self.labels or ()):
            raise ValueError(f"{len(self.labels or ())} labels, ModelConfig.num_labels "
                             f"{config.num_labels}")
        if want == "embedding":
            e = next(iter(self.embeddings.values())).shape[-1]
            if config.embedding_dim != e:
                raise ValueError(f"embeddings of {e} values, ModelConfig.embedding_dim "
                                 f"{config.embedding_dim}")

    def values(self, keys: list[str]) -> np.ndarray:
        """(S,) labels or (S, V, E) embeddings of the records `keys` (the split's order)."""
        if self.kind == "label":
            if self.labels is None:
                self.labels = label_names(keys)
            missing = sorted(set(label_names(keys)) - set(self.labels))
            if missing:
                raise ValueError(f"synsets {missing} of the split are not among the labels")
            return label_values(keys, self.labels)
        missing = [k for k in keys if k not in self.embeddings]
        if missing:
            raise ValueError(f"no embedding for {len(missing)} records, e.g. {missing[0]!r}")
        return np.stack([np.asarray(self.embeddings[k], np.float32).reshape(
            -1, np.shape(self.embeddings[k])[-1]) for k in keys])

    def state(self) -> dict:
        """The checkpoint's "condition" entry: {"kind", "labels", **meta}."""
        return {"kind": self.kind, "labels": self.labels, **self.meta}


def trainer_batches(trainer, saved: dict | None = None) -> CondBatches | None:
    """The condition batches of a `Trainer` (None for an unconditional one); ValueError when
    the model and the condition do not fit, or the resumed checkpoint `saved` had other
    labels."""
    cond, mcfg = getattr(trainer, "condition", None), trainer.model_config
    if cond is None:
        if getattr(mcfg, "condition", None) is not None:
            raise ValueError(f"ModelConfig.condition={mcfg.condition!r} needs a condition "
                             f"(train(condition=RunCondition(...)))")
        return None
    values = cond.values(list(trainer.dataset.keys))
    cond.check_model(mcfg)
    before = (saved or {}).get("condition")
    if saved is not None and (before or {}).get("labels") != cond.labels:
        raise ValueError(f"{trainer.checkpoint_path}: trained with another condition; use a "
                         f"new run folder")
    return CondBatches(values, trainer.config.cond_dropout, trainer.config.seed)


# --------------------------------------------------------------------------- sampling
def condition_input(state: dict | None, run_dir, label: str | None = None,
                    image=None) -> torch.Tensor | None:
    """The model input of a sampling condition for a run whose checkpoint's "condition"
    entry is `state` (None: unconditional): label (a synset id or name among the run's
    labels) -> (1,) int64, image (a picture file) -> (1, E) float32, neither -> None.
    ValueError (naming what is wrong) for a condition the run does not take."""
    if label is None and image is None:
        return None
    if label is not None and image is not None:
        raise ValueError("give a label or an image, not both")
    kind = (state or {}).get("kind")
    if kind is None:
        raise ValueError(f"{run_dir} is an unconditional run: no --label / --image")
    if label is not None:
        if kind != "label":
            raise ValueError(f"{run_dir} is conditioned on images: use --image, not --label")
        from tetrapipe.pipeline.dataset import resolve_synsets

        labels = list(state["labels"])
        try:
            sid = resolve_synsets([label], labels)[0]
        except ValueError:
            raise ValueError(f"label {label!r} is not one of the run's: "
                             f"{', '.join(labels)}") from None
        return torch.tensor([labels.index(sid)], dtype=torch.long)
    if kind != "image":
        raise ValueError(f"{run_dir} is conditioned on labels: use --label, not --image")
    from tetrapipe.diffusion.embedding import embed_picture

    return torch.from_numpy(embed_picture(state, run_dir, image))[None]


def label_names(keys) -> list[str]:
    """The sorted synsets of shape keys 'synset/model_id' (the label list of a run)."""
    return sorted({k.rsplit("/", 1)[0] if "/" in k else "" for k in keys})


def label_values(keys, labels: list[str]) -> np.ndarray:
    """(S,) int64: each key's synset's index in `labels`."""
    pos = {s: i for i, s in enumerate(labels)}
    return np.array([pos[k.rsplit("/", 1)[0] if "/" in k else ""] for k in keys], np.int64)


__all__ = ["CondBatches", "RunCondition", "condition_input", "trainer_batches", "ConditionEncoder", "Conditioned", "CrossAttention", "Guided",
           "RUN_KINDS", "cross_attention", "label_names", "label_values", "sampler_model"]
