"""Procedural toy categories (`tetrapipe.toydata.toy.category_member` / `make_category`): determinism,
real variation, valid members, the split CSV, the `tetrapipe toy --category` CLI, and the
classic toy tree left byte-identical."""
from __future__ import annotations

import csv
import hashlib
import itertools
import re
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree
from typer.testing import CliRunner

from tetrapipe.pipeline.ingest import load_shape
from tetrapipe.pipeline.shapenet import discover
from tetrapipe.toydata import toy
from tetrapipe.toydata.toy import (
    CATEGORY_SPLIT,
    COLOUR_RANGES,
    MIN_THICKNESS,
    NORMALISED_EXTENT,
    SPLIT_COLUMNS,
    SYNSETS,
    TILES,
    WOOD_HSV,
    category_member,
    category_splits,
    make_category,
    make_split_csv,
    make_toy_tree,
    texture_atlas,
)

H = 2.0 / 32  # lattice spacing at R=32 in [-1, 1]^3
BUILDER_DOCS = {"chair": toy._chair_member.__doc__, "airplane": toy._airplane_member.__doc__,
                "car": toy._car_member.__doc__, "motorbike": toy._motorbike_member.__doc__}
DERIVED = {"back_height", "scale"}


def all_files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file()}


def documented_ranges(doc: str) -> dict[str, tuple[float, float]]:
    """`name [lo, hi]` (optionally `name (note) [lo, hi]`) entries of a builder docstring."""
    text = " ".join(doc.split())
    pat = r"(\w+) (?:\([^)]*\) )?\[(-?[\d.]+), (-?[\d.]+)\]"
    return {m[0]: (float(m[1]), float(m[2])) for m in re.findall(pat, text)}


# ------------------------------------------------------------------------------ determinism

def test_deterministic_idempotent_and_seeded(tmp_path):
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    pa = make_category(a, "chair", 6, seed=0)
    make_category(b, "chair", 6, seed=0)
    assert all_files(a) == all_files(b)
    assert [str(p.relative_to(a)) for p in pa] == [
        f"{SYNSETS['chair']}/toy_chair_{i}/models/model_normalized.obj" for i in range(6)]
    mtimes = {p: p.stat().st_mtime_ns for p in a.rglob("*") if p.is_file()}
    make_category(a, "chair", 6, seed=0)  # a rerun rewrites nothing
    assert {p: p.stat().st_mtime_ns for p in a.rglob("*") if p.is_file()} == mtimes
    make_category(c, "chair", 6, seed=1)
    fa, fc = all_files(a), all_files(c)
    assert set(fa) == set(fc)
    for kind in (".obj", ".png"):
        differ = [k for k in fa if k.endswith(kind) and fa[k] != fc[k]]
        assert len(differ) == 6, kind
    # members of one tree differ from each other too (textures included)
    pngs = [v for k, v in fa.items() if k.endswith(".png")]
    assert len(set(pngs)) == len(pngs)
    assert category_member("car", seed=4, index=2).params == \
        category_member("car", seed=4, index=2).params


# ------------------------------------------------------------------------------ variation

def _mean_colour(m) -> np.ndarray:
    """Area-weighted mean surface colour (0..1): a textured part's tile mean, else its Kd."""
    atlas = texture_atlas(tiles=m.tiles).astype(float) / 255
    half = atlas.shape[0] // 2
    mats = {x.name: x for x in m.shape.materials}
    total, acc = 0.0, np.zeros(3)
    for p in m.parts:
        mat = mats[p.material]
        if mat.tile is None:
            col = np.asarray(mat.kd)
        else:
            u0, v0 = TILES[mat.tile].uv_lo
            r0, c0 = int(round((0.5 - v0) * atlas.shape[0])), int(round(u0 * atlas.shape[1]))
            col = atlas[r0:r0 + half, c0:c0 + half].reshape(-1, 3).mean(0)
        acc += p.mesh.area * col
        total += p.mesh.area
    return acc / total


def _points(m, n=1500) -> np.ndarray:
    mesh = trimesh.util.concatenate([p.mesh for p in m.parts])
    return trimesh.sample.sample_surface(mesh, n, seed=0)[0]


