"""Where a toy training step's time goes, and what makes it faster: one step profiled by
operator, then variants timed round-robin in one process (same dataset, same pruned TetUNet).

    .venv/bin/python bench/train_step.py DATASET [--rounds 12] [--batch 4] [--prune 1]

DATASET: a build output (consolidated first if needed), e.g. the generalisation bench's 400
procedural chairs at R=32. Each timed call is one optimiser step of `diffusion.train`'s
loop (batch, v-prediction loss, backward, clip, AdamW, EMA update); variants run one step
each per round, so load changes hit them alike; medians are reported, with the throughput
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
import time

import torch
from machine import cpu_name  # bench/machine.py

from diffusion import train as tr
from diffusion.config import ModelConfig
from diffusion.process import EMA, Diffusion


def make_variant(ds, resolution: int, mcfg: ModelConfig, prune, batch: int, seed: int = 0):
    pruning = tr.make_pruning(mcfg, resolution, prune, sdf=ds.channel(0, max_rows=16)) if prune else None
    torch.manual_seed(seed)
    model = tr.default_model_factory(mcfg, resolution, pruning)
    model.train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    ema = EMA(model, decay=0.999)
    batches = tr.BatchSource(ds, batch, seed, keep=None if pruning is None else pruning.index)
    return {"model": model, "opt": opt, "ema": ema, "batches": batches, "batch": batch,
            "gen": torch.Generator().manual_seed(seed), "step": 0}


def one_step(v: dict, diffusion: Diffusion, autocast: bool) -> float:
    model, opt = v["model"], v["opt"]
    x0 = v["batches"].batch(v["step"])
    t0 = time.perf_counter()
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
        loss = diffusion.loss(model, x0, generator=v["gen"])
    opt.zero_grad(set_to_none=True)
    loss.float().backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
    opt.step()
    v["ema"].update()
    v["step"] += 1
    if not torch.isfinite(loss):
        raise FloatingPointError("loss is not finite")
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset")
    ap.add_argument("--rounds", type=int, default=12)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--prune", default="1")
    ap.add_argument("--profile-rows", type=int, default=14)
    args = ap.parse_args()
    torch.set_num_threads(1)
    ds, _ = tr.load_training_set(args.dataset)
    resolution = int(ds.info["resolution"])
    prune = None if args.prune in ("none", "0", "") else args.prune
    base = ModelConfig.toy().at_resolution(resolution)
    diffusion = Diffusion(tr.diffusion_config(resolution))
    b = args.batch
    no_vit = ModelConfig.from_dict({**base.to_dict(), "vit_depth": 0})
    specs = [  # name, model config, batch, autocast, threads
        ("float32 (baseline)", base, b, False, 1),
        ("bf16 autocast", base, b, True, 1),
        (f"batch {2 * b}", base, 2 * b, False, 1),
        (f"batch {4 * b}", base, 4 * b, False, 1),
        (f"bf16 autocast, batch {4 * b}", base, 4 * b, True, 1),
        ("2 threads", base, b, False, 2),
        ("no bottleneck attention", no_vit, b, False, 1),
    ]
    variants = [make_variant(ds, resolution, m, prune, bs) for _, m, bs, _, _ in specs]
    n_kept = variants[0]["batches"].batch(0).shape[1]
    print(f"{len(ds)} shapes, R={resolution}, level-0 vertices {n_kept} (prune {prune}), "
          f"{variants[0]['model'].num_parameters():,} parameters; {cpu_name()}")
    for v, (_, _, _, ac, th) in zip(variants, specs):        # warm-up (allocator, caches)
        torch.set_num_threads(th)
        for _ in range(2):
            one_step(v, diffusion, ac)
    torch.set_num_threads(1)
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        one_step(variants[0], diffusion, False)
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=args.profile_rows))
    times = [[] for _ in specs]
    for _ in range(args.rounds):
        for i, (v, (_, _, _, ac, th)) in enumerate(zip(variants, specs)):
            torch.set_num_threads(th)
            times[i].append(one_step(v, diffusion, ac))
    torch.set_num_threads(1)
    base_rate = b / statistics.median(times[0])
    print("\n| variant | batch | median s/step | shapes/s | x baseline |\n|---|---:|---:|---:|---:|")
    for (name, _, bs, _, _), t in zip(specs, times):
        med = statistics.median(t)
        print(f"| {name} | {bs} | {med:.3f} | {bs / med:.2f} | {bs / med / base_rate:.2f} |")


if __name__ == "__main__":
    main()
