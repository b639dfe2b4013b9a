"""Sample coloured meshes from a trained run: noise -> grid channels -> marching tets -> PLY/GLB.

`sample(run_dir, out_dir, count)` loads the run's checkpoint with its EMA weights, runs the
ancestral sampler (`Diffusion.sample`) once per sample, maps the (N, 7) channels back from
[-1, 1] (`tetrapipe.pipeline.dataset.denormalize`), and extracts each mesh with the colour-carrying
marching tets on the deformed grid (`tetrapipe.diffusion.extract.extract_mesh`), as the fit's records
are made. Each sample is written as `sample_KKK.ply` and `.glb` (vertex colours,
`tetrapipe.pipeline.meshio.write_mesh`) and `sample_KKK.npz` (the raw channels, record layout), plus
`samples.json` and, when the caller passes a preview function, `preview.png`; all atomically.

Previews: this module does not render (the model layer never imports the renderer); the
caller passes one, e.g. `tetrapipe.fitting.preview.preview_grid` (what `tetrapipe sample` uses).

Seeds: sample k of a call with seed S draws its initial noise and its per-step noise from
one generator seeded S + k, so it does not depend on the count or on the other samples
(sample 3 of `--seed 0` is sample 0 of `--seed 3`).

Interpolation (`interpolate=(A, B)`, the paper's): F frames whose initial noises are the
spherical interpolation slerp(z_A, z_B, t), t = 0 .. 1, all sharing seed A's per-step noise
stream, so the frames change smoothly and frame 0 is the plain sample of seed A.

Guidance (`guide=Guidance(...)`, tetrapipe.diffusion.guidance): test-time guidance of each
reverse step's mean prediction towards a volume, extent, mean colour or picture (the last
through a renderer the caller injects, as for previews). Each sample's entry then has
"guidance": {"applied", "skipped" (steps with no surface, never an error), "first_loss",
"last_loss", "trace" (per step: t, weight, loss and each term's loss and value)}, and the
document "guide" (the spec) and "guide_skipped" (the total). A guidance that cannot move
anything (weight 0) installs no guide: the samples are bit-identical to unguided ones.
Every entry has "measures" (volume, extent, area, mean colour of its written mesh).

Conditions (a conditional run, tetrapipe.diffusion.condition): `label=` (a synset of the
run) or `image=` (a picture, embedded as the run's training renders were), with classifier-
free guidance `cfg_scale` (1: the plain conditional model); the document then has
"condition": {"label", "image", "cfg_scale"}. No condition on a conditional run samples its
unconditional (null-condition) model.

Mesh extraction, mesh files and the memorisation metrics live in tetrapipe.diffusion.extract,
tetrapipe.pipeline.meshio and diffusion.memorise.
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch

from tetrapipe.diffusion.condition import condition_input, sampler_model
from tetrapipe.diffusion.extract import extract_mesh
from tetrapipe.diffusion.guidance import Guidance, GuideContext, GuideRun, mesh_measures
from tetrapipe.diffusion.process import EMA, Diffusion, DiffusionConfig
from tetrapipe.diffusion.train import (
    CHECKPOINT_NAME,
    check_run_checkpoint,
    default_model_factory,
    load_checkpoint,
    make_pruning,
    model_config_from_dict,
)
from tetrapipe.pipeline import atomic
from tetrapipe.pipeline.dataset import denormalize
from tetrapipe.pipeline.devices import resolve_device
from tetrapipe.pipeline.grid import grid_from_doc, make_grid
from tetrapipe.pipeline.meshio import write_mesh

SAMPLES_NAME = "samples.json"
PREVIEW_NAME = "preview.png"

#: a preview function: (meshes [(verts (V, 3) float, faces (F, 3) int, colours (V, 3) float
#: in [0, 1])], tile pixels, columns or None, labels) -> PNG bytes
PreviewFn = Callable[[Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]], int, int | None,
                      Sequence[str]], bytes]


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



# ---------------------------------------------------------------------------- the run
class LoadedRun:
    """A run's EMA model, diffusion, grid and facts, ready to sample.

    run_dir: the training run folder (checkpoint.pt). ema: load the EMA weights (default)
    or the raw ones. model_factory: as for `tetrapipe.diffusion.train.train`; a custom one is
    called with the checkpoint's model-config dict.
    """

    def __init__(self, run_dir: str | Path, ema: bool = True,
                 model_factory: Callable | None = None, threads: int | None = 1,
                 device: str = "cpu"):
        if threads:
            torch.set_num_threads(threads)
        self.run_dir = Path(run_dir)
        path = self.run_dir / CHECKPOINT_NAME
        if not path.is_file():
            raise FileNotFoundError(f"{path} is missing: train first")
        ck = load_checkpoint(path)
        # values checked before anything is built (a custom factory's config is its own)
        check_run_checkpoint(ck, path, default_model=model_factory is None or
                             ck.get("pruning") is not None)
        self.checkpoint = ck
        self.data = ck["data"]
        self.step = int(ck["step"])
        self.resolution = int(self.data["resolution"])
        grid0 = None             # a run on a grid file keeps a copy of it (see train)
        if self.data.get("grid_file"):
            grid0 = grid_from_doc({"file": self.data["grid_file"], "hash": self.data["grid_hash"]},
                                  self.run_dir)
        generated = None
        if grid0 is None:        # the grid (and its hash) before the model
            generated = make_grid(self.resolution)
            if generated.hash != self.data["grid_hash"]:
                raise ValueError(f"{path}: grid R={self.resolution} of this code differs from "
                                 f"the run's (hash {str(self.data['grid_hash'])[:12]})")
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
        self.grid = grid0 if grid0 is not None else generated
        if self.grid.hash != self.data["grid_hash"]:
            raise ValueError(f"grid R={self.resolution} of this code differs from the run's")
        self.num_vertices = int(self.data["num_vertices"])
        # the sampler runs on the kept vertices of a pruned run
        self.model_vertices = self.num_vertices if self.pruning is None else len(self.pruning.index)
        self.deform_bound = float(self.data["deform_bound"])

    @torch.no_grad()
    def generate(self, noise: torch.Tensor, generator: torch.Generator, steps: int,
                 eta: float = 1.0, guide: GuideRun | None = None, net=None) -> np.ndarray:
        """Raw channels (N, 7) float32 of one sample (on the full grid) from its initial
        noise (model_vertices, 7); eta: `Diffusion.sample`'s (1 ancestral, 0 DDIM); guide:
        its test-time guidance (`guide_run`) or None; net: what the sampler calls instead
        of the model (a conditional model with its condition, `sampler_model`)."""
        x = self.diffusion.sample(net or self.model, (1, *noise.shape), steps, generator=generator,
                                  noise=noise[None].to(self.device), eta=eta,
                                  guide=guide)[0].cpu()
        if self.pruning is not None:
            x = self.pruning.unprune(x)       # dropped vertices: sdf sign of their region
        return denormalize(x.numpy(), self.deform_bound)

    def sampler_net(self, label: str | None = None, image=None, cfg_scale: float = 1.0):
        """(what the sampler calls: None for the model itself, or a conditional model with
        its condition, `sampler_model`; the samples.json entries of the condition: {} or
        {"condition": {"label", "image", "cfg_scale"}}). ValueError for a condition this run
        does not take, or a cfg_scale other than 1 without one."""
        state = self.checkpoint.get("condition")
        cond = condition_input(state, self.run_dir, label, image)
        if cond is None and float(cfg_scale) != 1.0:
            raise ValueError("cfg_scale needs a condition (label or image)")
        if state is None:
            return None, {}
        net = sampler_model(self.model, None if cond is None else cond.to(self.device), cfg_scale)
        return net, {"condition": {"label": label, "image": None if image is None else str(image),
                                   "cfg_scale": float(cfg_scale)}}

    def guide_context(self) -> GuideContext:
        """The map from this run's sampler space to meshes, for guidance (built once)."""
        if getattr(self, "_guide_ctx", None) is None:
            self._guide_ctx = GuideContext(self.diffusion, self.grid, self.deform_bound,
                                           self.pruning, clip=self.diffusion.config.clip_x,
                                           device=self.device)
        return self._guide_ctx

    def guide_run(self, guidance: Guidance | None, log: Callable[[dict], None] | None = None):
        """A fresh per-sample guide, or None when guidance is None or cannot move anything."""
        if guidance is None or not guidance.active:
            return None
        return GuideRun(guidance, self.guide_context(), log=log)


