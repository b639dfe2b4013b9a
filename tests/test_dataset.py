"""consolidate / TetDataset / export_td (pipeline/dataset.py) on synthetic records."""
from __future__ import annotations

import json

import numpy as np
import pytest
import scipy.sparse as sp
import torch

from pipeline import dataset as ds
from pipeline import manifest as mf
from pipeline import store
from pipeline import td
from pipeline.grid import make_grid

R = 8


@pytest.fixture(scope="module")
def grid(tmp_path_factory):
    return make_grid(R, cache_dir=tmp_path_factory.mktemp("grids"))


def _record(out, grid, synset, model_id, *, radius, fscore, seed, split):
    """A sphere-ish record: sdf +-1 by sign of |x| - radius, random bounded deform, colours."""
    rng = np.random.default_rng(seed)
    v = grid.vertices.astype(np.float64)
    sdf = np.where(np.linalg.norm(v, axis=1) - radius < 0, -1.0, 1.0).astype(np.float32)
    deform = rng.uniform(-2, 2, (len(v), 3)).astype(np.float32)
    color = rng.uniform(0, 1, (len(v), 3)).astype(np.float32)
    key = f"key-{synset}-{model_id}-{seed}"
    meta = {"key": key, "metrics": {"fscore_h": fscore},
            "grid": {"resolution": grid.resolution, "hash": grid.hash},
            "config": {"deform_bound2": 2.0}}
    folder = mf.record_folder(out, synset, model_id)
    store.write_record(folder, sdf=sdf, deform=deform, color=color, meta=meta)
    mf.Manifest(out).append({"synset": synset, "model_id": model_id, "status": "done",
                             "record_key": key, "split": split})
    return sdf, deform, color


@pytest.fixture()
def built(tmp_path, grid):
    out = tmp_path / "out"
    recs = {
        "s1/a": _record(out, grid, "s1", "a", radius=0.5, fscore=0.95, seed=1, split="train"),
        "s1/b": _record(out, grid, "s1", "b", radius=0.7, fscore=0.97, seed=2, split="train"),
        "s2/c": _record(out, grid, "s2", "c", radius=0.6, fscore=0.99, seed=3, split="val"),
        "s2/low": _record(out, grid, "s2", "low", radius=0.4, fscore=0.5, seed=4, split="train"),
    }
    mf.Manifest(out).append({"synset": "s2", "model_id": "bad", "status": "failed"})
    return out, recs


def _stack(rec):
    sdf, deform, color = rec
    return np.concatenate([sdf[:, None], deform, color], 1)


def test_consolidate_writes_split_arrays_in_key_order(built, grid):
    out, recs = built
    doc = ds.consolidate(out)
    assert doc["splits"] == {"train": ["s1/a", "s1/b"], "val": ["s2/c"]}
    assert doc["excluded_low_quality"] == ["s2/low"]
    assert doc["channels"] == list(ds.CHANNELS) and doc["num_vertices"] == len(grid.vertices)
    train = np.load(out / "consolidated" / "train.npy", mmap_mode="r")
    assert isinstance(train, np.memmap)
    assert train.shape == (2, len(grid.vertices), 7) and train.dtype == np.float32
    np.testing.assert_array_equal(train[0], _stack(recs["s1/a"]))
    np.testing.assert_array_equal(train[1], _stack(recs["s1/b"]))
    val = np.load(out / "consolidated" / "val.npy")
    np.testing.assert_array_equal(val[0], _stack(recs["s2/c"]))
    on_disk = json.loads((out / "consolidated" / "splits.json").read_text())
    assert on_disk["splits"] == doc["splits"]


def test_include_low_quality(built):
    out, recs = built
    doc = ds.consolidate(out, include_low_quality=True)
    assert doc["splits"]["train"] == ["s1/a", "s1/b", "s2/low"] and doc["excluded_low_quality"] == []
    gate = mf.QualityGate(minimum={"fscore_h": 0.98})
    doc = ds.consolidate(out, gate=gate)
    assert doc["splits"] == {"val": ["s2/c"]}
    assert not (out / "consolidated" / "train.npy").exists()      # no stale split file left


def test_record_changed_after_manifest_is_left_out(built):
    out, _ = built
    sample = out / "s1" / "b" / store.SAMPLE_NAME
    sample.write_bytes(sample.read_bytes()[:-5])
    assert ds.consolidate(out)["splits"]["train"] == ["s1/a"]


