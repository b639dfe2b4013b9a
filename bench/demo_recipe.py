"""What a few minutes of training give: one training recipe on a small category, then its
samples (preview, pieces) and how much of the noise each channel's x_hat still carries.

    .venv/bin/python bench/demo_recipe.py DATASET RUN [--minutes 5] [--threads 1]
        [--prediction x|v] [--no-standardize] [--channels 16,32,64] [--lr 2e-3]
        [--steps 1300] [--ema 0.995] [--batch 4] [--amp bf16] [--noise-d 16] [--samples 16]

DATASET: a build output, e.g. `tetrapipe toy SRC --category car --count 64 --plain` built
with `tetrapipe build SRC DATASET --preset oracle --resolution 32 --split-csv
SRC/split.csv` (the demo's category). The recipe starts from `TrainConfig.demo` (x-prediction
on standardised channels, batch 4, 1-ring pruning, sdf band 3 weighted 3x, the schedule
shifted by noise_d 16, cosine over `--steps`) and the flags change one thing at a time; the
network is the TetUNet with `--channels` (the demo's [16, 32, 64]; the toy model's
[32, 64, 64]). Training stops at
`--minutes` or `--steps`. Then `--samples` samples (64 sampler steps, seeds 0..) into
RUN/samples with preview.png, their connected components and largest-component area share
(bench/sample_components.py), and the noise diagnostic: for 8 training members noised at
t = 0.2 / 0.4 / 0.6 / 0.8, per channel group (sdf, deformation, colour) the RMS error of
the EMA network's x_hat in data units, the RMS error of predicting the split's mean, and
the correlation of the error with the noise drawn (near 1: x_hat still holds the noise; a
denoiser that learnt the channel has a small error uncorrelated with the noise). One JSON
line on stdout.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from sample_components import folder_stats  # bench/sample_components.py

from tetrapipe.diffusion.batches import load_training_set
from tetrapipe.diffusion.config import ModelConfig, TrainConfig
from tetrapipe.diffusion.process import alpha_sigma, logsnr_schedule
from tetrapipe.diffusion.sample import LoadedRun, sample
from tetrapipe.diffusion.train import train
from tetrapipe.fitting.preview import preview_grid

GROUPS = {"sdf": [0], "deform": [1, 2, 3], "colour": [4, 5, 6]}


def noise_diagnostic(run_dir: Path, dataset: Path, sdf_band: int, members: int = 8,
                     times=(0.2, 0.4, 0.6, 0.8)) -> list[dict]:
    """Per t: {group: {rmse, mean_rmse, noise_corr}} of the run's EMA x_hat (see the module)."""
    run = LoadedRun(run_dir)
    ds, _ = load_training_set(dataset, sdf_band=sdf_band)
    x = torch.stack([torch.as_tensor(np.asarray(ds[i])) for i in range(min(members, len(ds)))])
    if run.pruning is not None:
        x = x[:, torch.as_tensor(run.pruning.index)]
    mean = x.mean(dim=(0, 1), keepdim=True)
    gen = torch.Generator().manual_seed(0)
    diff, rows = run.diffusion, []
    for t in times:
        logsnr = logsnr_schedule(torch.full((len(x),), t), diff.config)
        a, s = (v.float()[:, None, None] for v in alpha_sigma(logsnr.double()))
        eps = torch.randn(x.shape, generator=gen)
        z = a * diff.standardize(x) + s * eps
        with torch.no_grad():
            xh = diff.unstandardize(diff.predict_x(run.model, z, logsnr))
        row = {"t": t, "sigma": float(s[0])}
        for name, ch in GROUPS.items():
            err = (xh[..., ch] - x[..., ch]).flatten()
            e = eps[..., ch].flatten()
            row[name] = {"rmse": float(err.square().mean().sqrt()),
                         "mean_rmse": float((mean[..., ch] - x[..., ch]).square().mean().sqrt()),
                         "noise_corr": float(torch.dot(err, e) / (err.norm() * e.norm()))}
        rows.append(row)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("run", type=Path)
    ap.add_argument("--minutes", type=float, default=5.0)
    ap.add_argument("--steps", type=int, default=1300)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--prediction", default="x", choices=["x", "v"])
    ap.add_argument("--no-standardize", action="store_true")
    ap.add_argument("--channels", default="16,32,64")
    ap.add_argument("--lr", type=float, default=2e-3)
    ap.add_argument("--ema", type=float, default=0.995)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--amp", default=None)
    ap.add_argument("--noise-d", type=float, default=None,
                    help="DiffusionConfig.noise_d (the shift is noise_d / R; default: the preset's 16; 32 is none at R=32)")
    ap.add_argument("--samples", type=int, default=16)
    ap.add_argument("--sampler-steps", type=int, default=64)
    args = ap.parse_args()
    base = TrainConfig.demo()
    tc = TrainConfig.demo(steps=args.steps, batch_size=args.batch, lr=args.lr,
                          ema_decay=args.ema, amp=args.amp, threads=args.threads,
                          standardize=not args.no_standardize, max_seconds=60 * args.minutes,
                          checkpoint_every=10 ** 9,
                          diffusion={**base.diffusion, "prediction": args.prediction,
                                     **({"noise_d": args.noise_d} if args.noise_d else {})})
    mc = ModelConfig(channels=[int(c) for c in args.channels.split(",")])
    t0 = time.perf_counter()
    s = train(args.dataset, args.run, tc, mc)
    t_train = time.perf_counter() - t0
    doc = sample(args.run, args.run / "samples", count=args.samples, steps=args.sampler_steps,
                 preview=preview_grid)
    print(json.dumps({
        "dataset": str(args.dataset), "run": str(args.run), "args": vars(args) | {
            "dataset": str(args.dataset), "run": str(args.run)},
        "step": s["step"], "parameters": s["parameters"], "train_seconds": t_train,
        "steps_per_second": s.get("steps_per_second"), "final_loss": s.get("final_loss"),
        "seconds_per_sample": doc["seconds_per_sample"], "preview": doc["preview"],
        "pieces": folder_stats(args.run / "samples"),
        "noise": noise_diagnostic(args.run, args.dataset, tc.sdf_band)}))


if __name__ == "__main__":
    main()
