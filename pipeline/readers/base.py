"""What every mesh reader shares: the limits and options of ingest, the material and raw-mesh
types a reader returns, and the asset policy (`AssetResolver`: referenced files inside the
model's folder tree only; see tetrapipe.pipeline.ingest's docstring)."""
from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from urllib.parse import unquote

import numpy as np

from tetrapipe.pipeline.errors import ShapeError
from tetrapipe.pipeline.obj import quote_ref
from tetrapipe.pipeline.store import read_regular
from tetrapipe.pipeline.texture import MAX_DECODE_PIXELS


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


@dataclass
class RawMesh:
    """A mesh as read, before cleaning: original coordinates, per-face attributes."""

    vertices: np.ndarray                 # (N, 3) float64
    faces: np.ndarray                    # (F, 3) int64
    face_materials: np.ndarray           # (F,) int64
    materials: list[Material]
    corner_uvs: np.ndarray | None = None
    corner_colors: np.ndarray | None = None


def as_kd(rgb, fallback) -> np.ndarray:
    return np.asarray(fallback if rgb is None else rgb, dtype=np.float32).reshape(3)


def check_limits(path: Path, nv: int | None, nf: int | None, limits: IngestLimits,
                  how: str) -> None:
    """ShapeError('too_large') when a count (None: unknown) is over its limit; `how` says
    where the count came from."""
    if nf is not None and nf > limits.max_faces:
        raise ShapeError("too_large", path, f"{nf} faces > {limits.max_faces} ({how})")
    if nv is not None and nv > limits.max_vertices:
        raise ShapeError("too_large", path, f"{nv} vertices > {limits.max_vertices} ({how})")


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


def check_gltf_buffers(path: Path, tree: dict, assets: AssetResolver) -> None:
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
