"""Pinhole cameras for the two-layer renderer: rays, projection and view sampling.

Conventions (shared by `rays` and `Camera.project`, so a ray cast through pixel (i, j)
projects back onto that pixel):
- image of H = W = `resolution` pixels, row-major, row 0 at the top (y down), x to the right;
- continuous pixel coordinates: pixel (i, j) covers [i, i+1) x [j, j+1), its centre is
  (i + 0.5, j + 0.5);
- `forward` looks into the scene, `right` is +x on screen, `up` is -y on screen;
- depth is metric: the distance from `eye` along a unit ray direction.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from tetrapipe.fitting.config import CameraConfig  # noqa: F401  (the component's config lives with the others)

#: Half extent of the normalised object cube: shapes live in [-0.95, 0.95]^3.
OBJECT_HALF_EXTENT = 0.95


def view_radius(fov_y: float = 45.0, half_extent: float = OBJECT_HALF_EXTENT) -> float:
    """Smallest camera distance at which the cube's bounding sphere stays in view.

    The sphere of radius r = sqrt(3) * half_extent fills the view cone exactly when
    d * sin(fov_y / 2) = r (tangent rays); any d above this keeps the whole cube in view,
    whatever the view direction. fov 45 deg: 1.6454 / sin(22.5 deg) = 4.2997.
    """
    return math.sqrt(3.0) * half_extent / math.sin(math.radians(fov_y) / 2.0)


@dataclass(frozen=True)
class Camera:
    """A pinhole camera. `eye`, `forward`, `right`, `up`: (3,) float64, the last three
    orthonormal (right = forward x up). Square image of `resolution` pixels."""

    eye: np.ndarray
    forward: np.ndarray
    right: np.ndarray
    up: np.ndarray
    fov_y: float = 45.0
    resolution: int = 128

    @property
    def tan_half(self) -> float:
        return math.tan(math.radians(self.fov_y) / 2.0)

    def key(self) -> tuple:
        """Hashable identity (for ray caches)."""
        return (tuple(np.round(np.concatenate([self.eye, self.forward, self.up]), 9).tolist()),
                round(float(self.fov_y), 9), int(self.resolution))

    def to_dict(self) -> dict:
        """JSON-able description (round-trips through `Camera.from_dict`)."""
        return {"eye": self.eye.tolist(), "forward": self.forward.tolist(),
                "right": self.right.tolist(), "up": self.up.tolist(),
                "fov_y": float(self.fov_y), "resolution": int(self.resolution)}

    @classmethod
    def from_dict(cls, d: dict) -> "Camera":
        return cls(*(np.asarray(d[k], np.float64) for k in ("eye", "forward", "right", "up")),
                   float(d["fov_y"]), int(d["resolution"]))

    def with_resolution(self, resolution: int) -> "Camera":
        return Camera(self.eye, self.forward, self.right, self.up, self.fov_y, int(resolution))

    def project(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Project world points to continuous pixel coordinates (differentiable).

        points (N, 3) -> (pix (N, 2) [x right, y down], z (N,) distance along `forward`).
        Points behind the camera (z <= 0) get meaningless coordinates; callers keep objects
        in front of the eye.
        """
        dt = points.dtype
        eye, fwd, right, up = (torch.as_tensor(a, dtype=dt, device=points.device)
                               for a in (self.eye, self.forward, self.right, self.up))
        rel = points - eye
        z = rel @ fwd
        # clamp only to keep the division finite for points at/behind the eye plane
        zs = torch.where(z.abs() > 1e-9, z, torch.full_like(z, 1e-9))
        s = 0.5 * self.resolution / self.tan_half
        x = (rel @ right) / zs * s + 0.5 * self.resolution
        y = 0.5 * self.resolution - (rel @ up) / zs * s
        return torch.stack([x, y], -1), z

    def rays(self, spp: int = 1, jitter_rng: np.random.Generator | None = None):
        return rays(self, spp, jitter_rng)


