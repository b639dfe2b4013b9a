"""Bundled toy data: a small ShapeNet-v2-layout tree of procedural, textured shapes.

`make_toy_tree(root)` writes, for each of the four TetraDiffusion categories, procedural shapes
built from trimesh primitives (overlapping parts, like ShapeNet's soups), plus optional copies
of pymeshlab's sample meshes and optional broken models:

    <root>/<synset>/<model_id>/models/model_normalized.obj   (v, vt, g, usemtl, f v/vt)
    <root>/<synset>/<model_id>/models/model_normalized.mtl   (map_Kd ../images/texture0.png)
    <root>/<synset>/<model_id>/images/texture0.png           (a 2x2 atlas of coloured patterns)

Conventions follow ShapeNetCore v2: +Y up, front towards -Z, the Y-Z plane is the bilateral
symmetry plane, and each OBJ is centred on its bounding box and scaled to a unit bounding-box
diagonal. Parts are designed in the project's normalised frame (bounding box centred, largest
extent 1.9, i.e. inside [-0.95, 0.95]^3), where every solid part is at least `MIN_THICKNESS`
thick so that a R=32 grid (spacing h = 2/32) can represent it; `toy_parts` returns them in that
frame. The car carries the two hard cases: seats enclosed in its closed body (seen only in a
second depth layer) and an open, single-sided windshield sheet.
"""
from __future__ import annotations

import csv
import io
import re
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pymeshlab
import trimesh
from PIL import Image

from tetrapipe.pipeline.atomic import write_bytes, write_text

__all__ = [
    "ATLAS_SIZE", "BAD_CASES", "BAD_SYNSET", "CATEGORIES", "CATEGORY_SPLIT", "COLOUR_RANGES",
    "MIN_THICKNESS", "NORMALISED_EXTENT", "SAMPLE_MESHES", "SAMPLE_SYNSET", "SPLIT_COLUMNS",
    "SYNSETS", "TILES", "TOY_SHAPES", "WOOD_HSV", "CategoryMember", "Material", "Tile",
    "ToyPart", "ToyShape", "assign_splits", "box_uv", "category_member", "category_splits",
    "format_mtl", "format_obj", "make_category", "make_split_csv", "make_toy_tree",
    "sample_mesh_dir", "texture_atlas", "toy_parts",
]

#: WordNet synset ids of the paper's four categories.
SYNSETS = {"airplane": "02691156", "car": "02958343", "chair": "03001627",
           "motorbike": "03790512"}

#: Largest bounding-box extent in the project's normalised frame ([-0.95, 0.95]^3).
NORMALISED_EXTENT = 1.9
#: Smallest thickness of every solid part in the normalised frame: 1.5 h at R=32 (h = 0.0625).
#: Parts are designed with >= 0.12 so that the seed jitter of lengths keeps them above it.
MIN_THICKNESS = 1.5 * 2.0 / 32

ATLAS_SIZE = 128  # texture0.png is ATLAS_SIZE x ATLAS_SIZE RGB
_UV_MARGIN = 2.0 / ATLAS_SIZE  # keep UVs two texels inside their tile: no bilinear bleeding


@dataclass(frozen=True)
class Tile:
    """One quadrant of the texture atlas.

    `uv_lo` is the tile's lower-left corner in OBJ texture space (v = 0 at the image bottom);
    the tile spans 0.5 in u and v. `colours` are the pattern's exact RGB colours; for a
    gradient, the two end colours (along u) of a linear ramp.
    """
    pattern: str                     # "stripes" | "checker" | "bands" | "gradient"
    uv_lo: tuple[float, float]
    colours: tuple[tuple[int, int, int], ...]
    periods: int                     # stripes/checker cells or bands across the tile


#: The atlas quadrants. Stripes vary along u, bands along v; 8 cells across a tile keep each
#: cell >= ~3 h on a part spanning the whole tile, so colour fitting can resolve it.
TILES = {
    "stripes": Tile("stripes", (0.0, 0.5), ((200, 30, 40), (245, 245, 235)), 8),
    "checker": Tile("checker", (0.5, 0.5), ((30, 80, 200), (250, 200, 30)), 8),
    "bands": Tile("bands", (0.0, 0.0), ((240, 120, 20), (20, 170, 190), (40, 40, 40)), 3),
    "gradient": Tile("gradient", (0.5, 0.0), ((20, 170, 80), (150, 40, 190)), 1),
}


@dataclass(frozen=True)
class Material:
    """An MTL material: diffuse colour `kd` (0..1), textured from `tile` when it is set."""
    name: str
    kd: tuple[float, float, float]
    tile: str | None = None


@dataclass(frozen=True)
class ToyShape:
    """What one procedural category generates.

    `parts` maps part (OBJ group) name -> material name. `open_parts` are deliberately open
    single-sided sheets (exempt from the thickness rule); `inner_parts` lie strictly inside
    the closed part `outer_part`.
    """
    category: str
    synset: str
    parts: dict[str, str]
    materials: tuple[Material, ...]
    open_parts: tuple[str, ...] = ()
    inner_parts: tuple[str, ...] = ()
    outer_part: str | None = None
    description: str = ""

    def model_id(self, index: int = 0) -> str:
        return f"toy_{self.category}_{index}"


@dataclass
class ToyPart:
    """One part in the normalised frame: `mesh` (trimesh, outward winding), its material."""
    name: str
    material: str
    mesh: trimesh.Trimesh


TOY_SHAPES: tuple[ToyShape, ...] = (
    ToyShape(
        "airplane", SYNSETS["airplane"],
        parts={"fuselage": "fuselage", "wings": "wing", "engines": "engine",
               "stabilisers": "tail", "fin": "tail"},
        materials=(Material("fuselage", (1.0, 1.0, 1.0), "stripes"),
                   Material("wing", (0.55, 0.62, 0.75)),
                   Material("engine", (0.2, 0.2, 0.22)),
                   Material("tail", (1.0, 1.0, 1.0), "bands")),
        description="capsule fuselage (red/white stripes), swept tapered low wings, two "
                    "under-wing engines, swept stabilisers and fin (orange/teal/dark bands)",
    ),
    ToyShape(
        "car", SYNSETS["car"],
        parts={"body": "body", "cabin": "cabin", "windshield": "glass", "wheels": "tyre",
               "seats": "seat"},
        materials=(Material("body", (1.0, 1.0, 1.0), "checker"),
                   Material("cabin", (0.85, 0.85, 0.8)),
                   Material("glass", (0.45, 0.75, 0.95)),
                   Material("tyre", (0.08, 0.08, 0.08)),
                   Material("seat", (0.9, 0.4, 0.1))),
        open_parts=("windshield",), inner_parts=("seats",), outer_part="body",
        description="closed box body (blue/yellow checker) with a frustum cabin, an open "
                    "single-sided curved windshield sheet, four cylinder wheels, and two front "
                    "seats plus a rear bench enclosed in the body (second depth layer only)",
    ),
    ToyShape(
        "chair", SYNSETS["chair"],
        parts={"seat": "cushion", "back": "backrest", "legs": "wood", "stretchers": "wood"},
        materials=(Material("cushion", (1.0, 1.0, 1.0), "checker"),
                   Material("backrest", (1.0, 1.0, 1.0), "stripes"),
                   Material("wood", (0.45, 0.28, 0.12))),
        description="slab seat (checker), backward-tilted back (vertical stripes), four box "
                    "legs and two side stretchers",
    ),
    ToyShape(
        "motorbike", SYNSETS["motorbike"],
        parts={"tyres": "rubber", "rims": "chrome", "frame": "frame", "fork": "chrome",
               "handlebar": "chrome", "tank": "tank", "engine": "engine", "saddle": "rubber",
               "exhaust": "chrome", "headlight": "lamp"},
        materials=(Material("rubber", (0.06, 0.06, 0.06)),
                   Material("chrome", (0.75, 0.75, 0.78)),
                   Material("frame", (0.8, 0.1, 0.1)),
                   Material("tank", (1.0, 1.0, 1.0), "gradient"),
                   Material("engine", (0.3, 0.3, 0.32)),
                   Material("lamp", (1.0, 0.95, 0.6))),
        description="torus tyres on cylinder rims, capsule frame, fork and handlebar, "
                    "ellipsoid tank (green-purple gradient), box engine and saddle, exhaust, "
                    "headlight",
    ),
)
_BY_CATEGORY = {s.category: s for s in TOY_SHAPES}

#: pymeshlab's shipped sample meshes copied with samples=True: model id -> (obj, texture).
SAMPLE_MESHES = {
    "bunny10k_textured": ("bunny10k_textured.obj", "TextureDouble_A.png"),  # textured, open
    "airplane": ("airplane.obj", None),                                     # watertight
    "cow": ("cow.obj", None),
}
SAMPLE_SYNSET = "pymeshlab"

#: Broken models written with bad=True, all under the car synset (where a real ShapeNet build
#: meets them: mixed in with good models): model id -> the ShapeError reason a build reports.
BAD_SYNSET = SYNSETS["car"]
BAD_CASES = {
    "toy_missing_0": "missing_mesh",  # models/ folder exists but is empty
    "toy_garbage_0": "unreadable",    # model_normalized.obj is binary garbage
    "toy_noface_0": "no_faces",       # vertices only
    "toy_nan_0": "non_finite",        # a closed box with one NaN vertex
}