def _check_sample_args(steps: int, eta: float, guide, preview) -> None:
    """`sample`'s argument checks that need no run (ValueError / TypeError)."""
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    if not 0.0 <= eta <= 1.0:
        raise ValueError(f"eta must be in [0, 1], got {eta}")
    if guide is not None and not isinstance(guide, Guidance):
        raise TypeError(f"guide must be None or a tetrapipe.diffusion.guidance.Guidance, got "
                        f"{type(guide).__name__}")
    if preview is True or (preview not in (None, False) and not callable(preview)):
        raise TypeError(f"preview must be None, False or a preview function such as "
                        f"tetrapipe.fitting.preview.preview_grid, got {preview!r}: tetrapipe.diffusion.sample "
                        f"does not render")


def _jobs(shape: tuple[int, int], count: int, seed: int, interpolate: tuple[int, int] | None,
          frames: int) -> list[tuple[str, dict, torch.Tensor, torch.Generator]]:
    """(name, tag, initial noise (N, 7), step-noise generator) per sample: seeds seed..
    seed+count-1, or `frames` slerp frames between the two seeds of `interpolate`, all
    drawing seed A's step noise."""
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
        return jobs
    if count < 1:
        raise ValueError(f"count must be >= 1, got {count}")
    jobs = []
    for k in range(count):
        z, g = seed_noise(seed + k, shape)
        jobs.append((f"sample_{k:03d}", {"seed": seed + k}, z, g))
    return jobs


