"""Mesh ingestion: any OBJ/GLB/GLTF/PLY/OFF/STL -> a clean, normalised `Shape` with colour.

`load_shape(path)` reads the mesh and every asset it references (MTL, textures, glTF buffers),
cleans it (merge exactly coincident vertices, drop zero-area and duplicate faces and unused
vertices; inner parts and open surfaces are kept: they are data), and maps it into the
normalised frame (bounding box centred, longest side spanning [-0.95, 0.95]).

Bad input raises `ShapeError(reason, path, detail)` and nothing else; recoverable problems
(missing MTL or texture, refused texture path) become `Shape.warnings` and fallback colours.
Messages never quote file contents (a record number or byte offset and a type instead).

Resource policy: only regular files are opened (`not_a_file` otherwise, never blocking on a
FIFO); faces and vertices are counted from headers / record prefixes before anything is
allocated (`too_large` against IngestLimits); textures are decoded only for materials the
cleaned mesh's faces use, as uint8, under a per-shape pixel budget (downsampled above it,
with a warning) and a per-image decode cap checked from the image header.

Asset policy: a referenced file must resolve, after following symlinks, inside the model's
folder tree (the mesh's folder, or its parent when the mesh sits in a `models/` folder as in
ShapeNet v2). Anything else is refused with a warning and never opened. Absolute paths
(`/...`, `C:\\...`) are never opened either; a file of the same name next to the referencing
file is used instead when there is one (authoring-machine paths are common in ShapeNet).

Colour model, per surface point: base = the material's texture at the interpolated UV (OBJ:
map_Kd replaces Kd; glTF: baseColorTexture x baseColorFactor) or, without a usable texture or
UVs, the material's Kd / base colour factor; that times the interpolated per-corner colour
when the file has vertex colours. Faces with no material get the fallback grey (white when
vertex colours carry the colour).
"""
from __future__ import annotations

import errno
import io
import json
import math
import os
import re
import stat
import struct
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from urllib.parse import unquote

import numpy as np
import trimesh
from trimesh.visual.material import PBRMaterial, SimpleMaterial

from tetrapipe.pipeline.errors import ShapeError
from tetrapipe.pipeline.formats import MESH_SUFFIXES
from tetrapipe.pipeline.obj import (
    ObjSyntaxError,
    decode_text,
    parse_mtl,
    parse_obj,
    parse_off,
    quote_ref,
)
from tetrapipe.pipeline.shapenet import ShapeRecord, mesh_refusal
from tetrapipe.pipeline.store import NotRegularFile, file_kind, hash_source_file, read_regular
from tetrapipe.pipeline.texture import (
    MAX_DECODE_PIXELS,
    SurfaceIndex,
    barycentric,
    decode_uint8,
    open_image,
    safe_message,
    sample_bilinear,
)

#: file suffixes load_shape reads


@dataclass(frozen=True)
class IngestLimits:
    """Inputs over these limits fail with reason `too_large`."""

    max_faces: int = 5_000_000        # triangles after triangulation, before cleaning
    max_bytes: int = 1 << 30          # mesh file size; larger textures are skipped (warning)
    # vertices as stored in the file, before merging (STL: 3 per triangle; glTF: per scene
    # instance); 3 x max_faces, so a triangle soup at the face limit still loads
    max_vertices: int = 15_000_000


@dataclass(frozen=True)
class IngestConfig:
    """Options of the cleaning / normalisation / colour steps."""

    half_extent: float = 0.95         # longest bbox side spans [-half_extent, half_extent]
    degenerate_area: float = 1e-12    # faces below this area (bbox extent scaled to 1) drop
    fallback_color: tuple[float, float, float] = (0.5, 0.5, 0.5)
    max_texture_side: int = 4096      # larger textures are downscaled
    # per shape: total pixels of the textures its faces use, after the side cap; above it
    # every texture is downsampled by the same factor (with a warning in Shape.warnings)
    max_texture_pixels: int = 1 << 24
    # one texture's width x height, read from its header: above it the texture is refused
    # (warning, material colour) without being decoded; below Pillow's own bomb limit
    max_decode_pixels: int = MAX_DECODE_PIXELS


@dataclass(eq=False)
class Material:
    """A surface material: constant colour `kd` and an optional texture replacing it."""

    name: str
    kd: np.ndarray                      # (3,) float32 in [0, 1]
    # (H, W, 3) uint8, row 0 = image top (float32 in [0, 1] is accepted too); converted to
    # float per lookup only (sample_bilinear)
    texture: np.ndarray | None = None
    texture_path: Path | None = None
    uv_scale: tuple[float, float] = (1.0, 1.0)   # uv' = uv * scale + offset (MTL -s / -o)
    uv_offset: tuple[float, float] = (0.0, 0.0)
    texture_factor: np.ndarray | None = None     # (3,) multiplies texture lookups (glTF)
    # the texture before decoding (a Path or a lazily opened PIL image): load_shape decodes
    # it only when a face of the cleaned mesh uses this material, then clears it
    texture_source: object = field(default=None, repr=False)


