"""Sample coloured meshes from a trained run: noise -> grid channels -> marching tets -> PLY/GLB.

`sample(run_dir, out_dir, count)` loads the run's checkpoint with its EMA weights, runs the
ancestral sampler (`Diffusion.sample`) once per sample, maps the (N, 7) channels back from
[-1, 1] (`pipeline.dataset.denormalize`), and extracts each mesh with the colour-carrying
marching tets on the deformed grid (grid vertex + deform * h) with the SDF's sign, as the
fit's records are made. Each sample is written as `sample_KKK.ply` and `.glb` (vertex
colours) and `sample_KKK.npz` (the raw channels, record layout), plus `preview.png` (one
rendered view per mesh, tiled) and `samples.json`; all atomically.

Seeds: sample k of a call with seed S draws its initial noise and its per-step noise from
one generator seeded S + k, so it does not depend on the count or on the other samples
(sample 3 of `--seed 0` is sample 0 of `--seed 3`).

Interpolation (`interpolate=(A, B)`, the paper's): F frames whose initial noises are the
spherical interpolation slerp(z_A, z_B, t), t = 0 .. 1, all sharing seed A's per-step noise
stream, so the frames change smoothly and frame 0 is the plain sample of seed A.
"""
from __future__ import annotations

import io
import json
import math
import time
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch

from pipeline import atomic
from pipeline.store import quantize_colors
from pipeline.devices import resolve_device

SAMPLES_NAME = "samples.json"
PREVIEW_NAME = "preview.png"
#: direction of the preview camera (elevated three-quarter view), at PREVIEW_RADIUS
PREVIEW_DIR = (0.55, 0.45, 0.70)
PREVIEW_RADIUS = 3.2


# ---------------------------------------------------------------------------- noise
def seed_noise(seed: int, shape: Sequence[int]) -> tuple[torch.Tensor, torch.Generator]:
    """(initial noise `shape` float32, the generator after drawing it) for one seed."""
    gen = torch.Generator().manual_seed(int(seed))
    return torch.randn(tuple(shape), generator=gen), gen


def slerp(a: torch.Tensor, b: torch.Tensor, t: float | torch.Tensor) -> torch.Tensor:
    """Spherical interpolation between two noise tensors of the same shape (flattened angle).

    t = 0 gives a, t = 1 gives b; the norm moves smoothly between |a| and |b| (Gaussian
    noise keeps its typical norm, which a straight line would shrink). Nearly parallel
    inputs fall back to the straight line.
    """
    a64, b64 = a.double().reshape(-1), b.double().reshape(-1)
    cos = torch.dot(a64, b64) / (a64.norm() * b64.norm()).clamp_min(1e-30)
    theta = torch.arccos(cos.clamp(-1.0, 1.0))
    t = torch.as_tensor(t, dtype=torch.float64)
    if float(theta) < 1e-4:
        out = (1 - t) * a64 + t * b64
    else:
        s = torch.sin(theta)
        out = torch.sin((1 - t) * theta) / s * a64 + torch.sin(t * theta) / s * b64
    return out.reshape(a.shape).to(a.dtype)