SPLIT_COLUMNS = ("id", "synsetId", "subSynsetId", "modelId", "split")


# ---------------------------------------------------------------------------------------------
# Primitives, in a design frame close to the normalised one (toy_parts rescales exactly);
# closed ones are wound outward (positive volume).

def _box(lo, hi) -> trimesh.Trimesh:
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    return trimesh.creation.box(bounds=np.stack([lo, hi]))


def _hexahedron(lo, hi, top_scale=(1.0, 1.0), tip_shift=0.0, tip_scale=1.0,
                span_axis: int | None = None) -> trimesh.Trimesh:
    """A box [lo, hi] reshaped by moving corner vertices (stays convex, winding unchanged).

    top_scale: (x, z) scale of the +Y face about its centre (a frustum cabin).
    span_axis: for wings/tails, the axis along which the end farthest from 0 gets its chord (Z)
    scaled by `tip_scale` about the chord centre and shifted by `tip_shift` (sweep).
    """
    m = _box(lo, hi)
    v = m.vertices.copy()
    c = (np.asarray(lo, float) + np.asarray(hi, float)) / 2
    top = v[:, 1] > c[1]
    v[top, 0] = c[0] + (v[top, 0] - c[0]) * top_scale[0]
    v[top, 2] = c[2] + (v[top, 2] - c[2]) * top_scale[1]
    if span_axis is not None:
        far = np.abs(v[:, span_axis]) == np.abs(v[:, span_axis]).max()
        v[far, 2] = c[2] + tip_shift + (v[far, 2] - c[2]) * tip_scale
    return trimesh.Trimesh(v, m.faces, process=False)