@dataclass(eq=False)
class Shape:
    """A cleaned mesh in the normalised frame plus everything needed to colour its surface."""

    path: Path
    vertices: np.ndarray                # (V, 3) float64, normalised frame
    faces: np.ndarray                   # (F, 3) int64
    transform: np.ndarray               # (4, 4) float64: original coords -> normalised frame
    face_materials: np.ndarray          # (F,) int64 into `materials`
    materials: list[Material]
    corner_uvs: np.ndarray | None = None     # (F, 3, 2) float32; NaN where a corner has no UV
    corner_colors: np.ndarray | None = None  # (F, 3, 3) float32 vertex colours per corner
    source_files: list[Path] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    stats: dict = field(default_factory=dict)  # cleaning counts (merged vertices, ...)
    _index: SurfaceIndex | None = field(default=None, init=False, repr=False)

    def __getstate__(self):  # the closest-point index is rebuilt on demand
        state = self.__dict__.copy()
        state["_index"] = None
        return state

    @property
    def mesh(self):
        """trimesh.Trimesh of the normalised geometry (no processing, no colour)."""
        return trimesh.Trimesh(self.vertices, self.faces, process=False)

    @property
    def vertex_colors(self) -> np.ndarray | None:
        """(V, 3) float32: per-corner colours averaged per vertex, or None without colours."""
        if self.corner_colors is None:
            return None
        flat = self.faces.ravel()
        n = len(self.vertices)
        acc = np.stack([np.bincount(flat, self.corner_colors[:, :, c].ravel(), n)
                        for c in range(3)], axis=1)
        cnt = np.maximum(np.bincount(flat, minlength=n), 1)[:, None]
        return (acc / cnt).astype(np.float32)

    @property
    def textured(self) -> bool:
        return any(m.texture is not None for m in self.materials)

    def color_at(self, face_ids: np.ndarray, bary: np.ndarray) -> np.ndarray:
        """Surface colour at points given by face ids (M,) int64 and barycentrics (M, 3).

        Returns (M, 3) float32 in [0, 1]: bilinear texture lookup (wrapped UVs), else the
        material colour; times interpolated vertex colours when the mesh has them.
        """
        face_ids = np.asarray(face_ids, dtype=np.int64).reshape(-1)
        bary = np.asarray(bary, dtype=np.float64).reshape(-1, 3)
        if len(face_ids) != len(bary):
            raise ValueError(f"{len(face_ids)} face ids but {len(bary)} barycentric rows")
        if len(face_ids) and (face_ids.min() < 0 or face_ids.max() >= len(self.faces)):
            raise ValueError("face id out of range")
        mats = self.face_materials[face_ids]
        kd = np.stack([m.kd for m in self.materials]).astype(np.float32)
        out = kd[mats]
        textured = [i for i, m in enumerate(self.materials) if m.texture is not None]
        if textured and self.corner_uvs is not None:
            order = np.argsort(mats, kind="stable")
            bounds = np.searchsorted(mats[order], [textured, np.add(textured, 1)])
            for i, lo, hi in zip(textured, bounds[0], bounds[1]):  # one pass per material
                sel = order[lo:hi]
                uv = np.einsum("mk,mkc->mc", bary[sel], self.corner_uvs[face_ids[sel]])
                ok = np.isfinite(uv).all(axis=1)
                if ok.any():
                    m = self.materials[i]
                    uv = uv[ok] * np.asarray(m.uv_scale) + np.asarray(m.uv_offset)
                    val = sample_bilinear(m.texture, uv)
                    if m.texture_factor is not None:
                        val = val * np.asarray(m.texture_factor, np.float32)
                    out[sel[ok]] = val
        if self.corner_colors is not None:
            out = out * np.einsum("mk,mkc->mc", bary, self.corner_colors[face_ids])
        return np.clip(out, 0.0, 1.0).astype(np.float32)

    def closest_points(self, points: np.ndarray):
        """points (M, 3) -> (closest (M, 3), face_ids (M,) int64, bary (M, 3), dist (M,))."""
        if self._index is None:
            self._index = SurfaceIndex(self.vertices, self.faces)
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        cp, fid, dist = self._index.query(pts)
        bary = barycentric(self._index.triangles[fid], cp)
        return cp, fid, bary, dist

    def color_at_points(self, points: np.ndarray) -> np.ndarray:
        """Colour (M, 3) float32 of the closest surface point to each of `points` (M, 3)."""
        _, fid, bary, _ = self.closest_points(points)
        return self.color_at(fid, np.clip(bary, 0.0, 1.0))

    def sample_surface(self, n: int, seed: int = 0, *, return_bary: bool = False):
        """Area-uniform surface samples, deterministic in `seed`.

        Returns points (n, 3) float64, face_ids (n,) int64, unit face normals (n, 3) float64,
        and with `return_bary` also barycentrics (n, 3) (feed them to `color_at`).
        """
        tri = self.vertices[self.faces]
        cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        area = np.linalg.norm(cross, axis=1)
        rng = np.random.default_rng(seed)
        cdf = np.cumsum(area)
        face_ids = np.minimum(np.searchsorted(cdf, rng.random(n) * cdf[-1], side="right"),
                              len(area) - 1).astype(np.int64)
        r1, r2 = rng.random(n), rng.random(n)
        s = np.sqrt(r1)
        bary = np.stack([1.0 - s, s * (1.0 - r2), s * r2], axis=1)
        points = np.einsum("nk,nkc->nc", bary, tri[face_ids])
        normals = cross[face_ids] / area[face_ids, None]
        if return_bary:
            return points, face_ids, normals, bary
        return points, face_ids, normals

    def file_hashes(self) -> dict[str, str]:
        """{str(path): sha256 hex} of every file read for this shape.

        Regular files only: a path swapped for a FIFO or device since loading raises
        pipeline.store.NotRegularFile (an OSError) instead of blocking."""
        return {str(p): hash_source_file(p) for p in self.source_files}

    def info(self) -> dict:
        """Small JSON-able summary (counts, colour sources, warnings)."""
        return {"path": str(self.path), "vertices": int(len(self.vertices)),
                "faces": int(len(self.faces)), "materials": len(self.materials),
                "textures": sum(m.texture is not None for m in self.materials),
                "vertex_colors": self.corner_colors is not None,
                "warnings": list(self.warnings), **self.stats}


# ---------------------------------------------------------------- asset resolution

_DRIVE = re.compile(r"^[A-Za-z]:")


def model_root(mesh_path: str | Path) -> Path:
    """The model's folder tree: the mesh's folder, or its parent for `<model>/models/x.obj`."""
    folder = Path(mesh_path).absolute().parent
    return folder.parent if folder.name.lower() == "models" else folder


class AssetResolver:
    """Finds files a mesh references, inside its model folder tree only; records what it reads."""

    def __init__(self, mesh_path: Path, warnings: list[str], max_bytes: int):
        self.root = model_root(mesh_path).resolve()
        self.warnings = warnings
        self.max_bytes = max_bytes
        self.read: list[Path] = []
        self.refused = False   # whether the last resolve() refused its reference

    def _inside(self, p: Path) -> Path | None:
        r = p.resolve()
        return r if r == self.root or r.is_relative_to(self.root) else None

    def _case_insensitive(self, p: Path) -> Path | None:
        """Windows-authored files often differ from their references in case only."""
        parent = self._inside(p.parent)
        if parent is None or not parent.is_dir():
            return None
        want = p.name.lower()
        with os.scandir(parent) as it:
            for e in it:
                if e.name.lower() == want and e.is_file():
                    return self._inside(parent / e.name)
        return None

    def resolve(self, ref: str, base_dir: Path, what: str, quiet: bool = False) -> Path | None:
        """Reference as written (any slash style) -> a readable file inside the tree, or None.

        Problems are appended to the warnings unless `quiet`.
        """
        ref = ref.strip().strip('"').strip()
        self.refused = False
        if not ref:
            return None
        saved = len(self.warnings)
        try:
            found = self._resolve(ref, Path(base_dir), what)
        except OSError as exc:  # permissions, too many symlink levels, ...
            self.warnings.append(f"{what} {quote_ref(ref)} unusable: {exc.strerror or 'OSError'}")
            found = None
        if quiet:
            del self.warnings[saved:]
        return found

    def _resolve(self, ref: str, base_dir: Path, what: str) -> Path | None:
        norm = ref.replace("\\", "/")
        if norm.lower().startswith("file:"):
            norm = norm[5:].lstrip("/")
            norm = norm if _DRIVE.match(norm) else "/" + norm
        if norm.startswith("/") or _DRIVE.match(norm):
            # never opened; an authoring-machine path often names a file shipped alongside
            local = base_dir / PurePosixPath(norm).name
            found = self._inside(local)
            if found is None or not found.is_file():
                found = self._case_insensitive(local)
            if found is None:
                self.refused = True
                self.warnings.append(f"{what} {quote_ref(ref)} refused: absolute path")
            else:
                self.warnings.append(f"{what} {quote_ref(ref)}: absolute path not opened; using "
                                     f"{quote_ref(found.name)} found next to it")
            return found
        cand = base_dir / norm
        inside = self._inside(cand)
        if inside is None:
            self.refused = True
            self.warnings.append(f"{what} {quote_ref(ref)} refused: outside the model folder "
                                 f"{self.root}")
            return None
        if inside.is_file():
            return inside
        found = self._case_insensitive(cand)
        if found is None:
            self.warnings.append(f"{what} {quote_ref(ref)} not found")
        return found

    def read_bytes(self, path: Path, what: str) -> bytes | None:
        """The file's bytes (regular files only, never blocking), or None with a warning."""
        try:
            size = path.stat().st_size
            if size > self.max_bytes:
                self.warnings.append(f"{what} {quote_ref(path.name)} skipped: {size} bytes "
                                     f"over the limit")
                return None
            data = read_regular(path, self.max_bytes)
        except OSError as exc:
            self.warnings.append(f"{what} {quote_ref(path.name)} unreadable: "
                                 f"{exc.strerror or type(exc).__name__}")
            return None
        if path not in self.read:
            self.read.append(path)
        return data


