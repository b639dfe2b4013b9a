"""Toy ShapeNet-v2 tree: layout, file contents (parsed independently), geometry properties."""
from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image

from tetrapipe.pipeline.errors import REASONS
from tetrapipe.toydata import toy
from tetrapipe.toydata.toy import (
    BAD_CASES,
    BAD_SYNSET,
    MIN_THICKNESS,
    NORMALISED_EXTENT,
    SAMPLE_MESHES,
    SAMPLE_SYNSET,
    SPLIT_COLUMNS,
    SYNSETS,
    TILES,
    TOY_SHAPES,
    assign_splits,
    box_uv,
    make_split_csv,
    make_toy_tree,
    sample_mesh_dir,
    toy_parts,
)

H = 2.0 / 32  # lattice spacing at R=32 in [-1, 1]^3


@pytest.fixture(scope="module")
def tree(tmp_path_factory) -> tuple[Path, list[Path]]:
    root = tmp_path_factory.mktemp("toy")
    return root, make_toy_tree(root)


def parse_obj(path: Path) -> dict:
    """Minimal independent OBJ reader: v, vt, mtllib, g, usemtl, f (v or v/vt, 1-based)."""
    v, vt, faces, fuv, group, mat = [], [], [], [], [], []
    mtllib, g, m = [], None, None
    for line in path.read_text().splitlines():
        rec = line.split()
        if not rec or rec[0].startswith("#"):
            continue
        if rec[0] == "v":
            v.append([float(x) for x in rec[1:4]])
        elif rec[0] == "vt":
            vt.append([float(x) for x in rec[1:3]])
        elif rec[0] == "mtllib":
            mtllib.append(" ".join(rec[1:]))
        elif rec[0] == "g":
            g = " ".join(rec[1:])
        elif rec[0] == "usemtl":
            m = rec[1]
        elif rec[0] == "f":
            assert len(rec) == 4, f"non-triangle face: {line}"
            idx = [c.split("/") for c in rec[1:]]
            faces.append([int(c[0]) for c in idx])
            fuv.append([int(c[1]) if len(c) > 1 and c[1] else 0 for c in idx])
            group.append(g)
            mat.append(m)
    return {"v": np.array(v).reshape(-1, 3), "vt": np.array(vt).reshape(-1, 2),
            "f": np.array(faces, int).reshape(-1, 3) - 1, "ft": np.array(fuv, int) - 1,
            "group": np.array(group, object), "mat": np.array(mat, object), "mtllib": mtllib}


def parse_mtl(path: Path) -> dict[str, dict[str, str]]:
    out, cur = {}, None
    for line in path.read_text().splitlines():
        rec = line.split(maxsplit=1)
        if len(rec) < 2:
            continue
        if rec[0] == "newmtl":
            cur = out.setdefault(rec[1].strip(), {})
        elif cur is not None:
            cur[rec[0]] = rec[1].strip()
    return out


def normalised(obj: dict) -> np.ndarray:
    """Vertices in the project frame: bounding box centred, largest extent 1.9."""
    v = obj["v"]
    lo, hi = v.min(0), v.max(0)
    return (v - (lo + hi) / 2) * (NORMALISED_EXTENT / (hi - lo).max())


def group_mesh(obj: dict, verts: np.ndarray, name: str) -> trimesh.Trimesh:
    f = obj["f"][obj["group"] == name]
    used, inv = np.unique(f, return_inverse=True)
    return trimesh.Trimesh(verts[used], inv.reshape(-1, 3), process=False)


def load_scene(path: Path) -> trimesh.Scene:
    # trimesh refuses '../images/...' unless the resolver may leave the OBJ's folder.
    res = trimesh.resolvers.FilePathResolver(str(path), allow_anywhere=True)
    return trimesh.load(path, force="scene", resolver=res)


def toy_obj(root: Path, shape, index: int = 0) -> Path:
    return root / shape.synset / shape.model_id(index) / "models" / "model_normalized.obj"


def all_files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file()}


# ------------------------------------------------------------------------------- layout

