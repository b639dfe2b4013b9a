"""Malformed corpus: each file either loads correctly or raises ShapeError with a fitting
reason, and nothing else (the batch code catches ShapeError only)."""
from __future__ import annotations

import builtins
import codecs
from pathlib import Path

import numpy as np
import PIL.Image
import pytest
import trimesh

from tetrapipe.pipeline.errors import REASONS, ShapeError
from tetrapipe.pipeline.ingest import IngestLimits, load_shape

CUBE_OBJ = "\n".join(
    [f"v {x} {y} {z}" for x in (0, 1) for y in (0, 1) for z in (0, 1)]
    + ["f 1 3 4 2", "f 5 6 8 7", "f 1 2 6 5", "f 3 7 8 4", "f 1 5 7 3", "f 2 4 8 6"]) + "\n"


def reason_of(path: Path, **kw) -> str:
    with pytest.raises(ShapeError) as info:
        load_shape(path, **kw)
    err = info.value
    assert err.reason in REASONS
    assert str(path) in str(err)  # the message names the file
    return err.reason


def garbage(n: int = 4096, seed: int = 0) -> bytes:
    return np.random.default_rng(seed).integers(0, 256, n, dtype=np.uint8).tobytes()


def _box_bytes(ext: str) -> bytes:
    m = trimesh.creation.box()
    m.visual.vertex_colors = np.tile([200, 10, 10, 255], (8, 1)).astype(np.uint8)
    data = m.export(file_type=ext)
    return data.encode() if isinstance(data, str) else data


@pytest.mark.parametrize("ext", ["obj", "ply", "stl", "glb", "gltf", "off"])
def test_empty_file(tmp_path, ext):
    p = tmp_path / f"e.{ext}"
    p.write_bytes(b"")
    assert reason_of(p) == "empty"


@pytest.mark.parametrize("ext", ["obj", "ply", "stl", "glb", "gltf", "off"])
def test_binary_garbage(tmp_path, ext):
    p = tmp_path / f"g.{ext}"
    p.write_bytes(garbage())
    assert reason_of(p) == "unreadable"


def test_truncated_obj_mid_vertex_line(tmp_path):
    cut = CUBE_OBJ.index("v 1 0 1") + len("v 1 0")  # "v 1 0" then EOF
    p = tmp_path / "t.obj"
    p.write_text(CUBE_OBJ[:cut])
    assert reason_of(p) == "unreadable"


def test_truncated_obj_mid_face_section_loads_what_is_complete(tmp_path):
    cut = CUBE_OBJ.index("f 3 7 8 4") + len("f 3 7")  # a two-corner face at the end
    p = tmp_path / "t.obj"
    p.write_text(CUBE_OBJ[:cut])
    s = load_shape(p)
    assert len(s.faces) == 3 * 2
    assert any("fewer than 3 corners" in w for w in s.warnings)


def test_truncated_obj_dangling_index(tmp_path):
    p = tmp_path / "t.obj"
    p.write_text(CUBE_OBJ.split("v 1 1 1")[0] + "f 1 2 8\n")  # vertex 8 never written
    assert reason_of(p) == "unreadable"


