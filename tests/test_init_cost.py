"""Issue 28 items 1 and 4: one GT query per fit (winding number, distance, closest point) shared
by the oracle SDF, the parity sign and the colours; the fast winding tree with exact refinement
for large meshes; the metrics' GT side computed once. Every cheaper path is checked against the
old computation (or pinned values it gave)."""
from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from tetrapipe.fitting import oracle, presolve
from tetrapipe.fitting.config import FitConfig
from tetrapipe.fitting.fit import ShapeFitter
from tetrapipe.pipeline import sdf
from tetrapipe.pipeline import surface_metrics as sm
from tetrapipe.pipeline.grid import make_grid
from tetrapipe.pipeline.ingest import load_shape
from tetrapipe.pipeline.marching import marching_tets
from tetrapipe.toydata.toy import sample_mesh_dir


@pytest.fixture(scope="module")
def grid32():
    return make_grid(32)


@pytest.fixture(scope="module")
def shapes(procedural_meshes):
    return {k: load_shape(procedural_meshes[k]) for k in ("car", "airplane")}


@pytest.fixture(autouse=True)
def _fresh_caches():
    oracle.clear_cache()
    sm.clear_cache()
    yield
    oracle.clear_cache()
    sm.clear_cache()


def _old_parity(v, f, p):
    """What presolve.parity_sdf computed before it could take a shared query."""
    w = np.abs(sdf.winding_number(v, f, p, method="exact"))
    d = sdf.unsigned_distance(v, f, p, method="exact")
    return np.where((np.floor(w + 0.5).astype(np.int64) % 2) == 1, -d, d).astype(np.float32)


@pytest.mark.parametrize("name", ["car", "airplane"])
def test_shared_query_gives_both_signs_of_the_separate_computations(shapes, grid32, name):
    """One query: the oracle SDF (|w| > 0.5) and the parity SDF (odd round(|w|)) equal, bit for
    bit, the two separate exact evaluations they replace; so do the colours."""
    s = shapes[name]
    gt = oracle.gt_at_grid(s, grid32)
    want_oracle = sdf.signed_distance(s.vertices, s.faces, grid32.vertices, method="exact")
    np.testing.assert_array_equal(gt.query.signed_distance(), want_oracle)
    np.testing.assert_array_equal(oracle.oracle_sdf(s, grid32), want_oracle.astype(np.float32))
    want_parity = _old_parity(s.vertices, s.faces, grid32.vertices)
    got_parity = presolve.parity_sdf(s.vertices, s.faces, grid32.vertices, query=gt.query)
    np.testing.assert_array_equal(got_parity, want_parity)
    np.testing.assert_array_equal(presolve.parity_sdf(s.vertices, s.faces, grid32.vertices), want_parity)
    np.testing.assert_array_equal(gt.colors, s.color_at_points(grid32.vertices))
    if name == "car":   # the seats enclosed in the body: the two signs really differ there
        assert (gt.query.inside() != gt.query.odd()).sum() > 10


def test_gt_at_grid_is_computed_once_per_shape_and_grid(shapes, grid32, monkeypatch):
    s = shapes["car"]
    calls = []
    real = sdf.query_surface
    monkeypatch.setattr(oracle, "query_surface", lambda *a, **k: calls.append(1) or real(*a, **k))
    a = oracle.gt_at_grid(s, grid32)
    oracle.oracle_sdf(s, grid32)
    oracle.oracle_mesh(s, grid32)
    assert oracle.gt_at_grid(s, grid32) is a and len(calls) == 1
    other = make_grid(16)               # another grid (or shape) object is another entry
    assert len(oracle.gt_at_grid(s, other).colors) == len(other.vertices) and len(calls) == 2


@pytest.mark.parametrize("name", ["car", "airplane"])
def test_oracle_mesh_equals_the_functional_path(shapes, grid32, name):
    """The cached colours and grid marcher give what marching_tets + color_at_points gave."""
    s = shapes[name]
    sd = sdf.signed_distance(s.vertices, s.faces, grid32.vertices).astype(np.float32)
    col = np.asarray(s.color_at_points(grid32.vertices), np.float32)
    with torch.no_grad():
        want = marching_tets(torch.from_numpy(np.asarray(grid32.vertices, np.float32)),
                             torch.from_numpy(np.asarray(grid32.tets, np.int64)),
                             torch.from_numpy(sd), torch.from_numpy(col))
    got = oracle.oracle_mesh(s, grid32)
    for g, w in zip(got, want):
        np.testing.assert_array_equal(g, w.numpy())


