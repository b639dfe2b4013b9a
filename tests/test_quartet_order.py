"""Quartet's exact order (issue 24, item 2): `quartet.quartet_cube(R)` equals TetraDiffusion's
grid files array for array, and `export --format td` of a `--boundary quartet` dataset needs no
TD file.

TD's files: tests/data/td_grids (a copy of shared/td-grids; TD's own files, Apache-2.0, see
NOTICE), else ../shared/td-grids next to the checkout; the equality tests skip when neither is
there.
"""
from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from tetrapipe.pipeline import grid as G
from tetrapipe.pipeline import manifest as mf
from tetrapipe.pipeline import quartet as Q
from tetrapipe.pipeline import store
from tetrapipe.pipeline.export import td, td_export

HERE = Path(__file__).resolve().parent
_CANDIDATES = (HERE / "data" / "td_grids", HERE.parent.parent / "shared" / "td-grids")
TD_GRIDS = next((p for p in _CANDIDATES if (p / "16_tets.npz").is_file()), None)
needs_td = pytest.mark.skipif(TD_GRIDS is None, reason="TetraDiffusion's grid files (shared/td-grids) "
                              "are not next to this checkout")


def _td_file(r: int) -> tuple[np.ndarray, np.ndarray]:
    with np.load(TD_GRIDS / f"{r}_tets.npz") as z:
        return z["vertices"], z["indices"]


def _lattice_key(u: np.ndarray, r: int) -> np.ndarray:
    k = np.rint(np.asarray(u, np.float64) * r).astype(np.int64)
    return (k[:, 0] * (r + 1) + k[:, 1]) * (r + 1) + k[:, 2]


@needs_td
@pytest.mark.parametrize("r", [16, 32])
def test_equals_tds_grid_file_exactly(r):
    tv, tt = _td_file(r)
    v, t = Q.quartet_cube(r)
    assert v.dtype == tv.dtype == np.float64 and t.dtype == tt.dtype == np.int64
    np.testing.assert_array_equal(v, tv)          # same vertices, same order, same bits
    np.testing.assert_array_equal(t, tt)          # same tets, same order, same corner order


def test_spacing_parse_is_cs_float():
    assert Q.parse_float32("0.0625") == np.float32(0.0625)
    assert Q.parse_float32(repr(1 / 48)) == np.float32(1 / 48)
    assert Q.td_spacing(48) == repr(1 / 48) and Q.td_spacing(128) == "0.007812"


@pytest.mark.parametrize("r", [24, 40])
def test_property_at_another_resolution(r):
    """An R TD does not ship, with a spacing inexact in float32 (1/24, 1/40): the counts of
    DESIGN.md's formula, make_grid(R, "quartet")'s vertex and tet sets, Quartet's numbering
    (vertices in order of first use), one orientation for every tet."""
    v, t = Q.quartet_cube(r)
    assert len(v) == r ** 3 // 8 + 15 * r ** 2 // 16 - 3 * r // 4 + 2
    assert len(t) == 23 * r ** 3 // 32 + 9 * r ** 2 // 8 - 17 * r // 2 + 12
    first = np.unique(t.ravel(), return_index=True)[1]
    assert np.all(np.diff(first) > 0)             # compacted: ids appear in increasing order
    assert v.min() > -1e-6 and v.max() < 1 + 1e-6
    assert np.abs(v * r - np.rint(v * r)).max() < 1e-4          # on the 1/R lattice
    ours = G.make_grid(r, boundary="quartet")
    ko, kq = _lattice_key((ours.vertices.astype(np.float64) + 1) / 2, r), _lattice_key(v, r)
    assert len(np.unique(kq)) == len(kq)
    order = np.argsort(ko)
    pos = np.searchsorted(ko[order], kq)
    np.testing.assert_array_equal(ko[order][pos], kq)            # same vertex set
    ids = order[pos]                                             # quartet id -> our id
    a, b = np.sort(ids[t], axis=1), np.sort(ours.tets, axis=1)
    np.testing.assert_array_equal(a[np.lexsort(a.T[::-1])], b[np.lexsort(b.T[::-1])])
    det = G.tet_determinants(np.rint(v * r).astype(np.int64), t)
    assert (np.all(det > 0) or np.all(det < 0)) and np.all(det != 0)