def test_records_on_different_grids_refused(built, tmp_path):
    out, _ = built
    other = make_grid(12, cache_dir=tmp_path / "g12")
    _record(out, other, "s3", "z", radius=0.5, fscore=0.95, seed=9, split="train")
    with pytest.raises(ValueError, match="different grids"):
        ds.consolidate(out)


def test_no_manifest_is_an_error(tmp_path):
    with pytest.raises(FileNotFoundError):
        ds.consolidate(tmp_path)


def test_tetdataset_raw_items_share_the_memory_map(built):
    out, recs = built
    ds.consolidate(out)
    d = ds.TetDataset(out, "train", normalize=False, mask_non_surface=False)
    assert len(d) == 2 and d.keys == ["s1/a", "s1/b"]
    item = d[1]
    assert isinstance(item, torch.Tensor) and item.dtype == torch.float32
    assert np.shares_memory(d.raw(1), d.array)
    assert item.data_ptr() == d.raw(1).ctypes.data          # no copy
    np.testing.assert_array_equal(item.numpy(), _stack(recs["s1/b"]))
    with pytest.raises(KeyError):
        ds.TetDataset(out, "test")


def test_tetdataset_normalisation(built, grid):
    out, recs = built
    ds.consolidate(out)
    d = ds.TetDataset(out / "consolidated", "val", normalize=True, mask_non_surface=False)
    y = d[0].numpy()
    sdf, deform, color = recs["s2/c"]
    assert y.min() >= -1 and y.max() <= 1
    np.testing.assert_array_equal(y[:, 0], sdf)
    np.testing.assert_allclose(y[:, 1:4], deform / 2.0, atol=1e-7)
    np.testing.assert_allclose(y[:, 4:7], color * 2 - 1, atol=1e-6)
    np.testing.assert_allclose(ds.denormalize(y, 2.0), _stack(recs["s2/c"]), atol=1e-6)


def _surface_reference(sdf, edges, n):
    """Independent surface test: a vertex is on the surface iff some neighbour differs in sign."""
    inside = (sdf < 0).astype(np.int64)
    a = sp.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    adj = ((a + a.T) > 0).astype(np.int64)
    deg = np.asarray(adj.sum(1)).ravel()
    inside_neighbours = adj @ inside
    return np.where(inside == 1, inside_neighbours < deg, inside_neighbours > 0)


def test_non_surface_masking(built, grid):
    out, recs = built
    ds.consolidate(out)
    d = ds.TetDataset(out, "train", normalize=True, mask_non_surface=True)
    y = d[0].numpy()
    sdf, deform, _ = recs["s1/a"]
    surf = _surface_reference(sdf, grid.edges, len(sdf))
    assert 0 < surf.sum() < len(sdf)
    np.testing.assert_array_equal(ds.surface_mask(sdf, grid.edges), surf)
    np.testing.assert_array_equal(y[~surf, 1:4], 0.0)
    np.testing.assert_allclose(y[surf, 1:4], deform[surf] / 2.0, atol=1e-7)
    np.testing.assert_array_equal(np.abs(y[:, 0]), 1.0)
    # batched surface mask agrees with the per-item one
    both = np.stack([recs["s1/a"][0], recs["s1/b"][0]])
    np.testing.assert_array_equal(ds.surface_mask(both, grid.edges)[1],
                                  _surface_reference(both[1], grid.edges, len(sdf)))
    # masking without normalisation keeps raw units on the surface
    raw = ds.TetDataset(out, "train", normalize=False, mask_non_surface=True)[0].numpy()
    np.testing.assert_array_equal(raw[surf, 1:4], deform[surf])
    np.testing.assert_array_equal(raw[~surf, 1:4], 0.0)


def test_export_td_refuses_the_cube_grid(built, tmp_path):
    # TD's loader needs its own grid file's vertex order: a dataset on the default cube grid
    # cannot be mapped onto it, so nothing is written and the message says what to do
    out, _ = built
    dest = tmp_path / "td"
    with pytest.raises(td.TDError, match="rebuild with --grid"):
        ds.export_td(out, dest)
    assert not dest.exists()
    with pytest.raises(td.TDError, match="quartet"):
        ds.export_td(out, dest, td_grid=tmp_path / "unused.npz")
    assert not dest.exists()
