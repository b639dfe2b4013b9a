"""Two-stage fit of one shape onto the A15 grid (TetraDiffusion's ground-truth conversion).

Stage 1: SDF (free), deformation (bounded to `deform_bound1` h by tanh) and colour optimised
against cached target views of two depth-peeled layers plus chamfer and the SDF sign-flip
regulariser. Stage 2: the SDF is fixed to its sign (+-1), the deformation bound widens to
`deform_bound2` h and an umbrella Laplacian (attenuated over the stage) keeps the surface smooth.
Grid vertices outside the GT's convex hull are kept positive throughout both stages.

Beyond the anchors: the SDF starts from the GT's signed distance with a winding-number sign
(so the fit starts at the oracle and only has to improve it), colour starts from the GT surface
colour at the nearest point, and stage 2 starts from deformations that reproduce the stage-1
surface (least squares), so the stage switch does not throw the fit back.

The fast preset (FitConfig.fast) adds: an odd-winding inside and a band around open sheets at
the start; a stage-2 hand-over that projects the surface onto the GT and solves colours by least
squares (tetrapipe.fitting.presolve); an exact point-to-surface loss and cosine learning-rate decay; and
keep-best, which ends on the pre-solved geometry where the refinement made it worse.
"""
from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import math
import pickle
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import torch
from scipy.spatial import ConvexHull, cKDTree

from tetrapipe.fitting import presolve, terms
from tetrapipe.fitting.budget import resolve_budget, views_within
from tetrapipe.fitting.callbacks import FitCallback
from tetrapipe.fitting.camera import fixed_cameras, sample_cameras
from tetrapipe.fitting.config import FitConfig
from tetrapipe.fitting.losses import weighted_sum
from tetrapipe.fitting.oracle import gt_at_grid, oracle_mesh, use_marcher
from tetrapipe.fitting.render import Renderer, RenderOutput, setup_mitsuba
from tetrapipe.fitting.reuse import GeometryReuse
from tetrapipe.fitting.targets import TargetViews, load_or_render_targets
from tetrapipe.pipeline import atomic
from tetrapipe.pipeline.devices import resolve_device
from tetrapipe.pipeline.errors import ShapeError
from tetrapipe.pipeline.grid import TetGrid
from tetrapipe.pipeline.marching import MarchingTets
from tetrapipe.pipeline.sdf import AUTO as WINDING_AUTO
from tetrapipe.pipeline.surface_metrics import image_metrics, surface_metrics
from tetrapipe.pipeline.workers import peak_rss_mb, rss_mb

CKPT_NAME = "checkpoint.pt"


def shape_source_hash(shape) -> str:
    """sha256 identity of the shape a fit (its checkpoint, its cached target views) belongs to.

    The source files' sha256 (`shape.file_hashes()`, paths left out so a moved tree still
    resumes) plus the loaded geometry and normalisation; a shape without file hashes (built in
    memory, or its files gone) is identified by its geometry, colour and texture arrays.
    """
    h = hashlib.sha256(b"tetrapipe-source-v1\0")
    hashes = None
    fh = getattr(shape, "file_hashes", None)
    if callable(fh):
        try:
            hashes = fh()
        except OSError:         # the files went away after loading: the arrays still identify it
            hashes = None
    names = ["vertices", "faces", "transform"]
    if hashes:
        h.update(json.dumps(sorted(hashes.values())).encode())
    else:
        names += ["face_materials", "corner_uvs", "corner_colors"]

    def arr(name, a) -> None:
        a = np.ascontiguousarray(a)
        h.update(f"{name}:{a.dtype.str}:{a.shape}\0".encode())
        h.update(a.tobytes())

    for name in names:
        a = getattr(shape, name, None)
        if a is not None:
            arr(name, a)
    if not hashes:
        for i, m in enumerate(getattr(shape, "materials", None) or []):
            for name in ("kd", "texture", "uv_scale", "uv_offset"):
                a = getattr(m, name, None)
                if a is not None:
                    arr(f"material{i}.{name}", a)
    return h.hexdigest()


class CheckpointRefused(ValueError):
    """A checkpoint that holds anything but tensors, numbers, strings and plain containers."""


_CKPT_TENSORS = ("sdf", "raw_deform", "color", "gen")


