"""Convergence of a fit preset at paper resolution, scored with exact metrics as it goes.

    .venv/bin/python bench/convergence.py run  [--preset paper] [--shapes bunny,car] [--minutes 25]
                                               [--iters 600] [--every 100] [--out DIR]
    .venv/bin/python bench/convergence.py plot [--out DIR]      # SVG plot + markdown table
    .venv/bin/python bench/convergence.py split [--preset paper] [--resolution 128 192] [--iters 6]

`run` fits each shape in its own process (one core each, all shapes side by side) with the
preset's losses, weights, learning rates and view settings, its iteration schedule scaled down
to `--iters` in the same stage-1 : stage-2 proportion (the paper's 5000 + 5000 -> 300 + 300:
every schedule that depends on stage progress, the SDF-regulariser decay and the Laplacian
attenuation, is compressed with it, since both are functions of the fraction of the stage
done). Every `--every` iterations (and at iteration 0, the initialisation) it scores the
current surface with tetrapipe.pipeline.surface_metrics (exact point-to-triangle) and the held-out
views, appending one JSON line per evaluation to DIR/<shape>.jsonl, so a killed run keeps
what it measured. A shape stops at `--minutes` of fitting (the evaluations included).

`split` runs a few iterations of the preset at each resolution in a fresh process and prints
the per-iteration time split and the peak RSS (VmHWM), with hours per shape projected from
the preset's full iteration count.

Shapes (all generated or shipped offline): `bunny` (pymeshlab's bunny10k_textured: textured,
smooth, small holes), `car` (the toy car: closed textured body, an enclosed inner part and an
open single-sided windshield sheet), `airplane` (pymeshlab's watertight airplane, thin wings),
`cow`, and the other toy categories `chair`, `motorbike`, `toyplane`.
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("IGL_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

DEFAULT_OUT = Path(__file__).resolve().parent / "results" / "convergence"
PARTS = ("marching", "raycast", "shading", "antialias", "losses", "backward", "optimizer")
KEYS = ("chamfer_l1", "fscore_half_h", "fscore_h", "normal_consistency", "color_psnr",
        "silhouette_iou")


def shape_paths(root: Path) -> dict[str, Path]:
    """name -> mesh path in a toy tree written under `root`."""
    from tetrapipe.toydata.toy import make_toy_tree

    paths = make_toy_tree(root, samples=True)
    out = {}
    for p in paths:
        model = p.parent.parent.name
        name = {"bunny10k_textured": "bunny", "toy_airplane_0": "toyplane"}.get(model, model)
        out[name.removeprefix("toy_").removesuffix("_0")] = p
    return out


def _vmhwm_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


class _Stop(Exception):
    pass


def _one(name: str, path: str, preset: str, resolution: int, iters: int, every: int,
         minutes: float, out_dir: str) -> None:
    from tetrapipe.fitting.callbacks import FitCallback
    from tetrapipe.fitting.fit import ShapeFitter
    from tetrapipe.flows.presets import fit_config
    from tetrapipe.pipeline.grid import make_grid
    from tetrapipe.pipeline.ingest import load_shape

    full = fit_config(preset, resolution=resolution)
    s1 = round(iters * full.iters_stage1 / full.iterations)
    cfg = fit_config(preset, resolution=resolution, iters_stage1=s1, iters_stage2=iters - s1)
    shape = load_shape(path)
    grid = make_grid(resolution)
    log_path = Path(out_dir) / f"{name}.jsonl"
    log_path.unlink(missing_ok=True)
    fitter = ShapeFitter(shape, grid, cfg)
    t_start = time.perf_counter()
    deadline = t_start + 60 * minutes
    eval_s = [0.0]

    def score(f, st, oracle=None):
        t0 = time.perf_counter()
        with __import__("torch").no_grad():
            v, fc, c = f.mesh(st)
        m = f.evaluate(v.numpy(), fc.numpy().astype("int64"), c, v)
        eval_s[0] += time.perf_counter() - t0
        row = {"shape": name, "preset": preset, "R": resolution, "it": st.it, "stage": st.stage,
               "fit_s": time.perf_counter() - t_start - eval_s[0],
               "wall_s": time.perf_counter() - t_start, "rss_mb": _vmhwm_mb(),
               "schedule": [cfg.iters_stage1, cfg.iters_stage2], **m}
        if oracle is not None:
            row["oracle"] = oracle
        with open(log_path, "a") as fh:
            fh.write(json.dumps(row) + "\n")
        print(f"{name} it {st.it} stage {st.stage} CD-L1 {m['chamfer_l1']:.5f} "
              f"F@h/2 {m['fscore_half_h']:.3f} PSNR {m['color_psnr']:.2f} "
              f"({row['fit_s']:.0f} s fitting)", flush=True)
        if time.perf_counter() > deadline:
            raise _Stop

    class Monitor(FitCallback):
        """Scores iteration 0 (the initialisation, with the oracle once, for the ratios) and
        every `every` iterations after it."""

        def on_start(self, f, st):
            if st.it == 0:
                import torch

                from tetrapipe.fitting.oracle import oracle_mesh
                ov, of, oc = oracle_mesh(f.shape, f.grid, f.oracle_sdf)
                score(f, st, oracle=f.evaluate(ov, of, torch.from_numpy(oc), torch.from_numpy(ov)))

        def on_iteration(self, f, st, loss):
            if st.it % every == 0:
                score(f, st)

    fitter.callbacks.append(Monitor())
    try:
        fitter.run()
    except _Stop:
        print(f"{name}: stopped at the {minutes:g}-minute limit", flush=True)


def run(a) -> None:
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        paths = shape_paths(Path(tmp))
        names = a.shapes.split(",")
        ctx = mp.get_context("spawn")
        procs = [ctx.Process(target=_one, args=(n, str(paths[n]), a.preset, a.resolution, a.iters,
                                                a.every, a.minutes, str(out)), name=n)
                 for n in names]
        for p in procs:
            p.start()
        for p in procs:
            p.join()


def _rows(out: Path) -> dict[str, list[dict]]:
    res = {}
    for f in sorted(out.glob("*.jsonl")):
        rows = [json.loads(x) for x in f.read_text().splitlines() if x.strip()]
        if rows:
            res[f.stem] = rows
    return res


def svg_plot(series: dict[str, list[tuple[float, float]]], xlabel: str, ylabel: str,
             title: str, w: int = 460, h: int = 300, log_y: bool = True) -> str:
    """A small line plot as SVG text: series name -> [(x, y)]."""
    import math
    colors = ["#1f5fbf", "#c0392b", "#27ae60", "#8e44ad", "#d35400"]
    pts = [(x, y) for s in series.values() for x, y in s if y > 0 or not log_y]
    if not pts:
        return ""
    fy = (lambda v: math.log10(v)) if log_y else (lambda v: v)
    xs, ys = [p[0] for p in pts], [fy(p[1]) for p in pts]
    x0, x1 = min(xs), max(xs) or 1.0
    y0, y1 = min(ys), max(ys)
    if y1 - y0 < 1e-9:
        y0, y1 = y0 - 0.5, y1 + 0.5
    L, R, T, B = 60, 110, 40, 40

    def px(x):
        return L + (x - x0) / ((x1 - x0) or 1.0) * (w - L - R)

    def py(y):
        return h - B - (fy(y) - y0) / (y1 - y0) * (h - T - B)

    out = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" '
           f'font-family="sans-serif" font-size="11">',
           f'<rect width="{w}" height="{h}" fill="white"/>',
           f'<text x="{L}" y="16">{title}</text>',
           f'<rect x="{L}" y="{T}" width="{w - L - R}" height="{h - T - B}" fill="none" stroke="black"/>',
           f'<text x="{(w - R + L) // 2 - 30}" y="{h - 8}">{xlabel}</text>',
           f'<text x="4" y="{T - 8}">{ylabel}</text>']
    for k in range(5):
        yv = y0 + k / 4 * (y1 - y0)
        lab = 10 ** yv if log_y else yv
        yy = h - B - k / 4 * (h - T - B)
        out.append(f'<line x1="{L - 4}" y1="{yy:.1f}" x2="{L}" y2="{yy:.1f}" stroke="black"/>')
        out.append(f'<text x="2" y="{yy + 4:.1f}">{lab:.3g}</text>')
        xv = x0 + k / 4 * (x1 - x0)
        xx = L + k / 4 * (w - L - R)
        out.append(f'<text x="{xx - 10:.1f}" y="{h - B + 14}">{xv:.0f}</text>')
    for i, (name, s) in enumerate(series.items()):
        c = colors[i % len(colors)]
        poly = " ".join(f"{px(x):.1f},{py(y):.1f}" for x, y in s if y > 0 or not log_y)
        out.append(f'<polyline points="{poly}" fill="none" stroke="{c}" stroke-width="2"/>')
        out.append(f'<text x="{w - R + 6}" y="{T + 14 + 16 * i}" fill="{c}">{name}</text>')
    out.append("</svg>")
    return "\n".join(out)


def plot(a) -> None:
    out = Path(a.out)
    rows = _rows(out)
    for key, log_y, label in (("chamfer_l1", True, "CD-L1 / oracle"),
                              ("color_psnr", False, "held-out PSNR dB")):
        for xkey, xlabel in (("it", "iteration"), ("fit_s", "fitting seconds")):
            series = {}
            for name, rs in rows.items():
                o = rs[0].get("oracle", {})
                div = o.get("chamfer_l1", 1.0) if key == "chamfer_l1" else 1.0
                series[name] = [(r[xkey], r[key] / div) for r in rs]
            svg = svg_plot(series, xlabel, label, f"{label} vs {xlabel}", log_y=log_y)
            (out / f"{key}_vs_{xkey}.svg").write_text(svg)
    print("| shape | it | stage | fit s | CD-L1 (x oracle) | F@h/2 | F@h | NC | PSNR dB | IoU |")
    print("|---|---:|---:|---:|---|---:|---:|---:|---:|---:|")
    for name, rs in rows.items():
        o = rs[0].get("oracle")
        if o:
            print(f"| {name} | oracle | | | {o['chamfer_l1']:.5f} | {o['fscore_half_h']:.3f} | "
                  f"{o['fscore_h']:.3f} | {o['normal_consistency']:.3f} | {o['color_psnr']:.2f} | "
                  f"{o['silhouette_iou']:.4f} |")
        for r in rs:
            ratio = r["chamfer_l1"] / o["chamfer_l1"] if o else float("nan")
            print(f"| {name} | {r['it']} | {r['stage']} | {r['fit_s']:.0f} | {r['chamfer_l1']:.5f} "
                  f"({ratio:.2f}x) | {r['fscore_half_h']:.3f} | {r['fscore_h']:.3f} | "
                  f"{r['normal_consistency']:.3f} | {r['color_psnr']:.2f} | {r['silhouette_iou']:.4f} |")


def _split_one(preset: str, resolution: int, iters: int, path: str, q) -> None:
    from tetrapipe.fitting.fit import fit_shape
    from tetrapipe.flows.presets import fit_config
    from tetrapipe.pipeline.grid import make_grid
    from tetrapipe.pipeline.ingest import load_shape

    full = fit_config(preset, resolution=resolution)
    cfg = fit_config(preset, resolution=resolution, iters_stage1=iters, iters_stage2=iters,
                           heldout_views=1, metric_samples=10_000)
    r = fit_shape(load_shape(path), make_grid(resolution), cfg)
    t = r.timings["per_iteration_ms"]
    q.put({"preset": preset, "R": resolution, "split_ms": t, "total_ms": sum(t.values()),
           "full_iterations": full.iterations, "views": full.views,
           "view_res": full.render.resolution, "views_per_iter": full.views_per_iter,
           "setup_s": r.timings.get("targets_s", 0) + r.timings.get("init_s", 0),
           "peak_rss_mb": _vmhwm_mb()})


def split(a) -> None:
    from bench.machine import cpu_name  # noqa: F401 (path set above)

    with tempfile.TemporaryDirectory() as tmp:
        path = shape_paths(Path(tmp))[a.shape]
        ctx = mp.get_context("spawn")
        print(f"machine: {cpu_name()}; shape {a.shape}; {a.iters}+{a.iters} iterations per run")
        print(f"| preset | R | {' | '.join(PARTS)} | total ms | hours/shape (1 core) | peak RSS MB |")
        print("|---|---:|" + "---:|" * (len(PARTS) + 3))
        for R in a.resolution:
            q = ctx.Queue()
            p = ctx.Process(target=_split_one, args=(a.preset, R, a.iters, str(path), q))
            p.start()
            res = q.get()
            p.join()
            hours = res["total_ms"] * res["full_iterations"] / 3.6e6
            print(f"| {a.preset} | {R} | " + " | ".join(f"{res['split_ms'][k]:.0f}" for k in PARTS)
                  + f" | {res['total_ms']:.0f} | {hours:.2f} | {res['peak_rss_mb']:.0f} |", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run")
    r.add_argument("--preset", default="paper")
    r.add_argument("--resolution", type=int, default=128)
    r.add_argument("--shapes", default="bunny,car")
    r.add_argument("--minutes", type=float, default=25.0)
    r.add_argument("--iters", type=int, default=600)
    r.add_argument("--every", type=int, default=100)
    r.add_argument("--out", default=str(DEFAULT_OUT))
    p = sub.add_parser("plot")
    p.add_argument("--out", default=str(DEFAULT_OUT))
    s = sub.add_parser("split")
    s.add_argument("--preset", default="paper")
    s.add_argument("--resolution", type=int, nargs="+", default=[128, 192])
    s.add_argument("--iters", type=int, default=6)
    s.add_argument("--shape", default="bunny")
    a = ap.parse_args()
    {"run": run, "plot": plot, "split": split}[a.cmd](a)


if __name__ == "__main__":
    main()
