"""Train the TetraDiffusion model on a consolidated dataset, resumably.

`train(dataset_root, run_dir, config, model_config)` (a `Trainer`: `setup`, then `train`,
one `train_step` per optimiser step, with `TrainerCallback`s) reads OUT/consolidated (running
`tetrapipe.pipeline.dataset.consolidate` first when it is missing), normalises the split to [-1, 1]
with non-surface masking (`tetrapipe.pipeline.dataset.TetDataset`), builds the grid hierarchy for the
dataset's resolution and the TetUNet, and minimises the v-prediction diffusion loss
(`tetrapipe.diffusion.process.Diffusion`) with AdamW, gradient clipping and an EMA copy.

Run folder (everything written atomically except the appended loss log):
- `checkpoint.pt`: model, EMA, optimiser, step, RNG states (torch global, the diffusion
  noise generator, numpy global), the three configs and the dataset facts; written every
  `checkpoint_every` steps and at the end. A second call with the same run folder resumes
  from it, and the resumed run is bit-for-bit the uninterrupted one (batches are a pure
  function of (seed, step); the noise generator's state is restored).
- `loss.csv`: one row per step (step, loss, grad_norm, lr, seconds). Rows past the
  checkpoint's step (written before a crash) are dropped on resume, so the log always
  matches the weights.
- `loss.png`: the loss curve (raw and moving average, log scale), drawn with Pillow.
- `config.json`, `summary.json`: the configs and the last run's summary.
The log and the plot are the `LossLog` and `LossPlot` callbacks; `progress` is `ProgressEvents`.
"""
from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import time
from pathlib import Path
from typing import Callable, NamedTuple, Sequence

import numpy as np
import torch
from PIL import Image, ImageDraw, ImageFont

from tetrapipe.diffusion.condition import Conditioned, trainer_batches
from tetrapipe.diffusion.config import AMP_MODES as AMP_MODES  # `X as X`: re-exported here
from tetrapipe.diffusion.config import LR_SCHEDULES as LR_SCHEDULES
from tetrapipe.diffusion.config import ModelConfig, TrainConfig
from tetrapipe.diffusion.config import scaled_resolutions as scaled_resolutions
from tetrapipe.diffusion.hierarchy import build_hierarchy
from tetrapipe.diffusion.process import EMA, Diffusion, DiffusionConfig
from tetrapipe.diffusion.prune import prune as prune_hierarchy
from tetrapipe.diffusion.unet import TetUNet
from tetrapipe.pipeline import atomic
from tetrapipe.pipeline.dataset import (
    CONSOLIDATED_DIR,
    SPLITS_NAME,
    TetDataset,
    consolidate,
    dataset_grid,
    normalize,
)
from tetrapipe.pipeline.devices import resolve_device
from tetrapipe.pipeline.grid import copy_grid_file

CHECKPOINT_NAME = "checkpoint.pt"
LOSS_CSV_NAME = "loss.csv"
LOSS_PNG_NAME = "loss.png"
CONFIG_NAME = "config.json"
SUMMARY_NAME = "summary.json"
LOSS_COLUMNS = ("step", "loss", "grad_norm", "lr", "seconds")
CHECKPOINT_FORMAT = 1


#: TrainConfig.amp -> autocast dtype (None: float32 throughout)
AMP_DTYPES = {None: None, "bf16": torch.bfloat16}


# ---------------------------------------------------------------------------- data
def dataset_folder(root: str | Path) -> Path:
    """OUT/consolidated for a build output OUT (consolidating it first if needed), or
    `root` itself when it already is a consolidated folder."""
    root = Path(root)
    if (root / SPLITS_NAME).is_file():
        return root
    folder = root / CONSOLIDATED_DIR
    if not (folder / SPLITS_NAME).is_file():
        consolidate(root)
    return folder


def pick_split(info: dict, split: str | None) -> str:
    """The requested split, else "train" when present, else the only split."""
    splits = list(info["splits"])
    if split is not None:
        return split
    if "train" in splits:
        return "train"
    if len(splits) == 1:
        return splits[0]
    raise ValueError(f"several splits ({', '.join(splits)}) and no 'train': name one")


