"""tetrapipe.diffusion.sample (noise, slerp, the sample call and its preview function),
tetrapipe.diffusion.extract (mesh extraction), tetrapipe.pipeline.meshio (mesh files), tetrapipe.fitting.preview (the
preview sheet) and the evaluate flow's mesh collection and metrics (flows/evaluate.py)."""
from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh
from PIL import Image
from scipy.optimize import linear_sum_assignment
from test_train import R, TinyConfig, tiny_factory, write_dataset
from typer.testing import CliRunner

from tetrapipe.diffusion import sample as sm
from tetrapipe.diffusion import train as tr
from tetrapipe.diffusion import train_log
from tetrapipe.diffusion.extract import extract_mesh
from tetrapipe.fitting.preview import preview_grid
from tetrapipe.flows import demo
from tetrapipe.flows.build_config import DEFAULT_MAX_FAILED
from tetrapipe.flows.cli import app
from tetrapipe.flows.evaluate import evaluate_folders, mesh_files, point_clouds
from tetrapipe.pipeline import manifest as mf
from tetrapipe.pipeline import store
from tetrapipe.pipeline.errors import ShapeError
from tetrapipe.pipeline.grid import make_grid
from tetrapipe.pipeline.meshio import glb_bytes, read_mesh, write_mesh


# ---------------------------------------------------------------------------- noise
def test_seed_noise_is_reproducible_and_continues_the_generator():
    a, ga = sm.seed_noise(7, (5, 7))
    b, gb = sm.seed_noise(7, (5, 7))
    assert torch.equal(a, b) and torch.equal(torch.randn(3, generator=ga), torch.randn(3, generator=gb))
    g = torch.Generator().manual_seed(7)
    assert torch.equal(a, torch.randn(5, 7, generator=g))
    assert not torch.equal(a, sm.seed_noise(8, (5, 7))[0])


def test_slerp_endpoints_norm_and_constant_angular_speed():
    za, _ = sm.seed_noise(1, (400, 7))
    zb, _ = sm.seed_noise(2, (400, 7))
    assert torch.allclose(sm.slerp(za, zb, 0.0), za, atol=1e-6)
    assert torch.allclose(sm.slerp(za, zb, 1.0), zb, atol=1e-6)
    zb = zb * (za.norm() / zb.norm())        # equal norms: the angle moves linearly in t

    def angle(x, y):
        x, y = x.double().ravel(), y.double().ravel()
        return float(torch.arccos((x @ y) / (x.norm() * y.norm())))

    total = angle(za, zb)
    for t in (0.25, 0.5, 0.8):
        m = sm.slerp(za, zb, t)
        # on the great circle: angle from a is t * total, from b (1 - t) * total
        assert angle(za, m) == pytest.approx(t * total, abs=1e-5)
        assert angle(m, zb) == pytest.approx((1 - t) * total, abs=1e-5)
        # the norm is kept (a straight line would shrink it by cos(angle / 2))
        assert float(m.norm()) == pytest.approx(float(za.norm()), rel=1e-5)
    assert float(((za + zb) / 2).norm()) < 0.8 * float(sm.slerp(za, zb, 0.5).norm())
    # parallel inputs: the straight line
    assert torch.allclose(sm.slerp(za, 2 * za, 0.5), 1.5 * za, atol=1e-5)


# ---------------------------------------------------------------------------- meshes
def _sphere_raw(grid, radius=0.55, seed=0):
    rng = np.random.default_rng(seed)
    v = grid.vertices.astype(np.float64)
    raw = np.zeros((len(v), 7), np.float32)
    raw[:, 0] = np.where(np.linalg.norm(v, axis=1) < radius, -1.0, 1.0)
    raw[:, 1:4] = rng.uniform(-0.4, 0.4, (len(v), 3))
    raw[:, 4:7] = rng.uniform(0, 1, (len(v), 3))
    return raw


