"""Issue 11, ingest side: regular files only (3), counting before allocating (4), texture
memory (5), symlinks out of SOURCE and no echoed contents (6), finite map_Kd options (10),
diagnostics (14). Every test data file is generated in tmp_path."""
from __future__ import annotations

import hashlib
import json
import os
import struct
import threading
import time
import tracemalloc
import zlib
from pathlib import Path

import numpy as np
import PIL.Image
import pytest
import trimesh

from tetrapipe.pipeline import store
from tetrapipe.pipeline.errors import REASONS, ShapeError
from tetrapipe.pipeline.ingest import IngestConfig, IngestLimits, load_record, load_shape
from tetrapipe.pipeline.shapenet import ShapeRecord, discover, read_split_csv
from tetrapipe.pipeline.texture import MAX_DECODE_PIXELS, sample_bilinear

TRI = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 2 4\nf 1 3 4\nf 2 3 4\n"
SECRET = "root:*:19000:0:99999:7:::SECRETTOKEN"


def put(path: Path, text: str = TRI) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def within(seconds: float, fn, *args, **kw):
    """Run fn in a daemon thread; fail (instead of hanging the suite) if it blocks."""
    out: dict = {}

    def run():
        try:
            out["value"] = fn(*args, **kw)
        except BaseException as exc:  # noqa: BLE001 - re-raised below
            out["error"] = exc

    t = threading.Thread(target=run, daemon=True)
    t.start()
    t.join(seconds)
    assert not t.is_alive(), f"{getattr(fn, '__name__', fn)} blocked for {seconds} s"
    if "error" in out:
        raise out["error"]
    return out.get("value")


def error_of(fn, *args, **kw) -> ShapeError:
    with pytest.raises(ShapeError) as info:
        within(10, fn, *args, **kw)
    assert info.value.reason in REASONS
    return info.value


def peak_of(fn, *args, **kw):
    """(result or exception, peak traced bytes, seconds)."""
    tracemalloc.start()
    t0 = time.perf_counter()
    try:
        res = fn(*args, **kw)
    except Exception as exc:  # noqa: BLE001
        res = exc
    dt = time.perf_counter() - t0
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return res, peak, dt


# ------------------------------------------------------------------ 3: regular files only

def test_fifo_mesh_is_not_a_file_and_never_blocks(tmp_path):
    p = tmp_path / "model_normalized.obj"
    os.mkfifo(p)
    assert error_of(load_shape, p).reason == "not_a_file"


def test_symlink_to_dev_zero_is_not_a_file(tmp_path):
    p = tmp_path / "m.obj"
    p.symlink_to("/dev/zero")
    err = error_of(load_shape, p)
    assert err.reason == "not_a_file" and "character device" in str(err)


def test_hashing_refuses_non_regular_files(tmp_path):
    fifo = tmp_path / "f.obj"
    os.mkfifo(fifo)
    for p in (fifo, Path("/dev/zero")):
        with pytest.raises(store.NotRegularFile):
            within(5, store.hash_source_file, p)
    with pytest.raises(OSError):  # what failure.json's fingerprint catches
        within(5, store.read_regular, fifo)
    real = put(tmp_path / "ok.obj")
    assert store.hash_source_file(real) == hashlib.sha256(real.read_bytes()).hexdigest()
    # a source swapped for a FIFO after loading: file_hashes raises instead of blocking
    s = load_shape(real)
    real.unlink()
    os.mkfifo(real)
    with pytest.raises(OSError):
        within(5, s.file_hashes)


def test_discovery_records_fifo_as_not_a_file(tmp_path):
    root = tmp_path / "src"
    put(root / "02691156" / "good" / "models" / "model_normalized.obj")
    fifo = root / "02691156" / "fifo" / "models" / "model_normalized.obj"
    fifo.parent.mkdir(parents=True)
    os.mkfifo(fifo)
    os.mkfifo(root / "02691156" / "loose.obj")  # a loose file beside the model folders
    plain = tmp_path / "plain"
    put(plain / "a.obj")
    os.mkfifo(plain / "b.obj")
    recs = {r.model_id: r for r in within(10, discover, root)}
    assert recs["good"].problem is None and recs["good"].path is not None
    bad = recs["fifo"]
    assert bad.problem == "not_a_file" and bad.path is None  # nothing downstream opens it
    assert ShapeRecord.from_dict(bad.to_dict()) == bad
    assert error_of(load_record, bad).reason == "not_a_file"
    assert recs["loose"].problem == "not_a_file" and recs["loose"].path is None
    precs = {r.model_id: r for r in within(10, discover, plain)}
    assert precs["a"].problem is None and precs["b"].problem == "not_a_file"
    assert error_of(load_record, precs["b"]).reason == "not_a_file"


