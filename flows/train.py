"""The `train` Prefect flow: tetrapipe.diffusion.train.train with progress and loss artifacts
(the `TrainArtifacts` callback of the Trainer).

`tetrapipe train DATASET RUN [--preset toy] [--steps N] [--batch B]` runs it. DATASET is a
build output (consolidated first when it is not yet) or a consolidated folder; RUN the run
folder (checkpoint.pt, loss.csv, loss.png, summary.json). A second call with the same RUN
resumes from its last checkpoint.

Conditional runs (`--condition label|image[:ENCODER]`, tetrapipe.diffusion.condition): "label"
conditions on each record's synset; "image" on embeddings of renders of each training
shape (its mesh extracted from the consolidated channels as samples are, rendered by the
project's renderer from `embedding.VIEWS`): the built-in PCA of the renders
(tetrapipe.diffusion.embedding, fitted on the training split, RUN/condition_pca.npz), or
ENCODER = `module.path:callable` given each view's RGBA image; the embeddings are cached per
record key in RUN/condition_embeddings.npz.

Artifacts: "train-progress" (progress, updated every log interval), "train-loss" (table of
the loss log, evenly thinned to at most LOSS_TABLE_ROWS rows) and "train-summary"
(markdown: steps, speed, final loss, files).
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch
from prefect import flow, get_run_logger
from prefect.artifacts import (
    create_markdown_artifact,
    create_progress_artifact,
    create_table_artifact,
    update_progress_artifact,
)

from tetrapipe.diffusion import embedding as emb
from tetrapipe.diffusion.batches import dataset_folder, load_training_set
from tetrapipe.diffusion.condition import RunCondition, label_names
from tetrapipe.diffusion.extract import extract_mesh
from tetrapipe.diffusion.train import Trainer
from tetrapipe.diffusion.train import train as _train
from tetrapipe.diffusion.train_log import (
    LOSS_CSV_NAME,
    TrainerCallback,
    moving_average,
    read_loss_log,
)
from tetrapipe.flows.artifacts import safe_artifact
from tetrapipe.flows.presets import TRAIN_PRESETS, train_configs

FLOW_NAME = "train"
PRESETS = tuple(TRAIN_PRESETS)
LOSS_TABLE_ROWS = 50


def configs(preset: str = "toy", steps: int | None = None, batch: int | None = None,
            max_seconds: float | None = None, seed: int | None = None, resolution: int | None = None,
            device: str | None = None, amp: str | None = None, threads: int | None = None):
    """(TrainConfig, ModelConfig) of a preset with the CLI's overrides. resolution: the
    dataset's grid (the model's level 0); see flows.presets.train_configs."""
    kw = {k: v for k, v in (("steps", steps), ("batch_size", batch), ("max_seconds", max_seconds),
                            ("seed", seed), ("device", device), ("amp", amp),
                            ("threads", threads)) if v is not None}
    return train_configs(preset, resolution, **kw)


def loss_table(run_dir: str | Path, rows: int = LOSS_TABLE_ROWS) -> list[dict]:
    """The loss log thinned to at most `rows` evenly spaced rows (the last one included)."""
    log = read_loss_log(Path(run_dir) / LOSS_CSV_NAME)
    n = len(log["step"])
    if n == 0:
        return []
    avg = moving_average(log["loss"], max(5, n // rows))
    idx = np.unique(np.linspace(0, n - 1, min(rows, n)).round().astype(int))
    return [{"step": int(log["step"][i]), "loss": round(float(log["loss"][i]), 6),
             "loss_avg": round(float(avg[i]), 6), "grad_norm": round(float(log["grad_norm"][i]), 4),
             "lr": float(log["lr"][i]), "seconds": round(float(log["seconds"][i]), 1)} for i in idx]


def summary_markdown(s: dict) -> str:
    speed = f"{s['steps_per_second']:.2f} steps/s" if s.get("steps_per_second") else "-"
    final = f"{s['final_loss']:.5f}" if s.get("final_loss") is not None else "-"
    return "\n".join([
        f"# Training run `{s['run_dir']}`", "",
        f"- dataset: `{s['dataset']}` split `{s['split']}` ({s['shapes']} shapes, R={s['resolution']})",
        f"- steps: {s['step']}/{s['steps']} (this call {s['steps_done']}"
        + (f", resumed from {s['resumed_from']}" if s.get("resumed_from") is not None else "")
        + (", stopped at the time limit" if s.get("stopped_early") else "") + f"), {speed}",
        f"- parameters: {s['parameters']:,}", f"- final loss (mean of the last 100 steps): {final}",
        f"- files: `{s['checkpoint']}`, `{s['loss_csv']}`, `{s['loss_png']}`", ""])


class TrainArtifacts(TrainerCallback):
    """The flow's view of a run: the "train-progress" artifact (at the start and every log
    interval) with a log line each time, then "train-loss" and "train-summary" at the end."""

    def __init__(self, run: str, logger):
        self.run, self.logger = run, logger
        self.progress = safe_artifact(create_progress_artifact, progress=0.0, key="train-progress",
                                      description=f"training steps of {run}")

    def _update(self, step: int, steps: int) -> None:
        if self.progress is not None:
            safe_artifact(update_progress_artifact, self.progress,
                          progress=100.0 * step / max(steps, 1))

    def on_start(self, trainer: Trainer) -> None:
        self._update(trainer.step, trainer.config.steps)
        self.logger.info(f"{self.run}: {trainer.num_parameters:,} parameters, from step "
                         f"{trainer.step} to {trainer.config.steps}")

    def on_log(self, trainer: Trainer, loss: float) -> None:
        self._update(trainer.step, trainer.config.steps)
        self.logger.info(f"step {trainer.step}/{trainer.config.steps} loss {loss:.5f} "
                         f"({trainer.train_seconds:.0f} s)")

    def on_end(self, trainer: Trainer, summary: dict) -> None:
        self._update(summary["step"], summary["steps"])
        safe_artifact(create_table_artifact, table=loss_table(self.run), key="train-loss",
                      description=f"loss log of {self.run} (thinned)")
        safe_artifact(create_markdown_artifact, summary_markdown(summary), key="train-summary",
                      description=f"training summary of {self.run}")


# ---------------------------------------------------------------------------- conditions
def parse_condition(text: str | None) -> tuple[str, str | None] | None:
    """'label' | 'image' | 'image:module.path:callable' -> (kind, encoder or None); None for
    None; ValueError otherwise."""
    if text is None:
        return None
    kind, _, enc = text.partition(":")
    if kind == "label" and not enc:
        return "label", None
    if kind == "image":
        if enc and (":" not in enc or not all(enc.split(":", 1))):
            raise ValueError(f"--condition image:ENCODER needs ENCODER = module.path:callable, "
                             f"got {enc!r}")
        return "image", enc or None
    raise ValueError(f"--condition must be label, image or image:module.path:callable, "
                     f"got {text!r}")


def view_renderer(views=emb.VIEWS, size: int = emb.IMAGE_SIZE):
    """render(verts (V, 3), faces (F, 3), colours (V, 3)) -> [(colour (H, W, 3), mask (H, W))
    float64 numpy, one per view of `views`]: the project's renderer (first layer), the
    cameras of `guide_renderer`."""
    from tetrapipe.diffusion.guidance import parse_camera
    from tetrapipe.flows.sample import guide_renderer

    fns = [guide_renderer(parse_camera(v), size) for v in views]

    def render(v, f, c):
        args = (torch.as_tensor(v, dtype=torch.float32), torch.as_tensor(f, dtype=torch.int64),
                torch.as_tensor(c, dtype=torch.float32))
        with torch.no_grad():
            return [tuple(t.double().numpy() for t in fn(*args)) for fn in fns]

    return render


def dataset_renders(ds, keys=None, views=emb.VIEWS, size: int = emb.IMAGE_SIZE) -> dict:
    """{record key: [(colour, mask) per view]} of a TetDataset's records (`keys`: only these),
    each mesh extracted from its raw channels (`extract_mesh`, as samples are)."""
    from tetrapipe.pipeline.dataset import dataset_grid

    grid, render, want = dataset_grid(ds.folder), view_renderer(views, size), keys
    out = {}
    for i, key in enumerate(ds.keys):
        if want is None or key in want:
            out[key] = render(*extract_mesh(np.asarray(ds.raw(i), np.float32), grid))
    return out


def image_condition(ds, run: str | Path, encoder: str | None = None, views=emb.VIEWS,
                    size: int = emb.IMAGE_SIZE, dim: int = emb.PCA_DIM) -> RunCondition:
    """The image condition of the training split `ds` (module docstring): per record key
    (V, E) embeddings, cached in RUN; the PCA (no encoder) fitted on all views' renders."""
    run = Path(run)
    fn = None if encoder is None else emb.load_encoder(encoder)    # fails before any render
    run.mkdir(parents=True, exist_ok=True)
    tag = f"{encoder or 'pca'}|{','.join(views)}|{size}|{dim}"
    cache = emb.EmbeddingCache(run / emb.CACHE_NAME, tag)
    keys = list(ds.keys)
    have_pca = encoder is not None or (run / emb.PCA_NAME).is_file()
    todo = [k for k in keys if k not in cache.items] if have_pca else keys
    renders = dataset_renders(ds, set(todo), views, size) if todo else {}
    if fn is not None:
        for k in todo:
            cache.items[k] = np.stack([emb.encode(fn, emb.rgba(c, m)) for c, m in renders[k]])
    elif todo:
        feats = {k: np.stack([emb.image_features(c, m) for c, m in renders[k]]) for k in todo}
        if not have_pca:
            emb.ImagePCA.fit(np.concatenate([feats[k] for k in keys]), dim, size).save(
                run / emb.PCA_NAME)
        pca = emb.ImagePCA.load(run / emb.PCA_NAME)
        for k in todo:
            cache.items[k] = pca.embed(feats[k])
    if todo:
        cache.save()
    meta = {"encoder": encoder, "views": list(views), "size": int(size),
            "cache": emb.CACHE_NAME, **({} if encoder else {"pca": emb.PCA_NAME})}
    return RunCondition("image", embeddings={k: cache.items[k] for k in keys}, meta=meta)