def test_extract_mesh_puts_vertices_at_deformed_edge_midpoints_with_mean_colour():
    grid = make_grid(16)
    raw = _sphere_raw(grid)
    raw[:, 0] *= 0.3           # magnitude must not matter: extraction uses the sign
    v, f, c = extract_mesh(raw, grid)
    assert len(f) > 100 and f.max() < len(v)
    pos = grid.vertices + raw[:, 1:4] * grid.spacing
    e = grid.edges
    inside = raw[:, 0] < 0
    cross = e[inside[e[:, 0]] != inside[e[:, 1]]]
    assert len(cross) == len(v)
    mids = 0.5 * (pos[cross[:, 0]] + pos[cross[:, 1]])
    cols = 0.5 * (raw[cross[:, 0], 4:7] + raw[cross[:, 1], 4:7])
    order = np.lexsort(mids.T)
    got = np.lexsort(v.T)
    np.testing.assert_allclose(v[got], mids[order], atol=1e-6)
    np.testing.assert_allclose(c[got], cols[order], atol=1e-6)
    # a closed surface around the sphere: every edge shared by two faces
    tm = trimesh.Trimesh(v, f, process=False)
    assert tm.is_watertight and tm.volume > 0


def test_ply_and_glb_keep_vertices_faces_and_colours(tmp_path):
    grid = make_grid(16)
    v, f, c = extract_mesh(_sphere_raw(grid), grid)
    paths = write_mesh(tmp_path / "m", v, f, c)
    want = (np.clip(c, 0, 1) * 255 + 0.5).astype(np.uint8)
    for key in ("ply", "glb"):
        m = trimesh.load(paths[key], force="mesh", process=False)
        np.testing.assert_allclose(m.vertices, v, atol=1e-6)
        np.testing.assert_array_equal(m.faces, f)
        np.testing.assert_array_equal(np.asarray(m.visual.vertex_colors)[:, :3], want)
        rv, rf = read_mesh(paths[key])
        np.testing.assert_allclose(rv, v, atol=1e-6)
        np.testing.assert_array_equal(rf, f)


def test_read_mesh_names_the_bad_file(tmp_path):
    bad = tmp_path / "bad.ply"
    bad.write_bytes(b"ply\nformat nonsense\n\x00\x01")
    with pytest.raises(ShapeError) as e:
        read_mesh(bad)
    assert e.value.reason == "unreadable" and str(bad) in str(e.value)


def test_preview_grid_tiles_one_render_per_mesh():
    grid = make_grid(16)
    mesh = extract_mesh(_sphere_raw(grid), grid)
    empty = (np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int64), np.zeros((0, 3), np.float32))
    png = preview_grid([mesh, empty, mesh], tile=48)
    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
    assert img.shape == (96, 96, 3)                       # 2 x 2 tiles for 3 meshes
    tiles = [img[:48, :48], img[:48, 48:], img[48:, :48], img[48:, 48:]]
    # the sphere covers the tile centre, not its corner; the empty mesh is uniform grey;
    # the unused fourth tile is white
    assert (tiles[0][24, 24] != 255).any() and (tiles[0][1, 1] == 255).all()
    assert (tiles[1] == 200).all() and (tiles[3] == 255).all()
    np.testing.assert_array_equal(tiles[0], tiles[2])


# ---------------------------------------------------------------------------- sampling
@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("sample")
    out = write_dataset(root / "out", shapes=2)
    tr.train(out, root / "run", tr.TrainConfig(steps=20, batch_size=2, lr=1e-2, warmup_steps=0,
                                               checkpoint_every=20, log_every=10),
             TinyConfig(), model_factory=tiny_factory)
    return root / "run"


def _sample(run_dir, out, **kw):
    kw.setdefault("steps", 4)
    kw.setdefault("preview_tile", 32)
    kw.setdefault("preview", preview_grid)
    return sm.sample(run_dir, out, model_factory=tiny_factory, **kw)


