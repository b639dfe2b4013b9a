"""`export --format td --with-hierarchy` (issue 24, item 3): every file TetraDiffusion's loader
opens, read back the way TD's public code reads them.

TD's code re-implemented here (boneseva/TetraDiffusion): lib/Tetradata.py's MeshLoader
(`tetrahedra/{grid_res}/{i}_tets.npz` 'vertices' / 'indices' for i in cube_range,
`torch.load(neighbors_{i}_sorted.pth).int()` for i in cube_range, `torch.load(upsample_{i}_
sorted.pth)[0]` for cube_range[:-1], `torch.load(downsample_{i}_sorted.pth)[0]` for
cube_range[1:]), its sample glob and pandas all.csv assert; lib/ops/TetraConv.py's TetraConv
(-1 -> max(table) + 1, one zero row padded, the gathered (b, m, 16, c) rows viewed as
(b m, 16 c) against a (out, kernel c) weight viewed as (16 c, -1)); lib/GridPruning.py's
tetra_subdivide2 through the downsample chain (mask_cube) and lib/UVIT.py's pairing of tables
and levels.
"""
from __future__ import annotations

import os
from glob import glob
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from typer.testing import CliRunner

from tetrapipe.diffusion import td_hierarchy as th
from tetrapipe.flows.cli import app
from tetrapipe.pipeline import manifest as mf
from tetrapipe.pipeline import store
from tetrapipe.pipeline.export import td
from tetrapipe.pipeline.grid import build_edges, grid_meta, make_grid
from tetrapipe.pipeline.quartet import quartet_cube

TD16 = Path(__file__).parent / "data" / "td_grids" / "16_tets.npz"
pd = pytest.importorskip("pandas")


def quartet_dataset(out: Path, r: int, shapes: list[tuple[str, str, str]]) -> None:
    """Synthetic done records on make_grid(r, 'quartet') (what `build --boundary quartet` fits on)."""
    grid = make_grid(r, boundary="quartet")
    v = grid.vertices.astype(np.float64)
    rng = np.random.default_rng(0)
    for i, (synset, model_id, split) in enumerate(shapes):
        sdf = np.where(np.linalg.norm(v, axis=1) < 0.4 + 0.1 * i, -1.0, 1.0).astype(np.float32)
        deform = rng.uniform(-0.4, 0.4, (len(v), 3)).astype(np.float32)
        color = rng.uniform(0, 1, (len(v), 3)).astype(np.float32)
        key = f"k-{synset}-{model_id}"
        store.write_record(mf.record_folder(out, synset, model_id), sdf=sdf, deform=deform,
                           color=color, meta={"key": key, "metrics": {"fscore_h": 0.99},
                                              "grid": grid_meta(grid)})
        mf.Manifest(out).append({"synset": synset, "model_id": model_id, "status": "done",
                                 "record_key": key, "split": split})
    mf.write_build_info(out, {"source": "/data/ShapeNetCore.v2", "preset": "smoke",
                              "config_hash": "c0ffee", "grid": grid_meta(grid),
                              "grid_hash": grid.hash, "resolution": r, "state": "completed",
                              "quality": {"minimum": {"fscore_h": 0.9}, "maximum": {}}})


# ------------------------------------------------------------------ TD's code, re-implemented
def td_load_hierarchy(root: Path, grid_res: int, cube_range: list[int]):
    """MeshLoader.__init__'s file loading, relative to the folder TD runs in."""
    cwd = os.getcwd()
    os.chdir(root)
    try:
        vertices = [torch.tensor(np.load(f"tetrahedra/{grid_res}/{i}_tets.npz")["vertices"],
                                 dtype=torch.float32) for i in cube_range]
        tets = [torch.tensor(np.load(f"tetrahedra/{grid_res}/{i}_tets.npz")["indices"],
                             dtype=torch.int32) for i in cube_range]
        raw_nb = [torch.load(f"tetrahedra/{grid_res}/neighbors_{i}_sorted.pth",
                             map_location="cpu") for i in cube_range]
        neighbors = [t.int() for t in raw_nb]
        up_raw = [torch.load(f"tetrahedra/{grid_res}/upsample_{i}_sorted.pth", map_location="cpu")
                  for i in cube_range[:-1]]
        down_raw = [torch.load(f"tetrahedra/{grid_res}/downsample_{i}_sorted.pth",
                               map_location="cpu") for i in cube_range[1:]]
    finally:
        os.chdir(cwd)
    return vertices, tets, raw_nb, neighbors, up_raw, down_raw


