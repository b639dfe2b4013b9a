"""Generation metrics (tetrapipe.pipeline.metrics) against brute-force references written here."""
from __future__ import annotations

import itertools
import json

import numpy as np
import pytest
import trimesh

from tetrapipe.pipeline.errors import ShapeError
from tetrapipe.pipeline.metrics import (
    chamfer_distance,
    emd,
    evaluate_sets,
    mmd_cov,
    nna_accuracy,
    normalize_cloud,
    pairwise_chamfer,
    pairwise_emd,
    sample_point_cloud,
)


def brute_cd(a, b):
    d2 = ((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)
    return d2.min(axis=1).mean() + d2.min(axis=0).mean()


def brute_emd(a, b):
    cost = np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(-1))
    perms = np.array(list(itertools.permutations(range(len(a)))))
    return cost[np.arange(len(a)), perms].mean(axis=1).min()


def brute_nna(clouds_s, clouds_r, dist):
    allc = [(c, True) for c in clouds_s] + [(c, False) for c in clouds_r]
    correct = []
    for i, (ci, li) in enumerate(allc):
        best, best_label = np.inf, None
        for j, (cj, lj) in enumerate(allc):
            if j != i:
                d = dist(ci, cj)
                if d < best:
                    best, best_label = d, lj
        correct.append(best_label == li)
    return np.mean(correct)


def brute_mmd_cov(clouds_s, clouds_r, dist):
    mmd = np.mean([min(dist(s, r) for s in clouds_s) for r in clouds_r])
    nearest = {int(np.argmin([dist(s, r) for r in clouds_r])) for s in clouds_s}
    return mmd, len(nearest) / len(clouds_r)


def clouds(k, n, seed, spread=1.0):
    rng = np.random.default_rng(seed)
    # distinct random shapes: anisotropic blobs at random centres
    return [rng.normal(size=(n, 3)) * rng.uniform(0.2, 1.0, 3) * 0.3 + rng.uniform(-spread, spread, 3)
            for _ in range(k)]


# -- point-cloud distances ------------------------------------------------------------------

def test_chamfer_matches_all_pairs_reference():
    rng = np.random.default_rng(0)
    for n, m in [(1, 1), (7, 13), (200, 150)]:
        a, b = rng.normal(size=(n, 3)), rng.normal(size=(m, 3))
        assert chamfer_distance(a, b) == pytest.approx(brute_cd(a, b), rel=1e-12)
        assert chamfer_distance(a, b) == pytest.approx(chamfer_distance(b, a), rel=1e-12)
    a = rng.normal(size=(50, 3))
    assert chamfer_distance(a, a[rng.permutation(50)]) == 0.0


def test_emd_matches_permutation_reference():
    rng = np.random.default_rng(1)
    for n in (1, 3, 6, 7):
        for _ in range(3):
            a, b = rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
            assert emd(a, b) == pytest.approx(brute_emd(a, b), rel=1e-12)


def test_emd_of_a_translation_is_its_length():
    # W1 under a translation d is |d| (lower bound from the potential x.d/|d|, met by the
    # identity matching), whatever the order of the points
    rng = np.random.default_rng(2)
    a = rng.normal(size=(300, 3))
    for d in ([0.01, 0, 0], [0.3, -0.2, 0.5], [2.0, 1.0, -3.0]):
        d = np.asarray(d)
        assert emd(a, a[rng.permutation(300)] + d) == pytest.approx(np.linalg.norm(d), rel=1e-9)
    with pytest.raises(ValueError):
        emd(a, a[:10])


def test_distances_reject_bad_clouds():
    with pytest.raises(ValueError):
        chamfer_distance(np.zeros((0, 3)), np.zeros((4, 3)))
    with pytest.raises(ValueError):
        chamfer_distance(np.zeros((4, 2)), np.zeros((4, 3)))
    with pytest.raises(ValueError):
        emd(np.full((3, 3), np.nan), np.zeros((3, 3)))


def test_pairwise_matrices_equal_the_scalar_functions():
    xs, ys = clouds(4, 40, 3), clouds(3, 40, 4)
    for pw, fn in [(pairwise_chamfer, chamfer_distance), (pairwise_emd, emd)]:
        cross = pw(xs, ys)
        assert cross.shape == (4, 3)
        for i, j in itertools.product(range(4), range(3)):
            assert cross[i, j] == pytest.approx(fn(xs[i], ys[j]), rel=1e-12)
        sym = pw(xs)
        assert sym.shape == (4, 4) and (np.diag(sym) == 0).all()
        np.testing.assert_array_equal(sym, sym.T)
        for i, j in itertools.combinations(range(4), 2):
            assert sym[i, j] == pytest.approx(fn(xs[i], xs[j]), rel=1e-12)


# -- set metrics ----------------------------------------------------------------------------