def _capsule(p0, p1, radius: float, count=(16, 16)) -> trimesh.Trimesh:
    """Capsule whose axis runs from p0 to p1 (cap centres)."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    d = p1 - p0
    length = float(np.linalg.norm(d))
    tf = trimesh.geometry.align_vectors([0.0, 0.0, 1.0], d / length)
    tf[:3, 3] = (p0 + p1) / 2
    return trimesh.creation.capsule(height=length, radius=radius, count=list(count),
                                    transform=tf)


def _cylinder(p0, p1, radius: float, sections: int = 32) -> trimesh.Trimesh:
    return trimesh.creation.cylinder(radius=radius, segment=np.stack([p0, p1]),
                                     sections=sections)


def _ellipsoid(centre, radii, subdivisions: int = 3) -> trimesh.Trimesh:
    s = trimesh.creation.icosphere(subdivisions=subdivisions)
    return trimesh.Trimesh(s.vertices * np.asarray(radii) + np.asarray(centre), s.faces,
                           process=False)


def _torus_x(centre, major: float, minor: float) -> trimesh.Trimesh:
    """Torus whose axis is X (a wheel rolling along Z)."""
    tf = trimesh.geometry.align_vectors([0.0, 0.0, 1.0], [1.0, 0.0, 0.0])
    tf[:3, 3] = centre
    return trimesh.creation.torus(major, minor, major_sections=32, minor_sections=12,
                                  transform=tf)


def _sheet(corner, du, dv, bulge: float, nu: int = 8, nv: int = 3) -> trimesh.Trimesh:
    """Open single-sided quad strip over corner + s du + t dv, bulged along its normal by
    `bulge` * 4 s (1 - s) (curved across u). Wound so its normal is du x dv."""
    corner, du, dv = (np.asarray(a, float) for a in (corner, du, dv))
    n = np.cross(du, dv)
    n /= np.linalg.norm(n)
    s, t = np.meshgrid(np.linspace(0, 1, nu + 1), np.linspace(0, 1, nv + 1), indexing="ij")
    s, t = s.ravel(), t.ravel()
    v = corner + s[:, None] * du + t[:, None] * dv + (bulge * 4 * s * (1 - s))[:, None] * n
    i, j = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")
    a = (i * (nv + 1) + j).ravel()
    b, c, d = a + (nv + 1), a + (nv + 1) + 1, a + 1  # (s+1,t), (s+1,t+1), (s,t+1)
    f = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return trimesh.Trimesh(v, f, process=False)


def _cat(meshes) -> trimesh.Trimesh:
    """Concatenate without merging: each primitive stays its own closed component."""
    return trimesh.util.concatenate(list(meshes))


# ---------------------------------------------------------------------------------------------
# Category builders. `j(k)` draws k jitter factors in [1 - 0.08, 1 + 0.08] for lengths only:
# thicknesses are fixed, so the jitter never thins a part below MIN_THICKNESS.

def _airplane(j) -> dict[str, trimesh.Trimesh]:
    length, span, chord = 1.86 * j(1)[0], 0.88 * j(1)[0], 0.44 * j(1)[0]
    t = 0.12                                     # wing / tail thickness
    rf = 0.13                                    # fuselage radius
    half = length / 2
    fuselage = _capsule([0, 0, -half + rf], [0, 0, half - rf], rf)
    wy, wz = -0.05, -0.02                        # low wing, mid fuselage
    wings = _cat([
        _hexahedron([0, wy - t / 2, wz - chord / 2], [span, wy + t / 2, wz + chord / 2],
                    span_axis=0, tip_shift=0.26, tip_scale=0.45),
        _hexahedron([-span, wy - t / 2, wz - chord / 2], [0, wy + t / 2, wz + chord / 2],
                    span_axis=0, tip_shift=0.26, tip_scale=0.45),
    ])
    er, el = 0.075, 0.34
    ey = wy - t / 2 - er + 0.02                  # hung just under the wing, overlapping it
    engines = _cat([_cylinder([x, ey, wz - 0.12 - el / 2], [x, ey, wz - 0.12 + el / 2], er)
                    for x in (-0.38 * span / 0.88, 0.38 * span / 0.88)])
    sz, ss, sc = half - 0.2, 0.34 * span / 0.88, 0.26
    stabilisers = _cat([
        _hexahedron([0, 0.0, sz - sc / 2], [ss, t, sz + sc / 2], span_axis=0,
                    tip_shift=0.1, tip_scale=0.55),
        _hexahedron([-ss, 0.0, sz - sc / 2], [0, t, sz + sc / 2], span_axis=0,
                    tip_shift=0.1, tip_scale=0.55),
    ])
    fh, fc = 0.4, 0.36
    fin = _hexahedron([-t / 2, 0.05, half - 0.1 - fc], [t / 2, 0.05 + fh, half - 0.1],
                      span_axis=1, tip_shift=0.1, tip_scale=0.5)
    return {"fuselage": fuselage, "wings": wings, "engines": engines,
            "stabilisers": stabilisers, "fin": fin}


def _car(j) -> dict[str, trimesh.Trimesh]:
    length, width = 1.9 * j(1)[0], 0.82
    half = length / 2
    y0, y1 = 0.12, 0.48                          # body floor and roofline of the body box
    body = _box([-width / 2, y0, -half], [width / 2, y1, half])
    cl, cz, ch = 0.95 * j(1)[0], 0.1, 0.28
    cabin = _hexahedron([-0.37, y1 - 0.02, cz - cl / 2], [0.37, y1 + ch, cz + cl / 2],
                        top_scale=(0.9, 0.62))
    # Windshield: in front of the cabin's slanted front face, offset outward, curved.
    c = cabin.vertices
    front = c[:, 2] < cz
    fb = c[front & (c[:, 1] < y1)]               # front-bottom corners
    ft = c[front & (c[:, 1] > y1)]               # front-top corners
    zb, zt, xt = fb[:, 2].min(), ft[:, 2].min(), ft[:, 0].max()
    yb, yt = y1 + 0.01, y1 + ch - 0.02
    slope = np.array([0.0, yt - yb, zt - zb])
    out = np.cross([1.0, 0.0, 0.0], slope)
    out = -out / np.linalg.norm(out) if out[2] > 0 else out / np.linalg.norm(out)
    w = 0.92 * xt
    windshield = _sheet(np.array([-w, yb, zb]) + 0.03 * out, [2 * w, 0, 0], slope,
                        bulge=0.04, nu=8, nv=3)
    if np.dot(windshield.face_normals.mean(0), out) < 0:
        windshield.invert()
    wr, ww, wz = 0.17, 0.14, 0.6 * length / 1.9
    wheels = _cat([_cylinder([sx * (width / 2 + 0.05 - ww), wr, sz * wz],
                             [sx * (width / 2 + 0.05), wr, sz * wz], wr)
                   for sx in (-1, 1) for sz in (-1, 1)])
    # Seats: >= 0.08 (1.3 h) clear of every body wall so a R=32 fit keeps them separate.
    seats = []
    rear = half - 0.12 - 0.40                    # the rear bench keeps 0.12 to the tail wall
    for x0, x1, z0 in ((-0.30, -0.04, -0.05), (0.04, 0.30, -0.05), (-0.30, 0.30, rear)):
        seats.append(_box([x0, 0.22, z0], [x1, 0.34, z0 + 0.28]))              # cushion
        seats.append(_box([x0, 0.26, z0 + 0.26], [x1, 0.40, z0 + 0.40]))       # backrest
    return {"body": body, "cabin": cabin, "windshield": windshield, "wheels": wheels,
            "seats": _cat(seats)}


def _chair(j) -> dict[str, trimesh.Trimesh]:
    w, d = 0.9 * j(1)[0], 0.85 * j(1)[0]
    leg_h, back_h = 0.86 * j(1)[0], 0.9 * j(1)[0]
    lt, st, bt = 0.13, 0.14, 0.13                # leg, seat and back thickness
    legs = _cat([_box([x, 0.0, z], [x + lt, leg_h + 0.02, z + lt])
                 for x in (-w / 2 + 0.02, w / 2 - 0.02 - lt)
                 for z in (-d / 2 + 0.02, d / 2 - 0.02 - lt)])
    seat = _box([-w / 2, leg_h, -d / 2], [w / 2, leg_h + st, d / 2])
    back = _box([-w / 2, leg_h + st - 0.04, d / 2 - bt], [w / 2, leg_h + st + back_h, d / 2])
    tilt = trimesh.transformations.rotation_matrix(np.radians(-10), [1, 0, 0],
                                                   [0, leg_h + st, d / 2])
    back.apply_transform(tilt)
    stretchers = _cat([_box([x, 0.28, -d / 2 + 0.04], [x + 0.12, 0.40, d / 2 - 0.04])
                       for x in (-w / 2 + 0.025, w / 2 - 0.025 - 0.12)])
    return {"seat": seat, "back": back, "legs": legs, "stretchers": stretchers}


def _motorbike(j) -> dict[str, trimesh.Trimesh]:
    wb = 0.6 * j(1)[0]                           # half wheelbase
    r = 0.34
    hy = r                                       # axle height
    fa, ra = np.array([0, hy, -wb]), np.array([0, hy, wb])
    tyres = _cat([_torus_x(a, r - 0.09, 0.09) for a in (fa, ra)])
    rims = _cat([_cylinder(a - [0.06, 0, 0], a + [0.06, 0, 0], r - 0.1) for a in (fa, ra)])
    head = np.array([0, 0.86, -wb + 0.2])
    fr = 0.06
    frame = _cat([
        _capsule(ra, [0, 0.46, 0.15], fr),                   # swing arm
        _capsule(head, [0, 0.36, -0.05], fr),                # down tube
        _capsule(head, [0, 0.74, 0.3], fr),                  # top tube
        _capsule(ra, [0, 0.72, 0.34], fr),                   # seat stay
    ])
    fork = _cat([_capsule(fa + [sx * 0.14, 0, 0], head + [sx * 0.14, 0.1, 0.03], fr)
                 for sx in (-1, 1)])
    bar_y, bar_z = head[1] + 0.16, head[2] + 0.02
    handlebar = _capsule([-0.32, bar_y, bar_z], [0.32, bar_y, bar_z], fr)
    tank = _ellipsoid([0, 0.82, -0.1], [0.15, 0.12, 0.26 * j(1)[0]])
    engine = _box([-0.15, 0.3, -0.16], [0.15, 0.6, 0.2])
    saddle = _box([-0.13, 0.76, 0.14], [0.13, 0.88, 0.56])
    exhaust = _capsule([0.2, 0.32, -0.02], [0.2, 0.44, wb + 0.1], fr)
    headlight = _ellipsoid(head + [0, 0.02, -0.1], [0.1, 0.1, 0.07], subdivisions=2)
    return {"tyres": tyres, "rims": rims, "frame": frame, "fork": fork,
            "handlebar": handlebar, "tank": tank, "engine": engine, "saddle": saddle,
            "exhaust": exhaust, "headlight": headlight}


_BUILDERS = {"airplane": _airplane, "car": _car, "chair": _chair, "motorbike": _motorbike}


def toy_parts(category: str, *, seed: int = 0, index: int = 0) -> list[ToyPart]:
    """The parts of toy shape `toy_<category>_<index>` in the normalised frame.

    Lengths are jittered by up to +-8 % from (seed, category, index); the whole shape is then
    centred on its bounding box and scaled to a largest extent of `NORMALISED_EXTENT` (1.9).
    Returns parts in `TOY_SHAPES` order; vertices (V, 3) float64, faces (F, 3) int64.
    """
    if category not in _BY_CATEGORY:
        raise KeyError(f"unknown toy category {category!r}; known: {sorted(_BY_CATEGORY)}")
    shape = _BY_CATEGORY[category]
    rng = np.random.default_rng([seed, zlib.crc32(category.encode()), index])
    meshes = _BUILDERS[category](lambda k: 1.0 + 0.08 * rng.uniform(-1.0, 1.0, k))
    allv = np.concatenate([m.vertices for m in meshes.values()])
    lo, hi = allv.min(0), allv.max(0)
    centre, scale = (lo + hi) / 2, NORMALISED_EXTENT / float((hi - lo).max())
    parts = []
    for name, material in shape.parts.items():
        m = meshes[name]
        parts.append(ToyPart(name, material, trimesh.Trimesh((m.vertices - centre) * scale,
                                                             m.faces, process=False)))
    return parts


# ---------------------------------------------------------------------------------------------
# Texture atlas and UVs

def texture_atlas(size: int = ATLAS_SIZE, tiles: dict[str, Tile] | None = None) -> np.ndarray:
    """The 2x2 pattern atlas written as texture0.png: (size, size, 3) uint8, row 0 = top.

    `tiles` (default `TILES`): the quadrants to paint, e.g. a category member's recoloured
    copy of `TILES` (same patterns and positions, other colours).
    """
    half = size // 2
    img = np.zeros((size, size, 3), np.uint8)
    # cell coordinates of a tile's texels: a = along u (columns), b = along v (rows, upward)
    a = (np.arange(half) + 0.5) / half
    b = a[::-1]
    A, B = np.meshgrid(a, b, indexing="xy")      # (half, half), B grows towards image top
    for tile in (TILES if tiles is None else tiles).values():
        cols = np.asarray(tile.colours, np.float64)
        if tile.pattern == "stripes":
            tex = cols[(np.floor(A * tile.periods).astype(int) % 2)]
        elif tile.pattern == "checker":
            k = (np.floor(A * tile.periods) + np.floor(B * tile.periods)).astype(int) % 2
            tex = cols[k]
        elif tile.pattern == "bands":
            tex = cols[np.minimum((B * tile.periods).astype(int), tile.periods - 1)]
        else:  # gradient along u
            tex = cols[0] + A[..., None] * (cols[1] - cols[0])
        r0 = int(round((1.0 - tile.uv_lo[1] - 0.5) * size))
        c0 = int(round(tile.uv_lo[0] * size))
        img[r0:r0 + half, c0:c0 + half] = np.rint(tex).astype(np.uint8)
    return img


def box_uv(vertices: np.ndarray, faces: np.ndarray, tile: Tile | None = None,
           axes: tuple[int, int, int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per-face box projection of a part into an atlas tile (or [0, 1]^2 without one).

    Each face drops the axis its normal is most aligned with and keeps the other two, in the
    preference order `axes` (default: the part's axes by decreasing extent, so u runs along
    its length wherever possible and stripes go across a fuselage); coordinates are
    divided by the part's largest extent (square cells stay square) and mapped into `tile`,
    `_UV_MARGIN` inside its border.
    vertices (V, 3), faces (F, 3) -> uv (M, 2) float64, face_uv (F, 3) int64 indices into uv.
    """
    if axes is None:
        axes = tuple(int(a) for a in np.argsort(-np.ptp(vertices, axis=0), kind="stable"))
    corners = vertices[faces]                                    # (F, 3, 3)
    normal = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    drop = np.abs(normal).argmax(1)                              # (F,)
    keep = np.array([[a for a in axes if a != d] for d in range(3)])  # (3, 2)
    ax = np.broadcast_to(keep[drop][:, None, :], (len(faces), 3, 2))
    lo = vertices.min(0)
    extent = float((vertices.max(0) - lo).max())
    uvn = (np.take_along_axis(corners, ax, axis=2) - lo[ax]) / extent  # (F, 3, 2) in [0, 1]
    if tile is None:
        uv = uvn
    else:
        uv = np.asarray(tile.uv_lo) + _UV_MARGIN + uvn * (0.5 - 2 * _UV_MARGIN)
    uv, inverse = np.unique(np.round(uv.reshape(-1, 2), 6), axis=0, return_inverse=True)
    return uv, inverse.reshape(-1, 3)


# ---------------------------------------------------------------------------------------------
# OBJ / MTL text

def _block(fmt: str, rows: np.ndarray) -> str:
    buf = io.StringIO()
    np.savetxt(buf, rows, fmt=fmt)
    return buf.getvalue()


