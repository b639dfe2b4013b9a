"""Two-layer differentiable renderer: Mitsuba 3 casts the rays, PyTorch shades.

Replaces nvdiffrast in a DMTet-style fit whose mesh changes its vertex and face counts every
iteration. Per camera and layer (0: first hit, 1: next hit behind it along the same ray) it
produces colour (interpolated per-vertex features), smooth normal (interpolated
area-weighted vertex normals, normalised), flat normal (face normal), metric depth (distance
from the eye), mask and the triangle id; then an edge antialias pass (tetrapipe.fitting.antialias)
gives silhouette and occlusion-edge gradients w.r.t. vertex positions.

Backends (same outputs; tested against each other):
- 'torch' (default): a `RayCaster` returns triangle ids without AD; barycentrics and depth
  are recomputed differentiably in torch (Moller-Trumbore on the hit triangle).
- 'drjit': Mitsuba's `ray_intersect` under Dr.Jit AD (attributes via `eval_attribute`),
  bridged to torch by a small autograd Function, and the same torch antialias pass.
Normals are not flipped towards the camera: with an outward-oriented mesh, layer 0 sees
normals facing the eye and layer 1 (back faces) normals facing away.
"""
from __future__ import annotations

import atexit
import math
import time
import weakref
from collections import OrderedDict
from dataclasses import dataclass, fields
from typing import Callable, Sequence

import drjit as dr
import mitsuba as mi
import numpy as np
import torch

from tetrapipe.fitting.antialias import antialias, edge_adjacency
from tetrapipe.fitting.camera import Camera, rays
from tetrapipe.fitting.config import BACKENDS, RenderConfig  # noqa: F401  (the component's config lives with the others)
from tetrapipe.fitting.raycast import (
    LAYER2_EPS,
    Hits,
    RayCaster,
    check_mesh,
    init_mitsuba,
    mi_device,
    resolve_variant,
)


def setup_mitsuba(config: RenderConfig = RenderConfig()) -> str:
    """Set the Mitsuba variant once per process and the thread pools; returns the variant."""
    return init_mitsuba(config.variant, config.threads, config.set_torch_threads)


@dataclass
class RenderOutput:
    """All (B, 2, H, W, k) float: B cameras, 2 layers. color (k = C), normal (3, smooth),
    flat_normal (3), depth (1, metric), mask (1); prim_ids (B, 2, H, W) int64, -1 = miss
    (at spp > 1: the id at the sub-sample nearest the pixel centre)."""

    color: torch.Tensor
    normal: torch.Tensor
    flat_normal: torch.Tensor
    depth: torch.Tensor
    mask: torch.Tensor
    prim_ids: torch.Tensor

    def _map(self, fn) -> "RenderOutput":
        return RenderOutput(*(fn(getattr(self, f.name)) for f in fields(self)))

    def detach(self) -> "RenderOutput":
        return self._map(lambda t: t.detach())

    def to(self, device) -> "RenderOutput":
        return self._map(lambda t: t.to(device))

    def index(self, idx) -> "RenderOutput":
        """The views `idx` (int tensor / list / slice) along the camera axis."""
        return self._map(lambda t: t[idx])

    @classmethod
    def empty_like(cls, other: "RenderOutput") -> "RenderOutput":
        """Nothing hit: zeros, ids -1, shaped like `other` (e.g. an empty mesh)."""
        return cls(*(torch.full_like(getattr(other, f.name), -1) if f.name == "prim_ids"
                     else torch.zeros_like(getattr(other, f.name)) for f in fields(other)))


# ----------------------------------------------------------------------------- geometry
def face_normals(verts: torch.Tensor, faces: torch.Tensor, normalize: bool = True) -> torch.Tensor:
    """(V, 3), (F, 3) -> (F, 3): cross(p1 - p0, p2 - p0), unit length if `normalize`
    (twice the area otherwise)."""
    p0, p1, p2 = (verts.index_select(0, faces[:, k]) for k in range(3))
    n = torch.cross(p1 - p0, p2 - p0, dim=-1)
    return torch.nn.functional.normalize(n, dim=-1, eps=1e-12) if normalize else n