def _texture_size(img, max_side: int) -> tuple[int, int]:
    """Header size -> size after the per-texture side cap."""
    w, h = img.size
    if max(w, h) <= max_side:
        return w, h
    scale = max_side / max(w, h)
    return max(1, round(w * scale)), max(1, round(h * scale))


def decode_textures(materials: list[Material], assets: AssetResolver, cfg: IngestConfig,
                    warnings: list[str]) -> None:
    """Decode the pending textures of `materials` (the ones faces use) as uint8, in place.

    Each file is decoded once. Sizes come from the image headers first: an image over
    `cfg.max_decode_pixels` is refused undecoded (JPEGs are first reduced in the DCT domain
    when that brings them under), each side is capped at `cfg.max_texture_side`, and when
    the total exceeds `cfg.max_texture_pixels` every texture is downsampled by one common
    factor, with a warning. Problems become warnings; the material keeps its colour.
    """
    groups: dict = {}
    for m in materials:
        src = m.texture_source
        m.texture_source = None
        if src is None:
            continue
        key = ("path", src) if isinstance(src, Path) else ("image", id(src))
        groups.setdefault(key, [src, []])[1].append(m)
    opened = []   # (source, materials, lazily opened image, size after the side cap)
    for src, mats in groups.values():
        name = quote_ref(src.name) if isinstance(src, Path) else f"of {quote_ref(mats[0].name)}"
        img = src
        if isinstance(src, Path):
            data = assets.read_bytes(src, "texture")
            if data is None:
                continue
            try:
                img = open_image(data)
            except Exception as exc:  # Pillow raises many types for corrupt images
                warnings.append(f"texture {name} unreadable: {safe_message(exc)}")
                continue
        try:
            w, h = img.size
            if w * h > cfg.max_decode_pixels and getattr(img, "format", None) == "JPEG":
                # DCT-domain reduction by 2, 4 or 8; draft keeps each side >= the request,
                # so asking for half the cap's side lands at or under the cap
                f = math.sqrt(cfg.max_decode_pixels / (w * h)) / 2.0
                img.draft("RGB", (max(1, int(w * f)), max(1, int(h * f))))
            if img.size[0] * img.size[1] > cfg.max_decode_pixels:
                warnings.append(f"texture {name} refused: {w}x{h} pixels over the decode cap of "
                                f"{cfg.max_decode_pixels}")
                continue
            opened.append((src, mats, img, _texture_size(img, cfg.max_texture_side)))
        except Exception as exc:
            warnings.append(f"texture {name} unreadable: {safe_message(exc)}")
    total = sum(w * h for *_, (w, h) in opened)
    factor = 1.0
    if total > cfg.max_texture_pixels:
        factor = math.sqrt(cfg.max_texture_pixels / total)
        warnings.append(f"textures downsampled x{factor:.3g}: {total} pixels over the per-shape "
                        f"texture budget of {cfg.max_texture_pixels}")
    for src, mats, img, (w, h) in opened:
        size = (max(1, int(w * factor)), max(1, int(h * factor)))
        try:
            tex = decode_uint8(img, size, cfg.max_decode_pixels)
        except Exception as exc:
            name = quote_ref(src.name) if isinstance(src, Path) else f"of {quote_ref(mats[0].name)}"
            warnings.append(f"texture {name} unreadable: {safe_message(exc)}")
            continue
        for m in mats:
            m.texture = tex
            m.texture_path = src if isinstance(src, Path) else None


# ---------------------------------------------------------------- format readers

@dataclass
class _Raw:
    """A mesh as read, before cleaning: original coordinates, per-face attributes."""

    vertices: np.ndarray                 # (N, 3) float64
    faces: np.ndarray                    # (F, 3) int64
    face_materials: np.ndarray           # (F,) int64
    materials: list[Material]
    corner_uvs: np.ndarray | None = None
    corner_colors: np.ndarray | None = None


def _kd(rgb, fallback) -> np.ndarray:
    return np.asarray(fallback if rgb is None else rgb, dtype=np.float32).reshape(3)


def _read_obj(path: Path, data: bytes, assets: AssetResolver, cfg: IngestConfig,
              warnings: list[str]) -> _Raw:
    try:
        obj = parse_obj(decode_text(data))
    except ObjSyntaxError as exc:
        raise ShapeError("unreadable", path, str(exc)) from None
    warnings.extend(obj.warnings)
    if obj.n_short:
        warnings.append(f"{obj.n_short} face record(s) with fewer than 3 corners dropped")
    if obj.n_bad_uv:
        warnings.append(f"{obj.n_bad_uv} face corner(s) reference missing texture coordinates")
    if len(obj.vertices) == 0:
        raise ShapeError("empty", path, "no vertex records")
    if len(obj.faces) == 0:
        extra = f"; {obj.n_lines} line and {obj.n_points} point records" \
            if obj.n_lines or obj.n_points else ""
        raise ShapeError("no_faces", path, f"{len(obj.vertices)} vertices, no faces{extra}")

    # materials from every mtllib, first definition of a name wins
    mtl: dict = {}
    n_read = 0
    base = path.parent
    for ref in obj.mtllibs:
        # "a b.mtl" is one file name with a space, or two files: try the whole string first
        whole = assets.resolve(ref, base, "mtl", quiet=len(ref.split()) > 1)
        paths = [whole] if whole is not None or len(ref.split()) == 1 else \
            [assets.resolve(r, base, "mtl") for r in ref.split()]
        for p in paths:
            text = assets.read_bytes(p, "mtl") if p is not None else None
            if text is None:
                continue
            try:
                mats, mw = parse_mtl(decode_text(text))
            except ObjSyntaxError as exc:
                warnings.append(f"mtl {quote_ref(p.name)} unreadable: {exc}")
                continue
            warnings.extend(f"mtl {quote_ref(p.name)}: {w}" for w in mw)
            n_read += 1
            for k, v in mats.items():
                mtl.setdefault(k, (v, p.parent))
    has_vc = obj.vertex_colors is not None
    default = Material("(default)", _kd((1.0, 1.0, 1.0) if has_vc else None, cfg.fallback_color))
    materials = [default]
    missing = []
    for name in obj.material_names:
        if name not in mtl:
            missing.append(name)
            materials.append(Material(name, default.kd.copy()))
            continue
        m, mdir = mtl[name]
        mat = Material(name, _kd(m.kd, cfg.fallback_color), uv_scale=m.uv_scale,
                       uv_offset=m.uv_offset)
        if m.map_kd:
            tp = assets.resolve(m.map_kd, mdir, "texture")
            if tp is not None:  # decoded later, only if a face of the cleaned mesh uses it
                mat.texture_source = tp
        materials.append(mat)
    if missing and n_read:
        warnings.append(f"{len(missing)} material(s) not defined in the MTL: "
                        + ", ".join(quote_ref(n, 40) for n in missing[:5]))
    elif obj.material_names and not obj.mtllibs:
        warnings.append("usemtl without any mtllib: fallback colour")

    corner_uvs = None
    if (obj.face_uvs >= 0).any() and len(obj.uvs):
        uv = obj.uvs[np.maximum(obj.face_uvs, 0)]
        uv[obj.face_uvs < 0] = np.nan
        uv[~np.isfinite(uv).all(axis=2)] = np.nan
        corner_uvs = uv.astype(np.float32)
    corner_colors = obj.vertex_colors[obj.faces].astype(np.float32) if has_vc else None
    return _Raw(obj.vertices, obj.faces, obj.face_groups + 1, materials, corner_uvs,
                corner_colors)


