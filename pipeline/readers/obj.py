"""Wavefront OBJ + MTL files -> a RawMesh (materials, textures to decode, UVs, vertex colours);
the text itself is parsed by tetrapipe.pipeline.obj."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from tetrapipe.pipeline.errors import ShapeError
from tetrapipe.pipeline.obj import (
    ObjData,
    ObjSyntaxError,
    decode_text,
    parse_mtl,
    parse_obj,
    quote_ref,
)
from tetrapipe.pipeline.readers.base import AssetResolver, IngestConfig, Material, RawMesh, as_kd


def read_obj(path: Path, data: bytes, assets: AssetResolver, cfg: IngestConfig,
             warnings: list[str]) -> RawMesh:
    """An OBJ file's bytes -> RawMesh: face group g + 1 is the material of `usemtl` name g
    (0 the default); textures are resolved, not decoded. Raises ShapeError unreadable /
    empty / no_faces; everything recoverable becomes a warning."""
    try:
        obj = parse_obj(decode_text(data))
    except ObjSyntaxError as exc:
        raise ShapeError("unreadable", path, str(exc)) from None
    _check_geometry(path, obj, warnings)
    mtl, n_read = _read_mtllibs(obj.mtllibs, path.parent, assets, warnings)
    has_vc = obj.vertex_colors is not None
    materials = _materials(obj, mtl, n_read, has_vc, assets, cfg, warnings)
    corner_colors = obj.vertex_colors[obj.faces].astype(np.float32) if has_vc else None
    return RawMesh(obj.vertices, obj.faces, obj.face_groups + 1, materials, _corner_uvs(obj),
                   corner_colors)


def _check_geometry(path: Path, obj: ObjData, warnings: list[str]) -> None:
    """The parser's warnings and counts as warnings; ShapeError without vertices or faces."""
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


def _read_mtllibs(mtllibs: list[str], base: Path, assets: AssetResolver, warnings: list[str]
                  ) -> tuple[dict, int]:
    """({material name: (MtlMaterial, its MTL's folder)}, MTL files read): every mtllib, the
    first definition of a name wins."""
    mtl: dict = {}
    n_read = 0
    for ref in mtllibs:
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
    return mtl, n_read


def _materials(obj: ObjData, mtl: dict, n_read: int, has_vc: bool, assets: AssetResolver,
               cfg: IngestConfig, warnings: list[str]) -> list[Material]:
    """[default, one Material per usemtl name in order]; an undefined name gets the default's
    colour (with a warning when an MTL was read)."""
    default = Material("(default)", as_kd((1.0, 1.0, 1.0) if has_vc else None, cfg.fallback_color))
    materials = [default]
    missing = []
    for name in obj.material_names:
        if name not in mtl:
            missing.append(name)
            materials.append(Material(name, default.kd.copy()))
            continue
        m, mdir = mtl[name]
        mat = Material(name, as_kd(m.kd, cfg.fallback_color), uv_scale=m.uv_scale,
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
    return materials


def _corner_uvs(obj: ObjData) -> np.ndarray | None:
    """(F, 3, 2) float32 UVs per face corner, NaN where a corner has none; None without UVs."""
    if not ((obj.face_uvs >= 0).any() and len(obj.uvs)):
        return None
    uv = obj.uvs[np.maximum(obj.face_uvs, 0)]
    uv[obj.face_uvs < 0] = np.nan
    uv[~np.isfinite(uv).all(axis=2)] = np.nan
    return uv.astype(np.float32)