def _chamfer(a: np.ndarray, b: np.ndarray) -> float:
    return float(cKDTree(b).query(a)[0].mean() + cKDTree(a).query(b)[0].mean()) / 2


@pytest.fixture(scope="module")
def chairs():
    return [category_member("chair", seed=0, index=i) for i in range(32)]


def test_chair_variation(chairs):
    ext = np.array([np.ptp(np.concatenate([p.mesh.vertices for p in m.parts]), axis=0)
                    for m in chairs])                               # (32, 3) x, y, z extents
    ratios = ext / ext.max(1, keepdims=True)
    assert np.allclose(ext.max(1), NORMALISED_EXTENT)
    assert ratios[:, 0].std() > 0.06 and ratios[:, 2].std() > 0.06   # width, depth / height
    assert np.ptp(ratios[:, 0]) > 0.25 and np.ptp(ratios[:, 2]) > 0.25
    par = [m.params for m in chairs]
    for name in ("seat_height", "seat_thickness", "back_tilt_deg", "leg_thickness",
                 "back_thickness", "seat_width", "seat_depth"):
        lo, hi = documented_ranges(BUILDER_DOCS["chair"])[name]
        vals = np.array([p[name] for p in par])
        assert vals.std() > 0.15 * (hi - lo), name                  # spread over its range
    # discrete structure: leg styles, back styles, slats, arms, stretchers, part counts
    assert {p["leg_style"] for p in par} == {"3", "4", "5", "pedestal"}
    assert {p["back_style"] for p in par} == {"solid", "vertical_slats", "horizontal_slats"}
    assert len({p["back_slats"] for p in par}) >= 3
    assert {p["armrests"] for p in par} == {True, False}
    assert {p["stretchers"] for p in par} >= {0, 2, 4}
    assert len({m.components for m in chairs}) >= 6
    assert len({tuple(m.shape.parts) for m in chairs}) >= 3         # optional part groups
    # colours: the mean surface colour moves per member, in every channel
    cols = np.array([_mean_colour(m) for m in chairs])
    assert (cols.std(0) > 0.05).all(), cols.std(0)
    wood = np.array([next(x.kd for x in m.shape.materials if x.name == "wood") for m in chairs])
    assert (wood.std(0) > 0.04).all() and len({tuple(w) for w in wood}) == 32
    # geometry: no two of 12 members are near copies (pairwise chamfer, normalised frame)
    pts = [_points(m) for m in chairs[:12]]
    d = [_chamfer(a, b) for a, b in itertools.combinations(pts, 2)]
    assert min(d) > 0.03 and np.median(d) > 0.06, (min(d), np.median(d))


@pytest.mark.parametrize("category", ["airplane", "car", "motorbike"])
def test_other_categories_vary(category):
    ms = [category_member(category, seed=0, index=i) for i in range(12)]
    ranges = documented_ranges(BUILDER_DOCS[category])
    floats = [k for k in ranges if isinstance(ms[0].params[k], float)]
    assert len(floats) >= 10
    for k in floats:
        vals = np.array([m.params[k] for m in ms])
        assert vals.std() > 0.12 * (ranges[k][1] - ranges[k][0]), k
    ext = np.array([np.ptp(np.concatenate([p.mesh.vertices for p in m.parts]), axis=0)
                    for m in ms])
    assert (ext.std(0) > 0.02).sum() >= 2
    assert len({m.components for m in ms}) >= 2                     # part counts vary
    cols = np.array([_mean_colour(m) for m in ms])
    assert (cols.std(0) > 0.03).all(), cols.std(0)
    pts = [_points(m, 1000) for m in ms[:6]]
    assert min(_chamfer(a, b) for a, b in itertools.combinations(pts, 2)) > 0.015


@pytest.mark.parametrize("category", ["chair", "airplane", "car", "motorbike"])
def test_params_within_documented_ranges(category):
    ranges = documented_ranges(BUILDER_DOCS[category])
    names = set(TILES) | {x.name for x in toy._BY_CATEGORY[category].materials}
    for i in range(40):
        par = category_member(category, seed=3, index=i).params
        for k, v in par.items():
            if not isinstance(v, float) or k in DERIVED:
                continue
            if k in ranges:
                lo, hi = ranges[k]
            elif k.startswith("wood_"):
                lo, hi = WOOD_HSV[k[5:]]
                assert category == "chair"
            else:
                key = next(c for c in COLOUR_RANGES if k.endswith("_" + c))  # else undocumented
                assert k[:-len(key) - 1] in names, k
                lo, hi = COLOUR_RANGES[key]
            assert lo <= v <= hi, (category, i, k, v)


