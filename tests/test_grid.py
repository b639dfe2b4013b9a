"""Tests of the A15 tet grid: counts vs Quartet, exact coverage, orientation, edge tables,
determinism, the on-disk cache and loading external grids."""
import math
import time

import numpy as np
import pytest

from tetrapipe.pipeline import grid as G

# Quartet's cube (`quartet cube.obj 1/R`), as the project notes record them
QUARTET = {16: (742, 3108), 32: (5034, 24444), 48: (15950, 81684), 64: (36562, 192492),
           96: (119162, 645468), 128: (277410, 1524684)}
QUARTET_NO_STUFFING = {32: (4696, 22416), 64: (35120, 183840)}


def quartet_counts(r):
    return (r ** 3 // 8 + 15 * r ** 2 // 16 - 3 * r // 4 + 2,
            23 * r ** 3 // 32 + 9 * r ** 2 // 8 - 17 * r // 2 + 12)


def lattice(grid):
    """(N, 3) int lattice coordinates of a generated grid, checking they are exact."""
    p = (grid.vertices.astype(np.float64) + 1.0) / grid.spacing
    q = np.rint(p).astype(np.int64)
    assert np.abs(p - q).max() < 1e-4
    return q


def faces_of(tets):
    """Unique triangle faces (F, 3) sorted rows and how many tets hold each."""
    f = np.sort(tets[:, [[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]]].reshape(-1, 3), axis=1)
    return np.unique(f, axis=0, return_counts=True)


@pytest.fixture(scope="module")
def g32():
    return G.build_grid(32)


# ------------------------------------------------------------------------ the tile
def test_tile_is_the_unique_acute_a15_delaunay():
    tile = G.a15_tile()
    assert tile.shape == (46, 4, 3)
    det = np.array([np.linalg.det((t[1:] - t[0]).astype(float)) for t in tile])
    assert np.all(det > 0) and abs(det.sum() / 6 - 64) < 1e-9
    # every corner is an A15 site
    assert np.all(np.isin(tile.reshape(-1, 3) % 4 @ [16, 4, 1], G.A15_SITES @ [16, 4, 1]))
    # exact empty-sphere test in integers: centre = N / D; compare |D p - N|^2
    a, b, c, d = (tile[:, k] for k in range(4))
    r0, r1, r2 = 2 * (b - a), 2 * (c - a), 2 * (d - a)
    rhs = [(b * b).sum(1) - (a * a).sum(1), (c * c).sum(1) - (a * a).sum(1),
           (d * d).sum(1) - (a * a).sum(1)]
    D = np.einsum("ij,ij->i", r0, np.cross(r1, r2))
    N = (np.cross(r1, r2) * rhs[0][:, None] + np.cross(r2, r0) * rhs[1][:, None]
         + np.cross(r0, r1) * rhs[2][:, None])
    sites = G.a15_sites(-8, 12)
    dist = ((D[:, None, None] * sites[None] - N[:, None]) ** 2).sum(-1)       # (46, M)
    rad = ((D[:, None] * a - N) ** 2).sum(-1)[:, None]
    assert np.all(dist >= rad), "a site inside a circumsphere: not Delaunay"
    assert np.all((dist == rad).sum(1) == 4), "5+ cospherical sites: Delaunay not unique"
    # acute tile: dihedrals 53.1 .. 78.5 degrees, squared edges 4, 5, 6
    ang = G.dihedral_angles(tile.reshape(-1, 3), np.arange(184).reshape(46, 4))
    assert 53.0 < ang.min() < 53.2 and 78.4 < ang.max() < 78.5
    e = tile[:, G._EDGE_I] - tile[:, G._EDGE_J]
    assert set(np.unique((e ** 2).sum(-1))) == {4, 5, 6}


def test_mean_edge_constant_matches_the_tile():
    tile = G.a15_tile()
    e = np.stack([tile[:, G._EDGE_I], tile[:, G._EDGE_J]], axis=2).reshape(-1, 2, 3)
    lo = np.minimum(e[:, 0] @ [1 << 20, 1 << 10, 1], e[:, 1] @ [1 << 20, 1 << 10, 1])
    first = np.where((e[:, 0] @ [1 << 20, 1 << 10, 1] == lo)[:, None], e[:, 0], e[:, 1])
    shift = np.floor_divide(first, 4) * 4                  # translate edges into one block
    canon = np.sort((e - shift[:, None]).reshape(-1, 2, 3) @ [10000, 100, 1], axis=1)
    u, idx = np.unique(canon, axis=0, return_index=True)
    lengths = np.linalg.norm(e[idx, 0] - e[idx, 1], axis=1)
    assert len(u) == 54                                    # (2 x 12 + 6 x 14) / 2 per block
    assert abs(lengths.mean() - G.A15_MEAN_EDGE) < 1e-12


# ------------------------------------------------------------------------ counts
@pytest.mark.parametrize("r", [16, 32, 48, 64])
def test_quartet_boundary_matches_quartet_exactly(r):
    g = G.build_grid(r, boundary="quartet")
    assert (g.num_vertices, g.num_tets) == QUARTET[r] == quartet_counts(r)
    assert g.source == "a15-quartet"


@pytest.mark.parametrize("r", [32, 64])
def test_quartet_without_stuffing(r):
    # Quartet's tets minus the stuffed ones = background tets inside the closed cube
    g = G.build_grid(r, boundary="quartet")
    p = lattice(g)[:, [1, 0, 2]]                            # Quartet's axes -> ours
    sites = np.isin(p % 4 @ [16, 4, 1], G.A15_SITES @ [16, 4, 1])
    only_sites = sites[g.tets].all(1)
    assert sites.sum() == QUARTET_NO_STUFFING[r][0] == len(G.a15_sites(0, r))
    assert only_sites.sum() == QUARTET_NO_STUFFING[r][1]


@pytest.mark.parametrize("r", [4, 8, 16, 32, 48, 64])
def test_cube_counts_and_quartet_submesh(r):
    g = G.build_grid(r)
    q = G.build_grid(r, boundary="quartet")
    assert g.num_vertices == r ** 3 // 8 + 15 * r ** 2 // 16 + 9 * r // 4 + 2
    assert g.num_tets == 23 * r ** 3 // 32 + 9 * r ** 2 // 8 + r // 2
    if r in QUARTET:
        assert g.num_vertices - QUARTET[r][0] == 3 * r
        assert g.num_tets - QUARTET[r][1] == 9 * r - 12
    # Quartet's cube (its x and y swapped back into our axes) is a sub-mesh: same lattice
    # points and tets, plus a fill along the edges
    pg, pq = lattice(g), lattice(q)[:, [1, 0, 2]]
    code = lambda p: p @ np.array([(r + 1) ** 2, r + 1, 1])  # noqa: E731
    assert np.all(np.isin(code(pq), code(pg)))
    extra = pg[~np.isin(code(pg), code(pq))]
    on_faces = ((extra == 0) | (extra == r)).sum(1)
    assert len(extra) == 3 * r and np.all(on_faces >= 2)      # on cube edges / corners
    tg = np.sort(code(pg)[g.tets], axis=1)
    tq = np.sort(code(pq)[q.tets], axis=1)
    kg = tg @ (np.int64(1) << np.array([48, 32, 16, 0]))
    kq = tq @ (np.int64(1) << np.array([48, 32, 16, 0]))
    assert np.all(np.isin(kq, kg))


@pytest.mark.slow
def test_counts_at_128():
    t0 = time.perf_counter()
    q = G.build_grid(128, boundary="quartet")
    assert (q.num_vertices, q.num_tets) == QUARTET[128]
    g = G.build_grid(128)
    assert (g.num_vertices, g.num_tets) == (QUARTET[128][0] + 384, QUARTET[128][1] + 1140)
    assert abs(G.tet_determinants(g.vertices, g.tets).sum() / 6 - 8.0) < 1e-9
    print(f"R=128 quartet + cube built in {time.perf_counter() - t0:.2f} s")


# ------------------------------------------------------------------------ geometry
@pytest.mark.parametrize("r", [4, 8, 32])
def test_covers_the_cube_exactly_and_conformingly(r):
    g = G.build_grid(r)
    assert G.validate_grid(g) is None
    assert g.vertices.dtype == np.float32 and g.tets.dtype == np.int64
    assert g.spacing == 2.0 / r and g.resolution == r and g.source == "a15"
    det = G.tet_determinants(g.vertices, g.tets)
    assert det.min() > 0                                     # positively oriented
    assert abs(det.sum() / 6 - 8.0) < 1e-9                   # volume of [-1, 1]^3
    assert det.min() / 6 >= g.spacing ** 3 / 3 * (1 - 1e-6)  # smallest tet: h^3 / 3
    assert np.abs(g.vertices).max() <= 1.0
    assert set(g.vertices.min(0)) == {-1.0} and set(g.vertices.max(0)) == {1.0}
    assert np.array_equal(np.unique(g.tets), np.arange(g.num_vertices))  # every vertex used
    assert len(np.unique(g.vertices, axis=0)) == g.num_vertices
    # conforming: each face in 1 or 2 tets; the 1-tet faces lie in the cube's faces
    f, n = faces_of(g.tets)
    assert set(np.unique(n)) <= {1, 2}
    b = g.vertices[f[n == 1]]                                # (B, 3, 3)
    flat = np.any(np.all(np.abs(b) == 1.0, axis=1) & np.all(b == b[:, :1], axis=1), axis=1)
    assert np.all(flat)
    area = 0.5 * np.linalg.norm(np.cross(b[:, 1] - b[:, 0], b[:, 2] - b[:, 0]), axis=1).sum()
    assert abs(area - 24.0) < 1e-9                           # surface of the cube
    # a triangulated ball: V - E + F - T = 1
    assert g.num_vertices - len(g.edges) + len(f) - g.num_tets == 1
    # corners are vertices (Quartet's cube has none)
    corners = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T
    assert np.all((np.abs(g.vertices[:, None] - corners[None]).sum(-1) == 0).any(0))


def test_quality_report(g32):
    ang = G.dihedral_angles(g32.vertices, g32.tets)
    p = lattice(g32)
    touches = np.any((p == 0) | (p == 32), axis=1)[g32.tets].any(1)
    print(f"R=32 dihedral angles: interior {ang[~touches].min():.2f}..{ang[~touches].max():.2f}, "
          f"boundary {ang[touches].min():.2f}..{ang[touches].max():.2f} deg")
    assert 53.0 < ang[~touches].min() and ang[~touches].max() < 78.5   # the acute tile
    # boundary tets (also Quartet's): no angle below atan(1/2) = 26.57 or above 90 deg
    assert ang.min() >= math.degrees(math.atan(0.5)) - 1e-9 and ang.max() <= 90 + 1e-9


def test_interior_is_the_a15_lattice(g32):
    p = lattice(g32)
    sites = np.isin(p % 4 @ [16, 4, 1], G.A15_SITES @ [16, 4, 1])
    # tets made only of A15 sites (no stuffed point): squared edges 4, 5, 6 dx^2
    t = g32.tets[sites[g32.tets].all(1)]
    e = p[t[:, G._EDGE_I]] - p[t[:, G._EDGE_J]]
    assert set(np.unique((e ** 2).sum(-1))) == {4, 5, 6}
    # inner vertices: valence 12 (the 2 bcc sites per block) or 14 (the 6 chain sites)
    val = np.bincount(g32.edges.ravel(), minlength=g32.num_vertices)
    inner = np.all((p >= 4) & (p <= 28), axis=1)
    assert set(np.unique(val[inner])) == {12, 14}
    bcc = np.isin(p % 4 @ [16, 4, 1], [0 * 16 + 0 * 4 + 2, 2 * 16 + 2 * 4 + 0])
    assert np.all(val[inner & bcc] == 12) and np.all(val[inner & ~bcc] == 14)
    window = np.all((p >= 4) & (p < 28), axis=1)            # 6^3 whole blocks
    assert (window & bcc).sum() == 2 * 6 ** 3 and (window & ~bcc).sum() == 6 * 6 ** 3


def test_edges_and_tet_edges(g32):
    e, te, t = g32.edges, g32.tet_edges, g32.tets
    assert e.dtype == np.int64 and te.dtype == np.int64 and te.shape == (len(t), 6)
    assert np.all(e[:, 0] < e[:, 1])
    key = e[:, 0] * g32.num_vertices + e[:, 1]
    assert np.all(np.diff(key) > 0)                          # unique, lexicographic
    for k, (i, j) in enumerate(G.LOCAL_EDGES):
        pair = np.sort(t[:, [i, j]], axis=1)
        assert np.array_equal(e[te[:, k]], pair)
    assert np.all(np.bincount(te.ravel(), minlength=len(e)) > 0)   # every edge in a tet
    # independent reference: a Python set of all tet edges
    ref = sorted({(min(a, b), max(a, b)) for row in t.tolist() for a in row for b in row if a != b})
    assert np.array_equal(e, np.array(ref))


# ------------------------------------------------------------------------ determinism
def test_deterministic_morton_order_and_pinned_hash():
    a, b = G.build_grid(16), G.build_grid(16)
    for name in ("vertices", "tets", "edges", "tet_edges"):
        assert np.array_equal(getattr(a, name), getattr(b, name))
    assert a.hash == b.hash
    codes = G._morton(lattice(a))
    assert np.all(np.diff(codes.astype(np.int64)) > 0)      # vertices along the Morton curve
    assert np.all(np.diff(np.lexsort(np.sort(a.tets, 1).T[::-1])) == 1)
    # Pinned: if these change, the generator's output changed -> bump GENERATOR_VERSION.
    assert G.GENERATOR_VERSION == 2
    assert G.build_grid(8).hash == "9f13e0bc1ed8f4b6fb695ed10508bdacf094223e32c28cf94c083f5f2b15d658"
    assert a.hash == "2d35fe115d1f268ccdddb6df2ab2ef7a0a51db4f4bdd897d3936012df8701c53"
    assert G.build_grid(16, "quartet").hash == (
        "472e42b84fcfc1d72fe752bbdd8a0e83bca18bb27e2f42cff524055454f85330")


def test_hash_sees_content():
    g = G.build_grid(8)
    h = g.hash
    g.vertices[0, 0] = np.nextafter(g.vertices[0, 0], np.float32(2))
    assert g.hash != h


@pytest.mark.parametrize("bad", [0, -4, 2, 6, 30, 4.0, True, "16"])
def test_bad_resolution(bad, tmp_path):
    with pytest.raises(ValueError, match="resolution"):
        G.make_grid(bad, cache_dir=tmp_path)
    with pytest.raises(ValueError, match="boundary"):
        G.make_grid(8, cache_dir=tmp_path, boundary="sphere")


# ------------------------------------------------------------------------ cache
def test_cache_round_trip_and_regeneration(tmp_path, monkeypatch, caplog):
    g = G.make_grid(16, cache_dir=tmp_path)
    path = tmp_path / f"a15_r016_v{G.GENERATOR_VERSION}.npz"
    assert path.is_file() and sorted(p.name for p in tmp_path.iterdir()) == [path.name]
    with np.load(path) as z:
        assert {"vertices", "tets", "edges", "tet_edges"} <= set(z.files)

    def no_build(*a, **k):
        raise AssertionError("regenerated instead of reading the cache")

    monkeypatch.setattr(G, "build_grid", no_build)
    h = G.make_grid(16, cache_dir=tmp_path)                    # read from the file
    for name in ("vertices", "tets", "edges", "tet_edges"):
        assert np.array_equal(getattr(g, name), getattr(h, name))
        assert getattr(h, name).dtype == getattr(g, name).dtype
    assert h.hash == g.hash and h.resolution == 16 and h.spacing == g.spacing
    monkeypatch.undo()

    def corrupt_and_reload(damage):
        damage()
        calls = []
        real = G.build_grid
        monkeypatch.setattr(G, "build_grid", lambda *a, **k: calls.append(a) or real(*a, **k))
        out = G.make_grid(16, cache_dir=tmp_path)
        monkeypatch.undo()
        assert calls, "a bad cache file was accepted"
        assert out.hash == g.hash
        assert G.make_grid(16, cache_dir=tmp_path).hash == g.hash  # rewritten and valid

    def arrays(drop=(), **changes):
        with np.load(path) as z:
            d = {k: z[k] for k in z.files if k not in drop}
        d.update(changes)
        np.savez(path, **d)

    corrupt_and_reload(lambda: path.write_bytes(path.read_bytes()[: 1000]))   # truncated
    corrupt_and_reload(lambda: path.write_bytes(b"not a zip"))
    corrupt_and_reload(lambda: arrays(tets=g.tets.astype(np.int32)))          # wrong dtype
    corrupt_and_reload(lambda: arrays(tet_edges=g.tet_edges[:, :5]))         # wrong shape
    t = g.tets.copy()
    t[0] = t[0, [1, 0, 2, 3]]
    corrupt_and_reload(lambda: arrays(tets=t))                                # hash mismatch
    te = g.tet_edges.copy()
    te[0] = te[0, ::-1]
    corrupt_and_reload(lambda: arrays(tet_edges=te))                          # inconsistent
    corrupt_and_reload(lambda: arrays(version=np.int64(0)))                   # stale
    corrupt_and_reload(lambda: arrays(drop=("edges",)))                      # missing array
    assert "regenerating" in caplog.text


def test_cache_default_dir_and_no_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("TETRAPIPE_CACHE", str(tmp_path))
    G.make_grid(8)
    assert (tmp_path / "grids" / f"a15_r008_v{G.GENERATOR_VERSION}.npz").is_file()
    G.make_grid(8, boundary="quartet")
    assert (tmp_path / "grids" / f"a15quartet_r008_v{G.GENERATOR_VERSION}.npz").is_file()
    other = tmp_path / "elsewhere"
    g = G.make_grid(8, cache_dir=other, use_cache=False)
    assert not other.exists() and g.num_vertices == 144


# ------------------------------------------------------------------------ external grids
def _write_external(path, grid, vertices=None, indices=None, **extra):
    np.savez(path, vertices=grid.vertices if vertices is None else vertices,
             indices=grid.tets if indices is None else indices, **extra)
    return path


def test_load_grid_round_trip(tmp_path):
    g = G.build_grid(8)
    rng = np.random.default_rng(0)
    # an nvdiffrec-style copy: scaled, translated, some tets flipped, one degenerate added
    v = g.vertices.astype(np.float64) * 0.5 + np.array([10.0, -2.0, 0.25])
    t = g.tets.copy()
    flip = rng.random(len(t)) < 0.4
    t[flip] = t[flip][:, [1, 0, 2, 3]]
    t = np.concatenate([t, [[0, 0, 1, 2]]])
    path = _write_external(tmp_path / "tets_8.npz", g, vertices=v.astype(np.float32), indices=t)
    out = G.load_grid(path)
    assert out.source == str(path) and out.resolution == 8 and out.spacing == 0.25
    np.testing.assert_allclose(out.vertices, g.vertices, atol=1e-6)
    assert out.num_tets == g.num_tets                          # the degenerate one is dropped
    assert np.array_equal(np.sort(out.tets, 1), np.sort(g.tets, 1))
    assert G.tet_determinants(out.vertices, out.tets).min() > 0
    assert G.validate_grid(out) is None
    # positively oriented rows are kept as they are; flipped ones get their last two swapped
    assert np.array_equal(out.tets[~flip], g.tets[~flip])
    assert np.array_equal(out.tets[flip], t[:-1][flip][:, [0, 1, 3, 2]])

    # anisotropic bbox -> cube, and a make_grid cache file ("tets" key) loads too
    path2 = _write_external(tmp_path / "aniso.npz", g, vertices=g.vertices * [1.0, 3.0, 0.5])
    np.testing.assert_allclose(G.load_grid(path2).vertices, g.vertices, atol=1e-6)
    G.make_grid(8, cache_dir=tmp_path / "c")
    cached = G.load_grid(G.cache_path(8, tmp_path / "c"))
    assert cached.hash == g.hash and cached.resolution == 8


@pytest.mark.parametrize("r", [16, 32])
def test_load_grid_resolution_from_lattice_and_edges(tmp_path, r):
    q = G.build_grid(r, boundary="quartet")
    assert G.load_grid(_write_external(tmp_path / "q.npz", q)).resolution == r
    # off-lattice (optimised / deformed) grid: estimated from the mean edge length
    rng = np.random.default_rng(1)
    v = q.vertices + rng.uniform(-0.1, 0.1, q.vertices.shape).astype(np.float32) * q.spacing
    est = G.load_grid(_write_external(tmp_path / "j.npz", q, vertices=v)).resolution
    assert abs(est - r) <= 0.1 * r


@pytest.mark.parametrize("case, match", [
    ("missing", "needs 'vertices' and 'indices'"),
    ("vshape", "vertices must be"),
    ("ishape", "indices must be"),
    ("ifloat", "indices must be"),
    ("empty", "indices must be"),
    ("nan", "non-finite"),
    ("inf", "non-finite"),
    ("neg", "out of range"),
    ("big", "out of range"),
    ("flat", "zero extent"),
    ("alldegenerate", "degenerate"),
    ("garbage", "unreadable"),
    ("pickle", "unreadable"),
])
def test_load_grid_errors(tmp_path, case, match):
    g = G.build_grid(4)
    p = tmp_path / f"bad_{case}.npz"
    v, t = g.vertices.copy(), g.tets.copy()
    if case == "missing":
        np.savez(p, vertices=v, tets_wrong=t)
    elif case == "vshape":
        _write_external(p, g, vertices=v[:, :2])
    elif case == "ishape":
        _write_external(p, g, indices=t[:, :3])
    elif case == "ifloat":
        _write_external(p, g, indices=t.astype(np.float64))
    elif case == "empty":
        _write_external(p, g, indices=t[:0])
    elif case in ("nan", "inf"):
        v[3, 1] = np.nan if case == "nan" else np.inf
        _write_external(p, g, vertices=v)
    elif case == "neg":
        t[5, 2] = -1
        _write_external(p, g, indices=t)
    elif case == "big":
        t[5, 2] = len(v)
        _write_external(p, g, indices=t)
    elif case == "flat":
        v[:, 2] = 0.5
        _write_external(p, g, vertices=v)
    elif case == "alldegenerate":
        _write_external(p, g, indices=np.repeat(t[:, :1], 4, axis=1))
    elif case == "garbage":
        p.write_bytes(b"\x00" * 64)
    elif case == "pickle":
        np.savez(p, vertices=np.array([object()] * 4), indices=t)
    with pytest.raises(ValueError, match=match) as exc:
        G.load_grid(p)
    assert str(p) in str(exc.value)
