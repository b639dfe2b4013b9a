"""Geometric pre-solve: grid values fitted to the GT by least squares, no rendering.

What the fast preset does before (and instead of most of) the rendered refinement. Images
see the surface at pixel scale (about 0.01 units at 256^2); at R=128 the direct oracle is
already closer than that on smooth closed shapes, so rendered losses alone walk away from a
good start. These solves see the exact GT instead:

- `open_band_sdf`: the winding-number sign cannot hold an open sheet (both sides read |w| ~
  0.5); grid vertices near GT triangles whose two sides get the same sign are put inside a
  band of half-width `tau` around the sheet, so the sheet becomes a thin closed solid the grid
  can carry (its two faces are then projected back onto the sheet).
- `project_deformation`: with the SDF fixed to its sign (stage 2) every surface vertex is the
  midpoint of a crossing edge of the deformed grid; the deformation is solved so that those
  midpoints land on their closest GT points (linear least squares with a deformation
  smoothness term, repeated as the closest points move: an ICP on the grid).
- `solve_colors`: grid vertex colours by least squares so that the marched surface, colour
  interpolated as the renderer does, reproduces the texture at dense GT surface samples.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import torch
from trimesh.triangles import closest_point

from tetrapipe.pipeline.sdf import SurfaceQuery, unsigned_distance, winding_number
from tetrapipe.pipeline.surface_metrics import point_mesh_distance
from tetrapipe.pipeline.texture import barycentric


def parity_sdf(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray,
               query: SurfaceQuery | None = None) -> np.ndarray:
    """Signed distance (P,) float32 whose inside is where the winding number rounds to an odd
    number: like |w| > 0.5 for a simple solid, but a part enclosed in another (w ~ 2: seats in
    a closed car body, one part overlapping another) becomes a boundary the grid carries,
    instead of vanishing inside the outer solid. Those surfaces are real GT faces, seen in
    the second depth layer; the threshold sign erases them, the rendered fit has to carve them
    back out over thousands of iterations.

    `query`: the mesh already seen from `points` (tetrapipe.pipeline.sdf.query_surface; the
    fit's start shares one with the oracle SDF); without it the exact winding number and
    distance are computed here."""
    if query is None:
        w = np.abs(winding_number(vertices, faces, points))
        d = unsigned_distance(vertices, faces, points)
        odd = (np.floor(w + 0.5).astype(np.int64) % 2) == 1
    else:
        odd, d = query.odd(), query.distance
    return np.where(odd, -d, d).astype(np.float32)


def open_faces(vertices: np.ndarray, faces: np.ndarray, eps: float,
               method: str = "exact") -> np.ndarray:
    """(F,) bool: GT faces whose two sides, `eps` off the centroid along the normal, are both
    outside by the winding number (|w| <= 0.5): open sheets in the open, which the
    winding-number sign loses. (Both sides inside is a face within a solid: no band.)
    `method`: the winding back end (tetrapipe.pipeline.sdf); "auto" re-evaluates near-0.5
    values exactly but skips the on-surface pass (each point is `eps` off its own face)."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    tri = v[f]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    ln = np.linalg.norm(n, axis=1)
    ok = ln > 0
    n[ok] /= ln[ok, None]
    c = tri.mean(1)
    w = winding_number(v, f, np.concatenate([c + eps * n, c - eps * n]), method=method,
                       surface_distance=np.inf)
    ins = np.abs(w) > 0.5
    same = ins[:len(f)] == ins[len(f):]
    return same & ok & ~ins[:len(f)]          # both sides outside: an open sheet in the open


def open_band_sdf(vertices: np.ndarray, faces: np.ndarray, grid_vertices: np.ndarray,
                  sdf: np.ndarray, tau: float, eps: float,
                  method: str = "exact") -> tuple[np.ndarray, float]:
    """SDF (N,) float32 with a band of half-width `tau` around the GT's open sheets set inside
    (min of the signed distance and distance - tau), and the fraction of GT area found open.
    `method`: `open_faces`'s winding back end."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    sheet = open_faces(v, f, eps, method=method)
    area = np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    frac = float(area[sheet].sum() / max(area.sum(), 1e-300))
    if not sheet.any():
        return np.asarray(sdf, np.float32), frac
    near = np.abs(sdf) < tau
    d, _ = point_mesh_distance(grid_vertices[near], v, f[sheet])
    out = np.asarray(sdf, np.float32).copy()
    idx = np.flatnonzero(near)
    out[idx] = np.minimum(out[idx], (d - tau).astype(np.float32))
    return out, frac


def _crossing(edges: np.ndarray, inside: np.ndarray) -> np.ndarray:
    return edges[inside[edges[:, 0]] != inside[edges[:, 1]]]


def project_deformation(grid_vertices: np.ndarray, edges: np.ndarray, inside: np.ndarray,
                        deform: np.ndarray, gt_vertices: np.ndarray, gt_faces: np.ndarray,
                        bound: float, rounds: int = 4, smooth: float = 0.002,
                        anchor: float = 1e-4, trim: float | None = None,
                        gt_points: np.ndarray | None = None,
                        surface_faces: np.ndarray | None = None) -> tuple[np.ndarray, list[float]]:
    """Deformation (N, 3) float64 (world units) putting the sign-fixed surface on the GT.

    grid_vertices (N, 3), edges (E, 2) int grid edges, inside (N,) bool (sdf < 0), deform
    (N, 3) the current deformation (kept for vertices off the surface), bound: |D| limit per
    axis. Each round solves, over the crossing edges' end vertices,
        min sum_e w_e |m_e(D) - c_e|^2 + sum_g |p_g(D) - g|^2
            + smooth sum_(i,j) |D_i - D_j|^2 + anchor sum_i |D_i - D0_i|^2
    with m_e the midpoint of crossing edge e and c_e its closest GT point; w_e = 0 where
    |m_e - c_e| > trim (caps over holes, sheets the grid cannot follow: left to the
    regulariser; GT samples likewise); with `gt_points` (G, 3), p_g is each GT sample's closest point on the current
    surface (fixed barycentrics in its triangle, linear in the six grid vertices), which pulls
    triangle interiors, not only vertices, onto the GT; it needs `surface_faces` (F, 3), the
    sign-fixed marched faces, whose vertex k is crossing edge k in ascending edge order (as
    tetrapipe.pipeline.marching numbers them). Smoothness runs over grid edges
    between those vertices; D0 is the deformation the round starts from. Returns D and the mean
    |m_e - c_e| before each round's solve (and once after the last).
    """
    g = np.asarray(grid_vertices, np.float64)
    D = np.asarray(deform, np.float64).copy()
    e_all = np.asarray(edges, np.int64)
    cross = _crossing(e_all, inside)
    if len(cross) == 0:
        return D, []
    act = np.unique(cross)
    loc = np.full(len(g), -1, np.int64)
    loc[act] = np.arange(len(act))
    m, n = len(cross), len(act)
    e = e_all[(loc[e_all[:, 0]] >= 0) & (loc[e_all[:, 1]] >= 0)]
    k = len(e)
    G = sp.csr_matrix((np.concatenate([np.ones(k), -np.ones(k)]),
                       (np.tile(np.arange(k), 2), np.concatenate([loc[e[:, 0]], loc[e[:, 1]]]))),
                      shape=(k, n))
    reg = (smooth * (G.T @ G) + anchor * sp.identity(n)).tocsr()
    rows_e = np.repeat(np.arange(m), 2)
    cols_e = loc[cross].ravel()
    mid_g = 0.5 * (g[cross[:, 0]] + g[cross[:, 1]])
    faces = surface_faces if gt_points is not None else None
    residuals = []
    for r in range(rounds + 1):
        mid = mid_g + 0.5 * (D[cross[:, 0]] + D[cross[:, 1]])
        d, fid = point_mesh_distance(mid, gt_vertices, gt_faces)
        residuals.append(float(d.mean()))
        if r == rounds:
            break
        cp = _closest_on(gt_vertices, gt_faces, mid, fid)
        w = np.ones(m) if trim is None else (d <= trim).astype(np.float64)
        A = sp.csr_matrix((np.repeat(w, 2) * 0.5, (rows_e, cols_e)), shape=(m, n))
        lhs = A.T @ A
        rhs = A.T @ (w[:, None] * (cp - mid_g))
        if faces is not None and len(faces):
            B, tgt = _sample_rows(mid, faces, cross, loc, gt_points, mid_g, trim)
            lhs = lhs + B.T @ B
            rhs = rhs + B.T @ tgt
        D0 = D[act]
        solve = spla.factorized((lhs + reg).tocsc())
        rhs = rhs + anchor * D0
        sol = np.stack([solve(np.ascontiguousarray(rhs[:, c])) for c in range(3)], 1)
        D[act] = np.clip(sol, -bound, bound)
    return D, residuals


def _sample_rows(mid, faces, cross, loc, gt_points, mid_g, trim):
    """Rows of the GT-sample term: each sample's closest point on the midpoint surface, as a
    fixed barycentric mix of three midpoints, i.e. of six grid vertices (weights b_k / 2).
    Samples farther than `trim` from the surface (parts it does not carry, e.g. enclosed in a
    solid) are left out: pulling towards them would dent the surface that is there."""

    d, fid = point_mesh_distance(gt_points, mid, faces)
    if trim is not None:
        near = d <= trim
        gt_points, fid = np.asarray(gt_points)[near], fid[near]
    cp = _closest_on(mid, faces, gt_points, fid)
    b = np.clip(barycentric(mid[faces[fid]], cp), 0, 1)
    b /= np.maximum(b.sum(1, keepdims=True), 1e-12)
    corner = faces[fid]                                       # (G, 3) into cross
    cols = loc[cross[corner]].reshape(len(fid), 6)
    vals = np.repeat(b, 2, axis=1) * 0.5
    B = sp.csr_matrix((vals.ravel(), (np.repeat(np.arange(len(fid)), 6), cols.ravel())),
                      shape=(len(fid), int(loc.max()) + 1))
    base = (b[:, :, None] * mid_g[corner]).sum(1)             # the undeformed part of p_g
    return B, np.asarray(gt_points, np.float64) - base


def _closest_on(vertices, faces, points, fid) -> np.ndarray:
    """Closest points (P, 3) on the given faces (P,) of a mesh (exact point-triangle)."""
    tri = np.asarray(vertices, np.float64)[np.asarray(faces, np.int64)[fid]]
    return closest_point(tri, np.asarray(points, np.float64))


def solve_colors(surface_vertices: np.ndarray, surface_faces: np.ndarray, vert_edges: np.ndarray,
                 edges: np.ndarray, n_grid: int, sample_points: np.ndarray,
                 sample_colors: np.ndarray, color0: np.ndarray, reg: float = 1e-3
                 ) -> np.ndarray:
    """Grid colours (N, 3) float32 in [0, 1] fitted to GT colour samples through the marched
    surface.

    surface_vertices (M, 3), surface_faces (F, 3): the sign-fixed marched surface whose vertex
    k is the midpoint of grid edge edges[vert_edges[k]] (colour the mean of its ends, as
    marching interpolates features); sample_points (S, 3) with sample_colors (S, 3): dense GT
    samples; color0 (N, 3): the prior (kept off the surface, weight `reg` on it). Each sample's
    colour is matched at its closest surface point (barycentric in the closest triangle).
    """

    _, fid = point_mesh_distance(sample_points, surface_vertices, surface_faces)
    cp = _closest_on(surface_vertices, surface_faces, sample_points, fid)
    bary = np.clip(barycentric(np.asarray(surface_vertices, np.float64)[surface_faces[fid]], cp), 0, 1)
    bary /= np.maximum(bary.sum(1, keepdims=True), 1e-12)
    ends = np.asarray(edges, np.int64)[np.asarray(vert_edges, np.int64)]      # (M, 2)
    corner = surface_faces[fid]                                               # (S, 3)
    cols = ends[corner].reshape(len(fid), 6)                                   # grid vertices
    vals = np.repeat(bary, 2, axis=1) * 0.5
    act = np.unique(ends)
    loc = np.full(n_grid, -1, np.int64)
    loc[act] = np.arange(len(act))
    S, n = len(fid), len(act)
    A = sp.csr_matrix((vals.ravel(), (np.repeat(np.arange(S), 6), loc[cols].ravel())), shape=(S, n))
    # reg is per sample: scale it by samples per unknown so it means the same at any density
    lam = reg * S / max(n, 1)
    M = (A.T @ A + lam * sp.identity(n)).tocsc()
    solve = spla.factorized(M)
    c0 = np.asarray(color0, np.float64)
    rhs = A.T @ np.asarray(sample_colors, np.float64) + lam * c0[act]
    out = c0.copy()
    out[act] = np.stack([solve(rhs[:, c]) for c in range(3)], 1)
    return np.clip(out, 0.0, 1.0).astype(np.float32)


def marched_midpoints(marcher, grid_vertices: torch.Tensor, deform: torch.Tensor,
                      inside: torch.Tensor):
    """The sign-fixed surface (verts (M,3) numpy, faces (F,3) numpy, vert_edges (M,) numpy)."""
    with torch.no_grad():
        sdf = torch.where(inside, -1.0, 1.0)
        s = marcher.extract(grid_vertices + deform, sdf)
    return (s.verts.cpu().numpy(), s.faces.cpu().numpy().astype(np.int64),
            s.vert_edges.cpu().numpy())