def _check_ckpt(d) -> dict:
    """The loaded checkpoint `d` if it has the layout `_State.to_bytes` writes, else raise."""
    if not isinstance(d, dict):
        raise CheckpointRefused(f"checkpoint holds a {type(d).__name__}, not a dict")
    missing = [k for k in (*_CKPT_TENSORS, "stage", "it", "lr_scale", "rollbacks", "opt",
                           "np_rng", "meta") if k not in d]
    if missing:
        raise CheckpointRefused(f"checkpoint lacks {', '.join(missing)}")
    bad = [k for k in _CKPT_TENSORS if not isinstance(d[k], torch.Tensor)]
    bad += [k for k in ("stage", "it", "rollbacks")
            if not isinstance(d[k], int) or isinstance(d[k], bool)]
    bad += [k for k in ("opt", "np_rng", "meta") if not isinstance(d[k], dict)]
    if not isinstance(d["lr_scale"], (int, float)):
        bad.append("lr_scale")
    if d.get("presolved") is not None and not isinstance(d["presolved"], torch.Tensor):
        bad.append("presolved")
    if bad:
        raise CheckpointRefused(f"checkpoint fields of the wrong type: {', '.join(bad)}")
    return d


@dataclass
class FitResult:
    """Fitted per-vertex grid values and the extracted mesh.

    sdf (N,) float32; deform (N,3) float32 in units of h; color (N,3) float32 in [0,1];
    mesh_vertices (M,3) float32, mesh_faces (F,3) int64, mesh_colors (M,3) float32.
    """

    sdf: np.ndarray
    deform: np.ndarray
    color: np.ndarray
    mesh_vertices: np.ndarray
    mesh_faces: np.ndarray
    mesh_colors: np.ndarray
    metrics: dict
    oracle: dict
    timings: dict
    warnings: list[str] = field(default_factory=list)
    iterations: int = 0
    rollbacks: int = 0
    resumed_from: int | None = None


# ---------------------------------------------------------------------- helpers
#: hulls with more facets are tested by exact signed distance to the hull's triangles
HULL_FACETS_HALFSPACE = 1024
#: elements of one (points x facets) block of the half-space test (32 MB as float64)
_HULL_BLOCK = 1 << 22


