"""Per-shape quality metrics: surface (chamfer, F-score, normals, components) and held-out images.

All distances are Euclidean, in the [-1, 1]^3 normalised frame. The schemas are stable: users
filter on these keys, so `SURFACE_METRIC_KEYS` / `IMAGE_METRIC_KEYS` list them in order and
every value is a plain float or int (JSON-serialisable, never inf or NaN).

Conventions (surface), metrics version `METRICS_VERSION` (2: exact point-to-triangle):
- Both surfaces are sampled area-weighted with `n_samples` points each, from independent
  streams derived from `seed`.
- d(p->G): exact Euclidean distance from each predicted sample to the nearest point of the GT's
  triangles (libigl's AABB point_mesh_squared_distance), not to the GT's samples; d(g->P)
  likewise from GT samples to the predicted triangles. So there is no sampling floor: a mesh
  against itself scores chamfer 0 and F-score 1 at every threshold, and a copy shifted by a
  small d scores chamfer_l1 ~ d * mean |n . d_hat| (n the surface normal). Version 1 measured
  to the other cloud's samples (cKDTree), which left a floor of ~0.0046 at 100k samples on
  the [-1, 1] frame; `cloud_metrics` keeps that convention for point clouds.
- chamfer_l1 = 0.5 * (mean d(p->G) + mean d(g->P))          (distances, not squared)
- chamfer_l2 = 0.5 * (mean d(p->G)^2 + mean d(g->P)^2)      (squared distances, halved sum;
  PointFlow's CD for generation scores is the un-halved sum, i.e. 2 * chamfer_l2)
- F-score at t: precision = fraction of d(p->G) < t, recall = fraction of d(g->P) < t,
  F = 2PR / (P + R) (0 when both are 0). Thresholds 0.01, 0.02, h/2, h. (A sample on the
  other surface has d = 0 < t, so identical meshes give F = 1.)
- normal_consistency: mean |cos| between each sample's face normal and the normal of the
  closest triangle on the other surface, the two directions averaged (1 = aligned).
  Zero-area triangles are left out of the distance queries (they carry no normal; their
  points lie on neighbouring triangles' edges or are isolated slivers of no area).
- components / gt_components: connected components by faces sharing a vertex, after merging
  vertices that coincide to 1e-8 (so triangle soups are counted as their shapes).

An empty prediction (no faces, only zero-area faces, or only faces touching NaN/inf vertices:
faces touching a non-finite vertex are dropped first) gets the worst values, never an
exception: chamfer_l1 = EMPTY_DISTANCE (10.0, beyond the frame's diagonal 2*sqrt(3)),
chamfer_l2 = EMPTY_DISTANCE**2, F-scores 0, normal_consistency 0; components counts the
remaining faces as usual (0 when there are none).
"""
from __future__ import annotations

import hashlib
import threading
from collections import OrderedDict
from pathlib import Path
from typing import NamedTuple

import igl as _igl
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from tetrapipe.pipeline.errors import ShapeError

#: Bumped whenever a metric's definition changes; records scored with an older version are
#: re-scored from their mesh.ply (`tetrapipe rescore`, and automatically by `build`).
METRICS_VERSION = 2


def metrics_version(meta: dict) -> int:
    """The metrics version a record's meta.json says it was scored with (records before
    versioning: 1)."""
    v = meta.get("metrics_version", 1)
    return v if isinstance(v, int) and not isinstance(v, bool) else 1


def needs_rescore(meta: dict) -> bool:
    """True when the record's metrics are older than the current metric code's."""
    return metrics_version(meta) < METRICS_VERSION


#: Worst-case distance for an empty prediction (larger than any distance inside [-1, 1]^3).
EMPTY_DISTANCE = 10.0
#: PSNR cap in dB when the colours match exactly (keeps the value finite).
MAX_PSNR = 100.0
#: Coordinates closer than this are one vertex when counting components.
MERGE_TOLERANCE = 1e-8

SURFACE_METRIC_KEYS = (
    "chamfer_l1", "chamfer_l2",
    "fscore_0.01", "fscore_0.02", "fscore_half_h", "fscore_h",
    "normal_consistency", "components", "gt_components",
)
IMAGE_METRIC_KEYS = ("silhouette_iou", "depth_l1", "color_psnr")


