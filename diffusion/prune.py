"""Lossless grid pruning: run the TetUNet only where the training set can have a surface.

1. Core of level 0: the vertices on a sign-crossing grid edge in any training shape (the
   dataset's non-surface masking gives every other vertex sdf +-1 and deform 0, in every
   shape). Pushed down the levels: a coarse vertex is core if it is a parent of a core
   vertex of the finer level or has a core vertex among its children.
2. The network's global operations (GroupNorm statistics, attention keys / values) read
   only the core (`Level.core`), so nothing outside the receptive field of the core can
   change an output there.
3. Kept vertices: `TetUNet.reach` walks the network graph backwards from the level-0 core
   outputs through every TetraConv table (same level, children, parents), residual and
   skip path, adding each global operation's core: the exact dilation the receptive field
   needs, per level, rather than a ring count.
4. Re-indexing: every level keeps its kept vertices in their (Morton) order; neighbour,
   children and parents tables are restricted to them, entries that point at a dropped
   vertex become -1 (they are never read by a kept output that matters), and each level
   gets the sub-grid of its kept vertices and the tets among them.

Equality (tests/test_model_prune.py): for any weights, the pruned TetUNet's output at
the core equals the unpruned TetUNet's (on `Pruning.reference`: the full hierarchy with
the same cores) there, whatever the dropped vertices hold. Vertices kept only for the
dilation get other values (their own receptive field is cut); like the dropped ones they
carry no surface in the data.

The exact dilation is the whole receptive field of a U-Net whose coarse levels have wide
rings, so on small grids it keeps (nearly) everything: the toy network's reaches across
the whole R=32 grid from any surface. `rings=r` is the cheap alternative (the paper's
practice): keep the core dilated by r rings of level-0 grid edges, pushed down the levels
like the core, with global operations over all kept vertices. That is lossless for the
data (every training shape's surface and masking survive `unprune(gather(x))`) but not
for the network: outputs near the cut differ from the unpruned network's.

`Pruning.unprune` maps a pruned sample back to the full grid: deformation 0 and colour 0
(mid-grey in [-1, 1]) at dropped vertices, and their sdf sign taken from the kept vertices
next to each connected region of dropped vertices (unanimous for masked training data, so
`unprune(gather(x))` reproduces the masked x's signs exactly: the same mesh).
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from tetrapipe.diffusion.config import ModelConfig
from tetrapipe.diffusion.hierarchy import Hierarchy
from tetrapipe.diffusion.reach import require_reach
from tetrapipe.diffusion.unet import TetUNet
from tetrapipe.pipeline.dataset import surface_mask
from tetrapipe.pipeline.grid import TetGrid, build_edges


def surface_vertices(sdf, edges: np.ndarray) -> np.ndarray:
    """(N,) bool: vertices on a sign-crossing edge (sdf < 0 inside) in any shape of sdf (S, N)
    or (N,), as `tetrapipe.pipeline.dataset.surface_mask` decides per shape. sdf may also be an
    iterable of such arrays (blocks of shapes, e.g. `TetDataset.channel(0)`): the same
    union, computed block by block."""
    return _surface_union(sdf, edges)[0]


def _is_array(x) -> bool:
    """An array (numpy, or anything with __array__ such as a tensor), not a stream of blocks."""
    return isinstance(x, np.ndarray) or hasattr(x, "__array__")


def _surface_union(sdf, edges: np.ndarray) -> tuple[np.ndarray, int]:
    """(surface_vertices, number of shapes) of an sdf array or an iterable of blocks."""
    edges = np.asarray(edges, np.int64)
    if _is_array(sdf):
        sdf = np.asarray(sdf)
        m = surface_mask(sdf, edges)
        return (m if m.ndim == 1 else m.any(axis=0)), int(1 if sdf.ndim == 1 else sdf.shape[0])
    union, shapes = None, 0
    for block in sdf:
        m, k = _surface_union(np.asarray(block), edges)
        union = m if union is None else union | m
        shapes += k
    if union is None:
        raise ValueError("no training shapes in the sdf blocks")
    return union, shapes


def push_down(hierarchy: Hierarchy, core0: np.ndarray) -> list[np.ndarray]:
    """Per level (N_l,) bool: `core0` and, level by level, the coarse vertices that are a
    parent of a core vertex (up table) or have a core child (down table)."""
    core = [np.asarray(core0, bool)]
    for l in range(len(hierarchy.levels) - 1):
        fine = core[-1]
        c = np.zeros(hierarchy.levels[l + 1].num_vertices, bool)
        parents = hierarchy.up[l][fine]
        c[parents[parents >= 0]] = True
        children = hierarchy.down[l]
        c |= (np.where(children >= 0, fine[np.maximum(children, 0)], False)).any(axis=1)
        core.append(c)
    return core


def _remap(table: np.ndarray, rows: np.ndarray, new_id: np.ndarray) -> np.ndarray:
    """table[rows] with entries renumbered by new_id (-1 for dropped / missing)."""
    t = table[rows]
    return np.where(t >= 0, new_id[np.maximum(t, 0)], -1)


def sub_grid(grid: TetGrid, keep: np.ndarray) -> TetGrid:
    """The kept vertices (in order) and the tets whose four corners are all kept."""
    new_id = np.full(grid.num_vertices, -1, np.int64)
    idx = np.flatnonzero(keep)
    new_id[idx] = np.arange(len(idx))
    tets = grid.tets[np.all(keep[grid.tets], axis=1)]
    tets = new_id[tets]
    if len(tets):
        edges, tet_edges = build_edges(tets, len(idx))
    else:
        edges, tet_edges = np.zeros((0, 2), np.int64), np.zeros((0, 6), np.int64)
    return TetGrid(vertices=grid.vertices[idx], tets=tets, edges=edges, tet_edges=tet_edges,
                   spacing=grid.spacing, resolution=grid.resolution, source=f"{grid.source}-pruned")


@dataclass(frozen=True, eq=False)
class Pruning:
    """A pruned hierarchy and how it maps to the full one.

    hierarchy  the pruned levels and tables (build the TetUNet on it)
    reference  the full hierarchy with the same core masks (its TetUNet agrees on the core)
    kept, core per level (N_l,) bool over the full level
    stats      counts and fractions per level
    exact      True for the receptive-field dilation (output at the core unchanged), False
               for a fixed number of rings
    """

    hierarchy: Hierarchy
    reference: Hierarchy
    kept: list[np.ndarray]
    core: list[np.ndarray]
    stats: dict
    exact: bool
    _fill_component: np.ndarray     # (n_dropped,) component id of each dropped level-0 vertex
    _fill_edges: np.ndarray         # (E, 2): (pruned id of a kept vertex, component) pairs
    _num_components: int

    @property
    def index(self) -> np.ndarray:
        """(K_0,) int64: full level-0 ids of the kept vertices (the pruned grid's order)."""
        return self.hierarchy.levels[0].index

    @property
    def core_index(self) -> np.ndarray:
        """(M,) int64: pruned level-0 ids of the core vertices."""
        return np.flatnonzero(self.hierarchy.levels[0].core)

    def gather(self, x):
        """(..., N_0, C) full-grid data (numpy or torch) -> (..., K_0, C) on the kept vertices."""
        if isinstance(x, torch.Tensor):
            return x.index_select(-2, torch.as_tensor(self.index, device=x.device))
        return np.take(np.asarray(x), self.index, axis=-2)

    def unprune(self, y):
        """(..., K_0, C) pruned data (channels sdf, deform x/y/z, colour...) -> (..., N_0, C).

        Dropped vertices get deform 0, colour 0 and an sdf of +-1: the majority sign of the
        kept vertices adjacent to their connected dropped region (+1 on ties)."""
        as_numpy = not isinstance(y, torch.Tensor)
        t = torch.as_tensor(np.asarray(y)) if as_numpy else y
        lead = t.shape[:-2]
        k0, c = t.shape[-2:]
        t2 = t.reshape(-1, k0, c)
        n0 = self.kept[0].shape[0]
        out = t2.new_zeros(t2.shape[0], n0, c)
        dev = t2.device
        out[:, torch.as_tensor(self.index, device=dev)] = t2
        dropped = torch.as_tensor(np.flatnonzero(~self.kept[0]), device=dev)
        if len(dropped):
            fe = torch.as_tensor(self._fill_edges, device=dev)
            sign = torch.where(t2[:, fe[:, 0], 0] < 0, -1.0, 1.0).to(t2.dtype)      # (B, E)
            votes = t2.new_zeros(t2.shape[0], self._num_components)
            votes.index_add_(1, fe[:, 1], sign)
            comp = torch.as_tensor(self._fill_component, device=dev)
            out[:, dropped, 0] = torch.where(votes[:, comp] < 0, -1.0, 1.0).to(t2.dtype)
        out = out.reshape(*lead, n0, c)
        return out.numpy() if as_numpy else out


def dilate(mask: np.ndarray, edges: np.ndarray, rings: int) -> np.ndarray:
    """(N,) bool: `mask` grown by `rings` rings of grid `edges` (E, 2)."""
    m = np.asarray(mask, bool).copy()
    a, b = edges[:, 0], edges[:, 1]
    for _ in range(int(rings)):
        hit = m[a] | m[b]
        m[a[hit]] = True
        m[b[hit]] = True
    return m


def prune(hierarchy: Hierarchy, config: ModelConfig, sdf=None,
          core0: np.ndarray | None = None, rings: int | None = None) -> Pruning:
    """Prune `hierarchy` for the TetUNet of `config` given the training shapes' sdf (S, N_0)
    (raw or normalised: only the sign matters; or an iterable of (B, N_0) blocks of it, for
    a dataset too large to hold, e.g. `TetDataset.channel(0)`: the same result) or directly
    a level-0 core mask (N_0,) bool.

    rings: None (default) keeps the exact receptive field of the core (the pruned
    network's output at the core is the unpruned one's); an int keeps the core dilated by
    that many rings instead (see the module docstring)."""
    if hierarchy.pruned:
        raise ValueError("hierarchy is already pruned")
    lv0 = hierarchy.levels[0]
    shapes = None
    if core0 is None:
        core0, shapes = _core_from_sdf(sdf, lv0)
    elif sdf is not None and _is_array(sdf):
        shapes = int(1 if np.ndim(sdf) == 1 else np.shape(sdf)[0])
    core0 = np.asarray(core0, bool)
    if core0.shape != (lv0.num_vertices,) or not core0.any():
        raise ValueError("the level-0 core is empty: no training shape has a surface on this grid")
    core = push_down(hierarchy, core0)
    reference, kept = _kept(hierarchy, config, core0, core, rings)
    new_ids = []
    for k in kept:
        nid = np.full(len(k), -1, np.int64)
        nid[k] = np.arange(int(k.sum()))
        new_ids.append(nid)
    levels = []
    for lv, k, c, nid in zip(reference.levels, kept, core, new_ids):
        rows = np.flatnonzero(k)
        levels.append(replace(lv, grid=sub_grid(lv.grid, k), neighbors=_remap(lv.neighbors, rows, nid),
                              index=rows, core=c[rows] if rings is None else None))
    down = [_remap(d, np.flatnonzero(kept[l + 1]), new_ids[l]) for l, d in enumerate(hierarchy.down)]
    up = [_remap(u, np.flatnonzero(kept[l]), new_ids[l + 1]) for l, u in enumerate(hierarchy.up)]
    stats = _stats(hierarchy, kept, core, rings, shapes)
    pruned = Hierarchy(levels=levels, down=down, up=up,
                       stats={**hierarchy.stats, "pruning": stats})
    pruned.validate()

    comp, fill_edges, ncomp = _dropped_regions(lv0.grid.edges, kept[0], new_ids[0])
    return Pruning(hierarchy=pruned, reference=reference, kept=kept, core=core, stats=stats,
                   exact=rings is None, _fill_component=comp, _fill_edges=fill_edges, _num_components=ncomp)


def _core_from_sdf(sdf, lv0) -> tuple[np.ndarray, int]:
    """(level-0 core (N_0,) bool, number of shapes) of the training sdf (array or blocks)."""
    if sdf is None:
        raise ValueError("pass the training sdf (S, N) or a core mask")
    if _is_array(sdf):
        sdf = np.asarray(sdf)
        if sdf.shape[-1] != lv0.num_vertices:
            raise ValueError(f"sdf has {sdf.shape[-1]} vertices, level 0 has {lv0.num_vertices}")
    else:
        sdf = _checked_blocks(sdf, lv0.num_vertices)
    return _surface_union(sdf, lv0.grid.edges)


def _kept(hierarchy: Hierarchy, config: ModelConfig, core0: np.ndarray, core: list[np.ndarray],
          rings: int | None) -> tuple[Hierarchy, list[np.ndarray]]:
    """(reference hierarchy, kept (N_l,) bool per level): the TetUNet's exact reach of the
    core (every block must implement the reach protocol), or the core dilated by `rings`."""
    lv0 = hierarchy.levels[0]
    if rings is None:
        reference = hierarchy.with_core(core)
        with torch.device("meta"):           # structure only: no weights are allocated
            net = TetUNet(config, reference)
        for block in net.blocks():           # each must say what it reads (TypeError naming it)
            require_reach(block)
        return reference, [u | c for u, c in zip(net.reach(core0), core)]
    if rings < 0:
        raise ValueError(f"rings must be >= 0, got {rings}")
    return hierarchy, push_down(hierarchy, dilate(core0, lv0.grid.edges, rings))


def _stats(hierarchy: Hierarchy, kept: list[np.ndarray], core: list[np.ndarray],
           rings: int | None, shapes: int | None) -> dict:
    """Pruning.stats: per level counts and fractions, the overall kept fraction, the mode
    and (when known) the number of training shapes."""
    stats = {"levels": [{"resolution": lv.resolution, "vertices": lv.num_vertices,
                         "core": int(c.sum()), "kept": int(k.sum()),
                         "kept_fraction": float(k.mean()), "core_fraction": float(c.mean())}
                        for lv, k, c in zip(hierarchy.levels, kept, core)]}
    stats["kept_fraction"] = float(sum(int(k.sum()) for k in kept) / sum(len(k) for k in kept))
    stats["mode"] = "receptive-field" if rings is None else f"{int(rings)} rings"
    if shapes is not None:
        stats["shapes"] = shapes
    return stats


def _checked_blocks(blocks, n: int):
    for b in blocks:
        b = np.asarray(b)
        if b.shape[-1] != n:
            raise ValueError(f"sdf has {b.shape[-1]} vertices, level 0 has {n}")
        yield b


def _dropped_regions(edges: np.ndarray, kept: np.ndarray, new_id: np.ndarray):
    """Connected regions of the dropped vertices (grid edges among them) and the
    (pruned kept id, region) pairs of the edges between a kept vertex and a region."""
    drop = np.flatnonzero(~kept)
    if len(drop) == 0:
        return np.zeros(0, np.int64), np.zeros((0, 2), np.int64), 0
    did = np.full(len(kept), -1, np.int64)
    did[drop] = np.arange(len(drop))
    a, b = edges[:, 0], edges[:, 1]
    both = ~kept[a] & ~kept[b]
    g = coo_matrix((np.ones(int(both.sum())), (did[a[both]], did[b[both]])), shape=(len(drop),) * 2)
    ncomp, comp = connected_components(g, directed=False)
    mixed = kept[a] != kept[b]
    ka = np.where(kept[a[mixed]], a[mixed], b[mixed])
    da = np.where(kept[a[mixed]], b[mixed], a[mixed])
    fill = np.stack([new_id[ka], comp[did[da]]], axis=1).astype(np.int64)
    return comp.astype(np.int64), fill, int(ncomp)


__all__ = ["Pruning", "dilate", "prune", "push_down", "sub_grid", "surface_vertices"]