def test_sample_writes_meshes_arrays_preview_and_index(trained_run, tmp_path):
    doc = _sample(trained_run, tmp_path / "s", count=3, seed=10)
    assert [e["name"] for e in doc["samples"]] == ["sample_000", "sample_001", "sample_002"]
    assert [e["seed"] for e in doc["samples"]] == [10, 11, 12]
    assert doc["step"] == 20 and doc["steps"] == 4 and doc["resolution"] == R
    n = make_grid(R).num_vertices
    for e in doc["samples"]:
        with np.load(e["npz"]) as z:
            assert z["sdf"].shape == (n,) and z["deform"].shape == (n, 3)
            assert z["color"].min() >= 0 and z["color"].max() <= 1
            # deformation in units of h, within the dataset's bound (2 h: clipped x in [-1, 1])
            assert np.abs(z["deform"]).max() <= 2.0 + 1e-6
        v, f = read_mesh(e["ply"])
        assert len(f) == e["faces"] and len(v) == e["vertices"]
    assert Image.open(tmp_path / "s" / "preview.png").size == (64, 64)
    assert json.loads((tmp_path / "s" / "samples.json").read_text())["seed"] == 10


def test_a_sample_depends_on_its_own_seed_only(trained_run, tmp_path):
    a = _sample(trained_run, tmp_path / "a", count=3, seed=0, preview=False)
    b = _sample(trained_run, tmp_path / "b", count=1, seed=2, preview=False)
    c = _sample(trained_run, tmp_path / "c", count=1, seed=2, preview=False)
    za, zb, zc = (np.load(d["samples"][k]["npz"])["sdf"] for d, k in ((a, 2), (b, 0), (c, 0)))
    np.testing.assert_array_equal(za, zb)
    np.testing.assert_array_equal(zb, zc)
    assert not np.array_equal(np.load(a["samples"][0]["npz"])["deform"],
                              np.load(a["samples"][1]["npz"])["deform"])


def test_interpolation_frames_start_at_seed_a_and_move_smoothly(trained_run, tmp_path):
    plain = _sample(trained_run, tmp_path / "p", count=1, seed=4, preview=False)
    doc = _sample(trained_run, tmp_path / "i", interpolate=(4, 9), frames=5)
    assert [e["name"] for e in doc["samples"]] == [f"frame_{k:03d}" for k in range(5)]
    np.testing.assert_allclose([e["t"] for e in doc["samples"]], np.linspace(0, 1, 5))
    first = np.load(doc["samples"][0]["npz"])
    ref = np.load(plain["samples"][0]["npz"])
    for k in ("sdf", "deform", "color"):
        np.testing.assert_array_equal(first[k], ref[k])
    assert Image.open(tmp_path / "i" / "preview.png").size == (5 * 32, 32)
    # consecutive frames differ less than the two ends do
    d = [np.load(e["npz"])["deform"] for e in doc["samples"]]
    ends = np.abs(d[-1] - d[0]).mean()
    assert max(np.abs(d[k + 1] - d[k]).mean() for k in range(4)) < ends
    with pytest.raises(ValueError, match="frames"):
        _sample(trained_run, tmp_path / "x", interpolate=(1, 2), frames=1)


def test_sample_hands_its_meshes_to_the_preview_function_it_is_given(trained_run, tmp_path):
    calls = []

    def fake_preview(meshes, tile, columns, labels):
        calls.append((meshes, tile, columns, labels))
        return b"not really a png"

    doc = _sample(trained_run, tmp_path / "s", count=2, seed=5, preview=fake_preview,
                  preview_tile=40)
    assert len(calls) == 1
    meshes, tile, columns, labels = calls[0]
    assert len(meshes) == 2 and tile == 40 and columns is None and labels == ["5", "6"]
    for (v, f, c), e in zip(meshes, doc["samples"]):
        # the meshes written to disk, with per-vertex colours in [0, 1]
        assert v.shape == (e["vertices"], 3) and f.shape == (e["faces"], 3) and c.shape == v.shape
        assert c.size == 0 or (c.min() >= 0 and c.max() <= 1)
        rv, rf = read_mesh(e["ply"])
        np.testing.assert_allclose(rv, v, atol=1e-6)
        np.testing.assert_array_equal(rf, f)
    assert (tmp_path / "s" / sm.PREVIEW_NAME).read_bytes() == b"not really a png"
    assert doc["preview"] == str(tmp_path / "s" / sm.PREVIEW_NAME)
    # no preview function: no file, and the key says so
    doc = _sample(trained_run, tmp_path / "n", count=1, preview=None)
    assert doc["preview"] is None and not (tmp_path / "n" / sm.PREVIEW_NAME).exists()
    # the sampler has no renderer of its own: True (or any non-function) is refused up front
    for bad in (True, "yes"):
        with pytest.raises(TypeError, match="tetrapipe.fitting.preview.preview_grid"):
            _sample(trained_run, tmp_path / "t", count=1, preview=bad)
    assert not (tmp_path / "t").exists()


