"""Mesh ingestion: formats, materials/textures, cleaning, normalisation, colour lookup."""
from __future__ import annotations

import hashlib
import pickle
from pathlib import Path

import numpy as np
import pymeshlab
import pytest
import trimesh
from PIL import Image

from tetrapipe.pipeline.ingest import (
    IngestConfig,
    clean_mesh,
    load_shape,
    model_root,
    normalise_transform,
)
from tetrapipe.pipeline.obj import parse_map_statement, parse_mtl, parse_obj
from tetrapipe.pipeline.texture import SurfaceIndex, barycentric, sample_bilinear

SAMPLES = Path(pymeshlab.__file__).parent / "tests" / "sample_meshes"

# 4x4 texture with a distinct colour per texel (uint8 so the PNG round trip is exact)
_COL, _ROW = np.meshgrid(np.arange(4) * 60 + 10, np.arange(4) * 60 + 20, indexing="xy")
TEX = np.stack([_COL, _ROW, np.full((4, 4), 200)], axis=2).astype(np.uint8)  # per-texel colour


def write_png(path: Path, rgb: np.ndarray) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.asarray(rgb, np.uint8)).save(path)
    return path


def to_frame(shape, pts) -> np.ndarray:
    """Original coordinates -> the shape's normalised frame."""
    pts = np.asarray(pts, float)
    return pts @ shape.transform[:3, :3].T + shape.transform[:3, 3]


def texel(u: float, v: float) -> np.ndarray:
    """Expected colour at a UV (wrapped) that sits at a texel centre of TEX."""
    u, v = u - np.floor(u), v - np.floor(v)
    return TEX[int((1 - v) * 4), int(u * 4)] / 255.0


# ---------------------------------------------------------------- OBJ + MTL

TWO_MATERIALS_OBJ = """\
# faces before any usemtl, then a textured quad with UVs in [2,3]x[-1,0], then a Kd quad
mtllib two.mtl
v 0 0 0
v 1 0 0
v 1 1 0
v 0 1 0
v 2 0 0
v 3 0 0
v 3 1 0
v 2 1 0
v 0 0 -1
v 1 0 -1
v 0 1 -1
vt 2 -1
vt 3 -1
vt 3 0
vt 2 0
f 9 10 11
usemtl textured
f 1/1 2/2 3/3 4/4
usemtl red
f 5 6 7 8
"""

TWO_MATERIALS_MTL = """\
newmtl textured
Kd 0.2 0.2 0.2
map_Kd images\\tex.png
newmtl red
Kd 1 0 0
"""


@pytest.fixture
def two_materials(tmp_path):
    (tmp_path / "two.obj").write_text(TWO_MATERIALS_OBJ)
    (tmp_path / "two.mtl").write_text(TWO_MATERIALS_MTL)
    write_png(tmp_path / "images" / "tex.png", TEX)
    return tmp_path / "two.obj"


def test_two_materials_texel_and_kd(two_materials):
    s = load_shape(two_materials)
    assert s.warnings == []
    assert len(s.faces) == 5  # 1 + 2 + 2 triangles
    assert s.textured
    # texel centres of the textured quad: point (x, y) has uv (x + 2, y - 1)
    xs = (np.arange(4) + 0.5) / 4
    pts = np.array([[x, y, 0.0] for x in xs for y in xs])
    got = s.color_at_points(to_frame(s, pts))
    want = np.array([texel(x + 2, y - 1) for x, y in pts[:, :2]])
    np.testing.assert_allclose(got, want, atol=1e-6)
    # the Kd quad is red, the triangle before usemtl is the grey fallback
    np.testing.assert_allclose(s.color_at_points(to_frame(s, [[2.5, 0.5, 0]])), [[1, 0, 0]])
    np.testing.assert_allclose(s.color_at_points(to_frame(s, [[0.2, 0.2, -1]])),
                               [[0.5, 0.5, 0.5]])
    names = {m.name for m in s.materials}
    assert {"textured", "red", "(default)"} == names
    assert s.materials[[m.name for m in s.materials].index("textured")].texture.shape == (4, 4, 3)


