"""Image embeddings for conditional runs: a weight-free PCA of low-resolution renders, or a
user's encoder (e.g. CLIP) named by import path, cached per record.

Renders: each training shape is rendered (by the caller: flows/ wires the project's
renderer, which this layer may not import) from the cameras `VIEWS` (names of
`tetrapipe.diffusion.guidance.parse_camera`) at `IMAGE_SIZE`^2 pixels, as colour on a white
background (H, W, 3) and silhouette (H, W), both in [0, 1]. `image_features` flattens one
view to (4 H W,): the silhouette carries the outline, the colours the appearance.

`ImagePCA.fit` (the training split's renders, all views): mean feature and the top `dim`
principal directions (SVD of the centred (M, 4 H W) matrix); an embedding is the
projection (x - mean) @ components^T divided by the first component's std, so the
coordinates are O(1) whatever the image size. Fewer renders than `dim` leave the missing
directions zero. The fit is stored with the run (`PCA_NAME`, a small npz), so
`tetrapipe sample --image FILE` embeds a new picture (loaded as guidance loads its targets,
`ImageTarget.load`, resized to the fit's size) the way the training renders were.

Encoders (`--condition image:module.path:callable`): `load_encoder` imports the callable;
it is given an RGBA image (H, W, 4) float32 in [0, 1] (colour, alpha = silhouette) and
returns a vector. Its embeddings of the training renders are cached per record key in the
run folder (`EmbeddingCache`, CACHE_NAME): a resumed or repeated run does not re-encode.
"""
from __future__ import annotations

import importlib
from pathlib import Path
from typing import Callable

import numpy as np

from tetrapipe.pipeline import atomic

#: cameras of the training renders, in order (preview: the preview sheet's view)
VIEWS = ("preview", "front", "right")
#: side of the renders the PCA is fitted on (pixels)
IMAGE_SIZE = 32
#: embedding width of the built-in PCA (ModelConfig.embedding_dim)
PCA_DIM = 32
PCA_NAME = "condition_pca.npz"
CACHE_NAME = "condition_embeddings.npz"