def _read_off(path: Path, data: bytes, assets: AssetResolver, cfg: IngestConfig,
              warnings: list[str]) -> _Raw:
    try:
        off = parse_off(decode_text(data))
    except ObjSyntaxError as exc:
        raise ShapeError("unreadable", path, str(exc)) from None
    if off.n_short:
        warnings.append(f"{off.n_short} face(s) with fewer than 3 corners dropped")
    if len(off.vertices) == 0:
        raise ShapeError("empty", path, "no vertices")
    if len(off.faces) == 0:
        raise ShapeError("no_faces", path, f"{len(off.vertices)} vertices, no faces")
    has_vc = off.vertex_colors is not None
    white = np.ones(3, np.float32)
    if off.face_colors is not None:  # one material per distinct face colour
        uniq, inv = np.unique(off.face_colors, axis=0, return_inverse=True)
        materials = [Material(f"color{j}", c.astype(np.float32)) for j, c in enumerate(uniq)]
        fmat = inv.reshape(-1).astype(np.int64)
    else:
        materials = [Material("(default)", white if has_vc else _kd(None, cfg.fallback_color))]
        fmat = np.zeros(len(off.faces), np.int64)
    colors = off.vertex_colors[off.faces].astype(np.float32) if has_vc else None
    return _Raw(off.vertices, off.faces, fmat, materials, None, colors)


class _TrimeshResolver:
    """trimesh resolver interface over AssetResolver (glTF buffers/images, PLY textures)."""

    def __init__(self, assets: AssetResolver, base: Path):
        self.assets, self.base = assets, base

    def get(self, name: str) -> bytes:
        p = self.assets.resolve(unquote(str(name)), self.base, "asset")
        data = self.assets.read_bytes(p, "asset") if p is not None else None
        if data is None:
            raise FileNotFoundError(name)
        return data

    __getitem__ = get

    def namespaced(self, namespace: str) -> "_TrimeshResolver":
        return _TrimeshResolver(self.assets, self.base / namespace)

    def keys(self):
        return iter(())

    def __contains__(self, key) -> bool:
        return False

    def write(self, name, data):
        raise PermissionError("read-only resolver")


def _check_stl(path: Path, data: bytes) -> None:
    """trimesh returns an empty scene for garbage or truncated STL; tell those apart first."""
    if len(data) >= 84:
        n = int.from_bytes(data[80:84], "little")
        if len(data) == 84 + 50 * n:
            if n == 0:
                raise ShapeError("empty", path, "binary STL with zero triangles")
            return
    head = data[:512].lstrip().lower()
    if head.startswith(b"solid") and b"facet" in data[:1 << 20].lower():
        return
    if len(data) >= 84:
        n = int.from_bytes(data[80:84], "little")
        raise ShapeError("unreadable", path, f"binary STL header says {n} triangles "
                         f"({84 + 50 * n} bytes) but the file has {len(data)} bytes")
    raise ShapeError("unreadable", path, "neither binary nor ASCII STL")


def _material_from_trimesh(mat, name: str, cfg: IngestConfig):
    """trimesh material -> (kd (3,) float32, lazily opened PIL image or None, factor (3,) or
    None). PBR: the texture is multiplied by the factor at lookup time."""
    kd, img, multiply = None, None, False
    if isinstance(mat, PBRMaterial):
        f = mat.baseColorFactor
        if f is not None:
            f = np.asarray(f, dtype=np.float64)[:3]
            kd = f / 255.0 if f.dtype.kind in "ui" or f.max(initial=0) > 1.0 else f
        img, multiply = mat.baseColorTexture, True
    elif isinstance(mat, SimpleMaterial):
        d = mat.diffuse
        if d is not None:
            kd = np.asarray(d, dtype=np.float64)[:3] / 255.0
        img = mat.image
    # glTF's default base colour factor is white; a texture-only SimpleMaterial is too
    kd = _kd(np.clip(kd, 0.0, 1.0) if kd is not None else None, (1.0, 1.0, 1.0)
             if multiply or img is not None else cfg.fallback_color)
    return kd, img, (kd.copy() if multiply and img is not None else None)


def _unit_colors(colors) -> np.ndarray:
    """(N, 3 or 4) uint8 / uint16 / float colours -> (N, 3) float32 in [0, 1]."""
    c = np.asarray(colors)
    if c.ndim != 2 or c.shape[1] < 3:
        raise ValueError(f"colours of shape {c.shape}")
    scale = float(np.iinfo(c.dtype).max) if c.dtype.kind in "ui" else 1.0
    return np.clip(c[:, :3].astype(np.float32) / scale, 0.0, 1.0)