def test_color_at_matches_barycentric_lookup(two_materials):
    s = load_shape(two_materials)
    tex_faces = np.flatnonzero(np.isfinite(s.corner_uvs).all(axis=(1, 2)))
    assert len(tex_faces) == 2
    rng = np.random.default_rng(0)
    bary = rng.dirichlet([1, 1, 1], size=200)
    fid = rng.choice(tex_faces, size=200)
    uv = np.einsum("mk,mkc->mc", bary, s.corner_uvs[fid].astype(np.float64))
    want = sample_bilinear(TEX / 255.0, uv)
    np.testing.assert_allclose(s.color_at(fid, bary), want, atol=1e-6)


def test_shapenet_v2_relative_texture_allowed_only_under_models(tmp_path):
    model = tmp_path / "02958343" / "abc"
    (model / "models").mkdir(parents=True)
    obj = TWO_MATERIALS_OBJ.replace("two.mtl", "model_normalized.mtl")
    (model / "models" / "model_normalized.obj").write_text(obj)
    (model / "models" / "model_normalized.mtl").write_text(
        TWO_MATERIALS_MTL.replace("images\\tex.png", "..\\images\\texture0.png"))
    write_png(model / "images" / "texture0.png", TEX)
    s = load_shape(model / "models" / "model_normalized.obj")
    assert model_root(model / "models" / "model_normalized.obj") == model
    assert s.textured and s.warnings == []
    assert (model / "images" / "texture0.png").resolve() in s.source_files
    # the same '../images' reference from a mesh NOT in a models/ folder escapes its tree
    flat = tmp_path / "flat" / "m"
    flat.mkdir(parents=True)
    (flat / "x.obj").write_text(obj.replace("model_normalized.mtl", "x.mtl"))
    (flat / "x.mtl").write_text(TWO_MATERIALS_MTL.replace("images\\tex.png", "../img.png"))
    write_png(tmp_path / "flat" / "img.png", TEX)
    s2 = load_shape(flat / "x.obj")
    assert not s2.textured
    assert any("refused" in w for w in s2.warnings)


def test_windows_absolute_and_case_mismatched_texture_paths(tmp_path):
    (tmp_path / "m.obj").write_text(TWO_MATERIALS_OBJ.replace("two.mtl", "m.mtl"))
    (tmp_path / "m.mtl").write_text(TWO_MATERIALS_MTL.replace(
        "images\\tex.png", "C:\\Users\\artist\\Desktop\\TEX.png"))
    write_png(tmp_path / "tex.png", TEX)
    s = load_shape(tmp_path / "m.obj")
    assert s.textured  # same-named file next to the MTL, found case-insensitively
    assert any("absolute path not opened" in w for w in s.warnings)
    got = s.color_at_points(to_frame(s, [[0.125, 0.875, 0]]))
    np.testing.assert_allclose(got[0], texel(2.125, -0.125), atol=1e-6)


def test_map_options_and_spaces_in_names(tmp_path):
    ref, opts = parse_map_statement("-s 2 2 1 -o 0.25 0 0 -bm 0.5 my tex.png")
    assert ref == "my tex.png"
    assert opts["-s"] == ["2", "2", "1"] and opts["-o"] == ["0.25", "0", "0"]
    mats, _ = parse_mtl("newmtl a\nKd 0.1 0.2 0.3\nmap_Kd -o 0.25 0.5 my tex.png\n"
                        "map_d alpha.png\nnewmtl b\nKd 0.7\n")
    assert mats["a"].map_kd == "my tex.png" and mats["a"].uv_offset == (0.25, 0.5)
    assert mats["a"].map_d == "alpha.png" and mats["b"].kd == (0.7, 0.7, 0.7)
    # a file name with a space in mtllib and map_Kd; the -o offset shifts the lookup
    (tmp_path / "m.obj").write_text(TWO_MATERIALS_OBJ.replace("two.mtl", "my mat.mtl"))
    (tmp_path / "my mat.mtl").write_text(TWO_MATERIALS_MTL.replace(
        "map_Kd images\\tex.png", "map_Kd -o 0.25 0 0 my tex.png\nmap_d my tex.png"))
    write_png(tmp_path / "my tex.png", TEX)
    s = load_shape(tmp_path / "m.obj")
    assert s.textured and s.warnings == []
    got = s.color_at_points(to_frame(s, [[0.125, 0.875, 0]]))
    np.testing.assert_allclose(got[0], texel(2.125 + 0.25, -0.125), atol=1e-6)


