"""FitConfig: one dataclass for the two-stage fit, with presets (named in tetrapipe.flows.presets).

Presets:
- `fast`: paper resolution (R=128) at CPU cost: both stages, every loss of the paper plus an
  exact point-to-surface term, rendered with Mitsuba, around a geometric pre-solve (deformation
  projected onto the GT, colours by least squares; fitting/presolve.py); a few minutes per
  shape on one core.
- `paper`: 5000 + 5000 iterations, 512^2 views, the paper's loss weights (for GPU users).
- `toy`: R=32, 128^2 views, about a minute per shape on one CPU core.
- `smoke`: seconds; for tests.
- `oracle`: no rendered optimisation at all: the GT's winding-number sign at the grid
  vertices (sign-fixed, as stage 2 leaves it), the deformation projected onto the GT and the
  colours by least squares (the fast preset's pre-solve), scored like any record (surface
  metrics, and held-out views rendered once for the image metrics). Seconds per shape at
  R=32: a quick first dataset, and the scale benchmark's preset.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from dataclasses import dataclass, field

#: RenderConfig.backend values (tetrapipe.fitting.render implements them)
BACKENDS = ("torch", "drjit")

#: field metadata keys of the hash rule (`config_hash`)
INTRODUCED = "hash_introduced_as"
NOT_HASHED = "hash_never"


def added(default, introduced=None):
    """A dataclass field added after records existed: it enters `FitConfig.hash()` only while
    its value differs from `introduced` (default: `default`), the value it was introduced with,
    the one that leaves a fit as it was. So a new field (a loss weight, say) leaves every
    existing record key as it is, whatever its default."""
    return field(default=default, metadata={INTRODUCED: default if introduced is None
                                            else introduced})


def not_hashed(default):
    """A field that says where a fit runs, not what it computes: never in the hash."""
    return field(default=default, metadata={NOT_HASHED: True})


def config_hash(cfg) -> str:
    """16 hex digits of sha256 over the JSON of dataclass `cfg` (nested dataclasses as
    objects, keys sorted) less what the field metadata leaves out (`added`, `not_hashed`)."""
    d = dataclasses.asdict(cfg)
    _leave_out(cfg, d)
    blob = json.dumps(d, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def _leave_out(obj, d: dict) -> None:
    """Drop from `d` (asdict of dataclass `obj`, in place) the fields the hash rule skips."""
    for f in dataclasses.fields(obj):
        if f.metadata.get(NOT_HASHED) or (INTRODUCED in f.metadata
                                          and d[f.name] == f.metadata[INTRODUCED]):
            del d[f.name]
        elif dataclasses.is_dataclass(getattr(obj, f.name)):
            _leave_out(getattr(obj, f.name), d[f.name])


@dataclass(frozen=True)
class CameraConfig:
    """View sampling around the origin.

    Default radius 4.6 with jitter 0.3: the closest camera (4.3) still sees the whole
    bounding sphere of [-0.95, 0.95]^3 at fov 45 deg (`view_radius()` = 4.2997), so no
    part of any normalised shape leaves the image. (TD's code uses 1.3 in units where
    its renderer's projection differs; here the distance is metric.)
    `radius_jitter`: the distance is uniform in [radius - jitter, radius + jitter].
    `up`: world up hint for look_at.
    """

    radius: float = 4.6
    fov_y: float = 45.0
    resolution: int = 128
    radius_jitter: float = 0.3
    up: tuple[float, float, float] = field(default=(0.0, 1.0, 0.0))

    def __post_init__(self):
        if self.radius - self.radius_jitter <= 0:
            raise ValueError("CameraConfig: radius - radius_jitter must be > 0")
        if not 0 < self.fov_y < 180:
            raise ValueError("CameraConfig: fov_y must be in (0, 180)")
        if self.resolution < 1:
            raise ValueError("CameraConfig: resolution must be >= 1")


@dataclass
class LossWeights:
    """Loss weights (the paper's values by default); fitting/terms.py names each term's.
    A weight added later is declared with `added(default)` (see FitConfig.hash)."""

    image: float = 10.0          # colour L1, both layers
    normal_l1: float = 10.0      # smooth + flat normals, layer 1
    normal_l2: float = 0.1       # smooth + flat normals, layer 2
    depth: float = 100.0         # metric depth L1, both layers
    mask: float = 10.0           # silhouette L1, layer 1
    chamfer: float = 1.0
    sdf_reg_start: float = 0.2   # sign-flip cross-entropy, decays (public code let it rise)
    sdf_reg_end: float = 0.01
    laplace_start: float = 1.0   # stage 2 umbrella Laplacian (in h^2 units), attenuated
    laplace_end: float = 0.05
    surface: float = added(0.0)  # exact point-to-surface distance, both ways (fast preset)


@dataclass(frozen=True)
class RenderConfig:
    """resolution: H = W of the output; spp: samples per pixel on a regular k x k sub-grid
    (k^2 = spp; rendered at k x resolution, antialiased there, box-filtered down);
    variant: Mitsuba variant or 'auto' (see tetrapipe.fitting.raycast.resolve_variant);
    backend: 'torch' | 'drjit'; threads: Dr.Jit and torch pool sizes (None: leave alone);
    set_torch_threads: also set torch's; antialias: the edge pass (silhouette gradients);
    aa_max_walk: triangles the antialias silhouette search may cross per pixel pair;
    ray_cache: how many cameras' rays to keep."""

    resolution: int = 128
    spp: int = 1
    variant: str = "auto"
    backend: str = "torch"
    threads: int | None = 1
    set_torch_threads: bool = True
    antialias: bool = True
    aa_max_walk: int = 64
    ray_cache: int = 256

    def __post_init__(self):
        if self.backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {self.backend!r}")
        k = math.isqrt(self.spp) if self.spp >= 1 else 0
        if self.spp < 1 or k * k != self.spp:
            raise ValueError(f"spp must be a square >= 1 (1, 4, 9, ...), got {self.spp}")
        if self.resolution < 2:
            raise ValueError("resolution must be >= 2")




@dataclass
class FitConfig:
    resolution: int = 32                 # grid resolution R (h = 2/R)
    iters_stage1: int = 500              # free SDF, deformation bound `deform_bound1` h
    iters_stage2: int = 500              # SDF fixed to its sign, deformation bound `deform_bound2` h
    views: int = 48                      # cached ground-truth target views
    views_per_iter: int = 1
    heldout_views: int = 8               # for silhouette_iou / depth_l1 / color_psnr
    render: RenderConfig = field(default_factory=lambda: RenderConfig(resolution=128))
    # closer than the renderer's default (4.6): the shape fills more of the 128 px view;
    # elongated shapes may touch the border in a few views (GT and fit alike)
    camera: CameraConfig = field(default_factory=lambda: CameraConfig(radius=3.2, radius_jitter=0.25))
    weights: LossWeights = field(default_factory=LossWeights)
    lr_sdf: float = 3e-3
    lr_deform: float = 3e-2              # on the tanh-space deformation parameter
    lr_color: float = 1e-2
    deform_bound1: float = 0.45          # in units of h
    deform_bound2: float = 2.0
    init: str = "winding"                # "winding" (GT inside/outside) | "random"
    chamfer_points: int = 4000           # predicted samples per iteration
    gt_points: int = 20000               # GT samples for the chamfer loss
    metric_samples: int = 100_000        # surface samples per mesh for the quality metrics
    checkpoint_every: int = 100
    max_rollbacks: int = 2
    seed: int = 0
    # the fast preset's pieces (fitting/presolve.py); at these defaults they are off, and they
    # are left out of `hash()` (`added`) so that records of the other presets stay current
    parity: bool = added(False)          # inside = odd winding number (enclosed parts kept)
    open_band: float = added(0.0)        # inside band (half-width in h) around open GT sheets
    presolve: bool = added(False)        # stage 2 starts from the deformation projected onto the GT
    presolve_rounds: int = added(4)
    presolve_trim: float = added(1.5)    # in h: pairs farther apart are left to the regulariser
    color_samples: int = added(0)        # GT samples for the colour least squares (0: off)
    surface_points: int = added(0)       # GT samples per iteration for weights.surface's loss
    lr_final: float = added(1.0)         # each stage's learning rates decay (cosine) to this fraction
    keep_best: bool = added(False)       # end on the better (exact chamfer) of pre-solve and refinement
    # per-iteration cost bounded on large surfaces (fitting/reuse.py, the surface term); a fit
    # whose marched mesh is smaller than these computes exactly what it did before they existed
    reuse_faces: int = added(60_000)     # stage 2 keeps BVH + mesh tree from this many faces (0: never)
    reuse_tol: float = added(0.05)       # ... while no vertex moved farther than this (in h)
    surface_vertex_cap: int = added(60_000)  # marched vertices the surface term samples (0: all)
    # RSS budget in MiB (None: the worker's address limit less its reserve; 0: none); a fit
    # that would not fit caches fewer target views and warns (fitting/budget.py)
    memory_mb: int | None = not_hashed(None)
    device: str = not_hashed("cpu")      # torch device of the fit: "auto" | "cpu" | "cuda[:k]"

    @property
    def iterations(self) -> int:
        return self.iters_stage1 + self.iters_stage2

    # ------------------------------------------------------------------ presets
    @classmethod
    def paper(cls, **kw) -> "FitConfig":
        # 96 cached 512^2 views: ~2.5 GB in memory as float32, ~0.3 GB compressed on disk
        base = dict(resolution=128, iters_stage1=5000, iters_stage2=5000, views=96,
                    views_per_iter=4, render=RenderConfig(resolution=512),
                    checkpoint_every=500, chamfer_points=20000, gt_points=100_000)
        base.update(kw)
        return cls(**base)

    @classmethod
    def fast(cls, **kw) -> "FitConfig":
        # measured in BENCHMARKS.md ("Fast preset"): pre-solve, then a short rendered refinement
        base = dict(resolution=128, iters_stage1=40, iters_stage2=160, views=64, views_per_iter=1,
                    render=RenderConfig(resolution=256), checkpoint_every=40,
                    chamfer_points=10_000, gt_points=50_000, parity=True, open_band=1.0, presolve=True,
                    color_samples=300_000, surface_points=10_000, lr_final=0.05, keep_best=True,
                    weights=LossWeights(surface=1000.0))
        base.update(kw)
        return cls(**base)

    @classmethod
    def toy(cls, **kw) -> "FitConfig":
        return cls(**kw)

    @classmethod
    def smoke(cls, **kw) -> "FitConfig":
        base = dict(resolution=16, iters_stage1=30, iters_stage2=20, views=8, heldout_views=2,
                    render=RenderConfig(resolution=48), checkpoint_every=20, chamfer_points=1000,
                    gt_points=4000, metric_samples=20_000)
        base.update(kw)
        return cls(**base)

    @classmethod
    def oracle(cls, **kw) -> "FitConfig":
        # zero iterations: stage 2's entry (sign fix + pre-solve) on the winding-number SDF
        base = dict(resolution=32, iters_stage1=0, iters_stage2=0, views=0, heldout_views=4,
                    presolve=True, color_samples=100_000,
                    metric_samples=50_000)
        base.update(kw)
        return cls(**base)

    # ------------------------------------------------------------------ identity
    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def hash(self) -> str:
        """Stable hash of everything that changes the fitted record. The one rule for fields
        added later (here and in LossWeights): a field declared with `added(v)` is left out
        while it equals `v`, so records built before it keep their key; `device` never
        counts (`not_hashed`). See `config_hash`."""
        return config_hash(self)
