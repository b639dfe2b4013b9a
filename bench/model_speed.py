"""Toy-preset diffusion model on CPU: training steps per second, seconds per sample, peak
memory, and the grid pruning's kept fraction and speed-up, variants timed in one run.

Variants (the toy ModelConfig at the dataset's resolution, the toy TrainConfig's batch):
- full:     TetUNet on the whole grid
- exact:    receptive-field pruning (lossless for the network; on the toy R=32 grid it keeps
            nearly everything, see diffusion/prune.py)
- rings-R:  the core dilated by R rings of level-0 edges (the paper's practice; lossless
            for the data, not for the network)

Training: each variant is a `tetrapipe.diffusion.train.Trainer` (set up in a scratch run folder) and
each timed call is its `train_step`, one optimiser step of the training loop (batch from the
dataset, v-prediction loss, backward, clip, AdamW, EMA update). Variants are
timed round-robin, one step of each per round, so the shared machine's load hits them
alike; the median is reported with the speed-up against `full`. Sampling: one 32-step
ancestral sample (EMA weights not needed for speed) per variant and round, plus the mesh
extraction. Peak memory: each variant also runs alone in a fresh child process (the warm-up
steps and one sample) and reports its peak RSS (VmHWM of /proc/self/status; torch's CPU
allocations are not seen by tracemalloc, and ru_maxrss would carry the parent's peak over
the child's exec) next to its RSS after the imports and after training (/proc/self/statm).

    .venv/bin/python bench/model_speed.py DATASET [--rounds 15] [--sample-rounds 3]
        [--batch 4] [--rings 1 2] [--threads 1]

DATASET: a build output (consolidated first if needed), e.g. the toy tree built with
`tetrapipe build SRC OUT --preset toy`.
"""
from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch
from machine import cpu_name  # bench/machine.py (the script's folder is on sys.path)

from tetrapipe.diffusion.batches import dataset_folder, load_training_set
from tetrapipe.diffusion.config import ModelConfig, TrainConfig
from tetrapipe.diffusion.extract import extract_mesh
from tetrapipe.diffusion.train import Trainer
from tetrapipe.pipeline.dataset import denormalize
from tetrapipe.pipeline.grid import make_grid