def test_polygons_are_fan_triangulated_preserving_area(tmp_path):
    k = np.arange(6)
    hexagon = np.stack([np.cos(k * np.pi / 3), np.sin(k * np.pi / 3), np.zeros(6)], 1)
    pent = np.stack([np.cos(k[:5] * 2 * np.pi / 5), np.sin(k[:5] * 2 * np.pi / 5),
                     np.full(5, 1.0)], 1)
    quad = np.array([[0, 0, 2], [1, 0, 2], [1, 2, 2], [0, 2, 2]], float)
    verts = np.concatenate([hexagon, pent, quad])
    lines = [f"v {x} {y} {z}" for x, y, z in verts]
    lines += ["f 1 2 3 4 5 6", "f 7 8 9 10 11", "f 12 13 14 15"]
    (tmp_path / "poly.obj").write_text("\n".join(lines))
    s = load_shape(tmp_path / "poly.obj", config=IngestConfig(half_extent=0.5))
    assert len(s.faces) == 4 + 3 + 2
    scale = s.transform[0, 0]
    area = s.mesh.area / scale**2
    shoelace = 3 * np.sqrt(3) / 2 + 5 / 2 * np.sin(2 * np.pi / 5) + 2.0
    assert area == pytest.approx(shoelace, rel=1e-9)


def test_face_record_variants_and_negative_indices(tmp_path):
    base = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nvt 0 0\nvt 1 0\nvt 0 1\nvn 0 0 1\n"
    absolute = base + "f 1 2 3\nf 1 2 4\nf 1 3 4\nf 2 3 4\n"
    mixed = base + ("f 1/1 2/2 3/3\nf 1//1 2//1 4//1\nf -4/-3/-1 -2/-1/-1 -1/-2/-1\n"
                    "f\t2/2/1   3/3/1 4/1/1  # trailing comment\n")
    (tmp_path / "a.obj").write_text(absolute)
    (tmp_path / "b.obj").write_text(mixed.replace("\n", "\r\n"))
    a, b = load_shape(tmp_path / "a.obj"), load_shape(tmp_path / "b.obj")
    np.testing.assert_array_equal(a.faces, b.faces)
    np.testing.assert_allclose(a.vertices, b.vertices)
    # UVs: present on the v/vt corners, NaN on the v//vn corners
    assert np.isfinite(b.corner_uvs[0]).all() and np.isnan(b.corner_uvs[1]).all()
    np.testing.assert_allclose(b.corner_uvs[2], [[0, 0], [0, 1], [1, 0]])  # vt -3, -1, -2


def test_parse_obj_counts_and_vertex_colours():
    o = parse_obj("v 0 0 0 255 0 0\nv 1 0 0 0 255 0\nv 0 1 0 0 0 255\nf 1 2 3\nf 1 2\nl 1 2\n")
    assert o.n_short == 1 and o.n_lines == 1 and len(o.faces) == 1
    np.testing.assert_allclose(o.vertex_colors, np.eye(3))  # 0..255 rescaled


def test_parse_obj_line_continuation_and_forms():
    o = parse_obj("v 0 0 0\nv 1 0 \\\n 0\nv\t0 1 0 # c\nvt 0.5\nf 1/1 2/1 \\\r\n 3/1\n")
    np.testing.assert_allclose(o.vertices, [[0, 0, 0], [1, 0, 0], [0, 1, 0]])
    np.testing.assert_array_equal(o.faces, [[0, 1, 2]])
    np.testing.assert_allclose(o.uvs, [[0.5, 0.0]])  # a missing v defaults to 0


def test_obj_vertex_colours_interpolate(tmp_path):
    (tmp_path / "c.obj").write_text("v 0 0 0 1 0 0\nv 1 0 0 0 1 0\nv 0 1 0 0 0 1\nf 1 2 3\n")
    s = load_shape(tmp_path / "c.obj")
    got = s.color_at(np.zeros(2, np.int64), np.array([[1 / 3] * 3, [0.5, 0.5, 0.0]]))
    np.testing.assert_allclose(got, [[1 / 3] * 3, [0.5, 0.5, 0]], atol=1e-6)
    assert sorted(map(tuple, s.vertex_colors.tolist())) == sorted(map(tuple, np.eye(3).tolist()))


