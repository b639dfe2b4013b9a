"""The multi-resolution A15 hierarchy the TetUNet runs on, with its kernel tables, cached.

Level l is `tetrapipe.pipeline.grid.make_grid(resolutions[l])` (cube boundary; level 0 is the
dataset's grid, which may be an external grid file, e.g. TetraDiffusion's, passed as `base`) with its same-level neighbour table (self + 15 direction bins,
`neighbors.neighbor_table`). Between consecutive levels l (finer) and l+1 (coarser):

- ``down[l]`` (N_{l+1}, K) int64: the K children of each coarse vertex, indices into level l
  (kNN in the fine level, slot 0 the nearest, the rest in direction bins): the strided
  TetraConv's table.
- ``up[l]`` (N_l, K) int64: the K parents of each fine vertex, indices into level l+1: the
  transposed TetraConv's table.

-1 marks a missing entry (only pruned hierarchies have them, see `tetrapipe.diffusion.prune`).

Tables are cached under ``<cache>/model/`` as .npz files keyed by the grid hash(es), the
table options and `neighbors.NEIGHBOR_VERSION`, written atomically (tetrapipe.pipeline.atomic); a
file that is missing, unreadable or fails validation is rebuilt.
"""
from __future__ import annotations

import json
import logging
import zipfile
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Sequence

import numpy as np

from tetrapipe.diffusion.neighbors import (
    KERNEL_SIZE,
    NEIGHBOR_VERSION,
    NeighborConfig,
    knn_table,
    neighbor_table,
    table_collisions,
)
from tetrapipe.pipeline.atomic import save_npz
from tetrapipe.pipeline.grid import TetGrid, make_grid
from tetrapipe.pipeline.paths import cache_dir as _cache_root

log = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class Level:
    """One resolution of the hierarchy.

    grid       the level's TetGrid (for a pruned level: the kept vertices and the tets
               among them, see `tetrapipe.diffusion.prune`)
    neighbors  (N, 16) int64: self + 15 direction bins, -1 = missing
    stats      the table's stats (`neighbors.neighbor_table`)
    index      pruned levels: (N,) int64 ids of these vertices in the unpruned level, else None
    core       (N,) bool or None: the vertices the network's global operations (GroupNorm
               statistics, attention keys/values) read; None = all (see `prune`)
    """

    grid: TetGrid
    neighbors: np.ndarray
    stats: dict = field(default_factory=dict)
    index: np.ndarray | None = None
    core: np.ndarray | None = None

    @property
    def num_vertices(self) -> int:
        return int(self.neighbors.shape[0])

    @property
    def resolution(self) -> int:
        return int(self.grid.resolution)

    def core_index(self) -> np.ndarray | None:
        """(M,) int64 ids of the core vertices, ascending, or None (all)."""
        return None if self.core is None else np.flatnonzero(self.core)


@dataclass(frozen=True, eq=False)
class Hierarchy:
    """Levels fine -> coarse and the tables between them (see the module docstring)."""

    levels: list[Level]
    down: list[np.ndarray]
    up: list[np.ndarray]
    stats: dict = field(default_factory=dict)

    @property
    def resolutions(self) -> list[int]:
        return [lv.resolution for lv in self.levels]

    @property
    def num_vertices(self) -> list[int]:
        return [lv.num_vertices for lv in self.levels]

    @property
    def pruned(self) -> bool:
        return any(lv.index is not None for lv in self.levels)

    def with_core(self, core: Sequence[np.ndarray | None]) -> "Hierarchy":
        """The same hierarchy whose global operations read only `core[l]` (N_l,) bool."""
        if len(core) != len(self.levels):
            raise ValueError(f"{len(core)} core masks for {len(self.levels)} levels")
        levels = []
        for lv, c in zip(self.levels, core):
            if c is not None:
                c = np.asarray(c, bool)
                if c.shape != (lv.num_vertices,) or not c.any():
                    raise ValueError(f"core mask of level R={lv.resolution} must be a non-empty "
                                     f"({lv.num_vertices},) bool array")
            levels.append(replace(lv, core=c))
        return replace(self, levels=levels)

    def validate(self) -> None:
        """Raise ValueError if shapes, index ranges or collision-freeness do not hold."""
        if len(self.down) != len(self.levels) - 1 or len(self.up) != len(self.levels) - 1:
            raise ValueError("need len(levels) - 1 down and up tables")
        for lv in self.levels:
            _check_table(lv.neighbors, lv.num_vertices, lv.num_vertices, "neighbors")
            if lv.neighbors.shape[1] != KERNEL_SIZE:
                raise ValueError(f"neighbour table has {lv.neighbors.shape[1]} slots, not {KERNEL_SIZE}")
        for l, (d, u) in enumerate(zip(self.down, self.up)):
            n_f, n_c = self.levels[l].num_vertices, self.levels[l + 1].num_vertices
            _check_table(d, n_c, n_f, f"down[{l}]")
            _check_table(u, n_f, n_c, f"up[{l}]")

    def describe(self) -> str:
        """A few lines: per level R, vertices, kernel stats; per transition K and coverage."""
        out = []
        for l, lv in enumerate(self.levels):
            s = lv.stats
            out.append(f"level {l}: R={lv.resolution} N={lv.num_vertices:,}"
                       + (f" (pruned from {s.get('num_vertices', '?'):,})" if lv.index is not None else "")
                       + f" kernel {lv.neighbors.shape[1]}, plain k-means collisions "
                         f"{s.get('kmeans_collisions_interior', '?')} interior vertices -> "
                         f"{s.get('collisions', '?')} after assignment, dropped {s.get('dropped', '?')}")
        for l, (d, u) in enumerate(zip(self.down, self.up)):
            out.append(f"  {l}->{l + 1}: children K={d.shape[1]}, parents K={u.shape[1]}")
        return "\n".join(out)


