import math
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from tetrapipe.fitting.antialias import antialias, edge_adjacency
from tetrapipe.fitting.camera import look_at, rays
from tetrapipe.fitting.raycast import RayCaster, init_mitsuba, kernel_stats, resolve_variant
from tetrapipe.fitting.render import (
    RenderConfig,
    Renderer,
    face_normals,
    intersect_triangles,
    shade_hits,
    vertex_normals,
)
from tetrapipe.pipeline.errors import ShapeError

REPO = Path(__file__).resolve().parents[1]
BACKENDS = ["torch", "drjit"]


def cfg(**kw):
    # torch's pool is left alone here (shared pytest process); Dr.Jit's is set to 1
    return RenderConfig(**{"resolution": 48, "set_torch_threads": False, **kw})


def tmesh(m: trimesh.Trimesh, dtype=torch.float32):
    return (torch.tensor(np.asarray(m.vertices), dtype=dtype),
            torch.tensor(np.asarray(m.faces), dtype=torch.long))


def sphere(r=0.8, sub=4, center=(0.0, 0.0, 0.0)):
    m = trimesh.creation.icosphere(subdivisions=sub, radius=r)
    m.apply_translation(center)
    return m


def torus():
    g = trimesh.creation.torus(major_radius=0.6, minor_radius=0.25, major_sections=48,
                               minor_sections=24)
    g.apply_transform(trimesh.transformations.rotation_matrix(0.7, [1, 0, 0]))
    return g


def box(extents=(1.0, 0.8, 0.6), center=(0.0, 0.0, 0.0), subdiv=2):
    m = trimesh.creation.box(extents=extents)
    for _ in range(subdiv):
        m = m.subdivide()
    m.apply_translation(center)
    return m


def concat(*ms):
    vs, fs, off = [], [], 0
    for m in ms:
        vs.append(np.asarray(m.vertices))
        fs.append(np.asarray(m.faces) + off)
        off += len(m.vertices)
    return trimesh.Trimesh(np.concatenate(vs), np.concatenate(fs), process=False)