# ------------------------------------------------------------------ 4: count before allocating

def test_obj_of_6m_faces_fails_too_large_fast_and_small(tmp_path):
    p = tmp_path / "big.obj"
    p.write_bytes(b"v 0 0 0\nv 1 0 0\nv 0 1 0\n" + b"f 1 2 3\n" * 6_000_000)  # 48 MB
    assert p.stat().st_size > 48_000_000
    res, peak, dt = peak_of(load_shape, p)
    assert isinstance(res, ShapeError) and res.reason == "too_large", res
    assert "counted before reading" in str(res)
    assert dt < 2.0, dt
    assert peak < 150e6, peak  # the file's bytes plus counters; was 4.1 GB RSS


def _glb(positions: np.ndarray, indices: np.ndarray, n_nodes: int) -> bytes:
    pos = np.ascontiguousarray(positions, "<f4").tobytes()
    idx = np.ascontiguousarray(indices, "<u4").tobytes()
    binary = pos + idx
    binary += b"\0" * (-len(binary) % 4)
    tree = {
        "asset": {"version": "2.0"},
        "buffers": [{"byteLength": len(binary)}],
        "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": len(pos)},
                        {"buffer": 0, "byteOffset": len(pos), "byteLength": len(idx)}],
        "accessors": [{"bufferView": 0, "componentType": 5126, "count": len(positions),
                       "type": "VEC3", "min": positions.min(0).tolist(),
                       "max": positions.max(0).tolist()},
                      {"bufferView": 1, "componentType": 5125, "count": indices.size,
                       "type": "SCALAR"}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "indices": 1}]}],
        "nodes": [{"mesh": 0, "translation": [2.0 * i, 0.0, 0.0]} for i in range(n_nodes)],
        "scenes": [{"nodes": list(range(n_nodes))}],
        "scene": 0,
    }
    js = json.dumps(tree).encode()
    js += b" " * (-len(js) % 4)
    body = struct.pack("<II", len(js), 0x4E4F534A) + js + \
        struct.pack("<II", len(binary), 0x004E4942) + binary
    return struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body


def _grid(n: int) -> tuple[np.ndarray, np.ndarray]:
    """n x n vertices, 2 (n-1)^2 triangles in the z = 0 plane."""
    y, x = np.mgrid[0:n, 0:n]
    v = np.stack([x.ravel() / (n - 1), y.ravel() / (n - 1), np.zeros(n * n)], 1)
    i = (y[:-1, :-1] * n + x[:-1, :-1]).ravel()
    f = np.concatenate([np.stack([i, i + 1, i + n + 1], 1), np.stack([i, i + n + 1, i + n], 1)])
    return v.astype(np.float32), f.astype(np.uint32)


def test_glb_instancing_one_mesh_30_times_fails_too_large_fast(tmp_path):
    v, f = _grid(320)                       # 203,522 faces
    assert 203_000 < len(f) < 204_000
    p = tmp_path / "inst.glb"
    p.write_bytes(_glb(v, f, 30))           # 30 x 203k = 6.1M faces over the 5M limit
    assert p.stat().st_size < 4e6
    res, peak, dt = peak_of(load_shape, p)
    assert isinstance(res, ShapeError) and res.reason == "too_large", res
    assert "counted before reading" in str(res) and "6105660" in str(res)
    assert dt < 2.0 and peak < 100e6, (dt, peak)
    # the same builder with a small mesh and 3 instances loads, every instance counted
    v, f = _grid(5)
    p.write_bytes(_glb(v, f, 3))
    assert len(load_shape(p).faces) == 3 * len(f)
    res = error_of(load_shape, p, limits=IngestLimits(max_faces=3 * len(f) - 1))
    assert res.reason == "too_large" and "counted before reading" in str(res)


