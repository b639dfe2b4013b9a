"""The `sample` Prefect flow: tetrapipe.diffusion.sample.sample with progress and summary artifacts.

`tetrapipe sample RUN OUT [--count K] [--steps 32] [--seed S] [--eta 1]
[--interpolate SEED_A SEED_B --frames F]` runs it: coloured meshes (PLY and GLB), the raw
channels (npz), preview.png and samples.json in OUT.
"""
from __future__ import annotations

from prefect import flow, get_run_logger
from prefect.artifacts import (
    create_markdown_artifact,
    create_progress_artifact,
    update_progress_artifact,
)

from tetrapipe.diffusion.sample import sample as _sample
from tetrapipe.fitting.preview import preview_grid
from tetrapipe.flows.artifacts import safe_artifact

FLOW_NAME = "sample"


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
                      ""] + rows) + "\n"


@flow(name=FLOW_NAME, log_prints=True)
def sample(run: str, out: str, count: int = 4, steps: int = 32, seed: int = 0,
           interpolate: list[int] | None = None, frames: int = 8, device: str = "cpu",
           eta: float = 1.0) -> dict:
    """Sample `count` meshes (or `frames` slerp frames between the two `interpolate` seeds)
    from the EMA weights of `run` into `out`, with preview.png (tetrapipe.fitting.preview.preview_grid);
    eta: the sampler's noise (1 ancestral, 0 deterministic DDIM); returns the samples.json
    document."""
    log = get_run_logger()
    total = frames if interpolate else count
    art = safe_artifact(create_progress_artifact, progress=0.0, key="sample-progress",
                description=f"meshes sampled into {out}")

    def on_event(ev: dict) -> None:
        if art is not None:
            safe_artifact(update_progress_artifact, art, progress=100.0 * ev["done"] / max(total, 1))
        log.info(f"{ev['name']}: {ev['faces']} faces ({ev['done']}/{ev['total']})")

    doc = _sample(run, out, count, steps=steps, seed=seed,
                  interpolate=tuple(interpolate) if interpolate else None, frames=frames,
                  preview=preview_grid, progress=on_event, device=device, eta=eta)
    safe_artifact(create_markdown_artifact, summary_markdown(doc), key="sample-summary",
          description=f"samples of {run}")
    return doc
