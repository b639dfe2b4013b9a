"""What a training run writes as it goes: RUN/loss.csv, RUN/loss.png and progress events.

`StepRow` is one optimiser step's row; `TrainerCallback` the hooks of `Trainer.train`
(`tetrapipe.diffusion.train`), which always runs `LossLog` (the CSV, appended per flush and
cut back to the checkpoint's step on resume) and `LossPlot` (the Pillow plot); `train`'s
`progress` function is wrapped in `ProgressEvents`.
"""
from __future__ import annotations

import csv
import io
import math
from pathlib import Path
from typing import TYPE_CHECKING, Callable, NamedTuple

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from tetrapipe.pipeline import atomic

if TYPE_CHECKING:                       # annotations only: train.py imports this module
    from tetrapipe.diffusion.train import Trainer

LOSS_CSV_NAME = "loss.csv"
LOSS_PNG_NAME = "loss.png"
LOSS_COLUMNS = ("step", "loss", "grad_norm", "lr", "seconds")


def read_loss_log(path: str | Path) -> dict[str, np.ndarray]:
    """loss.csv as columns {name: (rows,) float64} (empty arrays when missing)."""
    path = Path(path)
    cols = {c: [] for c in LOSS_COLUMNS}
    if path.is_file():
        with open(path, newline="") as fh:
            for row in csv.DictReader(fh):
                try:
                    vals = {c: float(row[c]) for c in LOSS_COLUMNS}
                except (KeyError, TypeError, ValueError):
                    continue                   # a torn last line after a crash
                for c in LOSS_COLUMNS:
                    cols[c].append(vals[c])
    return {c: np.asarray(v, np.float64) for c, v in cols.items()}


def _truncate_loss_log(path: Path, last_step: int) -> None:
    """Keep rows with step <= last_step (steps are 1-based: the number done)."""
    log = read_loss_log(path)
    keep = log["step"] <= last_step
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(LOSS_COLUMNS)
    for i in np.nonzero(keep)[0]:
        w.writerow([int(log["step"][i])] + [repr(float(log[c][i])) for c in LOSS_COLUMNS[1:]])
    atomic.write_text(path, buf.getvalue())


