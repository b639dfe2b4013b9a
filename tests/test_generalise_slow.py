"""Issue 14's slow test: a brief training run on a procedural category beats its untrained
control on 1-NNA (chamfer), judged the way `tetrapipe evaluate` judges: 1024-point clouds of
the sampled meshes against the category's fitted meshes.

The whole loop runs for real: `make_category` -> the build-dataset flow (oracle preset,
R=16) -> `tetrapipe.diffusion.train.train` (the toy model at R=16, pruned to one ring) ->
`tetrapipe.diffusion.sample.sample` -> pipeline.metrics. The untrained control is the same
model at step 0 (same seeds), sampled the same way. Brief training cannot reach the
held-out members yet (bench/generalise.py measures that over an hour), so the reference set
is the training split: the model must have learnt the shapes it saw, which an untrained
(or broken) model, training loop or sampler cannot fake.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tetrapipe.diffusion import sample as sm
from tetrapipe.diffusion import train as tr
from tetrapipe.diffusion.config import ModelConfig
from tetrapipe.flows.build import build_dataset
from tetrapipe.pipeline.dataset import consolidate, select_records
from tetrapipe.pipeline.meshio import read_mesh
from tetrapipe.pipeline.metrics import mmd_cov, nna_accuracy, pairwise_chamfer, sample_point_cloud
from tetrapipe.toydata.toy import make_category

pytestmark = pytest.mark.slow


def _clouds(folder: Path, n: int, seed: int) -> list[np.ndarray]:
    out = []
    for i, p in enumerate(sorted(folder.glob("*.ply"))):
        v, f = read_mesh(p)
        if len(f):
            out.append(sample_point_cloud(v, f, n, seed=seed + i))
    return out


def _scores(samples: list[np.ndarray], refs: list[np.ndarray]) -> dict:
    d_sr = pairwise_chamfer(samples, refs)
    mmd, cov = mmd_cov(d_sr)
    nna = nna_accuracy(pairwise_chamfer(samples), d_sr, pairwise_chamfer(refs))
    return {"1-NNA": nna["1-NNA"], "MMD": mmd, "COV": cov}


def test_brief_training_beats_the_untrained_model_on_1nna(tmp_path, prefect_harness):
    src, data = tmp_path / "src", tmp_path / "data"
    make_category(src, "chair", 12, seed=0)
    s = build_dataset(source=str(src), out=str(data), preset="oracle", resolution=16,
                      split_csv=str(src / "split.csv"), workers=2, runner="process")
    assert s["done"] == 12, s
    consolidate(data)
    chosen, _ = select_records(data)
    train_recs = [r for r in chosen if r.split == "train"]
    assert len(train_recs) >= 6, [r.split for r in chosen]
    refs = tmp_path / "refs"
    refs.mkdir()
    for r in train_recs:
        (refs / f"{r.model_id}.ply").symlink_to((r.folder / "mesh.ply").resolve())

    mcfg = ModelConfig.toy().at_resolution(16)
    scores = {}
    for name, steps, seconds in (("untrained", 0, None), ("trained", 1_000_000, 150.0)):
        cfg = tr.TrainConfig.toy(steps=steps, batch_size=4, max_seconds=seconds, split="train",
                                 seed=0, checkpoint_every=100_000)
        summary = tr.train(data, tmp_path / name, cfg, mcfg)
        if name == "trained":
            assert summary["step"] >= 300, summary    # brief, but not nothing
        out = tmp_path / f"samples_{name}"
        sm.sample(tmp_path / name, out, count=8, steps=32, seed=1000, preview=False)
        clouds = _clouds(out, 1024, seed=0)
        assert clouds, f"{name}: no sample has faces"
        scores[name] = _scores(clouds, _clouds(refs, 1024, seed=100_003))
    print(scores)
    assert scores["trained"]["1-NNA"] < scores["untrained"]["1-NNA"], scores
    assert scores["trained"]["1-NNA"] <= 0.9, scores
    assert scores["trained"]["MMD"] < 0.5 * scores["untrained"]["MMD"], scores
