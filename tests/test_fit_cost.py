"""Issue 28: the fit's cost bounded on large surfaces and big meshes, values kept.

Stage 2's kept BVH / mesh tree (fitting/reuse.py), the surface term's vertex subset, the
chunked and compactly held target views (fitting/targets.py), the convex-hull test of big
hulls (fitting/fit.py `_outside_hull`) and the memory budget (FitConfig.memory_mb).
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
import trimesh
from helpers import fast_small, interrupt_at

from tetrapipe.fitting import fit as fit_mod
from tetrapipe.fitting import targets as tg
from tetrapipe.fitting.camera import sample_cameras
from tetrapipe.fitting.config import FitConfig
from tetrapipe.fitting.fit import ShapeFitter, fit_shape
from tetrapipe.fitting.losses import surface_loss
from tetrapipe.fitting.render import RenderConfig, Renderer
from tetrapipe.fitting.reuse import GeometryReuse
from tetrapipe.pipeline.grid import make_grid
from tetrapipe.pipeline.ingest import load_shape
from tetrapipe.pipeline.surface_metrics import TriangleIndex


@pytest.fixture(scope="module")
def chair(procedural_meshes):
    return load_shape(next(p for n, p in procedural_meshes.items() if "chair" in n))


@pytest.fixture(scope="module")
def grid():
    return make_grid(16)


_fast_small = fast_small


# ---------------------------------------------------------------------- convex hull
def test_outside_hull_of_many_facets_matches_the_halfspace_test(monkeypatch):
    # an icosphere of 5120 facets (all on its hull): the distance path against every facet
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.8)
    v = np.asarray(sphere.vertices)
    rng = np.random.default_rng(0)
    pts = np.concatenate([rng.uniform(-1, 1, (4000, 3)),
                          v[:200] * (1 + 1e-6),            # just outside the hull
                          v[200:400] * (1 - 1e-6),         # just inside
                          v[400:600]])                     # on it (a hull vertex: not outside)
    assert len(fit_mod.ConvexHull(v).equations) > fit_mod.HULL_FACETS_HALFSPACE
    fast = fit_mod._outside_hull(pts, v)
    monkeypatch.setattr(fit_mod, "HULL_FACETS_HALFSPACE", 10**9)
    exact = fit_mod._outside_hull(pts, v)
    np.testing.assert_array_equal(fast, exact)
    assert fast[4000:4200].all() and not fast[4200:].any()
    assert 0 < fast[:4000].sum() < 4000


def test_outside_hull_blocks_bound_its_temporary():
    # 100k points x 320 facets would be a 256 MB float64 product in one piece; in blocks of
    # _HULL_BLOCK elements the test's traced peak stays near 32 MB
    import tracemalloc

    v = np.asarray(trimesh.creation.icosphere(subdivisions=2).vertices)    # 320 facets
    pts = np.random.default_rng(1).uniform(-1.2, 1.2, (100_000, 3))
    tracemalloc.start()
    try:
        out = fit_mod._outside_hull(pts, v)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 80 * 2**20, peak
    r = np.linalg.norm(pts, axis=1)
    assert out[r > 1.0001].all() and not out[r < 0.95].any()


# ---------------------------------------------------------------------- target views
def _cams(cfg, n):
    return sample_cameras(n, dataclasses.replace(cfg.camera, resolution=cfg.render.resolution),
                          seed=0)


def test_targets_rendered_in_chunks_equal_one_call(chair, monkeypatch):
    cfg = FitConfig.smoke()
    cams = _cams(cfg, 5)
    one = tg._to_arrays(Renderer(cfg.render).render_target(chair.vertices, chair.faces,
                                                           chair.color_at, cams))
    monkeypatch.setattr(tg, "TARGET_CHUNK_PIXELS", 2 * cfg.render.resolution ** 2)
    r = Renderer(cfg.render)
    chunked = tg.render_targets(chair, cams, r)          # chunks of 2, 2, 1 views
    assert set(one) == set(chunked)
    for k in one:
        np.testing.assert_array_equal(one[k], chunked[k], err_msg=k)


def test_targets_are_held_compactly_and_handed_out_as_float32(chair, tmp_path):
    cfg = FitConfig.smoke()
    cams = _cams(cfg, 4)
    t = tg.load_or_render_targets(chair, cams, cfg.render, tmp_path, source_hash="s")
    assert t.views.color.dtype == torch.float16 and t.views.prim_ids.dtype == torch.int32
    sel = t.select(torch.tensor([2, 0]))
    assert sel.color.dtype == torch.float32 and sel.prim_ids.dtype == torch.int64
    fresh = tg._from_arrays(tg._to_arrays(Renderer(cfg.render).render_target(
        chair.vertices, chair.faces, chair.color_at, [cams[2], cams[0]])))
    np.testing.assert_array_equal(sel.color.numpy(), fresh.color.float().numpy())
    np.testing.assert_array_equal(sel.prim_ids.numpy(), fresh.prim_ids.long().numpy())
    again = tg.load_or_render_targets(chair, cams, cfg.render, tmp_path, source_hash="s")
    np.testing.assert_array_equal(again.views.depth.numpy(), t.views.depth.numpy())


def test_cached_targets_of_another_layout_are_rendered_again(chair, tmp_path):
    cfg = FitConfig.smoke()
    cams = _cams(cfg, 3)
    key = tg._key(chair, cams, cfg.render, "s")
    H = cfg.render.resolution
    # right names, wrong view count: a cache this fit must not use
    bad = {k: np.zeros((7, 2, H, H, 3), np.float16) for k in tg._FIELDS16}
    bad.update({k: np.zeros((7, 2, H, H, 1), np.float32) for k in tg._FIELDS32})
    bad["prim_ids"] = np.zeros((7, 2, H, H), np.int32)
    np.savez(tmp_path / f"targets_{key}.npz", **bad)
    assert tg._load(tmp_path / f"targets_{key}.npz", (3, 2, H, H)) is None
    out = tg.load_or_render_targets(chair, cams, cfg.render, tmp_path, source_hash="s")
    assert out.views.depth.shape[:4] == (3, 2, H, H) and float(out.views.mask.sum()) > 0


# ---------------------------------------------------------------------- stage 2 reuse
def test_geometry_reuse_keeps_state_while_the_surface_stays():
    v = torch.rand(50, 3)
    f = torch.randint(0, 50, (80, 3))
    r = GeometryReuse(min_faces=10, tol=0.01)
    assert r.active(f) and not GeometryReuse(0, 0.01).active(f)
    assert not GeometryReuse(81, 0.01).active(f)
    assert r.due(v, f)                                   # nothing kept yet
    assert not r.due(v + 0.009, f)                       # moved less than tol
    assert r.due(v + 0.011, f)                           # farther: rebuilt, kept anew
    assert not r.due(v + 0.015, f)                       # measured from the new state
    assert r.due(v + 0.011, f.flip(0))                   # another topology
    assert r.due(v + 0.011, f.flip(0), force=True)       # forced (a checkpoint iteration)
    idx = r.mesh_index()
    np.testing.assert_allclose(idx.vertices, (v + 0.011).double().numpy())
    r.reset()
    assert r.mesh_index() is None and r.due(v, f)
    assert (r.rebuilds, r.reuses) == (5, 2)


def test_render_without_rebuild_keeps_the_hits_of_the_kept_mesh():
    cfg = RenderConfig(resolution=32, antialias=False)
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.5)
    v = torch.tensor(sphere.vertices, dtype=torch.float32)
    f = torch.tensor(sphere.faces, dtype=torch.long)
    feats = torch.rand(len(v), 3)
    cams = sample_cameras(1, dataclasses.replace(FitConfig().camera, resolution=32), seed=0)
    r = Renderer(cfg)
    first = r.render(v, f, feats, cams)
    moved = v * 1.2                                        # the sphere grows
    kept = r.render(moved, f, feats, cams, rebuild=False)
    fresh = Renderer(cfg).render(moved, f, feats, cams)
    assert torch.equal(kept.prim_ids, first.prim_ids)     # hits of the kept mesh
    assert not torch.equal(fresh.prim_ids, first.prim_ids)
    hit = kept.prim_ids[:, 0] >= 0
    # depth from the current vertices: the grown sphere is nearer wherever a hit is kept
    assert (kept.depth[:, 0][hit] < first.depth[:, 0][hit]).all()


def test_surface_loss_with_a_kept_tree_and_a_vertex_subset():
    gt = trimesh.creation.icosphere(subdivisions=3, radius=0.5)
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=0.52)
    gv, gf = np.asarray(gt.vertices), np.asarray(gt.faces)
    v = torch.tensor(mesh.vertices, dtype=torch.float64, requires_grad=True)
    f = torch.tensor(mesh.faces)
    pts = trimesh.sample.sample_surface(gt, 3000, seed=0)[0]
    exact = surface_loss(v, f, gv, gf, pts, trim=1.0)
    # a tree of the very same state, and every vertex selected: the same value
    same = surface_loss(v, f, gv, gf, pts, trim=1.0, vertex_sel=torch.arange(len(v)),
                        mesh_index=TriangleIndex(mesh.vertices, mesh.faces))
    assert float(same.detach()) == pytest.approx(float(exact.detach()), rel=1e-9)
    # a tree of an earlier state (radius 0.53): the triangles it finds are the current
    # ones' and their points are taken at the current vertices: the value barely moves
    old = TriangleIndex(np.asarray(mesh.vertices) * 0.53 / 0.52, mesh.faces)
    kept = surface_loss(v, f, gv, gf, pts, trim=1.0, mesh_index=old)
    assert float(kept.detach()) == pytest.approx(float(exact.detach()), rel=1e-3)
    # a subset of vertices: the first term is their mean (each vertex is 0.02 off)
    sub = surface_loss(v, f, gv, gf, pts, trim=1.0, vertex_sel=torch.arange(0, len(v), 3))
    assert float(sub.detach()) == pytest.approx(float(exact.detach()), rel=2e-2)
    sub.backward()
    assert int((v.grad.abs().sum(1) > 0).sum()) > len(v) // 3


def test_fit_below_the_reuse_size_is_unchanged(chair, grid):
    # a smoke-size fit never reaches reuse_faces: every iteration rebuilds
    res = fit_shape(chair, grid, _fast_small())
    assert res.timings["bvh_rebuilds"]["kept"] == 0
    off = fit_shape(chair, grid, _fast_small(reuse_faces=0, surface_vertex_cap=0))
    np.testing.assert_array_equal(res.deform, off.deform)
    np.testing.assert_array_equal(res.color, off.color)


def test_reuse_fit_keeps_the_bvh_and_resumes_exactly(chair, grid, tmp_path):
    cfg = _fast_small(reuse_faces=1, reuse_tol=0.2, surface_vertex_cap=100)
    full = fit_shape(chair, grid, cfg)
    kept = full.timings["bvh_rebuilds"]
    assert kept["kept"] > 0 and kept["rebuilt"] >= 2      # at least at each checkpoint
    exact = fit_shape(chair, grid, _fast_small(reuse_faces=0, surface_vertex_cap=0))
    assert full.metrics["chamfer_l1"] <= 1.5 * exact.metrics["chamfer_l1"]
    assert full.metrics["chamfer_l1"] <= 0.8 * full.oracle["chamfer_l1"]
    # killed mid stage 2 and resumed from the checkpoint: the uninterrupted fit's numbers
    interrupt_at(chair, grid, cfg, tmp_path, cfg.iters_stage1 + cfg.checkpoint_every + 3)
    resumed = fit_shape(chair, grid, cfg, workdir=tmp_path)
    assert resumed.resumed_from == cfg.iters_stage1 + cfg.checkpoint_every
    np.testing.assert_allclose(resumed.deform, full.deform, atol=1e-6)
    np.testing.assert_allclose(resumed.color, full.color, atol=1e-6)


def test_fitter_records_its_peak_memory_by_phase(chair, grid):
    res = fit_shape(chair, grid, _fast_small(iters_stage2=2))
    peaks = res.timings["peak_rss_mb"]
    assert list(peaks) == ["targets", "init", "stage1", "stage2", "metrics"]
    assert all(b >= a > 0 for a, b in zip(list(peaks.values()), list(peaks.values())[1:]))
    assert res.timings["marched_faces"] > 0


# ---------------------------------------------------------------------- memory budget
def test_memory_budget_lowers_the_cached_views_and_says_so(chair, grid):
    from tetrapipe.fitting import budget
    from tetrapipe.pipeline.workers import rss_mb

    cfg = _fast_small(views=40, iters_stage1=3, iters_stage2=3)
    roomy = ShapeFitter(chair, grid, dataclasses.replace(cfg, memory_mb=10**6))
    roomy._prepare()
    assert len(roomy.targets.cameras) == 40 and not roomy.warnings
    # room for ~12 views on top of the process and the working set
    tight = int(rss_mb() + budget.work_mb(len(grid.tets))
                + 12.5 * budget.view_mb(cfg.render.resolution))
    res = fit_shape(chair, grid, dataclasses.replace(cfg, memory_mb=tight))
    lowered = [w for w in res.warnings if "cached target views lowered from 40" in w]
    assert lowered and res.timings["memory_budget_mb"] == tight, res.warnings
    n = int(lowered[0].rsplit(" ", 1)[1])
    assert budget.MIN_VIEWS <= n < 40
    assert res.iterations == 6 and np.isfinite(res.metrics["chamfer_l1"])
    # a budget nothing fits in: the floor, not zero
    floor = ShapeFitter(chair, grid, dataclasses.replace(cfg, memory_mb=1))
    floor._prepare()
    assert len(floor.targets.cameras) == budget.MIN_VIEWS


def test_memory_budget_defaults_to_the_workers_address_limit(monkeypatch):
    from tetrapipe.fitting import budget

    monkeypatch.setattr(budget, "address_limit_mb", lambda: 6000)
    assert budget.resolve_budget(None) == 6000 - budget.ADDRESS_RESERVE_MB
    assert budget.resolve_budget(0) is None and budget.resolve_budget(2500) == 2500
    monkeypatch.setattr(budget, "address_limit_mb", lambda: None)
    assert budget.resolve_budget(None) is None
    # 64 views at 256^2 (the fast preset) need 64 x 6 MiB beside the working set
    assert budget.view_mb(256) == pytest.approx(6.0)
    assert budget.views_within(None, 1000, 64, budget.TETS_R128, 256) == 64
    assert budget.views_within(3000, 1000, 64, budget.TETS_R128, 256) == 64
    assert budget.views_within(2050, 1000, 64, budget.TETS_R128, 256) == 33