def test_vertex_limit_exists_and_applies(tmp_path):
    p = put(tmp_path / "v.obj", "".join(f"v {i} {i % 3} {i % 5}\n" for i in range(20))
            + "f 1 2 4\n")
    assert len(load_shape(p, limits=IngestLimits(max_vertices=20)).faces) == 1
    err = error_of(load_shape, p, limits=IngestLimits(max_vertices=19))
    assert err.reason == "too_large" and "vertices" in str(err)
    # records the prefix scan does not see (indented) are still caught after parsing
    q = put(tmp_path / "w.obj", "".join(f"  v {i} {i % 3} {i % 5}\n" for i in range(20))
            + "f 1 2 4\n")
    assert error_of(load_shape, q, limits=IngestLimits(max_vertices=19)).reason == "too_large"
    assert IngestLimits().max_vertices >= 3 * IngestLimits().max_faces  # a soup at the limit


def test_lying_headers_claiming_too_much_are_too_large(tmp_path):
    ply = tmp_path / "h.ply"
    ply.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 1000000000\n"
                    b"property float x\nproperty float y\nproperty float z\nelement face 1\n"
                    b"property list uchar int vertex_indices\nend_header\n" + b"\0" * 64)
    t0 = time.perf_counter()
    assert error_of(load_shape, ply).reason == "too_large"  # was no_faces
    off = put(tmp_path / "h.off", "OFF\n# comment\n100000000 1 0\n0 0 0\n")
    assert error_of(load_shape, off).reason == "too_large"
    assert time.perf_counter() - t0 < 0.5
    stl = tmp_path / "box.stl"
    stl.write_bytes(trimesh.creation.box().export(file_type="stl"))  # 12 triangles
    err = error_of(load_shape, stl, limits=IngestLimits(max_faces=11))
    assert err.reason == "too_large" and "counted before reading" in str(err)
    err = error_of(load_shape, stl, limits=IngestLimits(max_vertices=35))
    assert err.reason == "too_large"


# ------------------------------------------------------------------ 5: texture memory

def _png(path: Path, rgb) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    PIL.Image.fromarray(np.asarray(rgb, np.uint8)).save(path)
    return path


QUADS = """mtllib m.mtl
v 0 0 0
v 1 0 0
v 1 1 0
v 0 1 0
v 2 0 0
v 3 0 0
v 3 1 0
v 2 1 0
vt 0 0
vt 1 0
vt 1 1
vt 0 1
usemtl a
f 1/1 2/2 3/3 4/4
usemtl b
f 5/1 6/2 7/3 8/4
usemtl unused
f 1/1 1/1 1/1
"""


def _two_textures(tmp_path, size=64):
    rng = np.random.default_rng(0)
    _png(tmp_path / "a.png", rng.integers(0, 256, (size, size, 3)))
    _png(tmp_path / "b.png", rng.integers(0, 256, (size, size, 3)))
    (tmp_path / "unused.png").write_bytes(b"\x89PNG\r\n\x1a\n corrupt")  # would warn if decoded
    put(tmp_path / "m.mtl", "newmtl a\nmap_Kd a.png\nnewmtl b\nmap_Kd b.png\n"
        "newmtl unused\nmap_Kd unused.png\n")
    return put(tmp_path / "m.obj", QUADS)


def test_textures_are_uint8_and_only_used_ones_are_decoded(tmp_path):
    s = load_shape(_two_textures(tmp_path))
    texs = [m.texture for m in s.materials if m.texture is not None]
    assert len(texs) == 2 and all(t.dtype == np.uint8 and t.shape == (64, 64, 3) for t in texs)
    # the 'unused' material's faces are all degenerate: its (corrupt) texture is never decoded
    assert not any("unused.png" in w for w in s.warnings), s.warnings
    assert all(m.texture_source is None for m in s.materials)
    c = s.color_at(np.arange(len(s.faces)), np.full((len(s.faces), 3), 1 / 3))
    assert c.dtype == np.float32 and np.isfinite(c).all()


def test_sample_bilinear_uint8_equals_float():
    tex = np.random.default_rng(1).integers(0, 256, (8, 5, 3)).astype(np.uint8)
    uv = np.random.default_rng(2).uniform(-2, 3, (100, 2))
    np.testing.assert_allclose(sample_bilinear(tex, uv),
                               sample_bilinear(tex.astype(np.float32) / 255.0, uv), atol=1e-6)


