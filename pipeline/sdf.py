"""Inside/outside by the generalised winding number, and signed distance to a triangle mesh.

Robust to open meshes and triangle soups (ShapeNet): the generalised winding number
(Jacobson et al. 2013) is the signed solid angle of the surface seen from a point, over 4 pi.
It is 1 inside and 0 outside a closed, outward-oriented mesh, degrades gracefully (about 0.5
across a hole) on open ones, and adds up over overlapping parts of a soup.

Sign convention: `winding_number` returns the raw signed value (an inward-oriented closed
mesh gives -1 inside; two overlapping outward boxes give 2 where they overlap). `inside` and
`signed_distance` use |w| > threshold, so a consistently inverted mesh still reads as solid.
A soup whose overlapping parts have opposite orientations can cancel to w ~ 0 in the overlap;
no per-point rule can recover that, it needs the mesh re-oriented first.

Back ends (`method`):
- "exact": libigl's hierarchical winding number (exact: the far field is replaced by the
  winding number of a cap over each subtree's boundary, equal up to rounding) and libigl's
  AABB point-mesh distance (exact). About 0.4 s for 36k points against 10k faces, one core.
- "fast": libigl's Barnes-Hut fast winding number (approximate: |error| ~ 3e-3 seen on the
  bunny, far below the 0.5 threshold; ~25x faster than "exact" at R=128 against 160k faces);
  the distance is the same exact AABB query.
- "numpy": brute force in numpy chunks, O(points x faces): the Van Oosterom-Strackee solid
  angle and an exact point-triangle distance. Exact, slow, no libigl: the independent
  reference in the tests.
- "auto" (what a fit uses): "exact" below `FAST_WINDING_MIN_FACES` faces, above it "fast"
  followed by an exact re-evaluation of the points whose decision it could get wrong: |w|
  within `REFINE_MARGIN` of a half-integer (the 0.5 inside threshold and the parity
  rounding's k + 1/2), and points within `NEAR_SURFACE` of a triangle (w jumps by 1 across
  the surface). Every decision taken from w (|w| > 0.5, the parity of round(|w|)) is then
  the exact back end's wherever the fast error stays below REFINE_MARGIN: measured on the
  bundled and toy meshes at R=128 it stays below 0.0063 (8x under the margin), so the
  signs, and the signed distances, equal "exact"'s; the raw w values differ by that error
  away from the decision points. Why a face count: the exact hierarchy's cost grows with
  faces (and with open boundary: a closed 219k-face mesh with holes took 37 s at R=128),
  the fast tree's has a fixed part that loses below a few thousand faces (a 96-face chair:
  0.5 s exact vs 2.3 s fast at R=128); see BENCHMARKS.md, "Fit cost".

`query_surface` gives a point set's winding number (`method`), exact unsigned distance,
closest face and closest point in one pass (one winding evaluation, one AABB query): the
fit's oracle SDF, parity sign and initial colours all read it.

libigl parallelises over std::threads; set IGL_NUM_THREADS=1 before the first call for
one process per core (it is read once per process).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import igl as _igl
import numpy as np

from tetrapipe.pipeline.errors import ShapeError

METHODS = ("exact", "fast", "numpy")
#: also accepted by every `method=` argument: exact below FAST_WINDING_MIN_FACES, else fast + refine
AUTO = "auto"
#: "auto" switches to the fast tree (+ exact refinement) at this many faces (module docstring)
FAST_WINDING_MIN_FACES = 4096
#: "auto": points whose fast |w| lies within this of a half-integer are re-evaluated exactly
REFINE_MARGIN = 0.05
#: "auto": points this close to a triangle are re-evaluated exactly (w jumps on the surface)
NEAR_SURFACE = 1e-9
#: what "auto" resolves to on large meshes (also accepted by name)
_FAST_REFINE = "fast+refine"

# Pairs (points x faces) per numpy chunk: ~10 float64 (c, F, 3) temporaries stay near 100 MB.
_PAIRS_PER_CHUNK = 400_000


def validate_mesh(vertices, faces, path: str | Path | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Check a triangle mesh and return it as C-contiguous `(V, 3) float64`, `(F, 3) int64`.

    Raises ShapeError ("empty", "no_faces", "non_finite", "unreadable") naming `path`.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if v.size == 0:
        raise ShapeError("empty", path, "no vertices")
    if v.ndim != 2 or v.shape[1] != 3:
        raise ShapeError("unreadable", path, f"vertices have shape {v.shape}, expected (V, 3)")
    if f.size == 0:
        raise ShapeError("no_faces", path, "no triangles")
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
        raise ShapeError("unreadable", path, f"faces have shape {f.shape} {f.dtype}, expected (F, 3) int")
    if not np.isfinite(v).all():
        raise ShapeError("non_finite", path, "NaN/inf vertex coordinates")
    if f.min() < 0 or f.max() >= len(v):
        raise ShapeError("unreadable", path, f"face index outside [0, {len(v)})")
    return np.ascontiguousarray(v), np.ascontiguousarray(f, dtype=np.int64)


def _as_points(points) -> np.ndarray:
    p = np.ascontiguousarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points have shape {p.shape}, expected (P, 3)")
    if not np.isfinite(p).all():
        raise ValueError("points contain NaN/inf")
    return p


def _backend(method: str) -> str:
    if method not in METHODS and method not in (AUTO, _FAST_REFINE):
        raise ValueError(f"method {method!r} not in {METHODS + (AUTO,)}")
    return method


def auto_method(n_faces: int) -> str:
    """The winding back end "auto" resolves to for a mesh of `n_faces` faces: "exact" below
    `FAST_WINDING_MIN_FACES`, else "fast+refine" (fast tree, exact where it matters)."""
    return "exact" if n_faces < FAST_WINDING_MIN_FACES else _FAST_REFINE


def _ambiguous(w: np.ndarray, margin: float) -> np.ndarray:
    """(P,) bool: |w| within `margin` of a half-integer (k + 1/2, k >= 0)."""
    a = np.abs(w)
    return np.abs(a - np.floor(a) - 0.5) < margin


def _chunks(n_points: int, n_faces: int):
    step = max(1, _PAIRS_PER_CHUNK // max(n_faces, 1))
    for s in range(0, n_points, step):
        yield slice(s, min(s + step, n_points))


def _winding_numpy(v: np.ndarray, f: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Exact generalised winding number by summing triangle solid angles. (P,) float64."""
    a0, b0, c0 = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    out = np.empty(len(p))
    for sl in _chunks(len(p), len(f)):
        q = p[sl, None, :]
        a, b, c = a0 - q, b0 - q, c0 - q  # (c, F, 3)
        la, lb, lc = (np.sqrt(np.einsum("pfi,pfi->pf", x, x)) for x in (a, b, c))
        det = np.einsum("pfi,pfi->pf", a, np.cross(b, c))
        den = (la * lb * lc + np.einsum("pfi,pfi->pf", a, b) * lc
               + np.einsum("pfi,pfi->pf", b, c) * la + np.einsum("pfi,pfi->pf", c, a) * lb)
        # Van Oosterom-Strackee: tan(Omega/2) = det / den; atan2 keeps the full (-2pi, 2pi) range.
        out[sl] = np.arctan2(det, den).sum(axis=1) / (2.0 * np.pi)
    return out


