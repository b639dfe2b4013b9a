"""Ground-truth target views: rendered once per shape, cached in the shape's work folder.

The cache key covers the shape's source (the sha256 of its files, or the fit's `source_hash`),
the cameras and the render settings, so a resumed fit reuses the views and a changed config or
source (another shape in the same work folder) renders new ones. Colours and normals are
stored as float16 (quantisation 1e-3, far below the fit's error), depth as float32 (metric).
"""
from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from tetrapipe.fitting.camera import Camera, rays
from tetrapipe.fitting.render import RenderConfig, Renderer, RenderOutput
from tetrapipe.pipeline import atomic

_FIELDS16 = ("color", "normal", "flat_normal")
_FIELDS32 = ("depth", "mask")

#: rays rendered at once when the targets are made (4 views at 256^2, 1 at 512^2)
TARGET_CHUNK_PIXELS = 1 << 18


@dataclass
class TargetViews:
    """Cached GT views: `views` (RenderOutput of B views as stored: colour and normals
    float16, prim_ids int32), cameras, ray directions (B,H,W,3)."""

    views: RenderOutput
    cameras: list[Camera]
    dirs: list[torch.Tensor]

    def select(self, idx: torch.Tensor) -> RenderOutput:
        """The views `idx` as the renderer makes them: float32, prim_ids int64."""
        v = self.views.index(idx)
        return RenderOutput(**{k: getattr(v, k).float() for k in _FIELDS16 + _FIELDS32},
                            prim_ids=v.prim_ids.long())


def _key(shape, cameras: list[Camera], config: RenderConfig, source_hash: str | None = None) -> str:
    h = hashlib.sha256()
    if source_hash is not None:
        h.update(f"source:{source_hash}".encode())
    else:
        h.update(json.dumps(shape.file_hashes(), sort_keys=True).encode())
    h.update(np.asarray(shape.transform, np.float64).tobytes())
    for c in cameras:
        h.update(repr(c.key()).encode())
    h.update(json.dumps({"resolution": config.resolution, "spp": config.spp}).encode())
    return h.hexdigest()[:20]


def _to_arrays(out: RenderOutput) -> dict[str, np.ndarray]:
    arrays = {k: getattr(out, k).numpy().astype(np.float16) for k in _FIELDS16}
    arrays.update({k: getattr(out, k).numpy().astype(np.float32) for k in _FIELDS32})
    arrays["prim_ids"] = out.prim_ids.numpy().astype(np.int32)
    return arrays


def _from_arrays(z) -> RenderOutput:
    kw = {k: torch.from_numpy(np.asarray(z[k]).astype(np.float16)) for k in _FIELDS16}
    kw.update({k: torch.from_numpy(np.asarray(z[k]).astype(np.float32)) for k in _FIELDS32})
    kw["prim_ids"] = torch.from_numpy(np.asarray(z["prim_ids"]).astype(np.int32))
    return RenderOutput(**kw)


def _load(path: Path, shape: tuple[int, ...]) -> RenderOutput | None:
    """The cached views if every array has the layout `shape` (B, 2, H, W) leads with, else
    None (a cache of other cameras, a corrupt or partial file: render again). The sizes are
    read from the zip's headers before anything is decompressed."""
    try:
        with np.load(path, allow_pickle=False) as z:
            for k in (*_FIELDS16, *_FIELDS32, "prim_ids"):
                with z.zip.open(f"{k}.npy") as fh:
                    fmt = np.lib.format
                    read = (fmt.read_array_header_1_0 if fmt.read_magic(fh) == (1, 0)
                            else fmt.read_array_header_2_0)
                    dims = read(fh)[0]
                if tuple(dims[:4]) != shape or len(dims) > 5 or np.prod(dims) > 16 * np.prod(shape):
                    return None
            return _from_arrays(z)
    except Exception:  # corrupt or partial cache: render again
        return None


def render_targets(shape, cameras: list[Camera], renderer: Renderer) -> dict[str, np.ndarray]:
    """The GT views of `cameras` as stored (`_to_arrays`), rendered a chunk of cameras at a
    time: each view's pixels are computed exactly as in one call over all of them."""
    res = renderer.config.resolution * math.isqrt(renderer.config.spp)
    step = max(1, TARGET_CHUNK_PIXELS // (res * res))
    parts = [_to_arrays(renderer.render_target(shape.vertices, shape.faces, shape.color_at,
                                               cameras[i:i + step]))
             for i in range(0, len(cameras), step)]
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def load_or_render_targets(shape, cameras: list[Camera], config: RenderConfig,
                           workdir: str | Path | None, renderer: Renderer | None = None,
                           source_hash: str | None = None) -> TargetViews:
    """Target views for `cameras`, from `workdir/targets_<key>.npz` when present.

    `source_hash` (tetrapipe.fitting.fit.shape_source_hash) keys the cache by the shape's source; without
    it the key hashes `shape.file_hashes()`."""
    renderer = renderer or Renderer(config)
    out = None
    path = None
    if workdir is not None:
        path = Path(workdir) / f"targets_{_key(shape, cameras, config, source_hash)}.npz"
        if path.exists():
            H = config.resolution
            out = _load(path, (len(cameras), 2, H, H))
    if out is None:
        arrays = render_targets(shape, cameras, renderer)
        if path is not None:
            atomic.save_npz(path, **arrays)
            for old in Path(workdir).glob("targets_*.npz"):   # another source's or config's
                if old != path:
                    old.unlink(missing_ok=True)
        # use the stored precision either way: a resumed fit sees the very same targets
        out = _from_arrays(arrays)
    dirs = [rays(c)[1].reshape(c.resolution, c.resolution, 3) for c in cameras]
    return TargetViews(out, list(cameras), dirs)