# ------------------------------------------------------------------------------ validity

def _inside(comp: trimesh.Trimesh, pts: np.ndarray, eps: float = 1e-4) -> np.ndarray:
    if comp.is_convex:  # half-spaces: exact and fast
        n, o = comp.face_normals, comp.triangles[:, 0]
        return ((pts @ n.T) - np.einsum("ij,ij->i", n, o)[None] < -eps).all(1)
    return comp.contains(pts)


def _overlap_groups(comps: list[trimesh.Trimesh]) -> int:
    """Connected groups of solids, two solids joined when they share volume (a surface point
    of one lies strictly inside the other)."""
    n = len(comps)
    pts = [trimesh.sample.sample_surface(c, 600, seed=0)[0] for c in comps]
    lo = np.array([c.bounds[0] for c in comps])
    hi = np.array([c.bounds[1] for c in comps])
    label = list(range(n))

    def find(i):
        while label[i] != i:
            i = label[i]
        return i
    for i, j in itertools.combinations(range(n), 2):
        if (lo[i] > hi[j]).any() or (lo[j] > hi[i]).any() or find(i) == find(j):
            continue
        if _inside(comps[j], pts[i]).any() or _inside(comps[i], pts[j]).any():
            label[find(i)] = find(j)
    return len({find(i) for i in range(n)})


@pytest.mark.parametrize("category,count", [("chair", 10), ("airplane", 3), ("car", 3),
                                            ("motorbike", 2)])
def test_members_valid(tmp_path, category, count):
    paths = make_category(tmp_path, category, count, seed=5)
    for i, path in enumerate(paths):
        m = category_member(category, seed=5, index=i)
        where = f"{m.model_id}"
        shape = load_shape(path)                                    # the pipeline's reader
        assert len(shape.faces) > 0 and np.isfinite(shape.vertices).all()
        assert np.abs(shape.vertices).max() <= 1.0, where
        v = np.concatenate([p.mesh.vertices for p in m.parts])
        assert np.abs(v).max() <= NORMALISED_EXTENT / 2 + 1e-9, where
        assert np.ptp(v, axis=0).max() == pytest.approx(NORMALISED_EXTENT)
        solids = []
        for p in m.parts:
            comps = p.mesh.split(only_watertight=False)
            if p.name in m.shape.open_parts:
                assert all(not c.is_watertight for c in comps), where
                continue
            for c in comps:
                assert c.is_watertight and c.volume > 0, f"{where}/{p.name}"
                thick = c.bounding_box_oriented.primitive.extents.min()
                assert thick >= MIN_THICKNESS, f"{where}/{p.name}: {thick:.4f} thick"
            solids += comps
        assert _overlap_groups(solids) == 1, f"{where}: a floating part"
        # the written OBJ holds the same geometry (up to the v2 unit-diagonal scale)
        assert len(shape.faces) == sum(len(p.mesh.faces) for p in m.parts)
        if category == "car":  # enclosed seats stay clear of the body walls
            body = next(p.mesh for p in m.parts if p.name == "body")
            seats = next(p.mesh for p in m.parts if p.name == "seats")
            assert trimesh.proximity.signed_distance(body, seats.vertices).min() > H


def test_member_materials_and_texture(tmp_path):
    (path,) = make_category(tmp_path, "chair", 1, seed=2)
    m = category_member("chair", seed=2, index=0)
    text = path.read_text()
    assert set(re.findall(r"(?m)^g (\w+)$", text)) == set(m.shape.parts)
    mtl = path.with_suffix(".mtl").read_text()
    assert set(re.findall(r"(?m)^newmtl (\w+)$", mtl)) == {x.name for x in m.shape.materials}
    png = path.parents[1] / "images" / "texture0.png"
    from PIL import Image
    img = np.asarray(Image.open(png).convert("RGB"))
    assert img.shape == (toy.ATLAS_SIZE, toy.ATLAS_SIZE, 3)
    assert np.array_equal(img, texture_atlas(tiles=m.tiles))
    assert not np.array_equal(img, texture_atlas())                 # recoloured, not TILES