def load_training_set(root: str | Path, split: str | None = None, sdf_band: int = 0):
    """(TetDataset over the chosen split (normalised, non-surface masked, the sdf as a band of
    `sdf_band` edges when > 0), consolidated folder)."""
    folder = dataset_folder(root)
    info = json.loads((folder / SPLITS_NAME).read_text())
    ds = TetDataset(folder, pick_split(info, split), normalize=True, mask_non_surface=True,
                    sdf_band=sdf_band)
    if len(ds) == 0:
        raise ValueError(f"{folder}: split {ds.split!r} is empty")
    return ds, folder


#: smallest per-channel std of the standardisation (a constant channel stays finite)
STD_FLOOR = 0.02


class BatchSource:
    """Batches of normalised items, (B, N, 7) float32 (or (B, N_kept, 7) with `keep`).

    A split of at most `preload_max_bytes` (in float32) is read once, through the
    dataset's shards (`TetDataset.blocks`), and kept normalised in memory; a larger one is
    read item by item (`dataset[i]`, a lookup in a memory-mapped shard) for each batch.

    Shape indices of step s are a pure function of (seed, s): consecutive epochs are
    independent permutations of the split, the batches walk through them in order.
    """

    def __init__(self, dataset, batch_size: int, seed: int, keep: np.ndarray | None = None,
                 preload_max_bytes: int = 2 << 30):
        self.dataset, self.batch_size, self.seed = dataset, batch_size, seed
        self.keep = None if keep is None else torch.as_tensor(keep, dtype=torch.long)
        self.size = len(dataset)
        n = int(dataset.info["num_vertices"])
        self.items = None
        if self.size * n * 7 * 4 <= preload_max_bytes:
            # read through the dataset's shards block by block into one normalised array
            x = np.empty((self.size, n, 7), np.float32)
            for lo, block in dataset.blocks(max_rows=64):
                x[lo:lo + len(block)] = normalize(block, dataset.deform_bound, dataset.edges,
                                                  getattr(dataset, "sdf_band", 0),
                                                  getattr(dataset, "adjacency", None))
            self.items = self._select(torch.from_numpy(x))

    def channel_stats(self, floor: float = STD_FLOOR) -> tuple[list[float], list[float]]:
        """Per-channel mean and std (each a list of 7 floats, the std at least `floor`) of
        the normalised split on the kept vertices, in float64 (streamed when not preloaded)."""
        total = np.zeros(7)
        total2 = np.zeros(7)
        count = 0
        chunks = ([self.items] if self.items is not None else
                  (self._select(torch.stack([self.dataset[i] for i in range(lo, min(lo + 16, self.size))]))
                   for lo in range(0, self.size, 16)))
        for x in chunks:
            x = x.double().reshape(-1, 7).numpy()
            total += x.sum(0)
            total2 += np.square(x).sum(0)
            count += len(x)
        mean = total / max(count, 1)
        var = np.maximum(total2 / max(count, 1) - np.square(mean), 0.0)
        return mean.tolist(), np.maximum(np.sqrt(var), floor).tolist()

    def _select(self, x: torch.Tensor) -> torch.Tensor:
        return x if self.keep is None else x.index_select(-2, self.keep).contiguous()

    def indices(self, step: int) -> np.ndarray:
        """(B,) int64 dataset indices of step `step`."""
        pos = step * self.batch_size + np.arange(self.batch_size)
        epoch, within = np.divmod(pos, self.size)
        out = np.empty(self.batch_size, np.int64)
        for e in np.unique(epoch):             # at most ceil(B / S) + 1 epochs per batch
            perm = np.random.default_rng([self.seed, int(e)]).permutation(self.size)
            sel = epoch == e
            out[sel] = perm[within[sel]]
        return out

    def batch(self, step: int) -> torch.Tensor:
        idx = self.indices(step)
        if self.items is not None:
            return self.items.index_select(0, torch.from_numpy(idx))
        return self._select(torch.stack([self.dataset[int(i)] for i in idx]))


# ---------------------------------------------------------------------------- model
def default_model_factory(model_config, resolution: int, pruning=None, grid=None) -> torch.nn.Module:
    """TetUNet on the hierarchy of `model_config.resolutions` (level 0 must be the data's),
    or on `pruning.hierarchy` when given (see `make_pruning`)."""
    if pruning is not None:
        return TetUNet(model_config, pruning.hierarchy)
    return TetUNet(model_config, _hierarchy(model_config, resolution, grid))