def peak_rss_mb() -> float:
    """Peak RSS of this process: VmHWM (per address space, so a child started by fork + exec
    does not inherit its parent's peak, which ru_maxrss keeps across execve on Linux)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0           # kB
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux


def rss_mb() -> float:
    """Current resident set size (Linux /proc/self/statm)."""
    pages = int(Path("/proc/self/statm").read_text().split()[1])
    return pages * resource.getpagesize() / 2 ** 20


class Variant:
    """One model variant: a set-up `tetrapipe.diffusion.train.Trainer` (the toy TrainConfig with this
    batch and pruning, seed 0, the caller's threads) in a scratch run folder."""

    def __init__(self, name: str, dataset: str, batch: int, prune, run_dir: Path):
        self.name = name
        self.resolution = int(load_training_set(dataset)[0].info["resolution"])
        cfg = TrainConfig.toy(batch_size=batch, prune=prune, seed=0, threads=None)
        self.trainer = Trainer(dataset, run_dir, cfg,
                               ModelConfig.toy().at_resolution(self.resolution)).setup()
        t = self.trainer
        self.setup_seconds = t.timings["pruning"] + t.timings["model"]
        self.model, self.pruning, self.diffusion = t.model, t.pruning, t.diffusion
        self.batches = t.batches
        self.num_vertices = int(t.data_facts["num_vertices"])
        self.model_vertices = self.num_vertices if self.pruning is None else len(self.pruning.index)
        self.deform_bound = float(t.data_facts["deform_bound"])

    def step(self) -> float:
        """Seconds of one `Trainer.train_step`."""
        t0 = time.perf_counter()
        self.trainer.train_step()
        return time.perf_counter() - t0

    def sample(self, steps: int, grid) -> tuple[float, int]:
        """Seconds of one `steps`-step sample + marching tets; its face count."""
        self.model.eval()
        t0 = time.perf_counter()
        g = torch.Generator().manual_seed(0)
        with torch.no_grad():
            x = self.diffusion.sample(self.model, (1, self.model_vertices, 7), steps, generator=g)[0]
        if self.pruning is not None:
            x = self.pruning.unprune(x)
        _, f, _ = extract_mesh(denormalize(x.numpy(), self.deform_bound), grid)
        self.model.train()
        return time.perf_counter() - t0, int(len(f))


def parse_prune(name: str):
    if name == "full":
        return None
    if name == "exact":
        return "exact"
    return int(name.split("-", 1)[1])


def child(dataset: str, name: str, batch: int, steps: int, sample_steps: int, threads: int) -> dict:
    """Peak RSS of one variant alone (run in a fresh process by `main`)."""
    torch.set_num_threads(threads)
    base, base_peak = rss_mb(), peak_rss_mb()      # the module's imports are all done
    with tempfile.TemporaryDirectory(prefix="model_speed_") as tmp:
        v = Variant(name, dataset, batch, parse_prune(name), Path(tmp))
        grid = make_grid(v.resolution)
        after_build = rss_mb()
        for _ in range(steps):
            v.step()
        after_train = rss_mb()
        v.sample(sample_steps, grid)
    return {"variant": name, "rss_imports_mb": base, "peak_imports_mb": base_peak,
            "rss_model_mb": after_build, "rss_train_mb": after_train,
            "rss_peak_mb": peak_rss_mb()}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dataset")
    ap.add_argument("--rounds", type=int, default=15, help="timed training steps per variant")
    ap.add_argument("--warmup", type=int, default=3, help="untimed steps per variant first")
    ap.add_argument("--sample-rounds", type=int, default=3, help="timed samples per variant")
    ap.add_argument("--sample-steps", type=int, default=32)
    ap.add_argument("--batch", type=int, default=None, help="default: the toy preset's")
    ap.add_argument("--rings", type=int, nargs="*", default=[1, 2])
    ap.add_argument("--no-exact", action="store_true", help="skip the receptive-field variant")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--json", action="store_true", help="also print the results as JSON")
    args = ap.parse_args(argv)
    batch = args.batch or TrainConfig.toy().batch_size
    if args.child:
        print(json.dumps(child(args.dataset, args.child, batch, args.warmup, args.sample_steps,
                               args.threads)))
        return 0
    torch.set_num_threads(args.threads)
    dataset_folder(args.dataset)          # consolidate once, before any variant reads it
    names = ["full"] + ([] if args.no_exact else ["exact"]) + [f"rings-{r}" for r in args.rings]
    scratch = tempfile.TemporaryDirectory(prefix="model_speed_")     # the variants' run folders
    variants = [Variant(n, args.dataset, batch, parse_prune(n), Path(scratch.name) / n)
                for n in names]
    v0 = variants[0]
    grid = make_grid(v0.resolution)
    n_params = sum(p.numel() for p in v0.model.parameters())
    print(f"machine: {cpu_name()}, {args.threads} thread(s), torch {torch.__version__}")
    print(f"dataset {args.dataset}: {len(v0.batches.dataset)} shapes, R={v0.resolution}, "
          f"{v0.num_vertices} vertices; toy model {n_params:,} parameters, batch {batch}")
    for _ in range(args.warmup):
        for v in variants:
            v.step()
    times = {v.name: [] for v in variants}
    for _ in range(args.rounds):
        for v in variants:
            times[v.name].append(v.step())
    stimes = {v.name: [] for v in variants}
    faces = {}
    for _ in range(args.sample_rounds):
        for v in variants:
            s, faces[v.name] = v.sample(args.sample_steps, grid)
            stimes[v.name].append(s)
    base_step = statistics.median(times["full"])
    base_sample = statistics.median(stimes["full"])
    rows = []
    for v in variants:
        st, ss = statistics.median(times[v.name]), statistics.median(stimes[v.name])
        kept = 1.0 if v.pruning is None else v.pruning.stats["kept_fraction"]
        kept0 = v.model_vertices / v.num_vertices
        rows.append({"variant": v.name, "kept_fraction": kept, "kept0_fraction": kept0,
                     "step_s": st, "steps_per_s": 1.0 / st, "train_speedup": base_step / st,
                     "sample_s": ss, "sample_speedup": base_sample / ss,
                     "setup_s": v.setup_seconds})
    scratch.cleanup()
    # peak memory: each variant alone in a fresh process
    for r in rows:
        cmd = [sys.executable, __file__, args.dataset, "--child", r["variant"], "--batch", str(batch),
               "--warmup", str(args.warmup), "--sample-steps", str(args.sample_steps),
               "--threads", str(args.threads)]
        out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
        r.update(json.loads(out.strip().splitlines()[-1]))
    print(f"training: median of {args.rounds} steps per variant (round-robin); sampling: "
          f"median of {args.sample_rounds} samples of {args.sample_steps} steps + marching tets")
    print(f"{'variant':9s} {'kept all':>8s} {'kept L0':>8s} {'s/step':>7s} {'steps/s':>8s} "
          f"{'speedup':>8s} {'s/sample':>9s} {'speedup':>8s} {'peak RSS':>9s} {'imports':>8s} "
          f"{'trained':>8s}")
    for r in rows:
        print(f"{r['variant']:9s} {100 * r['kept_fraction']:7.1f}% {100 * r['kept0_fraction']:7.1f}% "
              f"{r['step_s']:7.3f} {r['steps_per_s']:8.2f} {r['train_speedup']:7.2f}x "
              f"{r['sample_s']:9.2f} {r['sample_speedup']:7.2f}x {r['rss_peak_mb']:7.0f}MB "
              f"{r['rss_imports_mb']:6.0f}MB {r['rss_train_mb']:6.0f}MB")
    print("peak RSS: the variant alone in a fresh process (VmHWM, whole process); imports: "
          "its RSS after importing torch and the model code; trained: RSS after the warm-up "
          "training steps")
    if args.json:
        print(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
