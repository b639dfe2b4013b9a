"""TetraDiffusion's whole grid hierarchy: the files TD's loader opens besides the samples.

TD's ``lib/Tetradata.py`` (boneseva/TetraDiffusion, read from its public code) opens, for its
config's ``dataset.cube_range`` (levels coarse -> fine, the last one ``dataset.grid_res`` = R)
and relative to the folder it runs in::

    tetrahedra/<R>/<r>_tets.npz               every r: 'vertices' (N_r, 3) float64 in [0, 1]^3,
                                              'indices' (T_r, 4) int64
    tetrahedra/<R>/neighbors_<r>_sorted.pth   every r: torch.load(...).int()
    tetrahedra/<R>/upsample_<r>_sorted.pth    r in cube_range[:-1]: torch.load(...)[0]
    tetrahedra/<R>/downsample_<r>_sorted.pth  r in cube_range[1:]:  torch.load(...)[0]

TD's own files (Git-LFS in its repository; the small ones were read here) are a plain
``torch.save`` of one contiguous int64 tensor each: neighbours (N_r, 16), slot 0 the vertex
itself, slots 1-15 its tet-edge neighbours binned by direction (exactly the grid's edges), -1
= none; upsample_<r> (1, N_finer, 16) and downsample_<r> (1, N_coarser, 16), indices into
level r, -1 = none. Its network (``lib/UVIT.py``) builds every TetraConv with kernel 16 and
reshapes the gathered (N, 16, C) rows against a (16 C, C_out) weight, so every table has
exactly 16 columns. ``TetraConv`` (and ``GridPruning.tetra_subdivide2``) replace -1 by
``max(table) + 1`` and pad the source features with one zero row, at index N_src: that reads
zeros only when ``max(table) == N_src - 1``, i.e. the table references the last source vertex
(**the last-vertex rule**).

What is written here (pure functions of R, deterministic; ``diffusion.neighbors`` builds the
tables):

- the grids: ``tetrapipe.pipeline.quartet.quartet_cube(r)``, Quartet's own output, equal to
  TD's files (the finest level is the exported grid itself, in its order);
- neighbours: `neighbors.neighbor_table` (self + 15 direction bins of the grid's edges,
  assigned without collision): slot 0 = self, so the last-vertex rule holds by construction;
- upsample / downsample: `neighbors.knn_table(src, dst, 16)`: the 16 nearest level-r
  vertices of every row vertex (slot 0 the nearest, 15 direction bins), every slot filled.
  TD's own tables hold 6-8 entries per row and -1 elsewhere; filled rows use all 16 weight
  blocks of TD's kernel, reach every source vertex (checked: `coverage`), and, holding no -1,
  never depend on TD's max + 1 padding. The last-vertex rule is checked for every table and,
  should a level pair ever leave the last source vertex unreferenced, repaired: it replaces
  the entry of the nearest row whose direction is closest (stats ``repaired``).

Tables index vertices by lattice position: a level's vertices are snapped to its 1/r lattice
(TD's R=128 file was made with spacing 0.007812, which puts vertices up to 0.012 cells off
it; the snap is checked to be one-to-one and within `SNAP_TOLERANCE` cells).

The levels: `tetrapipe.pipeline.export.td.td_cube_range(R)`: TD's [32, 48, 64, 96, 128] at R = 128
(its config), the same ratios rounded to multiples of 4 at another R (R=32 -> [8, 12, 16, 24,
32]), or a given cube_range (`check_cube_range`).
"""
from __future__ import annotations

import io
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch

from tetrapipe.diffusion.neighbors import KERNEL_SIZE, knn_table, neighbor_table
from tetrapipe.pipeline import atomic
from tetrapipe.pipeline.export.td import TDError, check_cube_range, td_cube_range
from tetrapipe.pipeline.grid import TetGrid, build_edges
from tetrapipe.pipeline.quartet import quartet_cube

#: Columns of every table (TD's kernel_size and its down/up SingleTetraConvBlock's 16).
COLUMNS = KERNEL_SIZE
#: How far (in cells) a grid file's vertex may lie off its lattice to be snapped onto it.
SNAP_TOLERANCE = 0.05


class TDHierarchyError(TDError):
    """A hierarchy TD's loader could not use (a grid off its lattice, a table breaking a rule)."""


