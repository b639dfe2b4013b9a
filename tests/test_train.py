"""tetrapipe.diffusion.train: the training loop, checkpoints, exact resume, loss log and plot.

The loop is exercised with a tiny per-vertex network (fast); tests/test_memorisation.py
runs the real TetUNet end to end.
"""
from __future__ import annotations

import csv
import dataclasses
import io
import json

import numpy as np
import pytest
import torch
from PIL import Image
from torch import nn

from tetrapipe.diffusion import batches, train_log
from tetrapipe.diffusion import sample as sm
from tetrapipe.diffusion import train as tr
from tetrapipe.diffusion.config import ModelConfig, TrainConfig
from tetrapipe.diffusion.process import Diffusion, DiffusionConfig
from tetrapipe.flows.presets import train_configs
from tetrapipe.pipeline import manifest as mf
from tetrapipe.pipeline import store
from tetrapipe.pipeline.dataset import TetDataset
from tetrapipe.pipeline.grid import make_grid

R = 8


@dataclasses.dataclass
class TinyConfig:
    hidden: int = 16
    dropout: float = 0.1


class Tiny(nn.Module):
    """Per-vertex MLP with a learned per-vertex code (so it can memorise) and dropout
    (so the loop's RNG restoration matters)."""

    def __init__(self, n: int, hidden: int, dropout: float):
        super().__init__()
        self.inp = nn.Linear(8, hidden)
        self.code = nn.Parameter(torch.zeros(n, hidden))
        self.drop = nn.Dropout(dropout)
        self.out = nn.Linear(hidden, 7)

    def forward(self, x, logsnr):
        t = (logsnr / 10.0)[:, None, None].expand(*x.shape[:2], 1)
        return self.out(self.drop(torch.nn.functional.silu(self.inp(torch.cat([x, t], -1)) + self.code)))


def tiny_factory(cfg, resolution):
    cfg = cfg if isinstance(cfg, TinyConfig) else TinyConfig(**cfg)
    return Tiny(make_grid(resolution).num_vertices, cfg.hidden, cfg.dropout)


def write_dataset(out, shapes=3, resolution=R, split="train"):
    """Sphere records of different radii (sdf +-1, bounded deform, colour) + a manifest."""
    grid = make_grid(resolution)
    v = grid.vertices.astype(np.float64)
    for k in range(shapes):
        rng = np.random.default_rng(k)
        sdf = np.where(np.linalg.norm(v, axis=1) < 0.4 + 0.15 * k, -1.0, 1.0).astype(np.float32)
        deform = rng.uniform(-1, 1, (len(v), 3)).astype(np.float32)
        color = rng.uniform(0, 1, (len(v), 3)).astype(np.float32)
        key = f"key-{k}"
        meta = {"key": key, "metrics": {"chamfer_l1": 0.01, "fscore_h": 0.99},
                "grid": {"resolution": resolution, "hash": grid.hash},
                "config": {"deform_bound2": 2.0}}
        store.write_record(mf.record_folder(out, "s", f"m{k}"), sdf=sdf, deform=deform,
                           color=color, meta=meta)
        mf.Manifest(out).append({"synset": "s", "model_id": f"m{k}", "status": "done",
                                 "record_key": key, "split": split})
    return out


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_dataset(tmp_path_factory.mktemp("ds") / "out")


def cfg(**kw):
    base = dict(steps=12, batch_size=2, lr=1e-2, warmup_steps=3, checkpoint_every=5,
                log_every=2, seed=3)
    base.update(kw)
    return tr.TrainConfig(**base)


def run(dataset, run_dir, **kw):
    return tr.train(dataset, run_dir, cfg(**kw), TinyConfig(), model_factory=tiny_factory)


