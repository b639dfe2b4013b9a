"""Meshes from grid channels: one sample's (N, 7) raw channels -> coloured triangle mesh,
extracted exactly as the fit's records are (colour-carrying marching tets on the deformed
grid, the SDF's sign only)."""
from __future__ import annotations

import numpy as np
import torch

from tetrapipe.pipeline.grid import TetGrid
from tetrapipe.pipeline.marching import marching_tets


def extract_mesh(raw: np.ndarray, grid: TetGrid) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mesh of one sample's raw channels, as records are made.

    raw (N, 7) float: sdf, deform (units of h), colour; grid: its `TetGrid`. Returns verts
    (M, 3) float32 (grid vertex + deform * h, interpolated at the sign crossings),
    faces (F, 3) int64, colours (M, 3) float32 in [0, 1].
    """
    raw = torch.as_tensor(np.asarray(raw, np.float32))
    pos = torch.from_numpy(grid.vertices.astype(np.float32)) + raw[:, 1:4] * float(grid.spacing)
    sign = torch.where(raw[:, 0] < 0, -1.0, 1.0)
    tets = torch.from_numpy(np.ascontiguousarray(grid.tets, np.int64))
    v, f, c = marching_tets(pos, tets, sign, features=raw[:, 4:7].clamp(0.0, 1.0))
    return v.numpy().astype(np.float32), f.numpy().astype(np.int64), c.numpy().astype(np.float32)
