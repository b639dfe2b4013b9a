"""What a fit costs outside its iteration loop: init, target views, metrics (issue 28, items 1, 4).

    taskset -c 1 .venv/bin/python bench/init_cost.py [--shapes bunny_holes_200k,cow_holes,...]
        [--resolution 128] [--preset fast] [--baseline TREE] [--repeat 1] [--json OUT]

Per shape, in a fresh process (one thread for torch, Dr.Jit and libigl; pin the whole command
to one core with taskset), the pieces of `ShapeFitter.run` that do not iterate:
- targets_s: `_prepare` (the cached target views, rendered: no work folder);
- init_s: `_init_state` as meta.json reports it, and init_all_s: the whole `_init_state`
  (also the colour at the grid vertices, which `init_s` did not cover before);
- metrics_s: `_finish` on the initial state made sign-fixed (stage 2's kind of surface, no
  pre-solve): the fit mesh and the oracle mesh scored like a record.
With `--baseline TREE` (a checkout of the code to compare with, e.g. `git worktree add
/tmp/old <commit>`), each shape runs in TREE's code first and then in this tree's, back to
back, and the second run also re-scores the first run's two meshes with this tree's code, so
metric values are compared on the same meshes (`max_rel_metric_diff`; 0 = equal), and the
initial SDFs are compared vertex by vertex (`init_sign_diff`, `init_max_abs_diff`).

Shapes: `bunny_holes_200k` (pymeshlab's closed bunny, subdivided once, five holes cut: 219k
faces), `cow_holes` (the closed cow with three holes), and the toy tree's bunny (textured,
open), airplane (closed), car (a soup: enclosed seats, open windshield), cow.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("IGL_NUM_THREADS", "1")
HERE = Path(__file__).resolve().parent
DEFAULT_SHAPES = "bunny_holes_200k,cow_holes,bunny,airplane,car"


def _write_obj(path: Path, v, f) -> Path:
    import numpy as np
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = ["v %.9g %.9g %.9g" % tuple(x) for x in np.asarray(v)]
    lines += ["f %d %d %d" % tuple(x) for x in np.asarray(f) + 1]
    path.write_text("\n".join(lines) + "\n")
    return path


def _punch_holes(v, f, n_holes: int, radius: float, seed: int):
    """Faces whose centroid is within `radius` (x the largest extent) of `n_holes` random
    vertices removed, unused vertices dropped."""
    import numpy as np
    c = v[f].mean(1)
    rng = np.random.default_rng(seed)
    keep = np.ones(len(f), bool)
    for cc in v[rng.choice(len(v), n_holes, replace=False)]:
        keep &= np.linalg.norm(c - cc, axis=1) > radius * float((v.max(0) - v.min(0)).max())
    f = f[keep]
    used = np.unique(f)
    remap = np.full(len(v), -1, np.int64)
    remap[used] = np.arange(len(used))
    return v[used], remap[f]


def make_meshes(root: Path) -> dict[str, Path]:
    """name -> mesh path (deterministic) under `root`."""
    import numpy as np
    import trimesh

    sys.path.insert(0, str(HERE))
    from convergence import shape_paths

    from tetrapipe.toydata.toy import sample_mesh_dir

    out = dict(shape_paths(root / "toy"))
    bunny = trimesh.load(sample_mesh_dir() / "bunny.obj", force="mesh", process=False)
    v, f = trimesh.remesh.subdivide(np.asarray(bunny.vertices), np.asarray(bunny.faces))
    out["bunny_holes_200k"] = _write_obj(root / "bunny_holes_200k.obj", *_punch_holes(v, f, 5, 0.06, 0))
    cow = trimesh.load(sample_mesh_dir() / "cow.obj", force="mesh", process=False)
    out["cow_holes"] = _write_obj(root / "cow_holes.obj", *_punch_holes(
        np.asarray(cow.vertices), np.asarray(cow.faces), 3, 0.05, 1))
    return out


def _digest(a) -> str:
    import numpy as np
    return hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()[:16]


def child(a) -> None:
    """One shape in this process: time the pieces, print one JSON line."""
    if a.tree:
        sys.path.insert(0, str(Path(a.tree).resolve()))
    import numpy as np
    import torch

    import tetrapipe.fitting.fit as fitmod
    from tetrapipe.fitting.fit import ShapeFitter
    from tetrapipe.flows.presets import fit_config
    from tetrapipe.pipeline.grid import make_grid
    from tetrapipe.pipeline.ingest import load_shape
    torch.set_num_threads(1)
    cfg = fit_config(a.preset, resolution=a.resolution)
    shape = load_shape(a.path)
    grid = make_grid(a.resolution)
    fitter = ShapeFitter(shape, grid, cfg)
    t0 = time.perf_counter()
    fitter._prepare()
    t1 = time.perf_counter()
    st = fitter._init_state()
    t2 = time.perf_counter()
    sdf0 = st.sdf.detach().cpu().numpy().copy()
    # score a sign-fixed, undeformed state (the shape of what a fit ends on: stage 2's midpoint
    # surface), without the pre-solve's cost
    st.sdf = torch.where(st.sdf.detach() < 0, -1.0, 1.0)
    st.stage = 2
    t2 = time.perf_counter()
    res = fitter._finish(st, None)
    t3 = time.perf_counter()
    color0 = st.color.detach().cpu().numpy()
    rec = {"shape": a.name, "code": str(Path(fitmod.__file__).resolve().parents[1]),
           "faces": int(len(shape.faces)), "grid_vertices": int(len(grid.vertices)),
           "prepare_s": t1 - t0, "targets_s": fitter.timings["targets_s"],
           "init_s": fitter.timings["init_s"], "init_all_s": t2 - t1, "metrics_s": t3 - t2,
           "metrics": res.metrics, "oracle": res.oracle,
           "sdf0": _digest(sdf0), "oracle_sdf": _digest(fitter.oracle_sdf), "color0": _digest(color0),
           "targets": _digest(fitter.targets.views.depth.numpy()) if fitter.targets is not None else None}
    if a.save:
        with torch.no_grad():
            v, f, c = fitter.mesh(st)
        from tetrapipe.fitting.oracle import oracle_mesh
        ov, of, oc = oracle_mesh(shape, grid, fitter.oracle_sdf)
        np.savez(a.save, sdf0=sdf0, oracle_sdf=fitter.oracle_sdf, color0=color0,
                 v=v.numpy(), f=f.numpy(), c=c.numpy(), ov=ov, of=of, oc=oc,
                 tdepth=fitter.targets.views.depth.numpy() if fitter.targets is not None else np.zeros(0),
                 tcolor=fitter.targets.views.color.numpy() if fitter.targets is not None else np.zeros(0))
    if a.ref:
        # the baseline run's meshes, scored by this code: same mesh in, same metrics out?
        z = np.load(a.ref, allow_pickle=False)
        ref = json.loads(Path(a.ref).with_suffix(".json").read_text())
        fit_m = fitter.evaluate(z["v"], z["f"].astype(np.int64), torch.from_numpy(z["c"]),
                                torch.from_numpy(z["v"]))
        orc_m = fitter.evaluate(z["ov"], z["of"].astype(np.int64), torch.from_numpy(z["oc"]),
                                torch.from_numpy(z["ov"]))
        diffs = [abs(x[k] - y[k]) / max(abs(y[k]), 1e-12)
                 for x, y in ((fit_m, ref["metrics"]), (orc_m, ref["oracle"])) for k in y]
        rec["max_rel_metric_diff"] = float(max(diffs))
        s_ref, s_new = z["sdf0"], sdf0
        rec["init_sign_diff"] = float(np.mean((s_ref < 0) != (s_new < 0)))
        rec["init_max_abs_diff"] = float(np.abs(s_ref - s_new).max())
        rec["oracle_sign_diff"] = float(np.mean((z["oracle_sdf"] < 0) != (fitter.oracle_sdf < 0)))
        rec["oracle_max_abs_diff"] = float(np.abs(z["oracle_sdf"] - fitter.oracle_sdf).max())
        rec["color0_max_abs_diff"] = float(np.abs(z["color0"] - color0).max())
        if fitter.targets is not None and z["tdepth"].size:
            td = fitter.targets.views
            rec["targets_max_abs_diff"] = float(max(
                np.nanmax(np.abs(np.nan_to_num(z["tdepth"], posinf=0) - np.nan_to_num(td.depth.numpy(), posinf=0))),
                np.abs(z["tcolor"] - td.color.numpy()).max()))
    print("RESULT " + json.dumps(rec, default=float), flush=True)


def _run_child(a, name: str, path: Path, tree: str | None, save: Path | None, ref: Path | None) -> dict:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", "--name", name, "--path", str(path),
           "--resolution", str(a.resolution), "--preset", a.preset]
    if tree:
        cmd += ["--tree", tree]
    if save:
        cmd += ["--save", str(save)]
    if ref:
        cmd += ["--ref", str(ref)]
    env = dict(os.environ, IGL_NUM_THREADS="1", OMP_NUM_THREADS="1")
    # run from a neutral folder so that a baseline tree's own `tetrapipe/` is what imports
    p = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=tempfile.gettempdir())
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("RESULT ")]
    if p.returncode != 0 or not lines:
        raise RuntimeError(f"{name} ({tree or 'this tree'}) failed rc={p.returncode}:\n{p.stderr[-3000:]}")
    return json.loads(lines[-1][len("RESULT "):])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shapes", default=DEFAULT_SHAPES)
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--preset", default="fast")
    ap.add_argument("--baseline", help="a checkout of the code to compare with (run first)")
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--json", help="also write the raw results here")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--name", help=argparse.SUPPRESS)
    ap.add_argument("--path", help=argparse.SUPPRESS)
    ap.add_argument("--tree", help=argparse.SUPPRESS)
    ap.add_argument("--save", help=argparse.SUPPRESS)
    ap.add_argument("--ref", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        child(a)
        return
    sys.path.insert(0, str(HERE.parent))
    from bench.machine import cpu_name

    names = a.shapes.split(",")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        paths = make_meshes(tmp / "meshes")
        print(f"machine: {cpu_name()}; affinity {sorted(os.sched_getaffinity(0))}; "
              f"load {os.getloadavg()[0]:.2f}; preset {a.preset} R={a.resolution}", flush=True)
        for rep in range(a.repeat):
            for n in names:
                row = {"shape": n}
                ref = None
                if a.baseline:
                    ref = tmp / f"{n}_{rep}.npz"
                    row["before"] = _run_child(a, n, paths[n], a.baseline, ref, None)
                    ref.with_suffix(".json").write_text(json.dumps(row["before"], default=float))
                row["after"] = _run_child(a, n, paths[n], None, None, ref)
                row["load"] = os.getloadavg()[0]
                rows.append(row)
                _print_row(row)
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1, default=float))


def _print_row(row: dict) -> None:
    b, r = row.get("before"), row["after"]
    keys = ("init_s", "init_all_s", "targets_s", "metrics_s")
    head = f"{row['shape']} ({r['faces']} faces, load {row['load']:.2f})"
    if b is None:
        print(head + ": " + ", ".join(f"{k} {r[k]:.2f}" for k in keys), flush=True)
        return
    print(head + ": " + ", ".join(f"{k} {b[k]:.2f} -> {r[k]:.2f} ({b[k] / max(r[k], 1e-9):.1f}x)"
                                  for k in keys), flush=True)
    print(f"    max_rel_metric_diff {r['max_rel_metric_diff']:.3g}; init sign diff "
          f"{r['init_sign_diff']:.3g} (max |d| {r['init_max_abs_diff']:.3g}); oracle sign diff "
          f"{r['oracle_sign_diff']:.3g} (max |d| {r['oracle_max_abs_diff']:.3g}); colour0 max |d| "
          f"{r['color0_max_abs_diff']:.3g}; targets max |d| {r.get('targets_max_abs_diff', float('nan')):.3g}; "
          f"metrics equal as stored: {b['metrics'] == r['metrics'] and b['oracle'] == r['oracle']}",
          flush=True)


if __name__ == "__main__":
    main()
