"""Generation metrics between sets of point clouds: 1-NNA, MMD and COV over CD and EMD.

Conventions (all distances Euclidean, in the dataset's normalised [-1, 1]^3 frame unless a
`normalize` mode is asked for):
- Clouds: `sample_point_cloud` draws n points area-weighted from a mesh (seeded; default
  n = 2048, as PointFlow and TetraDiffusion evaluate).
- CD (PointFlow's): mean over a of the squared distance to its nearest point in b, plus the
  same from b to a (the sum, not halved; tetrapipe.pipeline.surface_metrics' chamfer_l2 is half this).
- EMD: exact, for equal-size clouds: the optimal one-to-one matching minimising the summed
  Euclidean distance (scipy.optimize.linear_sum_assignment), reported as the mean matched
  distance (not squared). PointFlow's code uses an approximate matching (CUDA approxmatch),
  so its EMD values differ from these; exact is the reference it approximates.
- From the pairwise matrices D_sr (samples x refs), D_ss, D_rr:
  MMD = mean over refs of the distance to their nearest sample;
  COV = fraction of refs that are the nearest ref of at least one sample;
  1-NNA = accuracy of the leave-one-out 1-nearest-neighbour classifier over samples U refs
  (label = which set a cloud came from); 0.5 is ideal, 1.0 means the sets are told apart,
  below 0.5 means each cloud's nearest is in the other set (e.g. 0.0 for a copy of the refs).
  Ties go to the lowest index of [samples, refs] (numpy argmin).
- EMD cost (0.2-0.9 s per pair at 2048 points here, vs ~5 ms for CD) decides its method: all
  S*R + S(S-1)/2 + R(R-1)/2 pairs exactly when that is at most `emd_max_pairs`, otherwise
  the same pairs on a seeded random subset of `emd_subset_points` points per cloud (a random
  subset of an area-weighted sample is an area-weighted sample: the same metric at a
  smaller n, so slightly larger distances). The output's "emd" entry says which.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree
from scipy.spatial.distance import cdist

from tetrapipe.pipeline.errors import ShapeError

# the same face validation surface_metrics applies (one rule for both)
from tetrapipe.pipeline.surface_metrics import clean_faces, sample_surface

NORMALIZE_MODES = (None, "unit_sphere", "bbox")
#: Default EMD budget: pairs computed exactly at full size (0.2-0.9 s each at 2048 points).
EMD_MAX_PAIRS = 300
#: Points per cloud for the subset EMD when the budget is exceeded (~25 ms per pair).
EMD_SUBSET_POINTS = 512


def normalize_cloud(points, mode: str | None) -> np.ndarray:
    """Per-cloud rescaling. points (n, 3) -> (n, 3) float64.

    None: unchanged; "unit_sphere": centroid (mean) to the origin, farthest point at radius 1;
    "bbox": bounding-box centre to the origin, longest half-extent 1 (fits [-1, 1]^3).
    """
    if mode not in NORMALIZE_MODES:
        raise ValueError(f"normalize must be one of {NORMALIZE_MODES}, got {mode!r}")
    p = np.asarray(points, dtype=np.float64)
    if mode is None:
        return p.copy()
    if mode == "unit_sphere":
        p = p - p.mean(axis=0)
        scale = np.linalg.norm(p, axis=1).max()
    else:
        lo, hi = p.min(axis=0), p.max(axis=0)
        p = p - 0.5 * (lo + hi)
        scale = 0.5 * (hi - lo).max()
    return p / scale if scale > 0 else p


def sample_point_cloud(vertices, faces, n: int = 2048, seed: int = 0,
                       normalize: str | None = None, *, path: str | Path | None = None) -> np.ndarray:
    """n points area-weighted on a triangle mesh, deterministic for `seed`.

    vertices (V, 3), faces (F, 3) int -> (n, 3) float64, in the mesh's frame unless
    `normalize` (see `normalize_cloud`). Faces touching a non-finite vertex are dropped.
    Raises ShapeError naming `path`: "unreadable" (face indices out of range or not
    integers), "no_faces" (none left), "degenerate" (zero total area).
    """
    if int(n) < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    v, f = clean_faces(vertices, faces, path)
    if len(f) == 0:
        raise ShapeError("no_faces", path, "no faces with finite vertices to sample")
    try:
        points, _ = sample_surface(v, f, int(n), seed)
    except ValueError as e:
        raise ShapeError("degenerate", path, str(e)) from None
    return normalize_cloud(points, normalize)


def _cloud(x, name: str = "cloud") -> np.ndarray:
    p = np.asarray(x, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0:
        raise ValueError(f"{name} must be a non-empty (n, 3) array, got shape {p.shape}")
    if not np.isfinite(p).all():
        raise ValueError(f"{name} has non-finite coordinates")
    return p


def chamfer_distance(a, b) -> float:
    """PointFlow's CD: mean_a min_b |a-b|^2 + mean_b min_a |a-b|^2. a (n, 3), b (m, 3)."""
    a, b = _cloud(a, "a"), _cloud(b, "b")
    d_ab, _ = cKDTree(b).query(a, k=1, workers=1)
    d_ba, _ = cKDTree(a).query(b, k=1, workers=1)
    return float(np.mean(d_ab ** 2) + np.mean(d_ba ** 2))


