"""TetraDiffusion interoperability (pipeline/export/td.py, td_export.export_td, `--grid`, `import --format td`).

TD's own loading and mesh-extraction steps are re-implemented here from its public code
(lib/Tetradata.py: the glob, the model-id rule, the all.csv assertion, the list unpacking,
``torch.tensor`` on each array, the mean-centred grid, ``v = tet_verts + 2/(2R) * deform *
2.0`` and marching on sign(sdf)), independently of tetrapipe's marching code, and run on
what tetrapipe exports. The grid files are two of TD's own (tests/data/td_grids, Apache-2.0).
"""
from __future__ import annotations

import csv
import json
import os
from glob import glob
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree
from typer.testing import CliRunner

from tetrapipe.pipeline import dataset as ds
from tetrapipe.pipeline import grid as G
from tetrapipe.pipeline import manifest as mf
from tetrapipe.pipeline import store
from tetrapipe.pipeline.export import td, td_export

GRIDS = Path(__file__).resolve().parent / "data" / "td_grids"     # TD's files, see NOTICE
TD16, TD32 = GRIDS / "16_tets.npz", GRIDS / "32_tets.npz"


# ------------------------------------------------------------------ TD's steps, re-implemented
def td_find(root: Path, synsets: list[str]) -> list[str]:
    """Tetradata._init_gt_iterative: the glob and the model-id rule."""
    files = []
    for s in synsets:
        files.extend(glob(f"{root}/{s}/*/*/sample.pth"))
    return files


def td_load(path: str):
    """``sdfs, deform, color = torch.load(name)`` then ``torch.tensor`` on each."""
    sdfs, deform, color = torch.load(path, map_location="cpu")
    return torch.tensor(sdfs), torch.tensor(deform), torch.tensor(color)


def td_sign_march(pos: np.ndarray, feats: np.ndarray, sdf: np.ndarray, tets: np.ndarray):
    """TD's marching_cube on sign(sdf): occupancy sdf > 0, one vertex per crossing edge,
    placed by its sdf weights (the midpoint for +-1); returns (verts, feats, faces as
    sorted vertex-index triples). Faces' orientation is not compared."""
    occ = sdf > 0
    e = tets[:, [0, 0, 0, 1, 1, 2]], tets[:, [1, 2, 3, 2, 3, 3]]
    a, b = np.minimum(*e).ravel(), np.maximum(*e).ravel()
    crossing = occ[a] != occ[b]
    pairs = np.unique(np.stack([a[crossing], b[crossing]], 1), axis=0)
    sa, sb = sdf[pairs[:, 0]], -sdf[pairs[:, 1]]
    w_a, w_b = sb / (sa + sb), sa / (sa + sb)       # TD: flip(sdf * [1, -1]) / sum
    verts = pos[pairs[:, 0]] * w_a[:, None] + pos[pairs[:, 1]] * w_b[:, None]
    vf = feats[pairs[:, 0]] * w_a[:, None] + feats[pairs[:, 1]] * w_b[:, None]
    # faces: per crossing tet its crossing edges (3 -> one triangle, 4 -> a quad split in two)
    index = {tuple(p): i for i, p in enumerate(pairs)}
    faces = []
    for t in tets[(occ[tets].sum(1) > 0) & (occ[tets].sum(1) < 4)]:
        ids = [index[(min(i, j), max(i, j))] for i, j in
               ((t[0], t[1]), (t[0], t[2]), (t[0], t[3]), (t[1], t[2]), (t[1], t[3]), (t[2], t[3]))
               if occ[i] != occ[j]]
        faces.append(tuple(sorted(ids)))
    return verts, vf, faces


def srgb(c: np.ndarray) -> np.ndarray:
    """linear -> sRGB (IEC 61966-2-1), written out independently of pipeline.export.td."""
    c = np.clip(c.astype(np.float64), 0, 1)
    return np.where(c <= 0.0031308, 12.92 * c, 1.055 * c ** (1 / 2.4) - 0.055)