def lattice_grid(vertices_unit: np.ndarray, tets: np.ndarray, resolution: int) -> TetGrid:
    """A TetGrid of a grid file's arrays ((N, 3) in [0, 1]^3, (T, 4)) in their order, the
    vertices snapped to the 1/R lattice (for the tables: they use lattice offsets only).
    TDHierarchyError when a vertex lies more than SNAP_TOLERANCE cells off it or two snap
    onto one point."""
    r = int(resolution)
    v = np.asarray(vertices_unit, np.float64)
    x = v * r
    p = np.rint(x).astype(np.int64)
    off = float(np.abs(x - p).max()) if len(v) else 0.0
    if off > SNAP_TOLERANCE:
        raise TDHierarchyError(f"R={r} grid: a vertex lies {off:.3g} cells off the lattice "
                               f"(more than {SNAP_TOLERANCE})")
    key = (p[:, 0] * (r + 1) + p[:, 1]) * (r + 1) + p[:, 2]
    if len(np.unique(key)) != len(key):
        raise TDHierarchyError(f"R={r} grid: two vertices share a lattice point")
    t = np.asarray(tets, np.int64)
    edges, tet_edges = build_edges(t, len(v))
    h = 2.0 / r
    return TetGrid(vertices=(p * h - 1.0).astype(np.float32), tets=t, edges=edges,
                   tet_edges=tet_edges, spacing=h, resolution=r, source=f"td-lattice-{r}")


def last_vertex_rule(table: np.ndarray, n_src: int) -> bool:
    """Whether TD's ``-1 -> max(table) + 1`` reads its padded zero row: max == n_src - 1."""
    return bool(table.size) and int(table.max()) == int(n_src) - 1


def _repair_last_vertex(table: np.ndarray, src: TetGrid, dst: TetGrid) -> int:
    """Make a (N_dst, 16) table reference src's last vertex (in place): the dst row nearest to
    it gets it in the slot (1..15) whose entry points the most nearly the same way. Returns
    the number of entries changed (0 when the rule already held)."""
    n = src.num_vertices
    if last_vertex_rule(table, n):
        return 0
    last = src.vertices[n - 1].astype(np.float64)
    row = int(np.argmin(((dst.vertices.astype(np.float64) - last) ** 2).sum(axis=1)))
    want = last - dst.vertices[row]
    have = src.vertices[np.maximum(table[row, 1:], 0)].astype(np.float64) - dst.vertices[row]
    cos = have @ want / np.maximum(np.linalg.norm(have, axis=1) * np.linalg.norm(want), 1e-12)
    cos[table[row, 1:] < 0] = 2.0                   # an empty slot first
    table[row, 1 + int(np.argmax(cos))] = n - 1
    return 1


@dataclass
class TDHierarchy:
    """The arrays of TD's hierarchy for one cube_range (coarse -> fine)."""

    levels: list[int]
    grids: dict[int, tuple[np.ndarray, np.ndarray]]        # r -> (vertices [0,1]^3, indices)
    neighbors: dict[int, np.ndarray]                        # r -> (N_r, 16)
    upsample: dict[int, np.ndarray]                         # r -> (N_finer, 16) into r
    downsample: dict[int, np.ndarray]                       # r -> (N_coarser, 16) into r
    stats: dict = field(default_factory=dict)