def test_layout_is_shapenet_v2(tree):
    root, paths = tree
    expected = set()
    for s in TOY_SHAPES:
        base = f"{s.synset}/{s.model_id(0)}"
        expected |= {f"{base}/models/model_normalized.obj",
                     f"{base}/models/model_normalized.mtl", f"{base}/images/texture0.png"}
    for mid, (_, tex) in SAMPLE_MESHES.items():
        base = f"{SAMPLE_SYNSET}/{mid}"
        expected |= {f"{base}/models/model_normalized.obj", f"{base}/models/model_normalized.mtl"}
        if tex:
            expected.add(f"{base}/images/{tex}")
    assert set(all_files(root)) == expected
    meshes = {p for p in expected if p.endswith(".obj")}
    assert sorted(paths) == paths
    assert {str(p.relative_to(root)) for p in paths} == meshes
    assert [s.synset for s in TOY_SHAPES] == [SYNSETS[c] for c in
                                              ("airplane", "car", "chair", "motorbike")]


def test_per_category_and_without_samples(tmp_path):
    paths = make_toy_tree(tmp_path, samples=False, per_category=3)
    assert len(paths) == 3 * len(TOY_SHAPES)
    assert not (tmp_path / SAMPLE_SYNSET).exists()
    ids = {p.parents[1].name for p in paths}
    assert ids == {f"toy_{s.category}_{i}" for s in TOY_SHAPES for i in range(3)}
    # variants differ in their proportions, not only in name
    a0, a1 = (parse_obj(toy_obj(tmp_path, TOY_SHAPES[0], i))["v"] for i in (0, 1))
    assert a0.shape == a1.shape and not np.allclose(a0, a1)


# ------------------------------------------------------------------------------- contents

@pytest.mark.parametrize("shape", TOY_SHAPES, ids=lambda s: s.category)
def test_obj_mtl_records(tree, shape):
    root, _ = tree
    obj_path = toy_obj(root, shape)
    obj = parse_obj(obj_path)
    assert obj["mtllib"] == ["model_normalized.mtl"]
    mtl = parse_mtl(obj_path.with_suffix(".mtl"))
    assert set(mtl) == {m.name for m in shape.materials}
    # every face has a UV index in range, groups/materials are exactly the declared parts
    assert obj["ft"].min() >= 0 and obj["ft"].max() < len(obj["vt"])
    assert obj["f"].min() >= 0 and obj["f"].max() < len(obj["v"])
    assert set(obj["group"]) == set(shape.parts)
    for part, material in shape.parts.items():
        assert set(obj["mat"][obj["group"] == part]) == {material}
    for m in shape.materials:
        kd = [float(x) for x in mtl[m.name]["Kd"].split()]
        if m.tile is None:
            assert np.allclose(kd, m.kd, atol=1e-4) and "map_Kd" not in mtl[m.name]
        else:  # Kd 1 so that Kd x texture == texture under either convention
            assert kd == [1.0, 1.0, 1.0] and mtl[m.name]["map_Kd"] == "../images/texture0.png"
    # ShapeNet v2 frame: centred bounding box, unit diagonal
    lo, hi = obj["v"].min(0), obj["v"].max(0)
    assert np.allclose((lo + hi) / 2, 0, atol=2e-6)
    assert np.linalg.norm(hi - lo) == pytest.approx(1.0, abs=1e-5)
    assert len(obj["f"]) < 20_000


@pytest.mark.parametrize("shape", TOY_SHAPES, ids=lambda s: s.category)
def test_trimesh_loads_materials_uvs_and_texture_colours(tree, shape):
    root, _ = tree
    obj_path = toy_obj(root, shape)
    scene = load_scene(obj_path)
    mats = {m.name: m for m in shape.materials}
    assert set(scene.geometry) == set(mats)
    atlas = np.asarray(Image.open(obj_path.parents[1] / "images" / "texture0.png").convert("RGB"))
    for name, geom in scene.geometry.items():
        m = mats[name]
        uv = geom.visual.uv
        assert uv is not None and len(uv) == len(geom.vertices)
        image = geom.visual.material.image
        if m.tile is None:
            assert image is None
            continue
        assert image is not None and image.size == (atlas.shape[1], atlas.shape[0])
        tile = TILES[m.tile]
        lo = np.asarray(tile.uv_lo)
        assert (uv >= lo).all() and (uv <= lo + 0.5).all(), f"{name} leaves tile {m.tile}"
        # colour at each face's UV centroid (nearest texel): from the tile's pattern only
        c = uv[geom.faces].mean(1)
        col = np.clip((c[:, 0] * atlas.shape[1]).astype(int), 0, atlas.shape[1] - 1)
        row = np.clip(((1 - c[:, 1]) * atlas.shape[0]).astype(int), 0, atlas.shape[0] - 1)
        rgb = atlas[row, col].astype(float)
        ends = np.asarray(tile.colours, float)
        if tile.pattern == "gradient":
            d = ends[1] - ends[0]
            t = np.clip((rgb - ends[0]) @ d / (d @ d), 0, 1)
            assert np.abs(ends[0] + t[:, None] * d - rgb).max() <= 2.0
            assert np.ptp(t) > 0.2  # the part spans a visible part of the ramp
        else:
            dist = np.abs(rgb[:, None, :] - ends[None]).max(2)
            assert (dist.min(1) == 0).all()
            assert len(np.unique(dist.argmin(1))) >= 2  # the pattern shows on the part