def test_texture_budget_downsamples_with_a_warning(tmp_path):
    p = _two_textures(tmp_path)
    s = load_shape(p, config=IngestConfig(max_texture_pixels=1024))
    texs = [m.texture for m in s.materials if m.texture is not None]
    assert len(texs) == 2
    assert sum(t.shape[0] * t.shape[1] for t in texs) <= 1024
    assert all(t.dtype == np.uint8 and t.shape[0] >= 20 for t in texs)
    assert any("budget" in w for w in s.warnings), s.warnings  # -> meta.json "warnings"
    full = load_shape(p)  # the default budget leaves small textures alone, no warning
    assert not any("budget" in w for w in full.warnings)


def test_decode_cap_refuses_png_and_reduces_jpeg(tmp_path):
    rng = np.random.default_rng(3)
    _png(tmp_path / "p.png", rng.integers(0, 256, (64, 64, 3)))
    jpg = PIL.Image.fromarray(rng.integers(0, 256, (64, 64, 3)).astype(np.uint8))
    jpg.save(tmp_path / "j.jpg")
    put(tmp_path / "m.mtl", "newmtl a\nmap_Kd p.png\nnewmtl b\nmap_Kd j.jpg\n")
    p = put(tmp_path / "m.obj", QUADS.replace("usemtl unused\nf 1/1 1/1 1/1\n", ""))
    s = load_shape(p, config=IngestConfig(max_decode_pixels=1000))  # 64^2 = 4096 over it
    tex = {m.name: m.texture for m in s.materials}
    assert tex["a"] is None and any("'p.png' refused: 64x64" in w for w in s.warnings)
    assert tex["b"] is not None and tex["b"].shape == (16, 16, 3)  # JPEG drafted by 4


