"""Neighbour tables (self + 15 direction bins), kNN tables between levels, the hierarchy cache."""
from __future__ import annotations

import logging

import numpy as np
import pytest

from tetrapipe.diffusion.hierarchy import build_hierarchy
from tetrapipe.diffusion.neighbors import (
    KERNEL_SIZE,
    assign_bins,
    knn_table,
    lattice_coords,
    nearest_bin_collisions,
    neighbor_table,
    table_collisions,
)
from tetrapipe.pipeline.grid import make_grid


@pytest.fixture(scope="module")
def grids():
    return {r: make_grid(r, use_cache=False) for r in (8, 12, 16, 24)}


@pytest.fixture(scope="module")
def tables(grids):
    return {r: neighbor_table(g) for r, g in grids.items()}


def _edge_keys(grid):
    n = np.int64(grid.num_vertices)
    return set((grid.edges[:, 0] * n + grid.edges[:, 1]).tolist())


@pytest.mark.parametrize("r", [8, 16, 24])
def test_neighbor_table_holds_exactly_the_grid_edges(grids, tables, r):
    grid, (table, stats) = grids[r], tables[r]
    n = grid.num_vertices
    assert table.shape == (n, KERNEL_SIZE) and table.dtype == np.int64
    assert np.array_equal(table[:, 0], np.arange(n))                 # self in slot 0
    rows, cols = np.nonzero(table[:, 1:] >= 0)
    nb = table[:, 1:][rows, cols]
    lo, hi = np.minimum(rows, nb), np.maximum(rows, nb)
    keys = lo * np.int64(n) + hi
    assert set(keys.tolist()) <= _edge_keys(grid)                   # every entry is a grid edge
    # ... and every edge is listed from both ends (valence <= 14 < 15 bins: nothing dropped)
    assert len(keys) == 2 * len(grid.edges)
    assert stats["dropped"] == 0 and stats["dropped_interior"] == 0
    assert not table_collisions(table).any() and stats["collisions"] == 0


def test_plain_kmeans_collides_and_the_assignment_repairs_it(grids, tables):
    table, stats = tables[16]
    # the repair is needed: nearest-bin assignment puts two neighbours of most interior
    # vertices into one bin at k = 15
    assert stats["kmeans_collisions_interior"] > stats["interior"] // 2
    assert stats["collisions"] == 0
    # where nearest-bin has no collision it is the optimum, so the assignment must agree
    grid = grids[16]
    p = lattice_coords(grid)
    bins = np.array(stats["bins"])
    valid = table[:, 1:] >= 0
    off = np.where(valid[..., None], p[np.maximum(table[:, 1:], 0)] - p[:, None], 0)
    free = ~nearest_bin_collisions(off, valid, bins)
    assert free.any()
    u = off / np.maximum(np.linalg.norm(off, axis=-1, keepdims=True), 1e-12)
    nearest = np.argmax(u @ bins.T, axis=-1)
    slot = np.broadcast_to(np.arange(KERNEL_SIZE - 1), nearest.shape)
    assert np.array_equal(np.where(valid, nearest, -1)[free], np.where(valid, slot, -1)[free])
    # each neighbour's direction is close to its bin's
    assert stats["min_cos"] > 0.5 and stats["mean_cos"] > 0.9


def test_bins_do_not_depend_on_resolution(tables):
    ref = np.array(tables[8][1]["bins"])
    for r in (12, 16, 24):
        assert np.allclose(np.array(tables[r][1]["bins"]), ref)


def test_layout_is_fixed_per_lattice_site(grids, tables):
    """Interior vertices of the same A15 site (coordinates mod 4) use the same slots for the
    same offsets: the kernel means the same thing everywhere."""
    grid, (table, _) = grids[24], tables[24]
    p = lattice_coords(grid)
    deep = np.all((p >= 4) & (p <= 20), axis=1)
    valid = table[:, 1:] >= 0
    off = np.where(valid[..., None], p[np.maximum(table[:, 1:], 0)] - p[:, None], 99)
    site = p % 4
    keys = site[:, 0] * 16 + site[:, 1] * 4 + site[:, 2]
    for key in np.unique(keys[deep]):
        rows = off[deep & (keys == key)]
        assert (rows == rows[0]).all(), f"site {key}: slot layout varies"
    assert len(np.unique(keys[deep])) == 8