@pytest.mark.parametrize("category", ["car", "chair"])
def test_plain_members_are_the_textured_ones_in_solid_colours(tmp_path, category):
    for i in range(3):
        tex = category_member(category, seed=4, index=i)
        plain = category_member(category, seed=4, index=i, textured=False)
        assert plain.params == tex.params                           # the same draws
        for p, q in zip(tex.parts, plain.parts):
            assert np.array_equal(p.mesh.vertices, q.mesh.vertices)
        assert all(m.tile is None for m in plain.shape.materials)
        for mt, mp in zip(tex.shape.materials, plain.shape.materials):
            want = (tuple(c / 255 for c in tex.tiles[mt.tile].colours[0]) if mt.tile else mt.kd)
            assert mp.kd == pytest.approx(want)
    # read back by the pipeline: the surface colour is constant on each part
    (path,) = make_category(tmp_path, category, 1, seed=4, textured=False)
    shape = load_shape(path)
    rng = np.random.default_rng(0)
    f = rng.integers(0, len(shape.faces), 4000)
    bary = rng.dirichlet(np.ones(3), len(f))
    col = shape.color_at(f, bary)
    for mat in np.unique(shape.face_materials[f]):
        c = col[shape.face_materials[f] == mat]
        assert np.ptp(c, axis=0).max() < 1e-3
    textured = load_shape(make_category(tmp_path / "t", category, 1, seed=4)[0])
    tc = textured.color_at(f, bary)
    assert max(np.ptp(tc[textured.face_materials[f] == m], axis=0).max()
               for m in np.unique(textured.face_materials[f])) > 0.2    # the patterns


def test_cli_plain(tmp_path):
    from tetrapipe.flows.cli import app
    res = CliRunner().invoke(app, ["toy", str(tmp_path / "p"), "--category", "car", "--count",
                                   "2", "--plain"])
    assert res.exit_code == 0, res.output
    make_category(tmp_path / "ref", "car", 2, textured=False)
    assert all_files(tmp_path / "p") == all_files(tmp_path / "ref")


# ------------------------------------------------------------------------------ split CSV

def test_split_fractions_for_400():
    s = list(category_splits("chair", 400, seed=0).values())
    assert (s.count("train"), s.count("val"), s.count("test")) == (280, 40, 80)
    assert CATEGORY_SPLIT == (0.7, 0.1, 0.2)
    for seed in (1, 2):
        t = list(category_splits("chair", 400, seed=seed).values())
        assert t.count("train") >= 256 and t.count("test") >= 64
        assert t != s


def test_split_csv_and_discover(tmp_path):
    paths = make_category(tmp_path, "chair", 30, seed=7)
    with open(tmp_path / "split.csv", newline="") as fh:
        reader = csv.DictReader(fh)
        assert tuple(reader.fieldnames) == SPLIT_COLUMNS
        rows = list(reader)
    assert [int(r["id"]) for r in rows] == list(range(1, 31))
    assert {r["modelId"] for r in rows} == {p.parents[1].name for p in paths}
    assert all(r["synsetId"] == r["subSynsetId"] == SYNSETS["chair"] for r in rows)
    assert {r["modelId"]: r["split"] for r in rows} == category_splits("chair", 30, seed=7)
    # the same split as make_split_csv gives for this tree alone
    make_split_csv(tmp_path, tmp_path / "again.csv", seed=7)
    assert (tmp_path / "again.csv").read_bytes() == (tmp_path / "split.csv").read_bytes()
    for split in ("train", "val", "test"):
        want = {r["modelId"] for r in rows if r["split"] == split}
        got = discover(tmp_path, split_csv=tmp_path / "split.csv", split=split)
        assert {r.model_id for r in got} == want and len(got) == len(want)
        assert all(r.split == split and r.problem is None and r.path.is_file() for r in got)
    counts = [sum(r["split"] == s for r in rows) for s in ("train", "val", "test")]
    assert counts == [21, 3, 6]