def test_textures_exist_and_are_relative(tree):
    root, _ = tree
    for mtl_path in root.rglob("model_normalized.mtl"):
        for props in parse_mtl(mtl_path).values():
            if "map_Kd" not in props:
                continue
            ref = props["map_Kd"]
            assert ref.startswith("../images/") and "\\" not in ref
            target = (mtl_path.parent / ref).resolve()
            assert target.is_file() and target.parent == mtl_path.parents[1] / "images"
            with Image.open(target) as im:
                im.verify()
    png = Image.open(root / SYNSETS["car"] / "toy_car_0" / "images" / "texture0.png")
    assert png.format == "PNG" and png.mode == "RGB"
    assert png.size == (toy.ATLAS_SIZE, toy.ATLAS_SIZE)
    # every tile's colours are present and distinct from one another
    px = {tuple(c) for c in np.asarray(png).reshape(-1, 3)}
    for t in TILES.values():
        if t.pattern != "gradient":
            assert set(t.colours) <= px
    firsts = [t.colours[0] for t in TILES.values()]
    assert len(set(firsts)) == len(firsts)


def test_samples_copied_with_v2_references(tree):
    root, _ = tree
    src = sample_mesh_dir()
    for mid, (obj_name, tex) in SAMPLE_MESHES.items():
        obj = root / SAMPLE_SYNSET / mid / "models" / "model_normalized.obj"
        ours, theirs = obj.read_text().splitlines(), (src / obj_name).read_text().splitlines()
        geometry = ("v ", "vt ", "vn ", "f ")
        assert ([ln for ln in ours if ln.startswith(geometry)]
                == [ln for ln in theirs if ln.startswith(geometry)])
        assert [ln for ln in ours if ln.startswith("mtllib")] == ["mtllib model_normalized.mtl"]
        mtl = parse_mtl(obj.with_suffix(".mtl"))
        usemtl = {ln.split()[1] for ln in ours if ln.startswith("usemtl")}
        assert usemtl and usemtl <= set(mtl)
        if tex:
            (props,) = mtl.values()
            assert props["map_Kd"] == f"../images/{tex}"
            assert (obj.parents[1] / "images" / tex).read_bytes() == (src / tex).read_bytes()
    bunny = load_scene(root / SAMPLE_SYNSET / "bunny10k_textured" / "models"
                       / "model_normalized.obj")
    (geom,) = bunny.geometry.values()
    assert geom.visual.material.image is not None and not geom.is_watertight
    assert len(geom.faces) == 9999


# ------------------------------------------------------------------------------- determinism

def test_deterministic_and_idempotent(tmp_path, tree):
    root, _ = tree
    first = all_files(root)
    other = tmp_path / "again"
    make_toy_tree(other)
    assert all_files(other) == first
    mtimes = {p: p.stat().st_mtime_ns for p in other.rglob("*") if p.is_file()}
    make_toy_tree(other)  # a rerun rewrites nothing
    assert {p: p.stat().st_mtime_ns for p in other.rglob("*") if p.is_file()} == mtimes
    reseeded = tmp_path / "seed1"
    make_toy_tree(reseeded, seed=1, samples=False)
    changed = [k for k, v in all_files(reseeded).items() if k.endswith(".obj") and first[k] != v]
    assert len(changed) == len(TOY_SHAPES)


# ------------------------------------------------------------------------------- geometry

