"""Two-layer ray casting with Mitsuba 3 (no AD): which triangle each ray hits first, and
which it hits next behind that along the same ray.

One scene with one mesh is kept per `RayCaster` and updated in place (`params.update()`),
so a mesh whose vertex/face counts change every iteration re-uses the same compiled
kernels (checked with Dr.Jit's kernel history, see `kernel_stats`). The mesh carries no
Mitsuba vertex normals: their recompute kernel would be rebuilt whenever the count changes.
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import torch

from tetrapipe.pipeline.errors import ShapeError

#: Environment variable that overrides the automatic variant choice.
VARIANT_ENV = "TETRAPIPE_MI_VARIANT"

#: Second-layer ray start: this far past the first hit, relative to the coordinate scale
#: (1e-4 * (1 + max|p|)), along the same direction (si.spawn_ray offsets along the normal,
#: which shifts the layer-2 depth at grazing angles).
LAYER2_EPS = 1e-4


def resolve_variant(requested: str = "auto", env: str | None = None,
                    cuda_available: bool | None = None,
                    available: list[str] | None = None) -> str:
    """Which Mitsuba variant to use.

    An explicit `requested` variant wins; 'auto' takes $TETRAPIPE_MI_VARIANT (`env`) if set,
    else 'cuda_ad_rgb' when torch sees a CUDA device and Mitsuba ships that variant,
    else 'llvm_ad_rgb'. Raises ValueError for a variant Mitsuba does not have.
    """
    if available is None:
        available = list(mi.variants())
    if requested == "auto":
        if env is None:
            env = os.environ.get(VARIANT_ENV) or None
        if env:
            requested = env
        else:
            if cuda_available is None:
                cuda_available = torch.cuda.is_available()
            requested = "cuda_ad_rgb" if cuda_available and "cuda_ad_rgb" in available \
                else "llvm_ad_rgb"
    if requested not in available:
        raise ValueError(f"Mitsuba variant {requested!r} not available (have {available})")
    return requested


def init_mitsuba(variant: str = "auto", threads: int | None = 1,
                 torch_threads: bool = True) -> str:
    """Set the Mitsuba variant (once per process) and the thread pools.

    threads: Dr.Jit's pool size (and torch's when `torch_threads`); None leaves both alone.
    One thread each is the right setting for one fitting process per core: the two pools
    fight otherwise (1.5-30x slower). Setting a variant different from one already active
    raises RuntimeError: objects made under the first would silently break.
    """
    want = resolve_variant(variant)
    cur = mi.variant()
    if cur is None:
        mi.set_variant(want)
    elif cur != want:
        raise RuntimeError(f"Mitsuba variant already set to {cur!r}, cannot switch to {want!r}")
    if threads is not None:
        if not want.startswith("cuda"):
            dr.set_thread_count(int(threads))
        if torch_threads:
            torch.set_num_threads(int(threads))
    return want


def _ensure_variant() -> None:
    """Set a variant if nobody did (Dr.Jit's pool to 1 thread; torch's is left alone:
    call tetrapipe.fitting.render.setup_mitsuba for the full per-process setting)."""
    if mi.variant() is None:
        init_mitsuba(torch_threads=False)


def mi_device() -> torch.device:
    """The torch device Mitsuba's arrays live on for the active variant."""
    return torch.device("cuda") if (mi.variant() or "").startswith("cuda") else torch.device("cpu")


@dataclass
class Hits:
    """Per ray and layer (layer 0: first hit, layer 1: next hit behind it), no grad.

    prim (P, 2) int64, -1 = miss; t (P, 2) float32 metric distance from the ray origin
    (inf for a miss); bary (P, 2, 3) float32 barycentrics (w0, w1, w2) of the hit point,
    p = w0 p0 + w1 p1 + w2 p2 (zeros for a miss).
    """

    prim: torch.Tensor
    t: torch.Tensor
    bary: torch.Tensor

    @property
    def mask(self) -> torch.Tensor:
        return self.prim >= 0


def check_mesh(vertices: torch.Tensor, faces: torch.Tensor, name: str | None = None) -> None:
    """Raise ShapeError for shapes/indices/values a ray caster cannot take."""
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ShapeError("unreadable", name, f"vertices must be (V, 3), got {tuple(vertices.shape)}")
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ShapeError("unreadable", name, f"faces must be (F, 3), got {tuple(faces.shape)}")
    if faces.numel():
        lo, hi = int(faces.min()), int(faces.max())
        if lo < 0 or hi >= vertices.shape[0]:
            raise ShapeError("unreadable", name,
                             f"face index out of range [{lo}, {hi}] for {vertices.shape[0]} vertices")
    if not bool(torch.isfinite(vertices).all()):
        raise ShapeError("non_finite", name, "vertices contain NaN or inf")


