"""Marching tets: topology, orientation, accuracy, gradients, features, caching, edge cases."""
import functools

import numpy as np
import pymeshlab
import pytest
import torch

from tetrapipe.pipeline import marching
from tetrapipe.pipeline.grid import make_grid
from tetrapipe.pipeline.marching import (
    CUT_EDGES,
    LOCAL_EDGES,
    TRIANGLE_COUNT,
    TRIANGLE_TABLE,
    MarchingTets,
    clear_cache,
    marching_tets,
    tet_edge_table,
)

CENTRE = np.array([0.031, -0.017, 0.011])


@functools.lru_cache(maxsize=None)
def _grid(res):
    return make_grid(res, use_cache=False)


def _tensors(res, dtype=torch.float32):
    g = _grid(res)
    return g, torch.as_tensor(g.vertices, dtype=dtype), torch.as_tensor(g.tets)


def _sphere_sdf(v, radius):
    return (v - torch.as_tensor(CENTRE, dtype=v.dtype)).norm(dim=1) - radius


def _torus_sdf(v, major=0.5, minor=0.2):
    p = v - torch.as_tensor(CENTRE, dtype=v.dtype)
    ring = torch.sqrt(p[:, 0] ** 2 + p[:, 1] ** 2) - major
    return torch.sqrt(ring**2 + p[:, 2] ** 2) - minor


def _edge_counts(faces):
    """(K,) counts of how many faces use each undirected edge, and directed-edge uniqueness."""
    f = np.asarray(faces)
    directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    undirected = np.sort(directed, axis=1)
    _, counts = np.unique(undirected, axis=0, return_counts=True)
    n_directed = len(np.unique(directed, axis=0))
    return counts, n_directed == len(directed)


def _topology(verts, faces):
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(np.asarray(verts, np.float64), np.asarray(faces, np.int32)))
    return ms.get_topological_measures()


def _assert_closed_oriented_manifold(verts, faces):
    counts, directed_unique = _edge_counts(faces)
    assert (counts == 2).all(), "every edge must be shared by exactly two faces"
    # Each directed edge used once: neighbouring faces traverse their common edge oppositely.
    assert directed_unique, "inconsistent winding"
    topo = _topology(verts, faces)
    assert topo["non_two_manifold_edges"] == 0 and topo["non_two_manifold_vertices"] == 0
    assert topo["boundary_edges"] == 0 and topo["unreferenced_vertices"] == 0
    return topo


def _signed_volume(verts, faces):
    v = np.asarray(verts, np.float64)[np.asarray(faces)]
    return np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])).sum() / 6.0


def _face_normals(verts, faces):
    v = np.asarray(verts, np.float64)[np.asarray(faces)]
    return np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])


# --- case table -------------------------------------------------------------------------


def test_case_table_counts_and_complement_symmetry():
    n_inside = np.array([bin(c).count("1") for c in range(16)])
    expected = np.where((n_inside == 0) | (n_inside == 4), 0, np.where(n_inside == 2, 2, 1))
    np.testing.assert_array_equal(TRIANGLE_COUNT, expected)
    for case in range(1, 15):
        used = TRIANGLE_TABLE[case][: TRIANGLE_COUNT[case]]
        # Triangles use exactly the cut edges, each triangle distinct edges.
        assert set(used.ravel()) == set(np.flatnonzero(CUT_EDGES[case]))
        assert all(len(set(t)) == 3 for t in used)
        # The complement case cuts the same edges.
        np.testing.assert_array_equal(CUT_EDGES[case], CUT_EDGES[15 - case])