# ------------------------------------------------------------------ grids
@pytest.mark.parametrize("path, r", [(TD16, 16), (TD32, 32)])
def test_quartet_grid_is_tds_grid_file(path, r):
    with np.load(path) as z:
        tv, tt = z["vertices"], z["indices"]
    q = G.build_grid(r, boundary="quartet")
    perm = td.lattice_permutation(q.vertices, r, tv)          # raises unless the sets match
    np.testing.assert_allclose((q.vertices[perm] + 1.0) / 2.0, tv, atol=1e-7)
    inv = np.empty_like(perm)
    inv[perm] = np.arange(len(perm))
    assert td_export._same_tets(inv[q.tets], tt)
    # the cube grid (our default) is another lattice convention: no exact mapping
    with pytest.raises(td.TDError):
        td.lattice_permutation(G.build_grid(r).vertices, r, tv)


def test_load_td_grid_keeps_order_and_records_the_frame():
    g = G.load_grid(TD32)
    with np.load(TD32) as z:
        tv = z["vertices"]
    assert g.resolution == 32 and g.num_vertices == len(tv) == 5034
    np.testing.assert_allclose(g.vertices, tv * 2 - 1, atol=1e-7)    # same order, our frame
    assert g.frame == {"lo": [0.0, 0.0, 0.0], "hi": [1.0, 1.0, 1.0]}
    meta = G.grid_meta(g)
    assert meta["frame"]["maps_to"] == [-1.0, 1.0] and meta["num_vertices"] == 5034
    with pytest.raises(ValueError, match="R=32"):
        G.resolve_grid(64, TD32)


def test_hierarchy_accepts_a_grid_file(tmp_path):
    from tetrapipe.diffusion.hierarchy import build_hierarchy

    base = G.load_grid(TD32)
    h = build_hierarchy([32, 24, 16], cache_dir=tmp_path, base=base)
    assert h.levels[0].grid.hash == base.hash and h.levels[0].num_vertices == 5034
    assert h.down[0].shape[0] == h.levels[1].num_vertices and h.up[0].shape[0] == 5034
    with pytest.raises(ValueError, match="R=32"):
        build_hierarchy([16, 8], cache_dir=tmp_path, base=base)


# ------------------------------------------------------------------ colour / units
def test_colour_and_units_conversions():
    c = np.random.default_rng(0).uniform(0, 1, (1000, 3)).astype(np.float32)
    lin = td.srgb_to_linear(c)
    np.testing.assert_allclose(srgb(lin), c, atol=2e-6)
    np.testing.assert_allclose(td.linear_to_srgb(lin), c, atol=2e-6)
    assert td.srgb_to_linear(np.float32([0.5]))[0] == pytest.approx(0.21404, abs=1e-5)
    d = np.float32([[1.5, -2.0, 0.25]])
    _, d_td, _ = td.to_td(np.float32([1]), d, np.float32([[0, 0, 0]]))
    np.testing.assert_array_equal(d_td, d / 2)
    np.testing.assert_array_equal(td.from_td(np.float32([1]), d_td, np.float32([[0, 0, 0]]))[1], d)


# ------------------------------------------------------------------ fit on TD's grid, export
@pytest.fixture(scope="module")
def td_build(procedural_tree, tmp_path_factory, prefect_harness):
    """One textured procedural toy shape fitted (smoke preset) on TD's 32_tets.npz."""
    from tetrapipe.flows.build import build_dataset

    out = tmp_path_factory.mktemp("td_build") / "out"
    summary = build_dataset(source=str(procedural_tree), out=str(out), preset="smoke", limit=1,
                            workers=1, grid=str(TD32))
    assert summary["done"] == 1
    return out


def test_build_on_a_grid_file_records_it(td_build):
    info = mf.read_build_info(td_build)
    assert info["resolution"] == 32 and info["num_vertices"] == 5034
    assert info["grid"]["file"] == "grid.npz" and info["grid"]["origin"] == str(TD32)
    assert (td_build / "grid.npz").read_bytes() == TD32.read_bytes()
    (folder,) = [p.parent for p in td_build.glob("*/*/meta.json")]
    meta = json.loads((folder / "meta.json").read_text())
    assert meta["grid"]["hash"] == G.load_grid(TD32).hash
    assert meta["grid"]["frame"]["lo"] == [0.0, 0.0, 0.0] and meta["num_vertices"] == 5034
    # the grid hash is part of the key: the same shape on the generated quartet grid differs
    key = store.record_key(meta["source_files"], meta["config_hash"], G.make_grid(32, boundary="quartet").hash)
    assert key != meta["key"]


