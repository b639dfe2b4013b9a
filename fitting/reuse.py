"""Stage 2's per-iteration cost bounded on large surfaces: the ray-cast BVH and the marched
mesh's AABB tree are rebuilt only when the surface has moved.

In stage 2 the SDF is fixed to its sign, so every iteration marches the same faces and only the
vertices move (by Adam steps of a few hundredths of h). Rebuilding Mitsuba's BVH (Embree, high
quality: ~2 us per face on one core) and libigl's tree of the marched mesh (for the exact
surface loss, ~1.5 us per face) every iteration is then the one cost that grows with the
surface's area. `GeometryReuse` keeps both from the last rebuild while the topology is the same
and no vertex has moved more than `tol` since; the hits' triangle ids (and the surface loss's
closest triangles) come from that state, every position, depth, normal and colour from the
current one. A rebuild is forced at checkpoint iterations, so a resumed fit repeats an
uninterrupted one exactly.

Shapes whose marched mesh has fewer than `min_faces` faces rebuild every iteration, exactly as
before this existed.
"""
from __future__ import annotations

import numpy as np
import torch

from tetrapipe.pipeline.surface_metrics import TriangleIndex


class GeometryReuse:
    """min_faces: reuse only from this many marched faces (0: never); tol: the largest vertex
    motion since the last rebuild, in world units, that still reuses it."""

    def __init__(self, min_faces: int, tol: float):
        self.min_faces, self.tol = int(min_faces), float(tol)
        self.rebuilds = self.reuses = 0
        self.reset()

    def reset(self) -> None:
        """Forget the kept state: the next `due` rebuilds (a rollback, a stage switch)."""
        self._verts = self._faces = None
        self._index = None

    def active(self, faces: torch.Tensor) -> bool:
        return 0 < self.min_faces <= faces.shape[0]

    def due(self, verts: torch.Tensor, faces: torch.Tensor, force: bool = False) -> bool:
        """Whether this iteration rebuilds (and keeps `verts` as the new state). verts (V, 3)
        and faces (F, 3): the iteration's marched mesh."""
        v = verts.detach()
        if not force and self._faces is not None and self._faces.shape == faces.shape \
                and torch.equal(self._faces, faces) \
                and float((v - self._verts).abs().max()) <= self.tol:
            self.reuses += 1
            return False
        self._verts, self._faces, self._index = v.clone(), faces.clone(), None
        self.rebuilds += 1
        return True

    def mesh_index(self) -> TriangleIndex | None:
        """The kept state's AABB tree (built on first use after a rebuild); None when nothing
        is kept (the caller then queries the current mesh)."""
        if self._faces is None:
            return None
        if self._index is None:
            self._index = TriangleIndex(self._verts.double().cpu().numpy(),
                                        self._faces.cpu().numpy().astype(np.int64))
        return self._index
