"""The direct baseline ("oracle"): the GT's signed distance sampled at the undeformed grid
vertices (sign from the generalised winding number, so open meshes work too) + marching tets.
Every fit reports its metrics next to this baseline's.

The GT seen from the grid (`gt_at_grid`: winding number, exact distance, closest point and
the surface colour there) is computed once per (shape, grid) and kept while both live, so a
fit's start (oracle SDF, parity sign, initial colours) and its end (the oracle mesh and its
colours) share one winding-number evaluation and one AABB query.
"""
from __future__ import annotations

import threading
import weakref
from dataclasses import dataclass

import numpy as np
import torch

from tetrapipe.pipeline.grid import TetGrid
from tetrapipe.pipeline.marching import MarchingTets
from tetrapipe.pipeline.sdf import AUTO, SurfaceQuery, query_surface
from tetrapipe.pipeline.texture import barycentric


@dataclass(frozen=True)
class GridGT:
    """The GT at a grid's vertices: `query` (tetrapipe.pipeline.sdf.SurfaceQuery) and
    `colors` (N, 3) float32, the surface colour at each vertex's closest GT point (what
    `shape.color_at_points(grid.vertices)` returns; a shape with `color_at(face_ids, bary)`
    is asked at the closest points the query found, one with only `color_at_points` by
    position)."""

    query: SurfaceQuery
    colors: np.ndarray


class _IdentityCache:
    """A few values keyed on the identity of live objects (weak references, never
    equality): an entry is found only for the very objects it was made from, and goes when
    any of them is collected."""

    def __init__(self, size: int):
        self.size = size
        self._entries: list[tuple[tuple, object]] = []
        self._lock = threading.Lock()

    @staticmethod
    def _alive(refs: tuple, objs: tuple) -> bool:
        return all(r() is o for r, o in zip(refs, objs))

    def get(self, objs: tuple, extra=None):
        with self._lock:
            self._entries = [e for e in self._entries if all(r() is not None for r in e[0][0])]
            for k, ((refs, ex), val) in enumerate(self._entries):
                if ex == extra and self._alive(refs, objs):
                    self._entries.insert(0, self._entries.pop(k))
                    return val
        return None

    def put(self, objs: tuple, value, extra=None) -> None:
        refs = tuple(weakref.ref(o) for o in objs)
        with self._lock:
            self._entries.insert(0, ((refs, extra), value))
            del self._entries[self.size:]

    def clear(self) -> None:
        with self._lock:
            self._entries.clear()


# two entries: a fit and, say, a benchmark's judge on the same shape; ~17 MB each at R=128
_GRID_GT = _IdentityCache(2)
_MARCHERS = _IdentityCache(2)


def _gt_key(shape, grid: TetGrid) -> tuple:
    # the arrays too: a shape or grid whose arrays were replaced is another key
    return (shape, shape.vertices, shape.faces, grid, grid.vertices)


def gt_at_grid(shape, grid: TetGrid, *, method: str = AUTO) -> GridGT:
    """The GT seen from the grid vertices (see `GridGT`), computed once per shape and grid
    object (cached while both are alive; `clear_cache()` drops it). `method`: the winding
    back end (tetrapipe.pipeline.sdf; "auto": exact on small meshes, the fast tree with exact
    refinement on large ones)."""
    key = _gt_key(shape, grid)
    hit = _GRID_GT.get(key, method)
    if hit is not None:
        return hit
    q = query_surface(shape.vertices, shape.faces, grid.vertices, method=method,
                      path=getattr(shape, "path", None))
    if callable(getattr(shape, "color_at", None)):   # colour at the closest points found above
        tri = np.asarray(shape.vertices, np.float64)[np.asarray(shape.faces, np.int64)[q.face]]
        colors = shape.color_at(q.face, np.clip(barycentric(tri, q.closest), 0.0, 1.0))
    else:   # a shape that only knows colour by position (what oracle_mesh asked of it before)
        colors = shape.color_at_points(grid.vertices)
    colors = np.asarray(colors, np.float32)
    out = GridGT(q, colors)
    _GRID_GT.put(key, out, method)
    return out


def use_marcher(grid: TetGrid, marcher: MarchingTets) -> None:
    """Let `oracle_mesh` march `grid` with `marcher` (a CPU MarchingTets built for it, e.g.
    the fit's) instead of building its own index tables."""
    if marcher.device.type == "cpu":
        _MARCHERS.put((grid, grid.tets), marcher)


def _marcher(grid: TetGrid) -> MarchingTets:
    m = _MARCHERS.get((grid, grid.tets))
    if m is None:
        m = MarchingTets.from_grid(grid)
        _MARCHERS.put((grid, grid.tets), m)
    return m


def clear_cache() -> None:
    """Forget the cached GT-at-grid queries and marchers."""
    _GRID_GT.clear()
    _MARCHERS.clear()


def oracle_sdf(shape, grid: TetGrid) -> np.ndarray:
    """(N,) float32 signed distance of the GT at the grid vertices (negative inside)."""
    return gt_at_grid(shape, grid).query.signed_distance().astype(np.float32)


def oracle_mesh(shape, grid: TetGrid, sdf: np.ndarray | None = None):
    """Marched oracle surface: (verts (M,3) float32, faces (F,3) int64, colors (M,3) float32).

    Colours are the GT surface colour at the grid vertices' nearest surface points,
    interpolated along the crossing edges like positions."""
    sdf = oracle_sdf(shape, grid) if sdf is None else sdf
    col = gt_at_grid(shape, grid).colors
    with torch.no_grad():
        v, f, c = _marcher(grid)(torch.from_numpy(np.asarray(grid.vertices, np.float32)),
                                 torch.from_numpy(np.ascontiguousarray(sdf, np.float32)),
                                 torch.from_numpy(col))
    return v.numpy(), f.numpy().astype(np.int64), c.numpy()
