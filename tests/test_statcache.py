"""tetrapipe.pipeline.statcache and its use by the done-check (issue 12: cheap reruns)."""
from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np

from tetrapipe.pipeline import manifest as mf
from tetrapipe.pipeline import statcache as sc
from tetrapipe.pipeline import store


def _old(path, seconds=10):
    """Back-date a file so its cache entry is not 'racily clean'."""
    t = time.time() - seconds
    os.utime(path, (t, t))


def test_digest_is_cached_until_the_stat_changes(tmp_path, monkeypatch):
    f = tmp_path / "a.obj"
    f.write_bytes(b"v 0 0 0\n")
    _old(f)
    reads = []
    real = sc.hash_source_file
    monkeypatch.setattr(sc, "hash_source_file", lambda p: reads.append(p) or real(p))
    c = sc.StatCache(tmp_path / "cache.json")
    d = c.digest(f)
    assert c.digest(f) == d and len(reads) == 1 and (c.hits, c.misses) == (1, 1)
    c.save()
    c2 = sc.StatCache(tmp_path / "cache.json")           # persisted: a new process trusts it
    assert c2.digest(f) == d and len(reads) == 1
    os.utime(f)                                          # touch: stat changed -> re-read
    assert c2.digest(f) == d and len(reads) == 2
    f.write_bytes(b"v 1 0 0\n")                           # new content -> new digest
    _old(f, 5)
    assert c2.digest(f) != d and len(reads) == 3
    assert sc.StatCache(tmp_path / "cache.json", verify=True).entries == {}


def test_racily_clean_entries_are_not_trusted(tmp_path):
    f = tmp_path / "b"
    f.write_bytes(b"x")                                   # written just now
    c = sc.StatCache()
    c.digest(f)
    c.digest(f)
    assert c.hits == 0 and c.misses == 2                 # same-tick rewrite could go unseen


def test_unreadable_cache_is_an_empty_one(tmp_path):
    (tmp_path / "cache.json").write_text("{not json")
    assert sc.StatCache(tmp_path / "cache.json").entries == {}
    (tmp_path / "cache.json").write_text('{"version": 999, "files": {"x": []}}')
    assert sc.StatCache(tmp_path / "cache.json").entries == {}