def test_toy_parts_normalised_frame():
    for s in TOY_SHAPES:
        parts = toy_parts(s.category, seed=3, index=1)
        assert [p.name for p in parts] == list(s.parts)
        v = np.concatenate([p.mesh.vertices for p in parts])
        assert np.ptp(v, axis=0).max() == pytest.approx(NORMALISED_EXTENT)
        assert np.allclose(v.max(0) + v.min(0), 0, atol=1e-12)
    with pytest.raises(KeyError):
        toy_parts("boat")


def _components(obj, verts, part):
    return group_mesh(obj, verts, part).split(only_watertight=False)


@pytest.mark.parametrize("seed", [0, 1, 7])
def test_parts_thick_closed_and_outward(tmp_path, seed):
    paths = make_toy_tree(tmp_path, samples=False, seed=seed, per_category=2)
    assert len(paths) == 2 * len(TOY_SHAPES)
    for s in TOY_SHAPES:
        for i in range(2):
            obj = parse_obj(toy_obj(tmp_path, s, i))
            verts = normalised(obj)
            for part in s.parts:
                if part in s.open_parts:
                    continue
                for comp in _components(obj, verts, part):
                    where = f"{s.model_id(i)}/{part} seed {seed}"
                    assert comp.is_watertight, where
                    assert comp.volume > 0, f"{where}: inward winding"
                    thick = comp.bounding_box_oriented.primitive.extents.min()
                    assert thick >= MIN_THICKNESS, f"{where}: {thick:.4f} thick"


