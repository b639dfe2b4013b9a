"""Regression tests for issue 27 ("Hardening, second review"), every item but 14 (the Dask
allow-list). Each test names its item; the hostile files come from bench/hostile_inputs.py
(at small sizes here)."""
from __future__ import annotations

import json
import os
import re
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from tetrapipe.flows.cli import app
from tetrapipe.pipeline import atomic, store
from tetrapipe.pipeline import dataset as ds
from tetrapipe.pipeline import grid as G
from tetrapipe.pipeline import manifest as mf
from tetrapipe.pipeline.errors import ShapeError
from tetrapipe.pipeline.export import td, td_export
from tetrapipe.pipeline.ingest import count_elements, load_shape
from tetrapipe.pipeline.lock import BuildLock
from tetrapipe.pipeline.shapenet import discover
from tetrapipe.pipeline.statcache import StatCache

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
import hostile_inputs as H  # noqa: E402

TD16 = ROOT / "tests" / "data" / "td_grids" / "16_tets.npz"
cli = CliRunner()
N16 = G.load_grid(TD16).num_vertices


def _td_tree(root: Path, names=(("02691156", "a"), ("02691156", "b"), ("02691156", "c")),
             splits: dict | None = None) -> Path:
    rng = np.random.default_rng(0)
    for synset, model in names:
        p = root / synset / model / "mesh_data" / "sample.pth"
        p.parent.mkdir(parents=True, exist_ok=True)
        sdf = np.where(rng.random(N16) < 0.3, -1.0, 1.0).astype(np.float32)
        td.write_sample(p, sdf, rng.uniform(-0.2, 0.2, (N16, 3)).astype(np.float32),
                        rng.random((N16, 3)).astype(np.float32))
    if splits:
        td.write_splits_csv(root / "all.csv", [("02691156", m, s) for m, s in splits.items()])
    return root


@pytest.fixture()
def imported(tmp_path) -> Path:
    out = tmp_path / "out"
    td.import_td(_td_tree(tmp_path / "td"), out, TD16)
    return out


def _refused_fast(fn, match: str, seconds: float = 2.0):
    t = time.perf_counter()
    with pytest.raises(ValueError, match=match):
        fn()
    assert time.perf_counter() - t < seconds


def _cli_in_fresh_interpreter(argv: list, modules: tuple) -> tuple[int, list, str]:
    """Run `tetrapipe ARGV` in a new interpreter: (exit code, which of `modules` it loaded,
    stderr). A refusal that never loads torch & co. costs only the CLI's start-up."""
    import subprocess

    code = ("import sys\nfrom tetrapipe.flows.cli import main\n"
            f"sys.argv = ['tetrapipe', *{[str(a) for a in argv]!r}]\n"
            "try:\n    main()\nexcept SystemExit as e:\n"
            f"    print(e.code, sorted(m for m in {tuple(modules)!r} if m in sys.modules))\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    code_s, _, loaded = r.stdout.strip().split("\n")[-1].partition(" ")
    assert code_s.lstrip("-").isdigit(), r.stdout + r.stderr
    return int(code_s), eval(loaded), r.stderr     # a list literal printed by the child


# ------------------------------------------------------------------------ item 1 and 15: grids
def test_item1_tiny_grid_is_refused_fast(tmp_path):
    _refused_fast(lambda: G.load_grid(H.tiny_grid(tmp_path / "t9.npz")), "use 4 of its 12")
    _refused_fast(lambda: G.load_grid(H.tiny_grid(tmp_path / "t5.npz", 1e-5)), "not a tet grid")


def test_item1_import_refuses_a_bad_grid_before_loading_torch(tmp_path):
    """`tetrapipe import --grid BAD` exits 2 from the grid check alone: torch, trimesh and the
    import code are never loaded (the whole command stays far below the review's bounds)."""
    (tmp_path / "td").mkdir()
    code, loaded, err = _cli_in_fresh_interpreter(
        ["import", tmp_path / "td", tmp_path / "o", "--grid", H.tiny_grid(tmp_path / "t9.npz")],
        ("torch", "trimesh"))
    assert (code, loaded) == (2, []), err
    assert "use 4 of its 12" in err and not (tmp_path / "o").exists()


def test_item1_infer_resolution_is_capped_and_bounded():
    v = np.array([[-1, -1, -1], [1, 1, 1], [-1, -1 + 1e-9, -1]], np.float64)
    _refused_fast(lambda: G._infer_resolution(v, np.array([[0, 2]])), "implausible resolution")
    assert G.MAX_RESOLUTION >= 192           # the paper192 preset stays loadable


def test_item1_grid_that_does_not_span_its_bbox_is_refused(tmp_path):
    g = G.build_grid(8)
    keep = g.tets[np.all(g.vertices[g.tets][..., 0] < 0, axis=1)]      # half the cube
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], np.float32)
    v = np.concatenate([g.vertices, corners])
    np.savez(tmp_path / "half.npz", vertices=v, indices=keep)
    _refused_fast(lambda: G.load_grid(tmp_path / "half.npz"), "span|fill|use")