def test_consolidates_trains_and_writes_the_run(tmp_path):
    out = write_dataset(tmp_path / "out")
    assert not (out / "consolidated").exists()
    s = run(out, tmp_path / "run")
    assert (out / "consolidated" / "splits.json").is_file()
    assert s["step"] == 12 and s["steps_done"] == 12 and s["resumed_from"] is None
    assert s["shapes"] == 3 and s["split"] == "train" and s["resolution"] == R
    ck = tr.load_checkpoint(tmp_path / "run" / tr.CHECKPOINT_NAME)
    assert ck["step"] == 12
    assert set(ck) >= {"model", "ema", "optimizer", "rng", "train_config", "model_config",
                       "diffusion_config", "data"}
    assert ck["model_config"] == {"hidden": 16, "dropout": 0.1}
    assert ck["data"]["keys"] == ["s/m0", "s/m1", "s/m2"]
    # read without torch (what `tetrapipe sample` checks first): the same facts, every tensor
    # of the real checkpoint (weights, EMA, optimiser, RNG states) with its shape and dtype
    from tetrapipe.diffusion.checkpoint import check_run_checkpoint, peek_checkpoint
    from tetrapipe.pipeline.torchfile import TensorInfo, tensors
    path = tmp_path / "run" / tr.CHECKPOINT_NAME
    peeked = peek_checkpoint(path)
    assert check_run_checkpoint(peeked, path, default_model=False) is None
    assert {k: peeked[k] for k in ("step", "data", "model_config", "train_config")} == \
        {k: ck[k] for k in ("step", "data", "model_config", "train_config")}

    def torch_tensors(o, name=""):
        if isinstance(o, torch.Tensor):
            return [(name, TensorInfo(str(o.dtype).removeprefix("torch."), tuple(o.shape),
                                      "", 0, o.element_size()))]
        items = o.items() if isinstance(o, dict) else enumerate(o) \
            if isinstance(o, (list, tuple)) else ()
        fmt = (lambda k: f"{name}.{k}" if name else str(k)) if isinstance(o, dict) \
            else (lambda k: f"{name}[{k}]")
        return [t for k, v in items for t in torch_tensors(v, fmt(k))]

    def key(t):
        return t.dtype, t.shape, t.itemsize

    want = sorted((n, key(t)) for n, t in torch_tensors(ck))
    assert len(want) > 10 and [(n, key(t)) for n, t in tensors(peeked)] == want
    # EMA differs from the raw weights after training, and tracks them
    assert not torch.equal(ck["ema"]["shadow"]["code"], ck["model"]["code"])
    log = train_log.read_loss_log(tmp_path / "run" / train_log.LOSS_CSV_NAME)
    np.testing.assert_array_equal(log["step"], np.arange(1, 13))
    assert np.all(log["grad_norm"] > 0) and np.all(np.diff(log["seconds"]) >= 0)
    # warm-up: lr rises linearly to 1e-2 over 3 steps, then stays
    np.testing.assert_allclose(log["lr"][:4], [1e-2 / 3, 2e-2 / 3, 1e-2, 1e-2])
    png = Image.open(tmp_path / "run" / train_log.LOSS_PNG_NAME)
    assert png.format == "PNG" and png.size == (720, 420)
    saved = json.loads((tmp_path / "run" / tr.SUMMARY_NAME).read_text())
    assert saved["step"] == 12