def _append_rows(path: Path, rows: list[tuple]) -> None:
    new = not path.is_file()
    with open(path, "a", newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        if new:
            w.writerow(LOSS_COLUMNS)
        for r in rows:
            w.writerow([int(r[0])] + [repr(float(v)) for v in r[1:]])


def moving_average(y: np.ndarray, window: int) -> np.ndarray:
    """(n,) trailing mean over up to `window` values (shorter at the start)."""
    y = np.asarray(y, np.float64)
    if len(y) == 0:
        return y
    c = np.concatenate([[0.0], np.cumsum(y)])
    i = np.arange(1, len(y) + 1)
    lo = np.maximum(i - window, 0)
    return (c[i] - c[lo]) / (i - lo)


def plot_loss_png(steps: np.ndarray, losses: np.ndarray, title: str = "training loss",
                  size: tuple[int, int] = (720, 420)) -> bytes:
    """PNG bytes of a loss curve: raw values (light) and a moving average (dark) against
    the step, log10 y axis with decade grid lines and labelled axes (Pillow only)."""
    w, h = size
    img = Image.new("RGB", size, "white")
    d = ImageDraw.Draw(img)
    font = ImageFont.load_default()
    left, right, top, bottom = 70, 20, 30, 45
    d.text((left, 8), title, fill="black", font=font)
    d.rectangle([left, top, w - right, h - bottom], outline="black")
    steps = np.asarray(steps, np.float64)
    y = np.asarray(losses, np.float64)
    ok = np.isfinite(y) & (y > 0)
    steps, y = steps[ok], y[ok]
    if len(y) == 0:
        d.text((left + 10, top + 10), "no data yet", fill="black", font=font)
    else:
        ly = np.log10(y)
        lo, hi = math.floor(ly.min() * 4) / 4, math.ceil(ly.max() * 4) / 4
        hi = hi if hi > lo else lo + 0.25
        x0, x1 = float(steps.min()), float(steps.max())
        x1 = x1 if x1 > x0 else x0 + 1.0

        def px(s):
            return left + (np.asarray(s) - x0) / (x1 - x0) * (w - left - right)

        def py(v):
            return h - bottom - (np.asarray(v) - lo) / (hi - lo) * (h - top - bottom)

        for dec in np.arange(math.ceil(lo), math.floor(hi) + 1):
            yy = float(py(dec))
            d.line([left, yy, w - right, yy], fill=(220, 220, 220))
            d.text((6, yy - 6), f"1e{int(dec)}", fill="black", font=font)
        for frac in (0.0, 0.25, 0.5, 0.75, 1.0):
            s = x0 + frac * (x1 - x0)
            xx = float(px(s))
            d.line([xx, h - bottom, xx, h - bottom + 4], fill="black")
            d.text((xx - 12, h - bottom + 8), f"{s:.0f}", fill="black", font=font)
        d.text((w // 2 - 10, h - 16), "step", fill="black", font=font)
        # keep the polyline a few thousand points long: sub-sample evenly
        stride = max(1, len(y) // 4000)
        pts = np.stack([px(steps[::stride]), py(ly[::stride])], 1)
        if len(pts) > 1:
            d.line(pts.ravel().tolist(), fill=(150, 180, 230), width=1)
        avg = np.log10(moving_average(y, max(5, len(y) // 50)))
        pts = np.stack([px(steps[::stride]), py(avg[::stride])], 1)
        if len(pts) > 1:
            d.line(pts.ravel().tolist(), fill=(20, 40, 140), width=2)
        d.text((w - right - 200, top + 6), f"last avg {10 ** avg[-1]:.4g}", fill="black",
               font=font)
    buf = io.BytesIO()
    img.save(buf, format="PNG")
    return buf.getvalue()


def write_loss_png(run_dir: str | Path) -> Path:
    run_dir = Path(run_dir)
    log = read_loss_log(run_dir / LOSS_CSV_NAME)
    out = run_dir / LOSS_PNG_NAME
    atomic.write_bytes(out, plot_loss_png(log["step"], log["loss"]))
    return out


class StepRow(NamedTuple):
    """One optimiser step's loss-log row (the columns of LOSS_COLUMNS)."""

    step: int               # steps done (1-based)
    loss: float
    grad_norm: float        # before clipping
    lr: float
    seconds: float          # training time of the run so far


class TrainerCallback:
    """Hooks of `Trainer.train` (nerfstudio's training callbacks, one method per place in
    the loop); each default does nothing. The trainer calls them in its `callbacks` order."""

    def on_start(self, trainer: "Trainer") -> None:
        """After set-up and resume (trainer.step: the steps done), before the first step."""

    def on_rows(self, trainer: "Trainer", rows: list[StepRow]) -> None:
        """The rows of the steps since the last flush: at each log point, before each
        checkpoint and at the time limit (never empty)."""

    def on_log(self, trainer: "Trainer", loss: float) -> None:
        """Every `log_every` steps, at the last step and at the time limit; loss: the mean
        of the rows flushed just before."""

    def on_checkpoint(self, trainer: "Trainer") -> None:
        """After the loop wrote RUN/checkpoint.pt."""

    def on_end(self, trainer: "Trainer", summary: dict) -> None:
        """After RUN/summary.json; summary: what `Trainer.train` returns."""


class LossLog(TrainerCallback):
    """RUN/loss.csv: rows past the resumed step (written before a crash) are dropped at the
    start, so the log matches the weights; each flush appends its rows."""

    def on_start(self, trainer: "Trainer") -> None:
        _truncate_loss_log(trainer.run_dir / LOSS_CSV_NAME, trainer.step)

    def on_rows(self, trainer: "Trainer", rows: list[StepRow]) -> None:
        _append_rows(trainer.run_dir / LOSS_CSV_NAME, rows)


class LossPlot(TrainerCallback):
    """RUN/loss.png, redrawn at every checkpoint and at the end of a call that ran no step
    (a fresh steps=0 run, or a finished one called again)."""

    def on_checkpoint(self, trainer: "Trainer") -> None:
        write_loss_png(trainer.run_dir)

    def on_end(self, trainer: "Trainer", summary: dict) -> None:
        if summary["steps_done"] == 0:
            write_loss_png(trainer.run_dir)


class ProgressEvents(TrainerCallback):
    """`train`'s `progress` hook: fn(event dict) with event "start" (step, steps,
    parameters), "progress" (step, steps, loss: mean since the last flush, seconds),
    "checkpoint" (step, steps) and "end" (the summary's keys)."""

    def __init__(self, fn: Callable[[dict], None]):
        self.fn = fn

    def on_start(self, trainer: "Trainer") -> None:
        self.fn({"event": "start", "step": trainer.step, "steps": trainer.config.steps,
                 "parameters": trainer.num_parameters})

    def on_log(self, trainer: "Trainer", loss: float) -> None:
        self.fn({"event": "progress", "step": trainer.step, "steps": trainer.config.steps,
                 "loss": loss, "seconds": trainer.train_seconds})

    def on_checkpoint(self, trainer: "Trainer") -> None:
        self.fn({"event": "checkpoint", "step": trainer.step, "steps": trainer.config.steps})

    def on_end(self, trainer: "Trainer", summary: dict) -> None:
        self.fn({"event": "end", **summary})



__all__ = ["LOSS_COLUMNS", "LOSS_CSV_NAME", "LOSS_PNG_NAME", "LossLog", "LossPlot", "ProgressEvents",
           "StepRow", "TrainerCallback", "moving_average", "plot_loss_png", "read_loss_log",
           "write_loss_png"]