def test_item15_five_copies_of_one_tet_and_overflow(tmp_path):
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], np.float64)
    np.savez(tmp_path / "five.npz", vertices=v, indices=np.repeat([[0, 1, 2, 3]], 5, axis=0))
    _refused_fast(lambda: G.load_grid(tmp_path / "five.npz"), "duplicate")
    g = G.build_grid(4)
    big = g.vertices.astype(np.float64)
    big[0] = [-1e308, 0, 0]
    big[1] = [1e308, 0, 0]
    np.savez(tmp_path / "huge.npz", vertices=big, indices=g.tets)
    _refused_fast(lambda: G.load_grid(tmp_path / "huge.npz"), "overflow")


def test_item1_real_grids_still_load():
    assert G.load_grid(TD16).resolution == 16


def test_item1_documents_cannot_ask_for_a_huge_grid():
    _refused_fast(lambda: G.grid_from_doc({"resolution": 512, "source": "a15"}), "above the cap")


# ------------------------------------------------------------------------ item 2: bombs
def test_item2_grid_bomb_refused_before_decompressing(tmp_path):
    p = H.grid_bomb(tmp_path / "bomb.npz", n=5_000_000)          # 120 MB declared, ~0.1 MB file
    assert p.stat().st_size < 1_000_000
    _refused_fast(lambda: G.load_grid(p), "declares shape")
    with pytest.raises(ValueError, match="declare"):
        td.grid_arrays(H.grid_bomb(tmp_path / "bomb2.npz", n=50_000_000))


def test_item2_sample_bomb_refused_before_decompressing(tmp_path):
    p = H.sample_bomb(tmp_path / "sample.pth", n=2_000_000)    # 24 MB declared per storage
    _refused_fast(lambda: td.read_sample(p, 200_000), "declare")     # zip directory
    _refused_fast(lambda: td.read_sample(p, N16), "more than a sample")   # file size


def test_item2_import_of_a_sample_bomb_never_loads_torch(tmp_path):
    """`tetrapipe import` of a tree whose only sample.pth is a deflate bomb fails that shape
    (exit 3, a failed manifest entry) from the zip directory alone: torch, trimesh and the
    metric code are never loaded, so the whole command stays within numpy's start-up."""
    p = tmp_path / "td" / "02691156" / "bomb" / "mesh_data" / "sample.pth"
    p.parent.mkdir(parents=True)
    H.sample_bomb(p, n=2_000_000)
    grid = Path(__file__).parent / "data" / "td_grids" / "16_tets.npz"
    code, loaded, err = _cli_in_fresh_interpreter(
        ["import", tmp_path / "td", tmp_path / "o", "--grid", grid, "--no-progress"],
        ("torch", "trimesh", "igl"))
    assert (code, loaded) == (3, []), err
    assert "imported 0, failed 1" in err
    entry = json.loads((tmp_path / "o" / "manifest.jsonl").read_text().splitlines()[0])
    assert (entry["model_id"], entry["status"]) == ("bomb", "failed")


def test_item2_record_sample_bomb_refused(imported):
    folder = imported / "02691156" / "a"
    with __import__("zipfile").ZipFile(folder / store.SAMPLE_NAME, "w",
                                       __import__("zipfile").ZIP_DEFLATED) as zf:
        H._deflated_member(zf, "sdf.npy", H.npy_header((4_000_000,), "<f8"), 32_000_000)
    _refused_fast(lambda: store.read_record(folder), "declare")