def test_faces_follow_sdf_gradient_on_random_tets():
    """For a linear SDF in a tet, the cut lies on the plane s = 0 and its normal must be +grad s."""
    rng = np.random.default_rng(1)
    n = 4000
    corners = rng.normal(size=(n, 4, 3))
    d = corners[:, 1:] - corners[:, :1]
    vol = np.linalg.det(d)
    corners[vol < 0] = corners[vol < 0][:, [1, 0, 2, 3]]  # make positively oriented
    vol = np.abs(vol)
    keep = vol > 1e-2
    corners = corners[keep]
    n = len(corners)
    s = rng.normal(size=(n, 4))
    verts = torch.as_tensor(corners.reshape(-1, 3))
    tets = torch.arange(4 * n).view(n, 4)
    sdf = torch.as_tensor(s.reshape(-1))
    out = MarchingTets(tets).extract(verts, sdf)
    # Gradient of the linear interpolant per tet: solve d @ g = s_i - s_0.
    d = corners[:, 1:] - corners[:, :1]
    grad = np.linalg.solve(d, (s[:, 1:] - s[:, :1])[..., None])[..., 0]
    normals = _face_normals(out.verts, out.faces)
    g = grad[out.face_tets.numpy()]
    cos = np.einsum("ij,ij->i", normals, g) / (
        np.linalg.norm(normals, axis=1) * np.linalg.norm(g, axis=1)
    )
    # Every crossing tet is represented, with the right number of faces.
    crossing = ((s < 0).sum(1) % 4) != 0
    assert len(np.unique(out.face_tets)) == crossing.sum()
    assert cos.min() > 1 - 1e-6  # coplanar with s = 0 and outward


# --- sphere, torus on the A15 grid ------------------------------------------------------


@pytest.mark.parametrize("res", [32, 64])
def test_sphere_is_closed_manifold_outward_and_accurate(res):
    g, v, t = _tensors(res)
    radius = 0.6
    verts, faces, feats = marching_tets(v, t, _sphere_sdf(v, radius))
    assert feats is None and faces.dtype == torch.long and verts.dtype == torch.float32
    topo = _assert_closed_oriented_manifold(verts.numpy(), faces.numpy())
    assert topo["connected_components_number"] == 1 and topo["genus"] == 0
    assert len(verts) - topo["edges_number"] + len(faces) == 2

    h = 2.0 / res
    dist = np.linalg.norm(verts.numpy() - CENTRE, axis=1) - radius
    assert np.abs(dist).max() < h / 2
    vol = _signed_volume(verts.numpy(), faces.numpy())
    exact = 4.0 / 3.0 * np.pi * radius**3
    assert vol > 0 and abs(vol - exact) / exact < 0.03
    # Per-face normals point away from the centre.
    fv = verts.numpy()[faces.numpy()]
    radial = fv.mean(axis=1) - CENTRE
    assert (np.einsum("ij,ij->i", _face_normals(verts.numpy(), faces.numpy()), radial) > 0).all()


