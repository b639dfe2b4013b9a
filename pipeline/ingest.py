"""Mesh ingestion: any OBJ/GLB/GLTF/PLY/OFF/STL -> a clean, normalised `Shape` with colour.

`load_shape(path)` reads the mesh and every asset it references (MTL, textures, glTF buffers),
cleans it (merge exactly coincident vertices, drop zero-area and duplicate faces and unused
vertices; inner parts and open surfaces are kept: they are data), and maps it into the
normalised frame (bounding box centred, longest side spanning [-0.95, 0.95]).

The readers, one module per format, are in tetrapipe.pipeline.readers (`READERS` picks one
by suffix); this module counts, dispatches, cleans, normalises and decodes the textures used.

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
import importlib
import math
import os
import stat
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tetrapipe.pipeline.errors import ShapeError
from tetrapipe.pipeline.formats import MESH_SUFFIXES
from tetrapipe.pipeline.obj import quote_ref
from tetrapipe.pipeline.readers.base import (
    AssetResolver,
    IngestConfig,
    IngestLimits,
    Material,
    RawMesh,
    check_gltf_buffers,
    check_limits,
    model_root,
)
from tetrapipe.pipeline.readers.counts import count_elements, gltf_json
from tetrapipe.pipeline.shapenet import ShapeRecord, mesh_refusal
from tetrapipe.pipeline.store import NotRegularFile, file_kind, hash_source_file, read_regular
from tetrapipe.pipeline.texture import (
    SurfaceIndex,
    barycentric,
    decode_uint8,
    open_image,
    safe_message,
    sample_bilinear,
)

#: the reader of each suffix (pipeline/readers/, one module per format), "module:function",
#: imported on first use (reader_for): trimesh's import costs ~0.7 s, which an OBJ, or a file
#: refused by its counts, never pays. Every reader is
#: ``read(path, data, assets, cfg, warnings) -> RawMesh``
_TRIMESH_READER = "tetrapipe.pipeline.readers.trimesh_formats:read_trimesh"
READERS = {".obj": "tetrapipe.pipeline.readers.obj:read_obj",
           ".off": "tetrapipe.pipeline.readers.off:read_off",
           ".glb": _TRIMESH_READER, ".gltf": _TRIMESH_READER, ".ply": _TRIMESH_READER,
           ".stl": _TRIMESH_READER}


def reader_for(suffix: str):
    """The reader function of a mesh suffix (READERS; KeyError for an unknown one)."""
    module, name = READERS[suffix].split(":")
    return getattr(importlib.import_module(module), name)

# the names this module has always offered, wherever they live now
__all__ = ["AssetResolver", "CleanMesh", "IngestConfig", "IngestLimits", "Material", "READERS",
           "RawMesh", "reader_for", "Shape", "clean_mesh", "count_elements", "decode_textures", "load_record",
           "load_shape", "model_root", "normalise_transform"]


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
        import trimesh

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


# ---------------------------------------------------------------- textures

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


# ---------------------------------------------------------------- reading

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
    tree = gltf_json(data, suffix) if suffix in (".glb", ".gltf") else None
    check_limits(path, *count_elements(path, data, suffix, tree), limits,
                  "counted before reading")
    if tree is not None:
        check_gltf_buffers(path, tree, assets)
    reader = reader_for(suffix)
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
