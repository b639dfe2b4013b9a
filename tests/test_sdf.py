"""Winding number, inside/outside and signed distance against analytic and brute-force references."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial import ConvexHull

from tetrapipe.pipeline import sdf
from tetrapipe.pipeline.errors import ShapeError

R = 0.6


@pytest.fixture(scope="module")
def sphere():
    m = trimesh.creation.icosphere(subdivisions=4, radius=R)
    return np.asarray(m.vertices), np.asarray(m.faces)


def _inradius(v, f):
    """Smallest distance from the origin to a face plane of a polyhedron around the origin."""
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return np.abs(np.einsum("fi,fi->f", n, v[f[:, 0]])).min()


def _radial_points(rng, n, r_lo, r_hi):
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return d * rng.uniform(r_lo, r_hi, (n, 1))


def _box_sdf(p, half):
    """Exact signed distance of an axis-aligned box centred at 0 with half-extents `half`."""
    q = np.abs(p) - half
    return np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(axis=1), 0.0)


@pytest.mark.parametrize("method", sdf.METHODS)
def test_closed_sphere_winding(sphere, method):
    v, f = sphere
    rng = np.random.default_rng(0)
    pin = _radial_points(rng, 300, 0.0, 0.9 * R)
    pout = np.concatenate([_radial_points(rng, 300, 1.1 * R, 3.0), rng.uniform(-1, 1, (200, 3)) + 2.5])
    w_in = sdf.winding_number(v, f, pin, method=method)
    w_out = sdf.winding_number(v, f, pout, method=method)
    tol = 1e-2 if method == "fast" else 1e-9
    assert np.abs(w_in - 1.0).max() < tol
    assert np.abs(w_out).max() < tol
    assert sdf.inside(v, f, pin, method=method).all()
    assert not sdf.inside(v, f, pout, method=method).any()


def test_sphere_with_hole_is_still_inside(sphere):
    v, f = sphere
    cos_t = 0.7
    keep = ~(v[f][:, :, 2] > cos_t * R).all(axis=1)  # punch a polar cap out
    f_open = f[keep]
    assert len(f_open) < len(f)
    # The missing cap subtends 2 pi (1 - cos t) at the centre: w(0) = (1 + cos t) / 2 analytically.
    w0 = sdf.winding_number(v, f_open, np.zeros((1, 3)))[0]
    assert w0 == pytest.approx((1 + cos_t) / 2, abs=0.02)
    rng = np.random.default_rng(1)
    deep = _radial_points(rng, 500, 0.0, 0.5 * R)
    w = sdf.winding_number(v, f_open, deep)
    assert (w > 0.5).all() and (w < 1.0).all()
    assert sdf.inside(v, f_open, deep).all()
    far = _radial_points(rng, 200, 2.0 * R, 4.0 * R)
    assert not sdf.inside(v, f_open, far).any()


def test_triangle_soup_of_overlapping_boxes():
    a = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    b = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    b.apply_translation((0.5, 0.0, 0.0))
    # A soup: every triangle has its own three vertices, nothing shared, boxes interpenetrate.
    tri = np.concatenate([a.vertices[a.faces], b.vertices[b.faces]])
    v = tri.reshape(-1, 3)
    f = np.arange(len(v)).reshape(-1, 3)
    pts = np.array([[-0.3, 0.0, 0.0],   # only in a
                    [0.25, 0.1, -0.2],  # in both
                    [0.8, -0.2, 0.3],   # only in b
                    [1.5, 0.0, 0.0],    # outside
                    [0.0, 0.9, 0.0]])   # outside
    w = sdf.winding_number(v, f, pts)
    np.testing.assert_allclose(w, [1.0, 2.0, 1.0, 0.0, 0.0], atol=1e-9)
    np.testing.assert_array_equal(sdf.inside(v, f, pts), [True, True, True, False, False])
    np.testing.assert_allclose(sdf.winding_number(v, f, pts, method="numpy"), w, atol=1e-9)


def test_inverted_orientation_gives_minus_one(sphere):
    v, f = sphere
    f_inv = f[:, ::-1]
    pts = np.concatenate([_radial_points(np.random.default_rng(2), 100, 0, 0.8 * R),
                          [[0.0, 0.0, 2.0]]])
    for method in sdf.METHODS:
        w = sdf.winding_number(v, f_inv, pts, method=method)
        np.testing.assert_allclose(w[:-1], -1.0, atol=1e-2)
        assert abs(w[-1]) < 1e-2
        # |w| is used for the inside test, so the sign of the distance is unchanged.
        assert sdf.inside(v, f_inv, pts, method=method)[:-1].all()
    np.testing.assert_allclose(sdf.signed_distance(v, f_inv, pts), sdf.signed_distance(v, f, pts))


def test_signed_distance_sphere_vs_analytic(sphere):
    v, f = sphere
    rng = np.random.default_rng(3)
    pts = np.concatenate([_radial_points(rng, 400, 0.0, 0.95 * R), _radial_points(rng, 400, 1.05 * R, 2.0)])
    s = sdf.signed_distance(v, f, pts)
    exact = np.linalg.norm(pts, axis=1) - R
    assert (np.sign(s) == np.sign(exact)).all()
    # The polyhedron lies between the inscribed radius r_in and R: |s - (|p| - R)| <= R - r_in.
    gap = R - _inradius(v, f)
    assert gap < 0.01
    assert np.abs(s - exact).max() <= gap + 1e-12
    assert np.abs(s - exact).max() > 0.0  # it is the polyhedron's distance, not the ideal sphere's


@pytest.mark.parametrize("method", ["exact", "numpy"])
def test_signed_distance_box_is_exact(method):
    half = np.array([0.5, 0.3, 0.2])
    box = trimesh.creation.box(extents=2 * half)
    rng = np.random.default_rng(4)
    pts = rng.uniform(-1.0, 1.0, (1500, 3))
    s = sdf.signed_distance(box.vertices, box.faces, pts, method=method)
    np.testing.assert_allclose(s, _box_sdf(pts, half), atol=1e-12)


def test_convex_hull_inside_matches_halfspaces():
    """An independent exact inside test: a convex polytope's half-space inequalities."""
    rng = np.random.default_rng(5)
    hull = ConvexHull(rng.normal(size=(60, 3)))
    m = trimesh.Trimesh(hull.points, hull.simplices, process=False)
    trimesh.repair.fix_normals(m)
    pts = rng.uniform(-2.5, 2.5, (3000, 3))
    margin = pts @ hull.equations[:, :3].T + hull.equations[:, 3]  # <= 0 inside every face
    clear = np.abs(margin).min(axis=1) > 1e-6
    ref = (margin <= 0).all(axis=1)
    got = sdf.inside(m.vertices, m.faces, pts)
    np.testing.assert_array_equal(got[clear], ref[clear])
    assert ref.sum() > 100 and (~ref).sum() > 100