# ---------------------------------------------------------------------------- meshes
def extract_mesh(raw: np.ndarray, grid) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mesh of one sample's raw channels, as records are made.

    raw (N, 7) float: sdf, deform (units of h), colour; grid: its `TetGrid`. Returns verts
    (M, 3) float32 (grid vertex + deform * h, interpolated at the sign crossings),
    faces (F, 3) int64, colours (M, 3) float32 in [0, 1].
    """
    from pipeline.marching import marching_tets

    raw = torch.as_tensor(np.asarray(raw, np.float32))
    pos = torch.from_numpy(grid.vertices.astype(np.float32)) + raw[:, 1:4] * float(grid.spacing)
    sign = torch.where(raw[:, 0] < 0, -1.0, 1.0)
    tets = torch.from_numpy(np.ascontiguousarray(grid.tets, np.int64))
    v, f, c = marching_tets(pos, tets, sign, features=raw[:, 4:7].clamp(0.0, 1.0))
    return v.numpy().astype(np.float32), f.numpy().astype(np.int64), c.numpy().astype(np.float32)


def glb_bytes(vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray) -> bytes:
    """Binary glTF of a mesh with RGBA8 vertex colours (COLOR_0). colors (M, 3) in [0, 1]."""
    import trimesh

    rgba = np.concatenate([quantize_colors(colors),
                           np.full((len(colors), 1), 255, np.uint8)], 1)
    mesh = trimesh.Trimesh(np.asarray(vertices, np.float64), np.asarray(faces, np.int64),
                           vertex_colors=rgba, process=False)
    return mesh.export(file_type="glb")


def write_mesh(stem: Path, vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray) -> dict:
    """STEM.ply + STEM.glb, atomically; returns their paths."""
    from pipeline.store import ply_bytes

    ply, glb = stem.with_suffix(".ply"), stem.with_suffix(".glb")
    atomic.write_bytes(ply, ply_bytes(vertices, faces, colors))
    atomic.write_bytes(glb, glb_bytes(vertices, faces, colors))
    return {"ply": str(ply), "glb": str(glb)}


def preview_grid(meshes: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]], tile: int = 128,
                 columns: int | None = None, labels: Sequence[str] | None = None) -> bytes:
    """PNG of each mesh's colour (first depth layer, white background) from one fixed view,
    tiled row by row (`columns` default ceil(sqrt(n))); empty meshes give a grey tile."""
    from PIL import Image, ImageDraw

    from fitting.camera import look_at
    from fitting.render import Renderer, RenderConfig

    n = len(meshes)
    cols = columns or max(1, math.ceil(math.sqrt(n)))
    rows = max(1, math.ceil(n / cols))
    sheet = Image.new("RGB", (cols * tile, rows * tile), (255, 255, 255))
    eye = np.asarray(PREVIEW_DIR) / np.linalg.norm(PREVIEW_DIR) * PREVIEW_RADIUS
    cam = look_at(eye, resolution=tile)
    renderer = None
    for k, (v, f, c) in enumerate(meshes):
        if len(f) == 0:
            img = np.full((tile, tile, 3), 200, np.uint8)
        else:
            renderer = renderer or Renderer(RenderConfig(resolution=tile, antialias=False))
            with torch.no_grad():
                out = renderer.render(torch.from_numpy(np.asarray(v, np.float32)),
                                      torch.from_numpy(np.asarray(f, np.int64)),
                                      torch.from_numpy(np.asarray(c, np.float32)), [cam])
            m = out.mask[0, 0]
            rgb = out.color[0, 0].clamp(0, 1) * m + (1 - m)
            img = (rgb.numpy() * 255 + 0.5).astype(np.uint8)
        sheet.paste(Image.fromarray(img), ((k % cols) * tile, (k // cols) * tile))
        if labels is not None:
            ImageDraw.Draw(sheet).text(((k % cols) * tile + 3, (k // cols) * tile + 2),
                                       str(labels[k]), fill=(0, 0, 0))
    buf = io.BytesIO()
    sheet.save(buf, format="PNG")
    return buf.getvalue()


# ---------------------------------------------------------------------------- the run
class LoadedRun:
    """A run's EMA model, diffusion, grid and facts, ready to sample.

    run_dir: the training run folder (checkpoint.pt). ema: load the EMA weights (default)
    or the raw ones. model_factory: as for `diffusion.train.train`; a custom one is
    called with the checkpoint's model-config dict.
    """

    def __init__(self, run_dir: str | Path, ema: bool = True,
                 model_factory: Callable | None = None, threads: int | None = 1,
                 device: str = "cpu"):
        from pipeline.grid import make_grid
        from diffusion.process import EMA, Diffusion, DiffusionConfig
        from diffusion.train import (CHECKPOINT_NAME, default_model_factory,
                                          load_checkpoint, make_pruning, model_config_from_dict)

        if threads:
            torch.set_num_threads(threads)
        self.run_dir = Path(run_dir)
        path = self.run_dir / CHECKPOINT_NAME
        if not path.is_file():
            raise FileNotFoundError(f"{path} is missing: train first")
        ck = load_checkpoint(path)
        self.checkpoint = ck
        self.data = ck["data"]
        self.step = int(ck["step"])
        self.resolution = int(self.data["resolution"])
        grid0 = None             # a run on a grid file keeps a copy of it (see train)
        if self.data.get("grid_file"):
            from pipeline.grid import grid_from_doc

            grid0 = grid_from_doc({"file": self.data["grid_file"], "hash": self.data["grid_hash"]},
                                  self.run_dir)
        self.pruning = None
        pr = ck.get("pruning")
        if pr is not None:
            # the same pruning as in training: rebuilt from the saved level-0 core
            mcfg = model_config_from_dict(ck["model_config"])
            self.pruning = make_pruning(mcfg, self.resolution, pr["mode"],
                                        core0=pr["core0"].numpy().astype(bool), grid=grid0)
            model = default_model_factory(mcfg, self.resolution, self.pruning)
        elif model_factory is None:
            model = default_model_factory(model_config_from_dict(ck["model_config"]),
                                          self.resolution, grid=grid0)
        else:
            model = model_factory(ck["model_config"], self.resolution)
        model.load_state_dict(ck["model"])
        if ema:
            e = EMA(model, decay=float(ck["train_config"]["ema_decay"]))
            e.load_state_dict(ck["ema"])
            e.copy_to(model)
        self.device = resolve_device(device)
        model.to(self.device).eval()
        self.model = model
        self.diffusion = Diffusion(DiffusionConfig(**ck["diffusion_config"]))
        self.grid = grid0 if grid0 is not None else make_grid(self.resolution)
        if self.grid.hash != self.data["grid_hash"]:
            raise ValueError(f"grid R={self.resolution} of this code differs from the run's")
        self.num_vertices = int(self.data["num_vertices"])
        # the sampler runs on the kept vertices of a pruned run
        self.model_vertices = self.num_vertices if self.pruning is None else len(self.pruning.index)
        self.deform_bound = float(self.data["deform_bound"])

    @torch.no_grad()
    def generate(self, noise: torch.Tensor, generator: torch.Generator, steps: int) -> np.ndarray:
        """Raw channels (N, 7) float32 of one sample (on the full grid) from its initial
        noise (model_vertices, 7)."""
        from pipeline.dataset import denormalize

        x = self.diffusion.sample(self.model, (1, *noise.shape), steps, generator=generator,
                                  noise=noise[None].to(self.device))[0].cpu()
        if self.pruning is not None:
            x = self.pruning.unprune(x)       # dropped vertices: sdf sign of their region
        return denormalize(x.numpy(), self.deform_bound)


def sample(run_dir: str | Path, out_dir: str | Path, count: int = 4, steps: int = 32,
           seed: int = 0, interpolate: tuple[int, int] | None = None, frames: int = 8, *,
           ema: bool = True, preview: bool = True, preview_tile: int = 128,
           model_factory: Callable | None = None,
           progress: Callable[[dict], None] | None = None, device: str = "cpu") -> dict:
    """Write `count` sampled meshes (or `frames` interpolation frames) into out_dir.

    Returns the samples.json document: {"run_dir", "step", "steps", "seed", "interpolate",
    "samples": [{"name", "seed" | "t", "ply", "glb", "npz", "vertices", "faces",
    "seconds"}], "preview", "seconds_per_sample"}.
    """
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    run = LoadedRun(run_dir, ema=ema, model_factory=model_factory, device=device)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    emit = progress or (lambda _e: None)
    shape = (run.model_vertices, 7)
    if interpolate is not None:
        if frames < 2:
            raise ValueError(f"interpolation needs frames >= 2, got {frames}")
        a, b = (int(s) for s in interpolate)
        za, gen_a = seed_noise(a, shape)
        zb, _ = seed_noise(b, shape)
        state = gen_a.get_state()
        ts = np.linspace(0.0, 1.0, frames)
        jobs = []
        for k, t in enumerate(ts):
            g = torch.Generator()
            g.set_state(state)                  # every frame: seed A's step noise
            jobs.append((f"frame_{k:03d}", {"t": float(t)}, slerp(za, zb, float(t)), g))
    else:
        if count < 1:
            raise ValueError(f"count must be >= 1, got {count}")
        jobs = []
        for k in range(count):
            z, g = seed_noise(seed + k, shape)
            jobs.append((f"sample_{k:03d}", {"seed": seed + k}, z, g))
    entries, meshes = [], []
    t_all = time.perf_counter()
    for k, (name, tag, z, g) in enumerate(jobs):
        t0 = time.perf_counter()
        raw = run.generate(z, g, steps)
        v, f, c = extract_mesh(raw, run.grid)
        seconds = time.perf_counter() - t0
        stem = out_dir / name
        paths = write_mesh(stem, v, f, c)
        atomic.save_npz(stem.with_suffix(".npz"), sdf=raw[:, 0].copy(), deform=raw[:, 1:4].copy(),
                        color=np.clip(raw[:, 4:7], 0, 1))
        entries.append({"name": name, **tag, **paths, "npz": str(stem.with_suffix(".npz")),
                        "vertices": int(len(v)), "faces": int(len(f)), "seconds": seconds})
        meshes.append((v, f, c))
        emit({"event": "sample", "done": k + 1, "total": len(jobs), "name": name,
              "faces": int(len(f))})
    elapsed = time.perf_counter() - t_all
    doc = {"run_dir": str(run.run_dir), "step": run.step, "steps": steps, "seed": seed,
           "interpolate": list(interpolate) if interpolate is not None else None,
           "ema": ema, "resolution": run.resolution, "samples": entries,
           "device": str(run.device),
           "seconds_per_sample": float(np.mean([e["seconds"] for e in entries])),
           "seconds": elapsed, "preview": None}
    if preview:
        labels = ([f"t={e['t']:.2f}" for e in entries] if interpolate is not None
                  else [str(e["seed"]) for e in entries])
        cols = len(meshes) if interpolate is not None and len(meshes) <= 8 else None
        atomic.write_bytes(out_dir / PREVIEW_NAME, preview_grid(meshes, preview_tile, cols, labels))
        doc["preview"] = str(out_dir / PREVIEW_NAME)
    atomic.write_json(out_dir / SAMPLES_NAME, doc)
    return doc


def read_mesh(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (V, 3) float64, faces (F, 3) int64) of a PLY / GLB / OBJ / OFF / STL file,
    as stored (no normalisation: samples and fitted records share the dataset's frame).
    Raises pipeline.errors.ShapeError naming the file when it cannot be read."""
    import trimesh

    from pipeline.errors import ShapeError

    path = Path(path)
    try:
        m = trimesh.load(path, force="mesh", process=False)
    except Exception as exc:                   # trimesh raises many types for bad files
        raise ShapeError("unreadable", path, f"{type(exc).__name__}: {exc}") from None
    v = np.asarray(getattr(m, "vertices", np.zeros((0, 3))), np.float64).reshape(-1, 3)
    f = np.asarray(getattr(m, "faces", np.zeros((0, 3))), np.int64).reshape(-1, 3)
    if not np.isfinite(v).all():
        raise ShapeError("non_finite", path)
    return v, f