# ------------------------------------------------------------------------ item 3: polygons
def test_item3_polygon_corners_count_as_triangles(tmp_path):
    p = H.polygon_obj(tmp_path / "poly.obj", corners=6_000_000)
    t = time.perf_counter()
    with pytest.raises(ShapeError, match="too_large"):
        load_shape(p)
    assert time.perf_counter() - t < 2.0
    assert count_elements(p, b"v 0 0 0\nf 1 2 3 4 5\nf 1 2 3\n", ".obj")[1] == 4
    ply = (b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
           b"property float z\nelement face 1\nproperty list uchar int vertex_indices\n"
           b"end_header\n0 0 0\n1 0 0\n0 1 0\n7 0 1 2 0 1 2 0\n")
    assert count_elements(p, ply, ".ply")[1] == 5
    off = b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n20" + b" 0 1 2 0" * 5 + b"\n"
    assert count_elements(p, off, ".off")[1] >= 14


# ------------------------------------------------------------------------ item 4: checkpoints
@pytest.mark.parametrize("kw, match", [({"resolution": 384}, "above the cap"),
                                       ({"resolution": 32, "channels": 16384}, "parameters")])
def test_item4_checkpoint_values_checked_before_building(tmp_path, kw, match):
    from tetrapipe.diffusion.sample import LoadedRun

    run = H.hostile_run(tmp_path / "run", **kw)
    _refused_fast(lambda: LoadedRun(run), match)
    r = cli.invoke(app, ["sample", str(run), str(tmp_path / "s")])
    assert r.exit_code == 2 and not (tmp_path / "s").exists()


@pytest.mark.parametrize("kw, match", [({"resolution": 384}, "above the cap"),
                                       ({"resolution": 32, "channels": 16384}, "parameters")])
def test_item4_sample_refuses_a_hostile_checkpoint_before_torch(tmp_path, kw, match):
    """`tetrapipe sample` reads the checkpoint's facts without torch (pipeline.torchfile):
    the refusal costs the CLI's start-up only, torch and Prefect are never loaded."""
    run = H.hostile_run(tmp_path / "run", **kw)
    code, loaded, err = _cli_in_fresh_interpreter(["sample", run, tmp_path / "s"],
                                                  ("torch", "prefect"))
    assert (code, loaded) == (2, []), err
    assert re.search(match, err) and not (tmp_path / "s").exists()


def test_item4_rescore_refuses_a_record_on_another_grid(imported):
    meta_p = imported / "02691156" / "a" / store.META_NAME
    meta = json.loads(meta_p.read_text())
    meta["metrics_version"] = 1
    meta["grid"] = {"resolution": 512, "hash": "f" * 64, "source": "a15"}
    meta_p.write_text(json.dumps(meta))
    t = time.perf_counter()
    r = cli.invoke(app, ["rescore", str(imported), "--json"])
    assert time.perf_counter() - t < 30
    doc = json.loads(r.stdout[r.stdout.index("{"):])
    assert [f["shape"] for f in doc["failed"]] == ["02691156/a"]
    assert "not the dataset's" in doc["failed"][0]["error"]


# ------------------------------------------------------------------------ item 5: sweep, OUT, locks
def test_item5_sweep_only_tetrapipe_temp_names(tmp_path):
    mine = [tmp_path / "docs" / ".thesis.tex.a1b2c3d4.tmp", tmp_path / ".bashrc.zzzzzzzz.tmp"]
    for p in mine:
        p.parent.mkdir(exist_ok=True)
        p.write_text("user")
    with atomic.atomic_path(tmp_path / "x.json") as tmp:
        assert atomic.is_temp_name(tmp.name)
        tmp.write_text("{}")
    left = tmp_path / "r" / f".sample.npz.abcd1234{atomic.TEMP_SUFFIX}"    # a killed writer's
    left.parent.mkdir()
    left.write_text("half")
    assert atomic.sweep_temps(tmp_path) == [left]
    assert all(p.exists() for p in mine) and (tmp_path / "x.json").is_file()


