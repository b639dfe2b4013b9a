"""Surface and image metrics against analytic values and brute-force references."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import trimesh

from tetrapipe.pipeline import surface_metrics as sm
from tetrapipe.pipeline.errors import ShapeError


@pytest.fixture(scope="module")
def sphere():
    m = trimesh.creation.icosphere(subdivisions=5, radius=0.5)
    return np.asarray(m.vertices), np.asarray(m.faces)


def _json_clean(d):
    return json.loads(json.dumps(d, allow_nan=False)) == d


def test_identical_meshes_score_exactly_zero_and_one(sphere):
    """Exact point-to-triangle distances: no sampling floor (version 1 had ~0.0046 here)."""
    v, f = sphere
    m = sm.surface_metrics(v, f, v, f, h=2 / 128, n_samples=100_000, seed=0)
    assert tuple(m) == sm.SURFACE_METRIC_KEYS and _json_clean(m)
    assert m["chamfer_l1"] < 1e-9 and m["chamfer_l2"] < 1e-17
    for k in ("fscore_0.01", "fscore_0.02", "fscore_half_h", "fscore_h"):
        assert m[k] == 1.0
    assert m["normal_consistency"] == pytest.approx(1.0, abs=1e-9)
    assert m["components"] == m["gt_components"] == 1


def test_shifted_copy_scores_d_times_mean_abs_normal_component():
    """A closed cube shifted by d along x: the x faces (1/3 of the area) are d away, the
    others lie on the original's planes, so chamfer_l1 -> d * mean|n.x| = d / 3, up to the
    overhanging strips of width d (O(d^2))."""
    box = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    v, f = np.asarray(box.vertices), np.asarray(box.faces)
    sub_v, sub_f = trimesh.remesh.subdivide_to_size(v, f, max_edge=0.05)
    d = 0.004
    m = sm.surface_metrics(sub_v + [d, 0, 0], sub_f, sub_v, sub_f, h=2 / 128, n_samples=60_000, seed=1)
    assert m["chamfer_l1"] == pytest.approx(d / 3, rel=0.03)
    # an open plane shifted along its normal: every distance is exactly d
    plane_v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    plane_f = np.array([[0, 1, 2], [0, 2, 3]])
    m = sm.surface_metrics(plane_v + [0, 0, d], plane_f, plane_v, plane_f, h=0.05, n_samples=5_000)
    assert m["chamfer_l1"] == pytest.approx(d, rel=1e-9)
    assert m["chamfer_l2"] == pytest.approx(d ** 2, rel=1e-9)
    assert m["fscore_0.01"] == 1.0 and m["normal_consistency"] == pytest.approx(1.0)


def test_sphere_against_its_analytic_radius():
    """A coarse faceted sphere against a fine one of radius r: from the faceted side the
    distance is r - |p| (analytic, up to the fine mesh's own <= 5e-5 chord error); the other
    direction is checked against brute-force point-triangle distances."""
    r = 0.5
    coarse = trimesh.creation.icosphere(subdivisions=2, radius=r)
    fine = trimesh.creation.icosphere(subdivisions=6, radius=r)
    pv, pf = np.asarray(coarse.vertices), np.asarray(coarse.faces)
    gv, gf = np.asarray(fine.vertices), np.asarray(fine.faces)
    p_pts, _ = sm.sample_surface(pv, pf, 20_000, seed=0)
    d_pg, _ = sm.point_mesh_distance(p_pts, gv, gf)
    np.testing.assert_allclose(d_pg, r - np.linalg.norm(p_pts, axis=1), atol=5e-5)
    from tetrapipe.pipeline.sdf import _sq_distance_numpy
    g_pts, _ = sm.sample_surface(gv, gf, 2_000, seed=1)
    d_gp, _ = sm.point_mesh_distance(g_pts, pv, pf)
    np.testing.assert_allclose(d_gp, np.sqrt(_sq_distance_numpy(pv, pf, g_pts)[0]), atol=1e-12)
    # the whole metric against those two independent references
    n = 20_000
    m = sm.surface_metrics(pv, pf, gv, gf, h=0.05, n_samples=n, seed=3)
    pred_seq, gt_seq = np.random.SeedSequence(3).spawn(2)
    a, _ = sm.sample_surface(pv, pf, n, pred_seq)
    b, _ = sm.sample_surface(gv, gf, n, gt_seq)
    ref_pg = r - np.linalg.norm(a, axis=1)
    ref_gp = np.sqrt(_sq_distance_numpy(pv, pf, b)[0])
    assert m["chamfer_l1"] == pytest.approx(0.5 * (ref_pg.mean() + ref_gp.mean()), abs=5e-5)
    assert 0.002 < m["chamfer_l1"] < 0.01   # the coarse sphere's facets are really that far


def test_offset_spheres_match_analytic_distance(sphere):
    v, f = sphere
    d = 0.03
    scaled = v * (0.5 + d) / 0.5
    m = sm.surface_metrics(scaled, f, v, f, h=0.08, n_samples=50_000, seed=1)
    # Concentric spheres: every nearest point is radial, at distance d (less the chords').
    assert m["chamfer_l1"] == pytest.approx(d, abs=2e-4)
    assert m["chamfer_l2"] == pytest.approx(d ** 2, rel=0.02)
    assert m["fscore_0.01"] == 0.0 and m["fscore_0.02"] == 0.0  # t < d
    assert m["fscore_half_h"] == 1.0 and m["fscore_h"] == 1.0   # t = 0.04, 0.08 > d
    assert m["normal_consistency"] > 0.99


def test_fscore_counts_precision_and_recall_separately():
    """A prediction that covers half the GT: precision 1, recall 1/2, F = 2/3."""
    gt = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    plane_v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    plane_f = np.array([[0, 1, 2], [0, 2, 3]])
    gt_v = np.concatenate([plane_v, plane_v + [5.0, 0.0, 0.0]])
    gt_f = np.concatenate([plane_f, plane_f + 4])
    m = sm.surface_metrics(plane_v, plane_f, gt_v, gt_f, h=0.05, n_samples=40_000, seed=2)
    assert m["fscore_h"] == pytest.approx(2 / 3, abs=0.01)
    assert m["components"] == 1 and m["gt_components"] == 2
    assert gt.is_watertight  # the fixture itself is sane


def test_normal_consistency_of_tilted_planes_is_cos():
    theta = np.deg2rad(60.0)
    v = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], float)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    rot = np.array([[1, 0, 0], [0, np.cos(theta), -np.sin(theta)], [0, np.sin(theta), np.cos(theta)]])
    m = sm.surface_metrics(v @ rot.T, f, v, f[:, ::-1], h=0.05, n_samples=5_000, seed=0)
    # Every pair of normals meets at 60 degrees whichever neighbour is found; orientation is ignored.
    assert m["normal_consistency"] == pytest.approx(np.cos(theta), abs=1e-12)


def test_cloud_metrics_match_all_pairs_brute_force():
    rng = np.random.default_rng(3)
    p = rng.normal(size=(300, 3)) * 0.3
    g = rng.normal(size=(200, 3)) * 0.3 + 0.05
    pn = rng.normal(size=(300, 3))
    gn = rng.normal(size=(200, 3))
    pn /= np.linalg.norm(pn, axis=1, keepdims=True)
    gn /= np.linalg.norm(gn, axis=1, keepdims=True)
    thresholds = (0.05, 0.1, 0.2)
    l1, l2, fs, nc = sm.cloud_metrics(p, pn, g, gn, thresholds)

    dist = np.sqrt(((p[:, None, :] - g[None, :, :]) ** 2).sum(-1))  # (300, 200)
    d_pg, d_gp = dist.min(1), dist.min(0)
    assert l1 == pytest.approx(0.5 * (d_pg.mean() + d_gp.mean()), rel=1e-12)
    assert l2 == pytest.approx(0.5 * ((d_pg ** 2).mean() + (d_gp ** 2).mean()), rel=1e-12)
    for t, got in zip(thresholds, fs):
        pr, rc = (d_pg < t).mean(), (d_gp < t).mean()
        assert got == pytest.approx(2 * pr * rc / (pr + rc), rel=1e-12)
    ref_nc = 0.5 * (np.abs((pn * gn[dist.argmin(1)]).sum(1)).mean()
                    + np.abs((gn * pn[dist.argmin(0)]).sum(1)).mean())
    assert nc == pytest.approx(ref_nc, rel=1e-12)


def test_components_of_boxes_and_soups():
    a = trimesh.creation.box(extents=(1, 1, 1))
    b = trimesh.creation.box(extents=(1, 1, 1))
    b.apply_translation((3, 0, 0))
    v = np.concatenate([a.vertices, b.vertices])
    f = np.concatenate([a.faces, b.faces + len(a.vertices)])
    assert sm.mesh_components(v, f) == 2
    soup_v = v[f].reshape(-1, 3)  # every triangle on its own vertices
    soup_f = np.arange(len(soup_v)).reshape(-1, 3)
    assert sm.mesh_components(soup_v, soup_f) == 2
    # Boxes touching at one corner share a vertex after merging: one component.
    c = trimesh.creation.box(extents=(1, 1, 1))
    c.apply_translation((1, 1, 1))
    tv = np.concatenate([a.vertices, c.vertices])[np.concatenate([a.faces, c.faces + 8])].reshape(-1, 3)
    assert sm.mesh_components(tv, np.arange(len(tv)).reshape(-1, 3)) == 1
    # Unreferenced vertices do not count; no faces means no components.
    assert sm.mesh_components(np.concatenate([v, [[9.0, 9.0, 9.0]]]), f) == 2
    assert sm.mesh_components(v, np.zeros((0, 3), int)) == 0
    m = sm.surface_metrics(soup_v, soup_f, a.vertices, a.faces, h=0.05, n_samples=2_000)
    assert m["components"] == 2 and m["gt_components"] == 1


def test_sampling_is_area_weighted_uniform_and_deterministic():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [2, 0, 1], [5, 0, 1], [2, 2, 1], [7, 7, 7]], float)
    f = np.array([[0, 1, 2], [3, 4, 5], [6, 6, 6]])  # areas 0.5, 3.0 and a degenerate one
    n = 200_000
    p, nrm = sm.sample_surface(v, f, n, seed=4)
    on_second = np.abs(p[:, 2] - 1.0) < 1e-9
    frac = on_second.mean()
    expect = 3.0 / 3.5
    assert abs(frac - expect) < 4 * np.sqrt(expect * (1 - expect) / n)
    assert not (p == 7.0).all(axis=1).any()  # the zero-area face is never picked
    # Uniform inside a triangle: the sample mean is the centroid.
    np.testing.assert_allclose(p[on_second].mean(0), v[3:6].mean(0), atol=0.01)
    first = p[~on_second]
    assert (first[:, :2] >= 0).all() and (first[:, :2].sum(1) <= 1 + 1e-12).all()
    np.testing.assert_allclose(np.abs(nrm), np.tile([0, 0, 1.0], (n, 1)))
    p2, _ = sm.sample_surface(v, f, n, seed=4)
    p3, _ = sm.sample_surface(v, f, n, seed=5)
    np.testing.assert_array_equal(p, p2)
    assert not np.array_equal(p, p3)


def test_surface_metrics_deterministic_for_seed(sphere):
    v, f = sphere
    w = v * 1.01
    a = sm.surface_metrics(w, f, v, f, h=0.05, n_samples=5_000, seed=7)
    assert a == sm.surface_metrics(w, f, v, f, h=0.05, n_samples=5_000, seed=7)
    assert a != sm.surface_metrics(w, f, v, f, h=0.05, n_samples=5_000, seed=8)


def test_empty_prediction_gets_worst_values_without_raising(sphere):
    v, f = sphere
    nan_v = np.full((3, 3), np.nan)
    flat_v = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0]], float)  # collinear: zero area
    for pv, pf in [(np.zeros((0, 3)), np.zeros((0, 3), int)),
                   (v, np.zeros((0, 3), int)),
                   (nan_v, np.array([[0, 1, 2]])),
                   (flat_v, np.array([[0, 1, 2]])),
                   ([], [])]:
        m = sm.surface_metrics(pv, pf, v, f, h=0.05, n_samples=1_000)
        assert tuple(m) == sm.SURFACE_METRIC_KEYS and _json_clean(m)
        assert m["chamfer_l1"] == sm.EMPTY_DISTANCE and m["chamfer_l2"] == sm.EMPTY_DISTANCE ** 2
        assert all(m[k] == 0.0 for k in ("fscore_0.01", "fscore_0.02", "fscore_half_h", "fscore_h"))
        assert m["normal_consistency"] == 0.0 and m["gt_components"] == 1
    assert sm.surface_metrics(flat_v, [[0, 1, 2]], v, f, h=0.05, n_samples=100)["components"] == 1


def test_nan_faces_are_dropped_not_fatal(sphere):
    v, f = sphere
    pv = np.concatenate([v, [[np.nan, 0.0, 0.0]]])
    pf = np.concatenate([f, [[0, 1, len(v)]]])
    clean = sm.surface_metrics(v, f, v, f, h=0.05, n_samples=2_000, seed=3)
    assert sm.surface_metrics(pv, pf, v, f, h=0.05, n_samples=2_000, seed=3) == clean


def test_bad_ground_truth_raises_shape_error(sphere):
    v, f = sphere
    with pytest.raises(ShapeError) as e:
        sm.surface_metrics(v, f, v, np.zeros((0, 3), int), h=0.05, n_samples=100, path="gt.obj")
    assert e.value.reason == "degenerate" and "gt.obj" in str(e.value)
    with pytest.raises(ShapeError) as e:
        sm.surface_metrics(v, f + len(v), v, f, h=0.05, n_samples=100)
    assert e.value.reason == "unreadable"
    with pytest.raises(ValueError):
        sm.surface_metrics(v, f, v, f, h=0.05, n_samples=0)


def _views(b=2, hw=32):
    """A (pred, target) pair of blank first-layer renders."""
    return tuple({"mask": np.zeros((b, hw, hw)), "depth": np.zeros((b, hw, hw)),
                  "color": np.zeros((b, hw, hw, 3))} for _ in range(2))


def _im(pred, tgt):
    return sm.image_metrics(pred["mask"], pred["depth"], pred["color"],
                            tgt["mask"], tgt["depth"], tgt["color"])


def test_iou_of_offset_squares_is_analytic():
    pred, tgt = _views(b=2, hw=64)
    s, dx, dy = 20, 5, 8
    pred["mask"][:, 10:10 + s, 10:10 + s] = 1.0
    tgt["mask"][:, 10 + dy:10 + dy + s, 10 + dx:10 + dx + s] = 1.0
    inter = (s - dx) * (s - dy)
    out = _im(pred, tgt)
    assert tuple(out) == sm.IMAGE_METRIC_KEYS
    assert out["silhouette_iou"] == pytest.approx(inter / (2 * s * s - inter), rel=1e-12)
    # Pooled over views, not averaged per view: an empty second pred view changes the ratio so.
    pred["mask"][1] = 0.0
    assert _im(pred, tgt)["silhouette_iou"] == pytest.approx(
        inter / (2 * s * s - inter + s * s), rel=1e-12)


def test_depth_l1_only_where_both_masks_are_set():
    pred, tgt = _views()
    pred["mask"][:, :, :20] = 1.0
    tgt["mask"][:, :, 10:] = 1.0
    tgt["depth"][:] = 1.5
    pred["depth"][:] = 1.5
    pred["depth"][:, :, 10:20] = 1.75  # overlap: |diff| 0.25
    pred["depth"][:, :, :10] = 99.0    # only in pred: ignored
    assert _im(pred, tgt)["depth_l1"] == pytest.approx(0.25)
    pred["mask"][:] = 0.0
    assert _im(pred, tgt)["depth_l1"] == sm.EMPTY_DISTANCE


def test_psnr_matches_formula_over_both_masks():
    pred, tgt = _views(b=3, hw=40)
    rng = np.random.default_rng(5)
    tgt["mask"][:, 5:30, 8:35] = 1.0
    pred["mask"][:, 5:30, 8:38] = 1.0   # pred-only pixels do not count either
    tgt["color"][:] = rng.uniform(0.2, 0.8, tgt["color"].shape)
    sigma = 0.05
    pred["color"] = tgt["color"] + sigma * rng.choice([-1.0, 1.0], tgt["color"].shape)  # MSE = sigma^2
    outside = tgt["mask"] < 0.5
    pred["color"][outside] = 1.0 - tgt["color"][outside]  # errors off the GT mask do not count
    out = _im(pred, tgt)
    assert out["color_psnr"] == pytest.approx(10 * np.log10(1 / sigma ** 2), abs=1e-9)
    pred["mask"][:, 5:30, 8:12] = 0.0   # GT-only pixels (missed by the fit) do not count
    out = _im(pred, tgt)
    assert out["color_psnr"] == pytest.approx(10 * np.log10(1 / sigma ** 2), abs=1e-9)
    assert _im(tgt, tgt)["color_psnr"] == sm.MAX_PSNR
    tgt["mask"][:] = 0.0
    pred["mask"][:] = 0.0
    empty = _im(pred, tgt)   # no pixel in both masks
    assert empty["color_psnr"] == 0.0 and empty["silhouette_iou"] == 1.0 and _json_clean(empty)


def test_image_metrics_take_torch_tensors():
    pred, tgt = _views()
    pred["mask"][:, 4:20, 4:20] = 1.0
    tgt["mask"][:, 6:22, 6:22] = 1.0
    pred["depth"][:] = 0.3
    pred["color"][..., 0] = 0.5
    ref = _im(pred, tgt)
    as_t = [{k: torch.tensor(x, dtype=torch.float32, requires_grad=(k == "color")) for k, x in d.items()}
            for d in (pred, tgt)]
    got = _im(*as_t)
    for k in sm.IMAGE_METRIC_KEYS:
        assert got[k] == pytest.approx(ref[k], rel=1e-6)
    with pytest.raises(ValueError):
        _im(pred, {**tgt, "color": tgt["color"][..., :2]})
    with pytest.raises(ValueError):
        _im(pred, {**tgt, "depth": tgt["depth"][:1]})


def test_largest_component_share_is_the_area_fraction_of_the_biggest_piece():
    from tetrapipe.pipeline.surface_metrics import largest_component_share, mesh_components

    tri = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)       # area 0.5
    big = tri * np.sqrt(3.0) + [5, 0, 0]                             # area 1.5, disjoint
    v = np.concatenate([tri, big])
    f = np.array([[0, 1, 2], [3, 4, 5]])
    assert mesh_components(v, f) == 2
    assert largest_component_share(v, f) == pytest.approx(0.75)
    # the same two triangles sharing an edge are one piece
    quad = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], float)
    assert largest_component_share(quad, np.array([[0, 1, 2], [1, 3, 2]])) == pytest.approx(1.0)
    assert largest_component_share(np.zeros((0, 3)), np.zeros((0, 3), int)) == 0.0
