"""The A15 tetrahedral grid on [-1, 1]^3 (Quartet's acute tile, as TetraDiffusion uses).

Construction (all in integer lattice coordinates, so every test below is exact):

1. The tile. The A15 sites (8 per period-4 block, in lattice units dx)
   ``(0,0,2) (2,2,0) (1,0,0) (3,0,0) (2,1,2) (2,3,2) (0,2,1) (0,2,3)`` have a *unique*
   Delaunay tetrahedralisation (every circumsphere passes through exactly 4 sites and
   holds none inside; `tests/test_grid.py` checks this with exact rationals). So qhull's
   answer on a small patch does not depend on its tie-breaking: the 46 tets whose centroid
   falls in one 4^3 block are taken as the tile and checked (count 46, volume 64).
2. The background. The tile is repeated over the blocks that can touch the cube
   ``[0, R]^3`` (vectorised, no Delaunay of the whole grid, so R=128 takes seconds).
3. The boundary: stuffing by exact clipping. The cube is cut by its six face planes in
   turn. On this lattice a tet that straddles a face plane always has one vertex inside,
   two on the plane and one outside, and the crossing edge is an axis edge of length 2dx
   from -1dx to +1dx; the clipped part is then exactly the tet with its outside vertex
   moved to the edge midpoint, a lattice point on the face. (Any other pattern, or a
   non-lattice cut point, raises: it would mean the tile is wrong.) The result covers the
   closed cube exactly: the sum of integer determinants equals 6 R^3, checked on every
   build, and no tet is degenerate (the smallest has volume dx^3/3).

Why this boundary (``boundary="cube"``, the default): the grid must cover the whole cube
(shapes normalised to [-1,1] touch its faces). Quartet's own stuffing (``quartet
cube.obj 1/R``, which nvdiffrec and TetraDiffusion ship) keeps the background tets with
no outside vertex plus the straddling tets whose other vertices lie strictly inside; it
leaves slivers along the 12 cube edges empty (the 8 corners are not even vertices).
Face-by-face clipping is the same construction with that gap filled: its tets are
Quartet's tets plus ``9R - 12`` tets along the cube edges, its vertices Quartet's plus
``3R`` on the cube edges and corners:

    V = R^3/8 + 15R^2/16 + 9R/4 + 2,    T = 23R^3/32 + 9R^2/8 + R/2
    (R=32: 5,130 / 24,720 vs Quartet's 5,034 / 24,444; R=128: +0.14% V, +0.07% T)

``boundary="quartet"`` reproduces Quartet's cube exactly (same vertex set, same tets,
counts V = R^3/8 + 15R^2/16 - 3R/4 + 2, T = 23R^3/32 + 9R^2/8 - 17R/2 + 12), in Quartet's
axis convention: its tile is this module's with the x and y axes swapped, so its vertex set
equals the grid files TetraDiffusion and nvdiffrec ship (``{R}_tets.npz``; checked against
two of them in tests/test_td.py), in another vertex order. It does not cover the cube's edges.

Vertex order: along a Morton (Z-order) curve of the integer lattice coordinates, so
vertices close in space are close in memory (gathers over tet / edge neighbours stay
local). Tets: vertex ids ascending, then the last two swapped where needed for positive
orientation; tets sorted lexicographically by those ids. Edges: sorted pairs, rows in
lexicographic order. Everything is a pure function of R: same bytes on every run/machine.
"""
from __future__ import annotations

import functools
import hashlib
import logging
import math
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tetrapipe.pipeline import atomic
from tetrapipe.pipeline.atomic import save_npz, write_bytes
from tetrapipe.pipeline.paths import cache_dir as _cache_root

log = logging.getLogger(__name__)

#: Bump whenever the generator's output (vertices, tets, their order) changes.
GENERATOR_VERSION = 2   # 2: boundary="quartet" in Quartet's axis convention

#: A15 sites of one period-4 block, in lattice units (Quartet's acute tile).
A15_SITES = np.array(
    [(0, 0, 2), (2, 2, 0), (1, 0, 0), (3, 0, 0), (2, 1, 2), (2, 3, 2), (0, 2, 1), (0, 2, 3)],
    dtype=np.int64)

#: Local edge order of `TetGrid.tet_edges` (marching tets relies on exactly this order).
LOCAL_EDGES = ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))

#: Mean edge length of the infinite A15 tetrahedralisation in lattice units:
#: per block 6 edges of length 2, 24 of sqrt(5), 24 of sqrt(6) (tests re-derive it).
A15_MEAN_EDGE = (6 * 2 + 24 * math.sqrt(5) + 24 * math.sqrt(6)) / 54

BOUNDARIES = ("cube", "quartet")