def test_resume_is_bit_exact_and_the_log_stays_consistent(dataset, tmp_path):
    full = tmp_path / "full"
    run(dataset, full)
    part = tmp_path / "part"
    s1 = run(dataset, part, steps=7)          # checkpoints at 5 and 7
    assert s1["step"] == 7
    # a crash after the log was appended but before the next checkpoint: rows 8..9 and a
    # torn line are on disk, the checkpoint says 7
    with open(part / train_log.LOSS_CSV_NAME, "a") as fh:
        fh.write("8,0.5,1.0,0.01,9.0\n9,0.5,1.0,0.01,9.5\n10,0.4")
    s2 = run(dataset, part)
    assert s2["resumed_from"] == 7 and s2["start_step"] == 7 and s2["steps_done"] == 5
    a = tr.load_checkpoint(full / tr.CHECKPOINT_NAME)
    b = tr.load_checkpoint(part / tr.CHECKPOINT_NAME)
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k
    for k in a["ema"]["shadow"]:
        assert torch.equal(a["ema"]["shadow"][k], b["ema"]["shadow"][k]), k
    assert torch.equal(a["rng"]["generator"], b["rng"]["generator"])
    la = train_log.read_loss_log(full / train_log.LOSS_CSV_NAME)
    lb = train_log.read_loss_log(part / train_log.LOSS_CSV_NAME)
    np.testing.assert_array_equal(lb["step"], np.arange(1, 13))
    np.testing.assert_array_equal(la["loss"], lb["loss"])
    np.testing.assert_array_equal(la["grad_norm"], lb["grad_norm"])


def test_finished_run_does_nothing_and_more_steps_extend_it(dataset, tmp_path):
    run(dataset, tmp_path / "r", steps=4)
    again = run(dataset, tmp_path / "r", steps=4)
    assert again["steps_done"] == 0 and again["step"] == 4
    more = run(dataset, tmp_path / "r", steps=6)
    assert more["steps_done"] == 2 and more["step"] == 6
    np.testing.assert_array_equal(train_log.read_loss_log(tmp_path / "r" / train_log.LOSS_CSV_NAME)["step"],
                                  np.arange(1, 7))


def test_other_model_config_in_the_run_folder_is_refused(dataset, tmp_path):
    run(dataset, tmp_path / "r", steps=2)
    with pytest.raises(ValueError, match="another model config"):
        tr.train(dataset, tmp_path / "r", cfg(steps=3), TinyConfig(hidden=8),
                 model_factory=tiny_factory)


@dataclasses.dataclass
class TinyConfigWithGate(TinyConfig):
    """TinyConfig after a release that added a field with a default."""

    gate: float = 0.0


def test_a_model_config_field_added_with_its_default_resumes_older_runs(dataset, tmp_path):
    """A checkpoint written before `gate` existed (TinyConfig) resumes under the class that
    has it while it holds its default; another value is refused, naming the field."""
    run(dataset, tmp_path / "r", steps=2)
    assert "gate" not in tr.load_checkpoint(tmp_path / "r" / tr.CHECKPOINT_NAME)["model_config"]
    with pytest.raises(ValueError, match=r"another model config \(gate: not in the checkpoint"
                                         r" \(a field added since\), 0.5 now, not its default 0.0"):
        tr.train(dataset, tmp_path / "r", cfg(steps=3), TinyConfigWithGate(gate=0.5),
                 model_factory=tiny_factory)
    s = tr.train(dataset, tmp_path / "r", cfg(steps=3), TinyConfigWithGate(),
                 model_factory=tiny_factory)
    assert s["resumed_from"] == 2 and s["step"] == 3 and s["steps_done"] == 1
    # the resumed run's checkpoint now holds the field; a changed old field is still refused
    ck = tr.load_checkpoint(tmp_path / "r" / tr.CHECKPOINT_NAME)
    assert ck["model_config"] == {"hidden": 16, "dropout": 0.1, "gate": 0.0}
    with pytest.raises(ValueError, match=r"dropout: 0.1 in the checkpoint, 0.2 now"):
        tr.train(dataset, tmp_path / "r", cfg(steps=4), TinyConfigWithGate(dropout=0.2),
                 model_factory=tiny_factory)


