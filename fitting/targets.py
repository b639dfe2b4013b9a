"""Ground-truth target views: rendered once per shape, cached in the shape's work folder.

The cache key covers the shape's source (the sha256 of its files, or the fit's `source_hash`),
the cameras and the render settings, so a resumed fit reuses the views and a changed config or
source (another shape in the same work folder) renders new ones. Colours and normals are
stored as float16 (quantisation 1e-3, far below the fit's error), depth as float32 (metric).
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from tetrapipe.fitting.camera import Camera, rays
from tetrapipe.fitting.render import RenderConfig, Renderer, RenderOutput
from tetrapipe.pipeline import atomic

_FIELDS16 = ("color", "normal", "flat_normal")
_FIELDS32 = ("depth", "mask")


@dataclass
class TargetViews:
    """Cached GT views: `views` (RenderOutput, B views), cameras, ray directions (B,H,W,3)."""

    views: RenderOutput
    cameras: list[Camera]
    dirs: list[torch.Tensor]

    def select(self, idx: torch.Tensor) -> RenderOutput:
        return self.views.index(idx)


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
    kw = {k: torch.from_numpy(np.asarray(z[k]).astype(np.float32)) for k in _FIELDS16 + _FIELDS32}
    kw["prim_ids"] = torch.from_numpy(np.asarray(z["prim_ids"]).astype(np.int64))
    return RenderOutput(**kw)


def _load(path: Path) -> RenderOutput | None:
    try:
        with np.load(path, allow_pickle=False) as z:
            return _from_arrays(z)
    except Exception:  # corrupt or partial cache: render again
        return None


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
            out = _load(path)
    if out is None:
        arrays = _to_arrays(renderer.render_target(shape.vertices, shape.faces, shape.color_at,
                                                   cameras))
        if path is not None:
            atomic.save_npz(path, **arrays)
            for old in Path(workdir).glob("targets_*.npz"):   # another source's or config's
                if old != path:
                    old.unlink(missing_ok=True)
        # use the stored precision either way: a resumed fit sees the very same targets
        out = _from_arrays(arrays)
    dirs = [rays(c)[1].reshape(c.resolution, c.resolution, 3) for c in cameras]
    return TargetViews(out, list(cameras), dirs)
