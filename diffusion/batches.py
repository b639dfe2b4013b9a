"""The training data source: the consolidated split a run trains on and its batches.

`load_training_set` opens OUT/consolidated (consolidating a build output first) as a
normalised, non-surface-masked `TetDataset`; `BatchSource` yields the (B, N, 7) float32
batch of each step as a pure function of (seed, step), so a resumed run sees the batches
of the uninterrupted one.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from tetrapipe.pipeline.dataset import (
    CONSOLIDATED_DIR,
    SPLITS_NAME,
    TetDataset,
    consolidate,
    normalize,
)


def dataset_folder(root: str | Path) -> Path:
    """OUT/consolidated for a build output OUT (consolidating it first if needed), or
    `root` itself when it already is a consolidated folder."""
    root = Path(root)
    if (root / SPLITS_NAME).is_file():
        return root
    folder = root / CONSOLIDATED_DIR
    if not (folder / SPLITS_NAME).is_file():
        consolidate(root)
    return folder


def pick_split(info: dict, split: str | None) -> str:
    """The requested split, else "train" when present, else the only split."""
    splits = list(info["splits"])
    if split is not None:
        return split
    if "train" in splits:
        return "train"
    if len(splits) == 1:
        return splits[0]
    raise ValueError(f"several splits ({', '.join(splits)}) and no 'train': name one")


def load_training_set(root: str | Path, split: str | None = None, sdf_band: int = 0):
    """(TetDataset over the chosen split (normalised, non-surface masked, the sdf as a band of
    `sdf_band` edges when > 0), consolidated folder)."""
    folder = dataset_folder(root)
    info = json.loads((folder / SPLITS_NAME).read_text())
    ds = TetDataset(folder, pick_split(info, split), normalize=True, mask_non_surface=True,
                    sdf_band=sdf_band)
    if len(ds) == 0:
        raise ValueError(f"{folder}: split {ds.split!r} is empty")
    return ds, folder


#: smallest per-channel std of the standardisation (a constant channel stays finite)
STD_FLOOR = 0.02


class BatchSource:
    """Batches of normalised items, (B, N, 7) float32 (or (B, N_kept, 7) with `keep`).

    A split of at most `preload_max_bytes` (in float32) is read once, through the
    dataset's shards (`TetDataset.blocks`), and kept normalised in memory; a larger one is
    read item by item (`dataset[i]`, a lookup in a memory-mapped shard) for each batch.

    Shape indices of step s are a pure function of (seed, s): consecutive epochs are
    independent permutations of the split, the batches walk through them in order.
    """

    def __init__(self, dataset, batch_size: int, seed: int, keep: np.ndarray | None = None,
                 preload_max_bytes: int = 2 << 30):
        self.dataset, self.batch_size, self.seed = dataset, batch_size, seed
        self.keep = None if keep is None else torch.as_tensor(keep, dtype=torch.long)
        self.size = len(dataset)
        n = int(dataset.info["num_vertices"])
        self.items = None
        if self.size * n * 7 * 4 <= preload_max_bytes:
            # read through the dataset's shards block by block into one normalised array
            x = np.empty((self.size, n, 7), np.float32)
            for lo, block in dataset.blocks(max_rows=64):
                x[lo:lo + len(block)] = normalize(block, dataset.deform_bound, dataset.edges,
                                                  getattr(dataset, "sdf_band", 0),
                                                  getattr(dataset, "adjacency", None))
            self.items = self._select(torch.from_numpy(x))

    def channel_stats(self, floor: float = STD_FLOOR) -> tuple[list[float], list[float]]:
        """Per-channel mean and std (each a list of 7 floats, the std at least `floor`) of
        the normalised split on the kept vertices, in float64 (streamed when not preloaded)."""
        total = np.zeros(7)
        total2 = np.zeros(7)
        count = 0
        chunks = ([self.items] if self.items is not None else
                  (self._select(torch.stack([self.dataset[i] for i in range(lo, min(lo + 16, self.size))]))
                   for lo in range(0, self.size, 16)))
        for x in chunks:
            x = x.double().reshape(-1, 7).numpy()
            total += x.sum(0)
            total2 += np.square(x).sum(0)
            count += len(x)
        mean = total / max(count, 1)
        var = np.maximum(total2 / max(count, 1) - np.square(mean), 0.0)
        return mean.tolist(), np.maximum(np.sqrt(var), floor).tolist()

    def _select(self, x: torch.Tensor) -> torch.Tensor:
        return x if self.keep is None else x.index_select(-2, self.keep).contiguous()

    def indices(self, step: int) -> np.ndarray:
        """(B,) int64 dataset indices of step `step`."""
        pos = step * self.batch_size + np.arange(self.batch_size)
        epoch, within = np.divmod(pos, self.size)
        out = np.empty(self.batch_size, np.int64)
        for e in np.unique(epoch):             # at most ceil(B / S) + 1 epochs per batch
            perm = np.random.default_rng([self.seed, int(e)]).permutation(self.size)
            sel = epoch == e
            out[sel] = perm[within[sel]]
        return out

    def batch(self, step: int) -> torch.Tensor:
        idx = self.indices(step)
        if self.items is not None:
            return self.items.index_select(0, torch.from_numpy(idx))
        return self._select(torch.stack([self.dataset[int(i)] for i in idx]))



__all__ = ["STD_FLOOR", "BatchSource", "dataset_folder", "load_training_set", "pick_split"]
