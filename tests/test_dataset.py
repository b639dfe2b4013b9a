"""consolidate / TetDataset (pipeline/dataset.py) and export_td (pipeline/export/td_export.py) on
synthetic records."""
from __future__ import annotations

import json

import numpy as np
import pytest
import scipy.sparse as sp
import torch

from tetrapipe.pipeline import dataset as ds
from tetrapipe.pipeline import manifest as mf
from tetrapipe.pipeline import store
from tetrapipe.pipeline.export import td, td_export
from tetrapipe.pipeline.grid import make_grid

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
    # one shard per split and synset here (default shard size), memory-mappable .npy
    assert [sh["file"].rsplit("_", 1)[0] for sh in doc["shards"]["train"]] == ["train/s1/shard_00000"]
    train = np.load(out / "consolidated" / doc["shards"]["train"][0]["file"], mmap_mode="r")
    assert isinstance(train, np.memmap)
    assert train.shape == (2, len(grid.vertices), 7) and train.dtype == np.float32
    np.testing.assert_array_equal(train[0], _stack(recs["s1/a"]))
    np.testing.assert_array_equal(train[1], _stack(recs["s1/b"]))
    val = np.load(out / "consolidated" / doc["shards"]["val"][0]["file"])
    np.testing.assert_array_equal(val[0], _stack(recs["s2/c"]))
    on_disk = json.loads((out / "consolidated" / "splits.json").read_text())
    assert on_disk["splits"] == doc["splits"] and on_disk["shards"] == doc["shards"]
    assert (doc["shards_written"], doc["shards_kept"]) == (2, 0)


def test_include_low_quality(built):
    out, recs = built
    doc = ds.consolidate(out, include_low_quality=True)
    assert doc["splits"]["train"] == ["s1/a", "s1/b", "s2/low"] and doc["excluded_low_quality"] == []
    gate = mf.QualityGate(minimum={"fscore_h": 0.98})
    doc = ds.consolidate(out, gate=gate)
    assert doc["splits"] == {"val": ["s2/c"]}
    assert not (out / "consolidated" / "train").exists()      # no stale split shards left
    assert [p.relative_to(out / "consolidated").as_posix()
            for p in sorted((out / "consolidated").rglob("*.npy"))] == [doc["shards"]["val"][0]["file"]]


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
        td_export.export_td(out, dest)
    assert not dest.exists()
    with pytest.raises(td.TDError, match="quartet"):
        td_export.export_td(out, dest, td_grid=tmp_path / "unused.npz")
    assert not dest.exists()


# ---------------------------------------------------------------------------- sharding
def _many(tmp_path, grid, counts, seed0=100):
    """A build of synsets with `counts` {synset: n} train records (ids m00, m01, ...)."""
    out = tmp_path / "many"
    recs = {}
    for si, (synset, k) in enumerate(counts.items()):
        for j in range(k):
            mid = f"m{j:02d}"
            recs[f"{synset}/{mid}"] = _record(out, grid, synset, mid, radius=0.3 + 0.13 * (j % 5),
                                              fscore=0.95, seed=seed0 + 100 * si + j, split="train")
    return out, recs


def _files(out):
    """{relative path: (inode, mtime_ns)} of every shard file under consolidated/."""
    root = out / "consolidated"
    return {p.relative_to(root).as_posix(): (p.stat().st_ino, p.stat().st_mtime_ns)
            for p in root.rglob("*.npy")}