def test_assign_bins_drops_the_worst_when_a_row_is_over_full():
    bins = np.array([[1.0, 0, 0], [0, 1.0, 0]])
    off = np.array([[[5, 0, 0], [0, 3, 0], [4, 1, 0], [0, 0, 1]]])
    slots, stats = assign_bins(off, np.array([[True, True, True, False]]), bins)
    assert slots.tolist() == [[0, 1, -1, -1]]
    assert stats["dropped"] == 1


def test_knn_tables_are_the_exact_nearest_in_a_fixed_layout(grids):
    fine, coarse = grids[16], grids[12]
    for src, dst, k in ((fine, coarse, 8), (coarse, fine, 8), (fine, coarse, 16)):
        table, stats = knn_table(src, dst, k)
        assert table.shape == (dst.num_vertices, k) and table.min() >= 0
        assert not table_collisions(table).any()
        d2 = ((dst.vertices[:, None].astype(np.float64) - src.vertices[None].astype(np.float64)) ** 2).sum(-1)
        got = np.take_along_axis(d2, table, axis=1)
        want = np.sort(d2, axis=1)[:, :k]
        assert np.allclose(np.sort(got, axis=1), want, atol=1e-9)    # the k nearest (ties aside)
        assert np.allclose(got[:, 0], want[:, 0], atol=1e-9)          # slot 0: the nearest
        assert stats["uncovered"] == 0
    # children tables are computed from exact integer offsets: reproducible bit for bit
    assert np.array_equal(knn_table(fine, coarse, 8)[0], knn_table(fine, coarse, 8)[0])


def test_hierarchy_tables_and_cache(tmp_path, caplog):
    h = build_hierarchy([16, 12, 8], cache_dir=tmp_path)
    assert h.resolutions == [16, 12, 8]
    assert [d.shape for d in h.down] == [(h.levels[1].num_vertices, 8), (h.levels[2].num_vertices, 8)]
    assert [u.shape for u in h.up] == [(h.levels[0].num_vertices, 8), (h.levels[1].num_vertices, 8)]
    files = sorted((tmp_path / "model").glob("*.npz"))
    assert len(files) == 3 + 4                                        # 3 levels, 2 x (down, up)
    # a second build reads the cache and gives the same tables
    h2 = build_hierarchy([16, 12, 8], cache_dir=tmp_path)
    for a, b in zip(h.levels, h2.levels):
        assert np.array_equal(a.neighbors, b.neighbors)
    # a corrupt cache file is rebuilt, with a warning, to the same content
    victim = next(f for f in files if f.name.startswith("nbr_r012"))
    victim.write_bytes(b"garbage")
    with caplog.at_level(logging.WARNING, logger="tetrapipe.diffusion.hierarchy"):
        h3 = build_hierarchy([16, 12, 8], cache_dir=tmp_path)
    assert any("rebuilding" in r.message for r in caplog.records)
    assert np.array_equal(h3.levels[1].neighbors, h.levels[1].neighbors)
    # without the cache: same content, nothing written
    h4 = build_hierarchy([16, 12, 8], cache_dir=tmp_path / "none", use_cache=False)
    assert np.array_equal(h4.down[0], h.down[0]) and not (tmp_path / "none").exists()


def test_hierarchy_rejects_bad_input(tmp_path):
    with pytest.raises(ValueError, match="decreasing"):
        build_hierarchy([16, 16], cache_dir=tmp_path)
    with pytest.raises(ValueError, match="knn"):
        build_hierarchy([16, 12], cache_dir=tmp_path, knn=[8, 8])
    h = build_hierarchy([12, 8], cache_dir=tmp_path)
    bad = h.down[0].copy()
    bad[0, 1] = bad[0, 0]                                            # a collision
    from dataclasses import replace
    with pytest.raises(ValueError, match="twice"):
        replace(h, down=[bad]).validate()