def _sample_one(run: LoadedRun, stem: Path, z: torch.Tensor, g: torch.Generator, steps: int,
                eta: float, guide: Guidance | None, emit: Callable[[dict], None], net=None):
    """Generate one sample and write stem.ply / .glb / .npz: (its samples.json entry without
    name and tag, (verts, faces, colours) for the preview). net: the sampler's model
    (LoadedRun.sampler_net: a conditional run's condition and CFG; None: the run's model)."""
    name = stem.name
    t0 = time.perf_counter()
    gr = run.guide_run(guide, log=lambda rec: emit({"event": "guide", "name": name, **rec}))
    raw = run.generate(z, g, steps, eta=eta, guide=gr, net=net)
    if not np.isfinite(raw).all():       # nothing written for a diverged sample
        raise ValueError(f"{run.run_dir}: sample {name} has non-finite values (a diverged "
                         f"model or a bad checkpoint); nothing written for it")
    v, f, c = extract_mesh(raw, run.grid)
    seconds = time.perf_counter() - t0
    paths = write_mesh(stem, v, f, c)
    atomic.save_npz(stem.with_suffix(".npz"), sdf=raw[:, 0].copy(), deform=raw[:, 1:4].copy(),
                    color=np.clip(raw[:, 4:7], 0, 1))
    entry = {**paths, "npz": str(stem.with_suffix(".npz")), "vertices": int(len(v)),
             "faces": int(len(f)), "seconds": seconds, "measures": mesh_measures(v, f, c)}
    if gr is not None:
        entry["guidance"] = gr.summary()
    return entry, (v, f, c)


