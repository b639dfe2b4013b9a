"""Colour space between tetrapipe and TetraDiffusion (issue 24, item 1).

What TD's public code (boneseva/TetraDiffusion) does with colour: its nvdiffrec-derived
``preprocessing/render/util.py`` has ``srgb_to_rgb`` and ``rgb_to_srgb``, but both ``return f``
on their first line (the conversions after it are dead code). So TD fits the texture's own
numbers (sRGB-encoded, /255), stores them in sample.pth, and its extraction
(lib/Tetradata.py ``get_mesh``: sign(sdf), one vertex at the midpoint of each crossing edge,
colour the plain mean of the two grid colours) writes them as ``clamp(c, 0, 1) * 255`` uint8
vertex colours (lib/ops/Utils.py ``save_mesh``) with no conversion. TD's "linear" space is
the stored sRGB numbers; interpolating them is what tetrapipe's marching does.

So: records keep sRGB, the fit, renderer and marching interpolate those numbers, the export
writes them unconverted, and then TD's extraction of an export equals mesh.ply at every
surface vertex. Before this, the export wrote srgb_to_linear(colour), which TD shows as it is
(far darker); interpolating in linear light instead would put 0.735 at a black/white edge's
midpoint where TD puts 0.5.

TD's steps are re-implemented here in numpy from its code, independently of tetrapipe's
marching; the grid is TD's own 32_tets.npz (tests/data/td_grids, see NOTICE).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from tetrapipe.pipeline import grid as G
from tetrapipe.pipeline import manifest as mf
from tetrapipe.pipeline import store
from tetrapipe.pipeline.export import td, td_export
from tetrapipe.pipeline.marching import marching_tets, tet_edge_table

TD32 = Path(__file__).resolve().parent / "data" / "td_grids" / "32_tets.npz"
R = 32


def srgb_to_lin(c):
    """IEC 61966-2-1, written out here (not pipeline.export.td's)."""
    c = np.clip(np.asarray(c, np.float64), 0, 1)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def lin_to_srgb(c):
    c = np.clip(np.asarray(c, np.float64), 0, 1)
    return np.where(c <= 0.0031308, 12.92 * c, 1.055 * c ** (1 / 2.4) - 0.055)


def td_get_mesh(tv: np.ndarray, tt: np.ndarray, sdf, deform, color):
    """TD's Tetradata.get_mesh + save_mesh on one sample: centred grid,
    v = tet_verts + 2/(2R) * deform * 2.0, sign(sdf), occupancy sdf > 0, a vertex per crossing
    edge weighted by flip(sdf * [1, -1]) / sum (the midpoint at +-1), colours alike.
    Returns (verts (M, 3) in TD's frame, colours (M, 3) float, TD's uint8 colours)."""
    s = np.sign(np.asarray(sdf, np.float64))
    pos = tv - tv.mean(0) + 2 / (R * 2) * np.asarray(deform, np.float64) * 2.0
    occ = s > 0
    e0, e1 = tt[:, [0, 0, 0, 1, 1, 2]].ravel(), tt[:, [1, 2, 3, 2, 3, 3]].ravel()
    a, b = np.minimum(e0, e1), np.maximum(e0, e1)
    cut = occ[a] != occ[b]
    pairs = np.unique(np.stack([a[cut], b[cut]], 1), axis=0)
    w = np.stack([s[pairs[:, 0]], -s[pairs[:, 1]]], 1)
    w = w[:, ::-1] / w.sum(1, keepdims=True)
    feats = np.concatenate([pos, np.asarray(color, np.float64)], 1)
    out = (feats[pairs] * w[:, :, None]).sum(1)
    col = out[:, 3:]
    as_uint8 = torch.from_numpy(np.clip(col, 0, 1) * 255).to(torch.uint8).numpy()  # TD truncates
    return out[:, :3], col, as_uint8, pairs


def read_ply(path):
    import trimesh

    m = trimesh.load(path, process=False)
    return np.asarray(m.vertices, np.float64), np.asarray(m.visual.vertex_colors)[:, :3]


# ------------------------------------------------------------------ marching: stored numbers
def test_marching_interpolates_the_stored_numbers_as_td_does():
    v = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    tets = torch.tensor([[0, 1, 2, 3]])
    col = torch.tensor([[0.0, 0, 0], [1, 1, 1], [1, 1, 1], [1, 1, 1]])   # black inside
    mv, _, mc = marching_tets(v, tets, torch.tensor([-1.0, 1, 1, 1]), col)
    # sign(sdf): three black/white edges, each vertex at the midpoint with TD's mean 0.5
    # (linear light would give lin_to_srgb(0.5) = 0.735 here, which TD never computes)
    np.testing.assert_allclose(mc.numpy(), 0.5, atol=1e-7)
    assert lin_to_srgb(0.5) == pytest.approx(0.7354, abs=1e-4)
    # a continuous sdf: the same weights as the positions, on the stored numbers
    mv, _, mc = marching_tets(v, tets, torch.tensor([-0.25, 0.75, 0.75, 0.75]), col)
    np.testing.assert_allclose(mc.numpy(), 0.25, atol=1e-6)
    np.testing.assert_allclose(np.sort(mv.numpy().max(1)), 0.25, atol=1e-6)


def test_marching_colours_equal_tds_rule_on_its_grid():
    with np.load(TD32) as z:
        tv, tt = z["vertices"], z["indices"]
    rng = np.random.default_rng(0)
    sdf = np.where(np.linalg.norm(tv - 0.5, axis=1) < 0.3 + 0.05 * rng.standard_normal(len(tv)),
                   -1.0, 1.0).astype(np.float32)
    color = rng.uniform(0, 1, (len(tv), 3)).astype(np.float32)
    deform = rng.uniform(-0.4, 0.4, (len(tv), 3)).astype(np.float32)    # TD units
    ours = torch.from_numpy((tv - tv.mean(0) + deform / R * 2 * 1.0).astype(np.float32))
    s = marching_tets(ours, torch.from_numpy(tt), torch.from_numpy(sdf), torch.from_numpy(color),
                      return_indices=True)
    tverts, tcol, _, pairs = td_get_mesh(tv, tt, sdf, deform, color)
    edges, _ = tet_edge_table(tt)
    np.testing.assert_array_equal(edges.numpy()[s[3].numpy()], pairs)   # same edges, same order
    np.testing.assert_allclose(s[0].numpy(), tverts, atol=1e-6)
    np.testing.assert_allclose(s[2].numpy(), tcol, atol=1e-6)


# ------------------------------------------------------------------ a fitted textured record
@pytest.fixture(scope="module")
def fitted(procedural_meshes, tmp_path_factory):
    """The textured toy chair fitted (smoke preset) on make_grid(32, "quartet"): a dataset
    folder with one done record."""
    from tetrapipe.fitting.fit import fit_shape
    from tetrapipe.fitting.record import write_fit_record
    from tetrapipe.flows.presets import fit_config
    from tetrapipe.pipeline.ingest import load_shape

    shape = load_shape(procedural_meshes["chair"])
    assert any(m.texture is not None for m in shape.materials)
    grid = G.make_grid(R, boundary="quartet")
    cfg = fit_config("smoke", resolution=R)
    out = tmp_path_factory.mktemp("linear_colour") / "out"
    folder = mf.record_folder(out, "03001627", "chair")
    res = fit_shape(shape, grid, cfg)
    write_fit_record(folder, shape, grid, cfg, res)
    meta = store.read_record(folder).meta
    mf.Manifest(out).append({"synset": "03001627", "model_id": "chair", "status": "done",
                             "record_key": meta["key"], "split": "train"})
    return out, folder


def test_tds_extraction_of_an_export_equals_mesh_ply(fitted, tmp_path):
    out, folder = fitted
    dest = tmp_path / "td"
    (p,) = td_export.export_td(out, dest)            # Quartet's order: TD's own grid file
    with np.load(dest / "tetrahedra" / "32" / "32_tets.npz") as z:
        tv, tt = z["vertices"], z["indices"]
    with np.load(TD32) as z:
        np.testing.assert_array_equal(tv, z["vertices"])
        np.testing.assert_array_equal(tt, z["indices"])
    sdf, deform, color = (t.numpy() for t in torch.load(p, map_location="cpu"))
    rec = store.read_record(folder)
    assert set(np.unique(rec.sdf)) <= {-1.0, 1.0}
    perm = td.lattice_permutation(G.make_grid(R, boundary="quartet").vertices, R, tv)
    np.testing.assert_array_equal(color, rec.color[perm])            # unconverted
    verts, col, col8, pairs = td_get_mesh(tv, tt, sdf, deform, color)
    mv, mc = read_ply(folder / "mesh.ply")
    ours = (mv + 1.0) / 2.0 - tv.mean(0)
    dist, k = cKDTree(ours).query(verts)
    assert len(verts) == len(mv) > 500 and dist.max() < 1e-4 / R
    assert len(np.unique(k)) == len(mv)                              # one to one
    ply = mc[k].astype(np.float64) / 255
    assert np.abs(col - ply).max() <= 0.5 / 255 + 1e-6               # every surface vertex
    assert np.abs(col8.astype(int) - mc[k].astype(int)).max() <= 1   # TD's bytes (truncated)
    # the texture reaches the surface, and the check sees the colour space: interpolating in
    # linear light, or exporting srgb_to_linear (the code before), would be far off here
    ends = color[pairs]                                              # (M, 2, 3)
    assert col.std(0).min() > 0.03 and np.abs(ends[:, 0] - ends[:, 1]).max() > 0.3
    assert np.abs(lin_to_srgb(srgb_to_lin(ends).mean(1)) - ply).max() > 10 / 255
    assert np.abs(srgb_to_lin(ends).mean(1) - ply).max() > 0.1


# ------------------------------------------------------------------ import and its version
def test_import_keeps_tds_colour_and_older_imports_are_stale(fitted, tmp_path, monkeypatch):
    from tetrapipe.flows.status import build_status

    out, _ = fitted
    src = tmp_path / "td"
    (p,) = td_export.export_td(out, src)
    grid_file = src / "tetrahedra" / "32" / "32_tets.npz"
    c_td = torch.load(p, map_location="cpu")[2].numpy()
    imp = tmp_path / "imp"
    td.import_td(src, imp, grid_file)
    (folder,) = [q.parent for q in imp.glob("*/*/meta.json")]
    rec = store.read_record(folder)
    np.testing.assert_array_equal(rec.color, c_td)                   # bit for bit
    assert store.read_extra(folder, "color_linear") is None
    assert rec.meta["config_hash"] == td.IMPORT_CONFIG_HASH == "import-td-v2"
    with np.load(grid_file) as z:
        _, col, _, _ = td_get_mesh(z["vertices"], z["indices"], *torch.load(p, map_location="cpu"))
    _, mc = read_ply(folder / "mesh.ply")        # on the file's grid: TD's vertex order
    assert len(mc) == len(col) and np.abs(col - mc / 255).max() <= 0.5 / 255 + 1e-6
    assert build_status(imp)["done"] == 1

    # an import made by the code before (import-td-v1: colour converted linear -> sRGB)
    old = tmp_path / "old"
    with monkeypatch.context() as m:
        m.setattr(td, "IMPORT_CONFIG_HASH", "import-td-v1")
        m.setattr(td, "from_td", lambda s, d, c: (s, d * 2, td.linear_to_srgb(c)))
        td.import_td(src, old, grid_file)
    assert mf.read_build_info(old)["config_hash"] == "import-td-v1"
    doc = build_status(old)
    assert (doc["done"], doc["stale"]) == (0, 1)                     # not silently kept
    td.import_td(src, old, grid_file)                               # the same OUT, no --force
    doc = build_status(old)
    assert (doc["done"], doc["stale"]) == (1, 0)
    (folder,) = [q.parent for q in old.glob("*/*/meta.json")]
    np.testing.assert_array_equal(store.read_record(folder).color, c_td)