@pytest.mark.parametrize("ext", ["stl", "ply", "glb", "off"])
def test_truncated_binary(tmp_path, ext):
    data = _box_bytes(ext)
    p = tmp_path / f"t.{ext}"
    p.write_bytes(data[: len(data) * 2 // 3])
    assert reason_of(p) == "unreadable"


@pytest.mark.parametrize("text", ["OFF\n8 12 0\n0 0 0\n1 0 0\n",        # truncated
                                  "PLY\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n",
                                  "OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n",
                                  "OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n4 0 1 2\n",
                                  "OFF\nthree 1 0\n"])
def test_malformed_off(tmp_path, text):
    p = tmp_path / "m.off"
    p.write_text(text)
    assert reason_of(p) == "unreadable"


@pytest.mark.parametrize("bad", ["nan", "inf", "-inf", "1e400"])
def test_non_finite_vertex(tmp_path, bad):
    p = tmp_path / "n.obj"
    p.write_text(CUBE_OBJ.replace("v 1 1 1", f"v 1 {bad} 1"))
    assert reason_of(p) == "non_finite"


def test_huge_coordinates_normalise(tmp_path):
    p = tmp_path / "h.obj"
    text = "\n".join(f"v {x * 1e30} {y * 1e30 + 5e29} {z * 2e29}" for x in (0, 1)
                     for y in (0, 1) for z in (0, 1)) + "\n" + CUBE_OBJ.split("\n", 8)[8]
    p.write_text(text)
    s = load_shape(p)
    lo, hi = s.vertices.min(0), s.vertices.max(0)
    np.testing.assert_allclose((lo + hi) / 2, 0, atol=1e-12)
    np.testing.assert_allclose(hi - lo, [1.9, 1.9, 0.38], rtol=1e-12)
    assert s.mesh.is_watertight


def test_overflowing_coordinate_range(tmp_path):
    p = tmp_path / "o.obj"
    p.write_text(CUBE_OBJ.replace("v 0 0 0", "v -1.5e308 0 0").replace("v 1 1 1", "v 1.5e308 1 1"))
    assert reason_of(p) == "non_finite"


def test_vertices_only(tmp_path):
    p = tmp_path / "v.obj"
    p.write_text(CUBE_OBJ.split("f ")[0])
    assert reason_of(p) == "no_faces"


@pytest.mark.parametrize("record", ["l 1 2 3 4", "p 1 2 3"])
def test_lines_or_points_only(tmp_path, record):
    p = tmp_path / "l.obj"
    p.write_text(CUBE_OBJ.split("f ")[0] + record + "\n")
    with pytest.raises(ShapeError) as info:
        load_shape(p)
    assert info.value.reason == "no_faces"
    assert ("line" if record[0] == "l" else "point") in info.value.detail


def test_points_only_ply(tmp_path):
    p = tmp_path / "cloud.ply"
    trimesh.PointCloud(np.random.default_rng(0).normal(size=(50, 3))).export(p)
    assert reason_of(p) == "no_faces"


@pytest.mark.parametrize("codec,bom", [("utf-16-le", codecs.BOM_UTF16_LE),
                                       ("utf-16-be", codecs.BOM_UTF16_BE),
                                       ("utf-8", codecs.BOM_UTF8)])
def test_obj_with_bom_decodes(tmp_path, codec, bom):
    p = tmp_path / "u.obj"
    p.write_bytes(bom + CUBE_OBJ.encode(codec))
    s = load_shape(p)
    assert (len(s.vertices), len(s.faces)) == (8, 12)


def test_utf16_without_bom_is_unreadable(tmp_path):
    p = tmp_path / "u.obj"
    p.write_bytes(CUBE_OBJ.encode("utf-16-le"))
    assert reason_of(p) == "unreadable"


def test_missing_mtl_loads_grey(tmp_path):
    p = tmp_path / "m.obj"
    p.write_text("mtllib nowhere.mtl\nusemtl wood\n" + CUBE_OBJ)
    s = load_shape(p)
    assert any("nowhere.mtl" in w and "not found" in w for w in s.warnings)
    np.testing.assert_allclose(s.color_at_points(s.vertices), 0.5)


def test_corrupt_texture_falls_back_to_kd(tmp_path):
    p = tmp_path / "c.obj"
    p.write_text("mtllib c.mtl\nvt 0 0\nusemtl m\n" + CUBE_OBJ.replace(" 2", " 2/1"))
    (tmp_path / "c.mtl").write_text("newmtl m\nKd 0.1 0.7 0.3\nmap_Kd tex.png\n")
    (tmp_path / "tex.png").write_bytes(b"\x89PNG\r\n\x1a\n" + garbage(300))
    s = load_shape(p)
    assert not s.textured
    assert any("tex.png" in w and "unreadable" in w for w in s.warnings)
    np.testing.assert_allclose(s.color_at_points(s.vertices), np.tile([0.1, 0.7, 0.3], (8, 1)),
                               atol=1e-6)


@pytest.fixture
def outside_png(tmp_path):
    """A distinctively coloured PNG outside the model folder, and a spy on file opens."""
    secret = tmp_path / "secret" / "evil.png"
    secret.parent.mkdir()
    PIL.Image.fromarray(np.full((2, 2, 3), [255, 0, 255], np.uint8)).save(secret)
    return secret


@pytest.mark.parametrize("style", ["relative", "absolute", "symlink", "mtl_outside"])
def test_texture_escaping_the_model_folder_is_never_opened(tmp_path, outside_png, style,
                                                           monkeypatch):
    model = tmp_path / "models_root" / "chair1"
    model.mkdir(parents=True)
    ref = {"relative": "../../secret/evil.png", "absolute": str(outside_png),
           "symlink": "link.png", "mtl_outside": "tex.png"}[style]
    if style == "symlink":
        (model / "link.png").symlink_to(outside_png)
    mtl_ref = "../../secret/m.mtl" if style == "mtl_outside" else "m.mtl"
    (outside_png.parent / "m.mtl").write_text("newmtl m\nmap_Kd evil.png\n")
    (model / "m.mtl").write_text(f"newmtl m\nmap_Kd {ref}\n")
    (model / "m.obj").write_text(f"mtllib {mtl_ref}\nvt 0 0\nusemtl m\n"
                                 + CUBE_OBJ.replace(" 2", " 2/1"))
    opened: list[str] = []
    real_open, real_pil_open = builtins.open, PIL.Image.open

    def spy_open(file, *a, **k):
        opened.append(str(file))
        return real_open(file, *a, **k)

    def spy_pil_open(fp, *a, **k):
        opened.append(str(fp))
        return real_pil_open(fp, *a, **k)

    monkeypatch.setattr(builtins, "open", spy_open)
    monkeypatch.setattr(PIL.Image, "open", spy_pil_open)
    s = load_shape(model / "m.obj")
    monkeypatch.undo()
    assert not s.textured
    assert any("refused" in w for w in s.warnings), s.warnings
    np.testing.assert_allclose(s.color_at_points(s.vertices), 0.5)  # fallback, not magenta
    assert not any("secret" in o or "evil" in o or "link.png" in o for o in opened), opened
    assert all("secret" not in str(p) for p in s.source_files)


def test_gltf_image_uri_escaping_is_never_opened(tmp_path, outside_png, monkeypatch):
    import json

    from trimesh.visual.material import PBRMaterial

    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    m = trimesh.Trimesh(v, [[0, 1, 2], [0, 2, 3]], process=False)
    m.visual = trimesh.visual.TextureVisuals(uv=v[:, :2].copy(), material=PBRMaterial(
        baseColorTexture=PIL.Image.fromarray(np.zeros((2, 2, 3), np.uint8)),
        baseColorFactor=[255, 255, 255, 255]))
    model = tmp_path / "g"
    model.mkdir()
    files = m.export(file_type="gltf")
    tree = json.loads(files.pop("model.gltf"))
    for name, data in files.items():
        (model / name).write_bytes(data)
    tree["images"] = [{"uri": "../secret/evil.png"}]
    (model / "model.gltf").write_text(json.dumps(tree))
    opened: list[str] = []
    real_open = builtins.open
    monkeypatch.setattr(builtins, "open",
                        lambda f, *a, **k: opened.append(str(f)) or real_open(f, *a, **k))
    s = load_shape(model / "model.gltf")
    monkeypatch.undo()
    assert not s.textured and any("refused" in w for w in s.warnings)
    assert not any("evil" in o for o in opened)
    assert "evil.png" not in {p.name for p in s.source_files}
    np.testing.assert_allclose(s.color_at_points(s.vertices), 1.0)  # glTF default factor


def test_all_degenerate_faces(tmp_path):
    p = tmp_path / "d.obj"
    p.write_text("v 0 0 0\nv 1 0 0\nv 2 0 0\nv 3 0 0\nf 1 2 3\nf 2 3 4\nf 1 1 4\n")
    assert reason_of(p) == "degenerate"


def test_all_vertices_coincide(tmp_path):
    p = tmp_path / "d.obj"
    p.write_text("v 1 1 1\nv 1 1 1\nv 1 1 1\nf 1 2 3\n")
    assert reason_of(p) == "degenerate"


@pytest.mark.parametrize("name", ["m.fbx", "m.xyz", "mesh", "m.obj.bak"])
def test_unknown_extension(tmp_path, name):
    p = tmp_path / name
    p.write_text(CUBE_OBJ)
    assert reason_of(p) == "unsupported"


def test_missing_file_and_folder(tmp_path):
    assert reason_of(tmp_path / "nope.obj") == "missing_mesh"
    (tmp_path / "dir.obj").mkdir()
    assert reason_of(tmp_path / "dir.obj") == "missing_mesh"


@pytest.mark.parametrize("line", ["v 1 2 abc", "v 1 2", "f 1 2 3.5", "f 1/2/3/4 2 3", "vt"])
def test_malformed_records(tmp_path, line):
    p = tmp_path / "b.obj"
    p.write_text(CUBE_OBJ + line + "\n")
    assert reason_of(p) == "unreadable"


def test_limits(tmp_path):
    p = tmp_path / "c.obj"
    p.write_text(CUBE_OBJ)
    assert reason_of(p, limits=IngestLimits(max_faces=11)) == "too_large"
    assert reason_of(p, limits=IngestLimits(max_bytes=10)) == "too_large"
    assert len(load_shape(p, limits=IngestLimits(max_faces=12)).faces) == 12


def test_gltf_missing_buffer_is_unreadable(tmp_path):
    m = trimesh.creation.box()
    files = m.export(file_type="gltf")
    (tmp_path / "model.gltf").write_bytes(files["model.gltf"])  # buffers not written
    assert reason_of(tmp_path / "model.gltf") == "unreadable"


@pytest.mark.parametrize("ext", ["obj", "ply", "stl", "glb", "off"])
def test_fuzz_only_shape_errors(tmp_path, ext):
    """Truncations and byte flips of valid files: load or ShapeError, never anything else."""
    data = CUBE_OBJ.encode() if ext == "obj" else _box_bytes(ext)
    rng = np.random.default_rng(1)
    p = tmp_path / f"f.{ext}"
    variants = [data[:n] for n in np.linspace(1, len(data) - 1, 25).astype(int)]
    for _ in range(25):
        b = bytearray(data)
        for i in rng.integers(0, len(b), 3):
            b[i] = int(rng.integers(0, 256))
        variants.append(bytes(b))
    outcomes = set()
    for v in variants:
        p.write_bytes(v)
        try:
            s = load_shape(p)
            assert np.isfinite(s.vertices).all() and len(s.faces) > 0
            outcomes.add("ok")
        except ShapeError as exc:
            assert exc.reason in REASONS
            outcomes.add(exc.reason)
    assert "ok" in outcomes and len(outcomes) > 1, outcomes