def test_shards_per_split_and_synset_of_fixed_size(tmp_path, grid):
    out, recs = _many(tmp_path, grid, {"s1": 5, "s2": 2})
    doc = ds.consolidate(out, shard_size=2)
    shards = doc["shards"]["train"]
    assert [(sh["synset"], sh["count"]) for sh in shards] == [("s1", 2), ("s1", 2), ("s1", 1), ("s2", 2)]
    assert [sh["file"].rsplit("_", 1)[0] for sh in shards] == [
        "train/s1/shard_00000", "train/s1/shard_00001", "train/s1/shard_00002", "train/s2/shard_00000"]
    assert [sh["keys"] for sh in shards] == [["s1/m00", "s1/m01"], ["s1/m02", "s1/m03"],
                                             ["s1/m04"], ["s2/m00", "s2/m01"]]
    assert doc["splits"]["train"] == [k for sh in shards for k in sh["keys"]]
    assert len({sh["content_key"] for sh in shards}) == 4 and doc["dtype"] == "float32"
    assert sorted(_files(out)) == sorted(sh["file"] for sh in shards)
    for sh in shards:
        a = np.load(out / "consolidated" / sh["file"], mmap_mode="r", allow_pickle=False)
        assert a.shape == (sh["count"], len(grid.vertices), 7) and a.dtype == np.float32
        for row, key in enumerate(sh["keys"]):          # exact round trip
            np.testing.assert_array_equal(a[row], _stack(recs[key]))
    with pytest.raises(ValueError, match="dtype"):
        ds.consolidate(out, dtype="float64")
    with pytest.raises(ValueError, match="shard_size"):
        ds.consolidate(out, shard_size=0)


def test_tetdataset_random_access_over_shards(tmp_path, grid):
    out, recs = _many(tmp_path, grid, {"s1": 5, "s2": 2})
    ds.consolidate(out, shard_size=2)
    d = ds.TetDataset(out, "train", normalize=False, mask_non_surface=False)
    assert len(d) == 7 and d.num_shards == 4
    assert d.keys == [f"s1/m{j:02d}" for j in range(5)] + ["s2/m00", "s2/m01"]
    assert [d.locate(i) for i in range(7)] == [(0, 0), (0, 1), (1, 0), (1, 1), (2, 0), (3, 0), (3, 1)]
    assert all(m is None for m in d._maps)                 # nothing opened yet
    for i in np.random.default_rng(0).permutation(7).tolist() + [-1]:
        item = d[i]
        assert item.dtype == torch.float32
        np.testing.assert_array_equal(item.numpy(), _stack(recs[d.keys[i]]))
        assert item.data_ptr() == d.raw(i).ctypes.data     # float32: a view of the map
    assert d.locate(-1) == (3, 1)
    with pytest.raises(IndexError):
        d[7]
    # streaming reads give the same raw arrays, in order, in blocks of at most max_rows
    want = np.stack([_stack(recs[k]) for k in d.keys])
    got = list(d.blocks(max_rows=1))
    assert [lo for lo, _ in got] == list(range(7))
    np.testing.assert_array_equal(np.concatenate([b for _, b in got]), want)
    np.testing.assert_array_equal(np.concatenate(list(d.channel("sdf"))), want[..., 0])
    np.testing.assert_array_equal(np.concatenate(list(d.channel(4, max_rows=2))), want[..., 4])
    np.testing.assert_array_equal(d.array, want)          # small: assembled in memory
    # normalised + masked items are those of the unsharded arrays
    dn = ds.TetDataset(out, "train", normalize=True, mask_non_surface=True, edges=grid.edges)
    np.testing.assert_array_equal(dn[5].numpy(), ds.normalize(want[5], 2.0, grid.edges))