def look_at(eye, target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0), fov_y: float = 45.0,
            resolution: int = 128) -> Camera:
    """Camera at `eye` looking at `target`; `up` is a hint (replaced near the poles)."""
    eye = np.asarray(eye, np.float64)
    fwd = np.asarray(target, np.float64) - eye
    n = np.linalg.norm(fwd)
    if not n > 0:
        raise ValueError("look_at: eye and target coincide")
    fwd = fwd / n
    up = np.asarray(up, np.float64)
    right = np.cross(fwd, up)
    if np.linalg.norm(right) < 1e-6 * max(np.linalg.norm(up), 1e-30):
        # looking along the up hint: any perpendicular works; pick a stable one
        alt = np.array([0.0, 0.0, 1.0]) if abs(fwd[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
        right = np.cross(fwd, alt)
    right /= np.linalg.norm(right)
    upv = np.cross(right, fwd)
    return Camera(eye, fwd, right, upv, float(fov_y), int(resolution))


def _subpixel_offsets(P: int, spp: int, rng: np.random.Generator | None) -> np.ndarray:
    """(P*spp, 2) offsets in [0,1)^2; regular k x k grid (spp = k^2) unless jittered."""
    if rng is not None:
        return rng.random((P * spp, 2))
    if spp == 1:
        return np.full((P, 2), 0.5)
    k = math.isqrt(spp)
    if k * k != spp:
        raise ValueError(f"spp={spp}: a regular sub-pixel grid needs a square count "
                         "(pass jitter_rng for random offsets)")
    g = (np.arange(k) + 0.5) / k
    sy, sx = np.meshgrid(g, g, indexing="ij")          # row-major within the pixel
    off = np.stack([sx.ravel(), sy.ravel()], -1)
    return np.tile(off, (P, 1))


def rays(camera: Camera, spp: int = 1, jitter_rng: np.random.Generator | None = None):
    """Primary rays -> (origins (P, 3), dirs (P, 3)) float32 torch, P = H * W * spp.

    Pixel-major, row-major (y down), samples of one pixel contiguous (spp fastest):
    ray index = (j * W + i) * spp + s. spp = 1: pixel centres; spp = k^2: a regular k x k
    sub-grid; with `jitter_rng`: uniform random offsets. Directions are unit length.
    """
    if spp < 1:
        raise ValueError("spp must be >= 1")
    H = W = camera.resolution
    j, i = np.meshgrid(np.arange(H, dtype=np.float64), np.arange(W, dtype=np.float64),
                       indexing="ij")
    i = np.repeat(i.ravel(), spp)
    j = np.repeat(j.ravel(), spp)
    off = _subpixel_offsets(H * W, spp, jitter_rng)
    t = camera.tan_half
    x = ((i + off[:, 0]) / W * 2.0 - 1.0) * t
    y = (1.0 - (j + off[:, 1]) / H * 2.0) * t
    d = camera.forward[None] + x[:, None] * camera.right[None] + y[:, None] * camera.up[None]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = np.broadcast_to(camera.eye, d.shape)
    return (torch.from_numpy(np.ascontiguousarray(o, np.float32)),
            torch.from_numpy(np.ascontiguousarray(d, np.float32)))





def _cameras_at(dirs: np.ndarray, radii: np.ndarray, config: CameraConfig,
                resolution: int | None) -> list[Camera]:
    res = config.resolution if resolution is None else int(resolution)
    return [look_at(d * r, (0.0, 0.0, 0.0), config.up, config.fov_y, res)
            for d, r in zip(dirs, radii)]


def sample_cameras(n: int, config: CameraConfig = CameraConfig(), seed: int = 0,
                   resolution: int | None = None) -> list[Camera]:
    """n random views looking at the origin, directions uniform on the sphere; the same
    seed gives the same cameras. `resolution` overrides config.resolution."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r = config.radius + config.radius_jitter * rng.uniform(-1.0, 1.0, size=n)
    return _cameras_at(d, r, config, resolution)


def fibonacci_sphere(n: int) -> np.ndarray:
    """(n, 3) float64 near-uniform unit directions (golden-angle spiral), deterministic."""
    k = np.arange(n, dtype=np.float64) + 0.5
    y = 1.0 - 2.0 * k / n
    r = np.sqrt(np.clip(1.0 - y * y, 0.0, None))
    phi = k * math.pi * (3.0 - math.sqrt(5.0))
    return np.stack([r * np.cos(phi), y, r * np.sin(phi)], -1)


def fixed_cameras(n: int, config: CameraConfig = CameraConfig(),
                  resolution: int | None = None) -> list[Camera]:
    """n deterministic held-out views on a Fibonacci sphere at `config.radius` (no jitter).
    `resolution` overrides config.resolution."""
    return _cameras_at(fibonacci_sphere(n), np.full(n, config.radius), config, resolution)