# ---------------------------------------------------------------- other formats

def _coloured_box():
    m = trimesh.creation.box(extents=(2.0, 1.0, 0.5))
    m.apply_translation([3.0, -1.0, 0.25])
    rgb = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255], [255, 255, 0],
                    [0, 255, 255], [255, 0, 255], [40, 80, 120], [250, 250, 250]], np.uint8)
    m.visual.vertex_colors = np.concatenate([rgb, np.full((8, 1), 255, np.uint8)], axis=1)
    return m, rgb


@pytest.mark.parametrize("ext", ["ply", "glb"])
def test_vertex_colours_ply_glb(tmp_path, ext):
    m, rgb = _coloured_box()
    m.export(tmp_path / f"box.{ext}")
    s = load_shape(tmp_path / f"box.{ext}")
    assert len(s.faces) == 12 and s.mesh.is_watertight
    np.testing.assert_allclose(s.color_at_points(to_frame(s, m.vertices)), rgb / 255.0,
                               atol=1e-6)


def test_colored_airplane_ply_sample():
    path = SAMPLES / "colored_airplane.ply"
    s = load_shape(path)
    raw = trimesh.load(path, process=False)
    used = np.unique(raw.faces)
    got = s.color_at_points(to_frame(s, raw.vertices[used]))
    np.testing.assert_allclose(got, raw.visual.vertex_colors[used, :3] / 255.0, atol=1e-6)
    assert got.std(axis=0).max() > 0.1  # really coloured, not the grey fallback


def test_off_and_stl_soup_are_merged(tmp_path):
    box = trimesh.creation.box(extents=(1.0, 2.0, 4.0))
    (tmp_path / "b.off").write_text(trimesh.exchange.off.export_off(box))
    box.export(tmp_path / "b.stl")                       # binary
    (tmp_path / "a.stl").write_text(trimesh.exchange.stl.export_stl_ascii(box))
    for name in ("b.off", "b.stl", "a.stl"):
        s = load_shape(tmp_path / name)
        assert (len(s.vertices), len(s.faces)) == (8, 12), name
        assert s.mesh.is_watertight, name
        np.testing.assert_allclose(s.vertices.max(0) - s.vertices.min(0), [0.475, 0.95, 1.9])
        np.testing.assert_allclose(s.color_at_points(s.vertices), 0.5)
    assert load_shape(tmp_path / "b.stl").stats["merged_vertices"] == 36 - 8


def test_off_colours_polygons_and_comments(tmp_path):
    coff = """COFF  # header comment
# vertex count line after a comment
6 2 0
0 0 0 255 0 0 255
1 0 0 0 255 0 255
1.3 1 0 0 0 255 255
0.5 1.6 0 255 255 0 255
-0.3 1 0 0 255 255 255

0 0 -1 10 20 30 255
5 0 1 2 3 4
3 0 1 5
"""
    (tmp_path / "c.off").write_text(coff)
    s = load_shape(tmp_path / "c.off")
    assert len(s.faces) == 3 + 1
    pts = np.array([[0, 0, 0], [1.3, 1, 0], [0, 0, -1]], float)
    np.testing.assert_allclose(s.color_at_points(to_frame(s, pts)),
                               [[1, 0, 0], [0, 0, 1], np.array([10, 20, 30]) / 255], atol=1e-6)
    # per-face colours after the indices, counts on the header line
    (tmp_path / "f.off").write_text("OFF 4 2 0\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n"
                                    "3 0 1 2 255 0 0\n3 0 1 3 0 0 255\n")
    s = load_shape(tmp_path / "f.off")
    np.testing.assert_allclose(s.color_at_points(to_frame(s, [[0.2, 0.2, 0], [0.2, 0, 0.2]])),
                               [[1, 0, 0], [0, 0, 1]], atol=1e-6)


