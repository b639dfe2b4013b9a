"""Fit benchmark: per-iteration time split and per-shape quality/wall time (one core).

    .venv/bin/python bench/fit.py split     # time split at R=32/64 x views 128/256, both backends
    .venv/bin/python bench/fit.py quality   # toy preset on every toy shape: fit vs oracle, wall time
    .venv/bin/python bench/fit.py all

Pinned to one thread for torch and Dr.Jit (as every fitting worker is). The toy tree is
generated into a temp folder.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("IGL_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from tetrapipe.fitting.config import FitConfig  # noqa: E402
from tetrapipe.fitting.fit import fit_shape  # noqa: E402
from tetrapipe.fitting.oracle import oracle_mesh  # noqa: E402
from tetrapipe.fitting.render import RenderConfig  # noqa: E402
from tetrapipe.pipeline.grid import make_grid  # noqa: E402
from tetrapipe.pipeline.ingest import load_shape  # noqa: E402
from tetrapipe.pipeline.surface_metrics import cloud_metrics, sample_surface  # noqa: E402
from tetrapipe.toydata.toy import make_toy_tree  # noqa: E402

PARTS = ("marching", "raycast", "shading", "antialias", "losses", "backward", "optimizer")


def split(paths: list[Path], iters: int) -> None:
    shape = load_shape(next(p for p in paths if "cow" in str(p)))
    print(f"per-iteration time split (ms), cow, {iters}+{iters} iterations (first one compiles kernels), 1 view/iter")
    print(f"{'R':>4s} {'view':>5s} {'backend':>7s} " + " ".join(f"{k[:9]:>9s}" for k in PARTS)
          + f" {'total':>7s} {'cast+shade':>10s}")
    for R in (32, 64):
        grid = make_grid(R)
        for res in (128, 256):
            for backend in ("torch", "drjit"):
                cfg = FitConfig.toy(resolution=R, iters_stage1=iters, iters_stage2=iters,
                                    views=8, heldout_views=1, metric_samples=10_000,
                                    render=RenderConfig(resolution=res, backend=backend))
                r = fit_shape(shape, grid, cfg)
                t = r.timings["per_iteration_ms"]
                total = sum(t[k] for k in PARTS)
                frac = (t["raycast"] + t["shading"]) / total
                print(f"{R:4d} {res:5d} {backend:>7s} " + " ".join(f"{t[k]:9.2f}" for k in PARTS)
                      + f" {total:7.1f} {100 * frac:9.0f}%", flush=True)


def _v1(pv, pf, shape, h, n, seed) -> tuple[float, float]:
    """Metrics version 1 (point to point between two sample clouds): chamfer_l1, F@h/2."""
    pred_seq, gt_seq = np.random.SeedSequence(seed).spawn(2)
    g, gn = sample_surface(shape.vertices, shape.faces, n, gt_seq)
    p, pn = sample_surface(pv, pf, n, pred_seq)
    l1, _, fs, _ = cloud_metrics(p, pn, g, gn, (0.5 * h,))
    return l1, fs[0]


def quality(paths: list[Path]) -> None:
    cfg = FitConfig.toy()
    grid = make_grid(cfg.resolution)
    h = grid.spacing
    print(f"toy preset (R={cfg.resolution}, {cfg.iters_stage1}+{cfg.iters_stage2} iterations, "
          f"{cfg.render.resolution}^2 views), one core; exact metrics (v2) with the old "
          f"point-to-point ones (v1, same samples) beside them")
    print("| shape | wall s | CD-L1 fit v2 (v1) | oracle v2 (v1) | ratio v2 (v1) | "
          "F@h/2 fit v2 (v1) | oracle v2 (v1) | F@h | PSNR dB | comp | GT parts |")
    print("|---|---:|---|---|---|---|---|---:|---:|---:|---:|")
    for p in paths:
        shape = load_shape(p)
        t0 = time.perf_counter()
        r = fit_shape(shape, grid, cfg)
        wall = time.perf_counter() - t0
        m, o = r.metrics, r.oracle
        ov, of, _ = oracle_mesh(shape, grid)
        m1 = _v1(r.mesh_vertices, r.mesh_faces, shape, h, cfg.metric_samples, cfg.seed)
        o1 = _v1(ov, of, shape, h, cfg.metric_samples, cfg.seed)
        name = f"{p.parent.parent.parent.name}/{p.parent.parent.name}"
        print(f"| {name} | {wall:.1f} | {m['chamfer_l1']:.5f} ({m1[0]:.4f}) | "
              f"{o['chamfer_l1']:.5f} ({o1[0]:.4f}) | {m['chamfer_l1'] / o['chamfer_l1']:.2f} "
              f"({m1[0] / o1[0]:.2f}) | {m['fscore_half_h']:.3f} ({m1[1]:.3f}) | "
              f"{o['fscore_half_h']:.3f} ({o1[1]:.3f}) | {m['fscore_h']:.3f} | {m['color_psnr']:.1f} | "
              f"{m['components']} | {m['gt_components']} |", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("what", choices=("split", "quality", "all"), nargs="?", default="all")
    ap.add_argument("--iters", type=int, default=60, help="iterations per stage for the split")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        paths = make_toy_tree(Path(tmp), samples=True)   # 4 categories + 3 samples
        if a.what in ("split", "all"):
            split(paths, a.iters)
        if a.what in ("quality", "all"):
            quality(paths)


if __name__ == "__main__":
    main()