def td_tetraconv(features: torch.Tensor, table: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """TetraConv.__init__ + forward: features (b, n_src, c), table (m, 16), weights (out, 16 c)."""
    idx = table.clone()
    idx[idx == -1] = torch.max(idx) + 1
    f = torch.nn.functional.pad(features, (0, 0, 0, 1, 0, 0), value=0)
    unfold = f.index_select(1, idx.reshape(-1)).view(f.shape[0], *idx.shape, f.shape[2])
    b, m, k, c = unfold.size()
    return torch.matmul(unfold.view(b * m, k * c), weights.view(k * c, -1)).view(b, m, -1)


def tetraconv_reference(features, table, weights):
    """What a TetraConv means: sum over the slots that hold a vertex (missing ones read 0)."""
    b, _, c = features.shape
    w = weights.view(table.shape[1], c, -1)
    out = torch.zeros(b, table.shape[0], w.shape[2], dtype=features.dtype)
    for s in range(table.shape[1]):
        ok = table[:, s] >= 0
        out[:, ok] += features[:, table[ok, s].long()] @ w[s]
    return out


def td_tetra_subdivide2(features, parents):
    """GridPruning.tetra_subdivide2 (mask_cube's step through a table)."""
    p = parents.clone()
    p[p == -1] = torch.max(p) + 1
    f = torch.nn.functional.pad(features, (0, 0, 0, 1, 0, 0), value=0)
    return f.index_select(1, p.reshape(-1)).view(f.shape[0], *p.shape, f.shape[2]).mean(2)


# ------------------------------------------------------------------------------- the test
@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("tdh")
    out, dest = tmp / "out", tmp / "td"
    quartet_dataset(out, 32, [("02691156", "plane1", "train"), ("02691156", "plane2", "test"),
                              ("03790512", "bike1", "train")])
    r = CliRunner().invoke(app, ["export", str(out), str(dest), "--format", "td",
                                 "--with-hierarchy", "--no-progress"])
    assert r.exit_code == 0, r.output
    return out, dest, r


def test_tds_loader_reads_the_whole_hierarchy(exported):
    out, dest, res = exported
    cfg = yaml.safe_load((dest / td.PATH_YAML).read_text())
    grid_res, cube_range = cfg["dataset"]["grid_res"], cfg["dataset"]["cube_range"]
    assert grid_res == 32 and cube_range == [8, 12, 16, 24, 32]
    assert cfg["data_path"] == str(dest.resolve()) and cfg["dataset"]["train_split"] is True
    assert sorted(cfg["dataset"]["shapenet_ids"]) == ["02691156", "03790512"]
    assert "cube_range [8, 12, 16, 24, 32]" in res.stderr
    vertices, tets, raw_nb, neighbors, up_raw, down_raw = td_load_hierarchy(dest, grid_res, cube_range)
    n = [len(v) for v in vertices]
    assert n == [120, 344, 742, 2252, 5034]
    # grids: Quartet's own output at every level; R=16 equals TD's own file byte for byte
    for r_, v, t in zip(cube_range, vertices, tets):
        qv, qt = quartet_cube(r_)
        np.testing.assert_array_equal(v.numpy(), qv.astype(np.float32))
        np.testing.assert_array_equal(t.numpy(), qt)
    with np.load(TD16) as z, np.load(dest / "tetrahedra/32/16_tets.npz") as ours:
        np.testing.assert_array_equal(z["vertices"], ours["vertices"])
        np.testing.assert_array_equal(z["indices"], ours["indices"])
        assert ours["vertices"].dtype == np.float64 and ours["indices"].dtype == np.int64
    # neighbours: a plain int64 (N, 16) tensor; slot 0 itself; the rest exactly the tet edges
    for i, (t_raw, t) in enumerate(zip(raw_nb, neighbors)):
        assert type(t_raw) is torch.Tensor and t_raw.dtype == torch.int64
        assert tuple(t_raw.shape) == (n[i], 16) and t_raw.is_contiguous()
        a = t_raw.numpy()
        assert (a[:, 0] == np.arange(n[i])).all() and a.min() >= -1
        rows, cols = np.nonzero(a[:, 1:] >= 0)
        nb = a[:, 1:][rows, cols]
        got = np.unique(np.stack([np.minimum(rows, nb), np.maximum(rows, nb)], 1), axis=0)
        edges, _ = build_edges(tets[i].numpy().astype(np.int64), n[i])
        np.testing.assert_array_equal(got, edges)
        assert len(got) * 2 == len(nb)                   # each edge once per end, no repeats
    # up / down: (1, N_rows, 16) int64, `[0]` gives the table, indices into level r
    assert len(up_raw) == len(down_raw) == 4
    for j in range(4):
        up, down = up_raw[j], down_raw[j]
        assert up.dtype == down.dtype == torch.int64 and up.dim() == down.dim() == 3
        assert tuple(up.shape) == (1, n[j + 1], 16)          # rows: the finer level
        assert tuple(down.shape) == (1, n[j], 16)            # rows: the coarser level
        assert 0 <= int(up[0].min()) and int(up[0].max()) == n[j] - 1        # into level j
        assert 0 <= int(down[0].min()) and int(down[0].max()) == n[j + 1] - 1  # into level j+1
    # the last-vertex rule: TD's max + 1 padding lands on its zero row in every table
    tables = ([(t, n[i]) for i, t in enumerate(neighbors)]
              + [(u[0], n[j]) for j, u in enumerate(up_raw)]
              + [(d[0], n[j + 1]) for j, d in enumerate(down_raw)])
    for t, n_src in tables:
        assert int(t.max()) + 1 == n_src


def test_tds_tetraconv_runs_every_table(exported):
    """UVIT's pairing: neighbors[-down] on level -down's features; downsample[-down] maps level
    -down to the next coarser; upsample[-down] the coarser to level -down. TD's TetraConv
    (max + 1 padding, 16-column weight view) equals the plain sum over present slots."""
    _, dest, _ = exported
    cube_range = [8, 12, 16, 24, 32]
    vertices, _, _, neighbors, up_raw, down_raw = td_load_hierarchy(dest, 32, cube_range)
    upsample, downsample = [u[0] for u in up_raw], [d[0] for d in down_raw]
    g = torch.Generator().manual_seed(0)
    c, out_c = 4, 3
    w = torch.randn(out_c, 16 * c, generator=g, dtype=torch.float64)
    x = torch.randn(2, len(vertices[-1]), c, generator=g, dtype=torch.float64)
    for level in range(len(cube_range) - 1, 0, -1):          # the encoder: fine -> coarse
        nb = neighbors[level]
        np.testing.assert_allclose(td_tetraconv(x, nb, w), tetraconv_reference(x, nb, w),
                                   rtol=1e-10, atol=1e-10)
        down = downsample[level - 1]                          # downsample_<cube_range[level]>
        y = td_tetraconv(x, down, w)
        assert y.shape == (2, len(vertices[level - 1]), out_c)
        np.testing.assert_allclose(y, tetraconv_reference(x, down, w), rtol=1e-10, atol=1e-10)
        x = torch.randn(2, len(vertices[level - 1]), c, generator=g, dtype=torch.float64)
    for level in range(len(cube_range) - 1):                 # the decoder: coarse -> fine
        up = upsample[level]                                  # upsample_<cube_range[level]>
        y = td_tetraconv(x, up, w)
        assert y.shape == (2, len(vertices[level + 1]), out_c)
        np.testing.assert_allclose(y, tetraconv_reference(x, up, w), rtol=1e-10, atol=1e-10)
        x = torch.randn(2, len(vertices[level + 1]), c, generator=g, dtype=torch.float64)
    # mask_cube: a keep-mask (NaN = keep) pushed down the levels keeps every level's shape
    mask = torch.zeros(1, len(vertices[-1]), 1)
    mask[0, :50] = torch.nan
    for i in reversed(range(len(downsample))):
        mask = td_tetra_subdivide2(mask, downsample[i])
        assert mask.shape == (1, len(vertices[i]), 1) and torch.isnan(mask).any()


def test_tds_sample_glob_and_all_csv_accept_the_export(exported):
    _, dest, _ = exported
    splits = pd.read_csv(dest / "all.csv")
    files = []
    for shapenetid in ["02691156", "03790512"]:
        files += glob(f"{dest}/{shapenetid}/*/*/sample.pth")
    assert len(files) == 3
    n = len(np.load(dest / "tetrahedra/32/32_tets.npz")["vertices"])
    for name in files:
        model_id = name.split("/")[-3]
        assert model_id in splits["modelId"].values
        sdf, deform, color = torch.load(name, map_location="cpu")
        assert sdf.shape == (n,) and deform.shape == color.shape == (n, 3)


def test_last_vertex_rule_is_repaired_when_a_table_misses_it():
    coarse, fine = (th.lattice_grid(*quartet_cube(r), r) for r in (8, 12))
    tab, _ = th.knn_table(fine, coarse, 16)
    n = fine.num_vertices
    broken = np.where(tab == n - 1, -1, tab)                  # nobody lists the last vertex
    assert not th.last_vertex_rule(broken, n)
    # what TD does with it: max + 1 = n - 1 is a real vertex, so every -1 slot reads its
    # features instead of zeros
    feats = torch.zeros(1, n, 1, dtype=torch.float64)
    feats[0, n - 1] = 1.0
    w = torch.ones(1, 16, dtype=torch.float64)
    wrong = td_tetraconv(feats, torch.from_numpy(broken), w)
    assert wrong.abs().sum() > 0                              # it should be exactly 0
    fixed = broken.copy()
    assert th._repair_last_vertex(fixed, fine, coarse) == 1
    assert th.last_vertex_rule(fixed, n) and (fixed != broken).sum() == 1
    row = int(np.nonzero((fixed == n - 1).any(1))[0][0])
    d = ((coarse.vertices - fine.vertices[n - 1]) ** 2).sum(1)
    assert d[row] == d.min()                                  # the nearest row got it
    ref = tetraconv_reference(feats, torch.from_numpy(fixed), w)
    np.testing.assert_allclose(td_tetraconv(feats, torch.from_numpy(fixed), w), ref)


def test_cube_range_choices_and_snippet():
    assert td.td_cube_range(128) == [32, 48, 64, 96, 128]          # TD's config
    assert td.td_cube_range(32) == [8, 12, 16, 24, 32]
    assert td.td_cube_range(64) == [16, 24, 32, 48, 64]
    assert td.td_cube_range(16) == [8, 12, 16]
    with pytest.raises(td.TDError, match="end at"):
        td.check_cube_range([8, 16], 32)
    with pytest.raises(td.TDError, match="multiples of 4"):
        td.check_cube_range([10, 32], 32)
    cfg = yaml.safe_load(td.path_yaml(16, [8, 12, 16], "/x", ["02691156"], False))
    net = cfg["network"]
    assert all(len(v) == 3 for v in net.values())
    assert net["downsample"] == [True, True, False] and net["upsample"] == [False, True, True]
    assert net["attentions"][-1] is True and net["channel_multiplier"] == [1, 1, 8]
    assert "network" not in yaml.safe_load(td.path_yaml(32, [8, 12, 16, 24, 32], "/x", [], False))
    # R=128's grid (spacing 0.007812) is off its lattice by ~0.012 cells: snapped, one to one
    v = np.array([[0.0, 0.0, 0.0], [0.007812 * 3, 0.5, 1.0]])
    g = th.lattice_grid(v, np.zeros((0, 4), np.int64), 128)
    assert np.allclose((g.vertices + 1) / 2 * 128, [[0, 0, 0], [3, 64, 128]])
    with pytest.raises(td.TDError, match="off the lattice"):
        th.lattice_grid(v + 0.1 / 128, np.zeros((0, 4), np.int64), 128)


def test_export_without_hierarchy_removes_the_earlier_tables(exported, tmp_path):
    import shutil

    out, dest0, _ = exported
    dest = tmp_path / "td"
    shutil.copytree(dest0, dest)
    r = CliRunner().invoke(app, ["export", str(out), str(dest), "--no-progress",
                                 "--cube-range", "16,32"])
    assert r.exit_code == 2 and "--with-hierarchy" in r.stderr
    r = CliRunner().invoke(app, ["export", str(out), str(dest), "--with-hierarchy",
                                 "--cube-range", "16,32", "--no-progress"])
    assert r.exit_code == 0, r.output
    names = sorted(p.name for p in (dest / "tetrahedra/32").iterdir())
    assert names == ["16_tets.npz", "32_tets.npz", "downsample_32_sorted.pth",
                     "neighbors_16_sorted.pth", "neighbors_32_sorted.pth",
                     "upsample_16_sorted.pth"]
    r = CliRunner().invoke(app, ["export", str(out), str(dest), "--no-progress"])
    assert r.exit_code == 0, r.output
    assert sorted(p.name for p in (dest / "tetrahedra/32").iterdir()) == ["32_tets.npz"]
    assert not (dest / td.PATH_YAML).exists()
    assert len(list(dest.glob("*/*/mesh_data/sample.pth"))) == 3
