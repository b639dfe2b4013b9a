"""Fixed kernel layouts for TetraConv on the A15 grid.

A TetraConv output vertex reads a fixed number of source rows through an index table whose
column (slot) says *which* weight block applies, so the slot of a neighbour must mean the
same thing at every vertex. Two tables are built here, both pure functions of the grids
and the seed:

- `neighbor_table(grid)`: (N, 16) = self + 15 direction bins. The bins are the k-means
  centroids (scipy.cluster.vq.kmeans2, seeded) of the 54 unit directions of the grid's
  interior edges (the same bins at every resolution).
  Plain nearest-centroid binning puts two neighbours of many interior vertices into one bin
  at k=15 (the stats count them); instead every vertex's neighbours are *assigned* to
  distinct bins by a minimum-cost matching on the cosine (scipy's linear_sum_assignment),
  so the table is collision-free by construction. A15 interior vertices have 12 or 14
  neighbours and boundary ones fewer, so with 15 bins nobody loses one (a vertex with more
  neighbours than bins would drop its worst-matched ones; the stats report drops).
- `knn_table(src, dst, k)`: (N_dst, k) = the k nearest `src` vertices of each `dst`
  vertex (scipy.spatial.cKDTree), for the strided (children) and transposed (parents)
  convolutions between levels: slot 0 is the nearest, slots 1..k-1 are k-1 direction bins
  (k-means of the offsets), filled by the same matching.

Exactness: vertex positions are lattice points, so offsets are handled as integers (in
units of 2 / (R_src R_dst)); ties in the kNN are broken by exact squared distance, then by
vertex id. The matching is solved once per distinct neighbourhood *pattern* (the sorted set
of integer offsets; the periodic lattice has few), not per vertex, then mapped back.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.cluster.vq import kmeans2
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree

from tetrapipe.pipeline.grid import TetGrid

#: Bump whenever a table's content for the same grid / config changes (cache key).
NEIGHBOR_VERSION = 2

#: Slots of a same-level TetraConv: self + 15 direction bins.
KERNEL_SIZE = 16


@dataclass(frozen=True)
class NeighborConfig:
    """Options of the bin construction.

    num_bins: direction bins of the same-level kernel (kernel = 1 + num_bins).
    seed: k-means seed (kmeans2's rng); the best of `restarts` runs (lowest distortion) wins.
    iters: k-means iterations per run.
    """

    num_bins: int = KERNEL_SIZE - 1
    seed: int = 0
    restarts: int = 8
    iters: int = 50

    def key(self) -> str:
        return f"b{self.num_bins}_s{self.seed}_r{self.restarts}_i{self.iters}"


def lattice_coords(grid: TetGrid) -> np.ndarray:
    """(N, 3) int64 lattice coordinates in [0, R] of the grid's vertices (v = -1 + p h).

    Raises ValueError if the vertices are not on the grid's lattice (not an A15 grid)."""
    r = int(grid.resolution)
    p = (grid.vertices.astype(np.float64) + 1.0) * (r / 2.0)
    q = np.rint(p)
    if np.abs(p - q).max() > 1e-3:
        raise ValueError(f"grid {grid.source}: vertices are not on the R={r} lattice")
    return q.astype(np.int64)


def boundary_vertices(grid: TetGrid) -> np.ndarray:
    """(N,) bool: vertices on the cube's boundary (a lattice coordinate equal to 0 or R)."""
    p = lattice_coords(grid)
    return np.any((p == 0) | (p == grid.resolution), axis=1)


# --------------------------------------------------------------------------- k-means bins
def direction_bins(offsets: np.ndarray, k: int, config: NeighborConfig = NeighborConfig(),
                   weighted: bool = True) -> np.ndarray:
    """(k, 3) float64 unit bin directions: k-means of the unit vectors of the integer
    `offsets` (M, 3).

    The distinct directions are clustered, each once (`weighted=False`) or with
    multiplicities proportional to how often it occurs (about 4096 points in all, at least
    one per direction, so the result hardly depends on the grid's size); best of
    `config.restarts` seeded runs; bins sorted lexicographically. Raises ValueError if there
    are fewer distinct directions than bins."""
    offsets = np.asarray(offsets, np.int64)
    code, _ = _codes(offsets[:, None, :], np.ones((len(offsets), 1), bool))
    _, first, counts = np.unique(code[:, 0], return_index=True, return_counts=True)
    u = offsets[first].astype(np.float64)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    u, inv = np.unique(np.round(u, 9), axis=0, return_inverse=True)   # parallel offsets
    counts = np.bincount(inv.reshape(-1), weights=counts)
    if len(u) < k:
        raise ValueError(f"{len(u)} distinct directions for {k} bins")
    if weighted:
        data = np.repeat(u, np.maximum(1, np.rint(4096 * counts / counts.sum())).astype(np.int64), axis=0)
    else:
        data = u
    rng = np.random.default_rng(config.seed)
    best, best_cost = None, np.inf
    for _ in range(config.restarts):
        c, lab = kmeans2(data, k, iter=config.iters, minit="++", rng=rng)
        if len(np.unique(lab)) < k:     # an empty cluster: not a usable bin set
            continue
        cost = float(((data - c[lab]) ** 2).sum())
        if cost < best_cost - 1e-12:
            best, best_cost = c, cost
    if best is None:
        raise RuntimeError(f"k-means found no {k}-bin clustering without empty bins")
    best = best / np.linalg.norm(best, axis=1, keepdims=True)
    # canonical bin order (lexicographic on rounded directions): independent of k-means' labels
    order = np.lexsort(np.round(best, 6).T[::-1])
    return best[order]


def _codes(offsets: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, int]:
    """(N, m) int64 code of each integer offset (N, m, 3), monotone in the offset's
    lexicographic order; invalid entries get `sentinel`, larger than every code."""
    m = int(np.abs(offsets[valid]).max()) + 1 if valid.any() else 1
    side = 2 * m + 1
    o = offsets.astype(np.int64) + m
    code = (o[..., 0] * side + o[..., 1]) * side + o[..., 2]
    sentinel = side ** 3
    return np.where(valid, code, sentinel), sentinel


def assign_bins(offsets: np.ndarray, valid: np.ndarray, bins: np.ndarray) -> tuple[np.ndarray, dict]:
    """Distinct bins for the entries of each row by minimum total cosine cost.

    offsets (N, m, 3) int64 integer offsets, valid (N, m) bool, bins (k, 3) unit.
    Returns slots (N, m) int64: the bin of each valid entry, distinct within a row; -1 for
    invalid entries and for entries dropped because the row has more than k valid ones (the
    worst-matched). Also stats: patterns solved, min/mean cosine of placed entries, drops.
    """
    n, m = valid.shape
    if n == 0:
        return np.full((0, m), -1, np.int64), {"patterns": 0, "dropped": 0}
    code, sentinel = _codes(offsets, valid)
    order = np.argsort(code, axis=1, kind="stable")
    sorted_code = np.take_along_axis(code, order, axis=1)
    sorted_off = np.take_along_axis(offsets, order[..., None], axis=1)
    pats, first, inv = np.unique(sorted_code, axis=0, return_index=True, return_inverse=True)
    inv = inv.reshape(-1)
    slots_pat = np.full(pats.shape, -1, np.int64)
    cos_pat = np.full(pats.shape, np.nan)
    for p in range(len(pats)):          # one matching per distinct pattern, not per vertex
        ok = np.flatnonzero(pats[p] != sentinel)
        if len(ok) == 0:
            continue
        d = sorted_off[first[p], ok].astype(np.float64)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        cos = d @ bins.T                                  # (len(ok), k)
        rows, cols = linear_sum_assignment(-cos)
        slots_pat[p, ok[rows]] = cols
        cos_pat[p, ok[rows]] = cos[rows, cols]
    s_sorted = slots_pat[inv]
    slots = np.empty_like(s_sorted)
    np.put_along_axis(slots, order, s_sorted, axis=1)
    c_sorted = cos_pat[inv]
    placed = s_sorted >= 0
    dropped = (sorted_code != sentinel) & ~placed
    stats = {"patterns": int(len(pats)), "dropped": int(dropped.sum()),
             "dropped_rows": int(dropped.any(axis=1).sum()),
             "min_cos": float(np.nanmin(c_sorted)) if placed.any() else None,
             "mean_cos": float(np.nanmean(np.where(placed, c_sorted, np.nan))) if placed.any() else None}
    return slots, stats


def nearest_bin_collisions(offsets: np.ndarray, valid: np.ndarray, bins: np.ndarray) -> np.ndarray:
    """(N,) bool: rows in which plain nearest-bin assignment puts two entries into one bin."""
    u = offsets.astype(np.float64)
    u /= np.maximum(np.linalg.norm(u, axis=-1, keepdims=True), 1e-12)
    lab = np.argmax(u @ bins.T, axis=-1)
    lab = np.where(valid, lab, -1 - np.arange(valid.shape[1]))       # invalid: unique dummies
    lab = np.sort(lab, axis=1)
    return np.any(lab[:, 1:] == lab[:, :-1], axis=1)


# --------------------------------------------------------------------------- same level
def _adjacency(edges: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Padded neighbour lists: (N, V) int64 ids (-1 pad) and (N, V) bool valid."""
    src = np.concatenate([edges[:, 0], edges[:, 1]])
    dst = np.concatenate([edges[:, 1], edges[:, 0]])
    o = np.lexsort((dst, src))
    src, dst = src[o], dst[o]
    deg = np.bincount(src, minlength=n)
    start = np.concatenate([[0], np.cumsum(deg)[:-1]])
    rank = np.arange(len(src)) - start[src]
    nb = np.full((n, max(1, int(deg.max()))), -1, np.int64)
    nb[src, rank] = dst
    return nb, nb >= 0


def neighbor_table(grid: TetGrid, config: NeighborConfig = NeighborConfig()) -> tuple[np.ndarray, dict]:
    """The TetraConv neighbourhood of every vertex of an A15 grid.

    Returns ``table`` (N, 1 + num_bins) int64: column 0 the vertex itself, column 1 + b the
    grid neighbour (an endpoint of a grid edge) assigned to direction bin b, -1 where the
    vertex has none in that bin; and ``stats`` (JSON-able): vertex counts (interior /
    boundary), valences, the bins, how many vertices plain nearest-bin assignment would give
    a collision (interior and boundary), collisions after the assignment (always 0), dropped
    neighbours, and the cosine between neighbour directions and their bins.
    """
    n = grid.num_vertices
    p = lattice_coords(grid)
    nb, valid = _adjacency(grid.edges, n)
    off = np.where(valid[..., None], p[np.maximum(nb, 0)] - p[:, None, :], 0)
    boundary = np.any((p == 0) | (p == grid.resolution), axis=1)
    interior = ~boundary
    pool = off[interior][valid[interior]] if interior.any() else off[valid]
    # each interior direction once: in the infinite A15 tiling all 54 occur equally often,
    # so the bins are the same at every resolution
    bins = direction_bins(pool, config.num_bins, config, weighted=False)
    slots, astats = assign_bins(off, valid, bins)
    table = np.full((n, 1 + config.num_bins), -1, np.int64)
    table[:, 0] = np.arange(n)
    r, c = np.nonzero(slots >= 0)
    table[r, 1 + slots[r, c]] = nb[r, c]
    plain = nearest_bin_collisions(off, valid, bins)
    deg = valid.sum(axis=1)
    stats = {
        "resolution": int(grid.resolution), "num_vertices": int(n),
        "interior": int(interior.sum()), "boundary": int(boundary.sum()),
        "valence_interior": _hist(deg[interior]), "valence_boundary": _hist(deg[boundary]),
        "kernel": int(1 + config.num_bins), "bins": np.round(bins, 6).tolist(),
        "kmeans_collisions_interior": int((plain & interior).sum()),
        "kmeans_collisions_boundary": int((plain & boundary).sum()),
        "collisions": int(table_collisions(table).sum()),
        "dropped": astats["dropped"], "dropped_vertices": astats["dropped_rows"],
        "dropped_interior": int((valid & (slots < 0))[interior].sum()),
        "patterns": astats["patterns"], "min_cos": astats["min_cos"], "mean_cos": astats["mean_cos"],
        "config": config.key(), "version": NEIGHBOR_VERSION,
    }
    return table, stats


def table_collisions(table: np.ndarray) -> np.ndarray:
    """(N,) bool: rows of a neighbour table listing one vertex in two slots."""
    t = np.sort(table, axis=1)
    return np.any((t[:, 1:] == t[:, :-1]) & (t[:, 1:] >= 0), axis=1)


def _hist(values: np.ndarray) -> dict:
    u, c = np.unique(values, return_counts=True)
    return {str(int(a)): int(b) for a, b in zip(u, c)}


# --------------------------------------------------------------------------- between levels
def knn_table(src: TetGrid, dst: TetGrid, k: int = 8,
              config: NeighborConfig = NeighborConfig()) -> tuple[np.ndarray, dict]:
    """The k nearest `src` vertices of every `dst` vertex, in a fixed kernel layout.

    Returns ``table`` (N_dst, k) int64 into `src` (slot 0: the nearest; slots 1..k-1: the
    others, one per direction bin of a (k-1)-means of their offsets, assigned without
    collision) and ``stats``: counts, the share of `src` vertices no row lists ("uncovered":
    they would not reach the other level), distances in units of the src spacing, ties cut
    at the k-th neighbour, matching quality.

    For the strided conv (down) `dst` is the coarser level and the rows are children; for the
    transposed conv (up) `dst` is the finer level and the rows are parents.
    """
    if k < 2:
        raise ValueError(f"k must be >= 2, got {k}")
    if src.num_vertices < k + 1:
        raise ValueError(f"src grid has {src.num_vertices} vertices, fewer than k + 1 = {k + 1}")
    rs, rd = int(src.resolution), int(dst.resolution)
    ps, pd = lattice_coords(src), lattice_coords(dst)
    extra = min(src.num_vertices, k + 16)
    _, cand = cKDTree(src.vertices.astype(np.float64)).query(dst.vertices.astype(np.float64), k=extra)
    # exact integer offsets: 2 (p_s / R_s - p_d / R_d) in units of 2 / (R_s R_d)
    off = ps[cand] * rd - pd[:, None, :] * rs                          # (N_dst, extra, 3)
    d2 = (off ** 2).sum(axis=2)
    o = np.lexsort((cand, d2), axis=1)
    cand, off, d2 = (np.take_along_axis(a, o if a.ndim == 2 else o[..., None], axis=1)
                     for a in (cand, off, d2))
    ties_cut = int((d2[:, k - 1] == d2[:, k]).sum()) if extra > k else 0
    cand, off, d2 = cand[:, :k], off[:, :k], d2[:, :k]
    rest_off = off[:, 1:]
    bins = direction_bins(rest_off.reshape(-1, 3), k - 1, config)
    slots, astats = assign_bins(rest_off, np.ones(rest_off.shape[:2], bool), bins)
    table = np.empty((len(cand), k), np.int64)
    table[:, 0] = cand[:, 0]
    rows = np.repeat(np.arange(len(cand)), k - 1)
    table[rows, 1 + slots.ravel()] = cand[:, 1:].ravel()
    covered = np.zeros(src.num_vertices, bool)
    covered[table.ravel()] = True
    dist = np.sqrt(d2.astype(np.float64)) * (2.0 / (rs * rd)) / src.spacing
    stats = {
        "src_resolution": rs, "dst_resolution": rd, "k": int(k),
        "num_src": int(src.num_vertices), "num_dst": int(dst.num_vertices),
        "uncovered": int((~covered).sum()), "uncovered_fraction": float((~covered).mean()),
        "max_distance_h": float(dist.max()), "mean_distance_h": float(dist.mean()),
        "nearest_max_distance_h": float(dist[:, 0].max()), "ties_cut": ties_cut,
        "collisions": int(table_collisions(table).sum()), "patterns": astats["patterns"],
        "bins": np.round(bins, 6).tolist(), "min_cos": astats["min_cos"],
        "mean_cos": astats["mean_cos"], "config": config.key(), "version": NEIGHBOR_VERSION,
    }
    if astats["dropped"]:
        raise RuntimeError("square assignment dropped an entry")       # cannot happen: k-1 x k-1
    return table, stats


__all__ = ["KERNEL_SIZE", "NEIGHBOR_VERSION", "NeighborConfig", "assign_bins", "boundary_vertices",
           "direction_bins", "knn_table", "lattice_coords", "nearest_bin_collisions",
           "neighbor_table", "table_collisions"]