@pytest.mark.slow
def test_split_csv_400_members(tmp_path):
    make_category(tmp_path, "chair", 400, seed=0)
    test = discover(tmp_path, split_csv=tmp_path / "split.csv", split="test")
    train = discover(tmp_path, split_csv=tmp_path / "split.csv", split="train")
    assert len(test) == 80 and len(train) == 280
    want = {k for k, v in category_splits("chair", 400, seed=0).items() if v == "test"}
    assert {r.model_id for r in test} == want


def test_make_category_rejects():
    with pytest.raises(KeyError):
        category_member("boat")
    with pytest.raises(KeyError):
        make_category("/nonexistent-never-written", "boat", 3)
    with pytest.raises(ValueError):
        make_category("/nonexistent-never-written", "chair", 0)


# ------------------------------------------------------------------------------ CLI

def test_cli_category(tmp_path):
    from tetrapipe.flows.cli import app
    runner = CliRunner()
    out = tmp_path / "cat"
    res = runner.invoke(app, ["toy", str(out), "--category", "chair", "--count", "4",
                              "--seed", "3"])
    assert res.exit_code == 0, res.output
    lines = res.stdout.split()
    assert lines[-1] == str(out / "split.csv") and (out / "split.csv").is_file()
    ref = make_category(tmp_path / "ref", "chair", 4, seed=3)
    assert [Path(x).relative_to(out) for x in lines[:-1]] == [
        p.relative_to(tmp_path / "ref") for p in ref]
    assert all_files(out) == all_files(tmp_path / "ref")
    assert "wrote 4 chair members" in res.output


@pytest.mark.parametrize("args,msg", [
    (["--category", "boat", "--count", "3"], "unknown category 'boat'"),
    (["--category", "chair", "--count", "0"], "--count must be an integer >= 1"),
    (["--category", "chair"], "--count must be an integer >= 1"),
    (["--count", "3"], "--count needs --category"),
])
def test_cli_category_errors(tmp_path, args, msg):
    from tetrapipe.flows.cli import app
    res = CliRunner().invoke(app, ["toy", str(tmp_path / "x"), *args])
    assert res.exit_code == 2
    assert msg in res.output
    assert not (tmp_path / "x").exists()


def test_cli_without_category_is_the_toy_tree(tmp_path):
    from tetrapipe.flows.cli import app
    res = CliRunner().invoke(app, ["toy", str(tmp_path / "cli"), "--no-samples", "--seed", "2"])
    assert res.exit_code == 0, res.output
    ref = make_toy_tree(tmp_path / "ref", samples=False, seed=2)
    assert [Path(x).relative_to(tmp_path / "cli") for x in res.stdout.split()] == \
        [p.relative_to(tmp_path / "ref") for p in ref]
    assert all_files(tmp_path / "cli") == all_files(tmp_path / "ref")
    assert not (tmp_path / "cli" / "split.csv").exists()


# ------------------------------------------------------------------------------ classic tree

#: sha256 over (relative path, sha256 of contents) of every toy_* file and split.csv, recorded
#: from the code before the category generator was added (commit 12cb03b).
CLASSIC_DIGESTS = {
    "default": "8a271e50b1547d9240d97786f108d94d01b48603c8d4476b5c8e0ad54255d6b8",
    "seed3_bad_x3": "055ef22ff9e93d7772037b1a150d565da26f57db547d319324b42248bae003f3",
}


def _tree_digest(root: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file() and (p.name == "split.csv"
                            or any(q.name.startswith("toy_") for q in p.parents)):
            h.update(str(p.relative_to(root)).encode() + b"\0"
                     + hashlib.sha256(p.read_bytes()).digest())
    return h.hexdigest()


@pytest.mark.parametrize("name,kw", [
    ("default", dict(samples=False)),
    ("seed3_bad_x3", dict(samples=False, bad=True, seed=3, per_category=3)),
])
def test_classic_toy_tree_unchanged(tmp_path, name, kw):
    make_toy_tree(tmp_path, **kw)
    make_split_csv(tmp_path, tmp_path / "split.csv", seed=kw.get("seed", 0))
    assert _tree_digest(tmp_path) == CLASSIC_DIGESTS[name]
    assert np.array_equal(texture_atlas(), texture_atlas(tiles=TILES))