def test_model_config_changes_of_a_tetunet_checkpoint_dict():
    """ModelConfig's own dict with a field removed (a checkpoint older than that field)."""
    now = ModelConfig.toy()
    saved = now.to_dict()
    assert tr.model_config_changes(saved, now) == []
    del saved["logsnr_scale"]
    assert tr.model_config_changes(saved, now) == []
    assert tr.model_config_changes(saved, ModelConfig(logsnr_scale=10.0)) == [
        "logsnr_scale: not in the checkpoint (a field added since), 10.0 now, not its default 20.0"]
    assert tr.model_config_changes({**saved, "old": 1}, now) == [
        "old: 1 in the checkpoint, not a field now"]
    assert tr.model_config_changes(saved, ModelConfig(channels=[32, 64, 128])) == [
        "channels: [32, 64, 64] in the checkpoint, [32, 64, 128] now"]
    # a plain-dict config has no defaults: a key it adds is a change
    assert tr.model_config_changes({"hidden": 16}, {"hidden": 16, "gate": 0.0}) == [
        "gate: not in the checkpoint, and the field has no default"]


def test_time_limit_stops_with_a_checkpoint(dataset, tmp_path):
    s = run(dataset, tmp_path / "r", steps=1000, max_seconds=0.0)
    assert s["stopped_early"] and s["step"] == 1
    assert tr.load_checkpoint(tmp_path / "r" / tr.CHECKPOINT_NAME)["step"] == 1


def test_progress_events(dataset, tmp_path):
    events = []
    tr.train(dataset, tmp_path / "r", cfg(steps=4, log_every=2, checkpoint_every=3),
             TinyConfig(), model_factory=tiny_factory, progress=events.append)
    kinds = [(e["event"], e.get("step")) for e in events]
    assert kinds[0] == ("start", 0) and kinds[-1][0] == "end"
    assert ("progress", 2) in kinds and ("progress", 4) in kinds
    assert ("checkpoint", 3) in kinds and ("checkpoint", 4) in kinds


class Recorder(train_log.TrainerCallback):
    """Every hook call as (hook, step, payload)."""

    def __init__(self):
        self.calls = []

    def on_start(self, trainer):
        self.calls.append(("start", trainer.step, None))

    def on_rows(self, trainer, rows):
        self.calls.append(("rows", trainer.step, [r.step for r in rows]))
        self.rows = getattr(self, "rows", []) + list(rows)

    def on_log(self, trainer, loss):
        self.calls.append(("log", trainer.step, loss))

    def on_checkpoint(self, trainer):
        assert tr.load_checkpoint(trainer.checkpoint_path)["step"] == trainer.step
        self.calls.append(("checkpoint", trainer.step, None))

    def on_end(self, trainer, summary):
        assert json.loads((trainer.run_dir / tr.SUMMARY_NAME).read_text())["step"] == summary["step"]
        self.calls.append(("end", trainer.step, None))


def test_callbacks_see_each_row_once_in_loop_order(dataset, tmp_path):
    rec = Recorder()
    s = tr.train(dataset, tmp_path / "r", cfg(steps=7, log_every=3, checkpoint_every=5),
                 TinyConfig(), model_factory=tiny_factory, callbacks=[rec])
    hooks = [(h, st, p) for h, st, p in rec.calls if h != "log"]
    assert hooks == [("start", 0, None), ("rows", 3, [1, 2, 3]), ("rows", 5, [4, 5]),
                     ("checkpoint", 5, None), ("rows", 6, [6]), ("rows", 7, [7]),
                     ("checkpoint", 7, None), ("end", 7, None)]
    logs = [(st, p) for h, st, p in rec.calls if h == "log"]
    assert [st for st, _ in logs] == [3, 6, 7]
    # the loss log holds exactly the rows the callbacks saw; a log's loss is the mean of the
    # rows flushed since the previous flush (a checkpoint flushes too: step 6 is alone)
    log = train_log.read_loss_log(tmp_path / "r" / train_log.LOSS_CSV_NAME)
    np.testing.assert_array_equal(log["loss"], [r.loss for r in rec.rows])
    assert logs[0][1] == pytest.approx(log["loss"][:3].mean())
    assert logs[1][1] == pytest.approx(log["loss"][5])
    assert s["steps_done"] == 7