def _textured_quad(factor=(255, 255, 255, 255)):
    from trimesh.visual.material import PBRMaterial

    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    m = trimesh.Trimesh(v, [[0, 1, 2], [0, 2, 3]], process=False)
    m.visual = trimesh.visual.TextureVisuals(
        uv=v[:, :2].copy(),
        material=PBRMaterial(baseColorTexture=Image.fromarray(TEX), baseColorFactor=factor))
    return m


def test_glb_texture_round_trip(tmp_path):
    _textured_quad().export(tmp_path / "q.glb")
    s = load_shape(tmp_path / "q.glb")
    assert s.textured and s.source_files == [(tmp_path / "q.glb").absolute()]
    xs = (np.arange(4) + 0.5) / 4
    pts = np.array([[x, y, 0.0] for x in xs for y in xs])
    want = np.array([texel(x, y) for x, y in pts[:, :2]])
    np.testing.assert_allclose(s.color_at_points(to_frame(s, pts)), want, atol=1e-6)
    # glTF: base colour factor multiplies the texture
    _textured_quad((255, 0, 255, 255)).export(tmp_path / "half.glb")
    s2 = load_shape(tmp_path / "half.glb")
    np.testing.assert_allclose(s2.color_at_points(to_frame(s2, pts)), want * [1, 0, 1],
                               atol=1e-6)


def test_glb_texture_times_vertex_colours(tmp_path):
    m = _textured_quad()
    red_green = np.array([[255, 0, 0, 255]] * 2 + [[0, 255, 0, 255]] * 2, np.uint8)
    m.visual.vertex_attributes["color"] = red_green  # exported as COLOR_0 next to the texture
    m.export(tmp_path / "vc.glb")
    s = load_shape(tmp_path / "vc.glb")
    assert s.textured and s.corner_colors is not None
    pts = np.array([[0.125, 0.125, 0.0], [0.875, 0.875, 0.0]])
    got = s.color_at_points(to_frame(s, pts))
    # bilinear weights of a texel-centre point put the per-vertex colour at its barycentrics
    v = m.vertices
    for p, c in zip(pts, got):
        fid = 0 if p[0] >= p[1] else 1
        b = barycentric(v[m.faces[fid]][None], p[None])[0]
        want = texel(p[0], p[1]) * (b @ (red_green[m.faces[fid], :3] / 255.0))
        np.testing.assert_allclose(c, want, atol=1e-6)


def test_glb_scene_instances_and_mirror(tmp_path):
    box = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    scene = trimesh.Scene()
    scene.add_geometry(box, node_name="a", geom_name="box",
                       transform=trimesh.transformations.translation_matrix([3, 0, 0]))
    mirror = np.diag([-2.0, 1.0, 1.0, 1.0])
    scene.add_geometry(box, node_name="b", geom_name="box", transform=mirror)
    scene.export(tmp_path / "inst.glb")
    s = load_shape(tmp_path / "inst.glb")
    parts = s.mesh.split(only_watertight=False)
    assert len(parts) == 2 and all(p.is_watertight for p in parts)
    assert all(p.volume > 0 for p in parts)  # the mirrored instance still faces outwards
    lo = s.vertices.min(0) / s.transform[0, 0] - s.transform[:3, 3] / s.transform[0, 0]
    np.testing.assert_allclose(lo, [-1.0, -0.5, -0.5], atol=1e-9)


def test_gltf_with_external_buffers_records_every_file(tmp_path):
    files = _textured_quad().export(file_type="gltf")
    for name, data in files.items():
        (tmp_path / name).write_bytes(data)
    s = load_shape(tmp_path / "model.gltf")
    assert s.textured
    assert {p.name for p in s.source_files} == set(files)
    hashes = s.file_hashes()
    for p in s.source_files:
        assert hashes[str(p)] == hashlib.sha256(p.read_bytes()).hexdigest()


# ---------------------------------------------------------------- pymeshlab samples