def test_item5_foreign_out_is_refused(tmp_path):
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="not a tetrapipe output"):
        mf.check_out_folder(tmp_path)
    mf.check_out_folder(tmp_path, force=True)
    mf.check_out_folder(tmp_path / "new")
    # records written with their manifest by the library (no build.json yet) are an output
    lib = tmp_path / "lib"
    (lib / "02691156" / "a").mkdir(parents=True)
    (lib / mf.MANIFEST_NAME).write_text("")
    mf.check_out_folder(lib)
    src = _td_tree(tmp_path / "td")
    r = cli.invoke(app, ["import", str(src), str(tmp_path), "--grid", str(TD16)])
    assert r.exit_code == 2 and "not a tetrapipe output" in r.stderr
    assert not (tmp_path / "grid.npz").exists()


def test_item5_writers_take_the_lock(imported, tmp_path):
    with BuildLock(imported):
        with pytest.raises(ValueError, match="being built"):
            ds.consolidate(imported)
        before = (imported / mf.CACHE_NAME).read_bytes() if (imported / mf.CACHE_NAME).exists() \
            else None
        (imported / mf.CACHE_NAME).unlink(missing_ok=True)
        from tetrapipe.flows.status import build_status

        build_status(imported)                     # reads; its cache write waits for the lock
        assert not (imported / mf.CACHE_NAME).exists(), before
    with pytest.raises(ValueError, match="inside"):
        td_export.export_td(imported, imported / "export")


# ------------------------------------------------------------------------ item 6: import's lock
def test_item6_import_takes_the_lock_and_keeps_other_builds(imported, tmp_path):
    src = _td_tree(tmp_path / "td2")
    with BuildLock(imported):
        r = cli.invoke(app, ["import", str(src), str(imported), "--grid", str(TD16)])
    assert r.exit_code == 2 and "being built" in r.stderr
    info = mf.read_build_info(imported)
    mf.write_build_info(imported, {**info, "preset": "toy", "config_hash": "x"})
    r = cli.invoke(app, ["import", str(src), str(imported), "--grid", str(TD16)])
    assert r.exit_code == 2 and "preset" in r.stderr
    assert mf.read_build_info(imported)["preset"] == "toy"
    r = cli.invoke(app, ["import", str(src), str(imported), "--grid", str(TD16), "--force"])
    assert r.exit_code == 0, r.stderr
    assert mf.read_build_info(imported)["preset"] == "import-td"


# ------------------------------------------------------------------------ item 7: stat cache
def test_item7_malformed_cache_entries_cost_one_rehash(tmp_path):
    a, b = tmp_path / "a.bin", tmp_path / "b.bin"
    a.write_bytes(b"a")
    b.write_bytes(b"b")
    old = time.time() - 10
    for p in (a, b):
        os.utime(p, (old, old))
    c = StatCache(tmp_path / "c.json")
    da, db = c.digest(a), c.digest(b)
    c.states = {"k1": "oops", "k2": [1, 2]}
    c._dirty = True
    c.save()
    c2 = StatCache(tmp_path / "c.json")
    c2.entries[str(a)] = ["x", 1]                  # wrong type and length
    assert c2.state("k1", "ctx", []) is None and c2.state("k2", "ctx", []) is None
    assert c2.digest(a) == da and c2.digest(b) == db and c2.hits == 1 and c2.misses == 1
    # a forged digest with the file's stat is trusted (OUT is a trust boundary); verify recovers
    forged = StatCache(tmp_path / "c.json")
    e = forged.entries[str(b)]
    forged.entries[str(b)] = [*e[:4], "0" * 64, e[5]]
    assert forged.digest(b) == "0" * 64
    assert StatCache(tmp_path / "c.json", verify=True).digest(b) == db
    assert "trust boundary" in (ROOT / "README.md").read_text()


