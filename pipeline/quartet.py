"""Quartet's exact output for the unit cube: the vertex and tet order of TetraDiffusion's grids.

TetraDiffusion (and nvdiffrec) ship grid files made by Quartet (crawforddoran/quartet, the
isosurface-stuffing mesher of Labelle & Shewchuk on the A15 acute tile) run on its
``meshes/cube.obj`` (the unit cube) with the grid spacing given on the command line, its
``.tet`` text output loaded with numpy. `make_grid(R, "quartet")` already holds exactly their
vertex and tet *sets*; this module reproduces their *order*, array for array, by re-enacting
what Quartet does, vectorised (numpy), from these facts about it:

1. Lattice cut. The spacing dx is parsed as a C float (float32) from the decimal string; the
   signed-distance grid has n = ceil(1/dx) + 5 nodes per axis, node i at x = i dx - 2 dx (all
   float32), so the cube occupies nodes 2 .. R+2. Quartet visits the period-4 tiles with the
   x index fastest, then y, then z; per tile its 46 tets in a fixed order (`QUARTET_TILE`,
   below, stated in terms of this project's canonical A15 tile) with a fixed corner order, and
   emits a tet when all its corners are grid nodes and one of them has phi < 0 (phi: the signed
   distance sampled at the nodes). Vertices are numbered as first met.
2. Warp. A vertex on a sign-crossing edge whose zero crossing lies within 0.3 of the edge from
   it is moved onto the crossing (the nearest such, first found on ties) and its phi set to 0.
3. Trim. Each tet with a corner phi > 0 is re-sorted by (phi, index) descending (its corner
   parity remembered); on the cube only two cases occur: all corners >= 0 (removed: the
   *last* tet is moved into its slot and looked at next, which is what reorders the output
   when step 1 emitted such tets) and "+00-" (the outside corner replaced by the crossing
   point of its edge to the inside corner, one new vertex per edge). Other cases raise.
4. Compaction renumbers the vertices in order of first use by the final tets.
5. The text output prints each float32 coordinate with ``%.7g``; numpy reads it as float64.

With a spacing exact in float32 (R a power of two: TD's 16, 32, 64) every step is exact lattice
arithmetic. With an inexact one (TD's 48 and 96: ``str(1/R)``; TD's 128: ``"%f" % (1/R)``, see
`TD_SPACING`) phi at nodes on the cube's faces is a rounding residue whose sign decides which
outside tets step 1 emits and so the order; that residue is reproduced by evaluating Quartet's
float32 point-triangle distance and its double-precision ray-parity sign test the way it does
(same operations, same order). Checked bit for bit (vertices and indices) against TD's files
at R=16, 32, 48, 64, 96, against the float16 vertices of TD's tetrahedra/128/128_verts.npz, and
against Quartet built from source (g++ -O3) at R=128 with both spacings; tests/test_quartet_order.py
checks R=16 and 32 (the files this repository holds) and the invariants at R=24 and 40.

Frames: TD's files are in [0, 1]^3 and in Quartet's axis convention, which is the one
`make_grid(R, "quartet")` uses (its vertices ([-1, 1]^3) are 2 x - 1 of these, in another order).
"""
from __future__ import annotations

import functools
import math
from fractions import Fraction

import numpy as np

#: The grid spacing TD's own file at R was made with (Quartet's command-line argument). TD's
#: 16..96 files were made with ``str(1/R)`` (nvdiffrec's generate_tets.py); its 128 grid with
#: ``"%f" % (1/R)`` (the vertex order of TD's tetrahedra/128/128_verts.npz says so).
TD_SPACING = {128: "0.007812"}