def emd(a, b) -> float:
    """Exact EMD: mean Euclidean distance of the optimal bijection. a, b (n, 3), equal n."""
    a, b = _cloud(a, "a"), _cloud(b, "b")
    if len(a) != len(b):
        raise ValueError(f"exact EMD needs equal-size clouds, got {len(a)} and {len(b)}")
    cost = cdist(a, b)
    rows, cols = linear_sum_assignment(cost)
    return float(cost[rows, cols].mean())


def _pairwise(fn, nx: int, ny: int | None) -> np.ndarray:
    """fn(i, j) over all index pairs; ny=None: the symmetric (nx, nx) matrix, each unordered
    pair once, zero diagonal."""
    if ny is None:
        out = np.zeros((nx, nx))
        for i, j in zip(*np.triu_indices(nx, k=1)):
            out[i, j] = out[j, i] = fn(i, j)
        return out
    out = np.empty((nx, ny))
    for i in range(nx):
        for j in range(ny):
            out[i, j] = fn(i, j)
    return out


def pairwise_chamfer(xs, ys=None) -> np.ndarray:
    """CD between every cloud of xs and every cloud of ys (default ys = xs, zero diagonal).

    xs: list of (n_i, 3); ys: list of (m_j, 3) -> (len(xs), len(ys)) float64. Each cloud's
    KD-tree is built once.
    """
    xs = [_cloud(x, f"xs[{i}]") for i, x in enumerate(xs)]
    ys_ = xs if ys is None else [_cloud(y, f"ys[{j}]") for j, y in enumerate(ys)]
    tx = [cKDTree(x) for x in xs]
    ty = tx if ys is None else [cKDTree(y) for y in ys_]

    def cd(i, j):
        d_xy, _ = ty[j].query(xs[i], k=1, workers=1)
        d_yx, _ = tx[i].query(ys_[j], k=1, workers=1)
        return float(np.mean(d_xy ** 2) + np.mean(d_yx ** 2))

    return _pairwise(cd, len(xs), None if ys is None else len(ys_))


def pairwise_emd(xs, ys=None) -> np.ndarray:
    """Exact EMD between every cloud of xs and of ys (default ys = xs, zero diagonal).

    All clouds (n, 3) with the same n -> (len(xs), len(ys)) float64.
    """
    xs = [_cloud(x, f"xs[{i}]") for i, x in enumerate(xs)]
    ys_ = xs if ys is None else [_cloud(y, f"ys[{j}]") for j, y in enumerate(ys)]
    return _pairwise(lambda i, j: emd(xs[i], ys_[j]), len(xs), None if ys is None else len(ys_))


def mmd_cov(d_sr) -> tuple[float, float]:
    """MMD and COV from a (S, R) samples x refs distance matrix (module docstring)."""
    d = np.asarray(d_sr, dtype=np.float64)
    if d.ndim != 2 or 0 in d.shape:
        raise ValueError(f"d_sr must be a non-empty (S, R) matrix, got shape {d.shape}")
    mmd = float(d.min(axis=0).mean())
    cov = float(len(np.unique(d.argmin(axis=1))) / d.shape[1])
    return mmd, cov