def test_tds_loader_reads_the_export(td_build, tmp_path):
    dest = tmp_path / "td"
    paths = td_export.export_td(td_build, dest)
    (folder,) = [p.parent for p in td_build.glob("*/*/meta.json")]
    synset, model_id = folder.parent.name, folder.name
    files = td_find(dest, [synset])
    assert [Path(f) for f in files] == paths
    name = files[0]
    assert name.split("/")[-3] == model_id
    with open(dest / "all.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == ["id", "synsetId", "subSynsetId", "modelId", "split"]
    assert model_id in [r["modelId"] for r in rows] and rows[0]["split"] in ("train", "val", "test")
    sdf, deform, color = td_load(name)
    r = 32
    with np.load(dest / "tetrahedra" / str(r) / f"{r}_tets.npz") as z:
        tv, tt = z["vertices"], z["indices"]
    assert tv.dtype == np.float64 and tt.dtype == np.int64
    np.testing.assert_array_equal(tv, np.load(TD32)["vertices"])
    assert sdf.shape == (len(tv),) and deform.shape == (len(tv), 3) and color.shape == (len(tv), 3)
    assert sdf.dtype == deform.dtype == color.dtype == torch.float32

    # TD's get_mesh: centred grid, v = tet_verts + 2/(2R) * deform * 2.0, sign(sdf)
    centre = tv.mean(0)
    tet_verts = tv - centre
    s = torch.sign(sdf).numpy()
    v_def = tet_verts + 2 / (r * 2) * deform.numpy().astype(np.float64) * 2.0
    verts, vcol, faces = td_sign_march(v_def, color.numpy().astype(np.float64), s, tt)
    mv, mf_ = sm_read(folder / "mesh.ply")
    ours = (mv.astype(np.float64) + 1.0) / 2.0 - centre        # our frame -> TD's
    tris = {tuple(sorted(f)) for f in faces if len(f) == 3}
    quads = [f for f in faces if len(f) == 4]
    assert len(verts) == len(ours) and len(tris) + 2 * len(quads) == len(mf_)
    dist, nearest = cKDTree(ours).query(verts)
    cell = 1.0 / r
    assert dist.max() < 1e-5 * cell
    assert len(np.unique(nearest)) == len(ours)                  # a bijection
    # same triangles; a crossing tet with four crossing edges is a quad both split in two
    # (the diagonal is each side's table's choice)
    ours_f = {tuple(sorted(f)) for f in mf_.tolist()}
    mapped_tris = {tuple(sorted(nearest[list(f)])) for f in tris}
    assert mapped_tris <= ours_f
    rest = ours_f - mapped_tris
    covered = {}
    for q in quads:
        qs = set(nearest[list(q)].tolist())
        halves = [f for f in rest if set(f) <= qs]
        assert len(halves) == 2 and set(halves[0]) | set(halves[1]) == qs
        covered.update(dict.fromkeys(halves))
    assert set(covered) == rest
    # colours: TD's are the record's sRGB numbers, unconverted (TD's srgb_to_rgb and
    # rgb_to_srgb return their input: tests/test_linear_colour.py)
    rec = store.read_record(folder)
    np.testing.assert_array_equal(color.numpy(), rec.color)
    np.testing.assert_array_equal(deform.numpy() * 2, rec.deform)


def sm_read(path: Path):
    import trimesh

    m = trimesh.load(path, process=False)
    return np.asarray(m.vertices), np.asarray(m.faces)


def test_export_import_export_is_identical(td_build, procedural_tree, tmp_path):
    a, b, imp = tmp_path / "a", tmp_path / "b", tmp_path / "imported"
    td_export.export_td(td_build, a)
    summary = td.import_td(a, imp, a / "tetrahedra" / "32" / "32_tets.npz",
                           meshes=procedural_tree)
    assert summary.imported == 1 and summary.failed == 0 and summary.scored == 1
    td_export.export_td(imp, b)
    # the data files; the dataset card (README.md) describes each export's own source
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file() and p.name != "README.md")
    assert files == sorted(p.relative_to(b) for p in b.rglob("*")
                           if p.is_file() and p.name != "README.md")
    for f in files:
        assert (a / f).read_bytes() == (b / f).read_bytes(), f
    # the imported record: same arrays as the fit's, scored against its source mesh
    (orig,) = [p.parent for p in td_build.glob("*/*/meta.json")]
    rel = orig.relative_to(td_build)
    r0, r1 = store.read_record(orig), store.read_record(imp / rel)
    np.testing.assert_array_equal(r0.sdf, r1.sdf)
    np.testing.assert_array_equal(r0.deform, r1.deform)
    np.testing.assert_array_equal(r0.color, r1.color)
    assert r1.meta["imported"]["format"] == "td"
    assert r1.meta["metrics"]["chamfer_l1"] == pytest.approx(r0.meta["metrics"]["chamfer_l1"], rel=0.05)
    # OUT is a dataset: status via the manifest, consolidate on the file's grid
    doc = ds.consolidate(imp)
    assert doc["num_vertices"] == 5034 and doc["grid_file"] == "grid.npz"
    assert ds.dataset_grid(imp).hash == G.load_grid(TD32).hash