def test_sample_needs_a_trained_run(tmp_path):
    with pytest.raises(FileNotFoundError, match="train first"):
        sm.sample(tmp_path / "nothing", tmp_path / "out", 1)


# ---------------------------------------------------------------------------- evaluation
def _write_meshes(folder, sizes, kind="box"):
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for k, s in enumerate(sizes):
        m = (trimesh.creation.box(extents=(s, 0.5 * s, 0.8)) if kind == "box"
             else trimesh.creation.icosphere(subdivisions=2, radius=s))
        p = folder / f"m{k}.ply"
        m.export(p)
        paths.append(p)
    return paths


def test_mesh_files_one_per_stem_ply_first_hidden_skipped(tmp_path):
    grid = make_grid(16)
    v, f, c = extract_mesh(_sphere_raw(grid), grid)
    write_mesh(tmp_path / "s" / "sample_000", v, f, c)
    write_mesh(tmp_path / "s" / "sample_001", v, f, c)
    (tmp_path / "s" / "only.glb").write_bytes(glb_bytes(v, f, c))
    (tmp_path / "s" / ".work").mkdir()
    (tmp_path / "s" / ".work" / "x.ply").write_bytes(b"")
    (tmp_path / "s" / "notes.txt").write_text("-")
    got = [p.relative_to(tmp_path / "s").as_posix() for p in mesh_files(tmp_path / "s")]
    assert got == ["only.glb", "sample_000.ply", "sample_001.ply"]
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="no meshes"):
        mesh_files(tmp_path / "empty")
    with pytest.raises(FileNotFoundError, match="not a folder"):
        mesh_files(tmp_path / "missing")


def test_mesh_files_of_a_built_dataset_are_its_records_meshes(tmp_path):
    grid = make_grid(R)
    out = write_dataset(tmp_path / "out", shapes=2)
    # give the records meshes (write_dataset's have none): the fitted mesh of each record
    for k in range(2):
        folder = mf.record_folder(out, "s", f"m{k}")
        rec = store.read_record(folder)
        raw = np.concatenate([rec.sdf[:, None], rec.deform, rec.color], 1)
        store.write_record(folder, sdf=rec.sdf, deform=rec.deform, color=rec.color, meta=rec.meta,
                           mesh=extract_mesh(raw, grid))
    files = mesh_files(out)
    assert [p.parent.name for p in files] == ["m0", "m1"] and all(p.name == "mesh.ply" for p in files)


def _brute_cd(a, b):
    d = np.linalg.norm(a[:, None] - b[None], axis=2) ** 2
    return d.min(1).mean() + d.min(0).mean()