def test_trainer_steps_alone_are_the_loops_steps(dataset, tmp_path):
    """What the benches time: `setup()` then `train_step()` gives the loop's rows."""
    t = tr.Trainer(dataset, tmp_path / "a", cfg(steps=4), TinyConfig(),
                   model_factory=tiny_factory).setup()
    rows = [t.train_step() for _ in range(4)]
    assert [r.step for r in rows] == [1, 2, 3, 4] and t.step == 4
    assert set(t.timings) >= {"data", "pruning", "model", "ema", "batches"}
    run(dataset, tmp_path / "b", steps=4)
    log = train_log.read_loss_log(tmp_path / "b" / train_log.LOSS_CSV_NAME)
    np.testing.assert_array_equal(log["loss"], [r.loss for r in rows])
    np.testing.assert_array_equal(log["grad_norm"], [r.grad_norm for r in rows])
    ck = tr.load_checkpoint(tmp_path / "b" / tr.CHECKPOINT_NAME)
    for k, v in t.model.state_dict().items():
        assert torch.equal(ck["model"][k], v), k


def _fixed_loss(model, x0):
    """Diffusion loss at pinned times and noise (the training loss is too noisy to compare)."""
    d = Diffusion(DiffusionConfig.for_resolution(R))
    g = torch.Generator().manual_seed(0)
    ts = torch.linspace(0.05, 0.95, 8)
    model.eval()
    with torch.no_grad():
        return float(torch.stack([
            d.losses(model, x0, t=torch.full((len(x0),), float(t)),
                     noise=torch.randn(x0.shape, generator=g)).mean() for t in ts]).mean())


def test_loss_falls_when_memorising(dataset, tmp_path):
    s = run(dataset, tmp_path / "r", steps=200, lr=1e-2, checkpoint_every=200, log_every=50)
    ck = tr.load_checkpoint(tmp_path / "r" / tr.CHECKPOINT_NAME)
    ds, _ = batches.load_training_set(dataset)
    x0 = batches.BatchSource(ds, 3, 0).items
    torch.manual_seed(3)                      # the run's seed: its initial weights
    before = _fixed_loss(tiny_factory(TinyConfig(), R), x0)
    trained = tiny_factory(TinyConfig(), R)
    trained.load_state_dict(ck["model"])
    after = _fixed_loss(trained, x0)
    assert after < 0.5 * before
    loss = train_log.read_loss_log(tmp_path / "r" / train_log.LOSS_CSV_NAME)["loss"]
    assert s["final_loss"] == pytest.approx(loss[-100:].mean())


def test_batches_cover_each_epoch_once(dataset):
    ds = TetDataset(dataset / "consolidated" if (dataset / "consolidated").exists()
                    else batches.dataset_folder(dataset), "train")
    src = batches.BatchSource(ds, batch_size=2, seed=5)
    seq = np.concatenate([src.indices(s) for s in range(6)])     # 12 draws = 4 epochs of 3
    for e in range(4):
        assert sorted(seq[3 * e: 3 * e + 3]) == [0, 1, 2]
    np.testing.assert_array_equal(src.indices(4), batches.BatchSource(ds, 2, 5).indices(4))
    # the in-memory and the memory-mapped paths give the same normalised batch
    lazy = batches.BatchSource(ds, batch_size=2, seed=5, preload_max_bytes=0)
    assert lazy.items is None
    assert torch.equal(src.batch(3), lazy.batch(3))
    x = src.batch(0)
    assert x.shape == (2, ds.info["num_vertices"], 7) and x.abs().max() <= 1.0


def test_split_choice():
    assert batches.pick_split({"splits": {"train": [], "val": []}}, None) == "train"
    assert batches.pick_split({"splits": {"all": []}}, None) == "all"
    assert batches.pick_split({"splits": {"val": [], "test": []}}, "val") == "val"
    with pytest.raises(ValueError, match="several splits"):
        batches.pick_split({"splits": {"val": [], "test": []}}, None)


