"""Mesh files as stored: coloured PLY + GLB out, vertices and faces back in.

No normalisation either way: sampled meshes and fitted records share the dataset's frame,
so what is written is what is read. Colours are quantised by `tetrapipe.pipeline.store.quantize_colors`
(the one rule for PLY, GLB and previews).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

from tetrapipe.pipeline import atomic
from tetrapipe.pipeline.errors import ShapeError
from tetrapipe.pipeline.store import ply_bytes, quantize_colors


def glb_bytes(vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray) -> bytes:
    """Binary glTF of a mesh with RGBA8 vertex colours (COLOR_0).

    vertices (M, 3) float, faces (F, 3) int, colors (M, 3) float in [0, 1].
    """
    rgba = np.concatenate([quantize_colors(colors),
                           np.full((len(colors), 1), 255, np.uint8)], 1)
    mesh = trimesh.Trimesh(np.asarray(vertices, np.float64), np.asarray(faces, np.int64),
                           vertex_colors=rgba, process=False)
    return mesh.export(file_type="glb")


def write_mesh(stem: Path, vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray) -> dict:
    """STEM.ply + STEM.glb of one coloured mesh, atomically; returns {"ply", "glb"} paths.

    vertices (M, 3) float, faces (F, 3) int, colors (M, 3) float in [0, 1].
    """
    stem = Path(stem)
    ply, glb = stem.with_suffix(".ply"), stem.with_suffix(".glb")
    atomic.write_bytes(ply, ply_bytes(vertices, faces, colors))
    atomic.write_bytes(glb, glb_bytes(vertices, faces, colors))
    return {"ply": str(ply), "glb": str(glb)}


def read_mesh(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (V, 3) float64, faces (F, 3) int64) of a PLY / GLB / OBJ / OFF / STL file,
    as stored (no normalisation). Raises pipeline.errors.ShapeError naming the file when it
    cannot be read ("unreadable") or holds non-finite vertices ("non_finite")."""
    path = Path(path)
    try:
        m = trimesh.load(path, force="mesh", process=False)
    except Exception as exc:                   # trimesh raises many types for bad files
        raise ShapeError("unreadable", path, f"{type(exc).__name__}: {exc}") from None
    v = np.asarray(getattr(m, "vertices", np.zeros((0, 3))), np.float64).reshape(-1, 3)
    f = np.asarray(getattr(m, "faces", np.zeros((0, 3))), np.int64).reshape(-1, 3)
    if not np.isfinite(v).all():
        raise ShapeError("non_finite", path)
    return v, f
