"""Train the TetraDiffusion model on a consolidated dataset, resumably.

`train(dataset_root, run_dir, config, model_config)` reads OUT/consolidated (running
`pipeline.dataset.consolidate` first when it is missing), normalises the split to [-1, 1]
with non-surface masking (`pipeline.dataset.TetDataset`), builds the grid hierarchy for the
dataset's resolution and the TetUNet, and minimises the v-prediction diffusion loss
(`diffusion.process.Diffusion`) with AdamW, gradient clipping and an EMA copy.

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
"""
from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import time
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from diffusion.config import (AMP_MODES, LR_SCHEDULES, TrainConfig,  # noqa: F401  (re-exported)
                              scaled_resolutions)
from pipeline import atomic
from pipeline.devices import resolve_device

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
    from pipeline import dataset as ds

    root = Path(root)
    if (root / ds.SPLITS_NAME).is_file():
        return root
    folder = root / ds.CONSOLIDATED_DIR
    if not (folder / ds.SPLITS_NAME).is_file():
        ds.consolidate(root)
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


def load_training_set(root: str | Path, split: str | None = None):
    """(TetDataset over the chosen split (normalised, non-surface masked), consolidated folder)."""
    from pipeline.dataset import TetDataset

    folder = dataset_folder(root)
    info = json.loads((folder / "splits.json").read_text())
    ds = TetDataset(folder, pick_split(info, split), normalize=True, mask_non_surface=True)
    if len(ds) == 0:
        raise ValueError(f"{folder}: split {ds.split!r} is empty")
    return ds, folder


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
        from pipeline.dataset import normalize

        self.dataset, self.batch_size, self.seed = dataset, batch_size, seed
        self.keep = None if keep is None else torch.as_tensor(keep, dtype=torch.long)
        self.size = len(dataset)
        n = int(dataset.info["num_vertices"])
        self.items = None
        if self.size * n * 7 * 4 <= preload_max_bytes:
            # read through the dataset's shards block by block into one normalised array
            x = np.empty((self.size, n, 7), np.float32)
            for lo, block in dataset.blocks(max_rows=64):
                x[lo:lo + len(block)] = normalize(block, dataset.deform_bound, dataset.edges)
            self.items = self._select(torch.from_numpy(x))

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
    from diffusion.unet import TetUNet

    if pruning is not None:
        return TetUNet(model_config, pruning.hierarchy)
    return TetUNet(model_config, _hierarchy(model_config, resolution, grid))


def _hierarchy(model_config, resolution: int, grid=None):
    from diffusion.hierarchy import build_hierarchy

    res = list(model_config.resolutions)
    if res[0] != resolution:
        raise ValueError(f"model level 0 is R={res[0]} but the dataset is R={resolution}: "
                         f"use a model config whose resolutions start at {resolution} "
                         f"(ModelConfig.at_resolution({resolution}))")
    return build_hierarchy(res, base=grid)


def make_pruning(model_config, resolution: int, mode: str | int, sdf=None,
                 core0: np.ndarray | None = None, grid=None):
    """diffusion.prune.Pruning for the training shapes' sdf (S, N) (or an iterable of
    (B, N) blocks of it, `TetDataset.channel(0)`) or a level-0 core mask (N,) bool (a checkpoint keeps it, so sampling rebuilds the same pruning).
    mode: "exact" (receptive field) or rings (int)."""
    from diffusion.prune import prune

    return prune(_hierarchy(model_config, resolution, grid), model_config, sdf=sdf, core0=core0,
                 rings=None if mode == "exact" else int(mode))


def config_to_dict(cfg) -> dict:
    return dataclasses.asdict(cfg) if dataclasses.is_dataclass(cfg) else dict(cfg or {})


def model_config_from_dict(d: dict):
    """ModelConfig from its checkpointed dict."""
    from diffusion.config import ModelConfig

    return ModelConfig.from_dict(d)


def diffusion_config(resolution: int, overrides: dict | None = None):
    """DiffusionConfig for data at `resolution`: the schedule's shift follows the grid
    (`DiffusionConfig.for_resolution`: noise_d / image_d = 32 / R, the paper's 32/128 at
    R=128, no shift at the toy's R=32), `overrides` (field: value) on top."""
    from diffusion.process import DiffusionConfig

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
    return torch.load(Path(path), map_location="cpu", weights_only=True)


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
    from PIL import Image, ImageDraw, ImageFont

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


# ---------------------------------------------------------------------------- training
def _same_model(saved: dict, now: dict) -> bool:
    return json.dumps(saved, sort_keys=True, default=str) == json.dumps(now, sort_keys=True,
                                                                      default=str)