def _outside_hull(points: np.ndarray, gt_vertices: np.ndarray) -> np.ndarray:
    """(P,) bool: grid points strictly outside (by more than 1e-9) the GT's convex hull.

    Up to HULL_FACETS_HALFSPACE facets: every facet's half-space, in blocks of _HULL_BLOCK
    elements. A hull of more facets (a finely tessellated round shape: a 500k-face torus has
    49k, the closed bunny 3k) is asked for the signed distance of each point to its triangles
    (libigl's AABB tree, sign from the pseudo-normals, exact for a closed convex mesh):
    O(P log K) time and O(P) memory, where the half-space test is O(P K) in both."""
    try:
        hull = ConvexHull(gt_vertices)
    except Exception:  # flat / degenerate hull: nothing can be claimed outside
        return np.zeros(len(points), bool)
    eq = hull.equations                                  # (K, 4): n . x + c <= 0 inside
    if len(eq) > HULL_FACETS_HALFSPACE:
        return _outside_hull_distance(points, hull)
    out = np.zeros(len(points), bool)
    rows = max(1, _HULL_BLOCK // len(eq))
    for lo in range(0, len(points), rows):
        p = np.asarray(points[lo:lo + rows], np.float64)
        out[lo:lo + rows] = (p @ eq[:, :3].T + eq[:, 3] > 1e-9).any(1)
    return out


def _outside_hull_distance(points: np.ndarray, hull) -> np.ndarray:
    """`_outside_hull` by signed distance to the hull's triangles, oriented outwards (Qhull's
    simplices come in either order; its facet normals say which)."""
    import igl

    v = np.asarray(hull.points, np.float64)
    f = np.asarray(hull.simplices, np.int64).copy()
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    flip = np.einsum("ij,ij->i", n, hull.equations[:, :3]) < 0
    f[flip] = f[flip][:, ::-1]
    s, _, _, _ = igl.signed_distance(np.ascontiguousarray(points, np.float64), v, f,
                                     sign_type=igl.SIGNED_DISTANCE_TYPE_PSEUDONORMAL)
    return np.asarray(s) > 1e-9


def _grid_torch(grid: TetGrid, device=None):
    return (torch.from_numpy(np.ascontiguousarray(grid.vertices, np.float32)).to(device),
            torch.from_numpy(np.ascontiguousarray(grid.tets, np.int64)).to(device),
            torch.from_numpy(np.ascontiguousarray(grid.edges, np.int64)).to(device))


def _stage2_deform(grid: TetGrid, sdf: np.ndarray, deform_world: np.ndarray, h: float,
                   bound: float) -> np.ndarray:
    """Deformation (N,3) (world units) whose edge midpoints reproduce the stage-1 surface.

    Stage 2 places surface vertices at midpoints of crossing edges; solve
    min sum_e |(x_a + x_b)/2 - p_e|^2 + lam |D - D1|^2 by sparse least squares.
    """
    x0 = grid.vertices.astype(np.float64) + deform_world
    e = grid.edges
    sa, sb = sdf[e[:, 0]], sdf[e[:, 1]]
    cross = (sa < 0) != (sb < 0)
    if not cross.any():
        return deform_world
    ea, eb = e[cross, 0], e[cross, 1]
    ta = sa[cross] / (sa[cross] - sb[cross])
    p = x0[ea] + ta[:, None] * (x0[eb] - x0[ea])
    n, m = len(grid.vertices), len(ea)
    rows = np.repeat(np.arange(m), 2)
    cols = np.stack([ea, eb], 1).ravel()
    A = sp.csr_matrix((np.full(2 * m, 0.5), (rows, cols)), shape=(m, n))
    lam = 0.05
    M = sp.vstack([A, math.sqrt(lam) * sp.identity(n, format="csr")]).tocsr()
    out = np.empty_like(deform_world)
    g = grid.vertices.astype(np.float64)
    for k in range(3):
        # unknown: x = g + D ; residual A x - p, sqrt(lam)(x - x0)
        rhs = np.concatenate([p[:, k], math.sqrt(lam) * x0[:, k]])
        x = spla.lsqr(M, rhs, atol=1e-10, btol=1e-10, iter_lim=500)[0]
        out[:, k] = x - g[:, k]
    lim = bound * h * 0.98
    return np.clip(out, -lim, lim)


def _atanh_bounded(d_world: np.ndarray, bound_world: float) -> np.ndarray:
    return np.arctanh(np.clip(d_world / bound_world, -0.999, 0.999))


class _State:
    """Everything a checkpoint holds (parameters, optimiser, progress, RNG)."""

    def __init__(self, sdf, raw_deform, color, stage, it, lr_scale, rollbacks):
        self.sdf = sdf
        self.raw_deform = raw_deform
        self.color = color
        self.stage = stage
        self.it = it                      # global iteration already completed
        self.lr_scale = lr_scale
        self.rollbacks = rollbacks
        self.opt: torch.optim.Optimizer | None = None
        self.presolved: torch.Tensor | None = None   # raw_deform right after the pre-solve
        self.gen = torch.Generator().manual_seed(0)
        self.np_rng = np.random.default_rng(0)

    def make_optimizer(self, cfg: FitConfig) -> None:
        groups = [{"params": [self.raw_deform], "lr": cfg.lr_deform * self.lr_scale},
                  {"params": [self.color], "lr": cfg.lr_color * self.lr_scale}]
        if self.stage == 1:
            groups.insert(0, {"params": [self.sdf], "lr": cfg.lr_sdf * self.lr_scale})
        for g in groups:
            g["base_lr"] = g["lr"]
        self.opt = torch.optim.Adam(groups)

    def to_bytes(self, meta: dict) -> bytes:
        """torch.save of tensors, numbers, strings and plain containers only, so that
        `from_bytes` loads it with weights_only=True (no pickled objects)."""
        buf = io.BytesIO()
        torch.save({"sdf": self.sdf.detach().cpu().clone(),
                    "raw_deform": self.raw_deform.detach().cpu().clone(),
                    "color": self.color.detach().cpu().clone(), "stage": self.stage, "it": self.it,
                    "lr_scale": self.lr_scale, "rollbacks": self.rollbacks,
                    "opt": self.opt.state_dict(), "gen": self.gen.get_state(),
                    "np_rng": self.np_rng.bit_generator.state, "meta": meta,
                    "presolved": None if self.presolved is None
                    else self.presolved.detach().cpu()}, buf)
        return buf.getvalue()

    @classmethod
    def from_bytes(cls, data: bytes, cfg: FitConfig, device=None) -> tuple["_State", dict]:
        # CPU first: a checkpoint written on a GPU resumes anywhere. weights_only: tensors,
        # numbers, strings and plain containers, never a pickled object (it could run code)
        d = _check_ckpt(torch.load(io.BytesIO(data), weights_only=True, map_location="cpu"))
        dev = device if device is not None else torch.device("cpu")
        st = cls(d["sdf"].to(dev).requires_grad_(d["stage"] == 1),
                 d["raw_deform"].to(dev).requires_grad_(True),
                 d["color"].to(dev).requires_grad_(True), d["stage"], d["it"], d["lr_scale"],
                 d["rollbacks"])
        st.make_optimizer(cfg)
        st.opt.load_state_dict(d["opt"])
        st.gen.set_state(d["gen"])
        st.np_rng.bit_generator.state = d["np_rng"]
        pre = d.get("presolved")
        st.presolved = None if pre is None else pre.to(dev)
        return st, d["meta"]


def _finite(*ts: torch.Tensor) -> bool:
    return all(bool(torch.isfinite(t).all()) for t in ts)


# ---------------------------------------------------------------------- the fit
class ShapeFitter:
    """One shape, one grid, one config. `run()` returns a FitResult; resumable via workdir.
    callbacks: FitCallback instances, called in order at each place of the loop."""

    def __init__(self, shape, grid: TetGrid, config: FitConfig, workdir: str | Path | None = None,
                 log=None, source_hash: str | None = None,
                 callbacks: Sequence[FitCallback] = ()):
        if grid.resolution != config.resolution:
            config = FitConfig(**{**config.__dict__, "resolution": grid.resolution})
        self.shape, self.grid, self.cfg = shape, grid, config
        self.workdir = Path(workdir) if workdir is not None else None
        self.log = log or (lambda msg: None)
        self.h = float(grid.spacing)
        self.camera_config = dataclasses.replace(config.camera, resolution=config.render.resolution)
        self.dev = resolve_device(config.device)
        self.gv, self.tets, self.edges = _grid_torch(grid, self.dev)
        self.marcher = MarchingTets.from_grid(grid, device=self.dev)
        self.timings: dict[str, float] = {}
        self.warnings: list[str] = list(getattr(shape, "warnings", []))
        # what the work folder's checkpoint and target views belong to (shape_source_hash)
        self.source_hash = source_hash if source_hash is not None else shape_source_hash(shape)
        self.callbacks: list[FitCallback] = list(callbacks)
        self.reuse = GeometryReuse(config.reuse_faces, config.reuse_tol * self.h)

    # -- set-up shared by fresh and resumed fits
    def _prepare(self) -> None:
        cfg = self.cfg
        setup_mitsuba(cfg.render)
        t0 = time.perf_counter()
        self.renderer = Renderer(cfg.render)
        if cfg.iterations == 0:      # no rendered optimisation (the oracle preset): no targets
            self.targets = None
        else:
            cams = sample_cameras(self._views_in_budget(), self.camera_config, seed=cfg.seed)
            self.targets: TargetViews = load_or_render_targets(
                self.shape, cams, cfg.render, self.workdir, renderer=self.renderer,
                source_hash=self.source_hash)
        if self.targets is not None and self.dev.type != "cpu":   # views live where renders do
            self.targets = TargetViews(self.targets.views.to(self.dev), self.targets.cameras,
                                       [d.to(self.dev) for d in self.targets.dirs])
        self.timings["targets_s"] = time.perf_counter() - t0
        self._rss("targets")
        gt_v = np.asarray(self.shape.vertices, np.float64)
        pts, _, _ = self.shape.sample_surface(cfg.gt_points, seed=cfg.seed)
        self.gt_points = np.asarray(pts, np.float32)
        self.gt_tree = cKDTree(self.gt_points)
        self.outside = torch.from_numpy(_outside_hull(self.grid.vertices, gt_v)).to(self.dev)

    def _views_in_budget(self) -> int:
        """cfg.views, or fewer where they would not fit the memory budget (a warning says so)."""
        cfg = self.cfg
        budget, now = resolve_budget(cfg.memory_mb), rss_mb()
        n = views_within(budget, now, cfg.views, len(self.grid.tets),
                         cfg.render.resolution, cfg.render.spp)
        if budget is not None:
            self.timings["memory_budget_mb"] = budget
            self.timings["rss_setup_mb"] = None if now is None else round(now, 1)
        if n < cfg.views:
            self.warnings.append(f"memory budget {budget} MB: cached target views lowered "
                                 f"from {cfg.views} to {n}")
        return n

    def _init_state(self) -> _State:
        cfg, n = self.cfg, len(self.grid.vertices)
        t0 = time.perf_counter()
        # one winding-number evaluation and one AABB query of the GT at the grid vertices
        # (tetrapipe.fitting.oracle.gt_at_grid, kept for the oracle mesh at the end): the
        # oracle SDF, the parity sign and the initial colours all read it
        gt = gt_at_grid(self.shape, self.grid)
        use_marcher(self.grid, self.marcher)
        self.oracle_sdf = gt.query.signed_distance().astype(np.float32)
        if cfg.init == "winding" and cfg.parity:
            sdf = torch.from_numpy(presolve.parity_sdf(self.shape.vertices, self.shape.faces,
                                                       self.grid.vertices, query=gt.query))
        elif cfg.init == "winding":
            sdf = torch.from_numpy(self.oracle_sdf.copy())
        elif cfg.init == "random":
            g = torch.Generator().manual_seed(cfg.seed)
            sdf = torch.rand(n, generator=g) * 0.2 - 0.1
        else:
            raise ValueError(f"unknown init {cfg.init!r} (winding, random)")
        if cfg.open_band > 0:
            # open sheets: a thin inside band the grid can carry (projected back in stage 2)
            band, frac = presolve.open_band_sdf(self.shape.vertices, self.shape.faces,
                                                self.grid.vertices, sdf.numpy(),
                                                tau=cfg.open_band * self.h, eps=0.25 * self.h,
                                                method=WINDING_AUTO)
            sdf = torch.from_numpy(band)
            self.timings["open_area_fraction"] = frac
        color0 = torch.from_numpy(gt.colors.copy()).clamp(0, 1).to(self.dev)
        self.timings["init_s"] = time.perf_counter() - t0    # the initial colours included
        self.timings["init_winding"] = gt.query.method
        self._rss("init")
        sdf = sdf.to(self.dev)
        sdf[self.outside] = sdf[self.outside].abs().clamp(min=1e-3)
        st = _State(sdf.requires_grad_(True), torch.zeros(n, 3, device=self.dev, requires_grad=True),
                    color0.requires_grad_(True), stage=1, it=0, lr_scale=1.0, rollbacks=0)
        st.gen.manual_seed(cfg.seed)
        st.np_rng = np.random.default_rng(cfg.seed)
        st.make_optimizer(cfg)
        return st

    def _rss(self, phase: str) -> None:
        """timings["peak_rss_mb"][phase]: the process's peak RSS (VmHWM, MiB) at the end of
        `phase`; it only grows, so the phase where it rises is where the peak is."""
        mb = peak_rss_mb()
        if mb is not None:
            self.timings.setdefault("peak_rss_mb", {})[phase] = round(mb, 1)

    # -- geometry from parameters
    def _bound(self, stage: int) -> float:
        return (self.cfg.deform_bound1 if stage == 1 else self.cfg.deform_bound2) * self.h

    def _sdf_used(self, st: _State) -> torch.Tensor:
        if st.stage == 1:
            return st.sdf
        return torch.where(st.sdf < 0, -1.0, 1.0)

    def mesh(self, st: _State):
        deform = self._bound(st.stage) * torch.tanh(st.raw_deform)
        return self.marcher(self.gv + deform, self._sdf_used(st), st.color)

    # -- checkpoints
    def _ckpt_meta(self) -> dict:
        return {"config_hash": self.cfg.hash(), "grid_hash": self.grid.hash,
                "source_hash": self.source_hash}

    def _save(self, st: _State) -> None:
        if self.workdir is None:
            self._mem_ckpt = st.to_bytes(self._ckpt_meta())
            return
        atomic.write_bytes(self.workdir / CKPT_NAME, st.to_bytes(self._ckpt_meta()))

    def _load_ckpt_bytes(self) -> bytes | None:
        if self.workdir is None:
            return getattr(self, "_mem_ckpt", None)
        p = self.workdir / CKPT_NAME
        return p.read_bytes() if p.exists() else None

    def _try_resume(self) -> _State | None:
        data = self._load_ckpt_bytes() if self.workdir is not None else None
        if data is None:
            return None
        try:
            st, meta = _State.from_bytes(data, self.cfg, self.dev)
        except (pickle.UnpicklingError, CheckpointRefused) as exc:
            # not what _State.to_bytes writes (a pickled object, say): nothing of it was run;
            # the fresh state's checkpoint replaces it
            first = (str(exc).strip().splitlines() or [""])[0][:200]
            self.warnings.append(f"checkpoint refused (not a weights-only checkpoint), "
                                 f"restarted: {first}")
            return None
        except Exception as exc:  # corrupt checkpoint: start over, say so
            first = (str(exc).strip().splitlines() or [""])[0][:200]
            self.warnings.append(f"checkpoint unreadable, restarted: {first}")
            return None
        want = self._ckpt_meta()
        if {k: meta.get(k) for k in ("config_hash", "grid_hash")} != \
                {k: want[k] for k in ("config_hash", "grid_hash")}:
            self.warnings.append("checkpoint from another config/grid ignored")
            return None
        if meta.get("source_hash") != want["source_hash"]:
            # another shape's fit in this work folder, or the source changed since: its state
            # must not be continued (the fresh state's checkpoint replaces it)
            self.warnings.append("checkpoint of another source (sha256 differs) ignored, "
                                 "restarted from the ground truth")
            return None
        return st

    def _rollback(self, why: str) -> _State:
        data = self._load_ckpt_bytes()
        rollbacks = self._rollbacks + 1
        if data is None or rollbacks > self.cfg.max_rollbacks:
            raise ShapeError("diverged", getattr(self.shape, "path", None),
                             f"{why}; {rollbacks - 1} rollbacks")
        st, _ = _State.from_bytes(data, self.cfg, self.dev)
        st.rollbacks = rollbacks
        st.lr_scale *= 0.5
        st.make_optimizer(self.cfg)       # fresh moments at the lower rate
        self.reuse.reset()
        self._rollbacks = rollbacks
        self.warnings.append(f"rolled back to iteration {st.it} ({why}); lr x{st.lr_scale:g}")
        self.log(f"rollback {rollbacks}: {why} -> iteration {st.it}")
        return st

    def _enter_stage2(self, st: _State) -> None:
        with torch.no_grad():
            b1, b2 = self._bound(1), self._bound(2)
            d1 = (b1 * torch.tanh(st.raw_deform)).double().cpu().numpy()
            if self.cfg.presolve:   # the projection starts from the stage-1 deformation
                d2 = self._presolve(st, d1)
            else:
                d2 = _stage2_deform(self.grid, st.sdf.detach().double().cpu().numpy(), d1, self.h,
                                    self.cfg.deform_bound2)
            st.raw_deform = torch.from_numpy(_atanh_bounded(d2, b2).astype(np.float32)).to(self.dev)
            st.raw_deform.requires_grad_(True)
            st.sdf = torch.where(st.sdf < 0, -1.0, 1.0).detach()
            if self.cfg.presolve:
                st.presolved = st.raw_deform.detach().clone()
        st.stage = 2
        st.make_optimizer(self.cfg)

    def _presolve(self, st: _State, d_start: np.ndarray) -> np.ndarray:
        """Stage-2 deformation projected onto the GT, and colours by least squares (in place)."""
        cfg, h = self.cfg, self.h
        t0 = time.perf_counter()
        inside = st.sdf.detach().cpu().numpy() < 0
        gv = self.grid.vertices.astype(np.float64)
        ins_t = torch.from_numpy(inside).to(self.dev)
        as_t = lambda d: torch.from_numpy(d.astype(np.float32)).to(self.dev)  # noqa: E731
        _, faces, _ = presolve.marched_midpoints(self.marcher, self.gv, as_t(d_start), ins_t)
        gt_pts, _, _ = self.shape.sample_surface(max(2 * len(faces), 20_000), seed=cfg.seed + 1)
        d2, res = presolve.project_deformation(
            gv, self.grid.edges, inside, d_start, self.shape.vertices, self.shape.faces,
            bound=cfg.deform_bound2 * h * 0.98, rounds=cfg.presolve_rounds,
            trim=cfg.presolve_trim * h, gt_points=gt_pts, surface_faces=faces)
        self.timings["presolve_residuals"] = res
        if cfg.color_samples > 0:
            v, f, ve = presolve.marched_midpoints(self.marcher, self.gv, as_t(d2), ins_t)
            pts, fid, _, bary = self.shape.sample_surface(cfg.color_samples, seed=cfg.seed + 2,
                                                          return_bary=True)
            col = presolve.solve_colors(v, f, ve, self.grid.edges, len(gv), pts,
                                        self.shape.color_at(fid, bary),
                                        st.color.detach().cpu().numpy())
            st.color = torch.from_numpy(col).to(self.dev).requires_grad_(True)
        self.timings["presolve_s"] = time.perf_counter() - t0
        self._rss("stage1")     # the pre-solve's peak counts with stage 1 (its last step)
        return d2

    # -- one iteration
    def _step(self, st: _State, prof: dict) -> float:
        loss = self._loss(st, prof)
        t3 = time.perf_counter()
        if not _finite(loss):
            raise _NonFinite("non-finite loss")
        st.opt.zero_grad(set_to_none=True)
        loss.backward()
        t4 = time.perf_counter()
        prof["backward"] += t4 - t3
        st.opt.step()
        with torch.no_grad():
            st.color.clamp_(0, 1)
            if st.stage == 1:
                # GT convex hull: outside stays outside, every iteration (not once)
                st.sdf[self.outside] = st.sdf[self.outside].clamp(min=1e-3)
        prof["optimizer"] += time.perf_counter() - t4
        if not _finite(st.sdf, st.raw_deform, st.color):
            raise _NonFinite("non-finite parameters")
        return float(loss.detach())

    def _loss(self, st: _State, prof: dict) -> torch.Tensor:
        """The iteration's weighted loss (fitting/terms.py) on `views_per_iter` random views,
        as the callbacks leave it; sets the stage's decayed learning rates."""
        t = time.perf_counter
        t0 = t()
        v, f, c = self.mesh(st)
        t1 = t()
        prof["marching"] += t1 - t0
        if f.shape[0] == 0:
            raise _EmptyMesh()
        prof["faces"] = max(prof.get("faces", 0), int(f.shape[0]))
        idx = torch.randperm(len(self.targets.cameras), generator=st.gen)[:self.cfg.views_per_iter]
        cams = [self.targets.cameras[i] for i in idx.tolist()]
        pred = self.renderer.render(v, f, c, cams, timings=prof, rebuild=self._rebuild(st, v, f))
        tgt = self.targets.select(idx)
        dirs = torch.stack([self.targets.dirs[i] for i in idx.tolist()])
        t2 = t()
        step = terms.Step(self, st, v, f, c, pred, tgt, dirs, self._stage_progress(st))
        values, weights = terms.compute(step)
        self._decay_lr(st, step.frac)
        loss = weighted_sum(values, weights)
        for cb in self.callbacks:
            loss = cb.on_loss(self, st, loss, values)
        prof["losses"] += t() - t2
        return loss

    def _rebuild(self, st: _State, v: torch.Tensor, f: torch.Tensor) -> bool:
        """Whether this iteration rebuilds the BVH and the marched mesh's tree (always in
        stage 1 and below cfg.reuse_faces; fitting/reuse.py)."""
        if st.stage == 1 or not self.reuse.active(f):
            self.reuse.reset()
            return True
        force = st.it % self.cfg.checkpoint_every == 0 or st.it == self.cfg.iters_stage1
        return self.reuse.due(v, f, force=force)

    def _decay_lr(self, st: _State, frac: float) -> None:
        lr_final = self.cfg.lr_final
        if lr_final != 1.0:
            # cosine decay over the stage: Adam's step size, not the gradient, sets how finely
            # the end state can sit (a fixed lr jitters vertices by ~lr * bound)
            scale = lr_final + (1 - lr_final) * 0.5 * (1 + math.cos(math.pi * min(frac, 1.0)))
            for g in st.opt.param_groups:
                g["lr"] = g["base_lr"] * scale

    def _keep_best(self, st: _State) -> None:
        """End on the pre-solved geometry where the rendered refinement made it worse (exact
        chamfer on an independent sample); the refined colours stay either way."""
        def cd(raw):
            with torch.no_grad():
                v, f, _ = self.marcher(self.gv + self._bound(2) * torch.tanh(raw), self._sdf_used(st))
            return surface_metrics(v.cpu().numpy(), f.cpu().numpy(), self.shape.vertices, self.shape.faces,
                                   self.h, n_samples=20_000, seed=self.cfg.seed + 3)["chamfer_l1"]
        refined, pre = cd(st.raw_deform.detach()), cd(st.presolved)
        self.timings["keep_best_chamfer"] = {"presolve": pre, "refined": refined}
        if pre < refined:
            st.raw_deform = st.presolved.clone().requires_grad_(True)
            self.warnings.append(f"kept the pre-solved geometry (refinement: chamfer_l1 "
                                 f"{pre:.6f} -> {refined:.6f})")

    def _stage_progress(self, st: _State) -> float:
        cfg = self.cfg
        if st.stage == 1:
            return st.it / max(1, cfg.iters_stage1)
        return (st.it - cfg.iters_stage1) / max(1, cfg.iters_stage2)

    # -- public
    def run(self) -> FitResult:
        cfg = self.cfg
        t_start = time.perf_counter()
        torch.manual_seed(cfg.seed)
        self._prepare()
        st = self._try_resume()
        resumed_from = st.it if st is not None else None
        fresh = self._init_state()  # also computes the oracle SDF
        if st is None:
            st = fresh
            self._save(st)
        else:
            self.log(f"resumed at iteration {st.it} (stage {st.stage})")
        del fresh
        self._rollbacks = st.rollbacks
        st = self._optimise(st)
        self._save(st)
        t0 = time.perf_counter()
        result = self._finish(st, resumed_from)
        self.timings["metrics_s"] = time.perf_counter() - t0
        self._rss("metrics")
        self.timings["total_s"] = time.perf_counter() - t_start
        result.timings = dict(self.timings)
        result.iterations = st.it
        return result

    def _optimise(self, st: _State) -> _State:
        """The optimisation loop from `st` to cfg.iterations (stage switch, rollbacks,
        checkpoints, callbacks) and keep-best; the state it ends on (a rollback replaces it)."""
        cfg = self.cfg
        prof = {k: 0.0 for k in ("marching", "raycast", "shading", "antialias", "losses",
                                 "backward", "optimizer")}
        last_loss = float("nan")
        t_fit = time.perf_counter()
        it_start = st.it
        for cb in self.callbacks:
            cb.on_start(self, st)
        while st.it < cfg.iterations:
            if st.stage == 1 and st.it >= cfg.iters_stage1:
                self._enter_stage2(st)
                self._save(st)
            try:
                last_loss = self._step(st, prof)
            except _NonFinite as exc:
                st = self._rollback(str(exc))
                continue
            except _EmptyMesh:
                raise ShapeError("diverged", getattr(self.shape, "path", None),
                                 f"empty surface at iteration {st.it}") from None
            st.it += 1
            for cb in self.callbacks:
                cb.on_iteration(self, st, last_loss)
            if st.it % cfg.checkpoint_every == 0 or st.it == cfg.iters_stage1:
                self._save(st)
                self.log(f"it {st.it}/{cfg.iterations} loss {last_loss:.4f}")
        if st.stage == 1:   # zero stage-2 iterations: still finish on the sign-fixed surface
            self._enter_stage2(st)
        if cfg.keep_best and st.presolved is not None:
            self._keep_best(st)
        n_it = st.it - it_start
        self.timings["fit_s"] = time.perf_counter() - t_fit
        self._rss("stage2")
        self.timings["marched_faces"] = int(prof.pop("faces", 0))   # the most in one iteration
        self.timings["bvh_rebuilds"] = {"rebuilt": self.reuse.rebuilds, "kept": self.reuse.reuses}
        self.timings["per_iteration_ms"] = {k: 1e3 * v / max(1, n_it) for k, v in prof.items()}
        return st

    def _finish(self, st: _State, resumed_from) -> FitResult:
        with torch.no_grad():
            v, f, c = self.mesh(st)
            deform_h = (self._bound(st.stage) * torch.tanh(st.raw_deform)) / self.h
            sdf_out = self._sdf_used(st)
        v, f, c = v.cpu(), f.cpu(), c.cpu()
        v_np, f_np, c_np = v.numpy().astype(np.float32), f.numpy().astype(np.int64), c.numpy()
        metrics = self.evaluate(v_np, f_np, c, v)
        # oracle: GT signed distance at the undeformed grid + marching tets
        ov, of, oc = oracle_mesh(self.shape, self.grid, self.oracle_sdf)
        oracle = self.evaluate(ov, of, torch.from_numpy(oc), torch.from_numpy(ov))
        return FitResult(sdf=sdf_out.cpu().numpy().astype(np.float32),
                         deform=deform_h.cpu().numpy().astype(np.float32),
                         color=st.color.detach().cpu().numpy().astype(np.float32),
                         mesh_vertices=v_np, mesh_faces=f_np, mesh_colors=c_np.astype(np.float32),
                         metrics=metrics, oracle=oracle, timings={}, warnings=self.warnings,
                         rollbacks=st.rollbacks, resumed_from=resumed_from)

    def evaluate(self, v_np, f_np, colors: torch.Tensor, v: torch.Tensor) -> dict:
        """Quality metrics of a mesh against the GT (surface + held-out views)."""
        cfg = self.cfg
        m = surface_metrics(v_np, f_np, self.shape.vertices, self.shape.faces, self.h,
                            n_samples=cfg.metric_samples, seed=cfg.seed)
        cams = fixed_cameras(cfg.heldout_views, self.camera_config)
        gt = self._heldout_targets(cams)
        if len(f_np) == 0:
            pred = RenderOutput.empty_like(gt)
        else:
            with torch.no_grad():
                pred = self.renderer.render(v.to(self.dev), torch.from_numpy(f_np).to(self.dev),
                                            colors.to(self.dev), cams).to("cpu")
        m.update(image_metrics(pred.mask[:, 0, ..., 0].numpy(), pred.depth[:, 0, ..., 0].numpy(),
                               pred.color[:, 0].numpy(), gt.mask[:, 0, ..., 0].numpy(),
                               gt.depth[:, 0, ..., 0].numpy(), gt.color[:, 0].numpy()))
        return m

    def _heldout_targets(self, cams) -> RenderOutput:
        if not hasattr(self, "_heldout"):
            self._heldout = self.renderer.render_target(
                self.shape.vertices, self.shape.faces, self.shape.color_at, cams)
        return self._heldout


class _NonFinite(Exception):
    pass


class _EmptyMesh(Exception):
    pass


def fit_shape(shape, grid: TetGrid, config: FitConfig | None = None,
              workdir: str | Path | None = None, log=None,
              source_hash: str | None = None,
              callbacks: Sequence[FitCallback] = ()) -> FitResult:
    """Fit `shape` (an ingested, normalised Shape) onto `grid`.

    With a `workdir`, target views and checkpoints live there and an existing checkpoint of the
    same config, grid and source (`source_hash`; by default `shape_source_hash(shape)`: the
    source files' sha256 and the geometry) is resumed; any other checkpoint is replaced, with a
    warning. Raises ShapeError('diverged') when NaN/inf persists after
    `config.max_rollbacks` rollbacks (each halves the learning rate). callbacks: FitCallback
    instances (tetrapipe.fitting.callbacks), called in order.
    """
    return ShapeFitter(shape, grid, config or FitConfig.toy(), workdir, log=log,
                       source_hash=source_hash, callbacks=callbacks).run()