def test_loss_plot_and_moving_average():
    np.testing.assert_allclose(train_log.moving_average([1, 2, 3, 4], 2), [1, 1.5, 2.5, 3.5])
    steps = np.arange(1, 501)
    png = train_log.plot_loss_png(steps, 1.0 / steps)
    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))
    assert img.shape == (420, 720, 3)
    dark = (img[..., 2] > 100) & (img[..., 0] < 60)              # the average's dark blue
    rows, cols = np.nonzero(dark[30:-45, 70:-20])
    # a falling curve: its left end is drawn higher (smaller row) than its right end
    assert rows[cols < 50].mean() < rows[cols > 550].mean()
    empty = Image.open(io.BytesIO(train_log.plot_loss_png([], [])))
    assert empty.size == (720, 420)


def test_presets():
    toy = tr.TrainConfig.toy()
    assert toy.grad_clip == 1.0 and toy.ema_decay == 0.995 and toy.batch_size == 1
    # what memorises four toy shapes within 10 minutes on one core (bench/memorise.py)
    assert toy.prune == 1 and toy.lr == 1e-3 and toy.diffusion == {"min_snr": None}
    assert tr.diffusion_config(32, toy.diffusion).min_snr is None
    paper = tr.TrainConfig.paper()
    assert paper.lr == 1e-4 and paper.grad_clip == 1.0 and paper.ema_decay == 0.995
    with pytest.raises(ValueError, match="unknown training preset"):
        train_configs("huge")
    assert tr.TrainConfig.toy(steps=5).steps == 5
    # the generalisation bench's recipe (BENCHMARKS.md): plain v-MSE, sdf band 3 weighted 3x
    cat, model = train_configs("category", 32)
    assert (cat.batch_size, cat.lr, cat.ema_decay, cat.prune, cat.lr_schedule, cat.sdf_band) == \
        (4, 1e-3, 0.999, 1, "cosine", 3) and model == ModelConfig.toy()
    d = tr.diffusion_config(32, cat.diffusion)
    assert d.min_snr is None and d.channel_weights == (3.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0)
    # the demo's: x-prediction on standardised channels, the small network
    demo, small = train_configs("demo", 32)
    assert demo.standardize and small.channels == [16, 32, 64] and small.resolutions == [32, 24, 16]
    dd = tr.diffusion_config(32, demo.diffusion)
    assert dd.prediction == "x" and dd.shift == 0.5
    assert (demo.batch_size, demo.ema_decay, demo.steps) == (4, 0.995, 1300)


# ---------------------------------------------------------------------------- real network
def test_training_presets_scale_the_model_to_the_data_resolution():
    assert ModelConfig.toy().at_resolution(32) == ModelConfig.toy()
    small = ModelConfig.toy().at_resolution(16)
    assert small.resolutions == [16, 12, 8] and small.channels == ModelConfig.toy().channels
    assert train_configs("paper", 128)[1].resolutions == [128, 96, 64, 48, 32]
    assert train_configs("paper", 192)[1] == ModelConfig.paper192()
    assert train_configs("paper", 64)[1].resolutions[0] == 64
    assert train_configs("toy", 16) == (TrainConfig.toy(), small)
    assert tr.scaled_resolutions([32, 24, 16], 8) == [8, 4]       # levels that would repeat go
    with pytest.raises(ValueError, match="unknown training preset"):
        train_configs("big", 32)


