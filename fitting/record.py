"""Turn a FitResult into an on-disk record (sample.npz, meta.json, mesh.ply, preview.png)."""
from __future__ import annotations

import dataclasses
import io
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from tetrapipe.fitting.camera import fixed_cameras
from tetrapipe.fitting.config import FitConfig
from tetrapipe.fitting.fit import FitResult
from tetrapipe.fitting.render import Renderer, RenderOutput
from tetrapipe.pipeline import atomic, store
from tetrapipe.pipeline.grid import TetGrid, grid_meta
from tetrapipe.pipeline.surface_metrics import METRICS_VERSION


def build_meta(shape, grid: TetGrid, config: FitConfig, result: FitResult, **extra) -> dict:
    hashes = shape.file_hashes()
    meta = {
        "source": str(shape.path),
        "source_files": hashes,
        "grid": grid_meta(grid),
        "config": config.to_dict(),
        "config_hash": config.hash(),
        "key": store.record_key(hashes, config.hash(), grid.hash),
        "metrics": {**result.metrics, "oracle": result.oracle},
        "metrics_version": METRICS_VERSION,     # tetrapipe.fitting.rescore re-scores older records
        "timings": result.timings,
        "warnings": list(result.warnings),
        "iterations": result.iterations,
        "rollbacks": result.rollbacks,
        "resumed_from": result.resumed_from,
        "transform": np.asarray(shape.transform).tolist(),
        "mesh": {"vertices": int(len(result.mesh_vertices)), "faces": int(len(result.mesh_faces))},
    }
    meta.update(extra)
    return meta


def _to_rgb8(img: torch.Tensor, mask: torch.Tensor) -> np.ndarray:
    a = img.clamp(0, 1) * mask + (1 - mask) * 1.0   # white background
    return store.quantize_colors(a.numpy())


def preview_png(renderer: Renderer, shape, result: FitResult, config: FitConfig) -> bytes:
    """2x4 panel: rows GT / fit; columns layer-1 colour, layer-1 normals, layer-2 colour,
    layer-2 normals, from one fixed held-out view."""
    cam = fixed_cameras(1, dataclasses.replace(config.camera, resolution=config.render.resolution))
    gt = renderer.render_target(shape.vertices, shape.faces, shape.color_at, cam)
    if len(result.mesh_faces):
        with torch.no_grad():
            fit = renderer.render(torch.from_numpy(result.mesh_vertices),
                                  torch.from_numpy(result.mesh_faces),
                                  torch.from_numpy(result.mesh_colors), cam)
    else:
        fit = RenderOutput.empty_like(gt)
    rows = []
    for out in (gt, fit):
        tiles = []
        for layer in (0, 1):
            m = out.mask[0, layer]
            tiles.append(_to_rgb8(out.color[0, layer], m))
            tiles.append(_to_rgb8(out.normal[0, layer] * 0.5 + 0.5, m))
        rows.append(np.concatenate(tiles, 1))
    buf = io.BytesIO()
    Image.fromarray(np.concatenate(rows, 0)).save(buf, format="PNG")
    return buf.getvalue()


def write_fit_record(folder: str | Path, shape, grid: TetGrid, config: FitConfig,
                     result: FitResult, renderer: Renderer | None = None, **extra) -> dict:
    renderer = renderer or Renderer(config.render)
    meta = build_meta(shape, grid, config, result, **extra)
    png = preview_png(renderer, shape, result, config)
    folder = Path(folder)
    written = store.write_record(folder, sdf=result.sdf, deform=result.deform, color=result.color,
                                 meta=meta, mesh=(result.mesh_vertices, result.mesh_faces,
                                                  result.mesh_colors), preview_png=png)
    # the record folder's own entry (atomic.makedirs fsyncs the folders it creates; this also
    # covers a folder someone else created without): a power loss must not drop a finished record
    atomic.fsync_dir(folder.parent)
    return written
