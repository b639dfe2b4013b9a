"""Fitting losses (TetraDiffusion supplement, with the public code's defects avoided).

All image losses compare a `RenderOutput`-like prediction to the cached ground-truth target
views, per layer; depth is metric (distance from the eye), never normalised per image.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from scipy.spatial import cKDTree
from trimesh.triangles import closest_point

from tetrapipe.fitting.config import LossWeights  # noqa: F401  (the component's config lives with the others)
from tetrapipe.pipeline.surface_metrics import TriangleIndex, point_mesh_distance
from tetrapipe.pipeline.texture import barycentric


def sdf_reg_loss(sdf: torch.Tensor, edges: torch.Tensor) -> torch.Tensor:
    """Sign-flip cross-entropy over grid edges (nvdiffrec's sdf_reg_loss).

    sdf (N,) float; edges (E,2) long. Pushes the SDF on both ends of every sign-changing edge
    towards its own sign, which removes floaters and spurious sign changes.
    """
    sa, sb = sdf[edges[:, 0]], sdf[edges[:, 1]]
    flip = (sa < 0) != (sb < 0)  # zero counts as outside, as in marching
    if not bool(flip.any()):
        return sdf.sum() * 0.0
    sa, sb = sa[flip], sb[flip]
    loss = F.binary_cross_entropy_with_logits(sa, (sb >= 0).to(sa.dtype)) + \
        F.binary_cross_entropy_with_logits(sb, (sa >= 0).to(sb.dtype))
    return loss


def umbrella_laplacian(verts: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Mean squared uniform (umbrella) Laplacian of a triangle mesh.

    verts (V,3), faces (F,3) long. Sum over vertices of |v - mean(neighbours)|^2 / V.
    """
    if faces.shape[0] == 0:
        return verts.sum() * 0.0
    e = torch.cat([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]], 0)
    e = torch.cat([e, e.flip(1)], 0)
    nv = verts.shape[0]
    acc = torch.zeros_like(verts).index_add_(0, e[:, 0], verts[e[:, 1]])
    deg = torch.zeros(nv, dtype=verts.dtype, device=verts.device).index_add_(
        0, e[:, 0], torch.ones(e.shape[0], dtype=verts.dtype, device=verts.device))
    used = deg > 0
    lap = verts[used] - acc[used] / deg[used, None]
    return (lap ** 2).sum(-1).mean()


def sample_mesh_points(verts: torch.Tensor, faces: torch.Tensor, n: int,
                       generator: torch.Generator | None = None) -> torch.Tensor:
    """Area-weighted differentiable surface samples (n,3): faces picked without grad,
    positions as barycentric combinations of the (grad-carrying) vertices."""
    v0, v1, v2 = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    area = torch.linalg.cross(v1 - v0, v2 - v0).norm(dim=-1).detach()
    if float(area.sum()) <= 0:
        return verts[:0]
    # draws on the generator's (CPU) device, then moved: the same samples on any device
    idx = torch.multinomial(area.cpu(), n, replacement=True, generator=generator).to(verts.device)
    u = torch.rand(n, 2, generator=generator, dtype=verts.dtype).to(verts.device)
    flip = u.sum(-1) > 1
    u = torch.where(flip[:, None], 1 - u, u)
    return v0[idx] + u[:, :1] * (v1[idx] - v0[idx]) + u[:, 1:] * (v2[idx] - v0[idx])


def chamfer_loss(pred_points: torch.Tensor, gt_points: np.ndarray, gt_tree: cKDTree) -> torch.Tensor:
    """Symmetric chamfer (mean squared NN distances, both directions).

    pred_points (P,3) with grad; gt_points (G,3) float numpy: the GT points for the GT->pred
    direction (may be a subset of the cloud `gt_tree` was built on, which serves pred->GT).
    Nearest neighbours are found without grad (scipy), distances are differentiable.
    """
    if pred_points.shape[0] == 0:
        return pred_points.sum() * 0.0 + 1.0
    p = pred_points.detach().cpu().numpy()
    _, i_pg = gt_tree.query(p, k=1, workers=1)
    # an unbalanced tree builds ~2x faster; it is used for one query
    _, i_gp = cKDTree(p, balanced_tree=False, compact_nodes=False).query(gt_points, k=1, workers=1)
    tree_pts = torch.as_tensor(gt_tree.data, dtype=pred_points.dtype, device=pred_points.device)
    gt = torch.as_tensor(gt_points, dtype=pred_points.dtype, device=pred_points.device)
    dev = pred_points.device
    d_pg = ((pred_points - tree_pts[torch.as_tensor(i_pg, device=dev)]) ** 2).sum(-1).mean()
    d_gp = ((gt - pred_points[torch.as_tensor(i_gp, device=dev)]) ** 2).sum(-1).mean()
    return d_pg + d_gp