def _read_trimesh(path: Path, data: bytes, assets: AssetResolver, cfg: IngestConfig,
                  warnings: list[str]) -> _Raw:
    suffix = path.suffix.lower()
    if suffix == ".stl":
        _check_stl(path, data)
    try:
        scene = trimesh.load_scene(io.BytesIO(data), file_type=suffix[1:],
                                   resolver=_TrimeshResolver(assets, path.parent),
                                   process=False)
        # walk the graph instead of scene.dump(): its copies drop glTF COLOR_0 next to a texture
        geoms = []
        for node in scene.graph.nodes_geometry:
            matrix, name = scene.graph[node]
            g = scene.geometry[name]
            if isinstance(g, trimesh.Trimesh):
                geoms.append((g, np.asarray(matrix, dtype=np.float64)))
    except ShapeError:
        raise
    except Exception as exc:  # the format libraries raise anything on bad bytes
        raise ShapeError("unreadable", path, safe_message(exc)) from None
    geoms = [(g, m) for g, m in geoms if len(g.faces)]
    if not geoms:
        n = sum(len(getattr(g, "vertices", ())) for g in scene.geometry.values())
        raise ShapeError("no_faces" if n else "empty", path,
                         f"{n} vertices, no triangles" if n else "no geometry")

    verts, faces, fmat, uvs, cols, materials = [], [], [], [], [], []
    any_uv = any_col = False
    offset = 0
    for gi, (g, matrix) in enumerate(geoms):
        v = np.asarray(g.vertices, dtype=np.float64) @ matrix[:3, :3].T + matrix[:3, 3]
        f = np.asarray(g.faces, dtype=np.int64)
        if np.linalg.det(matrix[:3, :3]) < 0:  # a mirroring instance: keep outward winding
            f = f[:, ::-1]
        if f.min() < 0 or f.max() >= len(v):
            raise ShapeError("unreadable", path, "face index out of range")
        vis = g.visual
        kind = getattr(vis, "kind", None)
        mid = len(materials)
        uv_c = np.full((len(f), 3, 2), np.nan, np.float32)
        col_c = np.ones((len(f), 3, 3), np.float32)
        face_m = np.full(len(f), mid, np.int64)
        if kind == "texture":
            try:
                kd, img, factor = _material_from_trimesh(vis.material, f"geometry{gi}", cfg)
            except Exception as exc:
                warnings.append(f"material of geometry {gi} unusable: {safe_message(exc)}")
                kd, img, factor = _kd(None, cfg.fallback_color), None, None
            materials.append(Material(f"geometry{gi}", kd, texture_factor=factor,
                                      texture_source=img))
            uv = getattr(vis, "uv", None)
            if uv is not None and len(uv) == len(v):
                uv_c = np.asarray(uv, dtype=np.float32)[f]
                any_uv = True
            # glTF COLOR_0 next to a material: trimesh keeps it as a vertex attribute
            vc = getattr(vis, "vertex_attributes", {}).get("color")
            if vc is not None and len(vc) == len(v):
                col_c = _unit_colors(vc)[f]
                any_col = True
        elif kind == "vertex":
            col_c = _unit_colors(vis.vertex_colors)[f]
            any_col = True
            materials.append(Material(f"geometry{gi}", _kd((1.0, 1.0, 1.0), None)))
        elif kind == "face":
            fc = np.asarray(vis.face_colors)[:, :3]
            uniq, inv = np.unique(fc, axis=0, return_inverse=True)
            materials.extend(Material(f"geometry{gi}/color{j}", (c / 255.0).astype(np.float32))
                             for j, c in enumerate(uniq))
            face_m = mid + inv.reshape(-1).astype(np.int64)
        else:
            materials.append(Material(f"geometry{gi}", _kd(None, cfg.fallback_color)))
        verts.append(v)
        faces.append(f + offset)
        fmat.append(face_m)
        uvs.append(uv_c)
        cols.append(col_c)
        offset += len(v)
    return _Raw(np.concatenate(verts), np.concatenate(faces), np.concatenate(fmat), materials,
                np.concatenate(uvs) if any_uv else None,
                np.concatenate(cols) if any_col else None)


# ---------------------------------------------------------------- cleaning + normalisation

@dataclass
class CleanMesh:
    """Result of `clean_mesh`: arrays plus the kept-face index into the input faces."""

    vertices: np.ndarray     # (V', 3) float64, original coordinates
    faces: np.ndarray        # (F', 3) int64
    face_index: np.ndarray   # (F',) int64: input face each output face came from
    stats: dict


def clean_mesh(vertices: np.ndarray, faces: np.ndarray, *, degenerate_area: float = 1e-12,
               path: str | Path | None = None) -> CleanMesh:
    """Merge exactly coincident vertices, drop zero-area and duplicate faces, drop unused
    vertices. Keeps inner components, open boundaries and orientation as they are.

    vertices (N, 3) float, faces (F, 3) int. Areas are measured with the bounding box scaled
    to unit extent, so `degenerate_area` is scale-free. Duplicate faces are the same vertex
    triple in any order (the first is kept). Raises ShapeError non_finite / degenerate.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if not np.isfinite(v).all():
        bad = int((~np.isfinite(v).all(axis=1)).sum())
        raise ShapeError("non_finite", path, f"{bad} vertices with NaN/inf coordinates")
    used = np.unique(f)
    lo, hi = v[used].min(axis=0), v[used].max(axis=0)
    with np.errstate(over="ignore", invalid="ignore"):
        extent = float((hi - lo).max())
    if not np.isfinite(extent):
        raise ShapeError("non_finite", path, "coordinate range overflows float64")
    if extent <= 0.0:
        raise ShapeError("degenerate", path, "all vertices coincide")

    # exact merge (positions only); +0.0 folds -0.0 into 0.0; keep first-occurrence order
    key = v + 0.0
    _, first, inv = np.unique(key, axis=0, return_index=True, return_inverse=True)
    rank = np.empty(len(first), np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(len(first))
    f = rank[inv.reshape(-1)][f]
    v = v[np.sort(first)]
    merged = len(key) - len(v)

    centre = (lo + hi) / 2.0
    tri = (v[f] - centre) / extent
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    ok = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    ok &= area > degenerate_area
    n_degenerate = int((~ok).sum())
    keep = np.flatnonzero(ok)
    if len(keep) == 0:
        raise ShapeError("degenerate", path, f"all {len(f)} faces have zero area")
    _, firstf = np.unique(np.sort(f[keep], axis=1), axis=0, return_index=True)
    n_dup = len(keep) - len(firstf)
    keep = keep[np.sort(firstf)]
    f = f[keep]

    used = np.unique(f)
    remap = np.full(len(v), -1, np.int64)
    remap[used] = np.arange(len(used))
    stats = {"merged_vertices": int(merged), "degenerate_faces": n_degenerate,
             "duplicate_faces": int(n_dup), "unused_vertices": int(len(v) - len(used))}
    return CleanMesh(v[used], remap[f], keep, stats)


def normalise_transform(vertices: np.ndarray, half_extent: float = 0.95,
                        path: str | Path | None = None) -> np.ndarray:
    """(4, 4) float64 affine: centre the bounding box, scale the longest side to 2 * half_extent."""
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    with np.errstate(over="ignore", invalid="ignore"):
        extent = float((hi - lo).max())
    if not np.isfinite(extent):
        raise ShapeError("non_finite", path, "coordinate range overflows float64")
    if extent <= 0.0:
        raise ShapeError("degenerate", path, "zero extent")
    s = 2.0 * half_extent / extent
    t = np.eye(4)
    t[:3, :3] *= s
    t[:3, 3] = -s * (lo + hi) / 2.0
    return t


# ---------------------------------------------------------------- counting before reading

def _count_records(buf, key: str) -> int:
    """Lines of `buf` (bytes or str) starting with `key` then a blank: a cheap lower bound on
    the records the parser will read (no allocation; leading blanks are not counted)."""
    if isinstance(buf, bytes):
        k = key.encode()
        nl, sp, tab = b"\n", b" ", b"\t"
    else:
        k, nl, sp, tab = key, "\n", " ", "\t"
    n = buf.count(nl + k + sp) + buf.count(nl + k + tab)
    return n + (buf.startswith(k + sp) or buf.startswith(k + tab))


_WS = np.zeros(256, bool)
_WS[[9, 10, 11, 12, 13, 32]] = True
_COUNT_CHUNK = 1 << 20


def _record_tokens(buf, key: str | None, skip: int = 1) -> np.ndarray:
    """(see `_record_chunks`) the counts of every such line, as one array."""
    parts = list(_record_chunks(buf, key, skip))
    return np.concatenate(parts) if parts else np.zeros(0, np.int64)


def _record_triangles(buf, key: str, skip: int = 1) -> int:
    """sum(max(k - 2, 0)) over `_record_chunks`' counts k, chunk by chunk (no per-line array
    for the whole file: 6M triangle lines stay within the file's bytes plus a few MB)."""
    return sum(_polygon_triangles(c) for c in _record_chunks(buf, key, skip))