def test_torus_has_genus_one():
    g, v, t = _tensors(32)
    verts, faces, _ = marching_tets(v, t, _torus_sdf(v))
    topo = _assert_closed_oriented_manifold(verts.numpy(), faces.numpy())
    pairs = np.sort(faces.numpy()[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    n_edges = len(np.unique(pairs, axis=0))
    assert len(verts) - n_edges + len(faces) == 0
    assert topo["genus"] == 1 and topo["connected_components_number"] == 1
    assert _signed_volume(verts.numpy(), faces.numpy()) > 0


def test_welding_one_vertex_per_crossing_edge():
    g, v, t = _tensors(32)
    sdf = _sphere_sdf(v, 0.55) + 0.01 * torch.sin(7 * v[:, 0]) * torch.cos(5 * v[:, 1])
    out = MarchingTets.from_grid(g).extract(v, sdf)
    # Independent count from the grid's own edge table.
    s = sdf.numpy()
    crossing = np.flatnonzero((s[g.edges[:, 0]] < 0) != (s[g.edges[:, 1]] < 0))
    np.testing.assert_array_equal(out.vert_edges.numpy(), crossing)
    assert len(np.unique(out.verts.numpy(), axis=0)) == len(out.verts)
    assert len(np.unique(out.faces.numpy().ravel())) == len(out.verts)  # all referenced


def test_provenance_indices():
    g, v, t = _tensors(16)
    sdf = _torus_sdf(v, 0.45, 0.25)
    verts, faces, _, vert_edges, face_tets = marching_tets(v, t, sdf, return_indices=True)
    ends = g.edges[vert_edges.numpy()]  # (M, 2)
    s = sdf.numpy()
    assert ((s[ends[:, 0]] < 0) != (s[ends[:, 1]] < 0)).all()
    # Each vertex lies on the segment of its edge.
    a, b = g.vertices[ends[:, 0]], g.vertices[ends[:, 1]]
    tpar = np.einsum("ij,ij->i", verts.numpy() - a, b - a) / np.einsum("ij,ij->i", b - a, b - a)
    np.testing.assert_allclose(a + tpar[:, None] * (b - a), verts.numpy(), atol=1e-6)
    assert (tpar >= 0).all() and (tpar <= 1).all()
    # ... at the linear zero crossing t = s_a / (s_a - s_b) (numpy reference).
    s_a, s_b = s[ends[:, 0]].astype(np.float64), s[ends[:, 1]].astype(np.float64)
    np.testing.assert_allclose(tpar, s_a / (s_a - s_b), atol=1e-5)
    # Each face's vertices come from edges of the tet it is attributed to.
    tet_edge_sets = g.tet_edges[face_tets.numpy()]  # (F, 6)
    face_edges = vert_edges.numpy()[faces.numpy()]  # (F, 3)
    assert (face_edges[:, :, None] == tet_edge_sets[:, None, :]).any(axis=2).all()


# --- gradients and features -------------------------------------------------------------


def test_gradcheck_positions_sdf_features():
    g, v, t = _tensors(4, torch.float64)
    rng = np.random.default_rng(3)
    # Keep |sdf| well away from 0 so finite differences never flip a sign.
    sdf0 = _sphere_sdf(v, 0.5)
    sdf0 = torch.where(sdf0.abs() < 0.05, torch.sign(sdf0 + 1e-12) * 0.05, sdf0)
    deform = torch.as_tensor(rng.normal(scale=0.05, size=v.shape))
    feats0 = torch.as_tensor(rng.normal(size=(len(v), 2)))
    mt = MarchingTets(t)
    assert mt.extract(v + deform, sdf0).faces.shape[0] > 10

    def fn(pos, sdf, feat):
        out = mt.extract(pos, sdf, feat)
        return out.verts, out.feats

    inputs = (
        (v + deform).requires_grad_(),
        sdf0.clone().requires_grad_(),
        feats0.requires_grad_(),
    )
    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-6)


def test_gradient_matches_closed_form():
    """On one edge: d v / d s_a = (v_a - v_b) s_b / d^2, d v / d s_b = (v_b - v_a) s_a / d^2,
    d = s_b - s_a; d v / d v_a = s_b / d, d v / d v_b = -s_a / d."""
    verts = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=torch.float64)
    sdf = torch.tensor([-0.3, 0.5, 0.7, 0.9], dtype=torch.float64, requires_grad=True)
    pos = verts.clone().requires_grad_()
    out = MarchingTets(torch.tensor([[0, 1, 2, 3]])).extract(pos, sdf)
    k = int((out.vert_edges == 0).nonzero())  # vertex on edge (0, 1)
    out.verts[k, 0].backward()
    s_a, s_b = -0.3, 0.5
    assert sdf.grad[0].item() == pytest.approx(-s_b / (s_b - s_a) ** 2)
    assert sdf.grad[1].item() == pytest.approx(s_a / (s_b - s_a) ** 2)
    assert pos.grad[0, 0].item() == pytest.approx(s_b / (s_b - s_a))
    assert pos.grad[1, 0].item() == pytest.approx(-s_a / (s_b - s_a))
    assert pos.grad[2:].abs().sum() == 0


def test_linear_feature_reproduced_exactly_on_deformed_grid():
    g, v, t = _tensors(16)
    rng = np.random.default_rng(4)
    pos = v + torch.as_tensor(rng.uniform(-0.4, 0.4, size=v.shape) * (2.0 / 16), dtype=v.dtype)
    sdf = _sphere_sdf(pos, 0.5)
    feat = torch.stack([pos[:, 0], 2 * pos[:, 1] - pos[:, 2] + 0.3], dim=1)
    verts, faces, feats = marching_tets(pos, t, sdf, feat)
    x = verts[:, 0]
    np.testing.assert_allclose(feats[:, 0].numpy(), x.numpy(), atol=1e-6)
    np.testing.assert_allclose(
        feats[:, 1].numpy(), (2 * verts[:, 1] - verts[:, 2] + 0.3).numpy(), atol=1e-6
    )
    # Features equal to the positions come out bit-identical to the vertices.
    _, _, same = marching_tets(pos, t, sdf, pos)
    assert torch.equal(same, verts)