def test_evaluate_folders_matches_a_brute_force_reference(tmp_path):
    s_files = _write_meshes(tmp_path / "s", [0.6, 0.9, 1.2])
    r_files = _write_meshes(tmp_path / "r", [0.3, 0.5], kind="sphere")
    doc = evaluate_folders(tmp_path / "s", tmp_path / "r", n_points=128, emd_max_pairs=100)
    assert doc["samples"] == 3 and doc["refs"] == 2 and doc["emd"]["method"] == "exact"
    assert doc["sample_files"] == [str(p) for p in s_files]
    sc, _, _ = point_clouds(s_files, 128, 0)
    rc, _, _ = point_clouds(r_files, 128, 100_003)
    d_sr = np.array([[_brute_cd(a, b) for b in rc] for a in sc])
    d_ss = np.array([[_brute_cd(a, b) if i != j else np.inf for j, b in enumerate(sc)] for i, a in enumerate(sc)])
    d_rr = np.array([[_brute_cd(a, b) if i != j else np.inf for j, b in enumerate(rc)] for i, a in enumerate(rc)])
    assert doc["cd"]["MMD"] == pytest.approx(d_sr.min(0).mean(), rel=1e-9)
    assert doc["cd"]["COV"] == pytest.approx(len(set(d_sr.argmin(1))) / 2)
    # 1-NN: each cloud's nearest other cloud, labelled by its set
    full = np.block([[d_ss, d_sr], [d_sr.T, d_rr]])
    lab = np.r_[np.ones(3, bool), np.zeros(2, bool)]
    assert doc["cd"]["1-NNA"] == pytest.approx((lab[full.argmin(1)] == lab).mean())
    # EMD (exact, mean matched distance) by assignment on the same clouds
    def brute_emd(a, b):
        cost = np.linalg.norm(a[:, None] - b[None], axis=2)
        r, c = linear_sum_assignment(cost)
        return cost[r, c].mean()

    e_sr = np.array([[brute_emd(a, b) for b in rc] for a in sc])
    assert doc["emd"]["MMD"] == pytest.approx(e_sr.min(0).mean(), rel=1e-9)


def test_evaluating_copies_of_the_references(tmp_path):
    _write_meshes(tmp_path / "r", [0.5, 1.0, 1.5])
    _write_meshes(tmp_path / "s", [0.5, 1.0, 1.5])
    (tmp_path / "s" / "empty.ply").write_bytes(
        trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), int)).export(file_type="ply"))
    doc = evaluate_folders(tmp_path / "s", tmp_path / "r", n_points=640, emd_max_pairs=0)
    assert doc["skipped_samples"] == [{"path": str(tmp_path / "s" / "empty.ply"), "reason": "no_faces"}]
    assert doc["samples"] == 3
    # every reference is some sample's nearest, and each cloud's nearest is its copy
    assert doc["cd"]["COV"] == 1.0 and doc["emd"]["COV"] == 1.0
    assert doc["cd"]["1-NNA"] == 0.0 and doc["emd"]["1-NNA"] == 0.0
    # a budget of 0 pairs forces subset EMD (512 of the 640 points)
    assert doc["emd"]["method"] == "subset" and doc["emd"]["points"] == 512


@pytest.mark.slow
def test_evaluate_cli_json_and_text(tmp_path, prefect_harness):
    _write_meshes(tmp_path / "r", [0.5, 1.0])
    _write_meshes(tmp_path / "s", [0.6, 1.1])
    res = CliRunner().invoke(app, ["evaluate", str(tmp_path / "s"), str(tmp_path / "r"),
                                   "--points", "128", "--json"])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert doc["samples"] == 2 and doc["emd"]["method"] == "exact" and 0 <= doc["cd"]["1-NNA"] <= 1
    res = CliRunner().invoke(app, ["evaluate", str(tmp_path / "s"), str(tmp_path / "r"),
                                   "--points", "128"])
    assert res.exit_code == 0 and "EMD: exact" in res.stdout and "1-NNA" in res.stdout
    res = CliRunner().invoke(app, ["evaluate", str(tmp_path / "nothing"), str(tmp_path / "r")])
    assert res.exit_code == 2