def build_td_hierarchy(levels: Sequence[int], finest: tuple[np.ndarray, np.ndarray] | None = None,
                       progress: Callable[[str], None] | None = None) -> TDHierarchy:
    """The grids and tables of `levels` (coarse -> fine). finest: the exported grid's
    (vertices [0,1]^3, indices) in the export's order (default: quartet_cube(R))."""
    lv = [int(x) for x in levels]
    step = progress or (lambda what: None)
    grids, tgrids, stats = {}, {}, {"levels": lv, "tables": {}}
    for i, r in enumerate(lv):
        step(f"grid {r}")
        v, t = finest if (finest is not None and i == len(lv) - 1) else quartet_cube(r)
        grids[r] = (np.asarray(v, np.float64), np.asarray(t, np.int64))
        tgrids[r] = lattice_grid(v, t, r)
    neighbors, up, down = {}, {}, {}
    for r in lv:
        step(f"neighbors {r}")
        nb, st = neighbor_table(tgrids[r])
        if nb.shape[1] != COLUMNS or not last_vertex_rule(nb, len(nb)):
            raise TDHierarchyError(f"neighbors_{r}: {nb.shape}, max {nb.max()}")
        neighbors[r] = nb
        stats["tables"][f"neighbors_{r}"] = {"dropped": st["dropped"], "collisions": st["collisions"],
                                             "filled_mean": float((nb >= 0).sum(1).mean())}
    for coarse, fine in zip(lv, lv[1:]):
        for name, src, dst, store in (("upsample", coarse, fine, up),
                                      ("downsample", fine, coarse, down)):
            step(f"{name} {src}")
            tab, st = knn_table(tgrids[src], tgrids[dst], COLUMNS)
            repaired = _repair_last_vertex(tab, tgrids[src], tgrids[dst])
            if not last_vertex_rule(tab, tgrids[src].num_vertices):
                raise TDHierarchyError(f"{name}_{src}: the last-vertex rule does not hold")
            store[src] = tab
            covered = np.zeros(tgrids[src].num_vertices, bool)
            covered[tab[tab >= 0]] = True
            stats["tables"][f"{name}_{src}"] = {
                "rows": int(len(tab)), "coverage": float(covered.mean()),
                "max_distance_h": st["max_distance_h"], "repaired": repaired}
    return TDHierarchy(levels=lv, grids=grids, neighbors=neighbors, upsample=up,
                       downsample=down, stats=stats)


def _tensor_bytes(a: np.ndarray) -> bytes:
    """torch.save of one contiguous int64 CPU tensor (TD's container)."""
    buf = io.BytesIO()
    torch.save(torch.from_numpy(np.ascontiguousarray(a, np.int64)), buf)
    return buf.getvalue()


def table_paths(dest: str | Path, resolution: int, levels: Sequence[int]) -> dict[str, Path]:
    """Every file of TD's hierarchy for `levels` under DEST, by its name (as TD resolves them:
    tetrahedra/<R>/...)."""
    folder = Path(dest) / "tetrahedra" / str(int(resolution))
    lv = [int(x) for x in levels]
    out = {f"{r}_tets.npz": folder / f"{r}_tets.npz" for r in lv}
    out.update({f"neighbors_{r}_sorted.pth": folder / f"neighbors_{r}_sorted.pth" for r in lv})
    out.update({f"upsample_{r}_sorted.pth": folder / f"upsample_{r}_sorted.pth" for r in lv[:-1]})
    out.update({f"downsample_{r}_sorted.pth": folder / f"downsample_{r}_sorted.pth" for r in lv[1:]})
    return out


def write_td_hierarchy(dest: str | Path, resolution: int, finest: tuple[np.ndarray, np.ndarray],
                       levels: Sequence[int] | None = None,
                       progress: Callable[[str], None] | None = None) -> tuple[list[Path], dict]:
    """Write the coarser grids and every table for `levels` (default `td_cube_range(R)`) under
    DEST/tetrahedra/<R>/ (atomically; the finest grid file is the export's and not written
    here). Returns (paths written, stats with the levels and seconds)."""
    t0 = time.perf_counter()
    r = int(resolution)
    lv = check_cube_range(td_cube_range(r) if levels is None else levels, r)
    h = build_td_hierarchy(lv, finest, progress)
    paths = table_paths(dest, r, lv)
    written = []
    for lvl in lv[:-1]:
        v, t = h.grids[lvl]
        atomic.save_npz(paths[f"{lvl}_tets.npz"], compressed=True, vertices=v, indices=t)
        written.append(paths[f"{lvl}_tets.npz"])
    for name, tables, lead in (("neighbors", h.neighbors, False), ("upsample", h.upsample, True),
                               ("downsample", h.downsample, True)):
        for lvl, tab in tables.items():
            p = paths[f"{name}_{lvl}_sorted.pth"]
            atomic.write_bytes(p, _tensor_bytes(tab[None] if lead else tab))
            written.append(p)
    return written, {**h.stats, "seconds": round(time.perf_counter() - t0, 2)}


__all__ = ["COLUMNS", "TDHierarchy", "TDHierarchyError", "build_td_hierarchy", "last_vertex_rule",
           "lattice_grid", "table_paths", "write_td_hierarchy"]