def train(dataset_root: str | Path, run_dir: str | Path, config: TrainConfig | None = None,
          model_config=None, *, model_factory: Callable | None = None,
          progress: Callable[[dict], None] | None = None,
          log: Callable[[str], None] | None = None) -> dict:
    """Train (or resume) a run; returns the summary (also written to RUN/summary.json).

    dataset_root: a build output OUT (consolidated first when OUT/consolidated is missing)
    or a consolidated folder. config: TrainConfig (default `TrainConfig.toy()`).
    model_config: ModelConfig (default `ModelConfig.toy()`). model_factory(model_config,
    resolution) -> nn.Module with forward(x (B, N, 7), logsnr (B,)) -> (B, N, 7); default
    `default_model_factory` (TetUNet). progress(event dict) is called every `log_every`
    steps, at every checkpoint and at the end. A run folder holding a checkpoint of a
    different model config or dataset raises ValueError (use a new folder).
    """
    from diffusion.process import EMA, Diffusion

    config = config or TrainConfig.toy()
    if model_config is None:
        from diffusion.config import ModelConfig

        model_config = ModelConfig.toy()
    factory = model_factory or default_model_factory
    log = log or (lambda _m: None)
    emit = progress or (lambda _e: None)
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    if config.threads:
        torch.set_num_threads(config.threads)

    ds, folder = load_training_set(dataset_root, config.split)
    info = ds.info
    resolution = int(info["resolution"])
    data_facts = {"folder": str(folder.resolve()), "split": ds.split, "keys": list(ds.keys),
                  "resolution": resolution, "grid_hash": info["grid_hash"],
                  "num_vertices": int(info["num_vertices"]),
                  "deform_bound": float(info["deform_bound"]), "channels": info["channels"]}
    grid0 = None                 # level 0: the data's grid file, when not the generated grid
    if info.get("grid_file"):
        from pipeline.dataset import dataset_grid
        from pipeline.grid import copy_grid_file

        grid0 = dataset_grid(folder)
        copy_grid_file(folder / info["grid_file"], run_dir)   # sampling needs no dataset
        data_facts["grid_file"] = info["grid_file"]
    mcfg = config_to_dict(model_config)
    diff_cfg = diffusion_config(resolution, config.diffusion)
    diffusion = Diffusion(diff_cfg)

    ckpt_path = run_dir / CHECKPOINT_NAME
    ckpt = load_checkpoint(ckpt_path) if ckpt_path.is_file() else None
    if ckpt is not None:
        if not _same_model(ckpt["model_config"], mcfg):
            raise ValueError(f"{ckpt_path}: trained with another model config; use a new run folder")
        if ckpt["data"]["grid_hash"] != data_facts["grid_hash"]:
            raise ValueError(f"{ckpt_path}: trained on another grid; use a new run folder")
        if (ckpt.get("pruning") or {}).get("mode") != config.prune:
            raise ValueError(f"{ckpt_path}: trained with prune={(ckpt.get('pruning') or {}).get('mode')!r}; "
                             f"use the same or a new run folder")

    pruning = None
    if config.prune is not None:
        if model_factory is not None:
            raise ValueError("prune needs the TetUNet (no custom model_factory)")
        pruning = make_pruning(model_config, resolution, config.prune,
                               sdf=ds.channel(0, max_rows=16), grid=grid0)   # streamed
        log(f"pruning ({pruning.stats['mode']}): kept {pruning.stats['kept_fraction']:.1%} of "
            f"the vertices over all levels, {len(pruning.index)}/{data_facts['num_vertices']} at level 0")
    torch.manual_seed(config.seed)       # initial weights (and dropout) from the seed
    if pruning is not None:
        model = default_model_factory(model_config, resolution, pruning)
    elif model_factory is None:
        model = default_model_factory(model_config, resolution, grid=grid0)
    else:
        model = factory(model_config, resolution)
    device = resolve_device(config.device)
    model.to(device).train()
    n_params = int(sum(p.numel() for p in model.parameters()))
    opt = torch.optim.AdamW(model.parameters(), lr=config.lr, betas=config.betas,
                            weight_decay=config.weight_decay)
    ema = EMA(model, decay=config.ema_decay)
    gen = torch.Generator().manual_seed(config.seed)
    step, train_seconds, resumed_from = 0, 0.0, None
    if ckpt is not None:
        model.load_state_dict(ckpt["model"])
        opt.load_state_dict(ckpt["optimizer"])
        ema.load_state_dict(ckpt["ema"])
        gen.set_state(ckpt["rng"]["generator"])
        torch.set_rng_state(ckpt["rng"]["torch"])
        _set_numpy_rng_state(ckpt["rng"]["numpy"])
        step, train_seconds = int(ckpt["step"]), float(ckpt.get("train_seconds", 0.0))
        resumed_from = step
        log(f"resumed {run_dir} at step {step}")
    _truncate_loss_log(run_dir / LOSS_CSV_NAME, step)
    atomic.write_json(run_dir / CONFIG_NAME, {"train": config.to_dict(), "model": mcfg,
                                              "diffusion": config_to_dict(diff_cfg),
                                              "data": data_facts, "parameters": n_params})
    batches = BatchSource(ds, config.batch_size, config.seed,
                          keep=None if pruning is None else pruning.index,
                          preload_max_bytes=config.preload_max_bytes)
    prune_state = None if pruning is None else {
        "mode": config.prune, "core0": torch.from_numpy(pruning.core[0].copy()),
        "stats": pruning.stats, "kept0": int(len(pruning.index))}

    def checkpoint() -> None:
        save_checkpoint(ckpt_path, {
            "format": CHECKPOINT_FORMAT, "step": step, "train_seconds": train_seconds,
            "model": model.state_dict(), "ema": ema.state_dict(), "optimizer": opt.state_dict(),
            "rng": {"torch": torch.get_rng_state(), "generator": gen.get_state(),
                    "numpy": _numpy_rng_state()},
            "train_config": config.to_dict(), "model_config": mcfg,
            "diffusion_config": config_to_dict(diff_cfg), "data": data_facts,
            "parameters": n_params, "pruning": prune_state})
        write_loss_png(run_dir)

    amp_dtype = AMP_DTYPES[config.amp]
    start_step, t_call = step, time.perf_counter()
    rows: list[tuple] = []
    stopped_early = False
    emit({"event": "start", "step": step, "steps": config.steps, "parameters": n_params})
    while step < config.steps:
        t0 = time.perf_counter()
        lr = config.lr_at(step)
        for g in opt.param_groups:
            g["lr"] = lr
        x0 = batches.batch(step).to(device, non_blocking=True)
        with torch.autocast(device.type, dtype=amp_dtype or torch.bfloat16, enabled=amp_dtype is not None):
            loss = diffusion.loss(model, x0, generator=gen).float()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        gnorm = torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
        opt.step()
        ema.update()
        step += 1
        train_seconds += time.perf_counter() - t0
        value = float(loss.detach())
        if not math.isfinite(value):
            raise FloatingPointError(f"loss is {value} at step {step} ({run_dir})")
        rows.append((step, value, float(gnorm), lr, train_seconds))
        timed_out = (config.max_seconds is not None
                     and time.perf_counter() - t_call >= config.max_seconds)
        if step % config.log_every == 0 or step == config.steps or timed_out:
            _append_rows(run_dir / LOSS_CSV_NAME, rows)
            recent = float(np.mean([r[1] for r in rows]))
            rows.clear()
            emit({"event": "progress", "step": step, "steps": config.steps, "loss": recent,
                  "seconds": train_seconds})
            log(f"step {step}/{config.steps} loss {recent:.4f}")
        if step % config.checkpoint_every == 0 or step == config.steps or timed_out:
            _append_rows(run_dir / LOSS_CSV_NAME, rows)
            rows.clear()
            checkpoint()
            emit({"event": "checkpoint", "step": step, "steps": config.steps})
        if timed_out:
            stopped_early = step < config.steps
            break
    if ckpt is None and step == 0:
        checkpoint()                         # steps=0: still leave a loadable run
    elif start_step == step:
        write_loss_png(run_dir)
    done = step - start_step
    loss_log = read_loss_log(run_dir / LOSS_CSV_NAME)
    tail = loss_log["loss"][-max(1, min(100, len(loss_log["loss"]))):] if len(loss_log["loss"]) else []
    summary = {
        "run_dir": str(run_dir), "checkpoint": str(ckpt_path),
        "loss_csv": str(run_dir / LOSS_CSV_NAME), "loss_png": str(run_dir / LOSS_PNG_NAME),
        "step": step, "steps": config.steps, "start_step": start_step, "steps_done": done,
        "resumed_from": resumed_from, "stopped_early": stopped_early,
        "seconds": time.perf_counter() - t_call, "train_seconds": train_seconds,
        "steps_per_second": done / max(time.perf_counter() - t_call, 1e-9) if done else None,
        "final_loss": float(np.mean(tail)) if len(tail) else None,
        "parameters": n_params, "dataset": data_facts["folder"], "split": ds.split,
        "shapes": len(ds), "resolution": resolution,
        "pruning": None if pruning is None else {"mode": config.prune, **pruning.stats},
        "device": str(device),
        "peak_device_memory_mb": (torch.cuda.max_memory_allocated(device) / 2**20
                                  if device.type == "cuda" else None),
    }
    atomic.write_json(run_dir / SUMMARY_NAME, summary)
    emit({"event": "end", **summary})
    return summary