def sample(run_dir: str | Path, out_dir: str | Path, count: int = 4, steps: int = 32,
           seed: int = 0, interpolate: tuple[int, int] | None = None, frames: int = 8, *,
           ema: bool = True, preview: PreviewFn | None = None, preview_tile: int = 128,
           model_factory: Callable | None = None,
           progress: Callable[[dict], None] | None = None, device: str = "cpu",
           eta: float = 1.0, guide: Guidance | None = None, label: str | None = None,
           image: str | Path | None = None, cfg_scale: float = 1.0) -> dict:
    """Write `count` sampled meshes (or `frames` interpolation frames) into out_dir.

    label / image / cfg_scale: a conditional run's condition and classifier-free guidance
    scale (module docstring); ValueError for a condition the run does not take.

    eta: the sampler's noise scale (`Diffusion.sample`: 1 ancestral, 0 deterministic DDIM).
    guide: None or a `tetrapipe.diffusion.guidance.Guidance` (module docstring); progress
    then also gets {"event": "guide", "name", ...one trace record} per guided step.

    preview: None or False (no preview.png), or a preview function (`PreviewFn`, e.g.
    `tetrapipe.fitting.preview.preview_grid`), called once after sampling as
    `preview(meshes, preview_tile, columns, labels)` with one (verts (V, 3) float32,
    faces (F, 3) int64, colours (V, 3) float32 in [0, 1]) per sample, columns None (the
    function's default) or the frame count (one row for up to 8 interpolation frames), and
    labels the seeds (or "t=0.25" for frames); the PNG bytes it returns are written to
    out_dir/preview.png. `preview=True` is refused (TypeError): this module has no renderer.

    Returns the samples.json document: {"run_dir", "step", "steps", "seed", "interpolate",
    "samples": [{"name", "seed" | "t", "ply", "glb", "npz", "vertices", "faces",
    "seconds"}], "preview", "seconds_per_sample"}.
    """
    _check_sample_args(steps, eta, guide, preview)
    run = LoadedRun(run_dir, ema=ema, model_factory=model_factory, device=device)
    net, cond_doc = run.sampler_net(label, image, cfg_scale)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    emit = progress or (lambda _e: None)
    jobs = _jobs((run.model_vertices, 7), count, seed, interpolate, frames)
    entries, meshes = [], []
    t_all = time.perf_counter()
    for k, (name, tag, z, g) in enumerate(jobs):
        entry, mesh = _sample_one(run, out_dir / name, z, g, steps, eta, guide, emit, net)
        entries.append({"name": name, **tag, **entry})
        meshes.append(mesh)
        emit({"event": "sample", "done": k + 1, "total": len(jobs), "name": name,
              "faces": entry["faces"]})
    elapsed = time.perf_counter() - t_all
    doc = {"run_dir": str(run.run_dir), "step": run.step, "steps": steps, "seed": seed,
           "eta": eta,
           "interpolate": list(interpolate) if interpolate is not None else None,
           "ema": ema, "resolution": run.resolution, "samples": entries,
           "device": str(run.device),
           "seconds_per_sample": float(np.mean([e["seconds"] for e in entries])),
           "seconds": elapsed, "preview": None,
           "guide": guide.to_dict() if guide is not None else None,
           "guide_skipped": sum(e.get("guidance", {}).get("skipped", 0) for e in entries)}
    doc.update(cond_doc)
    if preview not in (None, False):
        labels = ([f"t={e['t']:.2f}" for e in entries] if interpolate is not None
                  else [str(e["seed"]) for e in entries])
        cols = len(meshes) if interpolate is not None and len(meshes) <= 8 else None
        atomic.write_bytes(out_dir / PREVIEW_NAME, preview(meshes, preview_tile, cols, labels))
        doc["preview"] = str(out_dir / PREVIEW_NAME)
    atomic.write_json(out_dir / SAMPLES_NAME, doc)
    return doc