def clean_faces(vertices, faces, path=None) -> tuple[np.ndarray, np.ndarray]:
    """Return `(V, 3) float64`, `(F', 3) int64` keeping faces whose vertices are all finite."""
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(faces).reshape(-1, 3)
    if len(f) and not np.issubdtype(f.dtype, np.integer):
        raise ShapeError("unreadable", path, f"faces have dtype {f.dtype}, expected int")
    f = f.astype(np.int64)
    if len(f) and (f.min() < 0 or f.max() >= len(v)):
        raise ShapeError("unreadable", path, f"face index outside [0, {len(v)})")
    if len(f):
        f = f[np.isfinite(v).all(axis=1)[f].all(axis=1)]
    return v, f


def sample_surface(vertices, faces, n: int, seed: int | np.random.SeedSequence = 0
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Area-weighted uniform samples on a triangle mesh, deterministic for `seed`.

    vertices (V, 3), faces (F, 3) int -> points (n, 3) float64 and their unit face normals
    (n, 3) float64. Zero-area faces are never picked. Raises ValueError if the total area is 0.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    cross = np.cross(b - a, c - a)
    area2 = np.linalg.norm(cross, axis=1)
    cdf = np.cumsum(area2)
    if len(cdf) == 0 or not cdf[-1] > 0:
        raise ValueError("mesh has zero surface area")
    rng = np.random.default_rng(seed)
    u = rng.random(n) * cdf[-1]
    idx = np.minimum(np.searchsorted(cdf, u, side="right"), len(cdf) - 1)
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)  # sqrt makes the barycentric density uniform over the triangle
    pts = (1 - s)[:, None] * a[idx] + (s * (1 - r2))[:, None] * b[idx] + (s * r2)[:, None] * c[idx]
    normals = cross[idx] / area2[idx, None]
    return pts, normals


def _face_components(vertices, faces, tol: float) -> tuple[int, np.ndarray]:
    """(count, (F,) component label of each face): faces joined through shared vertices
    after merging vertices within `tol` (coordinates rounded to a `tol` lattice)."""
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if len(f) == 0:
        return 0, np.zeros(0, np.int64)
    used, f_local = np.unique(f, return_inverse=True)
    key = np.round(v[used] / tol)
    _, merged = np.unique(key, axis=0, return_inverse=True)
    f_m = merged.reshape(-1)[f_local.reshape(-1, 3)]
    n = int(f_m.max()) + 1
    rows = np.concatenate([f_m[:, 0], f_m[:, 1]])
    cols = np.concatenate([f_m[:, 1], f_m[:, 2]])
    graph = coo_matrix((np.ones(len(rows), dtype=np.int8), (rows, cols)), shape=(n, n))
    count, vertex_label = connected_components(graph, directed=False)
    return int(count), vertex_label[f_m[:, 0]]


def mesh_components(vertices, faces, tol: float = MERGE_TOLERANCE) -> int:
    """Connected components of faces joined through shared vertices, after merging vertices
    within `tol` (coordinates rounded to a `tol` lattice). vertices (V, 3), faces (F, 3) -> int.
    """
    return _face_components(vertices, faces, tol)[0]


def largest_component_share(vertices, faces, tol: float = MERGE_TOLERANCE) -> float:
    """Surface area of the largest connected component (as `mesh_components` counts them)
    over the whole surface's: 1.0 for one piece, small for a mesh in fragments (a sampled
    shape with floaters). vertices (V, 3), faces (F, 3) -> float in [0, 1]; 0.0 when empty."""
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    count, label = _face_components(v, f, tol)
    if count == 0:
        return 0.0
    tri = v[f]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    total = float(area.sum())
    return float(np.bincount(label, weights=area, minlength=count).max() / total) if total > 0 else 0.0