def _record_chunks(buf, key: str | None, skip: int = 1):
    """Whitespace-separated tokens on each line of `buf` that starts with `key` and a blank
    (as `_count_records` counts them), less `skip`, one int64 per such line in order.

    Streams `buf` in 4 MiB chunks through numpy (a few tens of MB whatever the file; a
    line may span chunks: its count carries over), so a 12 MB `f` line of 6M corners costs
    what its bytes do, not the 128 B per corner the parser's arrays would."""
    if isinstance(buf, str):
        buf = buf.encode("utf-8", "surrogatepass")
    if key is None:                       # every non-blank line
        for c in _line_chunks(buf):
            yield c - skip
        return
    k = key.encode()
    data = np.frombuffer(buf, np.uint8)
    carry_tok, carry_rec, prev_ws = 0, False, True
    at_line_start = True
    for lo in range(0, len(data), _COUNT_CHUNK):
        a = data[lo:lo + _COUNT_CHUNK]
        ws = _WS[a]
        starts_tok = ~ws
        starts_tok[1:] &= ws[:-1]
        starts_tok[0] &= prev_ws
        nl = np.flatnonzero(a == 10)
        # line j of this chunk spans (nl[j-1], nl[j]]; line 0 continues the carried line
        line_start = np.concatenate(([0], nl + 1))
        is_rec = np.zeros(len(line_start), bool)
        for_rec = line_start[1:]                       # complete line starts in this chunk
        okpos = for_rec + len(k) < len(a)
        cand = for_rec[okpos]
        hit = np.ones(len(cand), bool)
        for i, ch in enumerate(k):
            hit &= a[cand + i] == ch
        nxt = a[cand + len(k)]
        hit &= (nxt == 32) | (nxt == 9)
        is_rec[1:][okpos] = hit
        # a line start this close to the chunk end: decided from the raw bytes
        for j in np.flatnonzero(~okpos):
            pos = lo + int(for_rec[j])
            is_rec[1 + j] = bytes(buf[pos:pos + len(k) + 1]) in (k + b" ", k + b"\t")
        if lo == 0:
            is_rec[0] = bytes(buf[:len(k) + 1]) in (k + b" ", k + b"\t")
        else:
            is_rec[0] = carry_rec
        cs = np.cumsum(starts_tok, dtype=np.int32)
        ends = np.concatenate((cs[nl], cs[-1:]))         # tokens up to each line's end
        per_line = np.diff(ends, prepend=0)
        per_line[0] += carry_tok if not at_line_start or lo else 0
        done = per_line[:-1][is_rec[:-1]]             # lines ended by a newline here
        if len(nl):
            yield done.astype(np.int64) - skip
            carry_tok, carry_rec = int(per_line[-1]), bool(is_rec[-1])
        else:                                          # no newline: the line goes on
            carry_tok, carry_rec = int(per_line[0]), bool(is_rec[0])
        prev_ws = bool(ws[-1])
        at_line_start = False
    if carry_rec:
        yield np.array([carry_tok - skip], np.int64)


def _line_chunks(buf: bytes):
    """Tokens per non-blank line of `buf`, one array per 1 MiB chunk (like `_record_chunks`)."""
    data = np.frombuffer(buf, np.uint8)
    carry, prev_ws = 0, True
    for lo in range(0, len(data), _COUNT_CHUNK):
        a = data[lo:lo + _COUNT_CHUNK]
        ws = _WS[a]
        st = ~ws
        st[1:] &= ws[:-1]
        st[0] &= prev_ws
        nl = np.flatnonzero(a == 10)
        cs = np.cumsum(st, dtype=np.int32)
        per_line = np.diff(np.concatenate((cs[nl], cs[-1:])), prepend=0).astype(np.int64)
        per_line[0] += carry
        done = per_line[:-1]
        yield done[done > 0]
        carry, prev_ws = int(per_line[-1]), bool(ws[-1])
    if carry > 0:
        yield np.array([carry], np.int64)


def _polygon_triangles(corners: np.ndarray) -> int:
    """Triangles a fan triangulation makes of polygons of `corners` corners: sum(k - 2)."""
    return int(np.maximum(corners - 2, 0).sum())


_WIDE_BOMS = (b"\xff\xfe", b"\xfe\xff", b"\x00\x00\xfe\xff")


def _text_for_counting(data: bytes):
    """UTF-16/32 text must be decoded before its records can be counted; others are not."""
    if data.startswith(_WIDE_BOMS):
        try:
            return decode_text(data)
        except ObjSyntaxError:
            return data
    return data


def _gltf_json(data: bytes, suffix: str) -> dict | None:
    """The JSON of a GLB (first chunk) or glTF file, or None when it does not parse."""
    try:
        if suffix == ".glb":
            if len(data) < 20 or data[:4] != b"glTF":
                return None
            clen, ctype = struct.unpack_from("<II", data, 12)
            if ctype != 0x4E4F534A:  # 'JSON'
                return None
            raw = data[20:20 + clen]
        else:
            raw = data
        tree = json.loads(raw.decode("utf-8-sig"))
    except (ValueError, struct.error, UnicodeDecodeError, RecursionError):
        return None
    return tree if isinstance(tree, dict) else None


def _gltf_counts(tree: dict) -> tuple[int | None, int | None]:
    """(vertices, triangles) a glTF scene instantiates: accessor counts of each mesh times
    the nodes of the default scene that instance it (as trimesh builds the scene graph)."""
    try:
        accessors = tree.get("accessors") or []

        def count(i) -> int:
            c = accessors[i].get("count", 0) if isinstance(i, int) and 0 <= i < len(accessors) \
                else 0
            return c if isinstance(c, int) and c > 0 else 0

        per_mesh = []
        for mesh in tree.get("meshes") or []:
            nv = nf = 0
            for prim in (mesh or {}).get("primitives") or []:
                v = count((prim.get("attributes") or {}).get("POSITION"))
                n = count(prim["indices"]) if "indices" in prim else v
                mode = prim.get("mode", 4)
                nv += v
                nf += n // 3 if mode == 4 else max(n - 2, 0) if mode in (5, 6) else 0
            per_mesh.append((nv, nf))
        nodes = tree.get("nodes") or []
        scenes = tree.get("scenes")
        uses = [0] * len(per_mesh)
        if scenes:
            idx = tree.get("scene", 0)
            idx = idx if isinstance(idx, int) and 0 <= idx < len(scenes) else 0
            stack = list((scenes[idx] or {}).get("nodes") or [])
            seen: set[int] = set()
            while stack:
                n = stack.pop()
                if not isinstance(n, int) or not 0 <= n < len(nodes) or n in seen:
                    continue
                seen.add(n)
                node = nodes[n] or {}
                stack.extend(node.get("children") or [])
                m = node.get("mesh")
                if isinstance(m, int) and 0 <= m < len(uses):
                    uses[m] += 1
        else:  # no scene: every mesh once
            uses = [1] * len(per_mesh)
        return (sum(u * v for u, (v, _) in zip(uses, per_mesh)),
                sum(u * f for u, (_, f) in zip(uses, per_mesh)))
    except (AttributeError, TypeError, KeyError, IndexError, ValueError):
        return None, None