def test_float64_in_float64_out_and_grad_reaches_all_inputs():
    g, v, t = _tensors(8, torch.float64)
    pos = v.clone().requires_grad_()
    sdf = _sphere_sdf(v, 0.5).requires_grad_()
    feat = torch.rand(len(v), 3, dtype=torch.float64, requires_grad=True)
    verts, faces, feats = marching_tets(pos, t, sdf, feat)
    assert verts.dtype == feats.dtype == torch.float64
    (verts.square().sum() + feats.sum()).backward()
    for x in (pos, sdf, feat):
        assert torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0
    # Only vertices on crossing edges get gradient.
    touched = np.zeros(len(v), bool)
    touched[g.edges[marching_tets(pos, t, sdf, return_indices=True)[3].numpy()].ravel()] = True
    assert (sdf.grad.numpy()[~touched] == 0).all() and (sdf.grad.numpy()[touched] != 0).all()


# --- edge cases -------------------------------------------------------------------------


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_empty_surface_has_shapes_and_backward(sign):
    g, v, t = _tensors(8)
    pos = v.clone().requires_grad_()
    sdf = torch.full((len(v),), sign, requires_grad=True)
    feat = torch.rand(len(v), 5, requires_grad=True)
    verts, faces, feats, vert_edges, face_tets = marching_tets(
        pos, t, sdf, feat, return_indices=True
    )
    assert verts.shape == (0, 3) and verts.dtype == torch.float32
    assert faces.shape == (0, 3) and faces.dtype == torch.long
    assert feats.shape == (0, 5) and vert_edges.shape == (0,) and face_tets.shape == (0,)
    (verts.sum() + feats.sum()).backward()
    assert (pos.grad == 0).all() and (sdf.grad == 0).all() and (feat.grad == 0).all()


def test_exact_zero_counts_as_outside():
    g, v, t = _tensors(16)
    # A plane through a lattice coordinate puts many grid vertices exactly on the surface.
    central = g.vertices[np.linalg.norm(g.vertices, axis=1) < 0.7]
    xs, counts = np.unique(central[:, 0], return_counts=True)
    x0 = float(xs[np.argmax(counts)])
    sdf = torch.where(v.norm(dim=1) < 0.7, v[:, 0] - x0, torch.ones(len(v)))  # bounded slab
    assert (sdf == 0).sum() > 10
    pos = v.clone().requires_grad_()
    s = sdf.clone().requires_grad_()
    out = MarchingTets(t).extract(pos, s, pos)
    (out.verts.sum() + out.feats.square().sum()).backward()
    assert torch.isfinite(out.verts).all() and torch.isfinite(pos.grad).all()
    assert torch.isfinite(s.grad).all()
    # Same topology as nudging zeros to the positive side; positions are its limit.
    nudged = torch.where(sdf == 0, torch.full_like(sdf, 1e-7), sdf)
    ref = MarchingTets(t).extract(v, nudged)
    assert torch.equal(out.faces, ref.faces) and torch.equal(out.vert_edges, ref.vert_edges)
    np.testing.assert_allclose(out.verts.detach().numpy(), ref.verts.numpy(), atol=1e-6)
    # Vertices on edges ending at a zero vertex sit exactly on it.
    ends = g.edges[out.vert_edges.numpy()]
    s0 = sdf.numpy()
    zero_end = np.where(s0[ends[:, 0]] == 0, ends[:, 0], ends[:, 1])
    on_zero = (s0[ends[:, 0]] == 0) | (s0[ends[:, 1]] == 0)
    assert on_zero.sum() > 0
    on_vertex = g.vertices[zero_end[on_zero]]
    np.testing.assert_array_equal(out.verts.detach().numpy()[on_zero], on_vertex)
    _assert_closed_oriented_manifold_counts(out.faces.numpy())


def _assert_closed_oriented_manifold_counts(faces):
    counts, directed_unique = _edge_counts(faces)
    assert (counts == 2).all() and directed_unique