@pytest.mark.parametrize("dist", [brute_cd, brute_emd], ids=["cd", "emd"])
def test_nna_mmd_cov_match_brute_force(dist):
    # tiny clouds (6 points) so the permutation EMD is the reference too
    rng = np.random.default_rng(5)
    for trial in range(4):
        s, r = rng.integers(2, 6, size=2)
        xs, ys = clouds(s, 6, 10 + trial, spread=0.5), clouds(r, 6, 20 + trial, spread=0.5)
        d_ss = np.array([[dist(a, b) if i != j else 0 for j, b in enumerate(xs)] for i, a in enumerate(xs)])
        d_rr = np.array([[dist(a, b) if i != j else 0 for j, b in enumerate(ys)] for i, a in enumerate(ys)])
        d_sr = np.array([[dist(a, b) for b in ys] for a in xs])
        got = nna_accuracy(d_ss, d_sr, d_rr)
        assert got["1-NNA"] == pytest.approx(brute_nna(xs, ys, dist))
        n_s = got["1-NNA_samples"] * s
        n_r = got["1-NNA_refs"] * r
        assert (n_s + n_r) / (s + r) == pytest.approx(got["1-NNA"])
        mmd, cov = mmd_cov(d_sr)
        b_mmd, b_cov = brute_mmd_cov(xs, ys, dist)
        assert mmd == pytest.approx(b_mmd, rel=1e-12) and cov == pytest.approx(b_cov)
        # evaluate_sets composes the same pieces
        out = evaluate_sets(xs, ys, n_points=6, emd_max_pairs=10_000)
        key = "cd" if dist is brute_cd else "emd"
        assert out[key]["1-NNA"] == pytest.approx(got["1-NNA"])
        assert out[key]["MMD"] == pytest.approx(mmd, rel=1e-9)
        assert out[key]["COV"] == pytest.approx(cov)


def test_identical_sets_give_zero_nna_full_coverage_zero_mmd():
    xs = clouds(5, 64, 7)
    out = evaluate_sets(xs, [x.copy() for x in xs], n_points=64)
    for key in ("cd", "emd"):
        # leave-one-out finds each cloud's twin in the other set: always misclassified
        assert out[key]["1-NNA"] == 0.0
        assert out[key]["1-NNA_samples"] == 0.0 and out[key]["1-NNA_refs"] == 0.0
        assert out[key]["COV"] == 1.0
        assert out[key]["MMD"] == 0.0
    assert out["emd"]["method"] == "exact" and out["emd"]["points"] == 64
    assert out["emd"]["pairs"] == 5 * 5 + 10 + 10


def test_separated_sets_are_told_apart():
    xs = clouds(4, 50, 8, spread=0.2)
    ys = [c + np.array([10.0, 0, 0]) for c in clouds(3, 50, 9, spread=0.2)]
    out = evaluate_sets(xs, ys, n_points=50)
    for key in ("cd", "emd"):
        assert out[key]["1-NNA"] == 1.0
    assert out["emd"]["MMD"] > 9.0
    assert out["cd"]["MMD"] > 81.0


def test_mode_collapse_lowers_coverage():
    ys = clouds(4, 40, 11)
    xs = [ys[0] + 0.01 * np.random.default_rng(i).normal(size=ys[0].shape) for i in range(4)]
    out = evaluate_sets(xs, ys, n_points=40)
    assert out["cd"]["COV"] == 0.25 and out["emd"]["COV"] == 0.25


def test_emd_switches_to_a_stated_subset_over_budget():
    xs, ys = clouds(3, 200, 12), clouds(3, 200, 13)
    exact = evaluate_sets(xs, ys, n_points=200, emd_max_pairs=15)
    sub = evaluate_sets(xs, ys, n_points=200, emd_max_pairs=14, emd_subset_points=50)
    assert exact["emd"]["method"] == "exact" and exact["emd"]["points"] == 200
    assert sub["emd"]["method"] == "subset" and sub["emd"]["points"] == 50
    assert exact["emd"]["pairs"] == sub["emd"]["pairs"] == 15
    assert sub["cd"] == exact["cd"]  # CD is always on the full clouds
    np.testing.assert_allclose(exact["emd"]["MMD"], pairwise_emd(xs, ys).min(axis=0).mean(), rtol=1e-12)
    # a 50-point subset estimates the same distances, a little larger at the smaller size
    assert sub["emd"]["MMD"] == pytest.approx(exact["emd"]["MMD"], rel=0.5)
    assert sub["emd"]["MMD"] >= exact["emd"]["MMD"] * 0.9
    assert sub == evaluate_sets(xs, ys, n_points=200, emd_max_pairs=14, emd_subset_points=50)
    json.dumps(sub)


def test_evaluate_sets_cuts_large_clouds_and_rejects_small_ones():
    xs, ys = clouds(2, 300, 14), clouds(2, 120, 15)
    out = evaluate_sets(xs, ys, n_points=100)
    assert out["points"] == 100 and out["samples"] == 2 and out["refs"] == 2
    assert out == evaluate_sets(xs, ys, n_points=100)  # seeded
    with pytest.raises(ValueError):
        evaluate_sets(xs, ys, n_points=200)
    with pytest.raises(ValueError):
        evaluate_sets([], ys, n_points=100)
    with pytest.raises(ValueError):
        evaluate_sets(xs, ys, n_points=100, normalize="unit_cube")