def format_obj(parts: list[ToyPart], uvs: list[tuple[np.ndarray, np.ndarray]],
               scale: float = 1.0, mtl_name: str = "model_normalized.mtl",
               header: str = "") -> str:
    """OBJ text: all `v`, then all `vt`, then per part `g <name>`, `usemtl`, `f v/vt` lines.

    `uvs[i]` = (uv (M, 2), face_uv (F, 3)) for parts[i]; vertices are multiplied by `scale`.
    """
    v_off = np.cumsum([0] + [len(p.mesh.vertices) for p in parts])
    t_off = np.cumsum([0] + [len(uv) for uv, _ in uvs])
    out = [f"# {header}\n" if header else "", f"mtllib {mtl_name}\n"]
    out.append(_block("v %.6f %.6f %.6f",
                      np.concatenate([p.mesh.vertices for p in parts]) * scale))
    out.append(_block("vt %.6f %.6f", np.concatenate([uv for uv, _ in uvs])))
    for i, (p, (_, fuv)) in enumerate(zip(parts, uvs)):
        idx = np.empty((len(fuv), 6), np.int64)
        idx[:, 0::2] = np.asarray(p.mesh.faces) + v_off[i] + 1   # OBJ indices are 1-based
        idx[:, 1::2] = fuv + t_off[i] + 1
        out.append(f"g {p.name}\nusemtl {p.material}\n")
        out.append(_block("f %d/%d %d/%d %d/%d", idx))
    return "".join(out)


def format_mtl(materials: tuple[Material, ...], texture: str = "../images/texture0.png") -> str:
    """MTL text; textured materials get Kd 1 1 1 so Kd x texture equals the texture."""
    out = []
    for m in materials:
        out.append(f"newmtl {m.name}\nKa 0.0 0.0 0.0\nKd {m.kd[0]:.4f} {m.kd[1]:.4f} "
                   f"{m.kd[2]:.4f}\nKs 0.0 0.0 0.0\nNs 10.0\nd 1.0\nillum 1\n")
        if m.tile is not None:
            out.append(f"map_Kd {texture}\n")
        out.append("\n")
    return "".join(out)