def test_backends_agree_on_open_bumpy_mesh():
    """libigl exact, libigl fast and the numpy brute force on an open, irregular mesh."""
    rng = np.random.default_rng(6)
    m = trimesh.creation.icosphere(subdivisions=2, radius=0.7)
    v = m.vertices * rng.uniform(0.8, 1.2, (len(m.vertices), 1))  # bumpy, non-convex
    f = m.faces[rng.permutation(len(m.faces))[: int(0.85 * len(m.faces))]]  # many holes
    pts = rng.uniform(-1, 1, (700, 3))
    w_exact = sdf.winding_number(v, f, pts, method="exact")
    w_numpy = sdf.winding_number(v, f, pts, method="numpy")
    w_fast = sdf.winding_number(v, f, pts, method="fast")
    np.testing.assert_allclose(w_exact, w_numpy, atol=1e-10)
    assert np.abs(w_fast - w_exact).max() < 2e-2
    assert w_exact.min() < 0.3 and w_exact.max() > 0.7  # the points do see both sides

    d_exact = sdf.unsigned_distance(v, f, pts, method="exact")
    d_numpy = sdf.unsigned_distance(v, f, pts, method="numpy")
    _, d_tm, _ = trimesh.proximity.closest_point(trimesh.Trimesh(v, f, process=False), pts)
    np.testing.assert_allclose(d_exact, d_numpy, atol=1e-12)
    np.testing.assert_allclose(d_numpy, d_tm, atol=1e-7)


def test_point_triangle_distance_regions():
    """One triangle: the face, edge and vertex Voronoi regions have closed-form distances."""
    v = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    f = np.array([[0, 1, 2]])
    pts = np.array([[0.2, 0.2, 0.5],    # above the face
                    [0.5, -0.4, 0.3],   # beside edge 0-1
                    [-0.3, -0.4, 0.0],  # beyond vertex 0
                    [1.0, 1.0, 0.0],    # beside the hypotenuse
                    [2.0, 0.0, 1.0]])   # beyond vertex 1
    ref = [0.5, 0.5, 0.5, np.sqrt(0.5), np.sqrt(2.0)]
    for method in ("exact", "numpy"):
        np.testing.assert_allclose(sdf.unsigned_distance(v, f, pts, method=method), ref, atol=1e-12)
    # A degenerate (zero-area) triangle is its longest edge.
    fd = np.array([[0, 1, 1]])
    np.testing.assert_allclose(sdf.unsigned_distance(v, fd, [[0.5, 0.5, 0.0]], method="numpy"), [0.5])
    np.testing.assert_allclose(sdf.winding_number(v, fd, [[0.5, 0.5, 0.3]], method="numpy"), [0.0])


def test_chunking_matches_unchunked(monkeypatch, sphere):
    v, f = sphere
    pts = np.random.default_rng(7).uniform(-1, 1, (50, 3))
    w1 = sdf.winding_number(v, f, pts, method="numpy")
    d1 = sdf.unsigned_distance(v, f, pts, method="numpy")
    monkeypatch.setattr(sdf, "_PAIRS_PER_CHUNK", 1)  # one point per chunk
    np.testing.assert_array_equal(sdf.winding_number(v, f, pts, method="numpy"), w1)
    np.testing.assert_array_equal(sdf.unsigned_distance(v, f, pts, method="numpy"), d1)


def test_empty_points_and_bad_input(sphere):
    v, f = sphere
    for fn in (sdf.winding_number, sdf.signed_distance, sdf.unsigned_distance, sdf.inside):
        assert fn(v, f, np.zeros((0, 3))).shape == (0,)
    cases = [
        (np.zeros((0, 3)), f, "empty"),
        (v, np.zeros((0, 3), dtype=int), "no_faces"),
        (np.where(np.arange(len(v))[:, None] == 3, np.nan, v), f, "non_finite"),
        (v, f + len(v), "unreadable"),
        (v[:, :2], f, "unreadable"),
        (v, f.astype(float), "unreadable"),
    ]
    for vv, ff, reason in cases:
        with pytest.raises(ShapeError) as e:
            sdf.winding_number(vv, ff, np.zeros((1, 3)), path="shape.obj")
        assert e.value.reason == reason and "shape.obj" in str(e.value)
    with pytest.raises(ValueError):
        sdf.winding_number(v, f, np.zeros((4, 2)))
    with pytest.raises(ValueError):
        sdf.winding_number(v, f, np.zeros((1, 3)), method="magic")