def test_import_without_meshes_says_imported_and_isolates_bad_files(td_build, tmp_path):
    src = tmp_path / "src"
    td_export.export_td(td_build, src)
    (good,) = src.glob("*/*/mesh_data/sample.pth")
    synset = good.parts[-4]
    bad = src / synset / "broken" / "mesh_data" / "sample.pth"
    bad.parent.mkdir(parents=True)
    bad.write_bytes(b"not a pickle at all")
    short = src / synset / "short" / "mesh_data" / "sample.pth"
    short.parent.mkdir(parents=True)
    td.write_sample(short, np.ones(10, np.float32), np.zeros((10, 3), np.float32),
                    np.zeros((10, 3), np.float32))
    # TD's own files hold numpy arrays: those load too (weights_only with numpy allow-listed)
    native = src / synset / "native" / "mesh_data" / "sample.pth"
    native.parent.mkdir(parents=True)
    arrays = td.read_sample(good)
    torch.save([a.copy() for a in arrays], native)
    # a pickle that would run code when loaded is refused, and runs nothing
    marker = tmp_path / "pwned"
    evil = src / synset / "evil" / "mesh_data" / "sample.pth"
    evil.parent.mkdir(parents=True)

    class Evil:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    torch.save([Evil()], evil)
    out = tmp_path / "imp"
    summary = td.import_td(src, out, TD32)
    assert summary.imported == 2 and summary.failed == 3 and summary.scored == 0
    reasons = {f["model_id"]: f["message"] for f in summary.failures}
    assert set(reasons) == {"broken", "short", "evil"}
    assert "10 vertices, the grid file has 5034" in reasons["short"]
    assert not marker.exists()
    meta = json.loads((mf.record_folder(out, synset, "native") / "meta.json").read_text())
    assert meta["metrics"] == {"status": "imported"}
    entries = mf.Manifest(out).read()
    assert entries[f"{synset}/native"]["status"] == "done"
    assert entries[f"{synset}/evil"]["status"] == "failed"
    assert not entries[f"{synset}/native"]["low_quality"]


