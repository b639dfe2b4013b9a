"""The fast preset per shape: wall time, peak RSS and exact quality against the oracle.

    .venv/bin/python bench/fast.py [--shapes bunny,car,airplane,toyplane] [--resolution 128]
                                   [--jobs 2] [--preset fast] [--set KEY=JSON ...] [--suite]

`--suite`: the 14 meshes of bench/suite.py (bundled and procedural: 0.1k-500k faces, large flat
areas, holes, an open sheet, up to 6 textures) instead of `--shapes`, and a second table with
each shape's split (init, targets, ms per iteration by part, metrics) and the median and worst.
`--compare BEFORE.json AFTER.json`: two `--json` files side by side (wall, peak RSS, quality),
nothing run.

Each shape is fitted in its own fresh process (one core: torch and Dr.Jit on one thread),
`--jobs` at a time. Besides the record's own metrics (held-out views at the preset's view
resolution), the final mesh and the oracle are re-scored with the paper preset's held-out
setting (8 views at 512^2, 100k exact samples), so figures compare with bench/convergence.py's
paper-preset runs on the same shapes. `--set` overrides preset fields (JSON values), e.g.
`--set iters_stage2=0` (the pre-solve alone) or `--set keep_best=false`.
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import queue
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("IGL_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))


SHAPES = "bunny,car,airplane,toyplane"


def _one(name: str, path: str, preset: str, resolution: int, overrides: dict, q) -> None:
    import torch

    from tetrapipe.fitting.config import FitConfig
    from tetrapipe.fitting.fit import ShapeFitter, fit_shape
    from tetrapipe.fitting.oracle import oracle_mesh
    from tetrapipe.flows.presets import fit_config
    from tetrapipe.pipeline.grid import make_grid
    from tetrapipe.pipeline.ingest import load_shape
    from tetrapipe.pipeline.workers import peak_rss_mb

    cfg = fit_config(preset, resolution=resolution, **overrides)
    shape = load_shape(path)
    grid = make_grid(resolution)
    t0 = time.perf_counter()
    r = fit_shape(shape, grid, cfg)
    wall = time.perf_counter() - t0
    rss = peak_rss_mb()
    # the paper preset's held-out scoring (views=1: no training targets needed)
    judge = ShapeFitter(shape, grid, FitConfig.paper(resolution=resolution, views=1))
    judge._prepare()
    fit512 = judge.evaluate(r.mesh_vertices, r.mesh_faces, torch.from_numpy(r.mesh_colors),
                            torch.from_numpy(r.mesh_vertices))
    ov, of, oc = oracle_mesh(shape, grid)
    orc512 = judge.evaluate(ov, of, torch.from_numpy(oc), torch.from_numpy(ov))
    q.put({"shape": name, "wall_s": wall, "peak_rss_mb": rss, "metrics": r.metrics,
           "oracle": r.oracle, "metrics_512": fit512, "oracle_512": orc512,
           "timings": r.timings, "warnings": r.warnings})


def main() -> None:
    from convergence import shape_paths

    from bench.machine import cpu_name

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shapes", default=SHAPES, help="with --suite: a subset of the suite")
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--preset", default="fast")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=JSON")
    ap.add_argument("--suite", action="store_true", help="the bench/suite.py meshes")
    ap.add_argument("--json", help="also write the raw results here")
    ap.add_argument("--compare", nargs=2, metavar=("BEFORE", "AFTER"),
                    help="print two --json files side by side and exit")
    a = ap.parse_args()
    if a.compare:
        return _compare(*(json.loads(Path(p).read_text()) for p in a.compare))
    overrides = {k: json.loads(v) for k, v in (s.split("=", 1) for s in a.set)}
    ctx = mp.get_context("spawn")
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        if a.suite:
            from suite import suite_paths
            paths = suite_paths(Path(tmp))
            names = list(paths) if a.shapes == SHAPES else a.shapes.split(",")
        else:
            paths = shape_paths(Path(tmp))
            names = a.shapes.split(",")
        q = ctx.Queue()
        pending = list(names)
        running: dict[str, mp.Process] = {}
        while pending or running:
            while pending and len(running) < a.jobs:
                n = pending.pop(0)
                running[n] = ctx.Process(target=_one, args=(n, str(paths[n]), a.preset,
                                                            a.resolution, overrides, q))
                running[n].start()
            try:
                r = q.get(timeout=2)
                results.append(r)
                running.pop(r["shape"]).join()
            except queue.Empty:    # a child that died without a result (killed, OOM) is named
                for n, p in list(running.items()):
                    if not p.is_alive() and q.empty():
                        print(f"{n}: the fit process died (exit {p.exitcode})", flush=True)
                        running.pop(n)
    print(f"machine: {cpu_name()}; preset {a.preset} R={a.resolution} {overrides or ''}; "
          f"{a.jobs} shapes at a time, one core each")
    print("| shape | wall s | peak RSS MB | CD-L1 fit / oracle (ratio) | F@h/2 fit / oracle | "
          "PSNR dB fit / oracle | PSNR @512 fit / oracle | NC | kept |")
    print("|---|---:|---:|---|---|---|---|---:|---|")
    for r in sorted(results, key=lambda r: names.index(r["shape"])):
        m, o, m5, o5 = r["metrics"], r["oracle"], r["metrics_512"], r["oracle_512"]
        kept = "pre-solve" if any("kept the pre-solved" in w for w in r["warnings"]) else "refined"
        print(f"| {r['shape']} | {r['wall_s']:.0f} | {r['peak_rss_mb']:.0f} | "
              f"{m['chamfer_l1']:.5f} / {o['chamfer_l1']:.5f} ({m['chamfer_l1'] / o['chamfer_l1']:.2f}x) | "
              f"{m['fscore_half_h']:.3f} / {o['fscore_half_h']:.3f} | "
              f"{m['color_psnr']:.2f} / {o['color_psnr']:.2f} | {m5['color_psnr']:.2f} / {o5['color_psnr']:.2f} | "
              f"{m['normal_consistency']:.3f} | {kept} |", flush=True)
    _print_split(sorted(results, key=lambda r: names.index(r["shape"])))
    if a.json:
        Path(a.json).write_text(json.dumps(results, indent=1, default=float))


def _compare(before: list[dict], after: list[dict]) -> None:
    """Per shape: wall, peak RSS, ms per iteration, CD ratio to the oracle, F@h/2, PSNR,
    before -> after (shapes in BEFORE's order; a shape missing on one side is marked)."""
    import statistics

    b, a = {r["shape"]: r for r in before}, {r["shape"]: r for r in after}
    print("| shape | marched faces | wall s | peak RSS MB | ms/it | CD-L1 / oracle | F@h/2 | "
          "PSNR dB | PSNR @512 |")
    print("|---|---:|---|---|---|---|---|---|---|")

    def cells(r):
        if r is None:
            return None
        m, o = r["metrics"], r["oracle"]
        return (r["wall_s"], r["peak_rss_mb"], sum(r["timings"]["per_iteration_ms"].values()),
                m["chamfer_l1"] / o["chamfer_l1"], m["fscore_half_h"], m["color_psnr"],
                r["metrics_512"]["color_psnr"])

    fmt = ("{:.0f}", "{:.0f}", "{:.0f}", "{:.3f}x", "{:.3f}", "{:.2f}", "{:.2f}")
    for name in [*b, *(n for n in a if n not in b)]:
        x, y = cells(b.get(name)), cells(a.get(name))
        faces = (a.get(name) or b.get(name))["timings"].get("marched_faces", "")
        row = [" -> ".join("failed" if c is None else f.format(c[i]) for c in (x, y))
               for i, f in enumerate(fmt)]
        print(f"| {name} | {faces} | " + " | ".join(row) + " |")
    for label, i in (("wall s", 0), ("peak RSS MB", 1)):
        for side, rs in (("before", before), ("after", after)):
            vals = [cells(r)[i] for r in rs]
            worst = max(rs, key=lambda r: cells(r)[i])
            print(f"{label} {side}: median {statistics.median(vals):.1f}, worst "
                  f"{cells(worst)[i]:.1f} ({worst['shape']}), {len(rs)} shapes")


_PARTS = ("marching", "raycast", "shading", "antialias", "losses", "backward", "optimizer")


def _print_split(results: list[dict]) -> None:
    """Where each shape's time went (meta.json's timings), then the median and the worst."""
    import statistics

    print("\n| shape | wall s | init s | targets s | presolve s | iterations s | ms/it "
          + " | ".join(_PARTS) + " | metrics s | peak RSS MB | marched faces |")
    print("|---|" + "---:|" * (10 + len(_PARTS)))
    for r in results:
        t = r["timings"]
        per = t.get("per_iteration_ms", {})
        print(f"| {r['shape']} | {r['wall_s']:.1f} | {t.get('init_s', 0):.1f} | "
              f"{t.get('targets_s', 0):.1f} | {t.get('presolve_s', 0):.1f} | {t.get('fit_s', 0):.1f} | "
              f"{sum(per.values()):.0f} " + " | ".join(f"{per.get(k, 0):.0f}" for k in _PARTS)
              + f" | {t.get('metrics_s', 0):.1f} | {r['peak_rss_mb']:.0f} | "
              f"{t.get('marched_faces', '')} |")
    for key, label in (("wall_s", "wall s"), ("peak_rss_mb", "peak RSS MB")):
        vals = [r[key] for r in results]
        worst = max(results, key=lambda r: r[key])
        print(f"{label}: median {statistics.median(vals):.1f}, worst {worst[key]:.1f} ({worst['shape']})")
    for key in ("init_s", "targets_s", "metrics_s"):
        vals = [r["timings"].get(key, 0) for r in results]
        worst = max(results, key=lambda r: r["timings"].get(key, 0))
        print(f"{key}: median {statistics.median(vals):.1f}, worst {max(vals):.1f} ({worst['shape']})")


if __name__ == "__main__":
    main()
