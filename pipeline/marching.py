"""Differentiable marching tetrahedra with per-vertex features.

A tet grid with a signed distance value per vertex (inside = negative) is turned into a
triangle mesh: one output vertex per grid edge whose end points have different signs, placed
by linear interpolation of the SDF, and one or two triangles per crossing tet. For a crossing
edge (a, b) the vertex is

    v_ab = (v_a s_b - v_b s_a) / (s_b - s_a)

and every per-vertex feature (colour, ...) is interpolated with the same two weights, so
gradients reach the (deformed) grid positions, the SDF and the features.

Sign rule: a vertex is inside iff ``sdf < 0``; an exact zero counts as outside (the result
is the limit of nudging zeros to +0). On a crossing edge one end is strictly negative and the
other >= 0, so ``|s_b - s_a| >= max(|s_a|, |s_b|) > 0``: no division by zero can happen, and
a zero end puts the output vertex exactly on that grid vertex. The SDF gradient scales as
``1 / |s_b - s_a|``, the true derivative: large where both ends are near zero.

Orientation: tets must be positively oriented (det[v1-v0, v2-v0, v3-v0] > 0, as
`tetrapipe.pipeline.grid.make_grid` builds them); faces are then wound counter-clockwise seen from
outside (normals point from negative to positive SDF).

Cost: the per-grid index structures (edge table, tet -> edge map, case tables) are built once
per `MarchingTets`; a call does sign tests without autograd, then gathers and interpolates
only the crossing edges and triangulates only the crossing tets.
"""
from __future__ import annotations

import threading
import weakref
from dataclasses import dataclass

import numpy as np
import torch

#: Local edges of a tet, in the order `TetGrid.tet_edges` uses.
LOCAL_EDGES = ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))


def _build_case_tables() -> tuple[np.ndarray, np.ndarray]:
    """Triangle table for the 16 inside/outside cases of a positively oriented tet.

    Case index: bit i set iff local vertex i is inside. Returns ``(16, 2, 3) int64`` local
    edge indices per triangle (-1 = no triangle) and ``(16,) int64`` triangle counts. The
    winding is derived geometrically on the unit corner tet (positively oriented), so it
    holds for every positively oriented tet: orientation is invariant under the
    orientation-preserving affine map between them.
    """
    corners = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=np.float64)
    mids = corners[np.array(LOCAL_EDGES)].mean(axis=1)  # (6, 3) edge midpoints
    edge_id = {e: k for k, e in enumerate(LOCAL_EDGES)}

    def eid(i: int, j: int) -> int:
        return edge_id[(min(i, j), max(i, j))]

    table = np.full((16, 2, 3), -1, dtype=np.int64)
    count = np.zeros(16, dtype=np.int64)
    for case in range(16):
        inside = [i for i in range(4) if case >> i & 1]
        outside = [i for i in range(4) if not case >> i & 1]
        if len(inside) in (0, 4):
            continue
        if len(inside) == 2:
            (a, b), (c, d) = inside, outside
            quad = [eid(a, c), eid(a, d), eid(b, d), eid(b, c)]  # cyclic around the quad
            tris = [quad[:3], [quad[0], quad[2], quad[3]]]
        else:
            lone = inside if len(inside) == 1 else outside
            rest = [i for i in range(4) if i != lone[0]]
            tris = [[eid(lone[0], o) for o in rest]]
        # The midpoint plane separates inside from outside corners, so the centroid
        # difference has a positive component along the outward normal.
        outward = corners[outside].mean(axis=0) - corners[inside].mean(axis=0)
        for k, tri in enumerate(tris):
            p = mids[tri]
            if np.cross(p[1] - p[0], p[2] - p[0]) @ outward < 0:
                tri = [tri[0], tri[2], tri[1]]
            table[case, k] = tri
        count[case] = len(tris)
    return table, count


TRIANGLE_TABLE, TRIANGLE_COUNT = _build_case_tables()

#: (16, 6) bool: which local edges have ends of different sign in each case.
CUT_EDGES = np.array(
    [[(case >> i & 1) != (case >> j & 1) for i, j in LOCAL_EDGES] for case in range(16)]
)