#: The largest resolution a grid file (or a document naming a generated grid) may have: the
#: largest preset is R=192 (paper192); R=256 is ~2.2M vertices / 12M tets. A file whose
#: vertex spacing implies more is refused before any search (issue 27, item 1).
MAX_RESOLUTION = 256
#: A grid file's array caps, checked from its .npy headers before anything is decompressed:
#: twice Quartet's counts at MAX_RESOLUTION.
MAX_GRID_VERTICES = 2 * (MAX_RESOLUTION ** 3 // 8 + 15 * MAX_RESOLUTION ** 2 // 16 + 3 * MAX_RESOLUTION)
MAX_GRID_TETS = 2 * (23 * MAX_RESOLUTION ** 3 // 32 + 9 * MAX_RESOLUTION ** 2 // 8 + MAX_RESOLUTION)

_EDGE_I = np.array([e[0] for e in LOCAL_EDGES])
_EDGE_J = np.array([e[1] for e in LOCAL_EDGES])


@dataclass(frozen=True, eq=False)
class TetGrid:
    """A tetrahedral grid on [-1, 1]^3.

    vertices  (N, 3) float32 in [-1, 1]^3
    tets      (T, 4) int64, every tet positively oriented: det[v1-v0, v2-v0, v3-v0] > 0
    edges     (E, 2) int64, unique, each row i < j, rows in lexicographic order
    tet_edges (T, 6) int64, index into `edges` of each tet's edges in `LOCAL_EDGES` order
    spacing   lattice spacing h = 2 / resolution (world units)
    resolution R (inferred for loaded grids)
    source    "a15", "a15-quartet", or the path of a loaded file
    frame     loaded grids: {"lo": [3], "hi": [3]}, the file's bounding box, mapped affinely
              onto [-1, 1]^3 (our frame); None for generated grids

    The arrays are plain writable numpy arrays (so consumers can wrap them with
    `torch.from_numpy`); do not modify them in place. `hash` is computed from their
    current content on each access (~0.1 s at R=128).
    """

    vertices: np.ndarray
    tets: np.ndarray
    edges: np.ndarray
    tet_edges: np.ndarray
    spacing: float
    resolution: int
    source: str
    frame: dict | None = None

    @property
    def num_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def num_tets(self) -> int:
        return int(self.tets.shape[0])

    @property
    def hash(self) -> str:
        """sha256 hex of the vertex (little-endian float32) and tet (little-endian int64)
        bytes, with their shapes: identifies the grid in dataset records."""
        h = hashlib.sha256()
        h.update(f"tetgrid:{self.vertices.shape[0]}:{self.tets.shape[0]}:".encode())
        h.update(np.ascontiguousarray(self.vertices, dtype="<f4").tobytes())
        h.update(np.ascontiguousarray(self.tets, dtype="<i8").tobytes())
        return h.hexdigest()


# --------------------------------------------------------------------------- geometry
def tet_determinants(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """(T,) det[v1-v0, v2-v0, v3-v0] (= 6 x signed volume) of `tets` (T, 4) over
    `points` (N, 3). Exact for integer points (computed in their dtype); float64 else."""
    p = points if np.issubdtype(points.dtype, np.integer) else points.astype(np.float64)
    x = p[tets]
    return _det(x)


def _det(x: np.ndarray) -> np.ndarray:
    """(T,) determinant of (T, 4, 3) corner arrays."""
    a, b, c = x[:, 1] - x[:, 0], x[:, 2] - x[:, 0], x[:, 3] - x[:, 0]
    return np.einsum("ij,ij->i", a, np.cross(b, c))


def dihedral_angles(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """(T, 6) float64 interior dihedral angles in degrees, at the edges in `LOCAL_EDGES`
    order, of `tets` (T, 4) int over `points` (N, 3)."""
    x = points.astype(np.float64)[tets]                     # (T, 4, 3)
    faces = np.array([[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]])  # opposite vertex k
    f = x[:, faces]                                          # (T, 4, 3, 3)
    n = np.cross(f[:, :, 1] - f[:, :, 0], f[:, :, 2] - f[:, :, 0])
    # orient each face normal away from its opposite vertex
    inward = np.einsum("tkj,tkj->tk", n, x - f[:, :, 0]) > 0
    n = np.where(inward[..., None], -n, n)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    # the edge (i, j) is shared by the faces opposite the two other vertices (k, l)
    other = np.array([[k for k in range(4) if k not in e] for e in LOCAL_EDGES])
    cos = np.einsum("tej,tej->te", n[:, other[:, 0]], n[:, other[:, 1]])
    return 180.0 - np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def build_edges(tets: np.ndarray, num_vertices: int) -> tuple[np.ndarray, np.ndarray]:
    """Unique edges of `tets` (T, 4) int64.

    Returns ``edges`` (E, 2) int64 (rows i < j, lexicographic) and ``tet_edges`` (T, 6)
    int64: the row of `edges` holding each tet's local edge in `LOCAL_EDGES` order.
    """
    a, b = tets[:, _EDGE_I], tets[:, _EDGE_J]
    key = np.minimum(a, b) * np.int64(num_vertices) + np.maximum(a, b)  # monotone in (i, j)
    uniq, inv = np.unique(key.ravel(), return_inverse=True)
    edges = np.stack([uniq // num_vertices, uniq % num_vertices], axis=1)
    return edges, inv.reshape(-1, 6).astype(np.int64)


# --------------------------------------------------------------------------- the A15 tile
def a15_sites(lo: int, hi: int) -> np.ndarray:
    """(M, 3) int64: every A15 site with all coordinates in [lo, hi] (lattice units)."""
    blocks = np.arange(lo // 4 - 1, hi // 4 + 1) * 4
    g = np.stack(np.meshgrid(blocks, blocks, blocks, indexing="ij"), -1).reshape(-1, 1, 3)
    p = (g + A15_SITES).reshape(-1, 3)
    return p[np.all((p >= lo) & (p <= hi), axis=1)]


@functools.lru_cache(maxsize=1)
def a15_tile() -> np.ndarray:
    """(46, 4, 3) int64: lattice coordinates of the A15 tets whose centroid lies in the
    block [0, 4)^3, each positively oriented, in a canonical (sorted) order.

    Taken from qhull's Delaunay of the sites in [-8, 12]^3: the A15 Delaunay is unique
    (no five cospherical sites on an empty sphere), so the result does not depend on qhull.
    """
    # deferred, not optional: status imports this module (grid_from_doc) and stays
    # scipy-free; only a grid built anew (no cache file) needs qhull, once per process
    from scipy.spatial import Delaunay

    p = a15_sites(-8, 12)
    x = p[Delaunay(p.astype(np.float64)).simplices]          # (T, 4, 3)
    x = x[_det(x) != 0]                                      # hull slivers of the patch
    x = x[np.all(np.floor_divide(x.sum(axis=1), 16) == 0, axis=1)]  # 4*centroid in [0,16)
    # canonical: corners sorted lexicographically, last two swapped for orientation,
    # tets sorted by their flattened corners
    code = (x[..., 0] + 64) * 65536 + (x[..., 1] + 64) * 256 + (x[..., 2] + 64)
    x = np.take_along_axis(x, np.argsort(code, axis=1)[..., None], axis=1)
    neg = _det(x) < 0
    x[neg, 2:] = x[neg, 2:][:, ::-1]
    x = x[np.lexsort(x.reshape(len(x), -1).T[::-1])]
    if len(x) != 46 or int(_det(x).sum()) != 6 * 64:
        raise RuntimeError(f"A15 tile has {len(x)} tets, volume {_det(x).sum() / 6}; expected 46, 64")
    return x


# --------------------------------------------------------------------------- generation
def _check_resolution(resolution: int) -> int:
    if isinstance(resolution, bool) or not isinstance(resolution, (int, np.integer)):
        raise ValueError(f"resolution must be an int, got {resolution!r}")
    r = int(resolution)
    if r <= 0 or r % 4:
        raise ValueError(f"resolution must be a positive multiple of 4 (the A15 period), got {r}")
    return r


def _background(r: int) -> tuple[np.ndarray, np.ndarray]:
    """The A15 tiling around [0, r]^3 as (T, 4, 3) int32 lattice coordinates, in two parts:
    the tets inside the closed cube, and those that reach outside it but overlap its
    interior (the only ones clipping has to look at). Tets with no volume in the cube are
    left out. Blocks -1 .. r/4 suffice: a tet lies within 2.5 dx of its centroid.

    Both tests are per axis, so they are made on (blocks, 46) tables and combined by
    broadcasting; only the selected tets are materialised.
    """
    tile = a15_tile().astype(np.int32)                       # (46, 4, 3)
    base = np.arange(-1, r // 4 + 1, dtype=np.int32) * 4     # (B,) block origins
    lo = base[:, None, None] + tile.min(axis=1)[None]        # (B, 46, 3) corner bounds
    hi = base[:, None, None] + tile.max(axis=1)[None]

    def outer(m: np.ndarray) -> np.ndarray:                  # (B, 46, 3) -> (B, B, B, 46)
        return m[:, None, None, :, 0] & m[None, :, None, :, 1] & m[None, None, :, :, 2]

    def place(mask: np.ndarray) -> np.ndarray:
        bx, by, bz, t = np.nonzero(mask)
        return tile[t] + np.stack([base[bx], base[by], base[bz]], axis=1)[:, None, :]

    closed = outer((lo >= 0) & (hi <= r))
    overlap = outer((hi > 0) & (lo < r))
    return place(closed), place(overlap & ~closed)


def _clip(x: np.ndarray, axis: int, plane: int, keep_above: bool) -> np.ndarray:
    """Clip tets (T, 4, 3) int to the half-space x[axis] >= plane (or <= plane).

    Straddling tets must have one inside corner, two on the plane and one outside, with an
    integer crossing point: the outside corner is replaced by it (the exact clipped part).
    """
    s = x[:, :, axis] - plane
    if not keep_above:
        s = -s
    n_in, n_out = (s > 0).sum(axis=1), (s < 0).sum(axis=1)
    keep = (n_out == 0) & (n_in > 0)
    cross = (n_out > 0) & (n_in > 0)
    y, sy = x[cross], s[cross]
    if not np.all((n_in[cross] == 1) & (n_out[cross] == 1)):
        raise RuntimeError("A15 clipping met a straddling tet with two corners on one side")
    rows = np.arange(len(y))
    i_in, i_out = np.argmax(sy > 0, axis=1), np.argmax(sy < 0, axis=1)
    a, b = y[rows, i_in], y[rows, i_out]
    twice = a + b
    if np.any(twice % 2) or np.any(sy[rows, i_in] != -sy[rows, i_out]):
        raise RuntimeError("A15 clipping met a crossing edge whose cut is not a lattice point")
    y[rows, i_out] = twice // 2
    return np.concatenate([x[keep], y])


def _quartet_cut(x: np.ndarray, r: int) -> np.ndarray:
    """Quartet's stuffing of the tets (T, 4, 3) that reach outside [0, r]^3: only a tet with
    one corner strictly inside, two on the surface and one outside is kept, its outside
    corner moved to the crossing edge's midpoint (a lattice point on a face)."""
    inside = np.all((x > 0) & (x < r), axis=2)
    outside = ~np.all((x >= 0) & (x <= r), axis=2)
    n_in, n_out = inside.sum(axis=1), outside.sum(axis=1)
    cut = (n_in == 1) & (n_out == 1)
    y = x[cut]
    rows = np.arange(len(y))
    i_out = np.argmax(outside[cut], axis=1)
    twice = y[rows, np.argmax(inside[cut], axis=1)] + y[rows, i_out]
    if np.any(twice % 2):
        raise RuntimeError("Quartet stuffing met a crossing edge whose cut is not a lattice point")
    y[rows, i_out] = twice // 2
    return y


def _morton(p: np.ndarray) -> np.ndarray:
    """(N,) uint64 Morton code of (N, 3) non-negative integer coordinates < 2^21."""
    def spread(v: np.ndarray) -> np.ndarray:
        v = v.astype(np.uint64) & np.uint64(0x1FFFFF)
        for shift, mask in ((32, 0x1F00000000FFFF), (16, 0x1F0000FF0000FF), (8, 0x100F00F00F00F00F),
                            (4, 0x10C30C30C30C30C3), (2, 0x1249249249249249)):
            v = (v | (v << np.uint64(shift))) & np.uint64(mask)
        return v
    return (spread(p[:, 0]) << np.uint64(2)) | (spread(p[:, 1]) << np.uint64(1)) | spread(p[:, 2])


def a15_lattice(resolution: int, boundary: str = "cube") -> tuple[np.ndarray, np.ndarray]:
    """The A15 grid of the cube [0, R]^3 in integer lattice coordinates.

    Returns ``points`` (N, 3) int64 in [0, R] (Morton order, all used) and ``tets``
    (T, 4) int64 (positively oriented, canonical order; see the module docstring).
    """
    r = _check_resolution(resolution)
    if boundary not in BOUNDARIES:
        raise ValueError(f"boundary must be one of {BOUNDARIES}, got {boundary!r}")
    inner, outer = _background(r)
    if boundary == "cube":
        for axis in range(3):
            outer = _clip(outer, axis, 0, keep_above=True)
            outer = _clip(outer, axis, r, keep_above=False)
        x = np.concatenate([inner, outer])
    else:
        x = np.concatenate([inner, _quartet_cut(outer, r)])
        # Quartet's axis convention: x and y swapped (a reflection, so two corners swap too
        # to keep every tet positively oriented)
        x = x[:, :, [1, 0, 2]][:, [0, 1, 3, 2]]

    # vertices: the used lattice points, numbered along the Morton curve
    side = r + 1
    key = ((x[..., 0].astype(np.int64) * side) + x[..., 1]) * side + x[..., 2]   # (T, 4)
    used = np.zeros(side ** 3, dtype=bool)
    used[key.ravel()] = True
    ukeys = np.flatnonzero(used)
    pts = np.stack([ukeys // (side * side), (ukeys // side) % side, ukeys % side], axis=1)
    order = np.argsort(_morton(pts), kind="stable")
    pts = pts[order]
    ids = np.empty(side ** 3, dtype=np.int64)
    ids[ukeys[order]] = np.arange(len(pts))
    # canonical corners: ids ascending, then the last two swapped where that sort was an
    # odd permutation of the (positively oriented) lattice order; tets in lexicographic order
    raw = ids[key]
    odd = np.zeros(len(raw), dtype=bool)
    for i, j in LOCAL_EDGES:
        odd ^= raw[:, i] > raw[:, j]
    tets = np.sort(raw, axis=1)
    order = np.lexsort(tets.T[::-1])
    tets, odd = tets[order], odd[order]
    tets[odd, 2:] = tets[odd, 2:][:, ::-1]
    det = tet_determinants(pts.astype(np.int32), tets).astype(np.int64)  # exact: |diffs| <= 3
    want = 6 * r ** 3 if boundary == "cube" else None
    if det.min() <= 0 or (want is not None and int(det.sum()) != want):
        raise RuntimeError(f"A15 grid at R={r}: min det {det.min()}, volume x6 {det.sum()} != {want}")
    return pts, tets


def build_grid(resolution: int, boundary: str = "cube") -> TetGrid:
    """Generate the A15 `TetGrid` at resolution R (no cache); see the module docstring."""
    pts, tets = a15_lattice(resolution, boundary)
    r = int(resolution)
    h = 2.0 / r
    vertices = (pts.astype(np.float64) * h - 1.0).astype(np.float32)
    edges, tet_edges = build_edges(tets, len(pts))
    return TetGrid(vertices=vertices, tets=tets, edges=edges, tet_edges=tet_edges, spacing=h,
                   resolution=r, source="a15" if boundary == "cube" else "a15-quartet")


# --------------------------------------------------------------------------- cache
def cache_path(resolution: int, cache_dir: str | Path | None = None, boundary: str = "cube") -> Path:
    """Cache file of a grid: ``<cache>/grids/a15_r064_v1.npz`` (``a15quartet_...`` for
    the Quartet boundary); the default folder is `tetrapipe.pipeline.paths.cache_dir() / "grids"`."""
    folder = Path(cache_dir) if cache_dir is not None else _cache_root() / "grids"
    stem = "a15" if boundary == "cube" else "a15quartet"
    return folder / f"{stem}_r{int(resolution):03d}_v{GENERATOR_VERSION}.npz"


def _read_cache(path: Path, resolution: int, boundary: str) -> TetGrid | None:
    """The cached grid, or None if the file is missing, stale or fails validation."""
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
        grid = TetGrid(vertices=d["vertices"], tets=d["tets"], edges=d["edges"],
                       tet_edges=d["tet_edges"], spacing=2.0 / resolution,
                       resolution=resolution, source="a15" if boundary == "cube" else "a15-quartet")
        problem = validate_grid(grid)
        if problem is None and (int(d["version"]) != GENERATOR_VERSION
                                or int(d["resolution"]) != resolution
                                or str(d["boundary"]) != boundary):
            problem = "stale header"
        if problem is None and str(d["hash"]) != grid.hash:
            problem = "hash mismatch"
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
        problem = f"unreadable ({type(exc).__name__}: {exc})"
    if problem is not None:
        log.warning("grid cache %s invalid (%s); regenerating", path, problem)
        return None
    return grid


def validate_grid(grid: TetGrid) -> str | None:
    """None if the arrays have the documented shapes/dtypes and are mutually consistent
    (indices in range, edges sorted and unique, `tet_edges` matching `tets`); else the
    first problem found."""
    v, t, e, te = grid.vertices, grid.tets, grid.edges, grid.tet_edges
    if v.dtype != np.float32 or v.ndim != 2 or v.shape[1] != 3 or len(v) < 4:
        return f"vertices {v.dtype} {v.shape}"
    if not np.all(np.isfinite(v)) or np.abs(v).max() > 1.0:
        return "vertices non-finite or outside [-1, 1]"
    for name, a, k in (("tets", t, 4), ("edges", e, 2), ("tet_edges", te, 6)):
        if a.dtype != np.int64 or a.ndim != 2 or a.shape[1] != k:
            return f"{name} {a.dtype} {a.shape}"
    if len(te) != len(t) or len(t) == 0 or len(e) == 0:
        return "array lengths disagree"
    if t.min() < 0 or t.max() >= len(v) or e.min() < 0 or e.max() >= len(v):
        return "vertex index out of range"
    if te.min() < 0 or te.max() >= len(e):
        return "edge index out of range"
    n = np.int64(len(v))
    key = e[:, 0] * n + e[:, 1]                              # monotone in (i, j)
    if np.any(e[:, 0] >= e[:, 1]) or np.any(np.diff(key) <= 0):
        return "edges not sorted / unique"
    a, b = t[:, _EDGE_I], t[:, _EDGE_J]
    if not np.array_equal(key[te], np.minimum(a, b) * n + np.maximum(a, b)):
        return "tet_edges disagree with tets"
    return None


def make_grid(resolution: int, cache_dir: str | Path | None = None, use_cache: bool = True,
              boundary: str = "cube") -> TetGrid:
    """The A15 grid at resolution R (a positive multiple of 4), from the on-disk cache.

    `cache_dir`: folder of the cache files (default `tetrapipe.pipeline.paths.cache_dir() / "grids"`).
    With `use_cache` a valid cached file is read, a missing / corrupt / stale one is
    (re)generated and written atomically; without it the grid is generated and nothing is
    read or written. `boundary`: "cube" (default, covers [-1,1]^3) or "quartet".
    """
    r = _check_resolution(resolution)
    if boundary not in BOUNDARIES:
        raise ValueError(f"boundary must be one of {BOUNDARIES}, got {boundary!r}")
    if not use_cache:
        return build_grid(r, boundary)
    path = cache_path(r, cache_dir, boundary)
    grid = _read_cache(path, r, boundary)
    if grid is None:
        grid = build_grid(r, boundary)
        save_npz(path, compressed=True, vertices=grid.vertices, tets=grid.tets,
                 edges=grid.edges, tet_edges=grid.tet_edges, resolution=np.int64(r),
                 version=np.int64(GENERATOR_VERSION), boundary=np.str_(boundary),
                 hash=np.str_(grid.hash))
    return grid


# --------------------------------------------------------------------------- external grids
def load_grid(path: str | Path) -> TetGrid:
    """Load an nvdiffrec / Quartet-style grid: .npz with ``vertices`` (N, 3) and
    ``indices`` (T, 4) (``tets`` is accepted too, so a `make_grid` cache file loads).

    Vertices are mapped affinely, per axis, from their bounding box onto [-1, 1]^3; tets
    are reoriented to positive orientation (last two corners swapped) and degenerate ones
    (|det| <= 1e-6 x the median |det|, e.g. repeated corners) dropped. Vertex order and
    ids are kept as in the file (so per-vertex data made for the file still lines up),
    even for vertices no tet uses. The resolution is the lattice's, R = 2/h, when all
    coordinates lie on a lattice of spacing h = 2/R; otherwise estimated from the mean edge
    length (A15: 2.305 h). Raises ValueError naming the file for a malformed file.
    """
    path = Path(path)

    def bad(why: str) -> ValueError:
        return ValueError(f"{path}: not a tet grid file ({why})")

    try:
        heads = atomic.npz_headers(path)
    except ValueError as exc:
        raise bad(f"unreadable: {exc}") from None
    for key, cap, width in (("vertices", MAX_GRID_VERTICES, 3), ("indices", MAX_GRID_TETS, 4),
                            ("tets", MAX_GRID_TETS, 4)):
        h = heads.get(key)
        if h is not None and h.nbytes > cap * width * 8:
            raise bad(f"'{key}' declares shape {h.shape} ({h.nbytes} bytes uncompressed); a grid "
                      f"file holds at most {cap} rows (R <= {MAX_RESOLUTION}), nothing was "
                      f"decompressed")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: np.asarray(z[k]) for k in z.files if k in ("vertices", "indices", "tets")}
            files = sorted(z.files)
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise bad(f"unreadable: {exc}") from exc
    if "vertices" not in arrays or not {"indices", "tets"} & arrays.keys():
        raise bad(f"needs 'vertices' and 'indices', has {files}")
    v, t = arrays["vertices"], arrays.get("indices", arrays.get("tets"))
    if v.ndim != 2 or v.shape[1] != 3 or len(v) < 4 or v.dtype.kind not in "fiu":
        raise bad(f"vertices must be (N>=4, 3) numbers, got {v.dtype} {v.shape}")
    if t.ndim != 2 or t.shape[1] != 4 or len(t) == 0 or not np.issubdtype(t.dtype, np.integer):
        raise bad(f"indices must be (T>=1, 4) integers, got {t.dtype} {t.shape}")
    v = v.astype(np.float64)
    if not np.all(np.isfinite(v)):
        raise bad("non-finite vertex coordinates")
    t = t.astype(np.int64)
    if t.min() < 0 or t.max() >= len(v):
        raise bad(f"indices out of range [0, {len(v)}): min {t.min()}, max {t.max()}")
    lo, hi = v.min(axis=0), v.max(axis=0)
    with np.errstate(over="ignore", invalid="ignore"):
        extent = hi - lo
    if not np.all(np.isfinite(extent)):
        raise bad(f"vertex coordinates overflow: the bounding box extent is not finite "
                  f"(largest |coordinate| {np.abs(v).max():.3g})")
    if np.any(extent <= 0):
        raise bad(f"zero extent along an axis (bbox {lo} .. {hi})")
    v = np.clip((v - lo) / extent * 2.0 - 1.0, -1.0, 1.0)

    det = tet_determinants(v, t)
    scale = np.median(np.abs(det))
    good = np.abs(det) > 1e-6 * scale
    if not good.any():
        raise bad("every tet is degenerate")
    t, det = t[good], det[good]
    neg = det < 0
    t[neg, 2:] = t[neg, 2:][:, ::-1]
    _check_cover(t, det, len(v), v, bad)

    edges, tet_edges = build_edges(t, len(v))
    r = _infer_resolution(v, edges, bad)
    return TetGrid(vertices=v.astype(np.float32), tets=t, edges=edges, tet_edges=tet_edges,
                   spacing=2.0 / r, resolution=r, source=str(path),
                   frame={"lo": lo.tolist(), "hi": hi.tolist()})


def _check_cover(t: np.ndarray, det: np.ndarray, n: int, v: np.ndarray, bad) -> None:
    """A grid's tets must be distinct, use most of its vertices, span its bounding box and
    fill it (total volume within [1/2, 1 + 1e-6] of the box [-1, 1]^3's): a few tets next to
    unused corner vertices, or copies of one tet, are not a grid (issue 27, items 1 and 15)."""
    key = np.sort(t, axis=1)
    uniq = np.unique(key, axis=0)
    if len(uniq) != len(t):
        raise bad(f"{len(t) - len(uniq)} duplicate tet(s) (the same four corners twice)")
    used = np.zeros(n, bool)
    used[t.ravel()] = True
    if used.sum() * 2 < n:
        raise bad(f"its tets use {int(used.sum())} of its {n} vertices (a grid uses most)")
    ulo, uhi = v[used].min(axis=0), v[used].max(axis=0)
    if np.any(ulo > -0.99) or np.any(uhi < 0.99):
        raise bad(f"its tets span only [{ulo.round(3).tolist()}, {uhi.round(3).tolist()}] of "
                  f"the vertices' bounding box mapped to [-1, 1]^3")
    volume = float(np.abs(det).sum()) / 6.0
    if not 4.0 <= volume <= 8.0 * (1 + 1e-6):
        raise bad(f"its tets fill {volume / 8:.3g} of the bounding box (a grid fills it once)")


def file_sha256(path: str | Path) -> str:
    """sha256 hex of a file's bytes (a grid file's identity before loading)."""
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def resolve_grid(resolution: int | None = None, grid_file: str | Path | None = None,
                 cache_dir: str | Path | None = None, boundary: str = "cube") -> TetGrid:
    """The grid a fit or build runs on: `load_grid(grid_file)` when a file is given (its R is
    the file's; a different `resolution` raises ValueError), else `make_grid(resolution,
    boundary=boundary)`."""
    if grid_file is None:
        if resolution is None:
            raise ValueError("need a resolution or a grid file")
        return make_grid(resolution, cache_dir=cache_dir, boundary=boundary)
    if boundary != "cube":
        raise ValueError("a grid file brings its own boundary: leave --boundary out with --grid")
    path = Path(grid_file).absolute()
    if not path.is_file():
        raise ValueError(f"{path}: grid file not found")
    grid = load_grid(path)
    if resolution is not None and int(resolution) != grid.resolution:
        raise ValueError(f"{path}: the grid file is R={grid.resolution}, but resolution "
                         f"{resolution} was asked for (leave --resolution out with --grid)")
    return grid


#: Name of a dataset's copy of its external grid file (OUT/, consolidated/, a training run).
GRID_FILE_NAME = "grid.npz"


def copy_grid_file(src: str | Path, folder: str | Path) -> Path:
    """Copy an external grid file's bytes into ``folder/grid.npz`` (atomic; skipped when the
    copy is already identical), so a dataset does not depend on the user's path."""
    src, dest = Path(src), Path(folder) / GRID_FILE_NAME
    data = src.read_bytes()
    if not (dest.is_file() and dest.read_bytes() == data):
        write_bytes(dest, data)
    return dest


def grid_from_doc(doc: dict, folder: str | Path | None = None) -> TetGrid:
    """The grid a dataset or record document describes (`grid_meta`, build.json's "grid",
    splits.json's facts): ``doc["file"]`` (a copy in `folder`, see `copy_grid_file`) when
    present, else ``folder/grid.npz`` or the file named by ``doc["source"]`` for a loaded
    grid, else the generated A15 grid of ``doc["resolution"]`` (boundary from the source).
    Its hash must equal ``doc["hash"]`` (ValueError)."""
    name, src = doc.get("file"), doc.get("source")
    if not name and src and src not in ("a15", "a15-quartet"):
        copy = None if folder is None else Path(folder) / GRID_FILE_NAME
        name = str(copy) if copy is not None and copy.is_file() else src
    if name:
        path = Path(name) if (Path(name).is_absolute() or folder is None) else Path(folder) / name
        if not path.is_file():
            raise ValueError(f"{path}: the grid file is missing")
        grid = load_grid(path)
    else:
        boundary = "quartet" if doc.get("source") == "a15-quartet" else "cube"
        grid = make_grid(check_doc_resolution(doc.get("resolution")), boundary=boundary)
    want = doc.get("hash")
    if want and grid.hash != want:
        raise ValueError(f"grid R={grid.resolution} ({grid.source}) has hash {grid.hash[:12]}, "
                         f"the dataset's is {str(want)[:12]}")
    return grid


def check_doc_resolution(value, what: str = "grid resolution") -> int:
    """A resolution read from a document (meta.json, build.json, a checkpoint): a positive
    multiple of 4 and at most MAX_RESOLUTION, else ValueError, before any grid is built (a
    crafted 512 would otherwise cost minutes and tens of GB in make_grid)."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{what} {value!r} is not an integer")
    r = int(value)
    if r > MAX_RESOLUTION:
        raise ValueError(f"{what} {r} is above the cap of {MAX_RESOLUTION} "
                         f"(tetrapipe.pipeline.grid.MAX_RESOLUTION); refused before building it")
    return _check_resolution(r)


def grid_meta(grid: TetGrid) -> dict:
    """What a record's meta.json says about its grid: resolution, hash, spacing, vertex
    count, source ("a15", "a15-quartet" or the file), and for a file its frame (bbox)."""
    doc = {"resolution": grid.resolution, "hash": grid.hash, "spacing": grid.spacing,
           "num_vertices": int(len(grid.vertices)), "source": grid.source}
    if grid.frame is not None:
        doc["frame"] = {"lo": list(grid.frame["lo"]), "hi": list(grid.frame["hi"]),
                        "maps_to": [-1.0, 1.0], "by": "bounding box, per axis"}
    return doc


def _infer_resolution(v: np.ndarray, edges: np.ndarray, bad=ValueError) -> int:
    """R of vertices (N, 3) float64 in [-1, 1]: the smallest R near the edge-length estimate
    whose lattice {-1 + 2k/R} holds every coordinate; the rounded estimate otherwise.

    Bounded: an estimate above MAX_RESOLUTION (x 1.25) raises `bad(...)` before any search,
    and the search tries at most the integers in [0.7, 1.4] x the estimate up to
    MAX_RESOLUTION (a few hundred cheap probes)."""
    mean_len = np.linalg.norm(v[edges[:, 1]] - v[edges[:, 0]], axis=1).mean()
    estimate = 2.0 * A15_MEAN_EDGE / mean_len if mean_len > 0 else math.inf
    if not estimate <= 1.25 * MAX_RESOLUTION:
        raise bad(f"implausible resolution: its mean edge length {mean_len:.3g} implies "
                  f"R ~ {estimate:.3g}, above the cap of {MAX_RESOLUTION} "
                  f"(tetrapipe.pipeline.grid.MAX_RESOLUTION)")
    u = (v + 1.0) / 2.0
    probe = u[:: max(1, len(u) // 2048)]                     # cheap rejection first

    def on_lattice(a: np.ndarray, r: int) -> bool:
        return bool(np.abs(a * r - np.rint(a * r)).max() < 1e-3)

    top = min(int(estimate * 1.4) + 2, MAX_RESOLUTION + 1)
    for r in range(max(1, int(estimate * 0.7)), top):
        if on_lattice(probe, r) and on_lattice(u, r):
            return r
    r = max(1, int(round(estimate)))
    if r > MAX_RESOLUTION:
        raise bad(f"implausible resolution R={r}, above the cap of {MAX_RESOLUTION}")
    return r
