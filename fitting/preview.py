"""Preview sheets of coloured meshes: one render per mesh from a fixed view, tiled into a PNG.

`preview_grid` is the preview function `tetrapipe.diffusion.sample.sample(..., preview=...)` takes
(the sampler does not import the renderer; its callers in flows/ and bench/ pass this).
"""
from __future__ import annotations

import io
import math
from typing import Sequence

import numpy as np
import torch
from PIL import Image, ImageDraw

from tetrapipe.fitting.camera import look_at
from tetrapipe.fitting.config import RenderConfig
from tetrapipe.fitting.render import Renderer
from tetrapipe.pipeline.store import quantize_colors

#: direction of the preview camera (elevated three-quarter view), at PREVIEW_RADIUS
PREVIEW_DIR = (0.55, 0.45, 0.70)
PREVIEW_RADIUS = 3.2
#: grey of the tile of a mesh without faces; the background is white
EMPTY_GREY = 200


def preview_grid(meshes: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]], tile: int = 128,
                 columns: int | None = None, labels: Sequence[str] | None = None) -> bytes:
    """PNG bytes of each mesh's colour (first depth layer, white background) from one fixed
    view, tiled row by row (`columns` default ceil(sqrt(n))), `tile` pixels square each,
    with labels[k] written in tile k's corner when given; meshes without faces give a grey tile.

    meshes: (vertices (V, 3) float, faces (F, 3) int, colours (V, 3) float in [0, 1]) each.
    """
    n = len(meshes)
    cols = columns or max(1, math.ceil(math.sqrt(n)))
    rows = max(1, math.ceil(n / cols))
    sheet = Image.new("RGB", (cols * tile, rows * tile), (255, 255, 255))
    eye = np.asarray(PREVIEW_DIR) / np.linalg.norm(PREVIEW_DIR) * PREVIEW_RADIUS
    cam = look_at(eye, resolution=tile)
    renderer = None                 # made at the first non-empty mesh
    for k, (v, f, c) in enumerate(meshes):
        if len(f) == 0:
            img = np.full((tile, tile, 3), EMPTY_GREY, np.uint8)
        else:
            renderer = renderer or Renderer(RenderConfig(resolution=tile, antialias=False))
            with torch.no_grad():
                out = renderer.render(torch.from_numpy(np.asarray(v, np.float32)),
                                      torch.from_numpy(np.asarray(f, np.int64)),
                                      torch.from_numpy(np.asarray(c, np.float32)), [cam])
            m = out.mask[0, 0]
            img = quantize_colors((out.color[0, 0].clamp(0, 1) * m + (1 - m)).numpy())
        sheet.paste(Image.fromarray(img), ((k % cols) * tile, (k // cols) * tile))
        if labels is not None:
            ImageDraw.Draw(sheet).text(((k % cols) * tile + 3, (k // cols) * tile + 2),
                                       str(labels[k]), fill=(0, 0, 0))
    buf = io.BytesIO()
    sheet.save(buf, format="PNG")
    return buf.getvalue()