def _check_table(t: np.ndarray, rows: int, n_src: int, name: str) -> None:
    if t.dtype != np.int64 or t.ndim != 2 or t.shape[0] != rows:
        raise ValueError(f"{name}: expected ({rows}, K) int64, got {t.dtype} {t.shape}")
    if t.size and (t.min() < -1 or t.max() >= n_src):
        raise ValueError(f"{name}: entries outside [-1, {n_src})")
    if table_collisions(t).any():
        raise ValueError(f"{name}: a row lists one vertex twice")


# --------------------------------------------------------------------------- cache
def _model_cache(cache_dir: str | Path | None) -> Path:
    root = Path(cache_dir) if cache_dir is not None else _cache_root()
    return root / "model"


def _cached_table(path: Path, build, rows: int, n_src: int, k: int) -> tuple[np.ndarray, dict]:
    """Read (table, stats) from `path` if valid, else build() and write it atomically."""
    if path.is_file():
        try:
            with np.load(path, allow_pickle=False) as z:
                table, stats = z["table"], json.loads(str(z["stats"]))
                version = int(z["version"])
            if version != NEIGHBOR_VERSION or table.shape[1] != k:
                raise ValueError("stale version or kernel")
            _check_table(table, rows, n_src, path.name)
            return table, stats
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
            log.warning("model cache %s invalid (%s); rebuilding", path, exc)
    table, stats = build()
    save_npz(path, compressed=True, table=table, stats=np.str_(json.dumps(stats)),
             version=np.int64(NEIGHBOR_VERSION))
    return table, stats


def level_neighbors(grid: TetGrid, cache_dir: str | Path | None = None,
                    config: NeighborConfig = NeighborConfig(), use_cache: bool = True
                    ) -> tuple[np.ndarray, dict]:
    """`neighbors.neighbor_table(grid)`, cached per grid hash."""
    if not use_cache:
        return neighbor_table(grid, config)
    path = _model_cache(cache_dir) / (f"nbr_r{grid.resolution:03d}_{grid.hash[:16]}_"
                                      f"{config.key()}_v{NEIGHBOR_VERSION}.npz")
    return _cached_table(path, lambda: neighbor_table(grid, config), grid.num_vertices,
                         grid.num_vertices, 1 + config.num_bins)


def level_knn(src: TetGrid, dst: TetGrid, k: int, cache_dir: str | Path | None = None,
              config: NeighborConfig = NeighborConfig(), use_cache: bool = True
              ) -> tuple[np.ndarray, dict]:
    """`neighbors.knn_table(src, dst, k)`, cached per pair of grid hashes."""
    if not use_cache:
        return knn_table(src, dst, k, config)
    path = _model_cache(cache_dir) / (f"knn_r{src.resolution:03d}_r{dst.resolution:03d}_"
                                      f"{src.hash[:12]}_{dst.hash[:12]}_k{k}_{config.key()}_"
                                      f"v{NEIGHBOR_VERSION}.npz")
    return _cached_table(path, lambda: knn_table(src, dst, k, config), dst.num_vertices,
                         src.num_vertices, k)


def build_hierarchy(resolutions: Sequence[int], cache_dir: str | Path | None = None,
                    knn: int | Sequence[int] = 8, config: NeighborConfig = NeighborConfig(),
                    use_cache: bool = True, base: TetGrid | None = None) -> Hierarchy:
    """The A15 hierarchy at `resolutions` (fine -> coarse, strictly decreasing multiples of 4).

    cache_dir: cache root (default `tetrapipe.pipeline.paths.cache_dir()`): grids in ``grids/``, tables
    in ``model/``. knn: K of the children / parents tables, one value or one per transition
    (len(resolutions) - 1). use_cache: False builds everything and writes nothing. base:
    level 0's grid when it is not the generated one (a loaded grid file of R resolutions[0];
    its tables are keyed by its hash like any other).
    """
    res = [int(r) for r in resolutions]
    if not res:
        raise ValueError("need at least one resolution")
    if any(a <= b for a, b in zip(res, res[1:])):
        raise ValueError(f"resolutions must be strictly decreasing, got {res}")
    ks = [int(knn)] * (len(res) - 1) if isinstance(knn, (int, np.integer)) else [int(k) for k in knn]
    if len(ks) != len(res) - 1:
        raise ValueError(f"knn needs {len(res) - 1} values (one per transition), got {ks}")
    grid_dir = None if cache_dir is None else Path(cache_dir) / "grids"
    if base is not None and base.resolution != res[0]:
        raise ValueError(f"base grid is R={base.resolution}, level 0 is R={res[0]}")
    grids = [base if (l == 0 and base is not None) else
             make_grid(r, cache_dir=grid_dir, use_cache=use_cache) for l, r in enumerate(res)]
    levels = []
    for g in grids:
        table, stats = level_neighbors(g, cache_dir, config, use_cache)
        levels.append(Level(grid=g, neighbors=table, stats=stats))
    down, up, tstats = [], [], []
    for l, k in enumerate(ks):
        fine, coarse = grids[l], grids[l + 1]
        d, ds = level_knn(fine, coarse, k, cache_dir, config, use_cache)
        u, us = level_knn(coarse, fine, k, cache_dir, config, use_cache)
        down.append(d)
        up.append(u)
        tstats.append({"down": ds, "up": us})
    h = Hierarchy(levels=levels, down=down, up=up, stats={"transitions": tstats, "knn": ks})
    h.validate()
    return h


__all__ = ["Hierarchy", "Level", "build_hierarchy", "level_knn", "level_neighbors"]