def _png_bytes(img: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG")
    return buf.getvalue()


def _write_if_changed(path: Path, data: bytes) -> None:
    """Atomic write, skipped when the file already holds these bytes (cheap reruns)."""
    if path.is_file() and path.stat().st_size == len(data) and path.read_bytes() == data:
        return
    write_bytes(path, data)


# ---------------------------------------------------------------------------------------------
# The tree

def sample_mesh_dir() -> Path:
    """Folder of pymeshlab's shipped sample meshes."""
    return Path(pymeshlab.__file__).parent / "tests" / "sample_meshes"


def _write_toy(root: Path, shape: ToyShape, seed: int, index: int, png: bytes) -> Path:
    parts = toy_parts(shape.category, seed=seed, index=index)
    mats = {m.name: m for m in shape.materials}
    uvs = [box_uv(np.asarray(p.mesh.vertices), np.asarray(p.mesh.faces),
                  TILES[mats[p.material].tile] if mats[p.material].tile else None)
           for p in parts]
    allv = np.concatenate([p.mesh.vertices for p in parts])
    diag = float(np.linalg.norm(allv.max(0) - allv.min(0)))  # v2: unit bounding-box diagonal
    model = root / shape.synset / shape.model_id(index)
    obj = model / "models" / "model_normalized.obj"
    header = f"tetrapipe toy shape {shape.model_id(index)} ({shape.synset}), seed {seed}"
    _write_if_changed(obj, format_obj(parts, uvs, 1.0 / diag, header=header).encode())
    _write_if_changed(obj.with_suffix(".mtl"), format_mtl(shape.materials).encode())
    _write_if_changed(model / "images" / "texture0.png", png)
    return obj


def _write_sample(root: Path, model_id: str, obj_name: str, texture: str | None) -> Path:
    """Copy a pymeshlab sample into the v2 layout, rewriting its mtllib/map_Kd references."""
    src = sample_mesh_dir()
    model = root / SAMPLE_SYNSET / model_id
    obj_text = (src / obj_name).read_text()
    mtl_src = src / Path(obj_name).with_suffix(".mtl").name
    if mtl_src.is_file():
        obj_text = re.sub(r"(?m)^mtllib\s+.*$", "mtllib model_normalized.mtl", obj_text)
        mtl = re.sub(r"(?m)^(\s*map_\w+\s+)(.+?)\s*$",
                     lambda m: m.group(1) + "../images/" + Path(m.group(2).replace("\\", "/")).name,
                     mtl_src.read_text())
    else:
        # Untextured samples ship no MTL: give them one grey material, as ShapeNet always does.
        first_face = re.search(r"(?m)^f\s", obj_text)
        pos = first_face.start() if first_face else len(obj_text)
        obj_text = ("mtllib model_normalized.mtl\n" + obj_text[:pos] + "usemtl default\n"
                    + obj_text[pos:])
        mtl = format_mtl((Material("default", (0.7, 0.7, 0.7)),))
    obj = model / "models" / "model_normalized.obj"
    _write_if_changed(obj, obj_text.encode())
    _write_if_changed(obj.with_suffix(".mtl"), mtl.encode())
    if texture is not None:
        _write_if_changed(model / "images" / texture, (src / texture).read_bytes())
    return obj


def _write_bad(root: Path, seed: int) -> list[Path]:
    base = root / BAD_SYNSET
    (base / "toy_missing_0" / "models").mkdir(parents=True, exist_ok=True)
    mtl = format_mtl((Material("default", (0.7, 0.7, 0.7)),)).encode()
    garbage = base / "toy_garbage_0" / "models" / "model_normalized.obj"
    rng = np.random.default_rng([seed, zlib.crc32(b"garbage")])
    # A NUL-led binary blob: no text parser can take it for OBJ records.
    _write_if_changed(garbage, b"\x00\xffGARBAGE\x00" + rng.bytes(4096))
    box = trimesh.creation.box(extents=[0.6, 0.4, 0.8])
    verts = _block("v %.6f %.6f %.6f", box.vertices)
    noface = base / "toy_noface_0" / "models" / "model_normalized.obj"
    _write_if_changed(noface, ("mtllib model_normalized.mtl\n" + verts).encode())
    _write_if_changed(noface.with_suffix(".mtl"), mtl)
    nan = base / "toy_nan_0" / "models" / "model_normalized.obj"
    lines = verts.splitlines()
    lines[3] = "v 0.300000 nan 0.400000"
    nan_text = ("mtllib model_normalized.mtl\n" + "\n".join(lines) + "\nusemtl default\n"
                + _block("f %d %d %d", np.asarray(box.faces) + 1))
    _write_if_changed(nan, nan_text.encode())
    _write_if_changed(nan.with_suffix(".mtl"), mtl)
    return [garbage, noface, nan]


def make_toy_tree(root: str | Path, *, samples: bool = True, bad: bool = False, seed: int = 0,
                  per_category: int = 1) -> list[Path]:
    """Write the toy ShapeNet-v2 tree under `root`; returns the mesh paths, sorted.

    per_category procedural shapes per category (`toy_<category>_<i>`); samples=True adds
    pymeshlab's samples under synset folder `pymeshlab`; bad=True adds `BAD_CASES` under the
    car synset (their OBJ paths are returned too; toy_missing_0 has none). Deterministic in
    `seed`: a second call rewrites nothing. Never deletes files it did not write.
    """
    root = Path(root)
    png = _png_bytes(texture_atlas())
    paths = [_write_toy(root, s, seed, i, png) for s in TOY_SHAPES for i in range(per_category)]
    if samples:
        paths += [_write_sample(root, mid, obj, tex) for mid, (obj, tex) in SAMPLE_MESHES.items()]
    if bad:
        paths += _write_bad(root, seed)
    return sorted(paths)


# ---------------------------------------------------------------------------------------------
# Split CSV

def assign_splits(n: int, rng: np.random.Generator,
                  fractions: tuple[float, float, float] = (0.7, 0.1, 0.2)) -> list[str]:
    """Splits for n models of one category, in a random order drawn from `rng`.

    At least one train model; from n >= 3 at least one val and one test (fractions otherwise).
    """
    if n <= 0:
        return []
    n_val = max(1, round(n * fractions[1])) if n >= 3 else 0
    n_test = max(1, round(n * fractions[2])) if n >= 2 else 0
    labels = np.array(["train"] * (n - n_val - n_test) + ["val"] * n_val + ["test"] * n_test)
    return [str(x) for x in labels[rng.permutation(n)]]


def make_split_csv(root: str | Path, path: str | Path, seed: int = 0) -> Path:
    """Write a ShapeNet-style split CSV over every `<synset>/<model>` folder under `root`.

    Columns `SPLIT_COLUMNS`; `id` counts rows from 1, subSynsetId repeats synsetId. Models of
    `BAD_CASES` are put in train (a build of the training split must meet and report them);
    the others are split per synset by `assign_splits` with a rng seeded by (seed, synset).
    """
    root = Path(root)
    rows = []
    for syn in sorted(p for p in root.iterdir() if p.is_dir()):
        models = sorted(p.name for p in syn.iterdir() if p.is_dir())
        good = [m for m in models if m not in BAD_CASES]
        rng = np.random.default_rng([seed, zlib.crc32(syn.name.encode())])
        split = dict(zip(good, assign_splits(len(good), rng)))
        split.update({m: "train" for m in models if m in BAD_CASES})
        rows += [(syn.name, m, split[m]) for m in models]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(SPLIT_COLUMNS)
    w.writerows((i, s, s, m, sp) for i, (s, m, sp) in enumerate(rows, 1))
    write_text(path, buf.getvalue())
    return Path(path)


# ---------------------------------------------------------------------------------------------
# Procedural categories: many members with real, continuous variation
#
# `category_member(category, seed=, index=)` draws one member of a category from its own rng
# stream (seeded by seed, category, index and a tag, so the classic `toy_parts` shapes above
# are untouched); `make_category` writes `count` of them plus a split CSV. Each member has its
# own proportions, part counts, thicknesses and colours (its own recoloured texture atlas and
# material colours). Lengths below are in a design frame close to the normalised one; the
# member is then centred and scaled to a largest extent of 1.9 exactly as `toy_parts` does.
# Every drawn thickness is >= 0.11, and the designs keep the largest extent <= ~2.2 (the scale
# to the normalised frame >= 0.86), so every solid part stays >= MIN_THICKNESS (0.094) thick.
# Every part overlaps another part by a solid volume, so the union is one connected solid.

#: Colour variation of every member, per atlas tile (all four, so the whole atlas changes) and
#: per untextured material: hue rotated by a shift in [-0.5, 0.5) turns (the full circle),
#: saturation and value multiplied by factors in these ranges (HSV).
COLOUR_RANGES = {"hue_shift": (-0.5, 0.5), "saturation_scale": (0.55, 1.0),
                 "value_scale": (0.55, 1.0)}
#: The chair's wood (legs, stretchers, pedestal, arms) is drawn in absolute HSV instead,
#: within wood tones: hue in turns (0.02 red-brown .. 0.12 yellow-tan).
WOOD_HSV = {"hue": (0.02, 0.12), "saturation": (0.3, 0.85), "value": (0.15, 0.7)}
#: Member fractions of the split CSV written by `make_category` (train, val, test): at
#: N = 400 that is 280 / 40 / 80 (the generalisation bench needs >= 256 train, >= 64 test).
CATEGORY_SPLIT = (0.7, 0.1, 0.2)
_CATEGORY_TAG = zlib.crc32(b"category")


@dataclass(frozen=True)
class CategoryMember:
    """One drawn member of a procedural category.

    `params`: every drawn (and derived) parameter by name; `shape`: the parts present in this
    member and its own material colours; `tiles`: its recoloured atlas (`texture_atlas(tiles=)`);
    `parts`: the parts in the normalised frame, in `shape.parts` order.
    """
    category: str
    seed: int
    index: int
    params: dict
    shape: ToyShape
    tiles: dict[str, Tile]
    parts: list[ToyPart]

    @property
    def model_id(self) -> str:
        return self.shape.model_id(self.index)

    @property
    def components(self) -> int:
        """Number of closed primitives (and open sheets) over all parts."""
        return int(sum(len(p.mesh.split(only_watertight=False)) for p in self.parts))


class _Draw:
    """Named draws from one rng; every value is recorded in `params`."""

    def __init__(self, rng: np.random.Generator):
        self.rng, self.params = rng, {}

    def u(self, name: str, lo: float, hi: float) -> float:
        self.params[name] = v = float(self.rng.uniform(lo, hi))
        return v

    def pick(self, name: str, options, p=None):
        v = options[int(self.rng.choice(len(options), p=p))]
        self.params[name] = v
        return v


def _rgb_to_hsv(rgb: np.ndarray) -> np.ndarray:
    """(N, 3) RGB in [0, 1] -> (N, 3) HSV, hue in turns [0, 1)."""
    mx, mn = rgb.max(1), rgb.min(1)
    c = mx - mn
    safe = np.where(c > 0, c, 1.0)
    r, g, b = rgb.T
    h = np.where(mx == r, ((g - b) / safe) % 6, np.where(mx == g, (b - r) / safe + 2,
                                                           (r - g) / safe + 4))
    h = np.where(c > 0, h / 6.0, 0.0)
    s = np.where(mx > 0, c / np.where(mx > 0, mx, 1.0), 0.0)
    return np.stack([h % 1.0, s, mx], 1)


def _hsv_to_rgb(hsv: np.ndarray) -> np.ndarray:
    h, s, v = hsv.T
    k = (np.array([5.0, 3.0, 1.0])[None] + (h * 6.0)[:, None]) % 6
    return v[:, None] - (v * s)[:, None] * np.clip(np.minimum(k, 4 - k), 0, 1)


def _recolour(rgb, hue_shift: float, sat: float, val: float) -> np.ndarray:
    """Colours (N, 3) in [0, 1]: hue rotated by `hue_shift` turns, S and V scaled."""
    hsv = _rgb_to_hsv(np.asarray(rgb, np.float64).reshape(-1, 3))
    hsv[:, 0] = (hsv[:, 0] + hue_shift) % 1.0
    hsv[:, 1] = np.clip(hsv[:, 1] * sat, 0, 1)
    hsv[:, 2] = np.clip(hsv[:, 2] * val, 0, 1)
    return _hsv_to_rgb(hsv)


def _member_colours(draw: _Draw, shape: ToyShape,
                    textured: bool = True) -> tuple[dict[str, Tile], tuple[Material, ...]]:
    """A member's atlas tiles and materials: each recoloured by its own drawn HSV transform.
    textured=False: each textured material becomes the solid first colour of its recoloured
    tile (the same draws, so the same geometry and the other colours)."""
    rng_keys = ("hue_shift", "saturation_scale", "value_scale")
    tiles = {}
    for name, tile in TILES.items():
        h, s, v = (draw.u(f"{name}_{k}", *COLOUR_RANGES[k]) for k in rng_keys)
        cols = np.rint(_recolour(np.asarray(tile.colours) / 255.0, h, s, v) * 255).astype(int)
        tiles[name] = Tile(tile.pattern, tile.uv_lo, tuple(tuple(int(x) for x in c)
                                                           for c in cols), tile.periods)
    mats = []
    for m in shape.materials:
        if m.tile is not None and textured:
            mats.append(m)
        elif m.tile is not None:
            kd = tuple(c / 255.0 for c in tiles[m.tile].colours[0])
            mats.append(Material(m.name, kd, None))
        elif shape.category == "chair" and m.name == "wood":
            hsv = np.array([[draw.u(f"wood_{k}", *WOOD_HSV[k]) for k in WOOD_HSV]])
            mats.append(Material(m.name, tuple(float(x) for x in _hsv_to_rgb(hsv)[0]), None))
        else:
            h, s, v = (draw.u(f"{m.name}_{k}", *COLOUR_RANGES[k]) for k in rng_keys)
            mats.append(Material(m.name, tuple(float(x) for x in _recolour(m.kd, h, s, v)[0])))
    return tiles, tuple(mats)


def _shear_bottom(m: trimesh.Trimesh, y_mid: float, offset) -> trimesh.Trimesh:
    """Move the vertices below y_mid by `offset` (a splayed leg; faces stay planar)."""
    v = m.vertices.copy()
    v[v[:, 1] < y_mid] += np.asarray(offset, float)
    return trimesh.Trimesh(v, m.faces, process=False)


def _chair_member(draw: _Draw) -> dict[str, trimesh.Trimesh]:
    """Chair parameters (design frame: floor y = 0, total height 1.9, front -Z):

    seat_width [0.75, 1.3], seat_depth [0.7, 1.15], seat_height (seat top) [0.72, 1.1],
    seat_thickness [0.12, 0.22]; back_tilt_deg [0, 20] (top towards +Z, the rear),
    back_thickness [0.11, 0.18], back_width_frac (of the seat width) [0.75, 1.0],
    back_height derived (the back's top reaches 1.9); back_style solid | vertical_slats |
    horizontal_slats (p 0.4 / 0.35 / 0.25) with back_slats_drawn 1..5 slats, of which
    back_slats fit (gaps >= 0.1; 0 for a solid back), back_post_width [0.11, 0.15],
    back_rail_height [0.12, 0.22], back_slat_width [0.11, 0.15];
    leg_style 3 | 4 | 5 | pedestal (p 0.15 / 0.55 / 0.1 / 0.2), leg_thickness [0.11, 0.18],
    leg_inset [0, 0.08], leg_splay_deg [0, 6] (feet outwards); stretchers 0 | 2 | 4
    (p 0.35 / 0.35 / 0.3, four-legged only), stretcher_height_frac [0.2, 0.5] of the leg,
    stretcher_thickness [0.11, 0.14]; pedestal: pedestal_radius [0.07, 0.11], pedestal_feet
    4 | 5, pedestal_foot_length [0.35, 0.6], pedestal_foot_height [0.11, 0.14];
    armrests True | False (p 0.35 / 0.65), arm_height (above the seat top) [0.18, 0.34],
    arm_thickness [0.11, 0.14], arm_width [0.11, 0.15], arm_front_inset [-0.02, 0.15].
    """
    for kind, name, *args in _CHAIR_DRAWS:   # every draw first, in the table's order
        getattr(draw, kind)(name, *args)
    p = draw.params
    w, d, top, st = p["seat_width"], p["seat_depth"], p["seat_height"], p["seat_thickness"]
    out = {"seat": _box([-w / 2, top - st, -d / 2], [w / 2, top, d / 2]),
           "back": _chair_back(draw)}
    out.update(_chair_legs(draw))
    if p["armrests"]:
        out["arms"] = _chair_arms(p)
    return out


#: the chair's draws in the rng's order (which makes a member's identity): (draw.u, name, lo,
#: hi) or (draw.pick, name, options[, probabilities])
_CHAIR_DRAWS = (
    ("u", "seat_width", 0.75, 1.3), ("u", "seat_depth", 0.7, 1.15),
    ("u", "seat_height", 0.72, 1.1), ("u", "seat_thickness", 0.12, 0.22),
    ("u", "back_tilt_deg", 0.0, 20.0),
    ("u", "back_thickness", 0.11, 0.18), ("u", "back_width_frac", 0.75, 1.0),
    ("pick", "back_style", ("solid", "vertical_slats", "horizontal_slats"), [0.4, 0.35, 0.25]),
    ("pick", "back_slats_drawn", (1, 2, 3, 4, 5)),
    ("u", "back_post_width", 0.11, 0.15), ("u", "back_rail_height", 0.12, 0.22),
    ("u", "back_slat_width", 0.11, 0.15),
    ("pick", "leg_style", ("3", "4", "5", "pedestal"), [0.15, 0.55, 0.1, 0.2]),
    ("u", "leg_thickness", 0.11, 0.18), ("u", "leg_inset", 0.0, 0.08),
    ("u", "leg_splay_deg", 0.0, 6.0),
    ("pick", "stretchers", (0, 2, 4), [0.35, 0.35, 0.3]),
    ("u", "stretcher_height_frac", 0.2, 0.5), ("u", "stretcher_thickness", 0.11, 0.14),
    ("u", "pedestal_radius", 0.07, 0.11), ("pick", "pedestal_feet", (4, 5)),
    ("u", "pedestal_foot_length", 0.35, 0.6), ("u", "pedestal_foot_height", 0.11, 0.14),
    ("pick", "armrests", (True, False), [0.35, 0.65]),
    ("u", "arm_height", 0.18, 0.34), ("u", "arm_thickness", 0.11, 0.14),
    ("u", "arm_width", 0.11, 0.15), ("u", "arm_front_inset", -0.02, 0.15),
)
_CHAIR_HEIGHT = 1.9


def _chair_back(draw: _Draw) -> trimesh.Trimesh:
    """The back, built upright then tilted about the seat top at the back's mid-plane; it
    starts 0.7 seat thicknesses down inside the seat so it stays embedded at any tilt.
    Records back_height and back_slats in draw.params."""
    p = draw.params
    d, top, st = p["seat_depth"], p["seat_height"], p["seat_thickness"]
    tilt = np.radians(p["back_tilt_deg"])
    bt, bw = p["back_thickness"], p["seat_width"] * p["back_width_frac"]
    style, n_slats = p["back_style"], p["back_slats_drawn"]
    pw, rh, sw = p["back_post_width"], p["back_rail_height"], p["back_slat_width"]
    bh = (_CHAIR_HEIGHT - top - bt / 2 * np.sin(tilt)) / np.cos(tilt)
    draw.params["back_height"] = float(bh)
    y0, y1, z0, z1 = top - 0.7 * st, top + bh, d / 2 - bt, d / 2
    interior = bw - 2 * pw
    if style == "vertical_slats":
        fit = int(np.floor((interior - 0.1) / (sw + 0.1)))
    elif style == "horizontal_slats":
        fit = int(np.floor((bh - rh - 0.1) / (sw + 0.1)))
    else:
        fit = 0
    n = min(n_slats, max(fit, 0))
    draw.params["back_slats"] = n
    if n == 0:
        back_parts = [_box([-bw / 2, y0, z0], [bw / 2, y1, z1])]
    else:
        back_parts = [_box([-bw / 2, y0, z0], [-bw / 2 + pw, y1, z1]),      # side posts
                      _box([bw / 2 - pw, y0, z0], [bw / 2, y1, z1]),
                      _box([-bw / 2, y1 - rh, z0], [bw / 2, y1, z1])]       # top rail
        if style == "vertical_slats":
            xs = -interior / 2 + interior * np.arange(1, n + 1) / (n + 1)
            back_parts += [_box([x - sw / 2, y0, z0], [x + sw / 2, y1 - rh + 0.03, z1])
                           for x in xs]
        else:
            span = y1 - rh - top
            ys = top + span * np.arange(1, n + 1) / (n + 1)
            back_parts += [_box([-bw / 2 + pw - 0.03, y - sw / 2, z0],
                                [bw / 2 - pw + 0.03, y + sw / 2, z1]) for y in ys]
    back = _cat(back_parts)
    back.apply_transform(trimesh.transformations.rotation_matrix(tilt, [1, 0, 0],
                                                                 [0, top, d / 2 - bt / 2]))
    return back


def _chair_legs(draw: _Draw) -> dict[str, trimesh.Trimesh]:
    """{"legs"[, "stretchers"]}: a pedestal (column, hub, feet) or 3 / 4 / 5 splayed legs,
    stretchers on four-legged chairs only. Records legs and stretchers in draw.params."""
    p = draw.params
    w, d, top, st = p["seat_width"], p["seat_depth"], p["seat_height"], p["seat_thickness"]
    lt, inset = p["leg_thickness"], p["leg_inset"]
    ytop = top - st / 2                          # legs reach half-way into the seat
    rx, rz = w / 2 - inset - lt / 2, d / 2 - inset - lt / 2
    if p["leg_style"] == "pedestal":
        rc, nf = p["pedestal_radius"], p["pedestal_feet"]
        fl, fh = p["pedestal_foot_length"], p["pedestal_foot_height"]
        feet = []
        for k in range(nf):
            f = _box([-fh / 2, 0.0, -fh / 2], [fh / 2, fh, fl])   # along +Z, turned
            feet.append(f.apply_transform(trimesh.transformations.rotation_matrix(
                2 * np.pi * k / nf, [0, 1, 0])))
        column = _cylinder([0, 0.05, 0], [0, ytop, 0], rc)
        hub = _cylinder([0, 0.0, 0], [0, fh + 0.06, 0], 1.4 * rc)
        draw.params["legs"] = 1
        draw.params["stretchers"] = 0
        return {"legs": _cat([column, hub] + feet)}
    nl = int(p["leg_style"])
    if nl == 4:
        c = np.array([[sx * rx, sz * rz] for sx in (-1, 1) for sz in (-1, 1)])
    else:
        th = np.pi / 2 + 2 * np.pi * np.arange(nl) / nl   # one leg at the back centre
        c = np.stack([rx * np.cos(th), rz * np.sin(th)], 1)
        c[np.abs(c) < 1e-12] = 0.0
    dirs = c / np.linalg.norm(c, axis=1, keepdims=True)
    off = ytop * np.tan(np.radians(p["leg_splay_deg"])) * dirs   # foot displacement (x, z)
    out = {"legs": _cat([_shear_bottom(_box([x - lt / 2, 0.0, z - lt / 2],
                                            [x + lt / 2, ytop, z + lt / 2]),
                                       ytop / 2, [ox, 0.0, oz])
                         for (x, z), (ox, oz) in zip(c, off)])}
    draw.params["legs"] = nl
    n_str = p["stretchers"]
    if nl != 4:
        draw.params["stretchers"] = 0            # only four-legged chairs have them
    elif n_str:
        ys = p["stretcher_height_frac"] * ytop
        X = rx + abs(off[0, 0]) * (1 - ys / ytop)        # leg centres at ys
        Z = rz + abs(off[0, 1]) * (1 - ys / ytop)
        h2 = p["stretcher_thickness"] / 2
        bars = [_box([sx * X - h2, ys - h2, -Z], [sx * X + h2, ys + h2, Z])
                for sx in (-1, 1)]
        if n_str == 4:
            bars += [_box([-X, ys - h2, sz * Z - h2], [X, ys + h2, sz * Z + h2])
                     for sz in (-1, 1)]
        out["stretchers"] = _cat(bars)
    return out


def _chair_arms(p: dict) -> trimesh.Trimesh:
    """Two armrests, each a rest from the front post into the back's mid-plane and two
    posts down into the seat."""
    w, d, top, st = p["seat_width"], p["seat_depth"], p["seat_height"], p["seat_thickness"]
    tilt, bt = np.radians(p["back_tilt_deg"]), p["back_thickness"]
    at, aw = p["arm_thickness"], p["arm_width"]
    ya = top + p["arm_height"]
    zf = -d / 2 + p["arm_front_inset"]
    zr = d / 2 - bt / 2 + (ya - at / 2 - top) * np.tan(tilt)   # into the back's mid-plane
    pieces = []
    for sx in (-1, 1):
        x0, x1 = sorted((sx * (w / 2 - aw), sx * w / 2))
        pieces += [_box([x0, ya - at, zf], [x1, ya, zr]),                  # rest
                   _box([x0, top - st / 2, zf], [x1, ya - 0.02, zf + aw]),  # front post
                   _box([x0, top - st / 2, d / 2 - bt - aw], [x1, ya - 0.02, d / 2 - bt])]
    return _cat(pieces)


def _airplane_member(draw: _Draw) -> dict[str, trimesh.Trimesh]:
    """Airplane parameters (fuselage length 1.9 along Z, nose at -Z):

    fuselage_radius [0.1, 0.16], wing_half_span [0.6, 0.92], wing_chord [0.3, 0.55],
    wing_sweep (tip chord shift rearwards) [0.0, 0.4], wing_taper (tip / root chord)
    [0.35, 0.8], wing_z [-0.15, 0.1], wing_height (of the fuselage radius: low .. high wing)
    [-0.6, 0.6], wing_thickness [0.11, 0.14], engines_per_wing 0 | 1 | 2 (p 0.2 / 0.55 /
    0.25), engine_radius [0.06, 0.09], engine_length [0.26, 0.42], stabiliser_half_span
    [0.25, 0.42], stabiliser_chord [0.2, 0.3], fin_height [0.28, 0.48], fin_chord [0.28, 0.42].
    """
    u = draw.u
    rf, span = u("fuselage_radius", 0.1, 0.16), u("wing_half_span", 0.6, 0.92)
    chord, sweep = u("wing_chord", 0.3, 0.55), u("wing_sweep", 0.0, 0.4)
    taper, wz = u("wing_taper", 0.35, 0.8), u("wing_z", -0.15, 0.1)
    wy, t = rf * u("wing_height", -0.6, 0.6), u("wing_thickness", 0.11, 0.14)
    ne = draw.pick("engines_per_wing", (0, 1, 2), [0.2, 0.55, 0.25])
    er, el = u("engine_radius", 0.06, 0.09), u("engine_length", 0.26, 0.42)
    ss, sc = u("stabiliser_half_span", 0.25, 0.42), u("stabiliser_chord", 0.2, 0.3)
    fh, fc = u("fin_height", 0.28, 0.48), u("fin_chord", 0.28, 0.42)
    half = 0.95
    out = {"fuselage": _capsule([0, 0, -half + rf], [0, 0, half - rf], rf)}
    out["wings"] = _cat([
        _hexahedron([0, wy - t / 2, wz - chord / 2], [span, wy + t / 2, wz + chord / 2],
                    span_axis=0, tip_shift=sweep, tip_scale=taper),
        _hexahedron([-span, wy - t / 2, wz - chord / 2], [0, wy + t / 2, wz + chord / 2],
                    span_axis=0, tip_shift=sweep, tip_scale=taper)])
    if ne:
        ey = wy - t / 2 - er + 0.03              # hung under the wing, overlapping it
        fr = (0.42,) if ne == 1 else (0.32, 0.64)
        eng = []
        for f in fr:
            x, zc = f * span, wz + sweep * f       # the chord centre at that span station
            for sx in (-1, 1):
                eng.append(_cylinder([sx * x, ey, zc - 0.1 - el / 2],
                                     [sx * x, ey, zc - 0.1 + el / 2], er))
        out["engines"] = _cat(eng)
    sz = half - 0.2
    out["stabilisers"] = _cat([
        _hexahedron([0, 0.0, sz - sc / 2], [ss, t, sz + sc / 2], span_axis=0,
                    tip_shift=0.1, tip_scale=0.55),
        _hexahedron([-ss, 0.0, sz - sc / 2], [0, t, sz + sc / 2], span_axis=0,
                    tip_shift=0.1, tip_scale=0.55)])
    out["fin"] = _hexahedron([-t / 2, 0.05, half - 0.1 - fc], [t / 2, 0.05 + fh, half - 0.1],
                             span_axis=1, tip_shift=0.1, tip_scale=0.5)
    return out


def _car_member(draw: _Draw) -> dict[str, trimesh.Trimesh]:
    """Car parameters (body length 1.9 along Z, front at -Z):

    body_width [0.7, 0.95], body_height [0.32, 0.44], ground_clearance [0.08, 0.16],
    wheel_radius [0.14, 0.21], wheel_width [0.12, 0.16], axles 2 | 3 (p 0.8 / 0.2),
    wheelbase_frac (of the half length) [0.5, 0.68], cabin_length_frac (of the length)
    [0.38, 0.6], cabin_offset [-0.15, 0.2], cabin_height [0.2, 0.34], cabin_taper_x
    [0.8, 0.95], cabin_taper_z [0.45, 0.8], seat_rows 1 | 2 (enclosed seats, >= 0.08 clear
    of the body walls), windshield_bulge [0.02, 0.06].
    """
    u = draw.u
    length, width = 1.9, u("body_width", 0.7, 0.95)
    bh, y0 = u("body_height", 0.32, 0.44), u("ground_clearance", 0.08, 0.16)
    wr, ww = u("wheel_radius", 0.14, 0.21), u("wheel_width", 0.12, 0.16)
    axles = draw.pick("axles", (2, 3), [0.8, 0.2])
    wbf, clf = u("wheelbase_frac", 0.5, 0.68), u("cabin_length_frac", 0.38, 0.6)
    cz, ch = u("cabin_offset", -0.15, 0.2), u("cabin_height", 0.2, 0.34)
    tx, tz = u("cabin_taper_x", 0.8, 0.95), u("cabin_taper_z", 0.45, 0.8)
    rows = draw.pick("seat_rows", (1, 2))
    bulge = u("windshield_bulge", 0.02, 0.06)
    half, y1, cl = length / 2, y0 + bh, clf * length
    body = _box([-width / 2, y0, -half], [width / 2, y1, half])
    cx = 0.45 * width
    cabin = _hexahedron([-cx, y1 - 0.02, cz - cl / 2], [cx, y1 + ch, cz + cl / 2],
                        top_scale=(tx, tz))
    c = cabin.vertices
    front = c[:, 2] < cz
    fb, ft = c[front & (c[:, 1] < y1)], c[front & (c[:, 1] > y1)]
    zb, zt, xt = fb[:, 2].min(), ft[:, 2].min(), ft[:, 0].max()
    yb, yt = y1 + 0.01, y1 + ch - 0.02
    slope = np.array([0.0, yt - yb, zt - zb])
    out_n = np.cross([1.0, 0.0, 0.0], slope)
    out_n = -out_n / np.linalg.norm(out_n) if out_n[2] > 0 else out_n / np.linalg.norm(out_n)
    w = 0.92 * xt
    windshield = _sheet(np.array([-w, yb, zb]) + 0.03 * out_n, [2 * w, 0, 0], slope,
                        bulge=bulge, nu=8, nv=3)
    if np.dot(windshield.face_normals.mean(0), out_n) < 0:
        windshield.invert()
    wz = wbf * half
    zs = (-wz, wz) if axles == 2 else (-wz, wz - 2 * wr - 0.06, wz)
    wheels = _cat([_cylinder([sx * (width / 2 + 0.05 - ww), wr, z],
                             [sx * (width / 2 + 0.05), wr, z], wr)
                   for sx in (-1, 1) for z in zs])
    seats = []
    xi = width / 2 - 0.11                        # seats keep >= 0.11 to the side walls
    ya, yc, yr = y0 + 0.09, y0 + 0.21, y1 - 0.08
    benches = [(-xi, -0.04, cz - 0.2), (0.04, xi, cz - 0.2)]
    if rows == 2:
        benches.append((-xi, xi, half - 0.12 - 0.40))
    for x0, x1, z0 in benches:
        seats.append(_box([x0, ya, z0], [x1, yc, z0 + 0.28]))                  # cushion
        seats.append(_box([x0, ya + 0.04, z0 + 0.26], [x1, yr, z0 + 0.40]))    # backrest
    return {"body": body, "cabin": cabin, "windshield": windshield, "wheels": wheels,
            "seats": _cat(seats)}


def _motorbike_member(draw: _Draw) -> dict[str, trimesh.Trimesh]:
    """Motorbike parameters (wheels along Z, front at -Z):

    half_wheelbase [0.5, 0.7], wheel_radius [0.28, 0.38], tyre_radius (tube) [0.08, 0.11],
    tube_radius (frame, fork, bar) [0.06, 0.075], head_height (above the classic's, plus
    the wheel-radius change) [-0.08, 0.1], handlebar_half_width [0.22, 0.38],
    handlebar_rise [0.1, 0.24], tank_length (semi-axis) [0.2, 0.32], tank_height
    (semi-axis) [0.09, 0.14], saddle_length [0.3, 0.5], saddle_height [0.11, 0.16],
    engine_height [0.26, 0.38], engine_width [0.24, 0.34], exhausts 1 | 2,
    headlight_radius [0.07, 0.11].
    """
    u = draw.u
    wb, r = u("half_wheelbase", 0.5, 0.7), u("wheel_radius", 0.28, 0.38)
    tr, fr = u("tyre_radius", 0.08, 0.11), u("tube_radius", 0.06, 0.075)
    dh = u("head_height", -0.08, 0.1)
    bw, rise = u("handlebar_half_width", 0.22, 0.38), u("handlebar_rise", 0.1, 0.24)
    tl, th = u("tank_length", 0.2, 0.32), u("tank_height", 0.09, 0.14)
    sl, sh = u("saddle_length", 0.3, 0.5), u("saddle_height", 0.11, 0.16)
    eh, ew = u("engine_height", 0.26, 0.38), u("engine_width", 0.24, 0.34)
    nx = draw.pick("exhausts", (1, 2))
    lr = u("headlight_radius", 0.07, 0.11)
    dy = r - 0.34                                # everything above the axles moves with r
    fa, ra = np.array([0, r, -wb]), np.array([0, r, wb])
    head = np.array([0, 0.86 + dy + dh, -wb + 0.2])
    hub = 0.06                                   # rim half width
    fx = tr + fr + 0.01                          # fork legs clear of the tyre
    tyres = _cat([_torus_x(a, r - tr, tr) for a in (fa, ra)])
    rims = _cat([_cylinder(a - [hub, 0, 0], a + [hub, 0, 0], r - tr - 0.01) for a in (fa, ra)]
                + [_cylinder(fa - [fx + fr, 0, 0], fa + [fx + fr, 0, 0], fr)])   # front axle
    frame = _cat([
        _capsule(ra, [0, 0.46 + dy, 0.15], fr),                   # swing arm
        _capsule(head, [0, 0.36 + dy, -0.05], fr),                # down tube
        _capsule(head, [0, 0.74 + dy, 0.3], fr),                  # top tube
        _capsule(ra, [0, 0.72 + dy, 0.34], fr),                   # seat stay
    ])
    fork = _cat([_capsule(fa + [sx * fx, 0, 0], head + [sx * fx, 0.1, 0.03], fr)
                 for sx in (-1, 1)]
                + [_capsule(head + [-fx, 0.05, 0.015], head + [fx, 0.05, 0.015], fr)])  # clamp
    bar_y, bar_z = head[1] + rise, head[2] + 0.02
    handlebar = _cat([_capsule([-bw, bar_y, bar_z], [bw, bar_y, bar_z], fr)]
                     + [_capsule(head + [sx * fx, 0.08, 0.03], [sx * fx, bar_y, bar_z], fr)
                        for sx in (-1, 1)])                     # risers
    tank = _ellipsoid([0, 0.8 + dy + 0.3 * th, -0.1], [0.15, th, tl])
    engine = _box([-ew / 2, 0.3 + dy, -0.16], [ew / 2, 0.3 + dy + eh, 0.2])
    saddle = _box([-0.13, 0.76 + dy, 0.14], [0.13, 0.76 + dy + sh, 0.14 + sl])
    xs = (1,) if nx == 1 else (-1, 1)
    exhaust = _cat([_capsule([sx * (ew / 2 + 0.03), 0.32 + dy, -0.02],
                             [sx * (ew / 2 + 0.03), 0.44 + dy, wb + 0.1], fr) for sx in xs])
    headlight = _ellipsoid(head + [0, 0.02, -0.04 - 0.7 * lr], [lr, lr, 0.07],
                           subdivisions=2)
    return {"tyres": tyres, "rims": rims, "frame": frame, "fork": fork,
            "handlebar": handlebar, "tank": tank, "engine": engine, "saddle": saddle,
            "exhaust": exhaust, "headlight": headlight}


_MEMBER_BUILDERS = {"airplane": _airplane_member, "car": _car_member, "chair": _chair_member,
                    "motorbike": _motorbike_member}
#: the procedural categories of `make_category` / `category_member`
CATEGORIES = tuple(sorted(_MEMBER_BUILDERS))
#: Part groups only some members have (a chair's arms): part -> material.
_OPTIONAL_PARTS = {"chair": {"arms": "wood"}}


def category_member(category: str, *, seed: int = 0, index: int = 0,
                    textured: bool = True) -> CategoryMember:
    """Member `index` of procedural category `category` (deterministic in seed and index).

    Geometry parameters are named and ranged in the docstrings of `_chair_member`,
    `_airplane_member`, `_car_member` and `_motorbike_member`; every member also recolours
    each of the four atlas tiles (`<tile>_hue_shift` [-0.5, 0.5) turns, `<tile>_saturation_
    scale` and `<tile>_value_scale` [0.55, 1.0], see `COLOUR_RANGES`) and each untextured
    material (`<material>_hue_shift` etc.; the chair's wood is drawn in absolute wood-tone
    HSV, `wood_hue` / `wood_saturation` / `wood_value`, see `WOOD_HSV`). Drawn values are in
    `.params`. Parts absent from a member (a chair without stretchers or arms, an airplane
    without engines) are left out of `.shape.parts` and of its OBJ groups. The member is
    centred and scaled to a largest extent of `NORMALISED_EXTENT`, like `toy_parts`.
    textured=False: solid part colours instead of the atlas patterns (`_member_colours`);
    the geometry and every drawn value are those of the textured member.
    """
    if category not in _MEMBER_BUILDERS:
        raise KeyError(f"unknown toy category {category!r}; known: {sorted(_MEMBER_BUILDERS)}")
    base = _BY_CATEGORY[category]
    draw = _Draw(np.random.default_rng([seed, zlib.crc32(category.encode()), index,
                                        _CATEGORY_TAG]))
    meshes = _MEMBER_BUILDERS[category](draw)
    tiles, materials = _member_colours(draw, base, textured)
    order = {**base.parts, **_OPTIONAL_PARTS.get(category, {})}
    present = {k: v for k, v in order.items() if k in meshes}
    draw.params["parts"] = len(present)
    allv = np.concatenate([meshes[k].vertices for k in present])
    lo, hi = allv.min(0), allv.max(0)
    centre, scale = (lo + hi) / 2, NORMALISED_EXTENT / float((hi - lo).max())
    draw.params["scale"] = scale
    parts = [ToyPart(k, mat, trimesh.Trimesh((meshes[k].vertices - centre) * scale,
                                             meshes[k].faces, process=False))
             for k, mat in present.items()]
    used = set(present.values())
    shape = ToyShape(category, base.synset, present,
                     tuple(m for m in materials if m.name in used),
                     open_parts=tuple(p for p in base.open_parts if p in present),
                     inner_parts=tuple(p for p in base.inner_parts if p in present),
                     outer_part=base.outer_part, description=f"{category} category member")
    return CategoryMember(category, seed, index, draw.params, shape, tiles, parts)


def _write_member(root: Path, member: CategoryMember) -> Path:
    shape, tiles = member.shape, member.tiles
    mats = {m.name: m for m in shape.materials}
    uvs = [box_uv(np.asarray(p.mesh.vertices), np.asarray(p.mesh.faces),
                  tiles[mats[p.material].tile] if mats[p.material].tile else None)
           for p in member.parts]
    allv = np.concatenate([p.mesh.vertices for p in member.parts])
    diag = float(np.linalg.norm(allv.max(0) - allv.min(0)))
    model = root / shape.synset / member.model_id
    obj = model / "models" / "model_normalized.obj"
    header = (f"tetrapipe toy category member {member.model_id} ({shape.synset}), "
              f"seed {member.seed}")
    _write_if_changed(obj, format_obj(member.parts, uvs, 1.0 / diag, header=header).encode())
    _write_if_changed(obj.with_suffix(".mtl"), format_mtl(shape.materials).encode())
    _write_if_changed(model / "images" / "texture0.png", _png_bytes(texture_atlas(tiles=tiles)))
    return obj


def make_category(root: str | Path, category: str, count: int, seed: int = 0,
                  textured: bool = True) -> list[Path]:
    """Write `count` members of a procedural category and their split CSV; returns mesh paths.

    textured=False: every part in a solid colour (`category_member`), e.g. for a model that
    must learn the category in minutes (the patterns are the hardest thing to sample).

    Layout as `make_toy_tree`: `root/<synset>/toy_<category>_<i>/models/model_normalized.obj`
    (+ .mtl, + images/texture0.png, the member's own atlas) for i in range(count), found by
    `tetrapipe.pipeline.shapenet.discover`; `root/split.csv` (columns `SPLIT_COLUMNS`) lists exactly
    these members, split train/val/test by `assign_splits` with `CATEGORY_SPLIT` (0.7 / 0.1 /
    0.2: N = 400 gives 280 / 40 / 80) from a rng seeded by (seed, synset), in the rows'
    sorted model-id order, as `make_split_csv` would for this tree alone. Deterministic in
    (category, count, seed): a rerun rewrites nothing (atomic writes, identical files
    skipped). Members from an earlier, larger count are left in place but not listed.
    """
    if category not in _MEMBER_BUILDERS:
        raise KeyError(f"unknown toy category {category!r}; known: {sorted(_MEMBER_BUILDERS)}")
    if int(count) < 1:
        raise ValueError(f"count must be >= 1, got {count}")
    root = Path(root)
    paths = [_write_member(root, category_member(category, seed=seed, index=i, textured=textured))
             for i in range(int(count))]
    synset = SYNSETS[category]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(SPLIT_COLUMNS)
    w.writerows((i, synset, synset, m, sp)
                for i, (m, sp) in enumerate(category_splits(category, count, seed).items(), 1))
    _write_if_changed(root / "split.csv", buf.getvalue().encode())
    return paths


def category_splits(category: str, count: int, seed: int = 0) -> dict[str, str]:
    """{model id: split} of `make_category(root, category, count, seed)`'s split CSV, in its
    row order (sorted model ids); `CATEGORY_SPLIT` fractions (N = 400: 280 / 40 / 80)."""
    models = sorted(f"toy_{category}_{i}" for i in range(int(count)))
    rng = np.random.default_rng([seed, zlib.crc32(SYNSETS[category].encode())])
    return dict(zip(models, assign_splits(len(models), rng, CATEGORY_SPLIT)))