def test_item7_status_survives_a_malformed_cache(imported):
    assert cli.invoke(app, ["status", str(imported)]).exit_code == 0      # writes the cache
    head, _, tail = (imported / mf.CACHE_NAME).read_bytes().partition(b"\n")
    doc, files = json.loads(head), json.loads(tail)
    assert doc["states"] and files
    bad = [5, [1, 2], {"a": 1}, "x"]
    doc["states"] = {k: bad[i % 4] for i, k in enumerate(doc["states"])}
    files = {k: bad[i % 4] for i, k in enumerate(files)}
    (imported / mf.CACHE_NAME).write_bytes(json.dumps(doc).encode() + b"\n"
                                           + json.dumps(files).encode() + b"\n")
    r = cli.invoke(app, ["status", str(imported)])
    assert r.exit_code == 0 and "done 3" in r.stdout, r.output


# ------------------------------------------------------------------------ item 8: split names
def test_item8_td_split_names_validated_per_row(tmp_path):
    src = _td_tree(tmp_path / "td", splits={"a": "splits.json", "b": "train", "c": "test"})
    s = td.import_td(src, tmp_path / "out", TD16)
    assert s.imported == 2 and [f["reason"] for f in s.failures] == ["bad_name"]
    doc = ds.consolidate(tmp_path / "out")
    assert sorted(doc["splits"]) == ["test", "train"]
    assert (tmp_path / "out" / "consolidated" / "splits.json").is_file()


def test_item8_build_split_csv_bad_row_is_that_shapes_failure(tmp_path):
    for name in ("m1", "m2"):
        (tmp_path / "src" / "02691156" / f"{name}.obj").parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / "src" / "02691156" / f"{name}.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    (tmp_path / "s.csv").write_text("id,synsetId,subSynsetId,modelId,split\n"
                                    "1,02691156,02691156,m1,../x\n2,02691156,02691156,m2,val\n")
    recs = {r.model_id: r for r in discover(tmp_path / "src", split_csv=tmp_path / "s.csv")}
    assert recs["m1"].problem == "bad_name" and recs["m1"].split is None
    assert recs["m2"].problem is None and recs["m2"].split == "val"


def test_item8_12_consolidate_leaves_out_bad_manifest_names(imported, tmp_path):
    import shutil

    m = mf.Manifest(imported)
    e = m.read()["02691156/a"]
    m.append({**e, "split": "grid.npz"})
    # a record outside OUT (OUT/02691156/../../elsewhere), named by a crafted manifest line
    shutil.copytree(imported / "02691156" / "b", tmp_path / "elsewhere")
    e2 = m.read()["02691156/b"]
    m.append({**e2, "model_id": "../../elsewhere"})
    doc = ds.consolidate(imported)
    assert doc["splits"] == {"train": ["02691156/b", "02691156/c"]}


# ------------------------------------------------------------------------ items 9, 10: names
def test_item9_10_odd_names_fail_or_are_made_safe(tmp_path):
    names = [("02691156", "a"), ("02691156", "c\\d"), ("consolidated", "train"),
             ("02691156", "x\x1b]0;TITLE\x07"), ("02691156", "-rf"), ("mesh_data", "q\x1b[31m")]
    src = _td_tree(tmp_path / "td", names=names)
    r = cli.invoke(app, ["import", str(src), str(tmp_path / "out"), "--grid", str(TD16)])
    assert r.exit_code == 3, r.stderr
    assert "\x1b" not in r.stderr and "\x07" not in r.stderr and "\\x1b" in r.stderr
    out = tmp_path / "out"
    assert (out / mf.BUILD_INFO_NAME).is_file() and (out / mf.MANIFEST_NAME).is_file()
    assert not (out / "consolidated").exists() and not (out / "mesh_data").exists()
    models = sorted(m for _s, m in mf.scan_output(out))
    assert "a" in models and len(models) == 4
    assert all(td.import_name(m) == m for m in models)
    assert any(m.startswith("c_d-") for m in models) and any(m.startswith("rf-") for m in models)
    st = cli.invoke(app, ["status", str(out)])
    assert "done 4" in st.stdout and "\x1b" not in st.stdout


def test_item10_printable_escapes_control_characters():
    assert mf.printable("a\x1b]0;T\x07\nb") == "a\\x1b]0;T\\x07\\x0ab"


