"""Where a toy training step's time goes, and what makes it faster: one step profiled by
operator, then variants timed round-robin in one process (same dataset, same pruned TetUNet).

    .venv/bin/python bench/train_step.py DATASET [--rounds 12] [--batch 4] [--prune 1]

DATASET: a build output (consolidated first if needed), e.g. the generalisation bench's 400
procedural chairs at R=32. Each variant is a `tetrapipe.diffusion.train.Trainer` (set up in a scratch
run folder) and each timed call is its `train_step`, one optimiser step of the training loop
(batch, v-prediction loss, backward, clip, AdamW, EMA update); variants run one step each per
round, so load changes hit them alike; medians are reported, with the throughput
(shapes per second) against the baseline (float32, the bench's batch, one thread):
- `bf16 autocast`: torch.autocast("cpu", bfloat16) around the loss (TetraConv, Linear and
  attention in bfloat16, its gradients accumulated in float32);
- `batch 2B`, `batch 4B`: larger batches (per-shape throughput);
- `2 threads`: torch's intra-op threads at 2 (both cores of this machine);
- `no bottleneck attention`: ModelConfig.vit_depth 0.
The operator table is torch.profiler's self CPU time of one baseline step (after warm-up).
"""
from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import torch
from machine import cpu_name  # bench/machine.py
from torch.profiler import ProfilerActivity, profile

from tetrapipe.diffusion.batches import load_training_set
from tetrapipe.diffusion.config import ModelConfig, TrainConfig
from tetrapipe.diffusion.train import Trainer


def make_variant(dataset: str, run_dir: Path, mcfg: ModelConfig, prune, batch: int,
                 amp: str | None, seed: int = 0) -> Trainer:
    """A set-up Trainer (its run folder a scratch one): AdamW at a constant 1e-3 with torch's
    default weight decay, EMA 0.999, the default diffusion for the data's resolution;
    threads are left to the caller."""
    cfg = TrainConfig(batch_size=batch, lr=1e-3, warmup_steps=0, weight_decay=0.01,
                      ema_decay=0.999, grad_clip=1.0, seed=seed, prune=prune, amp=amp,
                      threads=None)
    return Trainer(dataset, run_dir, cfg, mcfg).setup()


def one_step(t: Trainer) -> float:
    """Seconds of one `Trainer.train_step`."""
    t0 = time.perf_counter()
    t.train_step()
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset")
    ap.add_argument("--rounds", type=int, default=12)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--prune", default="1", help="none | exact | rings")
    ap.add_argument("--profile-rows", type=int, default=14)
    args = ap.parse_args()
    torch.set_num_threads(1)
    ds, _ = load_training_set(args.dataset)        # consolidates once, if needed
    resolution = int(ds.info["resolution"])
    prune = (None if args.prune in ("none", "0", "") else
             "exact" if args.prune == "exact" else int(args.prune))
    base = ModelConfig.toy().at_resolution(resolution)
    b = args.batch
    no_vit = ModelConfig.from_dict({**base.to_dict(), "vit_depth": 0})
    specs = [  # name, model config, batch, amp, threads
        ("float32 (baseline)", base, b, None, 1),
        ("bf16 autocast", base, b, "bf16", 1),
        (f"batch {2 * b}", base, 2 * b, None, 1),
        (f"batch {4 * b}", base, 4 * b, None, 1),
        (f"bf16 autocast, batch {4 * b}", base, 4 * b, "bf16", 1),
        ("2 threads", base, b, None, 2),
        ("no bottleneck attention", no_vit, b, None, 1),
    ]
    with tempfile.TemporaryDirectory(prefix="train_step_") as tmp:
        variants = [make_variant(args.dataset, Path(tmp) / f"v{i}", m, prune, bs, amp)
                    for i, (_, m, bs, amp, _) in enumerate(specs)]
        t0 = variants[0]
        n_kept = t0.batches.batch(0).shape[1]
        print(f"{len(t0.dataset)} shapes, R={resolution}, level-0 vertices {n_kept} (prune "
              f"{prune}), {t0.model.num_parameters():,} parameters; {cpu_name()}")
        for t, (*_, th) in zip(variants, specs):         # warm-up (allocator, caches)
            torch.set_num_threads(th)
            for _ in range(2):
                one_step(t)
        torch.set_num_threads(1)
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            one_step(variants[0])
        print(prof.key_averages().table(sort_by="self_cpu_time_total",
                                        row_limit=args.profile_rows))
        times = [[] for _ in specs]
        for _ in range(args.rounds):
            for i, (t, (*_, th)) in enumerate(zip(variants, specs)):
                torch.set_num_threads(th)
                times[i].append(one_step(t))
    torch.set_num_threads(1)
    base_rate = b / statistics.median(times[0])
    print("\n| variant | batch | median s/step | shapes/s | x baseline |\n|---|---:|---:|---:|---:|")
    for (name, _, bs, _, _), t in zip(specs, times):
        med = statistics.median(t)
        print(f"| {name} | {bs} | {med:.3f} | {bs / med:.2f} | {bs / med / base_rate:.2f} |")


if __name__ == "__main__":
    main()