def image_features(color: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """colour (H, W, 3) in [0, 1] (None: a silhouette alone, drawn mid-grey) and mask (H, W)
    in [0, 1] -> (4 H W,) float32: the colour composited on white, then the mask."""
    mask = np.clip(np.asarray(mask, np.float64), 0.0, 1.0)
    col = np.full(mask.shape + (3,), 0.5) if color is None else np.asarray(color, np.float64)
    on_white = col * mask[..., None] + (1.0 - mask[..., None])
    return np.concatenate([on_white.reshape(-1), mask.reshape(-1)]).astype(np.float32)


def rgba(color: np.ndarray | None, mask: np.ndarray) -> np.ndarray:
    """(H, W, 4) float32: colour (mid-grey for a silhouette) and the mask as alpha."""
    mask = np.clip(np.asarray(mask, np.float32), 0.0, 1.0)
    col = np.full(mask.shape + (3,), 0.5, np.float32) if color is None else color
    return np.concatenate([np.asarray(col, np.float32), mask[..., None]], axis=-1)


class ImagePCA:
    """mean (D,), components (E, D) orthonormal rows (zero rows past the data's rank),
    scale: the first component's std over the fit; size: the renders' side (D = 4 size^2)."""

    def __init__(self, mean: np.ndarray, components: np.ndarray, scale: float, size: int):
        self.mean = np.asarray(mean, np.float32)
        self.components = np.asarray(components, np.float32)
        self.scale, self.size = float(scale), int(size)

    @classmethod
    def fit(cls, features: np.ndarray, dim: int = PCA_DIM, size: int = IMAGE_SIZE) -> "ImagePCA":
        """features (M, D) (`image_features` of the renders) -> the PCA of `dim` directions."""
        x = np.asarray(features, np.float64)
        if x.ndim != 2 or len(x) < 2:
            raise ValueError(f"the PCA needs at least 2 renders (M, D), got {x.shape}")
        mean = x.mean(0)
        _, s, vt = np.linalg.svd(x - mean, full_matrices=False)
        comps = np.zeros((dim, x.shape[1]))
        k = min(dim, len(s))
        comps[:k] = vt[:k]
        std = s[0] / np.sqrt(len(x)) if len(s) and s[0] > 0 else 1.0
        return cls(mean, comps, std, size)

    @property
    def dim(self) -> int:
        return int(self.components.shape[0])

    def embed(self, features: np.ndarray) -> np.ndarray:
        """(M, D) or (D,) -> (M, E) or (E,) float32."""
        x = np.asarray(features, np.float32)
        if x.shape[-1] != self.mean.shape[0]:
            raise ValueError(f"features of {x.shape[-1]} values, the PCA was fitted on "
                             f"{self.mean.shape[0]} ({self.size}x{self.size} renders)")
        return ((x - self.mean) @ self.components.T / self.scale).astype(np.float32)

    def save(self, path: str | Path) -> None:
        atomic.save_npz(path, mean=self.mean, components=self.components,
                        scale=np.float64(self.scale), size=np.int64(self.size))

    @classmethod
    def load(cls, path: str | Path) -> "ImagePCA":
        try:
            with np.load(path, allow_pickle=False) as z:
                return cls(z["mean"], z["components"], float(z["scale"]), int(z["size"]))
        except (OSError, KeyError, ValueError) as exc:
            raise ValueError(f"{path}: not a condition PCA ({exc})") from None


def load_encoder(spec: str) -> Callable[[np.ndarray], np.ndarray]:
    """'module.path:callable' -> the callable; ValueError naming what failed."""
    mod, _, name = spec.partition(":")
    if not mod or not name:
        raise ValueError(f"an encoder is 'module.path:callable', got {spec!r}")
    try:
        fn = getattr(importlib.import_module(mod), name)
    except (ImportError, AttributeError) as exc:
        raise ValueError(f"encoder {spec!r} cannot be imported: {exc}") from None
    if not callable(fn):
        raise ValueError(f"encoder {spec!r} is not callable")
    return fn


def encode(encoder: Callable, image: np.ndarray) -> np.ndarray:
    """The encoder's vector (E,) float32 of an RGBA image (H, W, 4); ValueError unless it is
    a non-empty finite 1-D vector (a batch axis of 1 is dropped)."""
    v = np.asarray(encoder(image), np.float32)
    v = v.reshape(-1) if v.ndim == 2 and v.shape[0] == 1 else v
    if v.ndim != 1 or not len(v) or not np.isfinite(v).all():
        raise ValueError(f"the encoder returned {v.shape} values, not a finite vector")
    return v


class EmbeddingCache:
    """{record key: (V, E) float32} in one npz (`keys` and `values`), written atomically."""

    def __init__(self, path: str | Path, tag: str):
        self.path, self.tag = Path(path), str(tag)
        self.items: dict[str, np.ndarray] = {}
        if self.path.is_file():
            with np.load(self.path, allow_pickle=False) as z:
                if str(z["tag"]) == self.tag:      # another encoder's cache is not reused
                    self.items = {str(k): v for k, v in zip(z["keys"], z["values"])}

    def save(self) -> None:
        keys = sorted(self.items)
        atomic.save_npz(self.path, tag=np.str_(self.tag), keys=np.array(keys, dtype=str),
                        values=np.stack([self.items[k] for k in keys]))


def embed_picture(state: dict, run_dir: str | Path, path: str | Path) -> np.ndarray:
    """(E,) float32: the picture at `path` embedded as the run's training renders were
    (its checkpoint's "condition" entry `state`: the stored PCA, or its encoder)."""
    from tetrapipe.diffusion.guidance import ImageTarget

    size = int(state.get("size", IMAGE_SIZE))
    img = ImageTarget.load(path, size)
    if state.get("encoder"):
        return encode(load_encoder(state["encoder"]), rgba(img.color, img.mask))
    pca = ImagePCA.load(Path(run_dir) / state.get("pca", PCA_NAME))
    return pca.embed(image_features(img.color, img.mask))


__all__ = ["CACHE_NAME", "EmbeddingCache", "IMAGE_SIZE", "ImagePCA", "PCA_DIM", "PCA_NAME",
           "VIEWS", "embed_picture", "encode", "image_features", "load_encoder", "rgba"]