def _segment_sq_dist(q: np.ndarray, p0: np.ndarray, d: np.ndarray, dd: np.ndarray) -> np.ndarray:
    """Squared distance from q (c,1,3) to segments p0 + t d, t in [0,1]; dd = |d|^2 (F,)."""
    w = q - p0
    t = np.clip(np.einsum("pfi,fi->pf", w, d) / np.where(dd > 0, dd, 1.0), 0.0, 1.0)
    r = w - t[..., None] * d
    return np.einsum("pfi,pfi->pf", r, r)


def _sq_distance_numpy(v: np.ndarray, f: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact squared point-mesh distance by brute force. Returns (P,) float64, (P,) int64 face."""
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    ab, bc, ca = b - a, c - b, a - c
    n = np.cross(ab, c - a)
    nn = np.einsum("fi,fi->f", n, n)
    dd = [np.einsum("fi,fi->f", e, e) for e in (ab, bc, ca)]
    d2 = np.empty(len(p))
    idx = np.empty(len(p), dtype=np.int64)
    for sl in _chunks(len(p), len(f)):
        q = p[sl, None, :]
        # Projection inside the triangle <=> q lies on the inner side of all three edge planes.
        inner = np.ones((q.shape[0], len(f)), dtype=bool)
        for p0, e in ((a, ab), (b, bc), (c, ca)):
            inner &= np.einsum("pfi,fi->pf", np.cross(e, q - p0), n) >= 0.0
        inner &= nn > 0.0  # a degenerate triangle is only its edges
        plane = np.einsum("pfi,fi->pf", q - a, n) ** 2 / np.where(nn > 0, nn, 1.0)
        best = np.where(inner, plane, np.inf)
        for p0, e, de in ((a, ab, dd[0]), (b, bc, dd[1]), (c, ca, dd[2])):
            best = np.minimum(best, _segment_sq_dist(q, p0, e, de))
        idx[sl] = np.argmin(best, axis=1)
        d2[sl] = best[np.arange(best.shape[0]), idx[sl]]
    return d2, idx


def _winding(v: np.ndarray, f: np.ndarray, p: np.ndarray, method: str,
             distance: np.ndarray | None = None) -> np.ndarray:
    """(P,) float64 winding numbers. For "fast+refine", `distance` (P,) marks the points to
    re-evaluate for being on the surface (<= NEAR_SURFACE); without it the exact distance is
    queried here (an AABB pass over all points: give it when you have it)."""
    if len(p) == 0:
        return np.zeros(0)
    backend = _backend(method)
    if backend == AUTO:
        backend = auto_method(len(f))
    if backend == "exact":
        return np.asarray(_igl.winding_number(v, f, p), dtype=np.float64)
    if backend == "fast":
        return np.asarray(_igl.fast_winding_number(v, f, p), dtype=np.float64)
    if backend == _FAST_REFINE:
        w = np.asarray(_igl.fast_winding_number(v, f, p), dtype=np.float64)
        redo = _ambiguous(w, REFINE_MARGIN)
        if distance is None:
            distance = _distance(v, f, p, "exact")
        redo |= distance <= NEAR_SURFACE
        if redo.any():
            w[redo] = np.asarray(_igl.winding_number(v, f, np.ascontiguousarray(p[redo])),
                                 dtype=np.float64)
        return w
    return _winding_numpy(v, f, p)


def _distance(v: np.ndarray, f: np.ndarray, p: np.ndarray, method: str) -> np.ndarray:
    if len(p) == 0:
        return np.zeros(0)
    if _backend(method) == "numpy":
        d2, _ = _sq_distance_numpy(v, f, p)
    else:
        d2, _, _ = _igl.point_mesh_squared_distance(p, v, f)
    return np.sqrt(np.maximum(np.asarray(d2, dtype=np.float64), 0.0))


def winding_number(vertices, faces, points, *, method: str = "exact",
                   path: str | Path | None = None,
                   surface_distance: np.ndarray | None = None) -> np.ndarray:
    """Generalised winding number of the mesh at each point.

    vertices (V, 3), faces (F, 3) int, points (P, 3) -> (P,) float64, signed as oriented
    (see the module docstring). `method`: "exact" | "fast" | "numpy" | "auto".
    surface_distance (P,): with "auto" on a large mesh, the points whose value is <=
    NEAR_SURFACE are re-evaluated exactly; without it their exact distance is queried here.
    A caller that knows no point lies on a triangle may pass np.inf.
    """
    v, f = validate_mesh(vertices, faces, path)
    p = _as_points(points)
    if surface_distance is not None:
        surface_distance = np.broadcast_to(np.asarray(surface_distance, np.float64), (len(p),))
    return _winding(v, f, p, method, distance=surface_distance)


def inside(vertices, faces, points, threshold: float = 0.5, *, method: str = "exact",
           path: str | Path | None = None) -> np.ndarray:
    """(P,) bool: |winding number| > threshold (orientation-agnostic, see module docstring)."""
    return np.abs(winding_number(vertices, faces, points, method=method, path=path)) > threshold


def unsigned_distance(vertices, faces, points, *, method: str = "exact",
                      path: str | Path | None = None) -> np.ndarray:
    """Exact Euclidean distance from each point to the nearest triangle. (P,) float64.

    "exact"/"fast": libigl AABB tree; "numpy": brute force (O(P x F)).
    """
    v, f = validate_mesh(vertices, faces, path)
    return _distance(v, f, _as_points(points), method)


def signed_distance(vertices, faces, points, threshold: float = 0.5, *, method: str = "exact",
                    path: str | Path | None = None) -> np.ndarray:
    """Signed distance to the surface: negative where |winding number| > threshold. (P,) float64.

    The magnitude is the exact point-triangle distance (not a sampled approximation); the sign
    comes from the winding number computed with `method`, so open meshes and soups get a
    sensible inside. Points on the surface get 0 either way.
    """
    v, f = validate_mesh(vertices, faces, path)
    p = _as_points(points)
    d = _distance(v, f, p, method)
    return np.where(np.abs(_winding(v, f, p, method, distance=d)) > threshold, -d, d)


@dataclass(frozen=True)
class SurfaceQuery:
    """A mesh seen from a point set: everything the fit's start needs, from one winding
    evaluation and one AABB query.

    winding (P,) float64 (raw, signed as oriented); distance (P,) float64, exact; face (P,)
    int64, the closest triangle; closest (P, 3) float64, the closest point; method: the
    winding back end used ("exact", "fast+refine", ...).
    """

    winding: np.ndarray
    distance: np.ndarray
    face: np.ndarray
    closest: np.ndarray
    method: str

    def inside(self, threshold: float = 0.5) -> np.ndarray:
        """(P,) bool: |w| > threshold (as `inside`)."""
        return np.abs(self.winding) > threshold

    def signed_distance(self, threshold: float = 0.5) -> np.ndarray:
        """(P,) float64: negative where |w| > threshold (as `signed_distance`)."""
        return np.where(self.inside(threshold), -self.distance, self.distance)

    def odd(self) -> np.ndarray:
        """(P,) bool: round(|w|) is odd (the parity inside, tetrapipe.fitting.presolve)."""
        return (np.floor(np.abs(self.winding) + 0.5).astype(np.int64) % 2) == 1


def query_surface(vertices, faces, points, *, method: str = AUTO,
                  path: str | Path | None = None) -> SurfaceQuery:
    """Winding number (`method`; default "auto"), exact distance, closest face and closest
    point of the mesh at each point, in one pass. vertices (V, 3), faces (F, 3) int, points
    (P, 3) -> SurfaceQuery. The distance, face and point are libigl's AABB query
    (`point_mesh_squared_distance`, as `unsigned_distance` and the texture's closest-point
    lookup use), so each equals what those functions return, whatever `method` says about
    the winding.
    """
    v, f = validate_mesh(vertices, faces, path)
    p = _as_points(points)
    if len(p) == 0:
        return SurfaceQuery(np.zeros(0), np.zeros(0), np.zeros(0, np.int64), np.zeros((0, 3)),
                            method)
    backend = _backend(method)
    d2, face, cp = _igl.point_mesh_squared_distance(p, v, f)
    d = np.sqrt(np.maximum(np.asarray(d2, dtype=np.float64), 0.0))
    used = auto_method(len(f)) if backend == AUTO else backend
    w = _winding(v, f, p, used, distance=d)
    return SurfaceQuery(w, d, np.asarray(face, np.int64).reshape(-1),
                        np.asarray(cp, np.float64).reshape(-1, 3), used)
