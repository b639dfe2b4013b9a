"""Does the diffusion model generalise? Train on a procedural category, judge on held-out shapes.

    .venv/bin/tetrapipe toy SRC --category chair --count 400 --seed 0
    .venv/bin/tetrapipe build SRC DATA --preset oracle --split-csv SRC/split.csv --workers 2
    .venv/bin/python bench/generalise.py DATA RUN [--minutes 60] [--eval-minutes 10]
        [--samples 64] [--test 64] [--batch 4] [--lr 1e-3] [--warmup 200] [--ema 0.999]
        [--prune 1] [--sampler-steps 32] [--seed 0] [--amp none|bf16]
        [--lr-schedule constant|cosine] [--steps N] [--threads T] [--score-after]
        [--min-snr G|none] [--sdf-band W] [--sdf-weight X] [--score-only]

DATA: a build output whose records carry train / test splits (the category's split CSV).
Training (tetrapipe.diffusion.train, ModelConfig.toy) runs on the whole train split, in chunks of
--eval-minutes of training time, resumed from RUN/train each time (each chunk's checkpoint
is kept in RUN/snapshots/m<minutes>); after each chunk --samples
meshes are sampled (fixed seeds) and scored with `tetrapipe evaluate`'s function
(tetrapipe.flows.evaluate.evaluate_folders: 2048-point clouds, 1-NNA / COV / MMD with CD and EMD)
against the first --test test members' fitted meshes, plus the samples' fragmentation
(median components and largest component's area share, bench/sample_components.py). Three
references, scored the same way:
- `train set`: the first --test train members against the same test set (what a generator
  that reproduced the training data would score);
- `untrained`: the model at step 0 (the floor);
- `nearest training shape`: for the final samples, the exact chamfer-L1
  (tetrapipe.pipeline.surface_metrics) to their nearest training member (candidates by cloud CD),
  against the training fits' own chamfer-L1 (fit vs GT): copies would sit at the fits' error.
Writes RUN/generalise.jsonl (one row per evaluation), RUN/generalise.json (all of it),
RUN/plots/*.svg (curves over training time) and RUN/samples/<minutes>/preview.png. Only
training time is budgeted; each chunk's checkpoint is sampled and scored in a second process
while the next chunk trains, or, with --score-after, all of them once training has ended
(two scoring processes then), so that training can have both cores (--threads 2).
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

import numpy as np
from convergence import svg_plot  # bench/convergence.py (the script's folder is on sys.path)
from machine import cpu_name
from sample_components import folder_stats  # bench/sample_components.py

from tetrapipe.diffusion import sample as sm
from tetrapipe.diffusion import train as tr
from tetrapipe.diffusion.config import ModelConfig
from tetrapipe.fitting.preview import preview_grid
from tetrapipe.flows.evaluate import evaluate_folders
from tetrapipe.pipeline import atomic
from tetrapipe.pipeline.dataset import consolidate, select_records
from tetrapipe.pipeline.meshio import read_mesh
from tetrapipe.pipeline.metrics import pairwise_chamfer, sample_point_cloud
from tetrapipe.pipeline.surface_metrics import surface_metrics


def link_meshes(records, folder: Path) -> list[str]:
    """Symlink the records' mesh.ply into `folder` as <synset>_<model_id>.ply (a plain mesh
    folder for evaluate_folders). Returns the keys."""
    folder.mkdir(parents=True, exist_ok=True)
    keys = []
    for s in records:
        dst = folder / f"{s.synset}_{s.model_id}.ply"
        if not dst.exists():
            dst.symlink_to((s.folder / "mesh.ply").resolve())
        keys.append(s.key)
    return keys


def scores(doc: dict) -> dict:
    return {"1-NNA-CD": doc["cd"]["1-NNA"], "1-NNA-EMD": doc["emd"]["1-NNA"],
            "COV-CD": doc["cd"]["COV"], "MMD-CD": doc["cd"]["MMD"], "COV-EMD": doc["emd"]["COV"],
            "emd_method": doc["emd"]["method"], "empty_samples": len(doc.get("skipped_samples", []))}


def diffusion_overrides(a) -> dict:
    """TrainConfig.diffusion from --min-snr and --sdf-weight."""
    d = {"min_snr": None if a.min_snr == "none" else float(a.min_snr)}
    if a.sdf_weight != 1.0:
        d["channel_weights"] = [a.sdf_weight] + [1.0] * 6
    return d


def train_config(a, steps: int, max_seconds: float | None) -> tr.TrainConfig:
    return tr.TrainConfig(steps=steps, batch_size=a.batch, lr=a.lr, warmup_steps=a.warmup,
                          diffusion=diffusion_overrides(a), sdf_band=a.sdf_band,
                          ema_decay=a.ema, prune=None if a.prune == "none" else
                          ("exact" if a.prune == "exact" else int(a.prune)),
                          seed=a.seed, checkpoint_every=500, log_every=100, split="train",
                          max_seconds=max_seconds, amp=None if a.amp == "none" else a.amp,
                          lr_schedule=a.lr_schedule, threads=a.threads)


def score_folders(samples: Path, test_dir: Path) -> dict:
    return scores(evaluate_folders(samples, test_dir, seed=0))


def sample_and_score(run: Path, out: Path, a, test_dir: Path) -> dict:
    doc = sm.sample(run, out, count=a.samples, steps=a.sampler_steps, seed=10_000,
                    preview=preview_grid, preview_tile=96)
    frag = folder_stats(out)          # what the point-cloud metrics barely see: fragments
    return {"step": doc["step"], **scores(evaluate_folders(out, test_dir, seed=0)),
            "components_median": frag["components_q"][1],
            "largest_share_median": frag["largest_share_q"][1]}


def nearest_training(sample_dir: Path, train_records, n_candidates: int = 3) -> dict:
    """Exact chamfer-L1 of each sample to its nearest training member's fitted mesh."""
    samples = [read_mesh(p) for p in sorted(sample_dir.glob("sample_*.ply"))]
    samples = [(v, f) for v, f in samples if len(f)]
    train = [read_mesh(s.folder / "mesh.ply") for s in train_records]
    s_cl = [sample_point_cloud(v, f, 1024, seed=i) for i, (v, f) in enumerate(samples)]
    t_cl = [sample_point_cloud(v, f, 1024, seed=10_000 + i) for i, (v, f) in enumerate(train)]
    d = pairwise_chamfer(s_cl, t_cl)                            # (S, T) cloud CD
    meta0 = json.loads((train_records[0].folder / "meta.json").read_text())
    h = float(meta0["grid"]["spacing"])                         # only the F-score thresholds use it
    rows = []
    for i, (v, f) in enumerate(samples):
        best = None
        for j in np.argsort(d[i])[:n_candidates]:
            tv, tf = train[j]
            cd = surface_metrics(v, f, tv, tf, h, n_samples=20_000, seed=0)["chamfer_l1"]
            if best is None or cd < best[0]:
                best = (cd, train_records[j].key)
        rows.append({"nearest": best[1], "chamfer_l1": best[0]})
    fits = [json.loads((s.folder / "meta.json").read_text())["metrics"]["chamfer_l1"]
            for s in train_records]
    cds = np.array([r["chamfer_l1"] for r in rows])
    return {"samples": rows, "median_nearest_chamfer_l1": float(np.median(cds)),
            "min_nearest_chamfer_l1": float(cds.min()),
            "median_fit_chamfer_l1": float(np.median(fits)),
            "ratio_median": float(np.median(cds) / np.median(fits))}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("dataset", type=Path)
    p.add_argument("run", type=Path)
    p.add_argument("--minutes", type=float, default=60.0)
    p.add_argument("--eval-minutes", type=float, default=10.0)
    p.add_argument("--samples", type=int, default=64)
    p.add_argument("--test", type=int, default=64)
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--warmup", type=int, default=200)
    p.add_argument("--ema", type=float, default=0.999)
    p.add_argument("--prune", default="1")
    p.add_argument("--sampler-steps", type=int, default=32)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--amp", default="none", help="none | bf16 (TrainConfig.amp)")
    p.add_argument("--lr-schedule", default="constant", help="constant | cosine "
                   "(TrainConfig.lr_schedule; cosine decays to 1%% of --lr at --steps)")
    p.add_argument("--steps", type=int, default=10_000_000,
                   help="the run's planned optimiser steps (the cosine's length; the run also "
                        "stops at --minutes)")
    p.add_argument("--threads", type=int, default=1, help="torch threads of training")
    p.add_argument("--score-only", action="store_true",
                   help="train nothing: score RUN/snapshots not yet in RUN/generalise.jsonl")
    p.add_argument("--min-snr", default="5", help="gamma of the min-SNR loss weight, or none "
                   "(plain v-MSE, the toy preset's); 5: DiffusionConfig's default")
    p.add_argument("--sdf-band", type=int, default=0,
                   help="TrainConfig.sdf_band (0: the +-1 sdf target)")
    p.add_argument("--sdf-weight", type=float, default=1.0,
                   help="loss weight of the sdf channel (the other six: 1)")
    p.add_argument("--score-after", action="store_true",
                   help="score the checkpoints after training (two processes) instead of "
                        "beside it, so training has the CPU to itself")
    a = p.parse_args(argv)
    run = a.run
    run.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    consolidate(a.dataset)
    chosen, _ = select_records(a.dataset)
    train_recs = [s for s in chosen if s.split == "train"]
    test_recs = [s for s in chosen if s.split == "test"][:a.test]
    if len(test_recs) < a.test or not train_recs:
        print(f"need train records and {a.test} test records, have {len(train_recs)} / "
              f"{len(test_recs)}", file=sys.stderr)
        return 2
    test_dir = run / "refs" / "test"
    link_meshes(test_recs, test_dir)
    link_meshes(train_recs[:a.test], run / "refs" / "train")
    log_path = run / "generalise.jsonl"
    rows = [json.loads(x) for x in log_path.read_text().splitlines()] if log_path.exists() else []
    # the toy architecture scaled to the records' grid (R=16 data: levels [16, 12, 8])
    res = int(json.loads((train_recs[0].folder / "meta.json").read_text())["grid"]["resolution"])
    mcfg = ModelConfig.toy().at_resolution(res)
    print(f"{len(train_recs)} training shapes, {len(test_recs)} test shapes; {cpu_name()}", flush=True)

    def log(row: dict) -> None:
        rows.append(row)
        with open(log_path, "a") as f:
            f.write(json.dumps(row) + "\n")
        print(json.dumps(row), flush=True)

    trained = max([r.get("minutes", 0.0) for r in rows if r["what"] == "model"] + [0.0])
    # the references and each chunk's checkpoint are sampled and scored in a second process
    # while training goes on (the two cores: one trains, one evaluates)
    pending = []
    deferred = []                     # --score-after: (meta, fn, args) submitted after training
    last_dir = None

    def submit(pool, meta: dict, fn, *args) -> None:
        if a.score_after:
            deferred.append((meta, fn, args))
        else:
            pending.append((meta, pool.submit(fn, *args)))

    with ProcessPoolExecutor(2 if a.score_after else 1, mp_context=get_context("spawn")) as pool:
        if not any(r["what"] == "train set" for r in rows):
            submit(pool, {"what": "train set"}, score_folders, run / "refs" / "train", test_dir)
        if not any(r["what"] == "untrained" for r in rows):
            tr.train(a.dataset, run / "untrained", train_config(a, 0, None), mcfg)
            submit(pool, {"what": "untrained", "minutes": 0.0}, sample_and_score,
                   run / "untrained", run / "samples" / "untrained", a, test_dir)
        if a.score_only:                      # the snapshots a killed run left, unscored
            done = {r.get("minutes") for r in rows if r["what"] == "model"}
            for snap in sorted((run / "snapshots").glob("m*")):
                minutes = float(snap.name[1:])
                if minutes not in done:
                    last_dir = run / "samples" / snap.name
                    submit(pool, {"what": "model", "minutes": minutes, "steps_per_s": None},
                           sample_and_score, snap, last_dir, a, test_dir)
            trained = a.minutes
        while trained < a.minutes - 1e-6:
            chunk = min(a.eval_minutes, a.minutes - trained) * 60.0
            s = tr.train(a.dataset, run / "train", train_config(a, a.steps, chunk), mcfg)
            trained = s["train_seconds"] / 60.0
            snap = run / "snapshots" / f"m{trained:05.1f}"
            snap.mkdir(parents=True, exist_ok=True)
            for name in ("checkpoint.pt", "config.json", "grid.npz"):
                if (run / "train" / name).is_file():
                    shutil.copy2(run / "train" / name, snap / name)
            last_dir = run / "samples" / snap.name
            meta = {"what": "model", "minutes": round(trained, 2),
                    "steps_per_s": s.get("steps_per_second")}
            submit(pool, meta, sample_and_score, snap, last_dir, a, test_dir)
            if s["step"] >= a.steps:          # the planned steps ended before --minutes
                break
            while pending and pending[0][1].done():
                m, f = pending.pop(0)
                log({**m, **f.result()})
        pending += [(m, pool.submit(fn, *args)) for m, fn, args in deferred]
        for m, f in pending:
            log({**m, **f.result()})
    last = [r for r in rows if r["what"] == "model"][-1]
    near = nearest_training(last_dir, train_recs)
    doc = {"machine": cpu_name(), "args": {k: str(v) for k, v in vars(a).items()},
           "train_shapes": len(train_recs), "test_shapes": len(test_recs), "rows": rows,
           "final": last, "nearest_training": near,
           "wall_seconds": time.perf_counter() - t_start}
    atomic.write_json(run / "generalise.json", doc)
    plots = run / "plots"
    plots.mkdir(exist_ok=True)
    model = [(r["minutes"], r) for r in rows if r["what"] in ("model", "untrained")]
    ref = {r["what"]: r for r in rows if r["what"] in ("train set", "untrained")}
    for key in ("1-NNA-CD", "1-NNA-EMD", "COV-CD", "MMD-CD"):
        xs = [m for m, _ in model]
        series = {"model": [(m, r[key]) for m, r in model],
                  "train set": [(x, ref["train set"][key]) for x in (min(xs), max(xs))]}
        svg = svg_plot(series, "training minutes", key, f"{key} vs training time (test set)",
                       log_y=key == "MMD-CD")
        (plots / f"{key.lower()}.svg").write_text(svg)
    print(f"final: {json.dumps(last)}")
    print(f"nearest training shape: median chamfer_l1 {near['median_nearest_chamfer_l1']:.4f} "
          f"(fits' own median {near['median_fit_chamfer_l1']:.4f}, ratio {near['ratio_median']:.2f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