def test_open_sheet_is_open(tree):
    root, _ = tree
    car = next(s for s in TOY_SHAPES if s.category == "car")
    obj = parse_obj(toy_obj(root, car))
    verts = normalised(obj)
    assert car.open_parts == ("windshield",)
    sheet = group_mesh(obj, verts, "windshield")
    assert not sheet.is_watertight
    edges = np.sort(sheet.edges, axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    assert (counts == 1).sum() > 0 and counts.max() <= 2
    assert sheet.area > 0.05  # a real sheet, not a sliver
    whole = trimesh.Trimesh(verts, obj["f"], process=False)
    assert not whole.is_watertight
    # single-sided: its normals face away from the cabin (towards the front, -Z)
    cabin = group_mesh(obj, verts, "cabin")
    to_sheet = sheet.triangles_center - cabin.centroid
    assert (np.einsum("ij,ij->i", sheet.face_normals, to_sheet) > 0).all()


@pytest.mark.parametrize("seed,index", [(0, 0), (1, 1), (7, 0)])
def test_inner_part_strictly_inside_and_hidden(tmp_path, seed, index):
    make_toy_tree(tmp_path, samples=False, seed=seed, per_category=index + 1)
    car = next(s for s in TOY_SHAPES if s.category == "car")
    obj = parse_obj(toy_obj(tmp_path, car, index))
    verts = normalised(obj)
    body = group_mesh(obj, verts, car.outer_part)
    assert body.is_watertight
    for part in car.inner_parts:
        inner = group_mesh(obj, verts, part)
        assert body.contains(inner.vertices).all()
        # clear of the body walls by more than a lattice step (signed distance > 0 inside)
        assert trimesh.proximity.signed_distance(body, inner.vertices).min() > H
        # from outside, the first surface hit on the way to any seat point is not a seat
        rng = np.random.default_rng(0)
        targets = trimesh.sample.sample_surface(inner, 200, seed=1)[0]
        dirs = rng.normal(size=(len(targets), 3))
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        origins = targets + 4.0 * dirs
        whole = trimesh.Trimesh(verts, obj["f"], process=False)
        hit = trimesh.ray.ray_triangle.RayMeshIntersector(whole)
        tri, ray = hit.intersects_id(origins, -dirs, multiple_hits=False)[:2]
        assert len(ray) == len(targets)
        assert not np.isin(tri, np.flatnonzero(obj["group"] == part)).any()


def test_box_uv_projection():
    box = trimesh.creation.box(extents=[2.0, 0.5, 1.0])
    uv, fuv = box_uv(box.vertices, box.faces, TILES["checker"])
    assert fuv.shape == box.faces.shape and fuv.max() == len(uv) - 1
    lo = np.asarray(TILES["checker"].uv_lo)
    assert (uv > lo).all() and (uv < lo + 0.5).all()
    # u follows the longest axis (X): on the +Y face, u grows with x, v with z
    top = np.flatnonzero(box.face_normals[:, 1] > 0.9)
    xs = box.vertices[box.faces[top]].reshape(-1, 3)
    us = uv[fuv[top]].reshape(-1, 2)
    assert np.corrcoef(xs[:, 0], us[:, 0])[0, 1] > 0.99
    assert np.corrcoef(xs[:, 2], us[:, 1])[0, 1] > 0.99
    # square cells stay square: du/dx == dv/dz
    assert np.ptp(us[:, 0]) / 2.0 == pytest.approx(np.ptp(us[:, 1]) / 1.0)


# ------------------------------------------------------------------------------- bad cases

def test_bad_cases_only_when_asked(tmp_path, tree):
    root, _ = tree
    assert not any((root / BAD_SYNSET / mid).exists() for mid in BAD_CASES)
    paths = make_toy_tree(tmp_path, bad=True)
    base = tmp_path / BAD_SYNSET
    assert set(BAD_CASES.values()) <= set(REASONS)
    missing = base / "toy_missing_0" / "models"
    assert missing.is_dir() and not any(missing.iterdir())
    garbage = base / "toy_garbage_0" / "models" / "model_normalized.obj"
    data = garbage.read_bytes()
    assert b"\x00" in data
    with pytest.raises(UnicodeDecodeError):
        data.decode("utf-8")
    noface = parse_obj(base / "toy_noface_0" / "models" / "model_normalized.obj")
    assert len(noface["v"]) == 8 and len(noface["f"]) == 0
    nan = parse_obj(base / "toy_nan_0" / "models" / "model_normalized.obj")
    assert len(nan["f"]) == 12 and np.isnan(nan["v"]).any()
    assert np.isfinite(np.delete(nan["v"], 3, axis=0)).all()
    rel = {str(p.relative_to(tmp_path)) for p in paths}
    assert {f"{BAD_SYNSET}/{m}/models/model_normalized.obj" for m in BAD_CASES
            if m != "toy_missing_0"} <= rel


# ------------------------------------------------------------------------------- split CSV

def _read_split(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        reader = csv.DictReader(fh)
        assert tuple(reader.fieldnames) == SPLIT_COLUMNS
        return list(reader)


def test_split_csv(tmp_path):
    root = tmp_path / "tree"
    make_toy_tree(root, bad=True, per_category=5)
    rows = _read_split(make_split_csv(root, tmp_path / "split.csv", seed=0))
    folders = {(p.parent.name, p.name) for p in root.glob("*/*") if p.is_dir()}
    assert {(r["synsetId"], r["modelId"]) for r in rows} == folders
    assert len(rows) == len(folders)
    assert [int(r["id"]) for r in rows] == list(range(1, len(rows) + 1))
    assert all(r["subSynsetId"] == r["synsetId"] for r in rows)
    assert {r["split"] for r in rows} == {"train", "val", "test"}
    for s in TOY_SHAPES:
        splits = [r["split"] for r in rows
                  if r["synsetId"] == s.synset and r["modelId"] not in BAD_CASES]
        assert len(splits) == 5 and {"train", "val", "test"} <= set(splits)
    assert all(r["split"] == "train" for r in rows if r["modelId"] in BAD_CASES)
    again = make_split_csv(root, tmp_path / "again.csv", seed=0)
    assert again.read_bytes() == (tmp_path / "split.csv").read_bytes()
    other = _read_split(make_split_csv(root, tmp_path / "other.csv", seed=5))
    assert [r["split"] for r in other] != [r["split"] for r in rows]


def test_split_csv_default_tree_has_train_per_category(tree, tmp_path):
    root, _ = tree
    rows = _read_split(make_split_csv(root, tmp_path / "s.csv"))
    for syn in {r["synsetId"] for r in rows}:
        assert "train" in {r["split"] for r in rows if r["synsetId"] == syn}


@pytest.mark.parametrize("n", range(0, 12))
def test_assign_splits_counts(n):
    labels = assign_splits(n, np.random.default_rng(n))
    assert len(labels) == n and set(labels) <= {"train", "val", "test"}
    if n:
        assert "train" in labels
    if n >= 3:
        assert {"val", "test"} <= set(labels)