def _grey_png(path: Path, side: int) -> Path:
    """A valid side x side 8-bit greyscale PNG, written without holding the image."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + \
            struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    comp = zlib.compressobj(1)
    rows = b"\0" * (side + 1) * 500  # filter byte + pixels, 500 rows at a time
    idat = []
    for start in range(0, side, 500):
        n = min(500, side - start)
        idat.append(comp.compress(rows[:(side + 1) * n]))
    idat.append(comp.flush())
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", side, side,
                                                                      8, 0, 0, 0, 0))
                     + chunk(b"IDAT", b"".join(idat)) + chunk(b"IEND", b""))
    return path


def test_pixel_cap_applies_before_decoding(tmp_path):
    assert MAX_DECODE_PIXELS < PIL.Image.MAX_IMAGE_PIXELS  # ours triggers first
    _grey_png(tmp_path / "huge.png", 13000)  # 169M pixels: 667 MB decoded before the fix
    put(tmp_path / "m.mtl", "newmtl a\nmap_Kd huge.png\n")
    put(tmp_path / "m.obj", "mtllib m.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 0 1\n"
        "usemtl a\nf 1/1 2/2 3/3\n")
    s, peak, dt = peak_of(load_shape, tmp_path / "m.obj")
    assert not isinstance(s, Exception), s
    assert not s.textured and any("refused" in w and "13000x13000" in w for w in s.warnings)
    assert peak < 30e6, peak


# ------------------------------------------------------------------ 6: symlinks, messages

def test_folder_symlink_out_of_source_is_refused(tmp_path):
    root = tmp_path / "src"
    put(root / "a" / "m.obj")
    put(tmp_path / "foreign" / "pkg" / "x.obj")
    put(tmp_path / "foreign" / "y.obj")
    (root / "link").symlink_to(tmp_path / "foreign", target_is_directory=True)
    put(root / "02691156" / "real" / "models" / "model_normalized.obj")
    (root / "02691156" / "borrowed").symlink_to(root / "a", target_is_directory=True)  # inside
    put(tmp_path / "other" / "models" / "model_normalized.obj")
    (root / "02691156" / "away").symlink_to(tmp_path / "other", target_is_directory=True)
    (root / "a" / "shadow.off").symlink_to(put(tmp_path / "shadow", SECRET + "\n"))
    recs = {r.key: r for r in discover(root)}
    assert not any("x" == r.model_id or "y" == r.model_id for r in recs.values()), recs
    assert recs["a/m"].problem is None
    for key in ("link", "02691156/away", "a/shadow"):
        r = recs[key]
        assert r.problem == "outside_source" and r.path is None, r
        err = error_of(load_record, r)
        assert err.reason == "outside_source" and SECRET not in str(err)
    assert recs["02691156/real"].problem is None and recs["02691156/borrowed"].problem is None
    # the library keyword the CLI's --follow-symlinks passes
    keys = {r.key for r in discover(root, follow_symlinks=True)}
    assert {"link/y", "link/pkg/x", "02691156/away", "a/shadow"} <= keys
    # a record discovered without following, whose file became a link out: checked at load
    r = recs["a/m"]
    os.unlink(r.path)
    r.path.symlink_to(tmp_path / "foreign" / "y.obj")
    assert error_of(load_record, r).reason == "outside_source"


def test_link_to_filesystem_root_is_not_walked(tmp_path):
    root = tmp_path / "src"
    put(root / "m.obj")
    (root / "everything").symlink_to("/", target_is_directory=True)
    (root / "proc").symlink_to("/proc", target_is_directory=True)
    recs = within(10, discover, root)
    assert {r.key: r.problem for r in recs} == {"m": None, "everything": "outside_source",
                                              "proc": "outside_source"}
    # following links still never walks a pseudo file system
    only_proc = tmp_path / "p"
    only_proc.mkdir()
    (only_proc / "proc").symlink_to("/proc", target_is_directory=True)
    recs = within(10, discover, only_proc, follow_symlinks=True)
    assert [r.problem for r in recs] == ["outside_source"]


@pytest.mark.parametrize("name, content", [
    ("a.off", SECRET + "\n1 2 3\n"),                         # "not an OFF file (header ...)"
    ("b.obj", "v 0 0 0\nv 1 0 0\nv 0 1 " + SECRET + "\nf 1 2 3\n"),
    ("c.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 " + SECRET + "\n"),
    ("d.off", "OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 " + SECRET + "\n3 0 1 2\n"),
    ("e.ply", "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
              "property float z\nelement face 1\nproperty list uchar int vertex_indices\n"
              "end_header\n0 0 0\n1 0 0\n0 1 " + SECRET + "\n3 0 1 2\n"),
    ("f.gltf", '{"asset": {"version": "2.0"}, "meshes": [{"primitives": [{"attributes": '
               '{"POSITION": "' + SECRET + '"}}]}], "nodes": [{"mesh": 0}], '
               '"scenes": [{"nodes": [0]}]}'),
    ("g.stl", "solid " + SECRET + "\nfacet normal 0 0 1\nouter loop\nvertex 0 0 " + SECRET
              + "\nendloop\nendfacet\n"),
])
def test_messages_never_quote_file_contents(tmp_path, name, content):
    p = put(tmp_path / name, content)
    try:
        s = load_shape(p)
        text = " ".join(s.warnings)
    except ShapeError as exc:
        text = str(exc)
    assert "SECRETTOKEN" not in text and "root:" not in text, text


def test_off_header_message_gives_offset_and_type(tmp_path):
    p = put(tmp_path / "s.off", SECRET + "\n")
    err = error_of(load_shape, p)
    assert err.reason == "unreadable" and "bad header at byte 0, text" in str(err)


def test_mtl_warnings_never_quote_values(tmp_path):
    put(tmp_path / "m.mtl", f"newmtl a\nKd {SECRET}\nKd 1 {SECRET}\n")
    p = put(tmp_path / "m.obj", "mtllib m.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nusemtl a\nf 1 2 3\n")
    s = load_shape(p)
    assert len(s.warnings) == 2 and "line 2" in s.warnings[0], s.warnings
    assert not any("SECRETTOKEN" in w for w in s.warnings)


def test_split_csv_error_names_the_file_not_its_contents(tmp_path):
    passwd = put(tmp_path / "passwd", SECRET + "\ndaemon:x:1:1:daemon:/usr/sbin:/bin/sh\n")
    with pytest.raises(ValueError) as info:
        read_split_csv(passwd)
    msg = str(info.value)
    assert str(passwd) in msg and "synsetId" in msg and "SECRETTOKEN" not in msg
    assert "root" not in msg.replace(str(passwd), "")
    binary = tmp_path / "bin.csv"
    binary.write_bytes(b"id,synsetId,modelId,split\n\xff\xfe" + SECRET.encode())
    with pytest.raises(ValueError, match="offset") as info:
        read_split_csv(binary)
    assert "SECRETTOKEN" not in str(info.value)
    fifo = tmp_path / "split.csv"
    os.mkfifo(fifo)
    with pytest.raises(ValueError, match="FIFO"):
        within(5, read_split_csv, fifo)


# ------------------------------------------------------------------ 10: map_Kd -s / -o

def test_non_finite_map_options_warn_and_default(tmp_path):
    _png(tmp_path / "t.png", np.full((4, 4, 3), 128))
    put(tmp_path / "m.mtl", "newmtl a\nmap_Kd -s nan 1e400 1 -o inf 0 t.png\n")
    p = put(tmp_path / "m.obj", "mtllib m.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvt 1 0\n"
            "vt 0 1\nusemtl a\nf 1/1 2/2 3/3\n")
    s = load_shape(p)
    (m,) = [m for m in s.materials if m.name == "a"]
    assert m.uv_scale == (1.0, 1.0) and m.uv_offset == (0.0, 0.0)
    assert m.texture is not None
    assert sum("not finite" in w for w in s.warnings) == 2, s.warnings
    c = s.color_at(np.zeros(5, np.int64), np.full((5, 3), 1 / 3))
    assert np.isfinite(c).all()
    np.testing.assert_allclose(c, 128 / 255, atol=1e-6)


# ------------------------------------------------------------------ 14: diagnostics

@pytest.mark.parametrize("uri", ["../outside.bin", "/etc/passwd", "sub/../../outside.bin"])
def test_refused_gltf_buffer_has_reason_refused(tmp_path, uri):
    files = trimesh.creation.box().export(file_type="gltf")
    tree = json.loads(files["model.gltf"])
    first = tree["buffers"][0]["uri"]
    (tmp_path / "outside.bin").write_bytes(files[first])
    model = tmp_path / "model"
    model.mkdir()
    for b in tree["buffers"][1:]:
        (model / b["uri"]).write_bytes(files[b["uri"]])
    tree["buffers"][0]["uri"] = uri
    (model / "model.gltf").write_text(json.dumps(tree))
    err = error_of(load_shape, model / "model.gltf")
    assert err.reason == "refused" and "FileNotFoundError" not in str(err)
    # the same buffer inside the model folder loads
    (model / "inside.bin").write_bytes(files[first])
    tree["buffers"][0]["uri"] = "inside.bin"
    (model / "model.gltf").write_text(json.dumps(tree))
    assert len(load_shape(model / "model.gltf").faces) == 12


def test_manifest_hash_file_never_blocks_on_a_fifo(tmp_path):
    # failure.json hashing goes through manifest.hash_file: a mesh swapped for a FIFO after
    # discovery must give an OSError at once (source_fingerprint -> None), not block in open()
    import threading

    from tetrapipe.pipeline import manifest as mf

    fifo = tmp_path / "model_normalized.obj"
    os.mkfifo(fifo)
    result = {}
    t = threading.Thread(target=lambda: result.update(fp=mf.source_fingerprint(fifo)), daemon=True)
    t.start()
    t.join(5)
    assert not t.is_alive(), "hashing a FIFO blocked"
    assert result["fp"] is None
    with pytest.raises(OSError):
        mf.hash_file(fifo)


def test_cli_follow_symlinks_flag_reaches_discovery(tmp_path, procedural_tree):
    # a synset folder linked from outside SOURCE: refused (no path) unless --follow-symlinks
    import json as _json

    from typer.testing import CliRunner

    from tetrapipe.flows.cli import app

    elsewhere = procedural_tree        # read-only: only linked to
    src = tmp_path / "src"
    src.mkdir()
    synset = sorted(p for p in elsewhere.iterdir() if p.is_dir())[0]
    (src / synset.name).symlink_to(synset, target_is_directory=True)
    runner = CliRunner()

    def listed(*extra):
        res = runner.invoke(app, ["discover", str(src), "--json", *extra])
        assert res.exit_code == 0, res.output
        return [_json.loads(line) for line in res.stdout.splitlines() if line.startswith("{")]

    refused = listed()
    assert refused and all(r["path"] is None for r in refused)
    followed = listed("--follow-symlinks")
    assert followed and all(r["path"] for r in followed)


def test_out_of_memory_while_reading_is_too_large(tmp_path, monkeypatch):
    # a MemoryError inside the readers (the worker's address-space limit) is the mesh being
    # too large for a worker, not an unreadable file
    from tetrapipe.pipeline import ingest
    from tetrapipe.pipeline.errors import ShapeError

    mesh = tmp_path / "m.obj"
    mesh.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")

    def boom(*a, **k):
        raise MemoryError

    monkeypatch.setattr(ingest, "_build", boom)
    with pytest.raises(ShapeError) as ei:
        ingest.load_shape(mesh)
    assert ei.value.reason == "too_large"