def test_all_zero_sdf_is_empty():
    g, v, t = _tensors(4)
    verts, faces, _ = marching_tets(v, t, torch.zeros(len(v)))
    assert verts.shape == (0, 3) and faces.shape == (0, 3)


def test_bad_inputs_raise():
    g, v, t = _tensors(4)
    sdf = _sphere_sdf(v, 0.5)
    with pytest.raises(ValueError, match="sdf"):
        marching_tets(v, t, sdf[:-1])
    with pytest.raises(ValueError, match="NaN"):
        marching_tets(v, t, torch.where(sdf > 0, torch.nan, sdf))
    with pytest.raises(ValueError, match="vertices"):
        marching_tets(v[:, :2], t, sdf)
    with pytest.raises(ValueError, match="features"):
        marching_tets(v, t, sdf, torch.zeros(3, 2))
    with pytest.raises(ValueError, match="on meta"):
        MarchingTets(t).extract(v.to("meta"), sdf)
    with pytest.raises(ValueError, match="tets"):
        MarchingTets(t[:, :3])
    bad = torch.as_tensor(g.tet_edges).clone()
    bad[:, [0, 1]] = bad[:, [1, 0]]
    with pytest.raises(ValueError, match="do not match"):
        MarchingTets(g.tets, g.edges, bad)


# --- index tables and cache -------------------------------------------------------------


def test_edge_table_matches_grid():
    g = _grid(8)
    edges, tet_edges = tet_edge_table(g.tets)
    np.testing.assert_array_equal(edges.numpy(), g.edges)
    np.testing.assert_array_equal(tet_edges.numpy(), g.tet_edges)
    local = np.array(LOCAL_EDGES)
    want = np.sort(g.tets[:, local], axis=2)
    np.testing.assert_array_equal(edges.numpy()[tet_edges.numpy()], want)


def test_repeated_calls_build_tables_once(monkeypatch):
    clear_cache()
    calls = []

    def counting(tets):
        calls.append(1)
        return tet_edge_table(tets)

    monkeypatch.setattr(marching, "tet_edge_table", counting)
    g, v, t = _tensors(8)
    sdf = _sphere_sdf(v, 0.5)
    outs = [marching_tets(v, t, sdf) for _ in range(3)]
    outs.append(marching_tets(v, torch.as_tensor(g.tets), sdf))  # fresh tensor, same content
    assert len(calls) == 1
    assert all(torch.equal(o[1], outs[0][1]) for o in outs)


def test_cache_hits_and_is_safe_against_other_tets():
    marching._CACHE.clear()
    g, v, t = _tensors(8)
    sdf = _sphere_sdf(v, 0.5)
    dev = v.device
    first = marching._CACHE.get(t, dev)
    assert marching._CACHE.get(t, dev) is first  # same tensor: no rebuild
    assert marching._CACHE.get(t.clone(), dev) is first  # equal content: no rebuild
    assert marching._CACHE.get(g.tets, dev) is first  # numpy, equal content
    ref = marching_tets(v, t, sdf)

    # Same object edited in place (version bump): must not reuse the stale tables.
    t2 = t.clone()
    assert marching._CACHE.get(t2, dev) is first
    t2[:, [0, 1]] = t2[:, [1, 0]]  # flips every tet's orientation
    second = marching._CACHE.get(t2, dev)
    assert second is not first and torch.equal(second.tets, t2)
    flipped = marching_tets(v, t2, sdf)
    assert torch.equal(flipped[0], ref[0])  # same crossing edges, so same vertices
    # Winding reversed (2-2 quads may pick the other diagonal, so volumes differ slightly).
    assert _signed_volume(flipped[0].numpy(), flipped[1].numpy()) == pytest.approx(
        -_signed_volume(ref[0].numpy(), ref[1].numpy()), rel=1e-2
    )
    # Function API agrees with the class API.
    direct = MarchingTets.from_grid(g)(v, sdf)
    assert torch.equal(direct[0], ref[0]) and torch.equal(direct[1], ref[1])
    # A different grid of the same shape is not confused with the cached one.
    other = torch.as_tensor(np.roll(g.tets, 1, axis=0))
    assert marching._CACHE.get(other, dev) is not first