def slab_exit(o, d, lo, hi):
    """Analytic ray / axis-aligned box entry and exit distances, (P,) each."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t0 = (lo - o) / d
        t1 = (hi - o) / d
    tn = np.minimum(t0, t1).max(1)
    tf = np.maximum(t0, t1).min(1)
    return tn, tf, tf > np.maximum(tn, 0)


@pytest.fixture(scope="module")
def renderers():
    return {b: Renderer(cfg(backend=b)) for b in BACKENDS}


# ----------------------------------------------------------------------------- set-up
def test_variant_resolution():
    have = ["scalar_rgb", "llvm_ad_rgb", "cuda_ad_rgb"]
    assert resolve_variant("auto", env="", cuda_available=False, available=have) == "llvm_ad_rgb"
    assert resolve_variant("auto", env="", cuda_available=True, available=have) == "cuda_ad_rgb"
    assert resolve_variant("auto", env="", cuda_available=True,
                           available=["llvm_ad_rgb"]) == "llvm_ad_rgb"
    assert resolve_variant("auto", env="scalar_rgb", cuda_available=True,
                           available=have) == "scalar_rgb"
    assert resolve_variant("llvm_ad_rgb", env="cuda_ad_rgb", cuda_available=True,
                           available=have) == "llvm_ad_rgb"
    with pytest.raises(ValueError):
        resolve_variant("nonsense_rgb", available=have)
    if not torch.cuda.is_available():
        # this machine: no CUDA -> llvm (unless the env var says otherwise)
        assert resolve_variant("auto", env="") == "llvm_ad_rgb"


def test_variant_is_set_once(renderers):
    import mitsuba as mi
    assert mi.variant() == renderers["torch"].variant
    assert init_mitsuba(mi.variant(), threads=None) == mi.variant()     # same again: fine
    other = "scalar_rgb" if mi.variant() != "scalar_rgb" else "llvm_ad_rgb"
    with pytest.raises(RuntimeError):
        init_mitsuba(other, threads=None)


def test_config_validation():
    with pytest.raises(ValueError):
        RenderConfig(backend="nvdiffrast")
    with pytest.raises(ValueError):
        RenderConfig(spp=2)
    assert RenderConfig().resolution == 128


def test_threads_and_clean_exit_with_drjit_backend(tmp_path):
    """A process that renders with the drjit backend (grad, outputs alive at exit) exits 0,
    with one thread in each pool."""
    script = tmp_path / "run.py"
    script.write_text(textwrap.dedent("""
        import torch, trimesh, drjit as dr
        from tetrapipe.fitting.render import Renderer, RenderConfig
        from tetrapipe.fitting.camera import look_at
        r = Renderer(RenderConfig(resolution=16, backend="drjit"))
        m = trimesh.creation.icosphere(2)
        v = torch.tensor(m.vertices, dtype=torch.float32, requires_grad=True)
        f = torch.tensor(m.faces)
        out = r.render(v, f, v * 0.5 + 0.5, [look_at((0, 0, 3.0))])
        out.mask.sum().backward()
        out2 = r.render(v * 1.1, f, v * 0.5, [look_at((0, 1.0, 3.0))])   # graph, no backward
        keep = (out, out2, v.grad)    # alive at interpreter exit
        print("threads", dr.thread_count(), torch.get_num_threads())
    """))
    p = subprocess.run([sys.executable, str(script)], cwd=REPO, capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    assert "threads 1 1" in p.stdout


# ----------------------------------------------------------------------------- ray casting
def test_raycaster_hits_match_analytic_sphere():
    cam = look_at((0.0, 0.0, 3.0), resolution=32)
    o, d = rays(cam)
    v, f = tmesh(sphere(1.0, sub=5))
    rc = RayCaster(v, f)
    h = rc.cast(o, d)
    assert h.prim.shape == (1024, 2) and h.t.shape == (1024, 2)
    assert h.bary.shape == (1024, 2, 3)
    # analytic ray-sphere: t = b -+ sqrt(b^2 - c)
    b = -(o * d).sum(1).double()
    disc = b * b - ((o * o).sum(1).double() - 1.0)
    inside = disc > 0.05                 # away from the rim (polygonal sphere)
    t_in, t_out = b - disc.clamp(min=0).sqrt(), b + disc.clamp(min=0).sqrt()
    assert bool(h.mask[inside].all()) and not bool(h.mask[disc < -0.05].any())
    np.testing.assert_allclose(h.t[inside, 0], t_in[inside], atol=2e-3)
    np.testing.assert_allclose(h.t[inside, 1], t_out[inside], atol=2e-3)
    assert bool(torch.isinf(h.t[~h.mask]).all()) and bool((h.prim[~h.mask] == -1).all())
    # barycentrics reconstruct the hit point on the hit triangle
    for lay in range(2):
        m = h.mask[:, lay]
        tri = v[f[h.prim[m, lay]]]
        p = (h.bary[m, lay, :, None] * tri).sum(1)
        torch.testing.assert_close(p, o[m] + h.t[m, lay, None] * d[m], atol=2e-5, rtol=0)
        assert bool((h.bary[m, lay] > -1e-4).all())


def test_raycaster_in_place_update_and_stable_kernels():
    cam = look_at((0.0, 0.0, 3.0), resolution=32)
    o, d = rays(cam)
    rc = RayCaster()
    meshes = [sphere(1.0, s) for s in (3, 2, 4, 1, 3)]
    seen = set()
    for n, m in enumerate(meshes):
        v, f = tmesh(m)
        _, k_upd = kernel_stats(rc.update, v, f)
        h, k_cast = kernel_stats(rc.cast, o, d)
        assert int(h.prim.max()) < len(f)                 # ids index the current mesh
        ks = k_upd + k_cast
        if n >= 1:    # after the first call no kernel is compiled again, whatever the counts
            assert all(k["cache_hit"] for k in ks), ks
            assert {k["hash"] for k in ks} <= seen
        seen |= {k["hash"] for k in ks}
    # an empty mesh: all misses, no Mitsuba call
    rc.update(torch.zeros((0, 3)), torch.zeros((0, 3), dtype=torch.long))
    h = rc.cast(o, d)
    assert bool((h.prim == -1).all())


@pytest.mark.parametrize("backend", BACKENDS)
def test_render_kernels_not_recompiled_with_changing_counts(renderers, backend):
    r = renderers[backend]
    cam = [look_at((0.2, 0.1, 3.0))]
    seen = set()
    for n, s in enumerate((2, 3, 1, 4, 2)):
        v, f = tmesh(sphere(0.9, s))
        v.requires_grad_(True)
        col = (v * 0.5 + 0.5).detach().requires_grad_(True)

        def step():
            out = r.render(v, f, col, cam)
            (out.mask.sum() + out.depth.sum() + out.color.sum()).backward()
            return out
        _, ks = kernel_stats(step)
        if n >= 1:
            assert all(k["cache_hit"] for k in ks), (backend, ks)
            assert {k["hash"] for k in ks} <= seen
        seen |= {k["hash"] for k in ks}


# ----------------------------------------------------------------------------- primal
@pytest.mark.parametrize("backend", BACKENDS)
def test_sphere_primal(renderers, backend):
    R, D, res = 0.8, 3.0, 48
    v, f = tmesh(sphere(R, sub=5))
    cam = look_at((0.0, 0.0, D))
    out = renderers[backend].render(v, f, v * 0.5 + 0.5, [cam])
    assert out.color.shape == (1, 2, res, res, 3) and out.mask.shape == (1, 2, res, res, 1)
    assert out.normal.shape == out.flat_normal.shape == (1, 2, res, res, 3)
    assert out.depth.shape == (1, 2, res, res, 1) and out.prim_ids.shape == (1, 2, res, res)
    # projected disc: tangent cone half-angle asin(R / D)
    rad_px = math.tan(math.asin(R / D)) / math.tan(math.radians(22.5)) * res / 2
    area = math.pi * rad_px ** 2
    assert float(out.mask[0, 0].sum()) == pytest.approx(area, rel=0.02)
    assert float(out.mask[0, 1].sum()) == pytest.approx(area, rel=0.02)
    # centre pixels: metric depth to the front and the exit point
    c = out.depth[0, :, res // 2 - 1:res // 2 + 1, res // 2 - 1:res // 2 + 1, 0]
    assert float(c[0].mean()) == pytest.approx(D - R, abs=2e-3)
    assert float(c[1].mean()) == pytest.approx(D + R, abs=2e-3)
    # normals face the eye in layer 0, away in layer 1 (back faces); unit length inside
    o, d = rays(cam.with_resolution(res))
    d = d.reshape(res, res, 3)
    inner = (out.mask[0, 0, ..., 0] == 1) & (out.mask[0, 1, ..., 0] == 1)
    inner &= torch.nn.functional.max_pool2d((out.mask[0, 0, ..., 0] < 1)[None].float(), 3, 1,
                                            1)[0] == 0
    for lay, sign in ((0, -1), (1, 1)):
        for n in (out.normal, out.flat_normal):
            dots = (n[0, lay] * d).sum(-1)[inner]
            assert bool((sign * dots > 0.1).all())
            torch.testing.assert_close(n[0, lay][inner].norm(dim=-1),
                                       torch.ones(int(inner.sum())), atol=1e-4, rtol=0)
        # smooth normal of a sphere = the radial direction of the hit point
        p = torch.from_numpy(cam.eye) + out.depth[0, lay][inner].double() * d[inner].double()
        radial = torch.nn.functional.normalize(p, dim=-1)
        assert float((out.normal[0, lay][inner].double() - radial).norm(dim=-1).max()) < 0.02
    # misses: everything zero
    miss = out.mask[0, 0, ..., 0] == 0
    assert bool((out.depth[0, 0][miss] == 0).all())
    assert bool((out.prim_ids[0, 0][miss] == -1).all())


@pytest.mark.parametrize("backend", BACKENDS)
def test_box_layer2_is_exit_distance(renderers, backend):
    lo, hi = np.array([-0.5, -0.4, -0.3]), np.array([0.5, 0.4, 0.3])
    v, f = tmesh(box(hi - lo))
    cam = look_at((1.2, 0.9, 2.6))
    out = renderers[backend].render(v, f, torch.ones_like(v), [cam])
    o, d = rays(cam.with_resolution(48))
    tn, tf, hit = slab_exit(o.double().numpy(), d.double().numpy(), lo, hi)
    hit_r = out.prim_ids[0, 0].reshape(-1) >= 0
    # pixel classification agrees except along the silhouette
    assert (hit_r.numpy() != hit).sum() <= 0.05 * hit.sum()
    # pixels whose 3x3 neighbourhood is all hit (antialias leaves them alone)
    m2 = torch.tensor(hit.reshape(48, 48)).float()[None]
    core = (-torch.nn.functional.max_pool2d(-m2, 3, 1, 1)[0] == 1).reshape(-1).numpy()
    core &= hit_r.numpy()
    np.testing.assert_allclose(out.depth[0, 0, ..., 0].reshape(-1).numpy()[core], tn[core],
                               atol=2e-4)
    np.testing.assert_allclose(out.depth[0, 1, ..., 0].reshape(-1).numpy()[core], tf[core],
                               atol=2e-4)
    assert bool((out.mask[0, 1].reshape(-1)[torch.tensor(core)] == 1).all())


@pytest.mark.parametrize("backend", BACKENDS)
def test_inner_part_shows_in_layer2(renderers, backend):
    outer = box((1.6, 1.6, 1.6), subdiv=1)
    inner = sphere(0.35, sub=3)
    m = concat(outer, inner)
    v, f = tmesh(m)
    n_outer = len(outer.faces)
    cam = look_at((0.0, 0.0, 3.0))
    out = renderers[backend].render(v, f, torch.ones_like(v), [cam])
    c = 24
    # centre: layer 0 = outer front wall (z = 0.8), layer 1 = inner sphere's front (z = 0.35)
    assert int(out.prim_ids[0, 0, c, c]) < n_outer
    assert int(out.prim_ids[0, 1, c, c]) >= n_outer
    assert float(out.depth[0, 0, c, c, 0]) == pytest.approx(3.0 - 0.8, abs=1e-3)
    assert float(out.depth[0, 1, c, c, 0]) == pytest.approx(3.0 - 0.35, abs=5e-3)
    # a pixel off the inner sphere: layer 1 = outer back wall (z = -0.8)
    j = 16
    assert int(out.prim_ids[0, 1, j, j]) < n_outer
    o, d = rays(cam.with_resolution(48))
    dd = d.reshape(48, 48, 3)[j, j]
    assert float(out.depth[0, 1, j, j, 0]) == pytest.approx(3.8 / float(-dd[2]), abs=1e-3)


def test_spp_supersampling_shapes_and_coverage():
    R, D, res = 0.8, 3.0, 16
    v, f = tmesh(sphere(R, sub=5))
    cam = look_at((0.0, 0.0, D))
    r4 = Renderer(cfg(resolution=res, spp=16, antialias=False))
    out = r4.render(v, f, v, [cam])
    assert out.mask.shape == (1, 2, res, res, 1) and out.prim_ids.shape == (1, 2, res, res)
    rad_px = math.tan(math.asin(R / D)) / math.tan(math.radians(22.5)) * res / 2
    # fractional coverage at the rim: the sum matches the disc area closely even at 16 px
    assert float(out.mask[0, 0].sum()) == pytest.approx(math.pi * rad_px ** 2, rel=0.01)
    frac = out.mask[0, 0, ..., 0]
    assert bool(((frac > 0) & (frac < 1)).any())


def test_empty_mesh_and_bad_input(renderers):
    r = renderers["torch"]
    cam = [look_at((0.0, 0.0, 3.0))]
    v = torch.zeros((0, 3), requires_grad=True)
    out = r.render(v, torch.zeros((0, 3), dtype=torch.long), torch.zeros((0, 3)), cam)
    assert float(out.mask.detach().abs().sum()) == 0 and bool((out.prim_ids == -1).all())
    vv, ff = tmesh(sphere(0.5, 1))
    with pytest.raises(ShapeError) as e:
        r.render(vv, ff + 1000, vv, cam)
    assert e.value.reason == "unreadable"
    bad = vv.clone()
    bad[3, 1] = float("nan")
    with pytest.raises(ShapeError) as e:
        r.render_target(bad, ff, lambda fi, b: torch.ones(len(fi), 3), cam, name="chair.obj")
    assert e.value.reason == "non_finite" and "chair.obj" in str(e.value)
    with pytest.raises(ValueError):
        r.render(vv, ff, vv[:5], cam)


def test_output_helpers_and_timings(renderers):
    v, f = tmesh(sphere(0.7, 2))
    cams = [look_at((0.0, 0.0, 3.0)), look_at((3.0, 0.0, 0.0)), look_at((0.0, 3.0, 0.1))]
    t = {"raycast": 1.0}
    out = renderers["torch"].render(v, f, v, cams, timings=t)
    assert t["raycast"] > 1.0 and t["shading"] > 0 and t["antialias"] > 0
    sub = out.index(torch.tensor([2, 0]))
    assert torch.equal(sub.depth[1], out.depth[0]) and sub.prim_ids.shape[0] == 2
    e = type(out).empty_like(out)
    assert e.mask.shape == out.mask.shape and float(e.mask.abs().sum()) == 0
    assert bool((e.prim_ids == -1).all())
    assert not out.detach().color.requires_grad


def test_ray_cache_bounded():
    r = Renderer(cfg(resolution=8, ray_cache=4))
    cams = [look_at((0.0, 0.0, 3.0 + 0.1 * i)) for i in range(10)]
    for c in cams:
        r.camera_rays([c], torch.device("cpu"))
    assert len(r._rays) == 4
    a = r.camera_rays([cams[-1]], torch.device("cpu"))
    b = r.camera_rays([cams[-1]], torch.device("cpu"))
    assert a[0] is b[0]                                       # served from the cache


# ----------------------------------------------------------------------------- targets
def test_render_target_matches_render_with_vertex_colours(renderers):
    m = concat(sphere(0.5, 3, center=(0.25, 0.0, 0.4)), box((1.2, 1.0, 0.5), subdiv=1))
    v, f = tmesh(m)
    vcol = torch.rand(len(v), 3, generator=torch.Generator().manual_seed(0))
    calls = []

    def color_fn(face_ids, bary):
        calls.append(len(face_ids))
        assert face_ids.dtype == torch.long and bary.shape == (len(face_ids), 3)
        return (bary[..., None] * vcol[f[face_ids]]).sum(1)

    cams = [look_at((0.4, 0.3, 3.0)), look_at((-2.0, 1.0, 2.0))]
    r = renderers["torch"]
    tgt = r.render_target(np.asarray(m.vertices), np.asarray(m.faces), color_fn, cams)
    ref = r.render(v, f, vcol, cams)
    for name in ("color", "normal", "flat_normal", "depth", "mask"):
        a, b = getattr(tgt, name), getattr(ref, name)
        assert not a.requires_grad
        torch.testing.assert_close(a, b.detach(), atol=1e-5, rtol=1e-5)
    assert torch.equal(tgt.prim_ids, ref.prim_ids)
    assert sum(calls) == int((tgt.prim_ids >= 0).sum())     # one colour lookup per hit


# ----------------------------------------------------------------------------- adjacency
def test_edge_adjacency_closed_open_and_welded():
    v, f = tmesh(sphere(1.0, 2))
    adj = edge_adjacency(f)
    assert bool((adj.face >= 0).all())
    F = len(f)
    for k in range(3):
        a, b = f[:, k], f[:, (k + 1) % 3]
        nb = f[adj.face[:, k]]
        assert bool(((nb == a[:, None]).any(1) & (nb == b[:, None]).any(1)).all())
        assert bool((adj.face[:, k] != torch.arange(F)).all())
        opp = adj.opposite[:, k]
        assert bool(((nb == opp[:, None]).any(1) & (opp != a) & (opp != b)).all())
    # open mesh: a single quad (2 triangles) has 4 boundary edges, 1 shared
    q = torch.tensor([[0, 1, 2], [0, 2, 3]])
    aq = edge_adjacency(q)
    assert int((aq.face >= 0).sum()) == 2 and int((aq.face < 0).sum()) == 4
    # non-manifold: three triangles on one edge -> treated as boundary
    nm = torch.tensor([[0, 1, 2], [1, 0, 3], [0, 1, 4]])
    assert bool((edge_adjacency(nm).face[:, 0] == -1).all())
    # UV-seam duplicates: split the quad's shared edge into distinct vertices
    pos = torch.tensor([[0., 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 0], [1, 1, 0]])
    qs = torch.tensor([[0, 1, 2], [4, 5, 3]])
    assert int((edge_adjacency(qs).face >= 0).sum()) == 0
    assert int((edge_adjacency(qs, pos).face >= 0).sum()) == 2


def test_geometry_helpers_against_references():
    m = sphere(1.0, 2)
    v, f = tmesh(m, torch.float64)
    fn = face_normals(v, f)
    np.testing.assert_allclose(fn.numpy(), m.face_normals, atol=1e-12)
    vn = vertex_normals(v, f)
    np.testing.assert_allclose((vn * v).sum(1).numpy(), 1.0, atol=5e-3)   # ~radial
    o = torch.tensor([[0.2, 0.1, 5.0]], dtype=torch.float64)
    d = torch.tensor([[0.0, 0.0, -1.0]], dtype=torch.float64)
    p = torch.tensor([[[-1.0, -1, 0], [1, -1, 0], [0, 1, 0]]], dtype=torch.float64)
    t, b = intersect_triangles(o, d, p[:, 0], p[:, 1], p[:, 2])
    assert float(t) == pytest.approx(5.0)
    torch.testing.assert_close((b[..., None] * p).sum(1), torch.tensor([[0.2, 0.1, 0.0]],
                                                                       dtype=torch.float64))


# ----------------------------------------------------------------------------- gradients
def _fixed_id_pipeline(verts, faces, feats, cam, res):
    """The differentiable part of the torch backend with the ray-cast ids frozen."""
    o, d = rays(cam.with_resolution(res))
    rc = RayCaster(verts.detach(), faces)
    prim = rc.cast(o, d).prim.T.contiguous()
    adj = edge_adjacency(faces)
    C = feats.shape[1]

    def f(v, c):
        packed = shade_hits(v, faces, prim, o, d, feats=c).reshape(2, 1, res, res, -1)
        ids = prim.reshape(2, 1, res, res)
        dep = packed[..., C + 6].detach()
        depth = torch.where(ids >= 0, dep, torch.full_like(dep, float("inf")))
        pix = cam.with_resolution(res).project(v)[0][None]
        return antialias(packed, ids, depth, pix, faces, adj)
    return f, prim


def test_gradcheck_shading_and_antialias_float64():
    """Autograd of shading + antialias (ids fixed) equals finite differences, float64,
    on a scene with silhouettes and occlusion edges in both layers."""
    m = concat(sphere(0.35, 1, center=(0.1, 0.05, 0.5)), box((1.2, 0.9, 0.4), subdiv=0))
    v, f = tmesh(m, torch.float64)
    feats = torch.rand(len(v), 2, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    cam = look_at((0.3, 0.4, 3.0))
    res = 20
    fn, prim = _fixed_id_pipeline(v, f, feats, cam, res)
    base = fn(v, feats)
    W = torch.randn(base.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(2))

    def scalar(vv, cc):
        return (fn(vv, cc) * W).sum()
    assert torch.autograd.gradcheck(scalar, (v.clone().requires_grad_(True),
                                             feats.clone().requires_grad_(True)),
                                    eps=1e-6, atol=1e-5, rtol=1e-4)
    # the antialias pass contributes: the position gradient differs without it
    vv = v.clone().requires_grad_(True)
    scalar(vv, feats).backward()
    vv2 = v.clone().requires_grad_(True)
    o, d = rays(cam.with_resolution(res))
    (shade_hits(vv2, f, prim, o, d, feats=feats).reshape(base.shape) * W).sum().backward()
    assert float((vv.grad - vv2.grad).abs().max()) > 1e-2 * float(vv.grad.abs().max())


def _coverage_fd(make, cam, res, h, channel):
    """Central finite difference of supersampled (spp 64, no antialias) image sums."""
    rs = Renderer(cfg(resolution=res, spp=64, antialias=False))

    def tot(s):
        v, f, c = make(s)
        out = rs.render(v, f, c, [cam])
        return getattr(out, channel)[0].sum(dim=(1, 2, 3)).double()
    return (tot(1 + h) - tot(1 - h)) / (2 * h)


@pytest.mark.parametrize("backend", BACKENDS)
def test_mask_silhouette_gradient_vs_supersampled_fd(backend):
    v0, f = tmesh(torus())
    cam = look_at((0.3, 0.2, 2.6))
    res = 48

    def make(s):
        return v0 * s, f, torch.ones_like(v0)
    ref = _coverage_fd(make, cam, res, 0.01, "mask")
    assert bool((ref.abs() > 100).all())
    for aa in (True, False):
        r = Renderer(cfg(resolution=res, backend=backend, antialias=aa))
        s = torch.tensor(1.0, requires_grad=True)
        out = r.render(v0 * s, f, torch.ones_like(v0), [cam])
        g = [torch.autograd.grad(out.mask[0, lay].sum(), s, retain_graph=True)[0]
             for lay in range(2)]
        for lay in range(2):
            if aa:
                assert float(g[lay]) == pytest.approx(float(ref[lay]), rel=0.05), (lay, g, ref)
            else:
                assert float(g[lay]) == 0.0


def test_silhouette_gradient_dense_mesh():
    """Triangles far smaller than a pixel (17k-face torus at 32 px): the silhouette search
    must cross many thin triangles near the limb to reach the fold edge."""
    g = trimesh.creation.torus(major_radius=0.6, minor_radius=0.25, major_sections=186,
                               minor_sections=93)
    g.apply_transform(trimesh.transformations.rotation_matrix(0.7, [1, 0, 0]))
    v0, f = tmesh(g)
    cam = look_at((0.3, 0.2, 2.6))
    ref = _coverage_fd(lambda s: (v0 * s, f, torch.ones_like(v0)), cam, 32, 0.01, "mask")
    r = Renderer(cfg(resolution=32))
    s = torch.tensor(1.0, requires_grad=True)
    out = r.render(v0 * s, f, torch.ones_like(v0), [cam])
    for lay in range(2):
        gl, = torch.autograd.grad(out.mask[0, lay].sum(), s, retain_graph=True)
        assert float(gl) == pytest.approx(float(ref[lay]), rel=0.05)


@pytest.mark.parametrize("backend", BACKENDS)
def test_occlusion_edge_colour_gradient_vs_supersampled_fd(backend):
    """A white sphere in front of a black box: the colour sum moves with the sphere's
    occluding contour in layer 0 (over the box's front) and layer 1 (over its back)."""
    sp, bx = sphere(0.35, 3, center=(0.0, 0.0, 0.6)), box((1.4, 1.2, 0.4), subdiv=1)
    vs, fs = tmesh(sp)
    vb, fb = tmesh(bx)
    f = torch.cat([fs, fb + len(vs)])
    c = torch.cat([torch.ones(len(vs), 3), torch.zeros(len(vb), 3)])
    ctr = torch.tensor([0.0, 0.0, 0.6])
    cam = look_at((0.2, 0.1, 3.0))
    res = 48

    def make(s):
        return torch.cat([(vs - ctr) * s + ctr, vb]), f, c
    ref = _coverage_fd(make, cam, res, 0.02, "color")
    assert bool((ref > 100).all())
    r = Renderer(cfg(resolution=res, backend=backend))
    s = torch.tensor(1.0, requires_grad=True)
    v, _, _ = make(s)
    out = r.render(v, f, c, [cam])
    # the sphere's contour lies over the box in both layers: occlusion edges only
    sph = out.prim_ids[0] < len(fs)
    sph &= out.prim_ids[0] >= 0
    ring = torch.nn.functional.max_pool2d(sph.float()[:, None], 3, 1, 1)[:, 0] > 0
    assert bool((out.prim_ids[0][ring] >= 0).all())
    for lay in range(2):
        g = torch.autograd.grad(out.color[0, lay].sum(), s, retain_graph=True)[0]
        assert float(g) == pytest.approx(float(ref[lay]), rel=0.1), (lay, float(g), ref)
    # colour is linear in the features: d(sum colour)/d(feats) from autograd = the
    # (antialiased) per-vertex weights; check both objects get gradient at the edge
    cc = c.clone().requires_grad_(True)
    out = r.render(v.detach(), f, cc, [cam])
    gc, = torch.autograd.grad(out.color[0, 0, ..., 0].sum(), cc)
    sph_w = float(gc[:len(vs), 0].sum())
    # = the sphere's fractional coverage in layer 0 (its colour is 1, the box's 0)
    assert sph_w == pytest.approx(float(out.color[0, 0, ..., 0].detach().sum()), rel=1e-4)


@pytest.mark.parametrize("backend", BACKENDS)
def test_depth_gradient_interior_matches_analytic(renderers, backend):
    """Moving a box along the view axis by dz changes each interior pixel's metric depth
    (front and back layer) by dz / cos(theta), theta the ray's angle to the axis."""
    v0, f = tmesh(box((1.0, 1.0, 0.5), subdiv=2))
    cam = look_at((0.0, 0.0, 3.0))
    r = renderers[backend]
    dz = torch.tensor(0.0, requires_grad=True)
    shift = torch.stack([torch.zeros(()), torch.zeros(()), -dz])     # away from the eye
    out = r.render(v0 + shift, f, torch.ones_like(v0), [cam])
    _, d = rays(cam.with_resolution(48))
    inv_cos = (1.0 / -d[:, 2]).reshape(48, 48)
    for lay in range(2):
        # pixels whose 3 x 3 neighbourhood sees the front (layer 0) / back (layer 1) face:
        # rays near the rim leave through a side wall, whose depth does not move with z
        on = out.flat_normal[0, lay, ..., 2].detach() * (1 if lay == 0 else -1) > 0.99
        core = (-torch.nn.functional.max_pool2d(-on[None].float(), 3, 1, 1) == 1)[0]
        assert int(core.sum()) > 150
        g, = torch.autograd.grad((out.depth[0, lay, ..., 0] * core).sum(), dz,
                                 retain_graph=True)
        assert float(g) == pytest.approx(float(inv_cos[core].sum()), rel=1e-4)
    # and per vertex: d(depth of one interior pixel)/d(vertex positions) matches the
    # analytic Moller-Trumbore derivative - check via float64 finite differences of the
    # torch shading on that pixel's triangle
    j, i = 20, 26
    tri = int(out.prim_ids[0, 0, j, i])
    vv = v0.double().clone().requires_grad_(True)
    o, dd = rays(cam.with_resolution(48))
    pid = torch.tensor([[tri]])
    k = j * 48 + i
    dep = shade_hits(vv, f, pid, o[k:k + 1], dd[k:k + 1], feats=vv)[0, 0, 9]
    gv, = torch.autograd.grad(dep, vv)
    v_r = v0.clone().requires_grad_(True)
    out2 = r.render(v_r, f, torch.ones_like(v0), [cam])
    gr, = torch.autograd.grad(out2.depth[0, 0, j, i, 0], v_r)
    torch.testing.assert_close(gr.double(), gv, atol=2e-4, rtol=1e-3)
    h = 1e-6
    for vid in f[tri].tolist():
        for ax in range(3):
            e = torch.zeros_like(vv)
            e[vid, ax] = h
            with torch.no_grad():
                fd = (shade_hits(vv + e, f, pid, o[k:k + 1], dd[k:k + 1], feats=vv)[0, 0, 9]
                      - shade_hits(vv - e, f, pid, o[k:k + 1], dd[k:k + 1], feats=vv)[0, 0, 9]
                      ) / (2 * h)
            assert float(gv[vid, ax]) == pytest.approx(float(fd), abs=1e-6)


@pytest.mark.parametrize("backend", BACKENDS)
def test_colour_feature_gradient_interior_is_mitsuba_barycentrics(renderers, backend):
    """Away from edges, d(colour)/d(features) of a pixel is the barycentric weight of each
    vertex of the hit triangle, as Mitsuba's own intersection reports it - both layers."""
    v, f = tmesh(sphere(0.8, 3))
    cam = look_at((0.3, 0.2, 3.0))
    feats = torch.rand(len(v), 2, generator=torch.Generator().manual_seed(4)).requires_grad_()
    out = renderers[backend].render(v, f, feats, [cam])
    o, d = rays(cam.with_resolution(48))
    hits = RayCaster(v, f).cast(o, d)
    for lay in range(2):
        for (j, i) in ((24, 24), (20, 27), (27, 19)):
            g, = torch.autograd.grad(out.color[0, lay, j, i, 1], feats, retain_graph=True)
            k = j * 48 + i
            tri = f[hits.prim[k, lay]]
            want = torch.zeros_like(feats)
            want[tri, 1] = hits.bary[k, lay]
            torch.testing.assert_close(g, want, atol=2e-5, rtol=0)


def test_backends_agree_primal_and_gradients(renderers):
    m = concat(torus(), box((1.6, 1.4, 0.3), center=(0.0, 0.0, -0.7), subdiv=1))
    v0, f = tmesh(m)
    feats0 = torch.rand(len(v0), 4, generator=torch.Generator().manual_seed(0))   # C = 4
    cams = [look_at((0.3, 0.2, 3.0)), look_at((-2.0, 1.5, 1.0))]
    res = {}
    for b in BACKENDS:
        v = v0.clone().requires_grad_(True)
        c = feats0.clone().requires_grad_(True)
        out = renderers[b].render(v, f, c, cams)
        W = torch.randn(out.depth.shape, generator=torch.Generator().manual_seed(3))
        loss = ((out.depth * W).sum() + out.mask.sum() + (out.color ** 2).sum()
                + (out.normal * W).sum() + (out.flat_normal * W).sum())
        loss.backward()
        res[b] = (out.detach(), v.grad, c.grad)
    a, b = res["torch"], res["drjit"]
    assert torch.equal(a[0].prim_ids, b[0].prim_ids)
    for name in ("color", "normal", "flat_normal", "depth", "mask"):
        torch.testing.assert_close(getattr(a[0], name), getattr(b[0], name), atol=1e-4,
                                   rtol=1e-4)
    scale = float(a[1].abs().max())
    assert float((a[1] - b[1]).abs().max()) < 1e-3 * scale
    torch.testing.assert_close(a[2], b[2], atol=1e-3, rtol=1e-3)


def test_drjit_backend_repeated_backward(renderers):
    """Two backward passes through one drjit-backend graph give independent gradients
    (dr.wrap returned the first gradient again; the bridge here does not)."""
    v0, f = tmesh(box((1.0, 1.0, 0.5), subdiv=1))
    dz = torch.tensor(0.0, requires_grad=True)
    shift = torch.stack([torch.zeros(()), torch.zeros(()), -dz])
    out = renderers["drjit"].render(v0 + shift, f, torch.ones_like(v0), [look_at((0, 0, 3.0))])
    a, = torch.autograd.grad(out.depth[0, 0, 24, 24, 0], dz, retain_graph=True)
    b, = torch.autograd.grad(5 * out.depth[0, 0, 24, 24, 0], dz, retain_graph=True)
    c, = torch.autograd.grad(out.depth[0, 1, 24, 24, 0] - out.depth[0, 0, 24, 24, 0], dz)
    assert float(a) == pytest.approx(1.0, abs=1e-3)
    assert float(b) == pytest.approx(5 * float(a), rel=1e-6)
    assert abs(float(c)) < 1e-5
