"""Memorisation check (issue 5's done-criterion): train the toy model on fitted shapes, sample,
and compare each sample with its nearest training shape.

The chain under test is data -> model -> sampler -> marching tets: a model trained on one
(then four) fitted toy shapes must sample meshes whose chamfer-L1 to the nearest training
shape's ground truth is at most twice the fit's own chamfer-L1 (fitted mesh vs GT, the
record's metrics.chamfer_l1). Both numbers come from `tetrapipe.pipeline.surface_metrics` with the
record's own point count and seed (metric_samples, seed of the fit config), so the ratio
compares like with like.

    .venv/bin/python bench/memorise.py DATASET RUN [--shapes 1] [--minutes 10] [--samples 4]
        [--sampler-steps 32] [--seed 0] [--steps N] [--batch B] [--lr LR] [--warmup W]
        [--ema D] [--min-snr G|none] [--prune none|exact|R]

Training settings default to the toy preset's (TrainConfig.toy), model ModelConfig.toy.

DATASET: a build output (e.g. `tetrapipe build SRC OUT --preset toy` on `tetrapipe toy SRC`).
With --shapes K smaller than its record count, the first K done records (sorted by key) are
copied into RUN/dataset and consolidated there (the fits are reused, not refitted). RUN gets
the training run (RUN/train: checkpoint, loss.csv, loss.png; a rerun on the same RUN
resumes it) and the samples (RUN/samples).
Prints one row per sample (nearest shape, CD-L1 to its GT, the fit's CD-L1, the ratio, and
CD-L1 to the fitted mesh) and the training time / steps; writes RUN/memorise.json. Exit
status 0 when every sample meets the bound, 1 otherwise.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import torch
from machine import cpu_name  # bench/machine.py (the script's folder is on sys.path)

from tetrapipe.diffusion.config import ModelConfig, TrainConfig
from tetrapipe.diffusion.memorise import chamfer_to_training, training_shapes
from tetrapipe.diffusion.sample import sample
from tetrapipe.diffusion.train import train
from tetrapipe.fitting.preview import preview_grid
from tetrapipe.pipeline import atomic
from tetrapipe.pipeline import manifest as mf
from tetrapipe.pipeline.dataset import consolidate, select_records
from tetrapipe.pipeline.meshio import read_mesh

BOUND = 2.0


def subset_dataset(src: str | Path, dst: str | Path, count: int) -> list[str]:
    """Copy the first `count` done records of build output `src` (sorted by key) with their
    manifest lines and build.json into `dst`, and consolidate it. Returns the keys."""
    src, dst = Path(src), Path(dst)
    chosen, _ = select_records(src)
    if len(chosen) < count:
        raise ValueError(f"{src}: {len(chosen)} done records, {count} asked for")
    chosen = chosen[:count]
    entries = mf.Manifest(src).read()
    if (dst / mf.MANIFEST_NAME).exists():
        shutil.rmtree(dst)
    for s in chosen:
        shutil.copytree(s.folder, mf.record_folder(dst, s.synset, s.model_id),
                        ignore=shutil.ignore_patterns(".work"))
    mf.Manifest(dst).rewrite([entries[s.key] for s in chosen])
    info = mf.read_build_info(src)
    if info is not None:
        mf.write_build_info(dst, info)
    consolidate(dst)
    return [s.key for s in chosen]


def metric_settings(dataset: str | Path) -> tuple[int, int]:
    """(metric_samples, seed) of the fits in `dataset` (the record's own chamfer settings)."""
    chosen, _ = select_records(dataset)
    cfg = json.loads((chosen[0].folder / "meta.json").read_text())["config"]
    return int(cfg["metric_samples"]), int(cfg["seed"])


def memorise(dataset: str | Path, run: str | Path, train_config, model_config=None, *,
             samples: int = 4, sampler_steps: int = 32, sample_seed: int = 0,
             log=print) -> dict:
    """Train on `dataset`, sample `samples` meshes, compare them with the training shapes.
    Returns {"train": summary, "samples": samples.json, "rows": chamfer_to_training rows,
    "n_samples", "passed"}."""
    run = Path(run)
    summary = train(dataset, run / "train", train_config, model_config, log=log)
    doc = sample(run / "train", run / "samples", count=samples, steps=sampler_steps,
                 seed=sample_seed, preview=preview_grid)
    shapes = training_shapes(dataset)
    n_samples, seed = metric_settings(dataset)
    meshes = [read_mesh(e["ply"]) for e in doc["samples"]]
    rows = chamfer_to_training(meshes, shapes, n_samples=n_samples, seed=seed)
    for r in rows:
        r.pop("all")
    passed = all(r["ratio_gt"] <= BOUND for r in rows)
    return {"train": summary, "samples": doc, "rows": rows, "n_samples": n_samples,
            "passed": passed}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dataset", type=Path, help="build output with fitted records")
    ap.add_argument("run", type=Path, help="output folder (train/, samples/, memorise.json)")
    ap.add_argument("--shapes", type=int, default=None, help="use the first K records (default all)")
    ap.add_argument("--minutes", type=float, default=10.0, help="training time limit")
    ap.add_argument("--steps", type=int, default=None, help="training steps (default: the toy preset's)")
    ap.add_argument("--samples", type=int, default=4)
    ap.add_argument("--sampler-steps", type=int, default=32)
    ap.add_argument("--seed", type=int, default=0, help="training seed (samples use seeds 0..K-1)")
    ap.add_argument("--lr", type=float, default=None)
    ap.add_argument("--ema", type=float, default=None, help="EMA decay")
    ap.add_argument("--batch", type=int, default=None)
    ap.add_argument("--warmup", type=int, default=None)
    ap.add_argument("--min-snr", default=None,
                    help="min-SNR gamma of the loss weighting, 'none' for plain v-MSE "
                         "(default: the toy preset's)")
    ap.add_argument("--prune", default=None, help="none | exact | rings (int) (default: the toy preset's)")
    args = ap.parse_args(argv)

    args.run.mkdir(parents=True, exist_ok=True)
    dataset = args.dataset
    if args.shapes is not None and args.shapes < len(select_records(dataset)[0]):
        dataset = args.run / "dataset"
        keys = subset_dataset(args.dataset, dataset, args.shapes)
        print(f"dataset: {len(keys)} of the records of {args.dataset} -> {dataset}: {', '.join(keys)}")
    kw = {k: v for k, v in (("steps", args.steps), ("lr", args.lr), ("ema_decay", args.ema),
                            ("batch_size", args.batch), ("warmup_steps", args.warmup))
          if v is not None}
    if args.prune is not None:
        kw["prune"] = (None if args.prune == "none" else
                       "exact" if args.prune == "exact" else int(args.prune))
    if args.min_snr is not None:
        kw["diffusion"] = {**TrainConfig.toy().diffusion,
                           "min_snr": None if args.min_snr == "none" else float(args.min_snr)}
    cfg = TrainConfig.toy(max_seconds=60.0 * args.minutes, seed=args.seed, **kw)
    print(f"machine: {cpu_name()}, torch {torch.__version__}, "
          f"1 thread; train config: steps {cfg.steps}, batch {cfg.batch_size}, lr {cfg.lr}, "
          f"warm-up {cfg.warmup_steps}, EMA {cfg.ema_decay}, prune {cfg.prune}, "
          f"diffusion overrides {cfg.diffusion}, "
          f"limit {args.minutes} min")
    t0 = time.perf_counter()
    res = memorise(dataset, args.run, cfg, ModelConfig.toy(), samples=args.samples,
                   sampler_steps=args.sampler_steps, sample_seed=0,
                   log=lambda m: print(m, file=sys.stderr, flush=True))
    s = res["train"]
    print(f"trained {s['step']} steps in {s['train_seconds']:.1f} s "
          f"({s['step'] / max(s['train_seconds'], 1e-9):.2f} steps/s), final loss "
          + ("-" if s["final_loss"] is None else f"{s['final_loss']:.5f}")
          + f", {s['parameters']:,} parameters, {s['shapes']} shapes"
          + (", stopped at the time limit" if s["stopped_early"] else ""))
    print(f"sampled {len(res['rows'])} meshes, {args.sampler_steps} steps, "
          f"{res['samples']['seconds_per_sample']:.2f} s per sample; chamfer-L1 on "
          f"{res['n_samples']} points per surface (the fits' own setting)")
    print(f"{'sample':10s} {'nearest':40s} {'faces':>6s} {'CD-L1 gt':>9s} {'fit CD-L1':>9s} "
          f"{'ratio':>6s} {'CD-L1 fit':>9s}")
    for e, r in zip(res["samples"]["samples"], res["rows"]):
        print(f"{e['name']:10s} {r['nearest']:40s} {e['faces']:6d} {r['chamfer_l1_gt']:9.5f} "
              f"{r['fit_chamfer_l1']:9.5f} {r['ratio_gt']:6.3f} {r['chamfer_l1_fit']:9.5f}")
    worst = max(r["ratio_gt"] for r in res["rows"])
    print(f"{'PASS' if res['passed'] else 'FAIL'}: worst ratio {worst:.3f} (bound {BOUND}); "
          f"total {time.perf_counter() - t0:.0f} s")
    atomic.write_json(args.run / "memorise.json", {
        "dataset": str(dataset), "train_config": cfg.to_dict(), "train": s,
        "rows": res["rows"], "samples": res["samples"], "n_samples": res["n_samples"],
        "passed": res["passed"], "worst_ratio": worst})
    return 0 if res["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