def test_mesh_clouds_recognise_their_shapes():
    # samples and refs: the same two meshes sampled with different seeds; each cloud's
    # nearest neighbour is the other set's copy of its shape
    sphere = trimesh.creation.icosphere(3, radius=0.8)
    box = trimesh.creation.box((1.2, 0.6, 0.4))
    meshes = [sphere, box]
    samples = [sample_point_cloud(m.vertices, m.faces, 512, seed=1) for m in meshes]
    refs = [sample_point_cloud(m.vertices, m.faces, 512, seed=2) for m in meshes]
    out = evaluate_sets(samples, refs, n_points=512)
    for key in ("cd", "emd"):
        assert out[key]["1-NNA"] == 0.0 and out[key]["COV"] == 1.0
        assert 0 < out[key]["MMD"] < 0.1


# -- point clouds from meshes ---------------------------------------------------------------

def test_sample_point_cloud_lies_on_the_surface_and_is_seeded():
    box = trimesh.creation.box((2.0, 1.0, 0.5))
    p = sample_point_cloud(box.vertices, box.faces, 2048, seed=3)
    assert p.shape == (2048, 3) and p.dtype == np.float64
    half = np.array([1.0, 0.5, 0.25])
    # each point is on a face: inside the box and on at least one face plane
    assert (np.abs(p) <= half + 1e-12).all()
    assert (np.abs(np.abs(p) - half).min(axis=1) < 1e-12).all()
    np.testing.assert_array_equal(p, sample_point_cloud(box.vertices, box.faces, 2048, seed=3))
    assert not np.array_equal(p, sample_point_cloud(box.vertices, box.faces, 2048, seed=4))


def test_sample_point_cloud_is_area_weighted():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [5, 0, 0], [8, 0, 0], [5, 2, 0]], float)
    f = np.array([[0, 1, 2], [3, 4, 5]])  # areas 0.5 and 3
    n = 20_000
    p = sample_point_cloud(v, f, n, seed=0)
    frac_small = np.mean(p[:, 0] < 2)
    want = 0.5 / 3.5
    assert frac_small == pytest.approx(want, abs=5 * np.sqrt(want * (1 - want) / n))


def test_normalize_modes():
    box = trimesh.creation.box((2.0, 1.0, 0.5))
    box.apply_translation([3.0, -1.0, 0.5])
    raw = sample_point_cloud(box.vertices, box.faces, 1000, seed=0)
    assert raw[:, 0].max() > 3.9  # None keeps the mesh's frame
    bb = sample_point_cloud(box.vertices, box.faces, 1000, seed=0, normalize="bbox")
    lo, hi = bb.min(axis=0), bb.max(axis=0)
    np.testing.assert_allclose(0.5 * (lo + hi), 0, atol=1e-12)
    assert 0.5 * (hi - lo).max() == pytest.approx(1.0)
    np.testing.assert_allclose(bb, (raw - 0.5 * (raw.min(0) + raw.max(0))) / (0.5 * (raw.max(0) - raw.min(0)).max()))
    us = normalize_cloud(raw, "unit_sphere")
    np.testing.assert_allclose(us.mean(axis=0), 0, atol=1e-12)
    assert np.linalg.norm(us, axis=1).max() == pytest.approx(1.0)
    # CD scales with the square of the scale, EMD linearly
    a, b = clouds(2, 30, 16)
    assert chamfer_distance(2 * a, 2 * b) == pytest.approx(4 * chamfer_distance(a, b))
    assert emd(2 * a, 2 * b) == pytest.approx(2 * emd(a, b))
    with pytest.raises(ValueError):
        normalize_cloud(raw, "sphere")


def test_sample_point_cloud_bad_meshes_raise_shape_error():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)
    with pytest.raises(ShapeError) as e:
        sample_point_cloud(v, np.array([[0, 1, 3]]), 10, path="gen/a.ply")
    assert e.value.reason == "unreadable" and "gen/a.ply" in str(e.value)
    with pytest.raises(ShapeError) as e:
        sample_point_cloud(v, np.zeros((0, 3), int), 10, path="gen/b.ply")
    assert e.value.reason == "no_faces"
    with pytest.raises(ShapeError) as e:
        sample_point_cloud(np.zeros((3, 3)), np.array([[0, 1, 2]]), 10, path="gen/c.ply")
    assert e.value.reason == "degenerate"
    nan_v = v.copy()
    nan_v[2] = np.nan
    with pytest.raises(ShapeError) as e:
        sample_point_cloud(nan_v, np.array([[0, 1, 2]]), 10)
    assert e.value.reason == "no_faces"