# ---------------------------------------------------------------------------- memorisation
def training_shapes(dataset_root: str | Path, split: str | None = None, gt: bool = True) -> list[dict]:
    """The training shapes of a build output, as meshes in the dataset's frame.

    Per shape of the consolidated split (the one `train` uses): {"key", "fit": (V, F) of
    its record's mesh.ply (the fitted mesh, what the model learns), "gt": (V, F) of the
    source mesh normalised as the build normalised it (pipeline.ingest.load_shape; None
    when gt=False), "fit_chamfer_l1": the record's own metrics.chamfer_l1 (fit vs GT),
    "h": grid spacing}.
    """
    from pipeline import manifest as mf
    from pipeline import store
    from pipeline.ingest import load_shape
    from diffusion.train import load_training_set

    ds, folder = load_training_set(dataset_root, split)
    out = []
    for key in ds.keys:
        synset, model_id = key.split("/", 1)
        rec = mf.record_folder(folder.parent, synset, model_id)
        meta = json.loads((rec / store.META_NAME).read_text())
        g = None
        if gt:
            shape = load_shape(meta["source"])
            if not np.allclose(shape.transform, np.asarray(meta["transform"]), atol=1e-9):
                raise ValueError(f"{meta['source']}: normalisation differs from the record's")
            g = (shape.vertices, shape.faces)
        out.append({"key": key, "fit": read_mesh(rec / store.MESH_NAME), "gt": g,
                    "fit_chamfer_l1": float(meta["metrics"]["chamfer_l1"]),
                    "h": float(meta["grid"]["spacing"])})
    return out