def conditional_configs(condition: str | None, ds, run, mcfg, mode: str = "film+cross_attention"):
    """(RunCondition or None, the ModelConfig for it) of `--condition` on the split `ds`."""
    parsed = parse_condition(condition)
    if parsed is None:
        return None, mcfg
    kind, encoder = parsed
    if kind == "label":
        labels = label_names(ds.keys)
        return (RunCondition("label", labels=labels),
                dataclasses.replace(mcfg, condition="label", num_labels=len(labels),
                                    condition_mode=mode))
    cond = image_condition(ds, run, encoder)
    e = next(iter(cond.embeddings.values())).shape[-1]
    return cond, dataclasses.replace(mcfg, condition="embedding", embedding_dim=int(e),
                                     condition_mode=mode)


@flow(name=FLOW_NAME, log_prints=True)
def train(dataset: str, run: str, preset: str = "toy", steps: int | None = None,
          batch: int | None = None, max_seconds: float | None = None,
          seed: int | None = None, device: str | None = None, amp: str | None = None,
          threads: int | None = None, condition: str | None = None,
          condition_mode: str = "film+cross_attention") -> dict:
    """Train (or resume) the model of `preset` on `dataset` into `run`; returns the summary
    of diffusion.train.train. threads: torch threads (default: the preset's, 1);
    condition: None, "label", "image" or "image:module.path:callable" (module docstring),
    fed by condition_mode (ModelConfig.condition_mode)."""
    ds, _ = load_training_set(dataset_folder(dataset))
    cfg, mcfg = configs(preset, steps, batch, max_seconds, seed, int(ds.info["resolution"]),
                        device, amp, threads)
    cond, mcfg = conditional_configs(condition, ds, run, mcfg, condition_mode)
    return _train(dataset, run, cfg, mcfg, callbacks=[TrainArtifacts(run, get_run_logger())],
                  condition=cond)