#: Quartet's tile, in its emission order: (canonical tet of `grid.a15_tile()`, block shift
#: (x, y, z) in units of 4 in that tile's frame, then for Quartet's corners 0..3 the canonical
#: corner each one is). Quartet's frame is that one with x and y swapped, offset by 2 nodes.
QUARTET_TILE = np.array([
    (39, -1, -1, 0, 2, 3, 1, 0),
    (45, -1, -1, 0, 0, 1, 3, 2),
    (43, -1, -1, 0, 1, 3, 0, 2),
    (30, -1, 0, 0, 1, 3, 0, 2),
    (4, 0, -1, 0, 2, 1, 0, 3),
    (35, -1, 0, 0, 3, 0, 1, 2),
    (36, -1, 0, 0, 0, 2, 1, 3),
    (32, -1, 0, 0, 2, 0, 3, 1),
    (0, 0, 0, 0, 3, 2, 0, 1),
    (31, -1, 0, 0, 0, 3, 2, 1),
    (38, -1, 0, 0, 0, 3, 2, 1),
    (29, -1, 0, -1, 0, 1, 3, 2),
    (42, -1, -1, -1, 1, 2, 3, 0),
    (41, -1, -1, 0, 3, 1, 2, 0),
    (3, 0, -1, 0, 3, 2, 0, 1),
    (44, -1, -1, -1, 3, 2, 0, 1),
    (5, 0, -1, -1, 3, 1, 2, 0),
    (37, -1, 0, -1, 1, 3, 0, 2),
    (33, -1, 0, -1, 3, 2, 0, 1),
    (2, 0, 0, -1, 2, 3, 1, 0),
    (40, -1, 0, 0, 1, 3, 0, 2),
    (34, -1, 0, -1, 3, 1, 2, 0),
    (1, 0, 0, 0, 3, 1, 2, 0),
    (23, 0, 0, 0, 2, 3, 1, 0),
    (14, 0, -1, 0, 2, 0, 3, 1),
    (9, 0, 0, 0, 1, 2, 3, 0),
    (17, 0, -1, 0, 1, 0, 2, 3),
    (15, 0, -1, 0, 0, 3, 2, 1),
    (27, 0, -1, 0, 3, 2, 0, 1),
    (7, 0, 0, 0, 2, 3, 1, 0),
    (6, 0, 0, 0, 3, 2, 0, 1),
    (13, 0, 0, 0, 1, 2, 3, 0),
    (18, 0, 0, 0, 0, 1, 3, 2),
    (24, 0, 0, 0, 1, 2, 3, 0),
    (16, 0, 0, 0, 1, 3, 0, 2),
    (12, 0, -1, 0, 3, 1, 2, 0),
    (28, 0, -1, -1, 2, 3, 1, 0),
    (19, 0, -1, -1, 0, 3, 2, 1),
    (21, 0, -1, -1, 3, 0, 1, 2),
    (25, 0, 0, -1, 1, 2, 3, 0),
    (10, 0, 0, -1, 3, 2, 0, 1),
    (26, 0, 0, -1, 1, 3, 0, 2),
    (8, 0, 0, -1, 2, 1, 0, 3),
    (20, 0, 0, -1, 2, 1, 0, 3),
    (11, 0, 0, 0, 2, 1, 0, 3),
    (22, 0, 0, -1, 3, 2, 0, 1),
], dtype=np.int64)

#: Quartet's meshes/cube.obj: the unit cube's corners and its 12 triangles (0-based, in the
#: file's order and winding; the float32 distances depend on both).
CUBE_VERTICES = np.array([(0, 0, 0), (0, 0, 1), (0, 1, 0), (0, 1, 1), (1, 0, 0), (1, 0, 1),
                          (1, 1, 0), (1, 1, 1)], dtype=np.float32)
CUBE_TRIANGLES = np.array([(2, 3, 7), (2, 0, 1), (3, 1, 5), (7, 5, 4), (1, 0, 4), (0, 2, 6),
                           (7, 6, 2), (1, 3, 2), (5, 7, 3), (4, 6, 7), (4, 5, 1), (6, 4, 0)])

WARP_THRESHOLD = np.float32(0.3)
_PAIRS = ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))
F32 = np.float32


class QuartetError(RuntimeError):
    """Quartet's run takes a path this re-enactment does not model (a trim case other than
    the two the cube produces): the order would be a guess, so nothing is returned."""


def td_spacing(resolution: int) -> str:
    """The spacing string TD's grid file at `resolution` was made with (see `TD_SPACING`)."""
    r = int(resolution)
    return TD_SPACING.get(r, repr(1.0 / r))


def parse_float32(text: str) -> np.float32:
    """The float32 nearest to the decimal `text` (ties to even), as C's sscanf("%f") gives;
    not float32(float(text)), which can round twice."""
    exact = Fraction(text)
    f = np.float32(float(exact))
    lo, hi = np.nextafter(f, F32(-np.inf)), np.nextafter(f, F32(np.inf))
    best = min((abs(Fraction(float(c)) - exact), int(c.view(np.uint32)) & 1, c) for c in (lo, f, hi))
    return best[2]