def _fast_vs_exact(v, f, p):
    we = sdf.winding_number(v, f, p, method="exact")
    wf = sdf.winding_number(v, f, p, method="fast")
    return we, wf


@pytest.mark.parametrize("mesh", ["bunny10k_textured.obj", "airplane.obj"])
def test_fast_winding_agrees_with_exact_on_bundled_meshes(mesh):
    """The Barnes-Hut tree against the exact hierarchy at the grid vertices (R=48): no
    inside/outside flip, |w_fast - w_exact| within a quarter of the refinement margin (the
    bench measured <= 0.0063 at R=128 on the bundled and toy meshes)."""
    m = trimesh.load(sample_mesh_dir() / mesh, force="mesh", process=False)
    v = np.asarray(m.vertices, np.float64)
    v = (v - (v.max(0) + v.min(0)) / 2) * (1.9 / (v.max(0) - v.min(0)).max())
    p = make_grid(48).vertices
    we, wf = _fast_vs_exact(v, np.asarray(m.faces), p)
    assert np.mean((np.abs(we) > 0.5) != (np.abs(wf) > 0.5)) == 0.0
    assert np.abs(wf - we).max() < sdf.REFINE_MARGIN / 4
    assert (np.abs(we) > 0.5).sum() > 100      # the grid does see the inside


def test_auto_refinement_gives_exact_decisions(shapes, grid32, monkeypatch):
    """With the fast tree forced (threshold 1 face) and its values pushed 0.9x the margin
    towards the nearest half-integer (the worst error below the margin), "auto" still takes
    every decision (inside, parity) the exact winding takes."""
    s = shapes["car"]
    pts, _, nrm = s.sample_surface(3000, seed=0)
    off = np.random.default_rng(0).uniform(-0.02, 0.02, (len(pts), 1))
    p = np.concatenate([np.asarray(grid32.vertices, np.float64), pts + off * nrm])
    exact = sdf.query_surface(s.vertices, s.faces, p, method="exact")

    push = 0.9 * sdf.REFINE_MARGIN

    def pushed(v, f, q):
        w = np.asarray(sdf._igl.winding_number(v, f, q))
        a = np.abs(w)
        towards = np.sign(np.floor(a) + 0.5 - a) * np.sign(w)     # |w| moves to k + 1/2
        return w + push * towards

    a = np.abs(exact.winding)
    assert (np.abs(a - np.floor(a) - 0.5) < push).sum() > 20   # points near a decision
    monkeypatch.setattr(sdf, "FAST_WINDING_MIN_FACES", 1)
    monkeypatch.setattr(sdf._igl, "fast_winding_number", pushed)
    auto = sdf.query_surface(s.vertices, s.faces, p)
    assert auto.method == "fast+refine"
    np.testing.assert_array_equal(auto.inside(), exact.inside())
    np.testing.assert_array_equal(auto.odd(), exact.odd())
    np.testing.assert_array_equal(auto.signed_distance(), exact.signed_distance())
    np.testing.assert_array_equal(auto.distance, exact.distance)
    assert not np.array_equal(auto.winding, exact.winding)   # elsewhere the values are the fast ones
    # without the refinement the same error flips decisions (so the test can fail)
    monkeypatch.setattr(sdf, "REFINE_MARGIN", 0.0)
    monkeypatch.setattr(sdf, "NEAR_SURFACE", -1.0)
    raw = sdf.query_surface(s.vertices, s.faces, p)
    assert ((raw.inside() != exact.inside()) | (raw.odd() != exact.odd())).sum() > 10


def test_auto_resolves_by_face_count(monkeypatch):
    assert sdf.auto_method(sdf.FAST_WINDING_MIN_FACES - 1) == "exact"
    assert sdf.auto_method(sdf.FAST_WINDING_MIN_FACES) == "fast+refine"
    box = trimesh.creation.box()
    q = sdf.query_surface(box.vertices, box.faces, np.zeros((1, 3)))
    assert q.method == "exact" and q.inside()[0]
    with pytest.raises(ValueError):
        sdf.query_surface(box.vertices, box.faces, np.zeros((1, 3)), method="magic")


def test_open_faces_auto_equals_exact(shapes, monkeypatch):
    """The open-sheet test on the car (an open windshield) with the fast tree forced."""
    s = shapes["car"]
    eps = 0.25 * 2 / 32
    want = presolve.open_faces(s.vertices, s.faces, eps)
    monkeypatch.setattr(sdf, "FAST_WINDING_MIN_FACES", 1)
    got = presolve.open_faces(s.vertices, s.faces, eps, method="auto")
    np.testing.assert_array_equal(got, want)
    assert want.any() and not want.all()