def test_tetunet_trains_pruned_and_samples_on_the_full_grid(tmp_path):
    out = write_dataset(tmp_path / "out", shapes=2, resolution=16)
    mcfg = ModelConfig.toy().at_resolution(16)
    s = tr.train(out, tmp_path / "run", cfg(steps=2, batch_size=2, prune=1), mcfg)
    kept0 = s["pruning"]["levels"][0]["kept"]
    n0 = make_grid(16).num_vertices
    assert s["pruning"]["mode"] == "1 rings" and 0 < kept0 < n0
    ck = tr.load_checkpoint(tmp_path / "run" / tr.CHECKPOINT_NAME)
    assert ck["pruning"]["mode"] == 1 and ck["pruning"]["core0"].shape == (n0,)
    with pytest.raises(ValueError, match="prune"):
        tr.train(out, tmp_path / "run", cfg(steps=3, batch_size=2), mcfg)
    doc = sm.sample(tmp_path / "run", tmp_path / "samples", count=1, steps=2, preview=False)
    with np.load(doc["samples"][0]["npz"]) as z:
        sdf, deform = z["sdf"], z["deform"]
    assert sdf.shape == (n0,)
    run = sm.LoadedRun(tmp_path / "run")
    assert run.model_vertices == kept0
    dropped = ~run.pruning.kept[0]
    # dropped vertices: a sign (+-1) and no deformation
    assert set(np.unique(sdf[dropped])) <= {-1.0, 1.0} and np.all(deform[dropped] == 0)


def test_bf16_autocast_trains_the_tetunet_close_to_float32(tmp_path):
    """amp="bf16": the loop runs the TetUNet under a bfloat16 autocast; weights, checkpoint
    and optimiser stay float32, and the first steps' losses follow the float32 run's."""
    out = write_dataset(tmp_path / "out", shapes=2, resolution=16)
    mcfg = ModelConfig.toy().at_resolution(16)
    runs = {}
    for amp in (None, "bf16"):
        tr.train(out, tmp_path / f"run_{amp}", cfg(steps=4, batch_size=2, amp=amp), mcfg)
        runs[amp] = train_log.read_loss_log(tmp_path / f"run_{amp}" / train_log.LOSS_CSV_NAME)["loss"]
        ck = tr.load_checkpoint(tmp_path / f"run_{amp}" / tr.CHECKPOINT_NAME)
        assert all(v.dtype == torch.float32 for v in ck["model"].values() if v.is_floating_point())
        assert ck["train_config"]["amp"] == amp
    assert np.all(np.isfinite(runs["bf16"]))
    # same seeds, same batches and noise: bf16 rounding only (step 1 has identical weights)
    assert runs["bf16"][0] == pytest.approx(runs[None][0], rel=3e-2)
    with pytest.raises(ValueError, match="amp"):
        tr.TrainConfig(amp="fp8")