def test_td_grid_maps_a_quartet_dataset_by_coordinates(tmp_path):
    r = 16
    grid = G.make_grid(r, boundary="quartet")
    out = tmp_path / "out"
    rng = np.random.default_rng(3)
    v = grid.vertices.astype(np.float64)
    sdf = np.where(np.linalg.norm(v, axis=1) < 0.6, -1.0, 1.0).astype(np.float32)
    deform = rng.uniform(-2, 2, (len(v), 3)).astype(np.float32)
    color = rng.uniform(0, 1, (len(v), 3)).astype(np.float32)
    meta = {"key": "k", "metrics": {"fscore_h": 1.0}, "grid": G.grid_meta(grid)}
    store.write_record(mf.record_folder(out, "s", "m"), sdf=sdf, deform=deform, color=color, meta=meta)
    mf.Manifest(out).append({"synset": "s", "model_id": "m", "status": "done", "record_key": "k",
                             "split": "val"})
    # without --td-grid it exports in Quartet's own order (tests/test_quartet_order.py)
    with pytest.raises(td.TDError):
        td_export.export_td(out, tmp_path / "refused", td_grid=TD32)     # another R
    assert not (tmp_path / "refused").exists()
    dest = tmp_path / "td"
    (p,) = td_export.export_td(out, dest, td_grid=TD16)
    s_td, d_td, c_td = td_load(str(p))
    with np.load(TD16) as z:
        tv = z["vertices"]
    # every TD vertex carries the values of our vertex at the same coordinates
    k = cKDTree((v + 1) / 2).query(tv)
    assert k[0].max() < 1e-7
    np.testing.assert_array_equal(s_td.numpy(), sdf[k[1]])
    np.testing.assert_array_equal(d_td.numpy(), deform[k[1]] / 2)
    np.testing.assert_array_equal(c_td.numpy(), color[k[1]])
    assert list(csv.DictReader(open(dest / "all.csv")))[0]["split"] == "val"


def test_export_refuses_unsafe_names_from_the_manifest(tmp_path):
    grid = G.load_grid(TD16)
    out = tmp_path / "out"
    v = grid.vertices
    sdf = np.where(np.linalg.norm(v, axis=1) < 0.6, -1.0, 1.0).astype(np.float32)
    z = np.zeros((len(v), 3), np.float32)
    # a crafted manifest line naming synset "..": its record folder resolves to tmp_path/m,
    # and an export that trusted it would write DEST/../m/mesh_data/sample.pth
    store.write_record(tmp_path / "m", sdf=sdf, deform=z, color=z,
                       meta={"key": "k", "grid": G.grid_meta(grid), "metrics": {"fscore_h": 1.0}})
    mf.Manifest(out).append({"synset": "..", "model_id": "m", "status": "done", "record_key": "k"})
    with pytest.raises(td.TDError, match="unsafe synset"):
        td_export.export_td(out, tmp_path / "dest")
    assert not (tmp_path / "dest").exists() and not (tmp_path / "m" / "mesh_data").exists()


def test_cli_grid_conflicts_exit_2(tmp_path, procedural_tree):
    from tetrapipe.flows.cli import app

    runner = CliRunner()
    mesh = next(procedural_tree.rglob("model_normalized.obj"))
    res = runner.invoke(app, ["fit", str(mesh), str(tmp_path / "r"), "--grid", str(TD32),
                              "--resolution", "64"])
    assert res.exit_code == 2 and "R=32" in res.output
    res = runner.invoke(app, ["build", str(procedural_tree), str(tmp_path / "o"), "--grid",
                              str(TD32), "--resolution", "64"])
    assert res.exit_code == 2 and "R=32" in res.output and not (tmp_path / "o" / "build.json").exists()
    res = runner.invoke(app, ["import", str(tmp_path), str(tmp_path / "i"), "--grid", str(TD32)])
    assert res.exit_code == 2 and "no <synset>/<model_id>" in res.output


def test_train_and_sample_on_a_grid_file(td_build, tmp_path):
    """The model side runs on TD's grid: hierarchy level 0 is the file's grid (pruned with the
    toy preset's rings), the run keeps a copy of it, and sampling needs no dataset."""
    from tetrapipe.diffusion import sample as sm
    from tetrapipe.diffusion import train as tr
    from tetrapipe.diffusion.config import ModelConfig

    ds.consolidate(td_build, include_low_quality=True)
    run = tmp_path / "run"
    tr.train(td_build, run, tr.TrainConfig.toy(steps=2, seed=0, checkpoint_every=2),
             ModelConfig.toy())
    assert (run / "grid.npz").read_bytes() == TD32.read_bytes()
    doc = sm.sample(run, tmp_path / "s", count=1, steps=2, seed=0, preview=False)
    with np.load(doc["samples"][0]["npz"]) as z:
        assert z["sdf"].shape == (5034,)