def _hierarchy(model_config, resolution: int, grid=None):
    res = list(model_config.resolutions)
    if res[0] != resolution:
        raise ValueError(f"model level 0 is R={res[0]} but the dataset is R={resolution}: "
                         f"use a model config whose resolutions start at {resolution} "
                         f"(ModelConfig.at_resolution({resolution}))")
    return build_hierarchy(res, base=grid)


def make_pruning(model_config, resolution: int, mode: str | int, sdf=None,
                 core0: np.ndarray | None = None, grid=None):
    """tetrapipe.diffusion.prune.Pruning for the training shapes' sdf (S, N) (or an iterable of
    (B, N) blocks of it, `TetDataset.channel(0)`) or a level-0 core mask (N,) bool (a checkpoint keeps it, so sampling rebuilds the same pruning).
    mode: "exact" (receptive field) or rings (int)."""
    return prune_hierarchy(_hierarchy(model_config, resolution, grid), model_config, sdf=sdf,
                           core0=core0, rings=None if mode == "exact" else int(mode))


def config_to_dict(cfg) -> dict:
    return dataclasses.asdict(cfg) if dataclasses.is_dataclass(cfg) else dict(cfg or {})


def model_config_from_dict(d: dict):
    """ModelConfig from its checkpointed dict."""
    return ModelConfig.from_dict(d)


def diffusion_config(resolution: int, overrides: dict | None = None):
    """DiffusionConfig for data at `resolution`: the schedule's shift follows the grid
    (`DiffusionConfig.for_resolution`: noise_d / image_d = 32 / R, the paper's 32/128 at
    R=128, no shift at the toy's R=32), `overrides` (field: value) on top."""
    base = dataclasses.asdict(DiffusionConfig.for_resolution(resolution))
    base.update(overrides or {})
    return DiffusionConfig(**base)


# ---------------------------------------------------------------------------- checkpoints
def _numpy_rng_state() -> dict:
    kind, key, pos, has_gauss, gauss = np.random.get_state()
    return {"kind": kind, "key": torch.from_numpy(key.astype(np.int64)), "pos": int(pos),
            "has_gauss": int(has_gauss), "gauss": float(gauss)}


def _set_numpy_rng_state(s: dict) -> None:
    np.random.set_state((s["kind"], s["key"].numpy().astype(np.uint32), s["pos"],
                         s["has_gauss"], s["gauss"]))


def save_checkpoint(path: str | Path, state: dict) -> None:
    """torch.save of `state` (plain tensors, numbers, strings, dicts), atomically."""
    buf = io.BytesIO()
    torch.save(state, buf)
    atomic.write_bytes(path, buf.getvalue())


#: The most parameters a run checkpoint's model config may ask for before anything is built
#: (the paper192 network is ~0.1 G): 1 G parameters, 4 GB in float32 (issue 27, item 4).
MAX_MODEL_PARAMS = 1_000_000_000
#: The most bytes a run checkpoint file may declare uncompressed (weights, EMA, optimiser).
MAX_CHECKPOINT_BYTES = 16 << 30


def estimate_parameters(model_config) -> int:
    """A lower bound on the TetUNet's parameter count from its config alone (each level's
    resblocks: two TetraConvs of 16 x C_in x C_out; the bottleneck transformer's blocks), so a
    crafted config (channels [16384] * 3: a 17 GB allocation) is refused unbuilt."""
    ch = list(model_config.channels)
    n = 0
    for c, b in zip(ch, model_config.num_blocks):
        n += 2 * 16 * c * c * int(b)
    depth = int(getattr(model_config, "vit_depth", 0) or 0)
    n += depth * 12 * ch[-1] * ch[-1]
    return n