def _quartet_dataset(tmp_path: Path, r: int) -> tuple[Path, np.ndarray, tuple]:
    grid = G.make_grid(r, boundary="quartet")
    out = tmp_path / "out"
    rng = np.random.default_rng(7)
    v = grid.vertices.astype(np.float64)
    sdf = (np.linalg.norm(v, axis=1) - 0.6).astype(np.float32)
    deform = rng.uniform(-2, 2, (len(v), 3)).astype(np.float32)
    color = rng.uniform(0, 1, (len(v), 3)).astype(np.float32)
    meta = {"key": "k", "metrics": {"fscore_h": 1.0}, "grid": G.grid_meta(grid)}
    store.write_record(mf.record_folder(out, "s", "m"), sdf=sdf, deform=deform, color=color,
                       meta=meta)
    mf.Manifest(out).append({"synset": "s", "model_id": "m", "status": "done", "record_key": "k",
                             "split": "train"})
    return out, v, (sdf, deform, color)


def _sign_mesh(pos: np.ndarray, sdf: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """TD's sign marching, reduced to what it yields: the sorted set of crossing-edge
    midpoints (as lattice-rounded keys) and the faces as sets of those points."""
    occ = sdf > 0
    e0, e1 = tets[:, [0, 0, 0, 1, 1, 2]].ravel(), tets[:, [1, 2, 3, 2, 3, 3]].ravel()
    cross = occ[e0] != occ[e1]
    mid = (pos[e0[cross]] + pos[e1[cross]]) / 2
    return np.unique(np.round(mid * 4096).astype(np.int64), axis=0)


def test_export_without_td_grid_is_tds_order(tmp_path):
    r = 16
    out, v, (sdf, deform, color) = _quartet_dataset(tmp_path, r)
    dest = tmp_path / "td"
    (p,) = td_export.export_td(out, dest)                     # no --td-grid
    with np.load(dest / "tetrahedra" / str(r) / f"{r}_tets.npz") as z:
        gv, gt = z["vertices"], z["indices"]
    qv, qt = Q.quartet_cube(r)
    np.testing.assert_array_equal(gv, qv)
    np.testing.assert_array_equal(gt, qt)
    if TD_GRIDS is not None:                           # ... which is TD's own file
        tv, tt = _td_file(r)
        np.testing.assert_array_equal(gv, tv)
        np.testing.assert_array_equal(gt, tt)
    # what TD reads: sample.pth (torch.load, as its loader does) on the grid file beside it
    s_td, d_td, c_td = (torch.as_tensor(a) for a in torch.load(str(p), map_location="cpu"))
    assert s_td.shape == (len(gv),) and d_td.shape == c_td.shape == (len(gv), 3)
    k = cKDTree((v + 1) / 2).query(gv)                 # our vertex at each TD vertex
    assert k[0].max() < 1e-7
    np.testing.assert_array_equal(s_td.numpy(), sdf[k[1]])
    np.testing.assert_array_equal(d_td.numpy(), deform[k[1]] / 2)
    # the surface TD extracts from the export is the one on our grid
    ours = G.make_grid(r, boundary="quartet")
    a = _sign_mesh(gv, s_td.numpy(), gt)
    b = _sign_mesh((v + 1) / 2, sdf, ours.tets)
    assert len(a) > 50
    np.testing.assert_array_equal(a, b)
    assert list(csv.DictReader(open(dest / "all.csv")))[0]["modelId"] == "m"


def test_cube_grid_is_still_refused(tmp_path):
    """Only the quartet boundary has Quartet's vertex set: the default cube grid is refused."""
    grid = G.make_grid(16)
    out = tmp_path / "out"
    z = np.zeros((grid.num_vertices, 3), np.float32)
    meta = {"key": "k", "metrics": {"fscore_h": 1.0}, "grid": G.grid_meta(grid)}
    sdf = (np.linalg.norm(grid.vertices, axis=1) - 0.6).astype(np.float32)
    store.write_record(mf.record_folder(out, "s", "m"), sdf=sdf, deform=z, color=z, meta=meta)
    mf.Manifest(out).append({"synset": "s", "model_id": "m", "status": "done", "record_key": "k",
                             "split": "train"})
    with pytest.raises(td.TDError, match="rebuild with --grid"):
        td_export.export_td(out, tmp_path / "refused")
    assert not (tmp_path / "refused").exists()
