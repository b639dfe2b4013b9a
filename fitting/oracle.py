"""The direct baseline ("oracle"): the GT's signed distance sampled at the undeformed grid
vertices (sign from the generalised winding number, so open meshes work too) + marching tets.
Every fit reports its metrics next to this baseline's."""
from __future__ import annotations

import numpy as np
import torch

from tetrapipe.pipeline.grid import TetGrid
from tetrapipe.pipeline.marching import marching_tets
from tetrapipe.pipeline.sdf import signed_distance


def oracle_sdf(shape, grid: TetGrid) -> np.ndarray:
    """(N,) float32 signed distance of the GT at the grid vertices (negative inside)."""
    return signed_distance(shape.vertices, shape.faces, grid.vertices).astype(np.float32)


def oracle_mesh(shape, grid: TetGrid, sdf: np.ndarray | None = None):
    """Marched oracle surface: (verts (M,3) float32, faces (F,3) int64, colors (M,3) float32).

    Colours are the GT surface colour at the grid vertices' nearest surface points,
    interpolated along the crossing edges like positions."""
    sdf = oracle_sdf(shape, grid) if sdf is None else sdf
    col = np.asarray(shape.color_at_points(grid.vertices), np.float32)
    with torch.no_grad():
        v, f, c = marching_tets(torch.from_numpy(np.asarray(grid.vertices, np.float32)),
                                torch.from_numpy(np.asarray(grid.tets, np.int64)),
                                torch.from_numpy(sdf), torch.from_numpy(col))
    return v.numpy(), f.numpy().astype(np.int64), c.numpy()