def test_bunny10k_textured_sample():
    s = load_shape(SAMPLES / "bunny10k_textured.obj")
    assert s.textured and s.warnings == []
    assert {p.name for p in s.source_files} == {"bunny10k_textured.obj",
                                                "bunny10k_textured.mtl", "TextureDouble_A.png"}
    pts, fid, _, bary = s.sample_surface(3000, seed=1, return_bary=True)
    col = s.color_at(fid, bary)
    assert col.std(axis=0).min() > 0.1 and np.abs(col - 0.5).max() > 0.3
    # independent check: nearest-texel lookup with Pillow agrees with the bilinear lookup
    img = np.asarray(Image.open(SAMPLES / "TextureDouble_A.png").convert("RGB")) / 255.0
    uv = np.einsum("mk,mkc->mc", bary, s.corner_uvs[fid].astype(np.float64))
    uv -= np.floor(uv)
    h, w = img.shape[:2]
    near = img[np.minimum(((1 - uv[:, 1]) * h).astype(int), h - 1),
               np.minimum((uv[:, 0] * w).astype(int), w - 1)]
    assert np.median(np.abs(near - col)) < 0.02


def test_airplane_watertight_after_cleaning():
    s = load_shape(SAMPLES / "airplane.obj")
    assert s.mesh.is_watertight
    assert s.stats["unused_vertices"] == 7017 - 5400  # stray vertex records dropped


# ---------------------------------------------------------------- cleaning / normalisation

def test_normalisation_frame_and_transform(tmp_path):
    rng = np.random.default_rng(3)
    m = trimesh.creation.icosphere(2)
    v = m.vertices * [3.0, 1.0, 0.5] + [100.0, -7.0, 2.0] + rng.normal(0, 0.01, m.vertices.shape)
    rows = [f"v {a!r} {b!r} {c!r}" for a, b, c in v.tolist()]  # full precision
    rows += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in m.faces.tolist()]
    (tmp_path / "s.obj").write_text("\n".join(rows))
    s = load_shape(tmp_path / "s.obj")
    lo, hi = s.vertices.min(0), s.vertices.max(0)
    np.testing.assert_allclose((lo + hi) / 2, 0, atol=1e-12)
    assert (hi - lo).max() == pytest.approx(1.9, abs=1e-6)
    np.testing.assert_allclose(to_frame(s, v), s.vertices, atol=1e-12)  # same vertex order here
    t = normalise_transform(v, 0.5)
    w = v @ t[:3, :3].T + t[:3, 3]
    assert (w.max(0) - w.min(0)).max() == pytest.approx(1.0)


def test_inner_component_and_open_sheet_are_kept(tmp_path):
    outer = trimesh.creation.box(extents=(2, 2, 2))
    inner = trimesh.creation.box(extents=(0.5, 0.5, 0.5))
    sheet = trimesh.Trimesh([[3, 0, 0], [4, 0, 0], [4, 1, 0], [3, 1, 0]], [[0, 1, 2], [0, 2, 3]])
    trimesh.util.concatenate([outer, inner, sheet]).export(tmp_path / "nested.obj")
    s = load_shape(tmp_path / "nested.obj")
    assert len(s.faces) == 12 + 12 + 2
    parts = s.mesh.split(only_watertight=False)
    assert sorted(len(p.faces) for p in parts) == [2, 12, 12]
    # orientation untouched: the inner box still faces outwards (positive volume)
    assert sorted(p.volume for p in parts if p.is_watertight) == pytest.approx(
        sorted(np.array([2.0**3, 0.5**3]) * (1.9 / 5) ** 3))  # x spans [-1, 4]


def test_duplicates_and_degenerate_faces_removed(tmp_path):
    text = ("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 0 0\nv 1 1 0\nv 0 1 0\nv 0.5 0 0\nv 9 9 9\n"
            "f 1 2 3\nf 4 5 6\nf 3 2 1\nf 1 2 7\nf 1 1 2\n")
    (tmp_path / "d.obj").write_text(text)
    s = load_shape(tmp_path / "d.obj")
    assert (len(s.vertices), len(s.faces)) == (4, 2)  # shared edge merged, 9 9 9 unused
    assert s.stats == {"merged_vertices": 2, "degenerate_faces": 2, "duplicate_faces": 1,
                       "unused_vertices": 2}
    assert len(s.mesh.edges_unique) == 5  # the two triangles share their diagonal