def test_init_state_equals_the_old_computation(shapes):
    """The fast preset's start (parity sign, open band, colours, oracle SDF) at R=16 against
    the functions it used to call one by one."""
    s = shapes["car"]
    grid = make_grid(16)
    cfg = FitConfig.fast(resolution=16, views=1, heldout_views=1)
    fitter = ShapeFitter(s, grid, cfg)
    fitter.outside = torch.from_numpy(np.zeros(len(grid.vertices), bool))   # no _prepare needed
    st = fitter._init_state()
    h = float(grid.spacing)
    want_oracle = sdf.signed_distance(s.vertices, s.faces, grid.vertices).astype(np.float32)
    want, _ = presolve.open_band_sdf(s.vertices, s.faces, grid.vertices,
                                     _old_parity(s.vertices, s.faces, grid.vertices),
                                     tau=cfg.open_band * h, eps=0.25 * h)
    np.testing.assert_array_equal(fitter.oracle_sdf, want_oracle)
    np.testing.assert_array_equal(st.sdf.detach().numpy(), want)
    np.testing.assert_array_equal(st.color.detach().numpy(),
                                  np.clip(s.color_at_points(grid.vertices), 0, 1))
    assert fitter.timings["init_winding"] == sdf.auto_method(len(s.faces))


# pinned with the code before the GT-side cache (commit 4fb7853): same meshes in, same numbers out
_PINNED = {"chamfer_l1": 0.007182404106518702, "chamfer_l2": 8.192921308739734e-05,
           "fscore_0.01": 0.7407657898286794, "fscore_0.02": 0.970720230737536,
           "fscore_half_h": 0.998198557403326, "fscore_h": 1.0,
           "normal_consistency": 0.9669821101567739, "components": 1, "gt_components": 1}


def _pin_meshes():
    gt = trimesh.creation.icosphere(subdivisions=3, radius=0.6)
    rng = np.random.default_rng(0)
    pv = gt.vertices * (1 + 0.02 * rng.standard_normal((len(gt.vertices), 1)))
    pf = gt.faces[rng.permutation(len(gt.faces))[:1100]]
    return pv, pf, gt.vertices, gt.faces


def test_surface_metrics_match_pinned_values_cold_and_cached():
    pv, pf, gv, gf = _pin_meshes()
    for _ in range(2):      # the first call builds the GT side, the second reads the cache
        got = sm.surface_metrics(pv, pf, gv, gf, 2 / 32, n_samples=5000, seed=3)
        assert got == _PINNED
    assert len(sm._GT_CACHE) == 1


def test_surface_metrics_cache_follows_the_gt_content():
    """Another GT in the same arrays (edited in place) or another seed is another entry."""
    pv, pf, gv, gf = _pin_meshes()
    gv = np.array(gv)
    a = sm.surface_metrics(pv, pf, gv, gf, 2 / 32, n_samples=5000, seed=3)
    gv *= 1.05
    b = sm.surface_metrics(pv, pf, gv, gf, 2 / 32, n_samples=5000, seed=3)
    sm.clear_cache()
    assert b == sm.surface_metrics(pv, pf, gv, gf, 2 / 32, n_samples=5000, seed=3)
    assert a["chamfer_l1"] != b["chamfer_l1"]
    c = sm.surface_metrics(pv, pf, gv, gf, 2 / 32, n_samples=5000, seed=4)
    assert c != b


def test_triangle_index_equals_point_mesh_distance():
    """The cached GT tree answers exactly what a fresh libigl query does."""
    _, _, gv, gf = _pin_meshes()
    pts = np.random.default_rng(1).uniform(-1, 1, (3000, 3))
    d0, i0 = sm.point_mesh_distance(pts, gv, gf)
    d1, i1, _ = sm.TriangleIndex(gv, gf).query(pts)
    np.testing.assert_array_equal(d0, d1)
    np.testing.assert_array_equal(i0, i1)


def test_degenerate_gt_still_raises():
    v = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0]], float)
    f = np.array([[0, 1, 2]])
    for _ in range(2):   # also when the degenerate GT side comes from the cache
        with pytest.raises(sm.ShapeError) as e:
            sm.surface_metrics(v, f, v, f, 0.1, n_samples=10, path="gt.obj")
        assert e.value.reason == "degenerate"