def nna_accuracy(d_ss, d_sr, d_rr) -> dict:
    """Leave-one-out 1-NN accuracy over samples U refs.

    d_ss (S, S), d_sr (S, R), d_rr (R, R) distance matrices (diagonals ignored) ->
    {"1-NNA": overall, "1-NNA_samples": accuracy on the samples, "1-NNA_refs": on the refs}.
    """
    d_ss, d_sr, d_rr = (np.asarray(m, dtype=np.float64) for m in (d_ss, d_sr, d_rr))
    s, r = d_sr.shape
    if d_ss.shape != (s, s) or d_rr.shape != (r, r):
        raise ValueError(f"matrix shapes {d_ss.shape} {d_sr.shape} {d_rr.shape} do not agree")
    full = np.block([[d_ss, d_sr], [d_sr.T, d_rr]])
    np.fill_diagonal(full, np.inf)
    label = np.r_[np.ones(s, bool), np.zeros(r, bool)]
    correct = label[full.argmin(axis=1)] == label
    return {"1-NNA": float(correct.mean()), "1-NNA_samples": float(correct[:s].mean()),
            "1-NNA_refs": float(correct[s:].mean())}


def _prepare(clouds, n_points: int, rng: np.random.Generator, name: str) -> list[np.ndarray]:
    """Each cloud as (n_points, 3): larger ones get a seeded random subset (no repeats)."""
    out = []
    for i, c in enumerate(clouds):
        p = _cloud(c, f"{name}[{i}]")
        if len(p) < n_points:
            raise ValueError(f"{name}[{i}] has {len(p)} points, fewer than n_points={n_points}")
        out.append(p if len(p) == n_points else p[rng.choice(len(p), n_points, replace=False)])
    return out


def _set_metrics(d_ss, d_sr, d_rr) -> dict:
    mmd, cov = mmd_cov(d_sr)
    return {**nna_accuracy(d_ss, d_sr, d_rr), "MMD": mmd, "COV": cov}


def evaluate_sets(samples, refs, n_points: int = 2048, emd_max_pairs: int = EMD_MAX_PAIRS,
                  emd_subset_points: int = EMD_SUBSET_POINTS, seed: int = 0,
                  normalize: str | None = None) -> dict:
    """1-NNA, MMD and COV with CD and EMD between generated and reference point clouds.

    samples: S clouds, refs: R clouds, each (n_i, 3) with n_i >= n_points (a larger cloud
    is cut to a seeded random n_points subset); normalize: per-cloud rescaling
    (`normalize_cloud`), default none. EMD runs exactly if its pair count is at most
    emd_max_pairs, else on emd_subset_points-point subsets (module docstring). Returns a
    JSON-ready dict:
    {"samples": S, "refs": R, "points": n_points, "normalize": ...,
     "cd": {"1-NNA", "1-NNA_samples", "1-NNA_refs", "MMD", "COV"},
     "emd": {same keys, "method": "exact" | "subset", "points": points per cloud used,
             "pairs": pairs computed}}
    """
    samples, refs = list(samples), list(refs)
    if not samples or not refs:
        raise ValueError(f"need at least one sample and one ref, got {len(samples)} and {len(refs)}")
    if n_points < 1 or emd_subset_points < 1:
        raise ValueError(f"n_points and emd_subset_points must be >= 1, got {n_points}, {emd_subset_points}")
    rng_prep, rng_emd = (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(2))
    s_pts = [normalize_cloud(p, normalize) for p in _prepare(samples, n_points, rng_prep, "samples")]
    r_pts = [normalize_cloud(p, normalize) for p in _prepare(refs, n_points, rng_prep, "refs")]
    ns, nr = len(s_pts), len(r_pts)

    cd = _set_metrics(pairwise_chamfer(s_pts), pairwise_chamfer(s_pts, r_pts), pairwise_chamfer(r_pts))

    pairs = ns * nr + ns * (ns - 1) // 2 + nr * (nr - 1) // 2
    if pairs <= emd_max_pairs or emd_subset_points >= n_points:
        method, points, s_e, r_e = "exact", n_points, s_pts, r_pts
    else:
        method, points = "subset", emd_subset_points
        s_e = [p[rng_emd.choice(n_points, points, replace=False)] for p in s_pts]
        r_e = [p[rng_emd.choice(n_points, points, replace=False)] for p in r_pts]
    em = _set_metrics(pairwise_emd(s_e), pairwise_emd(s_e, r_e), pairwise_emd(r_e))
    em.update({"method": method, "points": points, "pairs": pairs})
    return {"samples": ns, "refs": nr, "points": n_points, "normalize": normalize, "cd": cd, "emd": em}