def test_cosine_schedule_reaches_its_floor_at_the_planned_step_and_the_log_records_it(dataset, tmp_path):
    c = cfg(lr_schedule="cosine", lr_min_ratio=0.1)
    assert c.lr_at(0) == pytest.approx(1e-2 / 3)                       # warm-up unchanged
    assert c.lr_at(3) == pytest.approx(1e-2)                           # cosine starts at lr
    assert c.lr_at(3 + 9 // 3) == pytest.approx(1e-2 * (0.1 + 0.9 * 0.75))   # cos(pi/3) = 1/2
    assert c.lr_at(12) == pytest.approx(1e-3) and c.lr_at(50) == pytest.approx(1e-3)
    assert cfg().lr_at(11) == 1e-2                                     # constant stays constant
    with pytest.raises(ValueError, match="lr_schedule"):
        cfg(lr_schedule="linear")
    run(dataset, tmp_path / "run", lr_schedule="cosine", lr_min_ratio=0.1)
    with open(tmp_path / "run" / train_log.LOSS_CSV_NAME) as f:
        rows = list(csv.DictReader(f))
    assert [float(r["lr"]) for r in rows] == pytest.approx([c.lr_at(i) for i in range(12)])


def test_sdf_band_is_the_training_target(dataset, tmp_path):
    """TrainConfig.sdf_band reaches the batches: their sdf channel is the band of the
    dataset's signs (same signs, magnitudes 1/(w+1) .. 1), the other channels unchanged."""
    from tetrapipe.pipeline.dataset import dataset_grid, sdf_band

    plain_ds, folder = batches.load_training_set(dataset)
    band_ds, _ = batches.load_training_set(dataset, sdf_band=2)
    plain, band = batches.BatchSource(plain_ds, 3, 0).items, batches.BatchSource(band_ds, 3, 0).items
    edges = dataset_grid(folder).edges
    raw = np.stack([plain_ds.raw(i) for i in range(len(plain_ds))]).astype(np.float32)
    np.testing.assert_array_equal(band[..., 0].numpy(), sdf_band(raw[..., 0], edges, 2))
    torch.testing.assert_close(band[..., 1:], plain[..., 1:])
    assert torch.equal(torch.sign(band[..., 0]), torch.sign(plain[..., 0]))
    assert band_ds[1].shape == plain_ds[1].shape
    np.testing.assert_array_equal(band_ds[1][:, 0].numpy(), band[1, :, 0].numpy())
    with pytest.raises(ValueError, match="sdf_band"):
        cfg(sdf_band=-1)
    s = run(dataset, tmp_path / "r", steps=4, sdf_band=2)
    assert s["step"] == 4
    saved = json.loads((tmp_path / "r" / tr.CONFIG_NAME).read_text())
    assert saved["train"]["sdf_band"] == 2


def test_standardize_uses_the_splits_channel_stats_and_resume_keeps_them(dataset, tmp_path):
    """TrainConfig.standardize: the diffusion runs on (x - mean) / std of the training
    batches' channels (numpy's mean / std of the same array), saved in config.json and the
    checkpoint; a resumed run keeps them; sampling returns data units."""
    s = run(dataset, tmp_path / "r", steps=4, standardize=True)
    assert s["step"] == 4
    ds, _ = batches.load_training_set(dataset)
    x = batches.BatchSource(ds, 2, 0).items.double().reshape(-1, 7).numpy()
    mean, std = x.mean(0), np.maximum(x.std(0), batches.STD_FLOOR)
    saved = json.loads((tmp_path / "r" / tr.CONFIG_NAME).read_text())["diffusion"]
    np.testing.assert_allclose(saved["channel_means"], mean, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(saved["channel_stds"], std, rtol=1e-9)
    assert 0 < std[0] < 1 and std[1] < 0.7          # not the identity
    streamed = batches.BatchSource(ds, 2, 0, preload_max_bytes=0)      # read item by item
    assert streamed.items is None
    np.testing.assert_allclose(streamed.channel_stats(), (mean, std), rtol=1e-9, atol=1e-12)
    ck = tr.load_checkpoint(tmp_path / "r" / tr.CHECKPOINT_NAME)
    assert list(ck["diffusion_config"]["channel_stds"]) == saved["channel_stds"]
    # resume with other data stats would be wrong: the checkpoint's are kept
    s2 = run(dataset, tmp_path / "r", steps=6, standardize=True)
    assert s2["step"] == 6 and s2["resumed_from"] == 4
    again = json.loads((tmp_path / "r" / tr.CONFIG_NAME).read_text())["diffusion"]
    assert again["channel_stds"] == saved["channel_stds"]
    # the loss is the plain one on standardised data: same steps, same noise
    t = tr.Trainer(dataset, tmp_path / "x", cfg(standardize=True), TinyConfig(),
                   model_factory=tiny_factory).setup()
    plain = tr.Trainer(dataset, tmp_path / "y", cfg(), TinyConfig(),
                       model_factory=tiny_factory).setup()
    x0 = t.batches.batch(0)
    z = (x0 - torch.tensor(mean, dtype=x0.dtype)) / torch.tensor(std, dtype=x0.dtype)
    tt, eps = torch.tensor([0.3, 0.7]), torch.randn(x0.shape, generator=torch.Generator().manual_seed(1))
    t.model.eval()                                  # no dropout: one function of its input
    a = t.diffusion.losses(t.model, x0, t=tt, noise=eps)
    b = plain.diffusion.losses(t.model, z, t=tt, noise=eps)
    torch.testing.assert_close(a, b)
