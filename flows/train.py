"""The `train` Prefect flow: tetrapipe.diffusion.train.train with progress and loss artifacts
(the `TrainArtifacts` callback of the Trainer).

`tetrapipe train DATASET RUN [--preset toy] [--steps N] [--batch B]` runs it. DATASET is a
build output (consolidated first when it is not yet) or a consolidated folder; RUN the run
folder (checkpoint.pt, loss.csv, loss.png, summary.json). A second call with the same RUN
resumes from its last checkpoint.

Artifacts: "train-progress" (progress, updated every log interval), "train-loss" (table of
the loss log, evenly thinned to at most LOSS_TABLE_ROWS rows) and "train-summary"
(markdown: steps, speed, final loss, files).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from prefect import flow, get_run_logger
from prefect.artifacts import (
    create_markdown_artifact,
    create_progress_artifact,
    create_table_artifact,
    update_progress_artifact,
)

from tetrapipe.diffusion.batches import dataset_folder, load_training_set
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


@flow(name=FLOW_NAME, log_prints=True)
def train(dataset: str, run: str, preset: str = "toy", steps: int | None = None,
          batch: int | None = None, max_seconds: float | None = None,
          seed: int | None = None, device: str | None = None, amp: str | None = None,
          threads: int | None = None) -> dict:
    """Train (or resume) the model of `preset` on `dataset` into `run`; returns the summary
    of diffusion.train.train. threads: torch threads (default: the preset's, 1)."""
    ds, _ = load_training_set(dataset_folder(dataset))
    cfg, mcfg = configs(preset, steps, batch, max_seconds, seed, int(ds.info["resolution"]),
                        device, amp, threads)
    return _train(dataset, run, cfg, mcfg, callbacks=[TrainArtifacts(run, get_run_logger())])