class RayCaster:
    """Mitsuba two-layer ray caster over one triangle mesh, updated in place.

    `update(vertices, faces)` replaces the mesh (any counts; the BVH is rebuilt);
    `cast(origins, dirs)` returns `Hits`. A static mesh (e.g. a ground-truth target) is
    updated once and cast many times.
    """

    def __init__(self, vertices: torch.Tensor | None = None, faces: torch.Tensor | None = None,
                 name: str | None = None):
        _ensure_variant()
        self._scene = self._params = None
        self.num_faces = 0
        if vertices is not None:
            self.update(vertices, faces, name)

    def _build(self, V: int, F: int) -> None:
        mesh = mi.Mesh("mesh", vertex_count=V, face_count=F,
                       has_vertex_normals=False, has_vertex_texcoords=False)
        self._scene = mi.load_dict({"type": "scene", "mesh": mesh})
        self._params = mi.traverse(self._scene)

    def update(self, vertices: torch.Tensor, faces: torch.Tensor, name: str | None = None,
               check: bool = True) -> None:
        """vertices (V, 3) float, faces (F, 3) int: replace the mesh (no grad kept).
        Bad input raises ShapeError labelled `name` (skip with check=False if the caller
        has checked)."""
        vertices = torch.as_tensor(vertices).detach()
        faces = torch.as_tensor(faces)
        if check:
            check_mesh(vertices, faces, name)
        self.num_faces = int(faces.shape[0])
        if self.num_faces == 0:          # nothing to hit; Mitsuba needs at least one face
            return
        if self._scene is None:
            self._build(vertices.shape[0], faces.shape[0])
        dev = mi_device()
        # every attribute is sent after a count change (a stale buffer of the old size
        # would otherwise be kept); copies, since Dr.Jit would alias torch's memory and the
        # caller may change it in place (an optimiser step) while the BVH still uses it
        self._params["mesh.vertex_positions"] = mi.Float(
            vertices.to(dev, torch.float32, copy=True).reshape(-1))
        self._params["mesh.faces"] = mi.UInt32(
            faces.to(dev, torch.int32, copy=True).reshape(-1))
        self._params.update()

    def cast(self, origins: torch.Tensor, dirs: torch.Tensor) -> Hits:
        """origins, dirs (P, 3) float32 (dirs unit length) -> Hits on origins' device."""
        out_dev = origins.device
        P = origins.shape[0]
        if self.num_faces == 0 or P == 0:
            return Hits(torch.full((P, 2), -1, dtype=torch.long, device=out_dev),
                        torch.full((P, 2), float("inf"), device=out_dev),
                        torch.zeros((P, 2, 3), device=out_dev))
        dev = mi_device()
        with dr.suspend_grad():
            o = mi.Point3f(origins.to(dev, torch.float32).T.contiguous())
            d = mi.Vector3f(dirs.to(dev, torch.float32).T.contiguous())
            ray = mi.Ray3f(o, d)
            pi1 = self._scene.ray_intersect_preliminary(ray, coherent=True)
            v1 = pi1.is_valid()
            p1 = ray(pi1.t)
            off = LAYER2_EPS * (1.0 + dr.max(dr.abs(p1)))
            ray2 = mi.Ray3f(p1 + d * off, d)
            pi2 = self._scene.ray_intersect_preliminary(ray2, coherent=True, active=v1)
            v2 = v1 & pi2.is_valid()
            inf = mi.Float(float("inf"))
            cols = [dr.select(v1, pi1.t, inf),
                    dr.select(v2, pi1.t + off + pi2.t, inf),
                    dr.select(v1, pi1.prim_uv.x, 0.0), dr.select(v1, pi1.prim_uv.y, 0.0),
                    dr.select(v2, pi2.prim_uv.x, 0.0), dr.select(v2, pi2.prim_uv.y, 0.0)]
            ids = mi.TensorXi(dr.ravel(mi.Vector2i(
                dr.select(v1, mi.Int32(pi1.prim_index), -1),
                dr.select(v2, mi.Int32(pi2.prim_index), -1))), shape=(P, 2))
            flt = mi.TensorXf(dr.ravel(mi.ArrayXf(cols)), shape=(P, 6))
            prim = ids.torch().to(out_dev, torch.long)
            f = flt.torch().to(out_dev).clone()
            del ids, flt
        t = f[:, 0:2].contiguous()
        u = f[:, 2::2]
        v = f[:, 3::2]
        bary = torch.stack([1.0 - u - v, u, v], -1) * (prim >= 0)[..., None]
        return Hits(prim, t, bary.contiguous())


def kernel_stats(fn, *args, **kwargs):
    """Run fn(*args, **kwargs) with Dr.Jit's kernel history on.

    Returns (result, list of dicts with 'hash' and 'cache_hit' for each JIT kernel launched):
    a kernel with cache_hit False was compiled (or loaded from disk) during this call.
    """
    prev = dr.flag(dr.JitFlag.KernelHistory)
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    dr.kernel_history()                       # drain what earlier calls left
    try:
        res = fn(*args, **kwargs)
        dr.eval()
        hist = dr.kernel_history([dr.KernelType.JIT])
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, prev)
    return res, [{"hash": h.get("hash"), "cache_hit": bool(h.get("cache_hit"))} for h in hist]