def _nondegenerate(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Faces (F', 3) with non-zero area and their unit normals (F', 3) float64."""
    cross = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    norm = np.linalg.norm(cross, axis=1)
    keep = norm > 0
    return f[keep], cross[keep] / norm[keep, None]


def point_mesh_distance(points, vertices, faces) -> tuple[np.ndarray, np.ndarray]:
    """Exact distance from each point to the nearest triangle, and that triangle's index.

    points (P, 3), vertices (V, 3), faces (F, 3) int (F >= 1) -> d (P,) float64, face (P,)
    int64 (an index into `faces`). libigl's AABB tree.
    """
    p = np.ascontiguousarray(points, np.float64)
    v = np.ascontiguousarray(vertices, np.float64)
    f = np.ascontiguousarray(faces, np.int64)
    d2, idx, _ = _igl.point_mesh_squared_distance(p, v, f)
    return np.sqrt(np.maximum(np.asarray(d2, np.float64), 0.0)), np.asarray(idx, np.int64)


class TriangleIndex:
    """A fixed mesh's AABB tree, built once for repeated exact point-to-triangle queries
    (a fit asks the same GT every iteration). vertices (V, 3), faces (F, 3) int (F >= 1)."""

    def __init__(self, vertices, faces):
        self.vertices = np.ascontiguousarray(vertices, np.float64)
        self.faces = np.ascontiguousarray(faces, np.int64)
        self._tree = _igl.AABB()
        self._tree.init(self.vertices, self.faces)

    def query(self, points) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """points (P, 3) -> distance (P,) float64, face (P,) int64, closest point (P, 3)."""
        p = np.ascontiguousarray(points, np.float64)
        d2, fid, cp = self._tree.squared_distance(self.vertices, self.faces, p)
        return (np.sqrt(np.maximum(np.asarray(d2, np.float64), 0.0)),
                np.asarray(fid, np.int64), np.asarray(cp, np.float64))


def mesh_metrics(pred_points, pred_normals, pred_vertices, pred_faces, gt_points, gt_normals,
                 gt_vertices, gt_faces, thresholds) -> tuple[float, float, list[float], float]:
    """Chamfer L1/L2, F-scores and normal consistency, each sample against the other mesh's
    triangles (the module docstring's version-2 conventions).

    *_points (N, 3) / (M, 3) samples with their unit face normals; *_vertices (V, 3) and
    *_faces (F, 3) int with non-zero area; thresholds (T,). Returns (chamfer_l1, chamfer_l2,
    [fscore per threshold], normal_consistency).
    """
    pf, pfn = _nondegenerate(np.asarray(pred_vertices, np.float64), np.asarray(pred_faces, np.int64))
    gf, gfn = _nondegenerate(np.asarray(gt_vertices, np.float64), np.asarray(gt_faces, np.int64))
    d_pg, i_pg = point_mesh_distance(pred_points, gt_vertices, gf)
    d_gp, i_gp = point_mesh_distance(gt_points, pred_vertices, pf)
    return _scores(d_pg, d_gp, pred_normals, gfn[i_pg], gt_normals, pfn[i_gp], thresholds)


def _mesh_metrics_gt(pred_points, pred_normals, pred_vertices, pred_faces, gt: _GTSide,
                     thresholds) -> tuple[float, float, list[float], float]:
    """`mesh_metrics` with the GT's samples, tree and normals prepared once (`_gt_side`)."""
    pf, pfn = _nondegenerate(np.asarray(pred_vertices, np.float64), np.asarray(pred_faces, np.int64))
    d_pg, i_pg, _ = gt.index.query(pred_points)
    d_gp, i_gp = point_mesh_distance(gt.points, pred_vertices, pf)
    return _scores(d_pg, d_gp, pred_normals, gt.face_normals[i_pg], gt.normals, pfn[i_gp],
                   thresholds)


def _scores(d_pg, d_gp, pn, pn_match, gn, gn_match, thresholds):
    """Chamfer L1/L2, F-scores and normal consistency from the two directions' distances and
    each sample's normal with the normal it was matched to."""
    chamfer_l1 = 0.5 * (d_pg.mean() + d_gp.mean())
    chamfer_l2 = 0.5 * (np.mean(d_pg ** 2) + np.mean(d_gp ** 2))
    fscores = []
    for t in thresholds:
        prec, rec = np.mean(d_pg < t), np.mean(d_gp < t)
        fscores.append(float(2 * prec * rec / (prec + rec)) if prec + rec > 0 else 0.0)
    pn, gn = np.asarray(pn, np.float64), np.asarray(gn, np.float64)
    nc_p = np.abs(np.einsum("ij,ij->i", pn, np.asarray(pn_match, np.float64))).mean()
    nc_g = np.abs(np.einsum("ij,ij->i", gn, np.asarray(gn_match, np.float64))).mean()
    return float(chamfer_l1), float(chamfer_l2), fscores, float(0.5 * (nc_p + nc_g))


def cloud_metrics(pred_points, pred_normals, gt_points, gt_normals, thresholds
                  ) -> tuple[float, float, list[float], float]:
    """Chamfer L1/L2, F-scores and normal consistency between two oriented point clouds
    (nearest sample, not nearest triangle: metrics version 1's convention, for clouds).

    pred_points (N, 3), pred_normals (N, 3), gt_points (M, 3), gt_normals (M, 3), thresholds
    (T,) -> (chamfer_l1, chamfer_l2, [fscore per threshold], normal_consistency); the
    conventions are the module docstring's.
    """
    pp, gp = np.asarray(pred_points, np.float64), np.asarray(gt_points, np.float64)
    d_pg, i_pg = cKDTree(gp).query(pp, k=1, workers=1)
    d_gp, i_gp = cKDTree(pp).query(gp, k=1, workers=1)
    pn, gn = np.asarray(pred_normals, np.float64), np.asarray(gt_normals, np.float64)
    return _scores(d_pg, d_gp, pn, gn[i_pg], gn, pn[i_gp], thresholds)


class _GTSide(NamedTuple):
    """What `surface_metrics` derives from the GT alone (the same for every mesh scored
    against it with the same n_samples and seed)."""

    vertices: np.ndarray          # (V, 3) float64, cleaned
    faces: np.ndarray             # (F, 3) int64, cleaned
    points: np.ndarray | None     # (n, 3) samples (None: the GT has no area)
    normals: np.ndarray | None
    components: int
    index: "TriangleIndex | None"  # AABB tree on the non-degenerate faces
    face_normals: np.ndarray | None  # (F', 3) unit normals of those faces


def _digest(*arrays: np.ndarray) -> bytes:
    h = hashlib.blake2b(digest_size=20)
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    return h.digest()


_GT_CACHE: OrderedDict = OrderedDict()
_GT_CACHE_SIZE = 2
_GT_LOCK = threading.Lock()


def _gt_side(gt_vertices, gt_faces, n_samples: int, seed: int, path) -> _GTSide:
    """The GT's half of the metrics, cached on the GT's content (a fit scores its mesh and
    the oracle's against one GT: the samples, components and AABB tree are built once)."""
    gv, gf = clean_faces(gt_vertices, gt_faces, path)
    key = (_digest(gv, gf), int(n_samples), int(seed))
    with _GT_LOCK:
        hit = _GT_CACHE.get(key)
        if hit is not None:
            _GT_CACHE.move_to_end(key)
            return hit
    _, gt_seq = np.random.SeedSequence(seed).spawn(2)
    try:
        g_pts, g_nrm = sample_surface(gv, gf, n_samples, gt_seq)
    except ValueError:
        g_pts = g_nrm = None
    index = gfn = None
    if g_pts is not None:
        gf_nd, gfn = _nondegenerate(gv, gf)
        index = TriangleIndex(gv, gf_nd)
    out = _GTSide(gv, gf, g_pts, g_nrm, mesh_components(gv, gf), index, gfn)
    with _GT_LOCK:
        _GT_CACHE[key] = out
        while len(_GT_CACHE) > _GT_CACHE_SIZE:
            _GT_CACHE.popitem(last=False)
    return out


def clear_cache() -> None:
    """Drop the GT sides `surface_metrics` keeps (two, keyed on content)."""
    with _GT_LOCK:
        _GT_CACHE.clear()


def surface_metrics(pred_vertices, pred_faces, gt_vertices, gt_faces, h: float,
                    n_samples: int = 100_000, seed: int = 0, *,
                    path: str | Path | None = None) -> dict:
    """Quality of a predicted mesh against the ground truth, keys `SURFACE_METRIC_KEYS`.

    pred/gt vertices (V, 3), faces (F, 3) int; h: grid spacing in the normalised frame (2/R).
    Returns {key: float | int}. An empty prediction gives the worst values (module docstring);
    a GT without area raises ShapeError("degenerate") and out-of-range face indices raise
    ShapeError("unreadable"), both naming `path` (the GT's source file, if the caller has it).
    """
    if n_samples < 1:
        raise ValueError(f"n_samples must be >= 1, got {n_samples}")
    thresholds = (0.01, 0.02, 0.5 * h, h)
    gt = _gt_side(gt_vertices, gt_faces, n_samples, seed, path)
    pv, pf = clean_faces(pred_vertices, pred_faces, path)
    pred_seq, _ = np.random.SeedSequence(seed).spawn(2)
    if gt.points is None:
        try:   # the same error as before the cache
            sample_surface(gt.vertices, gt.faces, n_samples, 0)
        except ValueError as e:
            raise ShapeError("degenerate", path, f"ground truth: {e}") from None
    out = {"gt_components": gt.components}
    try:
        p_pts, p_nrm = sample_surface(pv, pf, n_samples, pred_seq)
    except ValueError:  # no faces or no area: the worst score, not an error
        out.update({"chamfer_l1": EMPTY_DISTANCE, "chamfer_l2": EMPTY_DISTANCE ** 2,
                    "normal_consistency": 0.0, "components": mesh_components(pv, pf)})
        fs = [0.0] * 4
    else:
        l1, l2, fs, nc = _mesh_metrics_gt(p_pts, p_nrm, pv, pf, gt, thresholds)
        out.update({"chamfer_l1": l1, "chamfer_l2": l2, "normal_consistency": nc,
                    "components": mesh_components(pv, pf)})
    out.update(zip(("fscore_0.01", "fscore_0.02", "fscore_half_h", "fscore_h"), fs))
    return {k: out[k] for k in SURFACE_METRIC_KEYS}


def _array(x) -> np.ndarray:
    if hasattr(x, "detach"):  # a torch tensor; no torch import needed here
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


def image_metrics(pred_mask, pred_depth, pred_color, target_mask, target_depth, target_color) -> dict:
    """Held-out view metrics, keys `IMAGE_METRIC_KEYS`.

    First-layer renders as numpy arrays or torch tensors, so nothing here depends on the
    renderer: masks (B, H, W) (set where > 0.5), depths (B, H, W) in metric units, colours
    (B, H, W, 3) in [0, 1].
    - silhouette_iou: |pred & gt| / |pred | gt| pooled over all views (1.0 if both are empty).
    - depth_l1: mean |depth_pred - depth_gt| over pixels set in both masks
      (EMPTY_DISTANCE if there are none).
    - color_psnr: 10 log10(1 / MSE) in dB, the MSE over the pixels set in both masks (the
      colour where both surfaces are seen: silhouette errors are silhouette_iou's business,
      not colour's) and the three channels; capped at MAX_PSNR; 0.0 if no pixel is in both.
    """
    pm, tm = _array(pred_mask) > 0.5, _array(target_mask) > 0.5
    pd, td = _array(pred_depth), _array(target_depth)
    pc, tc = _array(pred_color), _array(target_color)
    if pm.ndim != 3 or not (pm.shape == tm.shape == pd.shape == td.shape):
        raise ValueError(f"mask/depth shapes {pm.shape} {tm.shape} {pd.shape} {td.shape}, expected one (B, H, W)")
    if not (pc.shape == tc.shape == pm.shape + (3,)):
        raise ValueError(f"color shapes {pc.shape} {tc.shape}, expected {pm.shape + (3,)}")
    union = np.count_nonzero(pm | tm)
    iou = np.count_nonzero(pm & tm) / union if union else 1.0
    both = pm & tm
    depth_l1 = float(np.abs(pd[both] - td[both]).mean()) if both.any() else EMPTY_DISTANCE
    if both.any():
        mse = float(np.mean((pc[both] - tc[both]) ** 2))
        psnr = min(MAX_PSNR, 10.0 * np.log10(1.0 / mse)) if mse > 0 else MAX_PSNR
    else:
        psnr = 0.0
    return {"silhouette_iou": float(iou), "depth_l1": depth_l1, "color_psnr": float(psnr)}
