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
The log and the plot are the `LossLog` and `LossPlot` callbacks; `progress` is `ProgressEvents`
(`tetrapipe.diffusion.train_log`, which holds the writers); the split and its batches come from
`tetrapipe.diffusion.batches`. Both modules' public names are re-exported here.
"""
from __future__ import annotations

import dataclasses
import io
import json
import math
import time
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch

from tetrapipe.diffusion.batches import STD_FLOOR as STD_FLOOR  # `X as X`: re-exported here
from tetrapipe.diffusion.batches import BatchSource as BatchSource
from tetrapipe.diffusion.batches import dataset_folder as dataset_folder
from tetrapipe.diffusion.batches import load_training_set as load_training_set
from tetrapipe.diffusion.batches import pick_split as pick_split
from tetrapipe.diffusion.checkpoint import CHECKPOINT_NAME as CHECKPOINT_NAME
from tetrapipe.diffusion.checkpoint import MAX_CHECKPOINT_BYTES as MAX_CHECKPOINT_BYTES
from tetrapipe.diffusion.checkpoint import MAX_MODEL_PARAMS as MAX_MODEL_PARAMS
from tetrapipe.diffusion.checkpoint import check_run_checkpoint as check_run_checkpoint
from tetrapipe.diffusion.checkpoint import estimate_parameters as estimate_parameters
from tetrapipe.diffusion.checkpoint import model_config_from_dict as model_config_from_dict
from tetrapipe.diffusion.condition import Conditioned, trainer_batches
from tetrapipe.diffusion.config import AMP_MODES as AMP_MODES  # `X as X`: re-exported here
from tetrapipe.diffusion.config import LR_SCHEDULES as LR_SCHEDULES
from tetrapipe.diffusion.config import ModelConfig, TrainConfig
from tetrapipe.diffusion.config import scaled_resolutions as scaled_resolutions
from tetrapipe.diffusion.hierarchy import build_hierarchy
from tetrapipe.diffusion.process import EMA, Diffusion, DiffusionConfig
from tetrapipe.diffusion.prune import prune as prune_hierarchy
from tetrapipe.diffusion.train_log import LOSS_COLUMNS as LOSS_COLUMNS
from tetrapipe.diffusion.train_log import LOSS_CSV_NAME as LOSS_CSV_NAME
from tetrapipe.diffusion.train_log import LOSS_PNG_NAME as LOSS_PNG_NAME
from tetrapipe.diffusion.train_log import LossLog as LossLog
from tetrapipe.diffusion.train_log import LossPlot as LossPlot
from tetrapipe.diffusion.train_log import ProgressEvents as ProgressEvents
from tetrapipe.diffusion.train_log import StepRow as StepRow
from tetrapipe.diffusion.train_log import TrainerCallback as TrainerCallback
from tetrapipe.diffusion.train_log import moving_average as moving_average
from tetrapipe.diffusion.train_log import plot_loss_png as plot_loss_png
from tetrapipe.diffusion.train_log import read_loss_log as read_loss_log
from tetrapipe.diffusion.train_log import write_loss_png as write_loss_png
from tetrapipe.diffusion.unet import TetUNet
from tetrapipe.pipeline import atomic
from tetrapipe.pipeline.dataset import dataset_grid
from tetrapipe.pipeline.devices import resolve_device
from tetrapipe.pipeline.grid import copy_grid_file

CONFIG_NAME = "config.json"
SUMMARY_NAME = "summary.json"
CHECKPOINT_FORMAT = 1


#: TrainConfig.amp -> autocast dtype (None: float32 throughout)
AMP_DTYPES = {None: None, "bf16": torch.bfloat16}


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


# ---------------------------------------------------------------------------- training
def _json(value) -> str:
    return json.dumps(value, sort_keys=True, default=str)


def _field_defaults(cfg) -> dict:
    """{field: default} of a dataclass config (default or default_factory()); {} otherwise."""
    if not dataclasses.is_dataclass(cfg):
        return {}
    out = {}
    for f in dataclasses.fields(cfg):
        if f.default is not dataclasses.MISSING:
            out[f.name] = f.default
        elif f.default_factory is not dataclasses.MISSING:
            out[f.name] = f.default_factory()
    return out


def model_config_changes(saved: dict, model_config) -> list[str]:
    """Why a run checkpointed with model config `saved` (a dict) cannot resume with
    `model_config` (a dataclass or a dict): one line per field that differs; [] = the same
    network. A field the checkpoint lacks (added to the config class since) counts as
    unchanged while its current value is its default, so older runs keep resuming."""
    now, defaults = config_to_dict(model_config), _field_defaults(model_config)
    changes = []
    for name in sorted(set(saved) | set(now)):
        if name not in now:
            changes.append(f"{name}: {saved[name]!r} in the checkpoint, not a field now")
        elif name in saved:
            if _json(saved[name]) != _json(now[name]):
                changes.append(f"{name}: {saved[name]!r} in the checkpoint, {now[name]!r} now")
        elif name not in defaults:
            changes.append(f"{name}: not in the checkpoint, and the field has no default")
        elif _json(now[name]) != _json(defaults[name]):
            changes.append(f"{name}: not in the checkpoint (a field added since), {now[name]!r}"
                           f" now, not its default {defaults[name]!r}")
    return changes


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
        changes = model_config_changes(ckpt["model_config"], self.model_config)
        if changes:
            raise ValueError(f"{path}: trained with another model config ({'; '.join(changes)});"
                             f" use a new run folder")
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