@functools.lru_cache(maxsize=1)
def quartet_tile() -> np.ndarray:
    """(46, 4, 3) int64: Quartet's tile in its node frame (offsets from the tile's first node),
    tets in emission order, corners in Quartet's order."""
    from tetrapipe.pipeline.grid import a15_tile  # deferred: qhull, once per process

    tile = a15_tile()
    rows = QUARTET_TILE
    c = tile[rows[:, 0][:, None], rows[:, 4:]] + 4 * rows[:, None, 1:4]
    return (c[:, :, [1, 0, 2]] + 2).astype(np.int64)


# --------------------------------------------------------------------------- float32 geometry
def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Quartet's dot: ((a0 b0 + a1 b1) + a2 b2), every step rounded in a's dtype."""
    return (a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1]) + a[..., 2] * b[..., 2]


def _dist(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = a - b
    return np.sqrt(_dot(d, d))


def _segment_distance(x0: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """float32 distance of x0 to the segment x1 x2, as Quartet computes it (the parameter in
    double, from float32 dot products)."""
    dx = x2 - x1
    m2 = _dot(dx, dx).astype(np.float64)
    s = (_dot(x2 - x0, dx).astype(np.float64) / np.where(m2 == 0, 1.0, m2)).astype(F32)
    s = np.clip(s, F32(0), F32(1))[..., None]
    return _dist(x0, s * x1 + (F32(1) - s) * x2)


def _triangle_distance(x0: np.ndarray, x1: np.ndarray, x2: np.ndarray, x3: np.ndarray) -> np.ndarray:
    """float32 distance of points x0 (M, 3) to the triangle (x1, x2, x3), Quartet's way."""
    x13, x23, x03 = x1 - x3, x2 - x3, x0 - x3
    m13, m23, d = _dot(x13, x13), _dot(x23, x23), _dot(x13, x23)
    invdet = F32(1) / np.maximum(m13 * m23 - d * d, F32(1e-30))
    a, b = _dot(x13, x03), _dot(x23, x03)
    w23 = invdet * (m23 * a - d * b)
    w31 = invdet * (m13 * b - d * a)
    w12 = (F32(1) - w23) - w31
    inside = (w23 >= 0) & (w31 >= 0) & (w12 >= 0)
    proj = (w23[:, None] * x1 + w31[:, None] * x2) + w12[:, None] * x3
    s12, s13, s23 = (_segment_distance(x0, x1, x2), _segment_distance(x0, x1, x3),
                     _segment_distance(x0, x2, x3))
    edge = np.where(w23 > 0, np.minimum(s12, s13),
                    np.where(w31 > 0, np.minimum(s12, s23), np.minimum(s13, s23)))
    return np.where(inside, _dist(x0, proj), edge)


