"""The `sample` Prefect flow: tetrapipe.diffusion.sample.sample with progress and summary artifacts.

`tetrapipe sample RUN OUT [--count K] [--steps 32] [--seed S] [--eta 1]
[--interpolate SEED_A SEED_B --frames F] [--guide TERM=VALUE[@W] ...]` runs it: coloured
meshes (PLY and GLB), the raw channels (npz), preview.png and samples.json in OUT.

Guidance (tetrapipe.diffusion.guidance): the terms are parsed here and `image` terms get the
project's renderer (tetrapipe.fitting.render, with its edge antialias pass for silhouette
gradients) through `guide_renderer`, which the model layer cannot import itself. Each guided
step is logged (t, weight, loss per term); skipped steps (no surface) are counted.
"""
from __future__ import annotations

import numpy as np
import torch
from prefect import flow, get_run_logger
from prefect.artifacts import (
    create_markdown_artifact,
    create_progress_artifact,
    update_progress_artifact,
)

from tetrapipe.diffusion.guidance import IMAGE_SIZE, CameraSpec, Guidance, RenderFn, Schedule
from tetrapipe.diffusion.sample import sample as _sample
from tetrapipe.fitting.camera import look_at
from tetrapipe.fitting.config import RenderConfig
from tetrapipe.fitting.preview import PREVIEW_DIR, PREVIEW_RADIUS, preview_grid
from tetrapipe.flows.artifacts import safe_artifact

FLOW_NAME = "sample"


def guide_renderer(camera: CameraSpec, size: int) -> RenderFn:
    """The image term's RenderFn: the project's two-layer renderer (first layer, antialiased)
    from `camera` (its `preview` view is the preview sheet's) at size x size pixels ->
    (colour (H, W, 3), mask (H, W)), differentiable in vertices and colours."""
    from tetrapipe.fitting.render import Renderer

    eye = camera.eye
    if eye is None:
        eye = np.asarray(PREVIEW_DIR) / np.linalg.norm(PREVIEW_DIR) * PREVIEW_RADIUS
    cam = look_at(eye, resolution=size)
    renderer = Renderer(RenderConfig(resolution=size))

    def render(verts: torch.Tensor, faces: torch.Tensor, colors: torch.Tensor):
        dev, dt = verts.device, verts.dtype
        out = renderer.render(verts.float().cpu(), faces.cpu(), colors.float().cpu(), [cam])
        return out.color[0, 0].to(dev, dt), out.mask[0, 0, ..., 0].to(dev, dt)

    return render


def make_guidance(guide: list[str] | None, weight: float = 1.0, t_max: float = 1.0,
                  t_min: float = 0.0, ramp: str = "constant",
                  image_size: int = IMAGE_SIZE) -> Guidance | None:
    """Guidance from `--guide` texts (None without any); ValueError names a bad one."""
    if not guide:
        return None
    if image_size < 8:
        raise ValueError(f"guide image size must be >= 8, got {image_size}")
    return Guidance.parse(guide, weight, Schedule(t_max, t_min, ramp), renderer=guide_renderer,
                          image_size=image_size)


def summary_markdown(doc: dict) -> str:
    what = (f"interpolation seeds {doc['interpolate'][0]} -> {doc['interpolate'][1]}"
            if doc.get("interpolate") else f"seeds {doc['seed']}..{doc['seed'] + len(doc['samples']) - 1}")
    rows = ["| name | vertices | faces | seconds | ply |", "|---|---:|---:|---:|---|"]
    rows += [f"| {e['name']} | {e['vertices']} | {e['faces']} | {e['seconds']:.2f} | `{e['ply']}` |"
             for e in doc["samples"]]
    return "\n".join([f"# Samples of `{doc['run_dir']}` (step {doc['step']})", "",
                      f"{len(doc['samples'])} meshes, {what}, {doc['steps']} sampler steps "
                      f"(eta {doc.get('eta', 1.0):g}), "
                      f"{doc['seconds_per_sample']:.2f} s per sample; preview `{doc['preview']}`",
                      ""]
                     + ([f"Guided: `{' '.join(t['text'] for t in doc['guide']['terms'])}`, weight "
                         f"{doc['guide']['weight']:g}; {doc['guide_skipped']} steps skipped", ""]
                        if doc.get("guide") else [])
                     + rows) + "\n"


@flow(name=FLOW_NAME, log_prints=True)
def sample(run: str, out: str, count: int = 4, steps: int = 32, seed: int = 0,
           interpolate: list[int] | None = None, frames: int = 8, device: str = "cpu",
           eta: float = 1.0, guide: list[str] | None = None, guide_weight: float = 1.0,
           guide_tmax: float = 1.0, guide_tmin: float = 0.0, guide_ramp: str = "constant",
           guide_image_size: int = IMAGE_SIZE, label: str | None = None,
           image: str | None = None, cfg_scale: float = 1.0) -> dict:
    """Sample `count` meshes (or `frames` slerp frames between the two `interpolate` seeds)
    from the EMA weights of `run` into `out`, with preview.png (tetrapipe.fitting.preview.preview_grid);
    eta: the sampler's noise (1 ancestral, 0 deterministic DDIM); guide: test-time guidance
    terms (`TERM=VALUE[@WEIGHT]`, tetrapipe.diffusion.guidance) scaled by guide_weight, on
    the schedule guide_tmin <= t <= guide_tmax (ramp constant | linear); label / image /
    cfg_scale: a conditional run's condition and classifier-free guidance scale
    (tetrapipe.diffusion.condition); returns the samples.json document."""
    log = get_run_logger()
    guidance = make_guidance(guide, guide_weight, guide_tmax, guide_tmin, guide_ramp,
                             guide_image_size)
    total = frames if interpolate else count
    art = safe_artifact(create_progress_artifact, progress=0.0, key="sample-progress",
                description=f"meshes sampled into {out}")

    def on_event(ev: dict) -> None:
        if ev.get("event") == "guide":
            if "skipped" in ev:
                log.info(f"{ev['name']} guide step {ev['step']} t={ev['t']:.3f}: skipped "
                         f"({ev['skipped']})")
            else:
                terms = ", ".join(f"{k} {v['loss']:.4g}" for k, v in ev["terms"].items())
                log.info(f"{ev['name']} guide step {ev['step']} t={ev['t']:.3f} weight "
                         f"{ev['weight']:.3g}: loss {ev['loss']:.4g} ({terms})")
            return
        if art is not None:
            safe_artifact(update_progress_artifact, art, progress=100.0 * ev["done"] / max(total, 1))
        log.info(f"{ev['name']}: {ev['faces']} faces ({ev['done']}/{ev['total']})")

    doc = _sample(run, out, count, steps=steps, seed=seed,
                  interpolate=tuple(interpolate) if interpolate else None, frames=frames,
                  preview=preview_grid, progress=on_event, device=device, eta=eta,
                  guide=guidance, label=label, image=image, cfg_scale=cfg_scale)
    if guidance is not None:
        log.info(f"guidance: {sum(e.get('guidance', {}).get('applied', 0) for e in doc['samples'])}"
                 f" steps guided, {doc['guide_skipped']} skipped (no surface / non-finite)")
    safe_artifact(create_markdown_artifact, summary_markdown(doc), key="sample-summary",
          description=f"samples of {run}")
    return doc