def vertex_normals(verts: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """(V, 3), (F, 3) -> (V, 3) unit area-weighted vertex normals (differentiable)."""
    fn = face_normals(verts, faces, normalize=False)
    vn = torch.zeros_like(verts)
    for k in range(3):
        vn = vn.index_add(0, faces[:, k], fn)
    return torch.nn.functional.normalize(vn, dim=-1, eps=1e-12)


def intersect_triangles(o: torch.Tensor, d: torch.Tensor, p0: torch.Tensor, p1: torch.Tensor,
                        p2: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Moller-Trumbore on given (ray, triangle) pairs, differentiable in all inputs.

    o, d, p0, p1, p2 (M, 3) -> (t (M,), bary (M, 3)) with o + t d = sum_k bary_k p_k on the
    triangle's plane (d need not be unit; then t is in units of |d|).
    """
    e1, e2 = p1 - p0, p2 - p0
    pv = torch.cross(d, e2, dim=-1)
    det = (e1 * pv).sum(-1)
    # rays that hit a triangle are never parallel to it; guard the division anyway
    det = torch.where(det.abs() > 1e-30, det, torch.full_like(det, 1e-30))
    inv = 1.0 / det
    tv = o - p0
    u = (tv * pv).sum(-1) * inv
    qv = torch.cross(tv, e1, dim=-1)
    v = (d * qv).sum(-1) * inv
    t = (e2 * qv).sum(-1) * inv
    return t, torch.stack([1.0 - u - v, u, v], -1)


def _split(packed: torch.Tensor, C: int):
    """Channels of a packed image: color (C) | normal 3 | flat normal 3 | depth | mask.
    One split (its backward is one concatenation; five slices would each zero-fill a
    gradient of the packed image's full size)."""
    return torch.split(packed, [C, 3, 3, 1, 1], dim=-1)


def shade_hits(verts: torch.Tensor, faces: torch.Tensor, prim: torch.Tensor,
               origins: torch.Tensor, dirs: torch.Tensor, feats: torch.Tensor | None = None,
               color_fn: Callable | None = None, vnormals: torch.Tensor | None = None,
               fnormals: torch.Tensor | None = None) -> torch.Tensor:
    """Differentiable shading of ray hits.

    verts (V, 3), faces (F, 3) long, prim (L, P) long triangle ids (-1 miss), origins /
    dirs (P, 3) unit dirs; colours from feats (V, C) (interpolated) or from
    color_fn(face_ids (M,), bary (M, 3)) -> (M, C). Returns (L, P, C + 8) packed as
    color | normal | flat normal | depth | mask, zero where prim < 0.
    """
    L, P = prim.shape
    origins = origins.to(verts.dtype)
    dirs = dirs.to(verts.dtype)
    if vnormals is None:
        vnormals = vertex_normals(verts, faces)
    if fnormals is None:
        fnormals = face_normals(verts, faces)
    # all hits of all layers at once; index_select rather than advanced indexing (its
    # backward, index_add, is ~2x faster)
    sel = torch.nonzero(prim.reshape(-1) >= 0).squeeze(1)          # flat (layer, ray)
    T = prim.reshape(-1).index_select(0, sel)
    ray = sel % P
    tri = faces.index_select(0, T)
    p = [verts.index_select(0, tri[:, k]) for k in range(3)]
    t, bary = intersect_triangles(origins.index_select(0, ray), dirs.index_select(0, ray), *p)
    if feats is not None:
        col = sum(bary[:, k, None] * feats.index_select(0, tri[:, k]) for k in range(3))
    elif sel.shape[0] == 0:                     # no hits: don't ask color_fn about nothing
        col = verts.new_zeros((0, 3))
    else:
        col = torch.as_tensor(color_fn(T, bary.detach()), dtype=verts.dtype,
                              device=verts.device)
        col = col.reshape(T.shape[0], -1)
    n = sum(bary[:, k, None] * vnormals.index_select(0, tri[:, k]) for k in range(3))
    n = torch.nn.functional.normalize(n, dim=-1, eps=1e-12)
    vals = torch.cat([col.to(verts.dtype), n, fnormals.index_select(0, T), t[:, None],
                      torch.ones_like(t)[:, None]], -1)
    full = vals.new_zeros((L * P, vals.shape[1])).index_copy(0, sel, vals)
    return full.reshape(L, P, -1)


# ----------------------------------------------------------------------------- drjit backend
class _Held:
    """Dr.Jit arrays (with their AD graph) that a torch graph node keeps for backward."""

    __slots__ = ("xs", "flt", "__weakref__")

    def __init__(self, xs, flt):
        self.xs, self.flt = xs, flt


_HELD: "weakref.WeakSet[_Held]" = weakref.WeakSet()
_SHADERS: "weakref.WeakSet[_DrJitShader]" = weakref.WeakSet()
_EXIT_HOOK = []


def _release_drjit() -> None:
    """At exit, before Dr.Jit shuts down: drop every Dr.Jit array still referenced from a
    live torch graph or a drjit-backend scene (freeing them after Dr.Jit's own shutdown
    crashes the interpreter)."""
    for h in list(_HELD):
        h.xs = h.flt = None
    for sh in list(_SHADERS):
        sh.scene = sh.params = None
        sh.chunks = -1


def _register_exit_hook() -> None:
    # registered after drjit was imported, so it runs before drjit's own exit handlers
    if not _EXIT_HOOK:
        atexit.register(_release_drjit)
        _EXIT_HOOK.append(True)


class _DrJitBridge(torch.autograd.Function):
    """torch <-> Dr.Jit AD for `_DrJitShader` (instead of dr.wrap, whose backward clears
    the Dr.Jit graph and then returns the first gradient again on a second backward pass,
    e.g. with retain_graph=True). Keeps the graph's edges until torch frees the node;
    clears the gradients it wrote, so every backward pass starts from zero."""

    @staticmethod
    def forward(ctx, run, *inputs):
        xs = []
        needs = ctx.needs_input_grad[1:]
        for t, need in zip(inputs, needs):
            # a copy: Dr.Jit would alias torch's memory, which an optimiser step may change
            # in place before this graph's backward pass
            x = mi.TensorXf(t.detach().clone())
            if need:
                dr.enable_grad(x)
            xs.append(x)
        outs = run(*xs)
        flt = [o for o in outs if isinstance(o, mi.TensorXf)]
        dr.eval(*outs)
        ctx.held = _Held(xs, flt) if any(needs) else _Held(None, None)
        _HELD.add(ctx.held)
        # copies: torch owns its outputs (Dr.Jit-owned memory alive at exit can abort)
        res = tuple(o.torch().clone() for o in outs)
        ctx.mark_non_differentiable(*[r for r in res if not r.is_floating_point()])
        return res

    @staticmethod
    def backward(ctx, *grads):
        xs, flt = ctx.held.xs, ctx.held.flt
        if xs is None:
            raise RuntimeError("drjit backend: graph released (interpreter shutting down)")
        dr.clear_grad(xs)
        for o, g in zip(flt, grads):           # float outputs come first
            dr.set_grad(o, mi.TensorXf(g.contiguous()) if g is not None else 0.0)
        dr.enqueue(dr.ADMode.Backward, *flt)
        dr.traverse(dr.ADMode.Backward,
                    flags=dr.ADFlag.ClearInterior | dr.ADFlag.ClearInput)
        out = [dr.grad(x).torch().clone() if need else None
               for x, need in zip(xs, ctx.needs_input_grad[1:])]
        dr.clear_grad(xs)
        return (None, *out)


class _DrJitShader:
    """Backend 'drjit': one Mitsuba scene whose mesh carries the features (3-channel
    attributes `vertex_f0`, ...) and torch vertex normals (`vertex_nrm`); shading under
    Dr.Jit AD (ray_intersect, eval_attribute), bridged to torch by `_DrJitBridge`."""

    def __init__(self):
        self.scene = self.params = None
        self.chunks = -1
        _SHADERS.add(self)
        _register_exit_hook()

    def _build(self, chunks: int):
        mesh = mi.Mesh("mesh", vertex_count=3, face_count=1, has_vertex_normals=False,
                       has_vertex_texcoords=False)
        for c in range(chunks):
            mesh.add_attribute(f"vertex_f{c}", 3, np.zeros(9, np.float32))
        mesh.add_attribute("vertex_nrm", 3, np.zeros(9, np.float32))
        self.scene = mi.load_dict({"type": "scene", "mesh": mesh})
        self.params = mi.traverse(self.scene)
        self.chunks = chunks

    def _run(self, faces, o, d):
        """The Dr.Jit computation: (v, vn, *feature chunks) -> (img1, img2, pid1, pid2)."""
        sh = self

        def run(v, vn, *fch):
            p = sh.params
            # every attribute is sent, whatever changed (a count change needs them all)
            p["mesh.vertex_positions"] = dr.ravel(v.array)
            p["mesh.faces"] = faces
            p["mesh.vertex_nrm"] = dr.ravel(vn.array)
            for c, a in enumerate(fch):
                p[f"mesh.vertex_f{c}"] = dr.ravel(a.array)
            p.update()
            ray = mi.Ray3f(o, d)
            si = sh.scene.ray_intersect(ray, ray_flags=mi.RayFlags.All, coherent=True)
            v1 = si.is_valid()
            chans1 = sh._channels(si, v1, dr.select(v1, si.t, 0.0))
            # second layer: restart just past the first hit along the same direction
            t1 = dr.detach(si.t)
            p1 = ray(t1)
            off = LAYER2_EPS * (1.0 + dr.max(dr.abs(p1)))
            ray2 = mi.Ray3f(dr.detach(p1 + ray.d * off), ray.d)
            si2 = sh.scene.ray_intersect(ray2, ray_flags=mi.RayFlags.All, coherent=True,
                                         active=v1)
            v2 = v1 & si2.is_valid()
            chans2 = sh._channels(si2, v2, dr.select(v2, t1 + off + si2.t, 0.0))
            n, K = dr.width(v1), len(chans1)
            img1 = mi.TensorXf(dr.ravel(mi.ArrayXf(chans1)), shape=(n, K))
            img2 = mi.TensorXf(dr.ravel(mi.ArrayXf(chans2)), shape=(n, K))
            pid1 = mi.TensorXi(dr.select(v1, mi.Int32(si.prim_index), -1))
            pid2 = mi.TensorXi(dr.select(v2, mi.Int32(si2.prim_index), -1))
            return img1, img2, pid1, pid2
        return run

    def _channels(self, si, valid, depth):
        z = mi.Float(0.0)
        out = []
        for c in range(self.chunks):
            a = si.shape.eval_attribute_3(f"vertex_f{c}", si, valid)
            out += [a.x, a.y, a.z]
        n = dr.normalize(si.shape.eval_attribute_3("vertex_nrm", si, valid))
        g = si.n
        out += [n.x, n.y, n.z, g.x, g.y, g.z]
        out = [dr.select(valid, x, z) for x in out]
        return out + [depth, dr.select(valid, mi.Float(1.0), z)]

    def __call__(self, verts, faces, feats, origins, dirs):
        """-> packed (2, P, C + 8) (same layout as shade_hits), prim (2, P) long."""
        C = feats.shape[1]
        chunks = (C + 2) // 3
        if chunks != self.chunks:
            self._build(chunks)
        dev = mi_device()
        pad = chunks * 3 - C
        fp = torch.nn.functional.pad(feats, (0, pad)) if pad else feats
        fch = [fp[:, 3 * c:3 * c + 3].to(dev, torch.float32) for c in range(chunks)]
        vn = vertex_normals(verts, faces)
        f_mi = mi.UInt32(faces.to(dev, torch.int32).reshape(-1).contiguous())
        o = mi.Point3f(origins.to(dev, torch.float32).T.contiguous())
        d = mi.Vector3f(dirs.to(dev, torch.float32).T.contiguous())
        img1, img2, pid1, pid2 = _DrJitBridge.apply(
            self._run(f_mi, o, d), verts.to(dev, torch.float32), vn.to(dev, torch.float32),
            *fch)
        prim = torch.stack([pid1, pid2]).to(verts.device, torch.long)
        img = torch.stack([img1, img2]).to(verts.device)
        if pad:
            img = torch.cat([img[..., :C], img[..., 3 * chunks:]], -1)
        return img, prim


def _same(a: torch.Tensor | None, b: torch.Tensor | None) -> bool:
    """Both None, or equal shape, device and values."""
    if a is None or b is None:
        return a is None and b is None
    return a.shape == b.shape and a.device == b.device and bool(torch.equal(a, b.detach()))


# ----------------------------------------------------------------------------- renderer
class Renderer:
    """`render(verts, faces, feats, cameras)` for the fit (differentiable) and
    `render_target(...)` for ground-truth views; both return `RenderOutput`.

    Keeps one Mitsuba scene per role (fit mesh, target mesh), updated in place, and the
    rays of recently used cameras."""

    def __init__(self, config: RenderConfig = RenderConfig()):
        self.config = config
        self.variant = setup_mitsuba(config)
        self.caster = RayCaster()
        self._target_caster = None
        self._drjit = None
        self._rays: OrderedDict = OrderedDict()

    # -- cameras
    @property
    def _k(self) -> int:
        return math.isqrt(self.config.spp)

    def _render_camera(self, cam: Camera) -> Camera:
        return cam.with_resolution(self.config.resolution * self._k)

    def camera_rays(self, cameras: Sequence[Camera], device) -> tuple[torch.Tensor, torch.Tensor]:
        """Concatenated rays of `cameras` at the render resolution: (B * P, 3) each."""
        os_, ds = [], []
        for cam in cameras:
            rc = self._render_camera(cam)
            key = (rc.key(), str(device))
            hit = self._rays.get(key)
            if hit is None:
                o, d = rays(rc)
                hit = (o.to(device), d.to(device))
                self._rays[key] = hit
                if len(self._rays) > self.config.ray_cache:
                    self._rays.popitem(last=False)
            else:
                self._rays.move_to_end(key)
            os_.append(hit[0])
            ds.append(hit[1])
        if len(os_) == 1:
            return os_[0], ds[0]
        return torch.cat(os_), torch.cat(ds)

    def _project(self, verts: torch.Tensor, cameras: Sequence[Camera]) -> torch.Tensor:
        return torch.stack([self._render_camera(c).project(verts)[0] for c in cameras])

    # -- rendering
    def render(self, verts: torch.Tensor, faces: torch.Tensor, feats: torch.Tensor,
               cameras: Sequence[Camera], timings: dict | None = None,
               rebuild: bool = True) -> RenderOutput:
        """verts (V, 3) float, faces (F, 3) long, feats (V, C) float (grad flows to verts
        and feats) -> RenderOutput of (B, 2, H, W, k), B = len(cameras), H = W =
        config.resolution (a camera's own `resolution` is not used here).

        timings: if given, seconds are added to its 'raycast' (scene update + ray cast;
        the whole Dr.Jit pass for backend 'drjit'), 'shading' and 'antialias' entries.
        rebuild=False (torch backend): cast against the mesh of the last render, whose BVH
        is kept, when it had the same face count; the hits' ids then come from that mesh and
        depth, normals and colour from `verts` (the caller knows the two differ by little:
        ShapeFitter's stage 2, whose topology is fixed)."""
        t0 = time.perf_counter()
        faces = faces.long()
        if feats.ndim != 2 or feats.shape[0] != verts.shape[0]:
            raise ValueError(f"feats must be (V, C) with V = {verts.shape[0]}, "
                             f"got {tuple(feats.shape)}")
        check_mesh(verts.detach(), faces)
        o, d = self.camera_rays(cameras, verts.device)
        if self.config.backend == "torch" or faces.shape[0] == 0:
            if rebuild or self.caster.num_faces != faces.shape[0]:
                self.caster.update(verts.detach(), faces, check=False)
            hits = self.caster.cast(o, d)
            prim = hits.prim.T.contiguous()
            t1 = time.perf_counter()
            packed = shade_hits(verts, faces, prim, o, d, feats=feats)
        else:
            if self._drjit is None:
                self._drjit = _DrJitShader()
            packed, prim = self._drjit(verts, faces, feats, o, d)
            t1 = time.perf_counter()
        t2 = time.perf_counter()
        out = self._finish(packed, prim, verts, faces, cameras, feats.shape[1], weld=False)
        if timings is not None:
            for k, dt in (("raycast", t1 - t0), ("shading", t2 - t1),
                          ("antialias", time.perf_counter() - t2)):
                timings[k] = timings.get(k, 0.0) + dt
        return out

    @torch.no_grad()
    def render_target(self, mesh_vertices, mesh_faces, color_fn: Callable,
                      cameras: Sequence[Camera], name: str | None = None) -> RenderOutput:
        """Ground truth: a static mesh (V, 3) / (F, 3) (numpy or torch) and
        color_fn(face_ids (M,) int64, bary (M, 3) float32) -> (M, 3) surface colour;
        same RenderOutput layout, no grad. `name` labels errors (ShapeError)."""
        v = torch.as_tensor(np.asarray(mesh_vertices) if not torch.is_tensor(mesh_vertices)
                            else mesh_vertices).to(torch.float32)
        f = torch.as_tensor(np.asarray(mesh_faces) if not torch.is_tensor(mesh_faces)
                            else mesh_faces).long()
        if self._target_caster is None:
            self._target_caster = RayCaster()
        last = getattr(self, "_target_mesh", (None, None))
        if not (_same(last[0], v) and _same(last[1], f)):
            # the same GT mesh is rendered in chunks of views, then for the held-out views:
            # its BVH is built once
            self._target_caster.update(v, f, name)
            self._target_mesh = (v.clone(), f.clone())
        o, d = self.camera_rays(cameras, v.device)
        hits = self._target_caster.cast(o, d)
        prim = hits.prim.T.contiguous()
        packed = shade_hits(v, f, prim, o, d, color_fn=color_fn)
        C = packed.shape[-1] - 8
        return self._finish(packed, prim, v, f, cameras, C, weld=True)

    def _adjacency(self, faces: torch.Tensor, weld_vertices: torch.Tensor | None):
        """edge_adjacency, kept for the last mesh of each kind: a fit's stage 2 marches the
        same faces every iteration, and a GT is rendered in chunks of views (one sort of 3F
        half-edges, and for the GT a weld of its vertices, saved per call)."""
        slot = "_adj_welded" if weld_vertices is not None else "_adj_last"
        last = getattr(self, slot, None)
        if last is not None and _same(last[0], faces) and _same(last[1], weld_vertices):
            return last[2]
        adj = edge_adjacency(faces, weld_vertices)
        setattr(self, slot, (faces.clone(), None if weld_vertices is None
                             else weld_vertices.detach().clone(), adj))
        return adj

    def _finish(self, packed, prim, verts, faces, cameras, C, weld) -> RenderOutput:
        """packed (2, B * R * R, K), prim (2, B * R * R) -> RenderOutput (antialias,
        box filter for spp > 1)."""
        B = len(cameras)
        k = self._k
        R = self.config.resolution * k
        K = packed.shape[-1]
        img = packed.reshape(2, B, R, R, K)
        ids = prim.reshape(2, B, R, R)
        if self.config.antialias and faces.shape[0] > 0:
            dep = img[..., C + 6].detach()
            depth = torch.where(ids >= 0, dep, torch.full_like(dep, float("inf")))
            adj = self._adjacency(faces, verts if weld else None)
            img = antialias(img, ids, depth, self._project(verts, cameras), faces, adj,
                            max_walk=self.config.aa_max_walk)
        if k > 1:
            H = self.config.resolution
            img = img.reshape(2, B, H, k, H, k, K).mean((3, 5))
            ids = ids[:, :, k // 2::k, k // 2::k]
        # (B, 2, H, W, k) views
        col, nrm, flat, dep, msk = (x.transpose(0, 1) for x in _split(img, C))
        return RenderOutput(col, nrm, flat, dep, msk, ids.transpose(0, 1).contiguous())


__all__ = ["RenderConfig", "RenderOutput", "Renderer", "setup_mitsuba", "resolve_variant",
           "shade_hits", "intersect_triangles", "vertex_normals", "face_normals", "Hits",
           "RayCaster", "BACKENDS"]