def test_float16_halves_the_size_within_its_precision(tmp_path, grid):
    out, recs = _many(tmp_path, grid, {"s1": 3})
    ds.consolidate(out, shard_size=2)
    size32 = sum((out / "consolidated" / f).stat().st_size for f in _files(out))
    doc = ds.consolidate(out, shard_size=2, dtype="float16")
    assert doc["dtype"] == "float16" and doc["shards_written"] == 2     # new content keys
    size16 = sum((out / "consolidated" / f).stat().st_size for f in _files(out))
    assert len(_files(out)) == 2                          # the float32 shards are gone
    assert size32 - size16 == 3 * len(grid.vertices) * 7 * 2     # 2 bytes less per value
    d = ds.TetDataset(out, "train", normalize=False, mask_non_surface=False)
    assert d.raw(0).dtype == np.float16
    for i, key in enumerate(d.keys):
        item = d[i]
        assert item.dtype == torch.float32
        x, want = item.numpy(), _stack(recs[key])
        # nearest float16: relative error <= 2^-11 (deform at 2: step 2^-9, colour near 1: 2^-11)
        err = np.abs(x - want)
        assert np.all(err <= 2.0 ** -11 * np.abs(want) + 2.0 ** -25)
        assert err.max() > 0                              # it did round
        np.testing.assert_array_equal(x, want.astype(np.float16).astype(np.float32))
    dn = ds.TetDataset(out, "train", normalize=True, mask_non_surface=False)
    y = dn[1].numpy()
    assert y.dtype == np.float32 and y.min() >= -1 and y.max() <= 1
    np.testing.assert_allclose(y, ds.normalize(_stack(recs[d.keys[1]]), 2.0), atol=2.0 ** -10)
    assert ds.TetDataset(out, "train", normalize=False, mask_non_surface=False).array.dtype == np.float32


def test_reconsolidation_rewrites_only_changed_shards(tmp_path, grid):
    out, recs = _many(tmp_path, grid, {"s1": 5, "s2": 3})
    doc0 = ds.consolidate(out, shard_size=2)
    before = _files(out)
    assert len(before) == 5
    # a rerun with nothing changed touches no shard
    doc1 = ds.consolidate(out, shard_size=2)
    assert (doc1["shards_written"], doc1["shards_kept"]) == (0, 5) and _files(out) == before
    assert doc1["shards"] == doc0["shards"]
    # a new s2 record sorting last: only s2's last shard (1 -> 2 records) changes
    recs["s2/m99"] = _record(out, grid, "s2", "m99", radius=0.5, fscore=0.95, seed=7, split="train")
    doc2 = ds.consolidate(out, shard_size=2)
    after = _files(out)
    assert (doc2["shards_written"], doc2["shards_kept"]) == (1, 4)
    changed = set(after) - set(before)
    assert len(changed) == 1 and next(iter(changed)).startswith("train/s2/shard_00001_")
    assert {f: before[f] for f in set(before) & set(after)} == {f: after[f] for f in set(before) & set(after)}
    assert len(set(before) - set(after)) == 1              # the replaced shard file is gone
    d = ds.TetDataset(out, "train", normalize=False, mask_non_surface=False)
    assert d.keys[-1] == "s2/m99"
    np.testing.assert_array_equal(d[-1].numpy(), _stack(recs["s2/m99"]))
    # a record inserted in the middle of s1 rewrites s1's shards from its own onwards
    recs["s1/m025"] = _record(out, grid, "s1", "m025", radius=0.4, fscore=0.95, seed=8, split="train")
    doc3 = ds.consolidate(out, shard_size=2)
    assert (doc3["shards_written"], doc3["shards_kept"]) == (2, 3)   # s1 shard 1 and 2 (new 2: 1 -> 2)
    assert [sh["keys"] for sh in doc3["shards"]["train"][:3]] == [
        ["s1/m00", "s1/m01"], ["s1/m02", "s1/m025"], ["s1/m03", "s1/m04"]]
    # records gone (here: changed after the manifest, so no longer done) -> their shards go
    before = _files(out)
    for mid in ("m00", "m01", "m02", "m99"):
        sample = out / "s2" / mid / store.SAMPLE_NAME
        sample.write_bytes(sample.read_bytes()[:-5])
    doc4 = ds.consolidate(out, shard_size=2)
    after = _files(out)
    assert (doc4["shards_written"], doc4["shards_kept"]) == (0, 3)
    assert not (out / "consolidated" / "train" / "s2").exists()
    assert after == {f: v for f, v in before.items() if f.startswith("train/s1/")}
    assert ds.TetDataset(out, "train", normalize=False, mask_non_surface=False).keys == doc4["splits"]["train"]


