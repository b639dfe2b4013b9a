"""Per-shape status, failure records, quality gate and the manifest (pipeline/manifest.py)."""
from __future__ import annotations

import json
import multiprocessing as mp
import os
import shutil

import numpy as np
import pytest

from tetrapipe.pipeline import manifest as mf
from tetrapipe.pipeline import store

CFG, GRID = "c" * 16, "g" * 64


def _source(root, name="m1", texture=b"png-bytes"):
    """A v2-style model folder: models/model_normalized.obj + mtl + ../images/texture0.png."""
    model = root / "src" / "02691156" / name
    (model / "models").mkdir(parents=True)
    (model / "images").mkdir()
    obj = model / "models" / "model_normalized.obj"
    obj.write_text(f"# {name}\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    (model / "models" / "model_normalized.mtl").write_text("newmtl a\nmap_Kd ../images/texture0.png\n")
    (model / "images" / "texture0.png").write_bytes(texture)
    return obj


def _files(obj):
    return [obj, obj.with_suffix(".mtl"), obj.parent.parent / "images" / "texture0.png"]


def _write_record(out, obj, synset="02691156", model_id="m1", config_hash=CFG, grid_hash=GRID,
                  metrics=None, n=10):
    hashes = {str(p): mf.hash_file(p) for p in _files(obj)}
    rng = np.random.default_rng(0)
    sdf = rng.normal(size=n).astype(np.float32)
    sdf[0], sdf[1] = -1, 1
    meta = {"source": str(obj), "source_files": hashes, "key": store.record_key(hashes, config_hash, grid_hash),
            "metrics": metrics if metrics is not None else {"fscore_h": 0.95, "chamfer_l1": 0.01},
            "timings": {"total_s": 12.5}, "warnings": ["w1"]}
    folder = mf.record_folder(out, synset, model_id)
    return store.write_record(folder, sdf=sdf, deform=np.zeros((n, 3), np.float32),
                              color=np.full((n, 3), 0.5, np.float32), meta=meta)


def _classify(out, obj, **kw):
    args = dict(config_hash=CFG, grid_hash=GRID)
    args.update(kw)
    return mf.classify(out, "02691156", "m1", obj, **args)


def test_layout_helpers(tmp_path):
    assert mf.record_folder(tmp_path, "s", "m") == tmp_path / "s" / "m"
    assert mf.record_folder(tmp_path, "", "m") == tmp_path / "m"
    assert mf.work_folder(tmp_path, "s", "m") == tmp_path / ".work" / "s" / "m"


def test_pending_then_done_with_record_fields(tmp_path):
    obj, out = _source(tmp_path), tmp_path / "out"
    assert _classify(out, obj).status == "pending"
    meta = _write_record(out, obj)
    st = _classify(out, obj, num_vertices=10)
    assert st.status == "done" and st.reason is None
    assert st.record_key == meta["key"] and st.computed_at == meta["computed_at"]
    assert st.fit_seconds == 12.5 and st.warnings == ["w1"] and st.metrics["fscore_h"] == 0.95
    assert not st.low_quality
    assert mf.is_done(mf.record_folder(out, "02691156", "m1"), obj, CFG, GRID) == meta["key"]


def test_config_grid_and_vertex_count_changes_make_record_stale(tmp_path):
    obj, out = _source(tmp_path), tmp_path / "out"
    _write_record(out, obj)
    assert _classify(out, obj, config_hash="d" * 16).status == "stale"
    assert _classify(out, obj, grid_hash="h" * 64).status == "stale"
    st = _classify(out, obj, num_vertices=11)
    assert st.status == "stale" and "vertices" in st.message


def test_edited_or_removed_source_file_makes_record_stale(tmp_path):
    obj, out = _source(tmp_path), tmp_path / "out"
    _write_record(out, obj)
    tex = obj.parent.parent / "images" / "texture0.png"
    tex.write_bytes(b"another texture, longer")
    st = _classify(out, obj)
    assert st.status == "stale" and "key differs" in st.message
    tex.unlink()
    st = _classify(out, obj)
    assert st.status == "stale" and "gone" in st.message


def test_moved_source_tree_still_matches(tmp_path):
    obj, out = _source(tmp_path), tmp_path / "out"
    _write_record(out, obj)
    shutil.move(tmp_path / "src", tmp_path / "moved")
    new_obj = tmp_path / "moved" / obj.relative_to(tmp_path / "src")
    assert _classify(out, new_obj).status == "done"


def test_corrupt_sample_is_stale(tmp_path):
    obj, out = _source(tmp_path), tmp_path / "out"
    _write_record(out, obj)
    sample = mf.record_folder(out, "02691156", "m1") / store.SAMPLE_NAME
    sample.write_bytes(sample.read_bytes()[:-10])
    assert _classify(out, obj).status == "stale"


def test_failure_applies_only_to_same_inputs(tmp_path):
    obj, out = _source(tmp_path), tmp_path / "out"
    folder = mf.record_folder(out, "02691156", "m1")
    mf.write_failure(folder, synset="02691156", model_id="m1", reason="diverged", message="nan",
                     source=obj, config_hash=CFG, grid_hash=GRID)
    st = _classify(out, obj)
    assert (st.status, st.reason, st.message, st.transient) == ("failed", "diverged", "nan", False)
    assert _classify(out, obj, config_hash="d" * 16).status == "pending"
    obj.write_text(obj.read_text() + "f 1 3 2\n")     # the source was fixed
    assert _classify(out, obj).status == "pending"
    mf.clear_failure(folder)
    assert mf.read_failure(folder) is None


def test_missing_mesh_failure_without_source(tmp_path):
    out = tmp_path / "out"
    folder = mf.record_folder(out, "02691156", "m1")
    mf.write_failure(folder, synset="02691156", model_id="m1", reason="missing_mesh",
                     message="no mesh", source=None, config_hash=CFG, grid_hash=GRID,
                     transient=False)
    st = mf.classify(out, "02691156", "m1", None, config_hash=CFG, grid_hash=GRID)
    assert st.status == "failed" and st.reason == "missing_mesh"


def test_quality_gate_defaults_and_parse():
    gate = mf.QualityGate()
    assert gate.issues({"fscore_h": 0.95}) == []
    assert gate.issues({"fscore_h": 0.85}) == ["fscore_h 0.85 < 0.9"]
    assert gate.issues({}) == ["fscore_h missing < 0.9"]
    assert gate.issues({"fscore_h": float("nan")}) != []
    g = mf.QualityGate.parse(["fscore_h>=0.8", "chamfer_l1<=0.02"])
    assert g.minimum == {"fscore_h": 0.8} and g.maximum == {"chamfer_l1": 0.02}
    assert g.issues({"fscore_h": 0.85, "chamfer_l1": 0.03}) == ["chamfer_l1 0.03 > 0.02"]
    assert mf.QualityGate.from_dict(g.to_dict()) == g
    with pytest.raises(ValueError):
        mf.QualityGate.parse(["fscore_h=0.8"])
    with pytest.raises(ValueError):
        mf.QualityGate.parse(["fscore_h>=high"])


def test_low_quality_flag_on_done_record(tmp_path):
    obj, out = _source(tmp_path), tmp_path / "out"
    _write_record(out, obj, metrics={"fscore_h": 0.5})
    st = _classify(out, obj)
    assert st.status == "done" and st.low_quality and st.quality_issues == ["fscore_h 0.5 < 0.9"]
    assert not _classify(out, obj, gate=mf.QualityGate(minimum={"fscore_h": 0.4})).low_quality


def test_summarize_counts():
    states = [mf.ShapeState("s", "a", "done", low_quality=True), mf.ShapeState("s", "b", "done"),
              mf.ShapeState("s", "c", "failed"), mf.ShapeState("s", "d", "pending")]
    doc = mf.summarize(states)
    assert (doc["done"], doc["failed"], doc["stale"], doc["pending"], doc["low_quality"]) == (2, 1, 0, 1, 1)
    assert [s["model_id"] for s in doc["shapes"]] == ["a", "b", "c", "d"]
    assert set(doc["shapes"][0]) >= {"synset", "model_id", "status", "reason", "message", "warnings",
                                     "metrics", "fit_seconds", "computed_at", "low_quality"}
    json.dumps(doc)


def test_hash_file_memo_sees_edits(tmp_path):
    p = tmp_path / "f"
    p.write_bytes(b"one")
    a = mf.hash_file(p)
    p.write_bytes(b"two!")
    assert mf.hash_file(p) != a
    import hashlib
    assert mf.hash_file(p) == hashlib.sha256(b"two!").hexdigest()


def _append_many(args):
    out, worker, n = args
    m = mf.Manifest(out)
    for i in range(n):
        m.append({"synset": "s", "model_id": f"w{worker}_{i}", "status": "done", "pad": "x" * 3000})


def test_concurrent_appends_from_processes_lose_nothing(tmp_path):
    ctx = mp.get_context("spawn")
    with ctx.Pool(3) as pool:
        pool.map(_append_many, [(str(tmp_path), w, 40) for w in range(3)])
    lines = (tmp_path / mf.MANIFEST_NAME).read_text().splitlines()
    assert len(lines) == 120
    assert all(json.loads(line)["pad"] == "x" * 3000 for line in lines)   # no torn lines
    assert len(mf.Manifest(tmp_path).read()) == 120


def test_manifest_last_entry_wins_and_torn_lines_skipped(tmp_path):
    m = mf.Manifest(tmp_path)
    m.append({"synset": "s", "model_id": "a", "status": "pending"})
    m.append({"synset": "s", "model_id": "a", "status": "done"})
    with open(m.path, "a") as fh:
        fh.write('{"synset": "s", "model_id": "b", "sta')      # a crash mid-line
    assert m.read() == {"s/a": {"synset": "s", "model_id": "a", "status": "done"}}
    m.append({"synset": "s", "model_id": "c", "status": "done"})
    # the torn line is dropped; the next append starts on a line of its own
    assert set(m.read()) == {"s/a", "s/c"}


def test_append_after_rewrite_goes_to_new_file(tmp_path):
    m = mf.Manifest(tmp_path)
    m.append({"synset": "s", "model_id": "old", "status": "done"})
    m.rewrite([{"synset": "s", "model_id": "kept", "status": "done"}])
    m.append({"synset": "s", "model_id": "new", "status": "done"})
    assert set(m.read()) == {"s/kept", "s/new"}


def test_rebuild_manifest_is_consistent_with_records(tmp_path):
    out = tmp_path / "out"
    obj1 = _source(tmp_path, "m1")
    obj2 = _source(tmp_path, "m2", texture=b"other")
    _write_record(out, obj1, model_id="m1")
    _write_record(out, obj2, model_id="m2", config_hash="old" * 5)      # stale
    mf.write_failure(mf.record_folder(out, "02691156", "m3"), synset="02691156", model_id="m3",
                     reason="unreadable", message="garbage", source=None, config_hash=CFG,
                     grid_hash=GRID)
    (out / ".work" / "02691156" / "m4").mkdir(parents=True)          # in-flight work: ignored
    mf.Manifest(out).append({"synset": "02691156", "model_id": "ghost", "status": "done"})
    # this build only knew m1
    states = [mf.classify(out, "02691156", "m1", obj1, config_hash=CFG, grid_hash=GRID)]
    all_states = mf.rebuild_manifest(out, states, config_hash=CFG, grid_hash=GRID)
    assert [s.model_id for s in all_states] == ["m1", "m2", "m3"]
    entries = mf.Manifest(out).read()
    assert {k: e["status"] for k, e in entries.items()} == {
        "02691156/m1": "done", "02691156/m2": "stale", "02691156/m3": "failed"}
    meta1 = json.loads((out / "02691156" / "m1" / "meta.json").read_text())
    e1 = entries["02691156/m1"]
    assert e1["record_key"] == meta1["key"] and e1["sample_sha256"] == meta1["sample_sha256"]
    assert e1["path"] == os.path.join("02691156", "m1")
    assert mf.scan_output(out) == [("02691156", "m1"), ("02691156", "m2"), ("02691156", "m3")]


def test_build_info_round_trip(tmp_path):
    assert mf.read_build_info(tmp_path) is None
    mf.write_build_info(tmp_path, {"source": "/x", "config_hash": CFG})
    assert mf.read_build_info(tmp_path) == {"source": "/x", "config_hash": CFG}


def test_is_done_memo_sees_record_and_source_changes(tmp_path):
    obj, out = _source(tmp_path), tmp_path / "out"
    meta = _write_record(out, obj)
    folder = mf.record_folder(out, "02691156", "m1")
    assert mf.is_done(folder, obj, CFG, GRID) == meta["key"]
    assert mf.is_done(folder, obj, CFG, GRID) == meta["key"]        # memoised
    obj.write_text(obj.read_text() + "# edited\n")
    assert mf.is_done(folder, obj, CFG, GRID) is None
    obj2 = _source(tmp_path / "b")
    meta2 = _write_record(tmp_path / "out2", obj2)
    folder2 = mf.record_folder(tmp_path / "out2", "02691156", "m1")
    assert mf.is_done(folder2, obj2, CFG, GRID) == meta2["key"]
    sample = folder2 / store.SAMPLE_NAME
    sample.write_bytes(sample.read_bytes()[:-3])
    assert mf.is_done(folder2, obj2, CFG, GRID) is None