# ---------------------------------------------------------------------------- the demo's second half
@pytest.mark.slow
def test_demo_trains_then_samples_and_says_where(tmp_path, prefect_harness, monkeypatch):
    """run_demo after its build: the train flow (toy model at the dataset's R) and the sample
    flow, with the paths printed; the build's exit status 3 is passed through; --no-train
    stops after the build. The build itself (real fits) is tests/test_build_flow.py's:
    here it is replaced by one that writes a small dataset and reports a failed entry."""
    calls = []

    max_failed = {}

    def fake_build(*, source, out, **kw):
        calls.append((kw["preset"], Path(out).name, kw.get("split_csv")))
        max_failed[Path(out).name] = kw.get("max_failed", DEFAULT_MAX_FAILED)
        write_dataset(out, shapes=2, resolution=16)
        return 3

    monkeypatch.setattr(demo, "run_build_cli", fake_build)
    monkeypatch.setattr(demo, "build_status", lambda out, src: {"out": str(out)})
    monkeypatch.setattr(demo, "format_status", lambda doc: f"status of {doc['out']}")
    lines = []
    code = demo.run_demo(tmp_path / "d", preset="smoke", train_steps=3, samples=2,
                         sample_steps=2, category_count=6, echo=lines.append, err=lines.append)
    text = "\n".join(lines)
    # the toy tree with the given preset, then the category (oracle, with its split CSV)
    cat_src = tmp_path / "d" / "category-source"
    assert code == 3 and calls == [("smoke", "dataset", None), ("oracle", "category", cat_src / "split.csv")]
    # the toy tree's malformed entries (4 of 11 model folders, one without a mesh) fail on
    # purpose: the default --max-failed 0.05 would make that build Failed (exit 4)
    assert max_failed["dataset"] >= 3 / 10 and max_failed["category"] == DEFAULT_MAX_FAILED
    assert len(list((cat_src / "02958343").iterdir())) == 6 and (cat_src / "split.csv").is_file()
    # the demo's category is drawn in solid colours (no texture patterns)
    mtl = next((cat_src / "02958343").glob("*/models/model_normalized.mtl")).read_text()
    assert "map_Kd" not in mtl
    run, samples = tmp_path / "d" / "run", tmp_path / "d" / "samples"
    summary = json.loads((run / tr.SUMMARY_NAME).read_text())
    assert summary["step"] == 3 and summary["shapes"] == 2 and summary["resolution"] == 16
    assert (run / tr.CHECKPOINT_NAME).is_file() and (run / train_log.LOSS_PNG_NAME).is_file()
    doc = json.loads((samples / sm.SAMPLES_NAME).read_text())
    assert [e["seed"] for e in doc["samples"]] == [0, 1] and doc["steps"] == 2
    for e in doc["samples"]:
        assert (samples / f"{e['name']}.ply").is_file() and (samples / f"{e['name']}.glb").is_file()
        assert e["ply"] in text
    assert (samples / sm.PREVIEW_NAME).is_file()
    assert str(run / train_log.LOSS_PNG_NAME) in text and f"samples: {samples}" in text
    run_cfg = json.loads((run / tr.CONFIG_NAME).read_text())
    assert run_cfg["data"]["folder"].endswith("category/consolidated")
    # the demo's preset (tetrapipe.flows.demo.DEMO_TRAIN_PRESET: x-prediction on standardised channels,
    # the small network, 2 threads)
    assert run_cfg["train"]["standardize"] and run_cfg["diffusion"]["prediction"] == "x"
    assert run_cfg["train"]["threads"] == demo.DEMO_TRAIN_THREADS == 2
    assert run_cfg["model"]["channels"] == [16, 32, 64]
    assert len(run_cfg["diffusion"]["channel_stds"]) == 7
    # category none: the model trains on the toy tree's dataset; an unknown category is refused
    calls.clear()
    assert demo.run_demo(tmp_path / "g", preset="smoke", train_steps=1, samples=1, sample_steps=1,
                         category=None, echo=lines.append, err=lines.append) == 3
    assert calls == [("smoke", "dataset", None)] and not (tmp_path / "g" / "category").exists()
    assert demo.run_demo(tmp_path / "h", category="sofa", echo=lines.append, err=lines.append) == 2
    assert "unknown category 'sofa'" in lines[-1]

    lines.clear()
    assert demo.run_demo(tmp_path / "e", train=False, echo=lines.append, err=lines.append) == 3
    assert not (tmp_path / "e" / "run").exists() and "trained" not in "\n".join(lines)
    assert demo.run_demo(tmp_path / "f", samples=0, echo=lines.append, err=lines.append) == 2