_PLY_SIZES = {b"char": 1, b"uchar": 1, b"int8": 1, b"uint8": 1, b"short": 2, b"ushort": 2,
              b"int16": 2, b"uint16": 2, b"int": 4, b"uint": 4, b"int32": 4, b"uint32": 4,
              b"float": 4, b"float32": 4, b"double": 8, b"float64": 8}


def _ply_counts(data: bytes) -> tuple[int | None, int | None]:
    """(vertices, triangles) from a PLY header's `element` lines; polygons count k - 2 each
    where the file tells k without parsing (`_ply_triangles`), else one each."""
    if not data.startswith(b"ply"):
        return None, None
    end = data.find(b"end_header", 0, 1 << 16)
    nv = nf = None
    elements: list[list] = []          # [name, count, [(kind, types)]]
    fmt = b""
    for line in data[:end if end >= 0 else 1 << 16].splitlines():
        t = line.split()
        if len(t) >= 2 and t[0] == b"format":
            fmt = t[1]
        if len(t) >= 3 and t[0] == b"element":
            try:
                n = int(t[2])
            except ValueError:
                continue
            elements.append([t[1], n, []])
            if t[1] == b"vertex":
                nv = n
            elif t[1] == b"face":
                nf = n
        elif len(t) >= 3 and t[0] == b"property" and elements:
            elements[-1][2].append((b"list", t[2:4]) if t[1] == b"list" else (b"scalar", t[1:2]))
    if nf and end >= 0:
        try:
            tri = _ply_triangles(data, end, fmt, elements)
        except (IndexError, ValueError, KeyError):
            tri = None
        if tri is not None:
            nf = max(nf, tri)
    return nv, nf


def _ply_triangles(data: bytes, end: int, fmt: bytes, elements: list) -> int | None:
    """sum(k - 2) over a PLY's faces, from sizes alone: binary, the face element last with
    one list property (its count and index types) and fixed-size scalars: the face
    section's byte length gives the corner total exactly; ASCII: the tokens on the face
    lines less the count and scalar columns (`_record_tokens`). None when the layout is
    another (then each polygon counts as one face, as before)."""
    body = data.find(b"\n", end) + 1
    if body <= 0 or not elements or elements[-1][0] != b"face":
        return None
    name, nf, props = elements[-1]
    lists = [p for p in props if p[0] == b"list"]
    if len(lists) != 1 or nf <= 0:
        return None
    scalars = sum(_PLY_SIZES[p[1][0]] for p in props if p[0] == b"scalar")
    if fmt.startswith(b"binary"):
        cnt, idx = (_PLY_SIZES[x] for x in lists[0][1])
        before = 0
        for _n, count, ps in elements[:-1]:
            if any(p[0] == b"list" for p in ps):
                return None                   # variable-size rows before the faces
            before += count * sum(_PLY_SIZES[p[1][0]] for p in ps)
        section = len(data) - body - before
        corners = (section - nf * (cnt + scalars)) // idx
        return max(int(corners) - 2 * nf, 0)
    if fmt == b"ascii":
        skip = sum(c for _n, c, _p in elements[:-1])
        pos = body
        for _ in range(skip):                 # the lines before the faces (no allocation)
            pos = data.find(b"\n", pos) + 1
            if pos <= 0:
                return None
        n_scalar = sum(1 for p in props if p[0] == b"scalar")
        tri, left = 0, nf
        for c in _record_chunks(memoryview(data)[pos:], None, skip=1 + n_scalar):
            tri += _polygon_triangles(c[:left])
            left -= len(c)
            if left <= 0:
                break
        return tri
    return None


def _off_counts(data: bytes) -> tuple[int | None, int | None]:
    """(vertices, polygons) from an OFF header (the first numbers after the keyword)."""
    head = _text_for_counting(data[:4096])
    if isinstance(head, bytes):
        head = head.decode("latin-1")
    toks = re.sub(r"#[^\n]*", " ", head).split()
    if len(toks) < 3 or not re.match(r"^(ST)?(C)?(N)?(4)?(n)?OFF$", toks[0]):
        return None, None
    try:
        return int(toks[1]), int(toks[2])
    except ValueError:
        return None, None


def _stl_counts(data: bytes) -> tuple[int | None, int | None]:
    if len(data) >= 84:
        n = int.from_bytes(data[80:84], "little")
        if len(data) == 84 + 50 * n:
            return 3 * n, n
    if data[:512].lstrip().lower().startswith(b"solid"):
        n = data.count(b"endfacet") + data.count(b"ENDFACET")
        return 3 * n, n
    return None, None


def count_elements(path: Path, data: bytes, suffix: str,
                   gltf: dict | None = None) -> tuple[int | None, int | None]:
    """(vertices, faces) a mesh file holds, counted from its headers or record prefixes before
    anything is parsed or allocated (None: unknown). Lower bounds of what the readers build
    (OBJ: `v` / `f` records; PLY, OFF: header counts, polygons as one face each; STL: header
    or facets; glTF/GLB: accessor counts summed over the scene's node instances; `gltf`: its
    JSON when already parsed)."""
    if suffix == ".obj":
        buf = _text_for_counting(data)
        nf = _count_records(buf, "f")
        if nf:       # a polygon of k corners is k - 2 triangles (issue 27, item 3)
            nf = max(nf, _record_triangles(buf, "f"))
        return _count_records(buf, "v"), nf
    if suffix == ".ply":
        return _ply_counts(data)
    if suffix == ".off":
        nv, nf = _off_counts(data)
        if nf:      # polygons: a line of T > 12 tokens (more than any vertex line has) is a
            # face of k >= T - 5 corners (at most 4 colour values follow), so >= T - 7 triangles
            big = sum(int((t[t > 12] - 7).sum())
                      for t in _record_chunks(_text_for_counting(data), None, skip=0))
            nf = max(nf, big)
        return nv, nf
    if suffix == ".stl":
        return _stl_counts(data)
    if suffix in (".glb", ".gltf"):
        tree = gltf if gltf is not None else _gltf_json(data, suffix)
        return _gltf_counts(tree) if tree is not None else (None, None)
    return None, None


def _check_limits(path: Path, nv: int | None, nf: int | None, limits: IngestLimits,
                  how: str) -> None:
    if nf is not None and nf > limits.max_faces:
        raise ShapeError("too_large", path, f"{nf} faces > {limits.max_faces} ({how})")
    if nv is not None and nv > limits.max_vertices:
        raise ShapeError("too_large", path, f"{nv} vertices > {limits.max_vertices} ({how})")