def test_old_single_file_layout_still_reads(built, grid):
    out, recs = built
    folder = out / "consolidated"
    folder.mkdir()
    a = np.stack([_stack(recs["s1/a"]), _stack(recs["s1/b"])]).astype(np.float32)
    np.save(folder / "train.npy", a)
    json.dump({"splits": {"train": ["s1/a", "s1/b"]}, "channels": list(ds.CHANNELS),
               "num_vertices": len(grid.vertices), "grid_hash": grid.hash, "grid_file": None,
               "grid_source": None, "resolution": R, "deform_bound": 2.0},
              (folder / "splits.json").open("w"))
    d = ds.TetDataset(out, "train", normalize=False, mask_non_surface=False)
    assert len(d) == 2 and d.num_shards == 1 and isinstance(d.array, np.memmap)
    np.testing.assert_array_equal(d[1].numpy(), a[1])
    assert np.shares_memory(d.raw(0), d.array)
    np.testing.assert_array_equal(np.concatenate(list(d.channel(0))), a[..., 0])
    dn = ds.TetDataset(out, "train", normalize=True, mask_non_surface=True, edges=grid.edges)
    np.testing.assert_array_equal(dn[0].numpy(), ds.normalize(a[0], 2.0, grid.edges))
    # the next consolidation replaces it by shards and removes the single file
    doc = ds.consolidate(out)
    assert not (folder / "train.npy").exists() and "shards" in doc
    np.testing.assert_array_equal(ds.TetDataset(out, "train", False, False)[1].numpy(), a[1])


def test_shard_not_matching_splits_json_is_refused(tmp_path, grid):
    out, _ = _many(tmp_path, grid, {"s1": 3})
    doc = ds.consolidate(out, shard_size=2)
    path = out / "consolidated" / doc["shards"]["train"][1]["file"]
    np.save(path, np.zeros((2, len(grid.vertices), 7), np.float32))     # 2 rows, listed as 1
    d = ds.TetDataset(out, "train", normalize=False, mask_non_surface=False)
    d[0]
    with pytest.raises(ValueError, match="does not match"):
        d[2]
    # and a rerun notices the wrong size and rewrites it
    assert ds.consolidate(out, shard_size=2)["shards_written"] == 1
    assert ds.TetDataset(out, "train", normalize=False, mask_non_surface=False)[2].shape[0] == len(grid.vertices)


def test_streamed_pruning_equals_the_array_one(tmp_path, grid):
    from tetrapipe.diffusion.config import ModelConfig
    from tetrapipe.diffusion.hierarchy import build_hierarchy
    from tetrapipe.diffusion.prune import prune, surface_vertices

    out, _ = _many(tmp_path, grid, {"s1": 5, "s2": 2})
    ds.consolidate(out, shard_size=2)
    d = ds.TetDataset(out, "train", normalize=True, mask_non_surface=True, edges=grid.edges)
    sdf = np.stack([d.raw(i)[:, 0] for i in range(len(d))])        # what train used to pass
    first = surface_vertices(sdf[:1], grid.edges)
    assert not np.array_equal(first, surface_vertices(sdf, grid.edges))   # shapes differ
    np.testing.assert_array_equal(surface_vertices(d.channel(0, max_rows=1), grid.edges),
                                  surface_vertices(sdf, grid.edges))
    cfg = ModelConfig(resolutions=[8, 4], channels=[8, 8], num_blocks=[1, 1],
                      linear_attention=[True, False], attention=[False, True], dropout=[0.0, 0.0],
                      vit_depth=1, knn=[8], group_norm_groups=4, attention_heads=2,
                      attention_head_dim=4, vit_head_dim=4, fourier_dim=8, checkpoint=[False, False])
    h = build_hierarchy(cfg.resolutions, cache_dir=tmp_path / "cache", knn=cfg.knn, base=grid)
    for rings in (None, 0):
        a = prune(h, cfg, sdf, rings=rings)
        b = prune(h, cfg, d.channel(0, max_rows=3), rings=rings)
        assert a.stats == b.stats and a.stats["shapes"] == 7
        for ka, kb in zip(a.kept, b.kept):
            np.testing.assert_array_equal(ka, kb)
        np.testing.assert_array_equal(a.index, b.index)
    with pytest.raises(ValueError, match="vertices"):
        prune(h, cfg, iter([np.zeros((1, 5), np.float32)]))


