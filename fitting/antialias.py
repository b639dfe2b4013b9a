"""Edge antialiasing with analytic gradients at silhouettes and occlusion edges
(after nvdiffrast's `antialias`, Laine et al. 2020), for two depth layers.

A ray-cast image is piecewise constant in which triangle each pixel sees, so it has no
gradient w.r.t. where an edge lies. For each pair of horizontally or vertically adjacent
pixels that see different triangles, this pass finds the mesh edge that separates the two
pixel centres and lies on a visible fold of the surface (a silhouette: the triangles on
both sides of the edge project to the same side of it, or it is a boundary edge). With
alpha the crossing position of that edge on the segment from the pixel S on the edge's
triangle side to the other pixel O (0 at S, 1 at O), the pair is blended as
    alpha > 1/2:  O += (alpha - 1/2) (img_S - img_O)     (S's surface covers part of O)
    alpha < 1/2:  S += (1/2 - alpha) (img_O - img_S)     (S's surface leaves part of S)
so the image, and the mask's sum in particular, moves with the edge at the rate of the
area it sweeps. Horizontal pairs take only mostly-vertical edges and vertical pairs only
mostly-horizontal ones, so each edge is counted once.

Which edge, per layer L (0 = first hit, 1 = second hit):
- The candidate triangles are those seen at either pixel P of the pair in layers 0..L; a
  candidate T seen at P counts if its depth at P is less than the layer-L depth at the
  other pixel O (inserting T into O's ray changes O's layer-L hit only then). For layer 0
  this is the usual rule (the nearer pixel's triangle); for layer 1 it is the same rule on
  the layer-1 ids, plus layer-0 triangles, so that a layer-0 edge in front can explain a
  jump in layer 1 (e.g. an open sheet's border over a surface).
- From T the search walks across the mesh along the segment P -> O (leaving each
  triangle through the edge the segment exits by) until it reaches a fold or boundary
  edge, or O's centre inside the current triangle (no edge: the surface continues).
  nvdiffrast only tests T's own edges; near a smooth limb the pixel centre usually lands
  a few thin triangles away from the fold, and that test then misses most of the
  silhouette (a 3k-face torus at 64 px kept 6% of the mask gradient). Among candidates that find an
  edge the nearest one (smallest depth) wins.
Approximations (as in nvdiffrast): one edge per pixel pair; the blend assumes the image
beyond the edge continues S's content; a fold hidden behind other geometry between the
two pixels is not tested for visibility. The search itself is not differentiated (it
picks the edge); alpha and the blend are, in torch.
"""
from __future__ import annotations

from typing import NamedTuple

import drjit as dr
import mitsuba as mi
import torch


class Adjacency(NamedTuple):
    """Per face edge k = (f[k], f[(k+1)%3]): the face on the other side (`face`) and that
    face's vertex opposite the edge (`opposite`); both (F, 3) long, -1 for a boundary edge
    or a non-manifold one (3+ faces: treated as boundary, i.e. always a silhouette)."""

    face: torch.Tensor
    opposite: torch.Tensor


def edge_adjacency(faces: torch.Tensor, vertices: torch.Tensor | None = None) -> Adjacency:
    """Edge adjacency of a triangle mesh, faces (F, 3) long.

    With `vertices` (V, 3), vertices at exactly the same position are welded first, so
    UV-seam duplicates in imported meshes do not look like boundaries. One sort of the 3F
    half-edges, no Python loop.
    """
    faces = faces.long()
    F = faces.shape[0]
    if F == 0:
        e = faces.new_empty((0, 3))
        return Adjacency(e, e)
    ids = faces
    if vertices is not None:
        _, canon = torch.unique(vertices.detach(), dim=0, return_inverse=True)
        ids = canon[faces]
    nv = int(ids.max()) + 1
    a = ids
    b = ids.roll(-1, dims=1)
    key = (torch.minimum(a, b) * nv + torch.maximum(a, b)).reshape(-1)     # (3F,)
    opp_own = faces.roll(-2, dims=1).reshape(-1)                            # f[(k+2)%3]
    sk, order = torch.sort(key, stable=True)
    n = sk.shape[0]
    same_next = torch.zeros(n, dtype=torch.bool, device=faces.device)
    same_next[:-1] = sk[1:] == sk[:-1]
    same_prev = torch.zeros_like(same_next)
    same_prev[1:] = same_next[:-1]
    next_pair = torch.zeros_like(same_next)
    next_pair[:-1] = same_next[1:]
    # a group of exactly two half-edges starts where the key repeats once, not more
    i0 = torch.nonzero(same_next & ~same_prev & ~next_pair).squeeze(1)
    h0, h1 = order[i0], order[i0 + 1]                    # partner half-edges
    face = torch.full((n,), -1, dtype=torch.long, device=faces.device)
    opp = torch.full((n,), -1, dtype=torch.long, device=faces.device)
    face[h0], face[h1] = h1 // 3, h0 // 3
    opp[h0], opp[h1] = opp_own[h1], opp_own[h0]
    return Adjacency(face.reshape(F, 3), opp.reshape(F, 3))


