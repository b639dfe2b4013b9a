"""Does test-time guidance work? Guided vs unguided samples of one trained run, same seeds.

    .venv/bin/python bench/guidance.py RUN OUT [--seeds 8] [--steps 32] [--weight 1]
        [--volume-factors 0.6 1.5] [--extent-factors 1.25 0.8 1.0] [--color '#d02020']
        [--reference DATA] [--points 2048] [--threads 1]

RUN: a run trained by `tetrapipe train` (e.g. `tetrapipe demo`'s OUT/run). For each seed
0..N-1 it samples once unguided (tetrapipe.diffusion.sample.sample), then once per guide
with the same seed:
- volume: for each factor f, the target T = f x the unguided samples' median volume (one
  target for every seed); error |V - T| of the written mesh (the sample's `measures`);
- extent: target = the factors x the unguided median bounding box, per axis; error = mean
  relative per-axis error;
- colour: target --color; error = Euclidean distance of the area-weighted mean surface
  colour (sRGB, [0, 1]^3) to it.
Criterion (issue 26, item 3): the guided mean error at most half the unguided one, per guide.
With --reference DATA (a build output with a test split, e.g. the demo's OUT/category), the
unguided and the volume-guided sample sets are also scored against the test members
(tetrapipe.flows.evaluate.evaluate_folders: 1-NNA / MMD with CD and EMD, 2048-point clouds).

Writes OUT/guidance.json (everything, per seed), OUT/grid.png (one row per guide, the
unguided row first, one column per seed, labelled) and prints a markdown table.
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
from tetrapipe.diffusion.guidance import Guidance, parse_term
from tetrapipe.fitting.preview import preview_grid
from tetrapipe.flows.evaluate import evaluate_folders
from tetrapipe.pipeline import atomic
from tetrapipe.pipeline.dataset import select_records
from tetrapipe.pipeline.meshio import read_mesh


def link_test_meshes(data: Path, folder: Path) -> int:
    """Symlink DATA's test-split records' mesh.ply into folder; returns how many."""
    chosen, _ = select_records(data)
    test = [s for s in chosen if s.split == "test"]
    if not test:
        raise SystemExit(f"{data}: no test-split records (a build with a split CSV is needed)")
    folder.mkdir(parents=True, exist_ok=True)
    for s in test:
        dst = folder / f"{s.synset}_{s.model_id}.ply"
        if not dst.exists():
            dst.symlink_to((s.folder / "mesh.ply").resolve())
    return len(test)


def run_set(run: Path, out: Path, name: str, a, guide: Guidance | None) -> dict:
    t0 = time.perf_counter()
    doc = sm.sample(run, out / name, a.seeds, steps=a.steps, seed=0, preview=False, guide=guide,
                    eta=a.eta)
    doc["wall_seconds"] = time.perf_counter() - t0
    return doc


def errors(kind: str, target, docs: dict) -> list[float]:
    out = []
    for e in docs["samples"]:
        m = e["measures"]
        if kind == "volume":
            out.append(abs(m["volume"] - target))
        elif kind == "extent":
            ext = np.asarray(m["extent"] if m["extent"] is not None else [0, 0, 0], float)
            out.append(float(np.mean(np.abs(ext - target) / np.asarray(target))))
        else:
            col = np.asarray(m["color"] if m["color"] is not None else [0.5] * 3, float)
            out.append(float(np.linalg.norm(col - np.asarray(target))))
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run", type=Path)
    p.add_argument("out", type=Path)
    p.add_argument("--seeds", type=int, default=8)
    p.add_argument("--steps", type=int, default=32)
    p.add_argument("--eta", type=float, default=1.0)
    p.add_argument("--weight", type=float, default=1.0, help="global guide weight")
    p.add_argument("--volume-factors", type=float, nargs="*", default=[0.6, 1.5])
    p.add_argument("--extent-factors", type=float, nargs=3, default=[1.25, 0.8, 1.0])
    p.add_argument("--color", default="#d02020")
    p.add_argument("--reference", type=Path, default=None)
    p.add_argument("--points", type=int, default=2048)
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    a.out.mkdir(parents=True, exist_ok=True)
    t_all = time.perf_counter()
    plain = run_set(a.run, a.out, "unguided", a, None)
    vols = np.array([e["measures"]["volume"] for e in plain["samples"]])
    exts = np.array([e["measures"]["extent"] for e in plain["samples"] if e["measures"]["extent"]])
    med_v, med_e = float(np.median(vols)), np.median(exts, axis=0)
    guides = []
    for f in a.volume_factors:
        guides.append((f"volume x{f:g}", "volume", f"volume={f * med_v:.6g}", f * med_v))
    ext_t = [float(x) for x in np.asarray(a.extent_factors) * med_e]
    guides.append((f"extent x{','.join(f'{x:g}' for x in a.extent_factors)}", "extent",
                   "extent=" + ",".join(f"{x:.6g}" for x in ext_t), ext_t))
    col_t = list(parse_term(f"color={a.color}").target)
    guides.append((f"color {a.color}", "color", f"color={a.color}", col_t))
    rows, sets = [], {"unguided": plain}
    for label, kind, text, target in guides:
        name = label.replace(" ", "_").replace(",", "_").replace("#", "")
        doc = run_set(a.run, a.out, name, a, Guidance.parse([text], weight=a.weight))
        sets[label] = doc
        e0, e1 = errors(kind, target, plain), errors(kind, target, doc)
        ratio = float(np.mean(e1) / max(np.mean(e0), 1e-30))
        rows.append({"guide": label, "term": text, "kind": kind, "target": target,
                     "unguided_error": float(np.mean(e0)), "guided_error": float(np.mean(e1)),
                     "ratio": ratio, "met": ratio <= 0.5,
                     "per_seed": {"unguided": e0, "guided": e1},
                     "skipped_steps": doc["guide_skipped"],
                     "faces": [e["faces"] for e in doc["samples"]],
                     "seconds_per_sample": doc["seconds_per_sample"]})
        print(f"{label}: error {np.mean(e0):.4g} -> {np.mean(e1):.4g} (x{ratio:.3f})", file=sys.stderr)
    quality = {}
    if a.reference is not None:
        ref = a.out / "reference"
        n_ref = link_test_meshes(a.reference, ref)
        for label in ["unguided"] + [g[0] for g in guides if g[1] == "volume"]:
            d = evaluate_folders(Path(sets[label]["samples"][0]["ply"]).parent, ref,
                                 n_points=a.points)
            quality[label] = {"1-NNA-CD": d["cd"]["1-NNA"], "1-NNA-EMD": d["emd"]["1-NNA"],
                              "MMD-CD": d["cd"]["MMD"], "MMD-EMD": d["emd"]["MMD"],
                              "COV-CD": d["cd"]["COV"], "references": n_ref,
                              "empty_samples": len(d.get("skipped_samples", []))}
    # picture: one row per set (unguided first), one column per seed
    meshes, labels = [], []
    for label, doc in sets.items():
        for e in doc["samples"]:
            v, f = read_mesh(e["ply"])
            c = np.asarray(_colors(e), np.float32)
            meshes.append((v, f, c))
            labels.append(f"{label} s{e['seed']}" if e["seed"] == 0 else f"s{e['seed']}")
    atomic.write_bytes(a.out / "grid.png", preview_grid(meshes, 96, a.seeds, labels))
    doc = {"run": str(a.run), "step": plain["step"], "resolution": plain["resolution"],
           "seeds": a.seeds, "steps": a.steps, "eta": a.eta, "weight": a.weight,
           "median_unguided_volume": med_v, "median_unguided_extent": med_e.tolist(),
           "rows": rows, "quality": quality, "cpu": cpu_name(),
           "seconds": time.perf_counter() - t_all,
           "unguided_seconds_per_sample": plain["seconds_per_sample"],
           "command": " ".join(["bench/guidance.py", *(argv or sys.argv[1:])])}
    atomic.write_json(a.out / "guidance.json", doc)
    print("| guide | target | unguided error | guided error | ratio | met (<= 0.5) | skipped steps |")
    print("|---|---|---:|---:|---:|---|---:|")
    for r in rows:
        tgt = (f"{r['target']:.4g}" if r["kind"] == "volume" else
               ",".join(f"{x:.3g}" for x in r["target"]))
        print(f"| {r['guide']} | {tgt} | {r['unguided_error']:.4g} | {r['guided_error']:.4g} | "
              f"{r['ratio']:.3f} | {'yes' if r['met'] else 'no'} | {r['skipped_steps']} |")
    if quality:
        print("\n| samples | 1-NNA-CD | 1-NNA-EMD | MMD-CD | MMD-EMD | COV-CD |")
        print("|---|---:|---:|---:|---:|---:|")
        for k, q in quality.items():
            print(f"| {k} | {q['1-NNA-CD']:.3f} | {q['1-NNA-EMD']:.3f} | {q['MMD-CD']:.4g} | "
                  f"{q['MMD-EMD']:.4g} | {q['COV-CD']:.3f} |")
    print(f"\n{a.seeds} seeds, {a.steps} steps, weight {a.weight:g}, step {plain['step']} of "
          f"{a.run}; {doc['seconds']:.0f} s; {cpu_name()}")
    return 0


def _colors(entry: dict) -> np.ndarray:
    """Per-vertex colours of a written sample's PLY (trimesh keeps them as uint8 RGBA)."""
    import trimesh

    m = trimesh.load(entry["ply"], process=False)
    vc = getattr(m.visual, "vertex_colors", None)
    if vc is None or len(vc) != len(m.vertices):
        return np.full((len(m.vertices), 3), 0.7, np.float32)
    return np.asarray(vc)[:, :3].astype(np.float32) / 255.0


if __name__ == "__main__":
    sys.exit(main())