def test_prune_missing(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    for p in (a, b):
        p.write_bytes(b"1")
        _old(p)
    c = sc.StatCache(tmp_path / "c.json")
    c.digest(a), c.digest(b)
    b.unlink()
    assert c.prune_missing() == 1 and list(c.entries) == [str(a)]


def test_file_digests_are_decoded_only_when_needed(tmp_path):
    """The memo is the file's first document, the digests its second: a cache whose
    classifications are all memoised never decodes the digests, and saving it passes them
    through unchanged. The earlier single-document layout still loads."""
    f = tmp_path / "a.obj"
    f.write_bytes(b"v 0 0 0\n")
    _old(f)
    path = tmp_path / "cache.json"
    c = sc.StatCache(path)
    d = c.digest(f)
    c.remember_state("s/m", "ctx", [], [str(f)], {"status": "done"})
    c.save()
    head, rest = path.read_bytes().split(b"\n", 1)
    assert b'"files"' not in head and json.loads(rest)[str(f)][4] == d
    c2 = sc.StatCache(path)
    assert c2.state("s/m", "ctx", []) == {"status": "done"} and c2._entries is None
    c2._dirty = True
    c2.save()                                          # digests passed through undecoded
    assert path.read_bytes().split(b"\n", 1)[1] == rest
    c3 = sc.StatCache(path)
    assert c3.digest(f) == d and c3.hits == 1 and c3.state("s/m", "ctx", []) is not None
    # the single-document layout of earlier versions
    path.write_text(json.dumps({"version": sc.VERSION, "files": c3.entries, "states": c3.states}))
    c4 = sc.StatCache(path)
    assert c4.digest(f) == d and c4.hits == 1 and c4.state("s/m", "ctx", []) is not None


def test_memo_watches_only_the_record_files_it_was_remembered_with(tmp_path):
    """A memo made from two of the record's three files (a done shape: failure.json is never
    read) survives the third appearing; one made from all three does not. The stats are
    kept as a digest: any change of one misses."""
    meta, sample, failure = (str(tmp_path / n) for n in ("meta.json", "sample.npz", "f.json"))
    for q in (meta, sample):
        Path(q).write_text("x")
        _old(q, 30)
    c = sc.StatCache()
    c.remember_state("done", "ctx", [meta, sample], [], {"status": "done"})
    c.remember_state("failed", "ctx", [meta, sample, failure], [], {"status": "failed"})
    assert all(isinstance(e[2], str) for e in c.states.values())
    own = [meta, sample, failure]
    assert c.state("done", "ctx", own) == {"status": "done"}
    assert c.state("failed", "ctx", own) == {"status": "failed"}
    Path(failure).write_text("{}")
    _old(failure, 30)
    assert c.state("done", "ctx", own) == {"status": "done"}
    assert c.state("failed", "ctx", own) is None
    Path(sample).write_text("xy")
    _old(sample, 30)
    assert c.state("done", "ctx", own) is None
    assert c.state("done", "other", own) is None


def _record(folder, nv=10):
    sdf = np.where(np.arange(nv) % 2, 1.0, -1.0).astype(np.float32)
    z = np.zeros((nv, 3), np.float32)
    store.write_record(folder, sdf=sdf, deform=z, color=z, meta={"key": "k"})
    _old(folder / store.SAMPLE_NAME)


def test_record_validation_trusts_an_unchanged_sample(tmp_path, monkeypatch):
    folder = tmp_path / "rec"
    _record(folder)
    c = sc.StatCache()
    assert store.validate_record(folder, key="k", num_vertices=10, cache=c) == []
    reads = []
    real = store.read_record
    monkeypatch.setattr(store, "read_record", lambda f: reads.append(f) or real(f))
    assert store.validate_record(folder, key="k", num_vertices=10, cache=c) == []
    assert reads == []                                   # trusted: sample.npz not read
    assert store.validate_record(folder, key="other", cache=c)   # the key is still checked
    assert store.validate_record(folder, num_vertices=11, cache=c)
    # a corrupted sample (its stat changes) is read and caught again
    p = folder / store.SAMPLE_NAME
    data = bytearray(p.read_bytes())
    data[-30] ^= 0xFF
    p.write_bytes(bytes(data))
    assert store.validate_record(folder, key="k", num_vertices=10, cache=c)
    assert reads


def test_stat_cache_context_feeds_hash_file(tmp_path):
    f = tmp_path / "m.obj"
    f.write_bytes(b"v 0 0 0\n")
    _old(f)
    with mf.stat_cache(tmp_path / "out") as c:
        d = mf.hash_file(f)
        assert mf.hash_file(f) == d and c.hits == 1
    assert (tmp_path / "out" / sc.CACHE_NAME).is_file()
    with mf.stat_cache(tmp_path / "out") as c:
        assert mf.hash_file(f) == d and (c.hits, c.misses) == (1, 0)
    with mf.stat_cache(tmp_path / "out", verify=True) as c:
        assert mf.hash_file(f) == d and (c.hits, c.misses) == (0, 1)
    assert mf._ACTIVE_CACHE is None


def _backdate(*roots):
    for root in roots:
        for p in root.rglob("*"):
            if p.is_file():
                _old(p, 30)


def test_build_rerun_reads_only_what_changed(procedural_tree, tmp_path, prefect_harness, monkeypatch):
    """A no-op rerun hashes nothing (stat only); a touched texture is re-hashed alone and the
    shape stays done; a changed byte in one mesh refits exactly that shape; --verify re-reads
    everything."""
    import shutil

    from tetrapipe.flows.build import build_dataset

    src = tmp_path / "src"
    shutil.copytree(procedural_tree, src)
    out = tmp_path / "out"
    kw = dict(source=str(src), out=str(out), preset="smoke", limit=2, workers=1, runner="thread")
    assert build_dataset(**kw)["fitted"] == 2
    _backdate(src, out)                    # no entry is "racily clean" from here on
    reads = []
    real = sc.hash_source_file
    monkeypatch.setattr(sc, "hash_source_file", lambda p, *a: reads.append(str(p)) or real(p, *a))
    s = build_dataset(**kw)                # after the back-dating: every stat changed once
    assert s["fitted"] == 0 and s["skipped"] == 2 and reads
    reads.clear()
    s = build_dataset(**kw)
    assert s["fitted"] == 0 and s["done"] == 2 and reads == []          # stat only
    done = sorted(p.parent for p in out.glob("*/*/meta.json"))
    meta = json.loads((done[0] / store.META_NAME).read_text())
    texture = next(f for f in meta["source_files"] if f.endswith(".png"))
    os.utime(texture, (time.time() - 20, time.time() - 20))
    s = build_dataset(**kw)
    assert s["fitted"] == 0 and s["done"] == 2
    assert set(reads) == {texture}                      # only the touched file
    reads.clear()
    mesh = next(f for f in meta["source_files"] if f.endswith(".obj"))
    with open(mesh, "ab") as fh:
        fh.write(b"\n# one more byte\n")
    _old(Path(mesh), 20)
    s = build_dataset(**kw)
    assert s["fitted"] == 1 and s["done"] == 2
    reads.clear()
    s = build_dataset(**kw, verify=True)
    assert s["fitted"] == 0 and len(set(reads)) >= 4    # sources and samples re-read


def test_rerun_removes_the_work_folder_of_a_done_shape(procedural_tree, tmp_path, prefect_harness):
    # killed between its record's meta.json and the work folder's removal: the next build
    # finds the shape done and removes the leftover checkpoints (no task run needed)
    from tetrapipe.flows.build import build_dataset

    out = tmp_path / "out"
    kw = dict(source=str(procedural_tree), out=str(out), preset="smoke", limit=1, workers=1,
              runner="thread")
    assert build_dataset(**kw)["fitted"] == 1
    (folder,) = [p.parent for p in out.glob("*/*/meta.json")]
    work = out / mf.WORK_DIR / folder.parent.name / folder.name
    work.mkdir(parents=True)
    (work / "checkpoint.pt").write_bytes(b"left by a killed fit")
    s = build_dataset(**kw)
    assert s["fitted"] == 0 and s["done"] == 1
    assert not (out / mf.WORK_DIR).exists()


def test_status_memo_rereads_exactly_the_changed_shapes(procedural_tree, tmp_path, prefect_harness,
                                                       monkeypatch):
    """A second status classifies every unchanged shape from the stat cache's memo (no
    meta.json read); a touched texture re-reads that shape only (still done); one more byte
    in a mesh makes exactly that shape stale; another quality gate or --verify's fresh cache
    classifies everything again; the memo equals a classification without it."""
    import shutil

    from tetrapipe.flows.build import build_dataset
    from tetrapipe.flows.status import build_status

    src = tmp_path / "src"
    shutil.copytree(procedural_tree, src)
    out = tmp_path / "out"
    assert build_dataset(source=str(src), out=str(out), preset="smoke", limit=3, workers=1,
                         runner="thread")["fitted"] == 3
    _backdate(src, out)
    first = build_status(out)                           # stats changed: classified, memoised
    reads = []
    real = mf._meta
    monkeypatch.setattr(mf, "_meta", lambda folder: reads.append(Path(folder).name) or real(folder))
    doc = build_status(out)
    assert reads == [] and doc == first and doc["done"] == 3
    metas = {p.parent.name: json.loads(p.read_text()) for p in out.glob("*/*/meta.json")}
    a, b = sorted(metas)[:2]
    texture = next((f for f in metas[a]["source_files"] if f.endswith(".png")), None)
    touched = texture or next(f for f in metas[a]["source_files"] if f.endswith(".obj"))
    os.utime(touched, (time.time() - 20, time.time() - 20))
    doc = build_status(out)
    assert reads == [a] and doc["done"] == 3
    reads.clear()
    mesh = next(f for f in metas[b]["source_files"] if f.endswith(".obj"))
    with open(mesh, "ab") as fh:
        fh.write(b"\n# one more byte\n")
    _old(Path(mesh), 20)
    doc = build_status(out)
    assert reads == [b] and (doc["done"], doc["stale"]) == (2, 1)
    assert {s["model_id"]: s["status"] for s in doc["shapes"]}[b] == "stale"
    # the same answer without the memo (the plain rules)
    monkeypatch.setattr(mf, "classify", lambda *x, **k: mf._classify(*x, **k))
    assert build_status(out) == doc
    monkeypatch.undo()
    # another gate is another question: everything classified again
    info = json.loads((out / mf.BUILD_INFO_NAME).read_text())
    info["quality"] = {"minimum": {"fscore_h": 0.999999}, "maximum": {}}
    (out / mf.BUILD_INFO_NAME).write_text(json.dumps(info))
    reads.clear()
    monkeypatch.setattr(mf, "_meta", lambda folder: reads.append(Path(folder).name) or real(folder))
    doc = build_status(out)
    assert len(reads) == 3 and doc["low_quality"] >= 1


def test_status_json_round_trips_with_one_shape_per_line():
    from tetrapipe.flows.status import status_json

    shapes = [{"synset": "s", "model_id": f"m{i}", "status": "done", "metrics": {"cd": i / 3},
               "warnings": ["a \"quoted\"\nline"]} for i in range(5)]
    doc = {"done": 5, "failed": 0, "out": "/x", "shapes": shapes, "skipped_no_mesh": 0}
    text = status_json(doc)
    assert json.loads(text) == doc
    lines = text.splitlines()
    assert sum(line.startswith('    {"metrics"') for line in lines) == 5     # one line per shape
    assert [k for k in json.loads(text)] == sorted(doc)
    assert json.loads(status_json({**doc, "shapes": []}))["shapes"] == []
    # numpy scalars are numbers, as json.dumps wrote float64 (orjson needs an option for it)
    import numpy as np

    odd = {**doc, "shapes": [{"model_id": "n", "metrics": {"cd": np.float64(0.25),
                                                           "n": np.int64(3)}}]}
    assert json.loads(status_json(odd))["shapes"][0]["metrics"] == {"cd": 0.25, "n": 3}


def test_stat_cache_saves_numpy_scalars_in_a_memo(tmp_path):
    import numpy as np

    from tetrapipe.pipeline.statcache import StatCache

    c = StatCache(tmp_path / "c.json")
    c.remember_state("s/m", "ctx", [], [], {"metrics": {"cd": np.float64(0.5)}})
    c.save()
    assert StatCache(tmp_path / "c.json").states["s/m"][4] == {"metrics": {"cd": 0.5}}