def test_sdf_band_is_the_clipped_edge_distance_with_the_same_sign(grid):
    """sdf_band against scipy's breadth-first shortest paths from the surface vertices; rows
    of a batch are independent; the sign (all that marching tets reads) is kept; a shape
    without a surface stays +-1."""
    from scipy.sparse.csgraph import shortest_path

    v, e = grid.vertices, grid.edges
    inside = np.linalg.norm(v - [0.05, 0.0, -0.1], axis=1) < 0.3
    sdf = np.where(inside, -1.0, 1.0).astype(np.float32)
    n = len(v)
    adj = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    surf = np.nonzero(ds.surface_mask(sdf, e))[0]
    hops = shortest_path(adj, directed=False, unweighted=True, indices=surf).min(axis=0)
    for width in (1, 3):
        want = np.sign(sdf) * np.minimum(1.0, (hops + 1) / (width + 1))
        got = ds.sdf_band(sdf, e, width)
        np.testing.assert_allclose(got, want, atol=1e-6)
        assert got.dtype == np.float32 and (np.sign(got) == sdf).all()
    assert set(np.unique(np.abs(ds.sdf_band(sdf, e, 3)))) == {0.25, 0.5, 0.75, 1.0}
    batch = ds.sdf_band(np.stack([sdf, -sdf, np.ones(n, np.float32)]), e, 3)
    np.testing.assert_array_equal(batch[0], ds.sdf_band(sdf, e, 3))
    np.testing.assert_array_equal(batch[1], -batch[0])
    assert (batch[2] == 1.0).all()
    with pytest.raises(ValueError, match="width"):
        ds.sdf_band(sdf, e, 0)


def test_normalize_with_a_band_changes_only_the_sdf_channel(grid):
    v, e = grid.vertices, grid.edges
    rng = np.random.default_rng(0)
    x = np.empty((2, len(v), 7), np.float32)
    x[..., 0] = np.where(np.linalg.norm(v, axis=1) < 0.3, -1.0, 1.0)
    x[1, :, 0] *= -1
    x[..., 1:4] = rng.uniform(-3, 3, (2, len(v), 3))
    x[..., 4:7] = rng.uniform(0, 1, (2, len(v), 3))
    plain, band = ds.normalize(x, 2.0, e), ds.normalize(x, 2.0, e, band=2)
    np.testing.assert_array_equal(band[..., 1:], plain[..., 1:])
    np.testing.assert_array_equal(band[..., 0], ds.sdf_band(x[..., 0], e, 2))
    assert (np.sign(band[..., 0]) == np.sign(plain[..., 0])).all()
    with pytest.raises(ValueError, match="edges"):
        ds.normalize(x, 2.0, band=2)


def test_a_banded_dataset_builds_the_grid_adjacency_once(built, grid):
    """With an sdf band the dataset builds the grid's adjacency once (edge_adjacency) and its
    items equal sdf_band computed from scratch."""
    out, _ = built
    ds.consolidate(out)
    d = ds.TetDataset(out, "train", sdf_band=2)
    assert d._adjacency is None
    item = d[1].numpy()
    adj = d.adjacency
    assert adj is d.adjacency and adj.shape == (len(grid.vertices),) * 2
    assert adj.nnz == 2 * len(grid.edges)
    np.testing.assert_array_equal(item[:, 0], ds.sdf_band(d.raw(1)[:, 0], grid.edges, 2))
    assert ds.TetDataset(out, "train").adjacency is None