def _check_gltf_buffers(path: Path, tree: dict, assets: AssetResolver) -> None:
    """A glTF buffer URI that would be refused -> ShapeError('refused'); it is never opened.
    (A missing buffer is left to the reader: `unreadable`.)"""
    buffers = tree.get("buffers")
    for i, b in enumerate(buffers if isinstance(buffers, list) else []):
        uri = b.get("uri") if isinstance(b, dict) else None
        if not isinstance(uri, str) or uri.startswith("data:"):
            continue
        found = assets.resolve(unquote(uri), path.parent, "buffer", quiet=True)
        if found is None and assets.refused:
            raise ShapeError("refused", path, f"buffer {i} URI {quote_ref(uri)} lies outside the "
                             f"model folder or is an absolute path; not opened")


def load_shape(path: str | Path, *, limits: IngestLimits | None = None,
               config: IngestConfig | None = None) -> Shape:
    """Read, clean and normalise one mesh file (OBJ, GLB, GLTF, PLY, OFF, STL).

    Raises ShapeError (missing_mesh, not_a_file, unreadable, unsupported, empty, no_faces,
    non_finite, degenerate, too_large, refused) for bad input, never another exception type.
    Only regular files are opened (a FIFO or /dev/zero behind the name: `not_a_file`), and
    face / vertex counts are checked against `limits` before the mesh is parsed.
    """
    limits = limits or IngestLimits()
    cfg = config or IngestConfig()
    path = Path(path)
    try:
        st = path.stat()
    except FileNotFoundError:
        raise ShapeError("missing_mesh", path, "no such file") from None
    except OSError as exc:
        raise ShapeError("unreadable", path, str(exc)) from None
    if stat.S_ISDIR(st.st_mode):
        raise ShapeError("missing_mesh", path, "a folder, not a mesh file")
    if not stat.S_ISREG(st.st_mode):
        raise ShapeError("not_a_file", path, f"a {file_kind(st.st_mode)}, not a regular file")
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise ShapeError("unsupported", path, f"extension {suffix or '(none)'!r}; expected one "
                         f"of {', '.join(MESH_SUFFIXES)}")
    if st.st_size == 0:
        raise ShapeError("empty", path, "zero-byte file")
    if st.st_size > limits.max_bytes:
        raise ShapeError("too_large", path, f"{st.st_size} bytes > {limits.max_bytes}")
    try:
        data = read_regular(path, limits.max_bytes)
    except NotRegularFile as exc:  # swapped since the stat
        raise ShapeError("not_a_file", path, exc.strerror) from None
    except OSError as exc:
        raise ShapeError("too_large" if exc.errno == errno.EFBIG else "unreadable", path,
                         exc.strerror or str(exc)) from None

    try:
        return _build(path, data, suffix, limits, cfg)
    except ShapeError:
        raise
    except MemoryError:
        # under the worker's address-space limit: the mesh needs more memory than a worker has
        raise ShapeError("too_large", path, "out of memory while reading it (the worker's "
                         "memory limit, --worker-memory)") from None
    except (ValueError, IndexError, TypeError, OverflowError, KeyError) as exc:
        # a corner of a format the readers did not anticipate: still a bad input, not a crash
        raise ShapeError("unreadable", path, safe_message(exc)) from None


def _build(path: Path, data: bytes, suffix: str, limits: IngestLimits,
           cfg: IngestConfig) -> Shape:
    warnings: list[str] = []
    assets = AssetResolver(path, warnings, limits.max_bytes)
    tree = _gltf_json(data, suffix) if suffix in (".glb", ".gltf") else None
    _check_limits(path, *count_elements(path, data, suffix, tree), limits,
                  "counted before reading")
    if tree is not None:
        _check_gltf_buffers(path, tree, assets)
    reader = {".obj": _read_obj, ".off": _read_off}.get(suffix, _read_trimesh)
    raw = reader(path, data, assets, cfg, warnings)
    if len(raw.faces) > limits.max_faces:
        raise ShapeError("too_large", path, f"{len(raw.faces)} faces > {limits.max_faces}")
    if len(raw.vertices) > limits.max_vertices:
        raise ShapeError("too_large", path,
                         f"{len(raw.vertices)} vertices > {limits.max_vertices}")

    clean = clean_mesh(raw.vertices, raw.faces, degenerate_area=cfg.degenerate_area, path=path)
    transform = normalise_transform(clean.vertices, cfg.half_extent, path)
    vertices = clean.vertices @ transform[:3, :3].T + transform[:3, 3]
    keep = clean.face_index
    used_mats, fm = np.unique(raw.face_materials[keep], return_inverse=True)
    fm = fm.reshape(-1).astype(np.int64)
    materials = [raw.materials[i] for i in used_mats]
    corner_uvs = None if raw.corner_uvs is None else raw.corner_uvs[keep]
    # textures are decoded (uint8, within the budget) only for materials whose kept faces
    # have UVs: the only ones color_at can look up
    looked_up = set()
    if corner_uvs is not None:
        looked_up = set(np.unique(fm[np.isfinite(corner_uvs).all(axis=2).any(axis=1)]).tolist())
    decode_textures([m for i, m in enumerate(materials) if i in looked_up], assets, cfg,
                    warnings)
    for m in raw.materials:
        m.texture_source = None  # never decoded, never pickled
    return Shape(
        path=path,
        vertices=vertices,
        faces=clean.faces,
        transform=transform,
        face_materials=fm,
        materials=materials,
        corner_uvs=corner_uvs,
        corner_colors=None if raw.corner_colors is None else raw.corner_colors[keep],
        source_files=[path.absolute(), *[p for p in assets.read if p != path.absolute()]],
        warnings=warnings,
        stats=clean.stats,
    )


# ---------------------------------------------------------------------------- records
_PROBLEM_DETAIL = {"outside_source": "its real path lies outside the source tree (a symlink); "
                                     "discover with follow_symlinks=True to allow it",
                   "not_a_file": "not a regular file (FIFO, device, socket, ...); never opened",
                   "bad_name": "its split in the split CSV is not a valid split name (one path "
                               "component; not splits.json, grid.npz or *.npy)"}


def load_record(record: ShapeRecord, *, limits: IngestLimits | None = None,
                config: IngestConfig | None = None) -> Shape:
    """load_shape for a record; a model folder without its mesh -> ShapeError('missing_mesh');
    a record discovery refused -> ShapeError(record.problem). The mesh path is checked again
    (outside the root, not a regular file) in case the tree changed since discovery."""
    if record.problem is not None:
        where = record.problem_path or record.folder or record.root / record.key
        raise ShapeError(record.problem, where, _PROBLEM_DETAIL.get(record.problem, ""))
    if record.path is None:
        folder = record.folder or record.root / record.key
        raise ShapeError("missing_mesh", folder, "model folder has no mesh file")
    bad = mesh_refusal(record.path, os.path.realpath(record.root), record.follow_symlinks)
    if bad is not None:
        raise ShapeError(bad[0], record.path, bad[1])
    return load_shape(record.path, limits=limits, config=config)
