"""Surface colour lookup helpers: texture decoding, wrapped bilinear sampling, closest points.

Conventions: a texture is a uint8 (H, W, 3) array (float32 in [0, 1] is accepted too), row 0
at the TOP of the image; it becomes float per lookup only, never as a whole. UVs follow OBJ
(v = 0 at the bottom), so texel row = (1 - v) * H. UVs outside [0, 1] wrap (u - floor(u)), as
ShapeNet's tiling UVs expect. Images are opened lazily and their header size is checked
against MAX_DECODE_PIXELS before any pixel is decoded.
"""
from __future__ import annotations

import io
import re
import warnings
from pathlib import Path

import igl
import numpy as np
from PIL import Image

from tetrapipe.pipeline.store import read_regular

#: Images above this many pixels (width x height from the header) are refused before
#: decoding. Below Pillow's own guard (Image.MAX_IMAGE_PIXELS, about 89.5M, which only warns
#: up to twice that), so it is the limit that applies: 33.5M pixels, e.g. 8192 x 4096.
MAX_DECODE_PIXELS = 1 << 25


class TextureTooLarge(ValueError):
    """An image whose header size is over the decode cap (never decoded)."""


_QUOTED = re.compile(r"b?'(?:[^'\\\n]|\\.)*'" r'|b?"(?:[^"\\\n]|\\.)*"')
_IDENT = re.compile(r"""^b?['"][A-Za-z_][A-Za-z0-9_]{0,31}['"]$""")


def safe_message(exc: BaseException, limit: int = 200) -> str:
    """'Type: message' of a third-party exception without quoting file contents: quoted
    strings other than short identifiers become <...>, control characters '?'."""
    msg = _QUOTED.sub(lambda m: m.group() if _IDENT.match(m.group()) else "<...>", str(exc))
    msg = "".join(c if c.isprintable() else "?" for c in msg)
    out = f"{type(exc).__name__}: {msg}" if msg else type(exc).__name__
    return out if len(out) <= limit else out[:limit - 3] + "..."


