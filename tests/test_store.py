import hashlib
import json

import numpy as np
import pytest

from tetrapipe.pipeline import store


def _arrays(n=10):
    rng = np.random.default_rng(0)
    sdf = np.where(rng.random(n) > 0.5, 1.0, -1.0).astype(np.float32)
    sdf[0], sdf[1] = 1, -1
    return sdf, rng.normal(size=(n, 3)).astype(np.float32), rng.random((n, 3)).astype(np.float32)


def test_record_round_trip_and_validation(tmp_path):
    sdf, deform, color = _arrays()
    key = store.record_key({"a.obj": "00"}, "cfg", "grid")
    meta = store.write_record(tmp_path / "r", sdf=sdf, deform=deform, color=color,
                              meta={"key": key},
                              mesh=(np.eye(3), np.array([[0, 1, 2]]), np.ones((3, 3)) * 0.5))
    rec = store.read_record(tmp_path / "r")
    np.testing.assert_array_equal(rec.sdf, sdf)
    np.testing.assert_array_equal(rec.deform, deform)
    assert rec.meta["key"] == key and meta["num_vertices"] == 10
    assert store.validate_record(tmp_path / "r", key=key, num_vertices=10) == []
    assert any("stale" in p for p in store.validate_record(tmp_path / "r", key="other"))
    assert store.validate_record(tmp_path / "r", num_vertices=11)
    # no temp files left behind by the atomic writes
    assert sorted(p.name for p in (tmp_path / "r").iterdir()) == ["mesh.ply", "meta.json", "sample.npz"]


def test_tampered_sample_is_detected(tmp_path):
    sdf, deform, color = _arrays()
    store.write_record(tmp_path / "r", sdf=sdf, deform=deform, color=color, meta={})
    sdf2 = sdf.copy()
    sdf2[2] = -sdf2[2]
    np.savez(tmp_path / "r" / "sample.npz", sdf=sdf2, deform=deform, color=color)
    assert any("checksum" in p for p in store.validate_record(tmp_path / "r"))


@pytest.mark.parametrize("bad", ["nan", "dtype", "shape", "nosign", "color"])
def test_invalid_arrays_are_refused(tmp_path, bad):
    sdf, deform, color = _arrays()
    if bad == "nan":
        deform[3, 1] = np.nan
    elif bad == "dtype":
        sdf = sdf.astype(np.float64)
    elif bad == "shape":
        color = color[:5]
    elif bad == "nosign":
        sdf[:] = 1
    elif bad == "color":
        color[0, 0] = 1.5
    assert store.validate_arrays(sdf, deform, color)
    if bad != "dtype":  # write_record casts dtypes itself
        with pytest.raises(ValueError):
            store.write_record(tmp_path / "r", sdf=sdf, deform=deform, color=color, meta={})
        assert not (tmp_path / "r" / "meta.json").exists()


def test_missing_meta_means_incomplete(tmp_path):
    (tmp_path / "r").mkdir()
    assert store.validate_record(tmp_path / "r") == ["no meta.json"]


def test_record_key_changes_with_each_input():
    base = store.record_key({"m.obj": "aa"}, "c", "g")
    assert base != store.record_key({"m.obj": "ab"}, "c", "g")
    assert base != store.record_key({"m.obj": "aa"}, "d", "g")
    assert base != store.record_key({"m.obj": "aa"}, "c", "h")
    assert base == store.record_key({"m.obj": "aa"}, "c", "g")


def test_atomic_write_leaves_no_temp_on_error_and_sweep_removes_only_temps(tmp_path):
    from tetrapipe.pipeline import atomic

    target = tmp_path / "a" / "x.json"
    atomic.write_json(target, {"v": 1})
    with pytest.raises(RuntimeError):
        with atomic.atomic_path(target) as tmp:
            tmp.write_text("partial")
            raise RuntimeError("killed")
    assert json.loads(target.read_text()) == {"v": 1}
    assert sorted(p.name for p in target.parent.iterdir()) == ["x.json"]
    stale = [tmp_path / "a" / ".x.json.abc123_z.tmp", tmp_path / "b" / ".sample.npz.q_1k9m2p.tmp"]
    for p in stale:
        p.parent.mkdir(exist_ok=True)
        p.write_bytes(b"half")
    kept = [tmp_path / ".notes.tmp", tmp_path / "b" / "y.tmp", tmp_path / "b" / ".hidden",
            tmp_path / ".my.notes.tmp"]
    for p in kept:
        p.write_bytes(b"user")
    assert sorted(atomic.sweep_temps(tmp_path)) == sorted(stale)
    assert not any(p.exists() for p in stale) and all(p.exists() for p in kept)


def _chunked_sha256(path, chunk=1 << 20) -> str:
    """hash_source_file as it was before hashlib.file_digest: 1 MiB reads into sha256."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(chunk), b""):
            h.update(block)
    return h.hexdigest()


@pytest.mark.parametrize("size", [0, 1, (1 << 18) - 1, 1 << 18, (1 << 20) + 1, 3 * (1 << 20) + 7])
def test_hash_source_file_digest_is_unchanged(tmp_path, size):
    """Record keys hash the source digests: the file_digest version must give the very same
    hex as the chunked loop it replaced, at and across buffer boundaries."""
    p = tmp_path / "mesh.obj"
    p.write_bytes(np.random.default_rng(size).integers(0, 256, size, dtype=np.uint8).tobytes())
    assert store.hash_source_file(p) == _chunked_sha256(p)


def test_hash_source_file_known_vectors(tmp_path):
    (tmp_path / "abc").write_bytes(b"abc")
    (tmp_path / "empty").write_bytes(b"")
    assert store.hash_source_file(tmp_path / "abc") == \
        "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
    assert store.hash_source_file(tmp_path / "empty") == \
        "e3b0c44298fc1c149afbf4c8996fb92427ae41e4649b934ca495991b7852b855"


def test_hash_source_file_refuses_a_folder(tmp_path):
    with pytest.raises(store.NotRegularFile):
        store.hash_source_file(tmp_path)


def test_record_checksum_is_the_sample_file_sha256(tmp_path):
    sdf, deform, color = _arrays()
    meta = store.write_record(tmp_path / "r", sdf=sdf, deform=deform, color=color, meta={})
    data = (tmp_path / "r" / store.SAMPLE_NAME).read_bytes()
    assert meta["sample_sha256"] == hashlib.sha256(data).hexdigest()


def test_read_meta_is_the_one_checked_reader(tmp_path):
    """read_meta: a JSON object or MetaError naming the file; an oversized file is refused
    from its size, before it is read."""
    from tetrapipe.pipeline import store
    folder = tmp_path / "rec"
    folder.mkdir()
    with pytest.raises(store.MetaError, match="meta.json"):
        store.read_meta(folder)                      # missing
    (folder / store.META_NAME).write_text("[1, 2]")
    with pytest.raises(store.MetaError, match="not a JSON object"):
        store.read_meta(folder)
    (folder / store.META_NAME).write_text("{not json")
    with pytest.raises(store.MetaError, match="unreadable"):
        store.read_meta(folder)
    with open(folder / store.META_NAME, "wb") as f:  # sparse: no bytes are written
        f.truncate(store.META_MAX_BYTES + 1)
    with pytest.raises(store.MetaError, match="bytes, more than"):
        store.read_meta(folder)
    (folder / store.META_NAME).write_text('{"key": "k", "num_vertices": 5}')
    assert store.read_meta(folder) == {"key": "k", "num_vertices": 5}
