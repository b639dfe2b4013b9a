"""Memorisation, short form of issue 5's done-criterion (bench/memorise.py is the full one).

One toy shape (the chair) is fitted with the smoke preset (R=16) and written as a one-record
dataset; the toy TetUNet (scaled to R=16) is trained on it briefly, and its samples must be
within twice the fit's own chamfer-L1 of the shape's ground truth (same chamfer: the
record's point count and seed). A sample of the untrained network (same seeds) must miss
that bound, so the test can fail. The whole chain runs: fit record -> consolidate ->
train -> ancestral sampler -> marching tets -> chamfer.
"""
from __future__ import annotations

import json

import pytest

from tetrapipe.diffusion import sample as sm
from tetrapipe.diffusion import train as tr
from tetrapipe.diffusion.config import ModelConfig
from tetrapipe.diffusion.memorise import chamfer_to_training, training_shapes
from tetrapipe.fitting.config import FitConfig
from tetrapipe.fitting.fit import fit_shape
from tetrapipe.fitting.record import write_fit_record
from tetrapipe.pipeline import manifest as mf
from tetrapipe.pipeline.dataset import consolidate
from tetrapipe.pipeline.grid import make_grid
from tetrapipe.pipeline.ingest import load_shape
from tetrapipe.pipeline.meshio import read_mesh
from tetrapipe.toydata.toy import SYNSETS

pytestmark = pytest.mark.slow

BOUND = 2.0
#: toy-preset steps (batch 1) for the smoke chair
STEPS = 1000


@pytest.fixture(scope="module")
def one_shape(tmp_path_factory, procedural_meshes):
    """A build-output folder with one done record: the chair fitted with the smoke preset."""
    root = tmp_path_factory.mktemp("mem")
    shape = load_shape(procedural_meshes["chair"])
    cfg = FitConfig.smoke()
    grid = make_grid(cfg.resolution)
    res = fit_shape(shape, grid, cfg)
    out = root / "out"
    synset, model_id = SYNSETS["chair"], "toy_chair_0"
    meta = write_fit_record(mf.record_folder(out, synset, model_id), shape, grid, cfg, res)
    mf.Manifest(out).append({"synset": synset, "model_id": model_id, "status": "done",
                             "record_key": meta["key"], "split": None})
    # the smoke fit is coarse: below the default quality gate, so keep it explicitly
    consolidate(out, include_low_quality=True)
    return out, meta


def _ratios(run, dataset, meta, tmp):
    doc = sm.sample(run, tmp, count=2, steps=32, seed=0, preview=False)
    meshes = [read_mesh(e["ply"]) for e in doc["samples"]]
    rows = chamfer_to_training(meshes, training_shapes(dataset),
                               n_samples=int(meta["config"]["metric_samples"]),
                               seed=int(meta["config"]["seed"]))
    return rows


def _config(steps):
    """The toy preset (batch 1, lr 1e-3, plain v-MSE), `steps` steps, seeded, on the whole
    grid: with the preset's 1-ring pruning the kept band alone puts even an untrained
    network's surface within 2x of this coarse R=16 fit (ratio 1.76, 1.84), so the control
    could not fail. (At R=32 on the toy fits the pruned untrained ratios are 11.5-19.3, see
    BENCHMARKS.md.)"""
    return tr.TrainConfig.toy(steps=steps, seed=0, checkpoint_every=max(steps, 1), prune=None)


def test_toy_model_memorises_one_fitted_shape(one_shape, tmp_path):
    out, meta = one_shape
    mcfg = ModelConfig.toy().at_resolution(16)
    s = tr.train(out, tmp_path / "run", _config(STEPS), mcfg)
    assert s["step"] == STEPS and s["shapes"] == 1
    rows = _ratios(tmp_path / "run", out, meta, tmp_path / "samples")
    fit_cd = float(meta["metrics"]["chamfer_l1"])
    print("trained:", [round(r["ratio_gt"], 4) for r in rows], "fit CD-L1", fit_cd)
    for r in rows:
        assert r["nearest"] == f"{SYNSETS['chair']}/toy_chair_0"
        assert r["fit_chamfer_l1"] == pytest.approx(fit_cd)
        assert r["ratio_gt"] <= BOUND, json.dumps({k: v for k, v in r.items() if k != "all"})

    # the control: the same seeds through the untrained network miss the bound
    s0 = tr.train(out, tmp_path / "untrained", _config(0), mcfg)
    assert s0["step"] == 0
    rows0 = _ratios(tmp_path / "untrained", out, meta, tmp_path / "samples0")
    print("untrained:", [round(r["ratio_gt"], 4) for r in rows0])
    for r in rows0:
        assert r["ratio_gt"] > BOUND
