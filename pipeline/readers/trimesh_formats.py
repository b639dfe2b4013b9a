"""GLB / glTF, PLY and STL through trimesh -> a RawMesh: the scene graph walked instance by
instance, materials (PBR base colour and texture, simple diffuse), UVs, vertex and face
colours; trimesh reads referenced files through AssetResolver only."""
from __future__ import annotations

import io
from pathlib import Path
from urllib.parse import unquote

import numpy as np
import trimesh
from trimesh.visual.material import PBRMaterial, SimpleMaterial

from tetrapipe.pipeline.errors import ShapeError
from tetrapipe.pipeline.readers.base import AssetResolver, IngestConfig, Material, RawMesh, as_kd
from tetrapipe.pipeline.texture import safe_message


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
    kd = as_kd(np.clip(kd, 0.0, 1.0) if kd is not None else None, (1.0, 1.0, 1.0)
             if multiply or img is not None else cfg.fallback_color)
    return kd, img, (kd.copy() if multiply and img is not None else None)


def _unit_colors(colors) -> np.ndarray:
    """(N, 3 or 4) uint8 / uint16 / float colours -> (N, 3) float32 in [0, 1]."""
    c = np.asarray(colors)
    if c.ndim != 2 or c.shape[1] < 3:
        raise ValueError(f"colours of shape {c.shape}")
    scale = float(np.iinfo(c.dtype).max) if c.dtype.kind in "ui" else 1.0
    return np.clip(c[:, :3].astype(np.float32) / scale, 0.0, 1.0)


def read_trimesh(path: Path, data: bytes, assets: AssetResolver, cfg: IngestConfig,
                 warnings: list[str]) -> RawMesh:
    """A GLB / glTF / PLY / STL file's bytes -> RawMesh: every triangle mesh instance of the
    scene in world coordinates, one material per instance (per distinct face colour for face
    colours). Raises ShapeError unreadable / empty / no_faces."""
    suffix = path.suffix.lower()
    if suffix == ".stl":
        _check_stl(path, data)
    geoms = _scene_geometry(path, data, suffix, assets)
    verts, faces, fmat, uvs, cols, materials = [], [], [], [], [], []
    any_uv = any_col = False
    offset = 0
    for gi, (g, matrix) in enumerate(geoms):
        v, f, face_m, uv_c, col_c, has_uv, has_col = _instance(path, gi, g, matrix, materials,
                                                               cfg, warnings)
        any_uv |= has_uv
        any_col |= has_col
        verts.append(v)
        faces.append(f + offset)
        fmat.append(face_m)
        uvs.append(uv_c)
        cols.append(col_c)
        offset += len(v)
    return RawMesh(np.concatenate(verts), np.concatenate(faces), np.concatenate(fmat),
                   materials, np.concatenate(uvs) if any_uv else None,
                   np.concatenate(cols) if any_col else None)


def _scene_geometry(path: Path, data: bytes, suffix: str, assets: AssetResolver) -> list:
    """[(trimesh.Trimesh with faces, (4, 4) float64 world matrix)] per instance of the scene."""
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
    return geoms


def _instance(path: Path, gi: int, g, matrix: np.ndarray, materials: list[Material],
              cfg: IngestConfig, warnings: list[str]):
    """Instance gi's (vertices (n, 3) world, faces (m, 3), face materials (m,), corner UVs
    (m, 3, 2), corner colours (m, 3, 3), whether it has UVs, whether it has colours); its
    materials are appended to `materials`."""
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
    has_uv = has_col = False
    if kind == "texture":
        try:
            kd, img, factor = _material_from_trimesh(vis.material, f"geometry{gi}", cfg)
        except Exception as exc:
            warnings.append(f"material of geometry {gi} unusable: {safe_message(exc)}")
            kd, img, factor = as_kd(None, cfg.fallback_color), None, None
        materials.append(Material(f"geometry{gi}", kd, texture_factor=factor,
                                  texture_source=img))
        uv = getattr(vis, "uv", None)
        if uv is not None and len(uv) == len(v):
            uv_c = np.asarray(uv, dtype=np.float32)[f]
            has_uv = True
        # glTF COLOR_0 next to a material: trimesh keeps it as a vertex attribute
        vc = getattr(vis, "vertex_attributes", {}).get("color")
        if vc is not None and len(vc) == len(v):
            col_c = _unit_colors(vc)[f]
            has_col = True
    elif kind == "vertex":
        col_c = _unit_colors(vis.vertex_colors)[f]
        has_col = True
        materials.append(Material(f"geometry{gi}", as_kd((1.0, 1.0, 1.0), None)))
    elif kind == "face":
        fc = np.asarray(vis.face_colors)[:, :3]
        uniq, inv = np.unique(fc, axis=0, return_inverse=True)
        materials.extend(Material(f"geometry{gi}/color{j}", (c / 255.0).astype(np.float32))
                         for j, c in enumerate(uniq))
        face_m = mid + inv.reshape(-1).astype(np.int64)
    else:
        materials.append(Material(f"geometry{gi}", as_kd(None, cfg.fallback_color)))
    return v, f, face_m, uv_c, col_c, has_uv, has_col
