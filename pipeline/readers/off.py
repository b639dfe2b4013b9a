"""OFF files (with vertex or face colours) -> a RawMesh; the text is parsed by
tetrapipe.pipeline.obj.parse_off."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from tetrapipe.pipeline.errors import ShapeError
from tetrapipe.pipeline.obj import ObjSyntaxError, decode_text, parse_off
from tetrapipe.pipeline.readers.base import AssetResolver, IngestConfig, Material, RawMesh, as_kd


def read_off(path: Path, data: bytes, assets: AssetResolver, cfg: IngestConfig,
              warnings: list[str]) -> RawMesh:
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
        materials = [Material("(default)", white if has_vc else as_kd(None, cfg.fallback_color))]
        fmat = np.zeros(len(off.faces), np.int64)
    colors = off.vertex_colors[off.faces].astype(np.float32) if has_vc else None
    return RawMesh(off.vertices, off.faces, fmat, materials, None, colors)