def load_checkpoint(path: str | Path) -> dict:
    path = Path(path)
    try:
        size = path.stat().st_size
        import zipfile

        if zipfile.is_zipfile(path):
            with zipfile.ZipFile(path) as zf:
                size = max(size, sum(i.file_size for i in zf.infolist()))
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path}: unreadable checkpoint ({type(exc).__name__}: {exc})") from None
    if size > MAX_CHECKPOINT_BYTES:
        raise ValueError(f"{path}: the checkpoint declares {size} bytes uncompressed, more than "
                         f"{MAX_CHECKPOINT_BYTES}; refused before loading")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - a pickle that runs code, a truncated file
        raise ValueError(f"{path}: not a tetrapipe run checkpoint "
                         f"({type(exc).__name__}: {str(exc)[:200]})") from None


def check_run_checkpoint(ck, path: str | Path, default_model: bool = True):
    """Check the values inside a run checkpoint before anything is built from them (they
    come from a file: weights-only loading keeps code out, not a resolution of 384 or a
    17 GB layer). ValueError naming the file: the structure (data, model_config, step,
    diffusion_config, train_config, model), the data's resolution (a multiple of 4, at most
    `grid.MAX_RESOLUTION`), its vertex count (that of the generated grid of that R, or at
    most the grid file cap), the model config (ModelConfig's own checks, level 0 = the data's
    R, at most MAX_MODEL_PARAMS parameters by `estimate_parameters`) and a finite, positive
    deform_bound. `default_model=False` (a run of a custom `model_factory`, whose config is
    its own): the model config is not read. Returns the ModelConfig (or None)."""
    from tetrapipe.pipeline.grid import MAX_GRID_VERTICES, check_doc_resolution

    def bad(why: str) -> ValueError:
        return ValueError(f"{path}: not a usable run checkpoint: {why}")

    if not isinstance(ck, dict):
        raise bad(f"a {type(ck).__name__}, not a dict")
    for k, kind in (("data", dict), ("model_config", dict), ("model", dict),
                    ("diffusion_config", dict), ("train_config", dict)):
        if not isinstance(ck.get(k), kind):
            raise bad(f"'{k}' missing or not a {kind.__name__}")
    if not isinstance(ck.get("step"), int) or isinstance(ck.get("step"), bool) or ck["step"] < 0:
        raise bad(f"step {ck.get('step')!r}")
    data = ck["data"]
    try:
        r = check_doc_resolution(data.get("resolution"), "data.resolution")
    except ValueError as exc:
        raise bad(str(exc)) from None
    nv = data.get("num_vertices")
    if not isinstance(nv, int) or isinstance(nv, bool) or not 4 <= nv <= MAX_GRID_VERTICES:
        raise bad(f"data.num_vertices {nv!r}")
    if not isinstance(data.get("grid_hash"), str):
        raise bad("data.grid_hash missing")
    if not data.get("grid_file"):
        expect = {r ** 3 // 8 + 15 * r * r // 16 + 9 * r // 4 + 2,       # the cube grid
                  r ** 3 // 8 + 15 * r * r // 16 - 3 * r // 4 + 2}      # quartet
        if nv not in expect:
            raise bad(f"data.num_vertices {nv} is not the R={r} grid's ({sorted(expect)})")
    bound = data.get("deform_bound")
    if not isinstance(bound, (int, float)) or isinstance(bound, bool) \
            or not math.isfinite(bound) or not 0 < bound <= 1e3:
        raise bad(f"data.deform_bound {bound!r} (a finite number in (0, 1000])")
    if not default_model:
        return None
    try:
        mcfg = model_config_from_dict(ck["model_config"])
    except (TypeError, ValueError, KeyError) as exc:
        raise bad(f"model_config: {exc}") from None
    if mcfg.resolutions[0] != r:
        raise bad(f"model level 0 is R={mcfg.resolutions[0]}, the data R={r}")
    n = estimate_parameters(mcfg)
    if n > MAX_MODEL_PARAMS:
        raise bad(f"its model config asks for at least {n:.3g} parameters, more than "
                  f"{MAX_MODEL_PARAMS:.3g} (tetrapipe.diffusion.train.MAX_MODEL_PARAMS)")
    return mcfg


# ---------------------------------------------------------------------------- loss log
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


# ---------------------------------------------------------------------------- callbacks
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


# ---------------------------------------------------------------------------- training
def _same_model(saved: dict, now: dict) -> bool:
    return json.dumps(saved, sort_keys=True, default=str) == json.dumps(now, sort_keys=True,
                                                                      default=str)


class Trainer:
    """One training run in RUN (the shape of nerfstudio's engine/trainer.py).

    `setup()` opens the data (`setup_data`), the diffusion (`setup_diffusion`), reads and
    checks RUN/checkpoint.pt, builds the pruning (`setup_pruning`), the model
    (`setup_model`), the optimiser (`setup_optimizer`), the EMA (`setup_ema`), resumes
    (`load_checkpoint`), writes RUN/config.json and opens the batches; `train()` runs
    `train_step` up to config.steps, flushing the loss rows, checkpointing
    (`save_checkpoint`) and calling the callbacks, and returns the summary (`summary`).
    A bench may call `setup()` and then `train_step()` alone.

    Callbacks: `LossLog` and `LossPlot` always come first, then `callbacks`. Arguments as
    for `train`. `timings` holds each set-up phase's seconds.
    """

    def __init__(self, dataset_root: str | Path, run_dir: str | Path,
                 config: TrainConfig | None = None, model_config=None, *,
                 model_factory: Callable | None = None,
                 callbacks: Sequence[TrainerCallback] = (),
                 log: Callable[[str], None] | None = None, condition=None):
        self.dataset_root = dataset_root
        self.condition = condition             # a conditional model's RunCondition
        self.run_dir = Path(run_dir)
        self.config = config or TrainConfig.toy()
        self.model_config = ModelConfig.toy() if model_config is None else model_config
        self.model_factory = model_factory
        self.callbacks: list[TrainerCallback] = [LossLog(), LossPlot(), *callbacks]
        self.log = log or (lambda _m: None)
        self.timings: dict[str, float] = {}
        self.pruning = None
        self.step, self.train_seconds, self.resumed_from = 0, 0.0, None
        self.start_step, self.stopped_early = 0, False
        self._t_call = time.perf_counter()
        self._rows: list[StepRow] = []
        self._set_up = False

    @property
    def checkpoint_path(self) -> Path:
        return self.run_dir / CHECKPOINT_NAME

    # ------------------------------------------------------------------ set-up
    def setup(self) -> "Trainer":
        """Everything before the first step (see the class); returns self."""
        self.run_dir.mkdir(parents=True, exist_ok=True)
        if self.config.threads:
            torch.set_num_threads(self.config.threads)
        self._timed("data", self.setup_data)
        self.setup_diffusion()
        saved = self.read_checkpoint()       # refuse another run's folder before the work
        self.cond_batches = trainer_batches(self, saved)
        self._timed("pruning", self.setup_pruning)
        self._timed("model", self.setup_model)
        self.setup_optimizer()
        self._timed("ema", self.setup_ema)
        self.generator = torch.Generator().manual_seed(self.config.seed)   # the noise
        if saved is not None:
            self.load_checkpoint(saved)
        self._timed("batches", self.setup_batches)
        if self.config.standardize:
            self.setup_standardization(saved)
        self.write_config()
        self._set_up = True
        return self

    def _timed(self, name: str, fn: Callable[[], None]) -> None:
        t0 = time.perf_counter()
        fn()
        self.timings[name] = time.perf_counter() - t0

    def setup_data(self) -> None:
        """The split (`dataset`, normalised, non-surface masked), its folder, resolution
        and facts; a grid file is copied into RUN (sampling needs no dataset)."""
        self.dataset, self.folder = load_training_set(self.dataset_root, self.config.split,
                                                      sdf_band=self.config.sdf_band)
        info = self.dataset.info
        self.resolution = int(info["resolution"])
        self.data_facts = {
            "folder": str(self.folder.resolve()), "split": self.dataset.split,
            "keys": list(self.dataset.keys), "resolution": self.resolution,
            "grid_hash": info["grid_hash"], "num_vertices": int(info["num_vertices"]),
            "deform_bound": float(info["deform_bound"]), "channels": info["channels"]}
        self.grid0 = None        # level 0: the data's grid file, when not the generated grid
        if info.get("grid_file"):
            self.grid0 = dataset_grid(self.folder)
            copy_grid_file(self.folder / info["grid_file"], self.run_dir)
            self.data_facts["grid_file"] = info["grid_file"]

    def setup_diffusion(self) -> None:
        self.diffusion_config = diffusion_config(self.resolution, self.config.diffusion)
        self.diffusion = Diffusion(self.diffusion_config)

    def read_checkpoint(self) -> dict | None:
        """RUN/checkpoint.pt (None when missing), checked against this run: a checkpoint
        of another model config, grid or pruning mode raises ValueError."""
        path = self.checkpoint_path
        if not path.is_file():
            return None
        ckpt = load_checkpoint(path)
        check_run_checkpoint(ckpt, path, default_model=self.model_factory is None)
        if not _same_model(ckpt["model_config"], config_to_dict(self.model_config)):
            raise ValueError(f"{path}: trained with another model config; use a new run folder")
        if ckpt["data"]["grid_hash"] != self.data_facts["grid_hash"]:
            raise ValueError(f"{path}: trained on another grid; use a new run folder")
        mode = (ckpt.get("pruning") or {}).get("mode")
        if mode != self.config.prune:
            raise ValueError(f"{path}: trained with prune={mode!r}; "
                             f"use the same or a new run folder")
        return ckpt

    def setup_pruning(self) -> None:
        """config.prune: the pruning of the hierarchy for the split's sdf (streamed)."""
        if self.config.prune is None:
            return
        if self.model_factory is not None:
            raise ValueError("prune needs the TetUNet (no custom model_factory)")
        p = make_pruning(self.model_config, self.resolution, self.config.prune,
                         sdf=self.dataset.channel(0, max_rows=16), grid=self.grid0)
        self.pruning = p
        self.log(f"pruning ({p.stats['mode']}): kept {p.stats['kept_fraction']:.1%} of the "
                 f"vertices over all levels, {len(p.index)}/{self.data_facts['num_vertices']} "
                 f"at level 0")

    def setup_model(self) -> None:
        """The model, its initial weights (and dropout) from config.seed, on config.device
        in train mode."""
        torch.manual_seed(self.config.seed)
        if self.pruning is not None:
            model = default_model_factory(self.model_config, self.resolution, self.pruning)
        elif self.model_factory is None:
            model = default_model_factory(self.model_config, self.resolution, grid=self.grid0)
        else:
            model = self.model_factory(self.model_config, self.resolution)
        self.device = resolve_device(self.config.device)
        self.model = model.to(self.device).train()
        self.num_parameters = int(sum(p.numel() for p in model.parameters()))

    def setup_optimizer(self) -> None:
        c = self.config
        self.optimizer = torch.optim.AdamW(self.model.parameters(), lr=c.lr, betas=c.betas,
                                           weight_decay=c.weight_decay)

    def setup_ema(self) -> None:
        self.ema = EMA(self.model, decay=self.config.ema_decay)

    def setup_batches(self) -> None:
        self.batches = BatchSource(self.dataset, self.config.batch_size, self.config.seed,
                                   keep=None if self.pruning is None else self.pruning.index,
                                   preload_max_bytes=self.config.preload_max_bytes)

    def setup_standardization(self, saved: dict | None = None) -> None:
        """config.standardize: the diffusion runs on per-channel standardised data, with
        the mean and std of the training split on the network's vertices (the kept ones when
        pruned); a resumed run keeps its checkpoint's. Explicit channel_means / channel_stds
        in config.diffusion win."""
        if "channel_stds" in self.config.diffusion:
            return
        if saved is not None and saved["diffusion_config"].get("channel_stds") is not None:
            d = saved["diffusion_config"]
            mu, sd = d["channel_means"], d["channel_stds"]
        else:
            mu, sd = self.batches.channel_stats()
        over = {**self.config.diffusion, "channel_means": list(mu), "channel_stds": list(sd)}
        self.diffusion_config = diffusion_config(self.resolution, over)
        self.diffusion = Diffusion(self.diffusion_config)
        self.log("standardised channels: mean " + " ".join(f"{x:.3f}" for x in mu)
                 + ", std " + " ".join(f"{x:.3f}" for x in sd))

    def write_config(self) -> None:
        atomic.write_json(self.run_dir / CONFIG_NAME, {
            "train": self.config.to_dict(), "model": config_to_dict(self.model_config),
            "diffusion": config_to_dict(self.diffusion_config), "data": self.data_facts,
            "parameters": self.num_parameters})

    # ------------------------------------------------------------------ checkpoints
    def pruning_state(self) -> dict | None:
        """The checkpoint's "pruning" entry (its level-0 core lets sampling rebuild it)."""
        p = self.pruning
        if p is None:
            return None
        return {"mode": self.config.prune, "core0": torch.from_numpy(p.core[0].copy()),
                "stats": p.stats, "kept0": int(len(p.index))}

    def checkpoint_state(self) -> dict:
        """What RUN/checkpoint.pt holds (format CHECKPOINT_FORMAT)."""
        return {
            "format": CHECKPOINT_FORMAT, "step": self.step, "train_seconds": self.train_seconds,
            "model": self.model.state_dict(), "ema": self.ema.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "rng": {"torch": torch.get_rng_state(), "generator": self.generator.get_state(),
                    "numpy": _numpy_rng_state()},
            "train_config": self.config.to_dict(),
            "model_config": config_to_dict(self.model_config),
            "diffusion_config": config_to_dict(self.diffusion_config), "data": self.data_facts,
            "parameters": self.num_parameters, "pruning": self.pruning_state(),
            **({} if self.condition is None else {"condition": self.condition.state()})}

    def save_checkpoint(self) -> None:
        save_checkpoint(self.checkpoint_path, self.checkpoint_state())

    def load_checkpoint(self, ckpt: dict) -> None:
        """Resume from a checkpoint dict: weights, optimiser, EMA, the three RNG states and
        the step, so the next steps are those of the uninterrupted run."""
        self.model.load_state_dict(ckpt["model"])
        self.optimizer.load_state_dict(ckpt["optimizer"])
        self.ema.load_state_dict(ckpt["ema"])
        self.generator.set_state(ckpt["rng"]["generator"])
        torch.set_rng_state(ckpt["rng"]["torch"])
        _set_numpy_rng_state(ckpt["rng"]["numpy"])
        self.step = int(ckpt["step"])
        self.train_seconds = float(ckpt.get("train_seconds", 0.0))
        self.resumed_from = self.step
        self.log(f"resumed {self.run_dir} at step {self.step}")

    # ------------------------------------------------------------------ the loop
    def train_step(self) -> StepRow:
        """One optimiser step: the batch of `step`, the v-prediction loss (under the
        config.amp autocast), backward, gradient clipping, AdamW at lr_at(step), the EMA."""
        t0 = time.perf_counter()
        c = self.config
        lr = c.lr_at(self.step)
        for g in self.optimizer.param_groups:
            g["lr"] = lr
        x0 = self.batches.batch(self.step).to(self.device, non_blocking=True)
        net = self.model
        if self.cond_batches is not None:      # the step's conditions, some dropped
            net = Conditioned(self.model, *self.cond_batches.batch(
                self.batches.indices(self.step), self.step, self.device))
        amp_dtype = AMP_DTYPES[c.amp]
        with torch.autocast(self.device.type, dtype=amp_dtype or torch.bfloat16,
                            enabled=amp_dtype is not None):
            loss = self.diffusion.loss(net, x0, generator=self.generator).float()
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        gnorm = torch.nn.utils.clip_grad_norm_(self.model.parameters(), c.grad_clip)
        self.optimizer.step()
        self.ema.update()
        self.step += 1
        self.train_seconds += time.perf_counter() - t0
        value = float(loss.detach())
        if not math.isfinite(value):
            raise FloatingPointError(f"loss is {value} at step {self.step} ({self.run_dir})")
        return StepRow(self.step, value, float(gnorm), lr, self.train_seconds)

    def train(self) -> dict:
        """Set up (unless done), run the steps left, return the summary (also RUN/summary.json).

        Rows are flushed every `log_every` steps and before each checkpoint (every
        `checkpoint_every` steps); the last step and the time limit (config.max_seconds of
        this call) do both."""
        if not self._set_up:
            self.setup()
        c = self.config
        self.start_step, self._t_call, self.stopped_early = self.step, time.perf_counter(), False
        self._call("on_start")
        while self.step < c.steps:
            self._rows.append(self.train_step())
            timed_out = (c.max_seconds is not None
                         and time.perf_counter() - self._t_call >= c.max_seconds)
            last = self.step == c.steps
            if self.step % c.log_every == 0 or last or timed_out:
                recent = float(np.mean([r.loss for r in self._rows]))
                self._flush()
                self._call("on_log", recent)
                self.log(f"step {self.step}/{c.steps} loss {recent:.4f}")
            if self.step % c.checkpoint_every == 0 or last or timed_out:
                self._flush()
                self.save_checkpoint()
                self._call("on_checkpoint")
            if timed_out:
                self.stopped_early = self.step < c.steps
                break
        if self.resumed_from is None and self.step == 0:
            self.save_checkpoint()               # steps=0: still leave a loadable run
        summary = self.summary()
        atomic.write_json(self.run_dir / SUMMARY_NAME, summary)
        self._call("on_end", summary)
        return summary

    def _flush(self) -> None:
        if self._rows:
            rows, self._rows = self._rows, []
            self._call("on_rows", rows)

    def _call(self, hook: str, *args) -> None:
        for cb in self.callbacks:
            getattr(cb, hook)(self, *args)

    def summary(self) -> dict:
        """The run's summary (RUN/summary.json): steps, times, final loss (mean of the last
        100 logged steps), files, data, pruning, device."""
        c, run_dir = self.config, self.run_dir
        done = self.step - self.start_step
        losses = read_loss_log(run_dir / LOSS_CSV_NAME)["loss"]
        tail = losses[-min(100, len(losses)):] if len(losses) else []
        elapsed = time.perf_counter() - self._t_call
        return {
            "run_dir": str(run_dir), "checkpoint": str(self.checkpoint_path),
            "loss_csv": str(run_dir / LOSS_CSV_NAME), "loss_png": str(run_dir / LOSS_PNG_NAME),
            "step": self.step, "steps": c.steps, "start_step": self.start_step,
            "steps_done": done, "resumed_from": self.resumed_from,
            "stopped_early": self.stopped_early, "seconds": elapsed,
            "train_seconds": self.train_seconds,
            "steps_per_second": done / max(elapsed, 1e-9) if done else None,
            "final_loss": float(np.mean(tail)) if len(tail) else None,
            "parameters": self.num_parameters, "dataset": self.data_facts["folder"],
            "split": self.dataset.split, "shapes": len(self.dataset),
            "resolution": self.resolution,
            "pruning": None if self.pruning is None else {"mode": c.prune, **self.pruning.stats},
            "device": str(self.device),
            "peak_device_memory_mb": (torch.cuda.max_memory_allocated(self.device) / 2**20
                                      if self.device.type == "cuda" else None),
        }


def train(dataset_root: str | Path, run_dir: str | Path, config: TrainConfig | None = None,
          model_config=None, *, model_factory: Callable | None = None,
          progress: Callable[[dict], None] | None = None,
          log: Callable[[str], None] | None = None,
          callbacks: Sequence[TrainerCallback] = (), condition=None) -> dict:
    """Train (or resume) a run; returns the summary (also written to RUN/summary.json).

    dataset_root: a build output OUT (consolidated first when OUT/consolidated is missing)
    or a consolidated folder. config: TrainConfig (default `TrainConfig.toy()`).
    model_config: ModelConfig (default `ModelConfig.toy()`). model_factory(model_config,
    resolution) -> nn.Module with forward(x (B, N, 7), logsnr (B,)) -> (B, N, 7); default
    `default_model_factory` (TetUNet). progress(event dict) is called every `log_every`
    steps, at every checkpoint and at the end (`ProgressEvents`); callbacks: more
    `TrainerCallback`s. A run folder holding a checkpoint of a different model config or
    dataset raises ValueError (use a new folder). condition: a conditional model's
    `tetrapipe.diffusion.condition.RunCondition` (labels or per-record embeddings; the
    checkpoint keeps its `state()` as "condition"), None for an unconditional one.
    """
    extra = [*callbacks, *([ProgressEvents(progress)] if progress is not None else [])]
    return Trainer(dataset_root, run_dir, config, model_config, model_factory=model_factory,
                   callbacks=extra, log=log, condition=condition).train()