def open_image(data: bytes) -> Image.Image:
    """Image bytes -> a lazily opened PIL image (header read, pixels not decoded).

    Pillow's decompression-bomb warning is silenced: callers check the size against their
    own, lower cap (decode_uint8) before anything is decoded."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", Image.DecompressionBombWarning)
        return Image.open(io.BytesIO(data))


def decode_uint8(img: Image.Image, size: tuple[int, int] | None = None,
                 max_pixels: int = MAX_DECODE_PIXELS) -> np.ndarray:
    """A lazily opened PIL image -> (H, W, 3) uint8, resized (box filter) to `size` (W, H)
    when that is smaller. Alpha is dropped; 16-bit greyscale keeps its top 8 bits, 32-bit
    integer and float greyscale are scaled by their maximum.

    Raises TextureTooLarge when the header size is over `max_pixels` (nothing decoded), and
    Pillow's errors for corrupt or truncated files.
    """
    if size is not None and getattr(img, "format", None) == "JPEG":
        img.draft("RGB", size)  # DCT-domain reduction: decodes at most ~2x the target
    w, h = img.size
    if w * h > max_pixels:
        raise TextureTooLarge(f"image of {w}x{h} pixels over the decode cap of {max_pixels}")
    img.load()  # decode now so truncation raises here, not later
    if img.mode in ("I;16", "I;16B", "I;16L", "I;16N"):
        grey = (np.asarray(img, dtype=np.uint16) >> 8).astype(np.uint8)
        img = Image.fromarray(grey, "L")
    elif img.mode in ("I", "F"):
        grey = np.asarray(img, dtype=np.float32)
        top = max(float(grey.max(initial=0.0)), 1.0)
        grey = (np.clip(grey / top, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
        img = Image.fromarray(grey, "L")
    if img.mode != "RGB":
        img = img.convert("RGB")
    if size is not None and (size[0] < img.size[0] or size[1] < img.size[1]):
        size = (min(size[0], img.size[0]), min(size[1], img.size[1]))
        img = img.resize(size, Image.Resampling.BOX)
    return np.ascontiguousarray(np.asarray(img, dtype=np.uint8))


def image_to_array(img: Image.Image, max_side: int | None = None) -> np.ndarray:
    """PIL image -> (H, W, 3) float32 in [0, 1]; alpha dropped, larger sides downscaled.

    16-bit and float greyscale modes are rescaled by their own range instead of clipped.
    """
    if max_side is not None and max(img.size) > max_side:
        scale = max_side / max(img.size)
        size = (max(1, round(img.size[0] * scale)), max(1, round(img.size[1] * scale)))
        if img.mode not in ("RGB", "RGBA", "L", "LA"):
            img = img.convert("RGBA" if "A" in img.getbands() else "RGB")
        img = img.resize(size, Image.Resampling.BOX)
    if img.mode in ("I;16", "I;16B", "I;16L", "I", "F"):
        grey = np.asarray(img, dtype=np.float64)
        top = 65535.0 if img.mode.startswith("I;16") else max(float(grey.max()), 1.0)
        grey = np.clip(grey / top, 0.0, 1.0).astype(np.float32)
        return np.repeat(grey[:, :, None], 3, axis=2)
    arr = np.asarray(img.convert("RGB"), dtype=np.float32) / 255.0
    return np.ascontiguousarray(arr)


def load_texture(path: str | Path, max_side: int | None = None) -> np.ndarray:
    """Decode an image file -> (H, W, 3) float32 in [0, 1].

    Raises OSError / ValueError (Pillow's) for missing, truncated or corrupt files, and
    TextureTooLarge over MAX_DECODE_PIXELS (checked from the header, before decoding);
    callers turn those into warnings. Regular files only (never blocks on a FIFO).
    Ingestion itself uses open_image + decode_uint8 (uint8, never float32 as a whole).
    """
    with open_image(read_regular(path)) as img:
        if img.size[0] * img.size[1] > MAX_DECODE_PIXELS:
            raise TextureTooLarge(f"image of {img.size[0]}x{img.size[1]} pixels over the "
                                  f"decode cap of {MAX_DECODE_PIXELS}")
        img.load()  # decode now so truncation raises here, not later
        return image_to_array(img, max_side)


def wrap_uv(uv: np.ndarray) -> np.ndarray:
    """(M, 2) -> (M, 2) float64 in [0, 1): u - floor(u), v - floor(v)."""
    uv = np.asarray(uv, dtype=np.float64)
    return uv - np.floor(uv)


def sample_bilinear(texture: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear texture lookup with wrap-around.

    texture: (H, W, C) float, or uint8 (read as value / 255; only the four texels of each
    lookup are converted); uv: (M, 2) float (any range, wrapped). Returns (M, C) float32.
    Texel centres sit at ((i + 0.5) / W, 1 - (j + 0.5) / H), so a UV at a texel centre returns
    that texel exactly; neighbours across the seam wrap to the opposite edge.
    """
    tex = np.asarray(texture)
    unit = 1.0 / float(np.iinfo(tex.dtype).max) if tex.dtype.kind in "ui" else 1.0
    h, w = tex.shape[:2]
    uv = wrap_uv(uv)
    x = uv[:, 0] * w - 0.5
    y = (1.0 - uv[:, 1]) * h - 0.5
    x0 = np.floor(x)
    y0 = np.floor(y)
    fx = (x - x0)[:, None]
    fy = (y - y0)[:, None]
    x0 = x0.astype(np.int64) % w
    y0 = y0.astype(np.int64) % h
    x1 = (x0 + 1) % w
    y1 = (y0 + 1) % h
    top = tex[y0, x0] * (1.0 - fx) + tex[y0, x1] * fx
    bottom = tex[y1, x0] * (1.0 - fx) + tex[y1, x1] * fx
    return ((top * (1.0 - fy) + bottom * fy) * unit).astype(np.float32)


def barycentric(triangles: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Barycentric coordinates of `points` (M, 3) in `triangles` (M, 3, 3) -> (M, 3) float64.

    Degenerate triangles get (1, 0, 0) rather than NaN.
    """
    a, b, c = triangles[:, 0], triangles[:, 1], triangles[:, 2]
    v0, v1, v2 = b - a, c - a, points - a
    d00 = np.einsum("ij,ij->i", v0, v0)
    d01 = np.einsum("ij,ij->i", v0, v1)
    d11 = np.einsum("ij,ij->i", v1, v1)
    d20 = np.einsum("ij,ij->i", v2, v0)
    d21 = np.einsum("ij,ij->i", v2, v1)
    den = d00 * d11 - d01 * d01
    ok = np.abs(den) > 1e-300
    safe = np.where(ok, den, 1.0)
    v = np.where(ok, (d11 * d20 - d01 * d21) / safe, 0.0)
    w = np.where(ok, (d00 * d21 - d01 * d20) / safe, 0.0)
    return np.stack([1.0 - v - w, v, w], axis=1)


class SurfaceIndex:
    """Exact closest-point queries on a triangle mesh (libigl's AABB tree)."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        """vertices (V, 3) float, faces (F, 3) int (F >= 1)."""
        self.vertices = np.ascontiguousarray(vertices, dtype=np.float64)
        self.faces = np.ascontiguousarray(faces, dtype=np.int64)
        self.triangles = self.vertices[self.faces]
        if len(self.triangles) == 0:
            raise ValueError("SurfaceIndex needs at least one face")

    def query(self, points: np.ndarray):
        """points (M, 3) -> (closest (M, 3), face_ids (M,) int64, distance (M,) float64)."""
        pts = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
        m = len(pts)
        if m == 0:
            return np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(0)
        d2, fid, cp = igl.point_mesh_squared_distance(pts, self.vertices, self.faces)
        return (np.asarray(cp, np.float64), np.asarray(fid, np.int64).reshape(m),
                np.sqrt(np.maximum(np.asarray(d2, np.float64).reshape(m), 0.0)))