def tet_edge_table(tets: torch.Tensor | np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    """Unique edges of a tet mesh and each tet's local edges as indices into them.

    tets: (T, 4) integer. Returns ``edges`` (E, 2) int64, rows sorted (a < b) and unique,
    lexicographically ordered, and ``tet_edges`` (T, 6) int64 in `LOCAL_EDGES` order.
    """
    tets = torch.as_tensor(tets).long()
    pairs = tets[:, torch.tensor(LOCAL_EDGES, device=tets.device)]  # (T, 6, 2)
    lo, hi = pairs.min(dim=2).values, pairs.max(dim=2).values
    n = int(tets.max()) + 1 if tets.numel() else 1
    keys, inverse = torch.unique(lo * n + hi, sorted=True, return_inverse=True)
    edges = torch.stack([keys // n, keys % n], dim=1)
    return edges, inverse.view(-1, 6)


@dataclass(frozen=True)
class Surface:
    """Marching tets output with provenance.

    verts (M, 3), faces (F, 3) int64, feats (M, C) or None; vert_edges (M,) int64: the grid
    edge (index into `MarchingTets.edges`) each vertex lies on, which is also the list of
    sign-crossing edges, ascending; face_tets (F,) int64: the tet each face was cut from.
    """

    verts: torch.Tensor
    faces: torch.Tensor
    feats: torch.Tensor | None
    vert_edges: torch.Tensor
    face_tets: torch.Tensor


class MarchingTets:
    """Marching tets on one fixed tet connectivity; build once, call every iteration.

    tets: (T, 4) integer, positively oriented. edges (E, 2) / tet_edges (T, 6): optional
    precomputed edge table (e.g. a `TetGrid`'s); it is checked against tets once. device:
    where the index tables live (default: tets' device).
    """

    def __init__(
        self,
        tets: torch.Tensor | np.ndarray,
        edges: torch.Tensor | np.ndarray | None = None,
        tet_edges: torch.Tensor | np.ndarray | None = None,
        device: torch.device | str | None = None,
    ):
        tets = torch.as_tensor(tets)
        device = torch.device(device) if device is not None else tets.device
        tets = tets.to(device=device, dtype=torch.long).contiguous()
        if tets.ndim != 2 or tets.shape[1] != 4:
            raise ValueError(f"tets must be (T, 4), got {tuple(tets.shape)}")
        if tets.numel() and int(tets.min()) < 0:
            raise ValueError("tets has negative vertex indices")
        if (edges is None) != (tet_edges is None):
            raise ValueError("give both edges and tet_edges, or neither")
        if edges is None:
            edges, tet_edges = tet_edge_table(tets)
        else:
            edges = torch.as_tensor(edges).to(device=device, dtype=torch.long).contiguous()
            tet_edges = torch.as_tensor(tet_edges).to(device=device, dtype=torch.long).contiguous()
            self._check_edge_table(tets, edges, tet_edges)
        self.tets = tets
        self.edges = edges
        self.tet_edges = tet_edges
        self.num_vertices = int(tets.max()) + 1 if tets.numel() else 0
        self.device = device
        self._triangles = torch.as_tensor(TRIANGLE_TABLE, device=device)  # (16, 2, 3)
        self._counts = torch.as_tensor(TRIANGLE_COUNT, device=device)  # (16,)
        self._cut_edges = torch.as_tensor(CUT_EDGES, device=device)  # (16, 6)
        self._bit_weights = torch.tensor([1, 2, 4, 8], device=device)
        self._slot = torch.arange(2, device=device)
        self._tets_flat = tets.view(-1)

    @classmethod
    def from_grid(cls, grid, device: torch.device | str | None = None) -> "MarchingTets":
        """From a `tetrapipe.pipeline.grid.TetGrid` (uses its edges / tet_edges, no rebuild)."""
        return cls(grid.tets, grid.edges, grid.tet_edges, device=device)

    @staticmethod
    def _check_edge_table(tets: torch.Tensor, edges: torch.Tensor, tet_edges: torch.Tensor):
        if edges.ndim != 2 or edges.shape[1] != 2 or tet_edges.shape != (tets.shape[0], 6):
            raise ValueError(
                f"edge table shapes {tuple(edges.shape)}, {tuple(tet_edges.shape)} "
                f"do not fit tets {tuple(tets.shape)}"
            )
        if tets.shape[0] == 0:
            return
        if int(tet_edges.min()) < 0 or int(tet_edges.max()) >= edges.shape[0]:
            raise ValueError("tet_edges indexes outside edges")
        pairs = tets[:, torch.tensor(LOCAL_EDGES, device=tets.device)]  # (T, 6, 2)
        want = torch.stack([pairs.min(dim=2).values, pairs.max(dim=2).values], dim=2)
        if not torch.equal(edges[tet_edges], want):
            raise ValueError("edges / tet_edges do not match tets (rows must be sorted a < b)")

    def _check_inputs(self, vertices: torch.Tensor, sdf: torch.Tensor, features):
        n = vertices.shape[0]
        if vertices.ndim != 2 or vertices.shape[1] != 3:
            raise ValueError(f"vertices must be (N, 3), got {tuple(vertices.shape)}")
        if sdf.shape != (n,):
            raise ValueError(f"sdf must be ({n},), got {tuple(sdf.shape)}")
        if n < self.num_vertices:
            raise ValueError(f"tets index {self.num_vertices} vertices, got {n}")
        if features is not None and (features.ndim != 2 or features.shape[0] != n):
            raise ValueError(f"features must be ({n}, C), got {tuple(features.shape)}")
        for name, x in (("vertices", vertices), ("sdf", sdf), ("features", features)):
            if x is not None and x.device != self.device:
                raise ValueError(f"{name} on {x.device}, index tables on {self.device}")
        if not bool(torch.isfinite(sdf.detach()).all()):
            raise ValueError("sdf has NaN or inf values")

    def extract(
        self,
        vertices: torch.Tensor,
        sdf: torch.Tensor,
        features: torch.Tensor | None = None,
    ) -> Surface:
        """Surface of the zero level set, with provenance (see `Surface`).

        vertices (N, 3) float (may be deformed and require grad), sdf (N,) float,
        features (N, C) float or None.
        """
        self._check_inputs(vertices, sdf, features)
        with torch.no_grad():
            inside = (sdf.detach() < 0).to(torch.uint8)  # exact zero counts as outside
            corner = inside.index_select(0, self._tets_flat)  # (4T,) uint8
            # One int32 word per tet: 0 = all outside, 0x01010101 = all inside (byte
            # palindromes, so endianness does not matter); anything else crosses.
            word = corner.view(torch.int32)
            tet_idx = ((word != 0) & (word != 0x01010101)).nonzero().squeeze(1)  # (Tc,)
            # Case code (bit i set iff local vertex i inside), for crossing tets only.
            code = corner.view(-1, 4).index_select(0, tet_idx).long()
            code = (code * self._bit_weights).sum(dim=1)  # (Tc,) int64

            # Crossing edges of crossing tets, welded through a per-edge mark.
            tet_edges = self.tet_edges.index_select(0, tet_idx)  # (Tc, 6)
            cut = self._cut_edges.index_select(0, code).view(-1)  # (6 Tc,) bool
            mark = torch.zeros(self.edges.shape[0], dtype=torch.bool, device=self.device)
            mark.index_fill_(0, tet_edges.view(-1)[cut], True)
            vert_edges = mark.nonzero().squeeze(1)  # (M,) ascending
            edge_to_vert = torch.empty(self.edges.shape[0], dtype=torch.long, device=self.device)
            edge_to_vert.index_copy_(
                0, vert_edges, torch.arange(vert_edges.shape[0], device=self.device)
            )

            # Faces: two triangle slots per crossing tet, the second used by 2-2 cases only.
            keep = (self._slot < self._counts.index_select(0, code)[:, None]).view(-1)
            local = self._triangles.index_select(0, code).view(-1, 3)[keep]  # (F, 3)
            owner = torch.arange(tet_idx.shape[0], device=self.device).repeat_interleave(2)[keep]
            grid_edge = tet_edges.view(-1).index_select(0, (owner[:, None] * 6 + local).view(-1))
            faces = edge_to_vert.index_select(0, grid_edge).view(-1, 3)
            face_tets = tet_idx.index_select(0, owner)

            ends = self.edges.index_select(0, vert_edges).view(-1)  # (2M,) interleaved a, b

        # Differentiable part: only the M crossing edges.
        s = sdf.index_select(0, ends).view(-1, 2)
        s_a, s_b = s[:, 0], s[:, 1]
        denom = s_b - s_a  # never 0: one end < 0, the other >= 0
        weights = torch.stack([s_b / denom, -s_a / denom], dim=1).unsqueeze(2)  # (M, 2, 1)
        verts = (vertices.index_select(0, ends).view(-1, 2, 3) * weights).sum(dim=1)
        feats = None
        if features is not None:
            c = features.shape[1]
            feats = (features.index_select(0, ends).view(-1, 2, c) * weights).sum(dim=1)
        return Surface(verts, faces, feats, vert_edges, face_tets)

    def __call__(
        self,
        vertices: torch.Tensor,
        sdf: torch.Tensor,
        features: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """(verts (M, 3), faces (F, 3) int64, feats (M, C) or None); see `extract`."""
        out = self.extract(vertices, sdf, features)
        return out.verts, out.faces, out.feats


class _Cache:
    """Small LRU of `MarchingTets` keyed on tets content.

    A hit needs the very same tets tensor with an unchanged version counter (in-place edits
    bump it), or equal content (one O(T) comparison, far cheaper than a rebuild). The
    cached copy is private, so later edits to the caller's array cannot alias it.
    """

    def __init__(self, size: int = 4):
        self.size = size
        self._entries: list[tuple[weakref.ref | None, int, MarchingTets]] = []
        self._lock = threading.Lock()

    def get(self, tets: torch.Tensor | np.ndarray, device: torch.device) -> MarchingTets:
        is_tensor = isinstance(tets, torch.Tensor)
        version = tets._version if is_tensor else -1
        with self._lock:
            for k, (ref, ver, mt) in enumerate(self._entries):
                if mt.device != device or tuple(mt.tets.shape) != tuple(tets.shape):
                    continue
                if is_tensor and ref is not None and ref() is tets and ver == version:
                    return self._touch(k)
            as_long = torch.as_tensor(tets).to(device=device, dtype=torch.long)
            for k, (ref, ver, mt) in enumerate(self._entries):
                if mt.device == device and mt.tets.shape == as_long.shape and torch.equal(
                    mt.tets, as_long
                ):
                    self._entries[k] = (self._ref(tets), version, mt)
                    return self._touch(k)
            # Clone: the caller may edit its tets in place later.
            mt = MarchingTets(as_long.clone(), device=device)
            self._entries.insert(0, (self._ref(tets), version, mt))
            del self._entries[self.size :]
            return mt

    def _touch(self, k: int) -> MarchingTets:
        entry = self._entries.pop(k)
        self._entries.insert(0, entry)
        return entry[2]

    @staticmethod
    def _ref(tets) -> weakref.ref | None:
        try:
            return weakref.ref(tets)
        except TypeError:  # e.g. a list of lists
            return None

    def clear(self):
        with self._lock:
            self._entries.clear()


_CACHE = _Cache()


def clear_cache() -> None:
    """Drop the index tables `marching_tets` keeps (up to 4 grids; ~150 MB at R=128)."""
    _CACHE.clear()


def marching_tets(
    vertices: torch.Tensor,
    tets: torch.Tensor | np.ndarray,
    sdf: torch.Tensor,
    features: torch.Tensor | None = None,
    *,
    return_indices: bool = False,
):
    """Marching tets; index tables are cached per tets content (see `MarchingTets`).

    vertices (N, 3) float, tets (T, 4) integer (positively oriented), sdf (N,) float,
    features (N, C) float or None. Returns (verts (M, 3), faces (F, 3) int64, feats (M, C)
    or None); with return_indices also vert_edges (M,) (edge index into
    `tet_edge_table(tets)[0]`) and face_tets (F,).
    """
    mt = _CACHE.get(tets, vertices.device)
    out = mt.extract(vertices, sdf, features)
    if return_indices:
        return out.verts, out.faces, out.feats, out.vert_edges, out.face_tets
    return out.verts, out.faces, out.feats