# ------------------------------------------------------------------------ item 11: export
def test_item11_export_removes_orphans_and_refuses_dir_symlinks(imported, tmp_path):
    dest = tmp_path / "dest"
    td_export.export_td(imported, dest)
    assert len(list(dest.glob("*/*/mesh_data/sample.pth"))) == 3
    import shutil

    shutil.rmtree(imported / "02691156" / "c")
    mf.rebuild_manifest(imported, [], config_hash=td.IMPORT_CONFIG_HASH,
                        grid_hash=mf.read_build_info(imported)["grid_hash"])
    td_export.export_td(imported, dest)
    assert sorted(p.parts[-3] for p in dest.glob("*/*/mesh_data/sample.pth")) == ["a", "b"]
    victim, dest2 = tmp_path / "victim", tmp_path / "dest2"
    victim.mkdir()
    td_export.export_td(imported, dest2)
    shutil.rmtree(dest2 / "02691156")
    (dest2 / "02691156").symlink_to(victim)
    with pytest.raises(ValueError, match="symlink"):
        td_export.export_td(imported, dest2)
    assert not any(victim.iterdir())
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "thesis.tex").write_text("mine")
    with pytest.raises(ValueError, match="not an earlier export"):
        td_export.export_td(imported, tmp_path / "full")


# ------------------------------------------------------------------------ item 13: ids
def test_item13_ids_stable_when_a_colliding_name_is_added(tmp_path):
    root = tmp_path / "src" / "02691156"
    root.mkdir(parents=True)
    (root / "a_b.obj").write_text("v 0 0 0\n")
    assert [r.model_id for r in discover(tmp_path / "src")] == ["a_b"]
    (root / "a:b.obj").write_text("v 0 0 0\n")
    by_path = {r.path.name: r.model_id for r in discover(tmp_path / "src")}
    assert by_path["a_b.obj"] == "a_b" and by_path["a:b.obj"].startswith("a_b-")


# ------------------------------------------------------------------------ item 15: small ones
def test_item15_train_negative_threads_exits_2(imported, tmp_path):
    r = cli.invoke(app, ["train", str(imported), str(tmp_path / "run"), "--threads", "-1"])
    assert r.exit_code == 2 and "--threads" in r.stderr


def test_item15_nonfinite_deform_bound_writes_nothing(tmp_path):
    run = H.hostile_run(tmp_path / "run", resolution=16)
    ck = torch.load(run / "checkpoint.pt", weights_only=True)
    ck["data"]["deform_bound"] = float("inf")
    torch.save(ck, run / "checkpoint.pt")
    r = cli.invoke(app, ["sample", str(run), str(tmp_path / "s")])
    assert r.exit_code == 2 and "deform_bound" in r.stderr
    assert not list((tmp_path / "s").glob("sample_*")) if (tmp_path / "s").exists() else True


def test_item15_bf16_symlink_and_huge_deform(tmp_path):
    src = _td_tree(tmp_path / "td", names=[("02691156", "a")])
    p = tmp_path / "b16.pth"
    torch.save([torch.zeros(N16, dtype=torch.bfloat16), torch.zeros(N16, 3, dtype=torch.bfloat16),
                torch.zeros(N16, 3, dtype=torch.bfloat16)], p)
    assert td.read_sample(p, N16)[0].dtype == np.float32
    huge = tmp_path / "huge.pth"
    td.write_sample(huge, np.ones(N16), np.full((N16, 3), 3e38), np.zeros((N16, 3)))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(ValueError, match="deform reaches"):
            td.read_sample(huge, N16)
    outside = tmp_path / "outside.pth"
    td.write_sample(outside, np.ones(N16), np.zeros((N16, 3)), np.zeros((N16, 3)))
    link = src / "02691156" / "lnk" / "mesh_data" / "sample.pth"
    link.parent.mkdir(parents=True)
    link.symlink_to(outside)
    s = td.import_td(src, tmp_path / "out", TD16)
    assert s.imported == 1 and [f["reason"] for f in s.failures] == ["outside_source"]


def test_item15_demo_into_a_build_output_writes_nothing(imported):
    r = cli.invoke(app, ["demo", str(imported), "--no-train"])
    assert r.exit_code == 2 and not (imported / "source").exists()