def surface_loss(verts: torch.Tensor, faces: torch.Tensor, gt_vertices: np.ndarray,
                 gt_faces: np.ndarray, gt_points: np.ndarray, trim: float,
                 gt_index=None, mesh_index=None, vertex_sel: torch.Tensor | None = None
                 ) -> torch.Tensor:
    """Exact point-to-surface distance, both ways, differentiable in `verts`.

    verts (V,3) with grad, faces (F,3) long: the marched mesh; gt_vertices (G,3) /
    gt_faces (H,3) numpy: the GT; gt_points (S,3) numpy: GT surface samples. The mean over
    marched vertices of |v - c(v)| (c the closest GT point, found without grad by libigl) plus
    the mean over GT samples of |p(g) - g|, p(g) the closest point on the mesh as a fixed
    barycentric mix of its triangle's (grad-carrying) vertices. Unlike images or point-to-point
    chamfer, it sees sub-pixel, sub-sample error. Pairs farther apart than `trim` are left
    out (parts the grid cannot carry: enclosed inner parts, caps over holes). gt_index: the
    GT's pipeline.surface_metrics.TriangleIndex, so a fit builds its tree once, not per call.
    Bounded cost on large surfaces: vertex_sel (K,) long, the marched vertices the first term
    averages over (all when None); mesh_index, a TriangleIndex of an earlier state of this
    mesh (same faces, vertices moved by little): each GT sample keeps the triangle it finds
    there and its closest point on that triangle is taken at `verts`, so the mesh's tree is
    not rebuilt every call.
    """
    if faces.shape[0] == 0:
        return verts.sum() * 0.0
    dev = verts.device
    v_np = verts.detach().double().cpu().numpy()
    f_np = faces.cpu().numpy()
    index = gt_index if gt_index is not None else TriangleIndex(gt_vertices, gt_faces)
    v1 = verts if vertex_sel is None else verts.index_select(0, vertex_sel)
    d1, _, c1 = index.query(v_np if vertex_sel is None else v_np[vertex_sel.cpu().numpy()])
    keep1 = torch.from_numpy(d1 <= trim).to(dev)
    c1 = torch.as_tensor(c1, dtype=verts.dtype, device=dev)
    r1 = ((v1 - c1)[keep1] ** 2).sum(-1).add(1e-12).sqrt()
    g_all = np.asarray(gt_points, np.float64)
    if mesh_index is None:
        d2, fid2 = point_mesh_distance(gt_points, v_np, f_np)
        cp2 = None
    else:
        _, fid2, _ = mesh_index.query(g_all)
        cp2 = closest_point(v_np[f_np[fid2]], g_all)
        d2 = np.linalg.norm(cp2 - g_all, axis=1)
    keep2 = d2 <= trim
    g = g_all[keep2]
    tri = f_np[fid2[keep2]]
    cp = closest_point(v_np[tri], g) if cp2 is None else cp2[keep2]
    b = np.clip(barycentric(v_np[tri], cp), 0, 1)
    b = torch.as_tensor(b / np.maximum(b.sum(1, keepdims=True), 1e-12), dtype=verts.dtype,
                        device=dev)
    tri_t = torch.from_numpy(tri).to(dev)
    p = sum(b[:, k, None] * verts.index_select(0, tri_t[:, k]) for k in range(3))
    r2 = ((p - torch.as_tensor(g, dtype=verts.dtype, device=dev)) ** 2).sum(-1).add(1e-12).sqrt()
    zero = verts.sum() * 0.0
    return (r1.mean() if len(r1) else zero) + (r2.mean() if len(r2) else zero)


def _facing(n: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
    """Flip normals to face the camera: open GT surfaces have arbitrary orientation."""
    s = torch.where((n * dirs).sum(-1, keepdim=True) > 0, -1.0, 1.0)
    return n * s


def image_losses(pred, target, dirs: torch.Tensor, w: LossWeights) -> dict[str, torch.Tensor]:
    """Per-term image losses for B views, both layers.

    pred/target: objects with `color` (B,2,H,W,C), `normal`/`flat_normal` (B,2,H,W,3),
    `depth` (B,2,H,W,1), `mask` (B,2,H,W,1). dirs (B,H,W,3): ray directions (to orient normals).
    Returns unweighted terms (fitting/terms.py registers each; `weighted_sum` weights them).
    """
    out = {}
    m_p, m_t = pred.mask, target.mask
    out["mask"] = (m_p[:, 0] - m_t[:, 0]).abs().mean()
    # colour on both layers, over the union of masks (antialiased pred already carries coverage)
    out["image"] = (pred.color - target.color).abs().mean()
    both = (m_t > 0.5) & (m_p.detach() > 0.5)
    bothf = both.to(pred.depth.dtype)
    denom = bothf[:, 0].sum().clamp(min=1.0), bothf[:, 1].sum().clamp(min=1.0)
    dd = (pred.depth - target.depth).abs() * bothf
    out["depth"] = dd[:, 0].sum() / denom[0] + dd[:, 1].sum() / denom[1]
    d = dirs[:, None].expand_as(pred.normal)
    terms = []
    for key in ("normal", "flat_normal"):
        np_, nt = _facing(getattr(pred, key), d), _facing(getattr(target, key), d)
        terms.append(((np_ - nt).abs() * bothf))
    nl = terms[0] + terms[1]
    out["normal_l1"] = nl[:, 0].sum() / denom[0]
    out["normal_l2"] = nl[:, 1].sum() / denom[1]
    return out


def weighted_sum(terms: dict[str, torch.Tensor], weights: dict[str, float]) -> torch.Tensor:
    total = None
    for k, v in terms.items():
        t = v * weights.get(k, 0.0)
        total = t if total is None else total + t
    return total