def _edge_fn(q0: torch.Tensor, q1: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """2D signed edge function (q1 - q0) x (p - q0); (..., 2) inputs -> (...)."""
    e = q1 - q0
    return e[..., 0] * (p[..., 1] - q0[..., 1]) - e[..., 1] * (p[..., 0] - q0[..., 0])


def antialias(images: torch.Tensor, prim: torch.Tensor, depth: torch.Tensor,
              pix: torch.Tensor, faces: torch.Tensor, adjacency: Adjacency,
              max_walk: int = 64) -> torch.Tensor:
    """Blend pixel pairs across silhouette / occlusion edges (see module doc).

    Layer-major layout (L layers <= 2, N images):
    images (L, N, H, W, C) float, the shaded layers, with grad;
    prim (L, N, H, W) long, triangle per pixel and layer, -1 = none;
    depth (L, N, H, W) float, distance per pixel and layer (inf where prim < 0), no grad;
    pix (N, V, 2) float, vertex positions projected into each image in pixel units
      (x right, y down, pixel (i, j) centred at (i + .5, j + .5)), with grad;
    faces (F, 3) long; adjacency from `edge_adjacency(faces)`;
    max_walk: how many triangles the search for the silhouette may cross per pair (near
      a smooth limb many thin triangles lie within one pixel: 8 lost most of the
      silhouette gradient of a 44k-face torus at 64 px, 64 lost none at 176k faces).
    Returns (L, N, H, W, C): images plus the blend terms.
    """
    L, N, H, W, C = images.shape
    V = pix.shape[1]
    NHW = N * H * W
    faces = faces.long()
    prim_f = prim.reshape(L, NHW)
    depth_f = depth.detach().reshape(L, NHW)
    pix_f = pix.reshape(N * V, 2)
    A, B, lay, hor = _discontinuities(prim, L, N, H, W)
    if A.shape[0] == 0:
        return images
    S, O, lay, T, k = _find_edges(A, B, lay, hor, prim_f, depth_f, pix_f.detach(), faces,
                                  adjacency, V, H, W, max_walk)
    if S.shape[0] == 0:
        return images
    # differentiable crossing position of the chosen edge on the segment S -> O
    base = (S // (H * W)) * V
    vk = faces[T, k]
    vk1 = faces[T, (k + 1) % 3]
    q0, q1 = pix_f.index_select(0, base + vk), pix_f.index_select(0, base + vk1)
    fS = _edge_fn(q0, q1, _centre(S, H, W, pix_f.dtype))
    fO = _edge_fn(q0, q1, _centre(O, H, W, pix_f.dtype))
    w = (fS / (fS - fO) - 0.5)[:, None]               # the edge crosses: fS * fO < 0
    img = images.reshape(L * NHW, C)
    iS, iO = S + lay * NHW, O + lay * NHW
    # one gather (each gather's backward zero-fills an image-sized gradient)
    vS, vO = img.index_select(0, torch.cat([iS, iO])).split(iS.shape[0])
    idx = torch.cat([iO, iS])
    val = torch.cat([w.clamp(min=0) * (vS - vO), (-w).clamp(min=0) * (vO - vS)])
    return img.index_add(0, idx, val.to(img.dtype)).reshape(L, N, H, W, C)


def _discontinuities(prim, L, N, H, W):
    """Adjacent pixel pairs whose triangle differs in some layer; prim (L, N, H, W).

    Returns flat pixel indices A, B over (N, H, W) (B right of or below A), the layer,
    and whether the pair is horizontal; all (M,)."""
    HW = H * W
    As, Bs, Ls, Hs = [], [], [], []
    for horizontal in (True, False):
        if horizontal:
            diff = prim[..., :, :-1] != prim[..., :, 1:]                 # (L, N, H, W-1)
        else:
            diff = prim[..., :-1, :] != prim[..., 1:, :]                 # (L, N, H-1, W)
        nz = torch.nonzero(diff)
        a = nz[:, 1] * HW + nz[:, 2] * W + nz[:, 3]
        As.append(a)
        Bs.append(a + (1 if horizontal else W))
        Ls.append(nz[:, 0])
        Hs.append(torch.full_like(a, horizontal, dtype=torch.bool))
    return torch.cat(As), torch.cat(Bs), torch.cat(Ls), torch.cat(Hs)


def _centre(flat: torch.Tensor, H: int, W: int, dtype) -> torch.Tensor:
    """Flat pixel index (over N x H x W) -> (M, 2) pixel-centre coordinates."""
    r = flat % (H * W)
    return torch.stack([(r % W).to(dtype) + 0.5, (r // W).to(dtype) + 0.5], -1)


@torch.no_grad()
def _find_edges(A, B, lay, hor, prim_f, depth_f, pix, faces, adj, V, H, W, max_walk):
    """For adjacent pixels A, B (flat indices) whose layer-`lay` triangles differ, find the
    silhouette edge between their centres.

    Start from each candidate triangle T (seen at P in a layer <= lay, nearer than the
    layer-`lay` hit at the other pixel O) and walk across the mesh along the segment
    P -> O: leave the current triangle through the edge the segment exits by; stop at a
    silhouette edge (boundary, or the next face folds back), or when O's centre lies inside
    the current triangle (no edge: the surface continues). Among the candidates that find
    an edge, the nearest wins. Returns (S, O, layer, T, k) per pair that has an edge: pixel
    on the edge's side, other pixel, layer, the triangle owning the edge and its local
    edge index.
    """
    HW = H * W
    dev = A.device
    L = prim_f.shape[0]
    # candidates: (pixel, layer) for both pixels of each pair and every layer <= its own
    Mn = A.shape[0]
    m_all = torch.arange(Mn, device=dev).repeat(2 * L)
    P = torch.cat([A, B]).repeat(L)
    O = torch.cat([B, A]).repeat(L)
    lc = torch.arange(L, device=dev).repeat_interleave(2 * Mn)
    NHW = prim_f.shape[1]
    pf, df = prim_f.reshape(-1), depth_f.reshape(-1)
    T = pf.index_select(0, lc * NHW + P)
    D = df.index_select(0, lc * NHW + P)
    lay_c = lay.repeat(2 * L)
    ok = (lc <= lay_c) & (T >= 0) & (D < df.index_select(0, lay_c * NHW + O))
    ok = torch.nonzero(ok).squeeze(1)
    P, O, T, D, M = P[ok], O[ok], T[ok], D[ok], m_all[ok]
    n = P.shape[0]
    cP = _centre(P, H, W, torch.float32)
    seg = _centre(O, H, W, torch.float32) - cP
    found_T, found_k = walk_to_silhouette((P // HW) * V, cP, seg, T, hor[M], pix, faces, adj,
                                          max_walk)
    got = torch.nonzero(found_k >= 0).squeeze(1)
    if got.shape[0] == 0:
        e = A.new_empty((0,))
        return e, e, e, e, e
    # per pair, the nearest candidate that found an edge (ties: the first)
    Mg, Dg = M[got], D[got]
    best = torch.full((A.shape[0],), float("inf"), dtype=D.dtype, device=dev)
    best = best.scatter_reduce(0, Mg, Dg, reduce="amin")
    win = got[Dg == best[Mg]]
    first = torch.full((A.shape[0],), n, dtype=torch.long, device=dev)
    first = first.scatter_reduce(0, M[win], win, reduce="amin")
    sel = first[first < n]
    return P[sel], O[sel], lay[M[sel]], found_T[sel], found_k[sel]


def _jit_module():
    """Dr.Jit array namespace matching the active Mitsuba variant (llvm unless cuda)."""
    return dr.cuda if (mi.variant() or "").startswith("cuda") else dr.llvm


def _edge(ax, ay, bx, by, cx, cy):
    """Twice the signed area of triangle (a, b, c): > 0 when c lies left of a -> b."""
    return (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)


def _far_crossing(m, q, px, py, sx, sy):
    """(alpha, k) of the far crossing: the largest alpha at which the segment p + alpha s
    crosses an edge k of the triangle with projected corners q ((x, y) Dr.Jit pairs, edge k
    from q[k] to q[k+1]); alpha -inf where it meets none."""
    best = m.Float(-float("inf"))
    kk = m.Int32(0)
    for e in range(3):
        (ax, ay), (bx, by) = q[e], q[(e + 1) % 3]
        fS = _edge(ax, ay, bx, by, px, py)
        fO = _edge(ax, ay, bx, by, px + sx, py + sy)
        g0 = _edge(px, py, px + sx, py + sy, ax, ay)
        g1 = _edge(px, py, px + sx, py + sy, bx, by)
        meet = (g0 * g1 < 0) & (fS != fO)
        al = dr.select(meet, fS / dr.select(meet, fS - fO, 1.0), -float("inf"))
        better = al > best
        best = dr.select(better, al, best)
        kk = dr.select(better, e, kk)
    return best, kk


def walk_to_silhouette(base: torch.Tensor, start: torch.Tensor, seg: torch.Tensor,
                       tri: torch.Tensor, horizontal: torch.Tensor, pix: torch.Tensor,
                       faces: torch.Tensor, adj: Adjacency, max_walk: int = 64):
    """The silhouette edge each segment meets, walking across the mesh (no grad).

    Per query (M,): base (vertex offset of its image in `pix`, i.e. n * V), start (M, 2)
    pixel-centre start point (inside triangle `tri` in projection), seg (M, 2) the step to
    the other pixel centre, tri (M,) starting triangle, horizontal (M,) bool pair axis;
    pix (N * V, 2) projected vertices; faces (F, 3); adj: edge adjacency.
    Leaves the current triangle through the far crossing of the segment's line; stops at a
    boundary edge or a fold (the next face's far vertex on the same side of the edge),
    with the axis rule applied (horizontal pairs: mostly-vertical edges); gives up when
    the segment ends inside the current triangle or after `max_walk` triangles.
    Returns (triangle (M,) long, local edge k (M,) long, -1 where none).

    A data-dependent walk of a few steps per query: run as one compiled Dr.Jit loop (the
    torch equivalent costs ~40 small ops per step and dominated the render time).
    """
    m = _jit_module()
    dev = base.device
    M = base.shape[0]
    if M == 0:
        e = torch.empty(0, dtype=torch.long, device=dev)
        return e, e.clone()
    jdev = "cuda" if m.__name__.endswith("cuda") else "cpu"

    def f32(x):
        return m.Float(x.detach().to(jdev, torch.float32).reshape(-1).contiguous())

    def i32(x):
        return m.Int32(x.to(jdev, torch.int32).reshape(-1).contiguous())

    P = f32(pix)
    Fa, Nb, Op = i32(faces), i32(adj.face), i32(adj.opposite)
    b = i32(base) * 2
    px, py = f32(start[:, 0]), f32(start[:, 1])
    sx, sy = f32(seg[:, 0]), f32(seg[:, 1])
    hor = m.Bool(horizontal.to(jdev).contiguous())

    def corner(vid):
        i = b + vid * 2
        return dr.gather(m.Float, P, i), dr.gather(m.Float, P, i + 1)

    def cond(cur, prev, step, k_out, t_out, active):
        return active

    def body(cur, prev, step, k_out, t_out, active):
        v = [dr.gather(m.Int32, Fa, cur * 3 + e) for e in range(3)]
        q = [corner(x) for x in v]
        best, kk = _far_crossing(m, q, px, py, sx, sy)
        moving = (best > prev) & (best > 0) & (best < 1)
        nb = dr.gather(m.Int32, Nb, cur * 3 + kk)
        ov = dr.gather(m.Int32, Op, cur * 3 + kk)
        k1 = dr.select(kk == 2, 0, kk + 1)
        k2 = dr.select(kk == 0, 2, kk - 1)
        ax, ay = corner(dr.gather(m.Int32, Fa, cur * 3 + kk))
        bx, by = corner(dr.gather(m.Int32, Fa, cur * 3 + k1))
        rx, ry = corner(dr.gather(m.Int32, Fa, cur * 3 + k2))
        ox, oy = corner(dr.maximum(ov, 0))
        fold = _edge(ax, ay, bx, by, rx, ry) * _edge(ax, ay, bx, by, ox, oy) >= 0
        sil = moving & ((nb < 0) | fold)
        ex, ey = dr.abs(bx - ax), dr.abs(by - ay)
        orient = dr.select(hor, ey >= ex, ex > ey)
        hit = sil & orient
        k_out = dr.select(hit, kk, k_out)
        t_out = dr.select(hit, cur, t_out)
        go = moving & ~sil
        step = step + 1
        return (dr.select(go, nb, cur), dr.select(go, best, prev), step, k_out, t_out,
                go & (step < max_walk))

    state = (i32(tri), dr.full(m.Float, -float("inf"), M), dr.zeros(m.Int32, M),
             dr.full(m.Int32, -1, M), dr.full(m.Int32, -1, M), dr.full(m.Bool, True, M))
    out = dr.while_loop(state, cond, body, labels=("cur", "prev", "step", "k", "t", "active"),
                        mode="symbolic")
    # int32 -> int64 copies into torch-owned memory
    return out[4].torch().to(dev, torch.long), out[3].torch().to(dev, torch.long)