def test_clean_mesh_keeps_uv_per_corner(tmp_path):
    # two triangles share a position but have different UVs there: merge must not lose them
    text = ("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 0 0\nv 1 1 0\nv 0 1 0\n"
            "vt 0 0\nvt 1 0\nvt 1 1\nvt 0.5 0.5\nvt 0.2 0.2\nvt 0.3 0.3\n"
            "f 1/1 2/2 3/3\nf 4/4 5/5 6/6\n")
    (tmp_path / "u.obj").write_text(text)
    s = load_shape(tmp_path / "u.obj")
    assert len(s.vertices) == 4
    np.testing.assert_allclose(s.corner_uvs[1], [[0.5, 0.5], [0.2, 0.2], [0.3, 0.3]])


def test_clean_mesh_face_index_and_order():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [2, 2, 2], [0, 0, 1]], float)
    f = np.array([[0, 1, 2], [0, 0, 1], [0, 1, 4], [2, 1, 0]])
    c = clean_mesh(v, f)
    np.testing.assert_array_equal(c.face_index, [0, 2])
    np.testing.assert_allclose(c.vertices, v[[0, 1, 2, 4]])


# ---------------------------------------------------------------- sampling, lookup, misc

def test_sample_surface_deterministic_and_area_weighted(tmp_path):
    (tmp_path / "t.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 5 0 0\nv 8 0 0\nv 5 2 0\n"
                                    "f 1 2 3\nf 4 5 6\n")
    s = load_shape(tmp_path / "t.obj")
    p1, f1, n1 = s.sample_surface(20000, seed=7)
    p2, f2, n2 = s.sample_surface(20000, seed=7)
    np.testing.assert_array_equal(p1, p2)
    assert not np.array_equal(p1, s.sample_surface(20000, seed=8)[0])
    assert np.mean(f1 == 1) == pytest.approx(6 / 7, abs=0.01)  # areas 0.5 and 3
    np.testing.assert_allclose(np.linalg.norm(n1, axis=1), 1.0)
    _, fid, _, dist = s.closest_points(p1[:500])
    assert dist.max() < 1e-12


def test_surface_index_is_exact_against_brute_force():
    rng = np.random.default_rng(5)
    m = trimesh.creation.icosphere(1)
    tiny = trimesh.Trimesh(rng.normal(size=(3, 3)) * 1e-4 + 0.3, [[0, 1, 2]])
    giant = trimesh.Trimesh([[-50, -50, 3], [50, -50, 3], [0, 50, 3]], [[0, 1, 2]])
    mesh = trimesh.util.concatenate([m, tiny, giant])
    pts = rng.uniform(-3, 3, (400, 3))
    tri = mesh.triangles
    brute = np.array([np.linalg.norm(trimesh.triangles.closest_point(
        tri, np.repeat(p[None], len(tri), 0)) - p, axis=1).min() for p in pts])
    cp, fid, dist = SurfaceIndex(mesh.vertices, mesh.faces).query(pts)
    np.testing.assert_allclose(dist, brute, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(cp - pts, axis=1), dist, atol=1e-12)
    np.testing.assert_allclose(barycentric(tri[fid], cp) @ np.ones(3), 1.0)


def test_sample_bilinear_wraps_and_hits_texel_centres():
    tex = TEX / 255.0
    centres = np.array([[(i + 0.5) / 4, 1 - (j + 0.5) / 4] for j in range(4) for i in range(4)])
    np.testing.assert_allclose(sample_bilinear(tex, centres), tex.reshape(-1, 3), atol=1e-6)
    np.testing.assert_allclose(sample_bilinear(tex, centres + [3, -2]), tex.reshape(-1, 3),
                               atol=1e-6)
    seam = sample_bilinear(tex, np.array([[0.0, 1 - 0.5 / 4]]))  # between columns 3 and 0
    np.testing.assert_allclose(seam[0], (tex[0, 0] + tex[0, 3]) / 2, atol=1e-6)


def test_shape_pickles(two_materials):
    s = load_shape(two_materials)
    s.color_at_points(np.zeros((1, 3)))  # builds the cached index
    s2 = pickle.loads(pickle.dumps(s))
    pts = s.sample_surface(50, seed=0)[0]
    np.testing.assert_array_equal(s.color_at_points(pts), s2.color_at_points(pts))


def test_info_summary(two_materials):
    info = load_shape(two_materials).info()
    assert info["faces"] == 5 and info["textures"] == 1 and info["materials"] == 3