def chamfer_to_training(meshes: Sequence[tuple[np.ndarray, np.ndarray]], shapes: list[dict],
                        n_samples: int = 100_000, seed: int = 0) -> list[dict]:
    """For each mesh (V, F): chamfer-L1 (pipeline.surface_metrics, same frame) to every
    training shape's fitted mesh and GT, and the nearest one (by the GT when available).

    Returns per mesh {"nearest", "chamfer_l1_fit", "chamfer_l1_gt", "fit_chamfer_l1",
    "ratio_gt" (chamfer_l1_gt / the shape's own fit chamfer), "all": {key: {...}}}.
    """
    from pipeline.surface_metrics import surface_metrics

    rows = []
    for v, f in meshes:
        per = {}
        for s in shapes:
            m = {"fit": surface_metrics(v, f, *s["fit"], s["h"], n_samples, seed)["chamfer_l1"]}
            if s["gt"] is not None:
                m["gt"] = surface_metrics(v, f, *s["gt"], s["h"], n_samples, seed)["chamfer_l1"]
            per[s["key"]] = m
        by = "gt" if all(s["gt"] is not None for s in shapes) else "fit"
        key = min(per, key=lambda k: per[k][by])
        own = next(s["fit_chamfer_l1"] for s in shapes if s["key"] == key)
        gt = per[key].get("gt")
        rows.append({"nearest": key, "chamfer_l1_fit": per[key]["fit"], "chamfer_l1_gt": gt,
                     "fit_chamfer_l1": own, "ratio_gt": None if gt is None else gt / own,
                     "ratio_fit": per[key]["fit"] / own, "all": per})
    return rows
