"""Does class conditioning work? A label-conditioned model on two procedural categories.

    .venv/bin/python bench/conditional.py OUT [--categories chair car] [--count 48]
        [--minutes 12] [--steps 1300] [--samples 8] [--sample-steps 32]
        [--cfg-scales 0 1 3] [--points 2048] [--threads 1] [--workers 1]

1. Data: `count` members of each category in solid part colours (`make_category(...,
   textured=False)`, seed 0, as `tetrapipe toy --category C --count N --plain`), in one
   tree with the two split CSVs joined, built with the oracle preset at R=32 (as
   `tetrapipe demo` builds its category): OUT/source, OUT/data.
2. Training: the `demo` preset (x-prediction on standardised channels, ModelConfig.demo)
   with `--condition label` (FiLM + cross-attention, 10% condition dropout), at most
   `minutes` of training or `steps` steps, `threads` torch threads: OUT/run.
3. Sampling: for each label and each cfg scale, seeds 0..samples-1 (OUT/samples/...);
   scale 0 is the unconditional model (the same samples for both labels): the control,
   near 50% when the two categories are equally likely.
4. Score: each sample's exact chamfer distance (PointFlow's CD, `samples` x `points`
   area-weighted points, the records' frame) to every test member of both categories; a
   sample is "right" when its nearest test member (1-NN) is of its own label's category,
   and, separately, when its mean CD to its own category's test members is below its mean
   to the other's. Criterion (issue 26, item 3): right in >= 90% of the samples.

Writes OUT/conditional.json (per sample, per scale) and OUT/grid.png (one row per label and
scale, one column per seed) and prints a markdown table.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch
from machine import cpu_name

from tetrapipe.diffusion import sample as sm
from tetrapipe.diffusion import train as tr
from tetrapipe.diffusion.condition import RunCondition, label_names
from tetrapipe.fitting.preview import preview_grid
from tetrapipe.flows.build_cli import run_build_cli
from tetrapipe.flows.presets import train_configs
from tetrapipe.pipeline import atomic
from tetrapipe.pipeline.dataset import select_records
from tetrapipe.pipeline.meshio import read_mesh
from tetrapipe.pipeline.metrics import chamfer_distance, sample_point_cloud
from tetrapipe.pipeline.shapenet import synset_id
from tetrapipe.toydata.toy import make_category


def write_source(src: Path, categories: list[str], count: int) -> Path:
    """Both categories under src (one synset folder each) and src/split.csv of both."""
    lines = []
    for c in categories:        # each call writes its own split.csv: keep each one's rows
        make_category(src, c, count, seed=0, textured=False)
        rows = (src / "split.csv").read_text().splitlines()
        lines += rows if not lines else rows[1:]
    atomic.write_text(src / "split.csv", "\n".join(lines) + "\n")
    return src / "split.csv"


def test_clouds(data: Path, points: int) -> dict[str, list[np.ndarray]]:
    """{synset: clouds of its test members' fitted meshes}."""
    chosen, _ = select_records(data)
    out: dict[str, list[np.ndarray]] = {}
    for k, s in enumerate(x for x in chosen if x.split == "test"):
        v, f = read_mesh(s.folder / "mesh.ply")
        out.setdefault(s.synset, []).append(sample_point_cloud(v, f, points, 10_000 + k))
    return out


def score(doc: dict, label: str, refs: dict, points: int) -> list[dict]:
    rows = []
    for e in doc["samples"]:
        v, f = read_mesh(e["ply"])
        if len(f) == 0:
            rows.append({"seed": e["seed"], "faces": 0, "nn_right": False, "mean_right": False})
            continue
        cloud = sample_point_cloud(v, f, points, e["seed"])
        d = {s: [chamfer_distance(cloud, r) for r in rs] for s, rs in refs.items()}
        other = next(s for s in refs if s != label)
        rows.append({"seed": e["seed"], "faces": e["faces"],
                     "cd_own_min": min(d[label]), "cd_other_min": min(d[other]),
                     "cd_own_mean": float(np.mean(d[label])),
                     "cd_other_mean": float(np.mean(d[other])),
                     "nn_right": min(d[label]) < min(d[other]),
                     "mean_right": float(np.mean(d[label])) < float(np.mean(d[other]))})
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out", type=Path)
    p.add_argument("--categories", nargs=2, default=["chair", "car"])
    p.add_argument("--count", type=int, default=48)
    p.add_argument("--minutes", type=float, default=12.0)
    p.add_argument("--steps", type=int, default=1300)
    p.add_argument("--samples", type=int, default=8)
    p.add_argument("--sample-steps", type=int, default=32)
    p.add_argument("--cfg-scales", type=float, nargs="+", default=[0.0, 1.0, 3.0])
    p.add_argument("--points", type=int, default=2048)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--workers", type=int, default=1)
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    a.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    split = write_source(a.out / "source", a.categories, a.count)
    code = run_build_cli(source=a.out / "source", out=a.out / "data", preset="oracle",
                         resolution=32, split_csv=split, workers=a.workers, progress=False)
    t_build = time.perf_counter() - t0
    ds, _ = tr.load_training_set(a.out / "data")
    labels = label_names(ds.keys)
    cfg, mcfg = train_configs("demo", 32, steps=a.steps, max_seconds=60.0 * a.minutes,
                              threads=a.threads)
    mcfg = mcfg.__class__.from_dict({**mcfg.to_dict(), "condition": "label",
                                     "num_labels": len(labels),
                                     "condition_mode": "film+cross_attention"})
    s = tr.train(a.out / "data", a.out / "run", cfg, mcfg,
                 condition=RunCondition("label", labels=labels))
    refs = test_clouds(a.out / "data", a.points)
    results, meshes, names = [], [], []
    for scale in a.cfg_scales:
        for label in labels:
            got: list = []

            def keep(ms, tile, cols, names_, _got=got):
                _got.extend(ms)
                return preview_grid(ms, tile, cols, names_)

            doc = sm.sample(a.out / "run", a.out / "samples" / f"{label}_s{scale:g}", a.samples,
                            steps=a.sample_steps, seed=0, preview=keep, label=label,
                            cfg_scale=scale)
            rows = score(doc, label, refs, a.points)
            results.append({"label": label, "cfg_scale": scale, "rows": rows,
                            "nn_right": float(np.mean([r["nn_right"] for r in rows])),
                            "mean_right": float(np.mean([r["mean_right"] for r in rows])),
                            "seconds_per_sample": doc["seconds_per_sample"]})
            meshes += got
            names += [f"{label} s{scale:g} #{e['seed']}" for e in doc["samples"]]
    atomic.write_bytes(a.out / "grid.png", preview_grid(meshes, 96, a.samples, names))
    doc = {"categories": a.categories, "count": a.count, "labels": labels,
           "build_exit": code, "build_seconds": t_build, "train": s,
           "test_members": {k: len(v) for k, v in refs.items()}, "results": results,
           "cpu": cpu_name(), "threads": a.threads, "seconds": time.perf_counter() - t0}
    atomic.write_json(a.out / "conditional.json", doc)
    print(f"{a.count} x {a.categories}, {s['shapes']} train members, test members "
          f"{doc['test_members']}; {s['step']} steps ({s['train_seconds']:.0f} s, final loss "
          f"{s['final_loss']:.4f}); {a.sample_steps} sampler steps; {cpu_name()}, "
          f"{a.threads} thread(s)")
    names = {synset_id(c): c for c in a.categories}
    print("| label | cfg scale | 1-NN own category | mean-CD own < other | s/sample |")
    print("|---|---:|---:|---:|---:|")
    for r in results:
        print(f"| {names.get(r['label'], '?')} ({r['label']}) | {r['cfg_scale']:g} | {r['nn_right']:.0%} | "
              f"{r['mean_right']:.0%} | {r['seconds_per_sample']:.2f} |")
    for scale in a.cfg_scales:
        rs = [x for r in results if r["cfg_scale"] == scale for x in r["rows"]]
        frac = float(np.mean([x["nn_right"] for x in rs]))
        print(f"cfg {scale:g}: {frac:.0%} of {len(rs)} samples nearest their own category "
              f"(target >= 90%: {'met' if frac >= 0.9 else 'not met'})", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