def _two_sum(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Error-free a + b = x + y (doubles, Knuth)."""
    x = a + b
    z = x - a
    return x, (a - (x - z)) + (b - z)


def _two_product(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Error-free a * b = x + y (doubles, Dekker's split; numpy fuses no multiply-add)."""
    x = a * b
    ca, cb = 134217729.0 * a, 134217729.0 * b
    a1 = ca - (ca - a)
    b1 = cb - (cb - b)
    a2, b2 = a - a1, b - b1
    return x, a2 * b2 - (((x - a1 * b1) - a2 * b1) - a1 * b2)


def _orientation(x1, y1, x2, y2) -> tuple[np.ndarray, np.ndarray]:
    """Quartet's 2D orientation (doubles): sign and twice the signed area y1 x2 - x1 y2,
    re-evaluated exactly (as a four-term expansion) where the float result is within its
    rounding bound, then its tie-breaking rules for a zero area."""
    p, q = y1 * x2, x1 * y2
    area = p - q
    bound = 5 * np.finfo(np.float64).eps * (np.abs(p) + np.abs(q))
    close = np.abs(area) < bound
    if close.any():
        a, b = _two_product(y1[close], x2[close])
        c, d = _two_product(-x1[close], y2[close])
        e, h = _two_sum(c, b)
        f, g = _two_sum(e, a)
        m, n_ = _two_sum(d, h)
        k, l_ = _two_sum(m, g)
        i, j = _two_sum(k, f)
        area = area.copy()
        area[close] = i + (j + (l_ + n_))
    sign = np.sign(area).astype(np.int64)
    alt = np.where(y2 > y1, 1, np.where(y2 < y1, -1, np.where(x1 > x2, 1, np.where(x1 < x2, -1, 0))))
    return np.where(sign == 0, alt, sign), area


def _crossings(dx: np.float32, n: int, jk: np.ndarray) -> np.ndarray:
    """(len(jk), 12) int64: for each ray (j, k) of grid nodes along x, the node interval
    i where it crosses each cube triangle (-1: no crossing), as Quartet's sign test counts it
    (point-in-triangle in the y-z projection, in doubles)."""
    ddx = float(dx)
    inv = F32(1.0 / ddx)
    origin = float(F32(-2) * dx)
    gy = jk[:, 0] * ddx + origin
    gz = jk[:, 1] * ddx + origin
    v = CUBE_VERTICES.astype(np.float64)
    out = np.full((len(jk), len(CUBE_TRIANGLES)), -1, dtype=np.int64)
    for t, (p, q, r) in enumerate(CUBE_TRIANGLES):
        x1, x2, x3 = v[p, 1] - gy, v[q, 1] - gy, v[r, 1] - gy
        y1, y2, y3 = v[p, 2] - gz, v[q, 2] - gz, v[r, 2] - gz
        sa, a = _orientation(x2, y2, x3, y3)
        sb, b = _orientation(x3, y3, x1, y1)
        sc, c = _orientation(x1, y1, x2, y2)
        hit = (sa != 0) & (sb == sa) & (sc == sa)
        with np.errstate(invalid="ignore", divide="ignore"):
            s = a + b + c
            xint = (a / s) * v[p, 0] + (b / s) * v[q, 0] + (c / s) * v[r, 0]
            cell = np.ceil((xint - origin) * float(inv))
        cell = np.where(np.isfinite(cell), cell, -1.0)
        i = np.where(cell < 0, 0, cell).astype(np.int64)
        out[:, t] = np.where(hit & (i < n), i, -1)
    return out


def _phi(points: np.ndarray, dx: np.float32, n: int) -> np.ndarray:
    """(M,) float32 signed distance Quartet samples at grid nodes `points` (M, 3) int: the
    float32 distance to the nearest cube triangle, negative where the ray parity says inside."""
    origin = F32(-2) * dx
    x0 = points.astype(F32) * dx + origin                       # i*dx + origin, in float32
    tri = CUBE_VERTICES[CUBE_TRIANGLES]                         # (12, 3, 3)
    d = np.full(len(points), F32((3 * n) * dx), dtype=F32)
    for x1, x2, x3 in tri:
        d = np.minimum(d, _triangle_distance(x0, x1[None], x2[None], x3[None]))
    jk, inv = np.unique(points[:, 1] * n + points[:, 2], return_inverse=True)
    cells = _crossings(dx, n, np.stack([jk // n, jk % n], axis=1))[inv]    # (M, 12)
    odd = ((cells >= 0) & (cells <= points[:, :1])).sum(axis=1) % 2 == 1
    return np.where(odd, -d, d).astype(F32)


# --------------------------------------------------------------------------- the run
def _first_use(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Number `keys` (T, 4) by first appearance (row-major): (ids (T, 4), unique keys in id order)."""
    u, first, inv = np.unique(keys.ravel(), return_index=True, return_inverse=True)
    rank = np.empty(len(u), dtype=np.int64)
    order = np.argsort(first, kind="stable")
    rank[order] = np.arange(len(u))
    return rank[inv].reshape(keys.shape), u[order]


def _swap_remove(removed: np.ndarray) -> np.ndarray:
    """Row order after Quartet's in-place removal (a removed row gets the last row, which is
    looked at next): kept rows below the final length stay; the gaps there are filled by the
    kept rows beyond it, last first."""
    keep = np.flatnonzero(~removed)
    m = len(keep)
    out = np.arange(m)
    gaps = np.flatnonzero(removed[:m])
    tail = keep[keep >= m][::-1]
    out[gaps] = tail
    return out


def _g7(x: np.ndarray) -> np.ndarray:
    """float32 -> float64 through C's "%.7g" and back (what numpy reads from a .tet file)."""
    flat = np.asarray(x, F32).ravel()
    u, inv = np.unique(flat, return_inverse=True)
    vals = np.array([float("%.7g" % float(v)) for v in u], dtype=np.float64)
    return vals[inv].reshape(np.shape(x))


def quartet_cube(resolution: int, spacing: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Quartet's grid of the unit cube at `spacing` (default: `td_spacing(resolution)`):
    (vertices (N, 3) float64 in [0, 1]^3, indices (T, 4) int64), equal to what
    ``quartet cube.obj <spacing> out.tet`` writes, read as numpy reads it. `resolution` R
    (a positive multiple of 4) must be the lattice's, round(1 / spacing)."""
    r = int(resolution)
    if r <= 0 or r % 4:
        raise ValueError(f"resolution must be a positive multiple of 4, got {resolution!r}")
    dx = parse_float32(td_spacing(r) if spacing is None else str(spacing))
    if not dx > 0 or round(1.0 / float(dx)) != r:
        raise ValueError(f"spacing {spacing!r} is not 1/{r}")
    n = int(math.ceil(float(F32(1) / dx))) + 5
    vid, vphi, pos = _cut(r, dx, n)
    pos, vphi = _warp(vid, vphi, pos)
    tets, allpos = _trim(r, dx, vid, vphi, pos)
    # 4. compaction, 5. the text round trip
    ids, used = _first_use(tets)
    return _g7(allpos[used]), ids


def _cut(r: int, dx: np.float32, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Quartet's step 1, the lattice cut: the tets with a corner inside, (T, 4) vertex ids
    numbered by first use, each vertex's phi (V,) float32 and position (V, 3) float32."""
    # tiles x fastest, then y, z; the tile's tets in Quartet's order
    tile = quartet_tile()                                          # (46, 4, 3)
    base = np.arange(0, n, 4, dtype=np.int64)
    kk, jj, ii = np.meshgrid(base, base, base, indexing="ij")
    org = np.stack([ii.ravel(), jj.ravel(), kk.ravel()], axis=1)   # x fastest
    x = (org[:, None, None, :] + tile[None]).reshape(-1, 4, 3)
    x = x[np.all(x < n, axis=(1, 2))]
    # phi only matters near the surface: far nodes take the sign of their side
    key = (x[..., 0] * n + x[..., 1]) * n + x[..., 2]
    nodes, inv = np.unique(key.ravel(), return_inverse=True)
    pts = np.stack([nodes // (n * n), (nodes // n) % n, nodes % n], axis=1)
    near = np.all((pts >= 0) & (pts <= r + 4), axis=1) & np.any((pts <= 4) | (pts >= r), axis=1)
    phi_n = np.where(np.all((pts > 2) & (pts < r + 2), axis=1), F32(-1), F32(1)).astype(F32)
    phi_n[near] = _phi(pts[near], dx, n)
    ph = phi_n[inv].reshape(-1, 4)
    emit = (ph < 0).any(axis=1)
    vid, order_keys = _first_use(key.ravel()[np.repeat(emit, 4)].reshape(-1, 4))  # 1.'s numbering
    vpts = np.stack([order_keys // (n * n), (order_keys // n) % n, order_keys % n], axis=1)
    vphi = phi_n[np.searchsorted(nodes, order_keys)]
    pos = vpts.astype(F32) * dx + F32(-2) * dx                    # float32 positions
    return vid, vphi, pos


def _pair_crossings(vid: np.ndarray, vphi: np.ndarray, u: int, w: int):
    """The tets whose corner pair (u, w) crosses phi = 0: (tet rows, i, j, alpha, lo, hi):
    corner ids, the crossing's parameter from i, and whether i (lo) or j (hi) is near it."""
    i, j = vid[:, u], vid[:, w]
    pi_, pj = vphi[i], vphi[j]
    cross = ((pi_ < 0) & (pj > 0)) | ((pi_ > 0) & (pj < 0))
    i, j, pi_, pj = i[cross], j[cross], pi_[cross], pj[cross]
    alpha = pi_ / (pi_ - pj)
    lo = alpha < WARP_THRESHOLD
    hi = ~lo & (alpha > F32(1) - WARP_THRESHOLD)
    return np.flatnonzero(cross), i, j, alpha, lo, hi


def _warp(vid: np.ndarray, vphi: np.ndarray, pos: np.ndarray
          ) -> tuple[np.ndarray, np.ndarray]:
    """Quartet's step 2: vertices near a crossing move onto it (nearest candidate; first in
    traversal order, tet then pair, on ties) and get phi 0. Returns (pos, phi)."""
    cand_v, cand_d2, cand_disp, tet_of = [], [], [], []
    for u, w in _PAIRS:
        t, i, j, alpha, lo, hi = _pair_crossings(vid, vphi, u, w)
        d2 = _dot(pos[i] - pos[j], pos[i] - pos[j])
        cand_v.append(np.concatenate([i[lo], j[hi]]))
        cand_d2.append(np.concatenate([alpha[lo] * d2[lo], (F32(1) - alpha[hi]) * d2[hi]]))
        cand_disp.append(np.concatenate([alpha[lo][:, None] * (pos[j[lo]] - pos[i[lo]]),
                                         (F32(1) - alpha[hi])[:, None] * (pos[i[hi]] - pos[j[hi]])]))
        tet_of.append(np.concatenate([t[lo], t[hi]]) * 6 + _PAIRS.index((u, w)))
    if not sum(len(c) for c in cand_v):
        return pos, vphi
    cv, cd2 = np.concatenate(cand_v), np.concatenate(cand_d2)
    cdisp, ct = np.concatenate(cand_disp), np.concatenate(tet_of)
    pick = np.lexsort((ct, cd2, cv))
    first = np.ones(len(pick), bool)
    first[1:] = cv[pick][1:] != cv[pick][:-1]
    pick = pick[first]
    pos[cv[pick]] = pos[cv[pick]] + cdisp[pick]
    vphi = vphi.copy()
    vphi[cv[pick]] = 0
    return pos, vphi


def _trim(r: int, dx: np.float32, vid: np.ndarray, vphi: np.ndarray, pos: np.ndarray
          ) -> tuple[np.ndarray, np.ndarray]:
    """Quartet's step 3: "+00-" tets get their outside corner cut (a new vertex per cut
    edge); tets with all phi >= 0 go (swap with last). Returns (tets (T, 4), positions)."""
    nv = len(vphi)
    tp = vphi[vid]
    stick = (tp > 0).any(axis=1)
    sp, sv = tp[stick], vid[stick]
    ords = _row_order(sp, sv)
    srt_v = np.take_along_axis(sv, ords, axis=1)
    srt_p = np.take_along_axis(sp, ords, axis=1)
    flipped = _odd(ords)
    gone = srt_p[:, 3] >= 0
    cut = ~gone & (srt_p[:, 1] == 0) & (srt_p[:, 2] == 0)
    if not np.all(gone | cut):
        raise QuartetError(f"R={r}, spacing {dx!r}: a trim case other than +000 / +00- occurred")
    p, q, rr, s = (srt_v[cut, k] for k in range(4))
    edge = np.minimum(p, s) * nv + np.maximum(p, s)
    ue, einv = np.unique(edge, return_inverse=True)
    new_ids = nv + np.arange(len(ue))
    ps = new_ids[einv]
    s_first = _first_index(einv, len(ue))
    ep, es = p[s_first], s[s_first]
    alpha = vphi[ep] / (vphi[ep] - vphi[es])
    new_pos = (F32(1) - alpha)[:, None] * pos[ep] + alpha[:, None] * pos[es]
    f = flipped[cut]
    trimmed = np.stack([np.where(f, q, ps), np.where(f, ps, q), rr, s], axis=1)
    tets = vid.copy()
    rows_stick = np.flatnonzero(stick)
    tets[rows_stick[cut]] = trimmed
    removed = np.zeros(len(tets), bool)
    removed[rows_stick[gone]] = True
    tets = tets[_swap_remove(removed)]
    # Quartet's next step drops tets with four phi = 0 corners lying outside: the cube makes
    # none on the runs checked; if one appears, say so rather than guess its order
    if np.any(np.all(np.concatenate([vphi, np.zeros(len(ue), F32)])[tets] == 0, axis=1)):
        raise QuartetError(f"R={r}, spacing {dx!r}: a tet with four corners on the surface")
    return tets, np.concatenate([pos, new_pos])


def _row_order(phi: np.ndarray, vid: np.ndarray) -> np.ndarray:
    """(T, 4) corner positions sorted by (phi, id) descending."""
    order = np.argsort(-vid, axis=1, kind="stable")
    ph = np.take_along_axis(phi.astype(np.float64), order, axis=1)
    return np.take_along_axis(order, np.argsort(-ph, axis=1, kind="stable"), axis=1)


def _odd(order: np.ndarray) -> np.ndarray:
    """(T,) whether each row permutation of 0..3 is odd."""
    odd = np.zeros(len(order), bool)
    for a in range(4):
        for b in range(a + 1, 4):
            odd ^= order[:, a] > order[:, b]
    return odd


def _first_index(inv: np.ndarray, k: int) -> np.ndarray:
    """For labels `inv` in 0..k-1: the index of each label's first occurrence."""
    first = np.full(k, len(inv), dtype=np.int64)
    np.minimum.at(first, inv, np.arange(len(inv)))
    return first
