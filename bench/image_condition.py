"""Do image conditioning and image guidance work? Samples from a held-out member's render.

    .venv/bin/python bench/image_condition.py OUT [--data DATA] [--categories chair car]
        [--count 48] [--minutes 12] [--steps 1300] [--members 8] [--seeds 4]
        [--sample-steps 32] [--cfg-scales 1 3] [--view preview] [--points 2048]
        [--guidance] [--guide-minutes 12] [--guide-weight 1] [--guide-size 64]
        [--no-condition] [--grid-members 4] [--threads 1] [--workers 1]

1. Data: as bench/conditional.py (its `write_source` + the oracle build at R=32: `count`
   chairs and cars in solid colours, one tree, both split CSVs), OUT/source, OUT/data; or
   an existing build with --data (e.g. that bench's OUT/data).
2. Members: the test split's records, `members` of them taken round-robin over the
   categories (so both appear). Each is rendered as the training renders of an image run
   are (`tetrapipe.flows.train.dataset_renders`: its mesh extracted from its consolidated
   channels, the project's renderer, camera `view`, default `preview`, the first of
   `embedding.VIEWS`), and written as an RGBA PNG (colour + silhouette as alpha), at the
   run's PCA size (32) for conditioning and at `guide-size` for guidance: OUT/renders.
3. Image conditioning: the `demo` preset with `--condition image` (the built-in PCA of the
   training renders, FiLM + cross-attention, 10% condition dropout), at most `minutes` or
   `steps`: OUT/run. Per member and cfg scale, seeds 0..seeds-1 conditioned on its PNG
   (`sample --image PNG --cfg-scale S`); the control: the same run's unconditional
   (null-condition, = cfg scale 0) samples of the same seeds, one set for every member.
4. Image guidance (--guidance): an unconditional `demo` run on the same data (same budget,
   `guide-minutes`): OUT/run_uncond; its unguided samples of the same seeds (the control),
   and per member `sample --guide image=PNG,view` (weight `guide-weight`).
5. Score: each sample's exact chamfer distance (PointFlow's CD on `points` area-weighted
   points, the records' frame, as bench/conditional.py) to every test member's fitted mesh.
   A case is (member, seed). Criteria (issue 26, item 3), per set: (a) CD to the given
   member < CD to a random other test member (one drawn per case, seeded) in >= 75% of the
   cases; (b) CD to the given member < the control's median CD to that member (reported as
   the fraction of cases and of members whose median is below it). Also: how often the
   given member is the sample's nearest test member (1-NN; chance 1 / test members), and
   the control's own rate for (a) (near 50% when it ignores the picture).

Writes OUT/image_condition.json (per case), OUT/grid.png (per shown member: a row per set,
the member's mesh first, then the seeds; the control rows on top) and prints markdown
tables.
"""
from __future__ import annotations

import argparse
import io
import sys
import time
from pathlib import Path

import numpy as np
import torch
from conditional import write_source
from machine import cpu_name
from PIL import Image

from tetrapipe.diffusion import embedding as emb
from tetrapipe.diffusion import sample as sm
from tetrapipe.diffusion import train as tr
from tetrapipe.diffusion.extract import extract_mesh
from tetrapipe.fitting.preview import preview_grid
from tetrapipe.flows.build_cli import run_build_cli
from tetrapipe.flows.presets import train_configs
from tetrapipe.flows.sample import make_guidance
from tetrapipe.flows.train import conditional_configs, dataset_renders
from tetrapipe.pipeline import atomic
from tetrapipe.pipeline.dataset import TetDataset, dataset_grid, select_records
from tetrapipe.pipeline.meshio import read_mesh
from tetrapipe.pipeline.metrics import chamfer_distance, sample_point_cloud

EMPTY = (np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int64), np.zeros((0, 3), np.float32))


def test_members(data: Path, points: int) -> tuple[list[str], dict[str, np.ndarray]]:
    """(test keys 'synset/model_id' in the build's order, {key: cloud of its fitted mesh});
    the clouds as bench/conditional.test_clouds draws them (seed 10000 + position)."""
    chosen, _ = select_records(data)
    keys, clouds = [], {}
    for k, s in enumerate(x for x in chosen if x.split == "test"):
        key = f"{s.synset}/{s.model_id}"
        v, f = read_mesh(s.folder / "mesh.ply")
        keys.append(key)
        clouds[key] = sample_point_cloud(v, f, points, 10_000 + k)
    return keys, clouds


def pick_members(keys: list[str], n: int) -> list[str]:
    """n keys round-robin over their synsets (each synset's keys in order)."""
    by: dict[str, list[str]] = {}
    for k in keys:
        by.setdefault(k.split("/")[0], []).append(k)
    out, lists = [], [by[s] for s in sorted(by)]
    while len(out) < min(n, len(keys)):
        for lst in lists:
            if lst and len(out) < n:
                out.append(lst.pop(0))
    return out


def write_renders(data: Path, members: list[str], folder: Path, view: str,
                  size: int) -> tuple[dict[str, Path], dict[str, tuple]]:
    """({key: RGBA PNG of its `view` render at size^2}, {key: its extracted mesh})."""
    ds = TetDataset(data, "test")
    grid = dataset_grid(ds.folder)
    renders = dataset_renders(ds, set(members), views=(view,), size=size)
    folder.mkdir(parents=True, exist_ok=True)
    pngs, meshes = {}, {}
    for i, key in enumerate(ds.keys):
        if key not in renders:
            continue
        color, mask = renders[key][0]
        rgba = np.concatenate([color, mask[..., None]], -1)
        png = folder / f"{key.replace('/', '_')}_{view}_{size}.png"
        out = io.BytesIO()
        Image.fromarray((np.clip(rgba, 0, 1) * 255).round().astype(np.uint8), "RGBA").save(
            out, format="PNG")
        atomic.write_bytes(png, out.getvalue())
        pngs[key] = png
        meshes[key] = extract_mesh(np.asarray(ds.raw(i), np.float32), grid)
    return pngs, meshes


def run_samples(run: Path, out: Path, a, **kw) -> tuple[dict, list]:
    """sm.sample of seeds 0..seeds-1 into out: (samples.json doc, the meshes)."""
    got: list = []

    def keep(ms, tile, cols, names_):
        got.extend(ms)
        return preview_grid(ms, tile, cols, names_)

    doc = sm.sample(run, out, a.seeds, steps=a.sample_steps, seed=0, preview=keep, **kw)
    return doc, got


def distances(doc: dict, clouds: dict, points: int) -> list[dict[str, float] | None]:
    """Per sample: {test key: CD} (None for an empty sample)."""
    out = []
    for e in doc["samples"]:
        v, f = read_mesh(e["ply"])
        if len(f) == 0:
            out.append(None)
            continue
        cloud = sample_point_cloud(v, f, points, e["seed"])
        out.append({k: chamfer_distance(cloud, r) for k, r in clouds.items()})
    return out


def other_member(keys: list[str], given: str, seed: int) -> str:
    """The random other test member of case (given, seed): seeded by both."""
    rest = [k for k in keys if k != given]
    rng = np.random.default_rng([keys.index(given), seed, 0x1C])
    return rest[int(rng.integers(len(rest)))]


def cases(member: str, seeds: list[int], ds: list, keys: list[str], control_median: float) -> list[dict]:
    rows = []
    for seed, d in zip(seeds, ds):
        other = other_member(keys, member, seed)
        if d is None:
            rows.append({"member": member, "seed": seed, "other": other, "empty": True,
                         "beats_other": False, "beats_median": False, "nn_given": False})
            continue
        nn = min(d, key=d.get)
        rows.append({"member": member, "seed": seed, "other": other, "empty": False,
                     "cd_given": d[member], "cd_other": d[other], "nearest": nn,
                     "rank_given": int(sorted(d.values()).index(d[member])),
                     "beats_other": d[member] < d[other],
                     "beats_median": d[member] < control_median, "nn_given": nn == member})
    return rows


def control_medians(members: list[str], ds: list) -> dict[str, float]:
    """{member: median CD of the control's samples to it} (empty samples count as inf)."""
    return {m: float(np.median([np.inf if d is None else d[m] for d in ds])) for m in members}


def summarise(name: str, rows: list[dict], medians: dict[str, float], sps: float) -> dict:
    per_member = {}
    for m in medians:
        cd = [np.inf if r["empty"] else r["cd_given"] for r in rows if r["member"] == m]
        per_member[m] = float(np.median(cd))
    return {"set": name, "cases": len(rows),
            "beats_other": float(np.mean([r["beats_other"] for r in rows])),
            "beats_median": float(np.mean([r["beats_median"] for r in rows])),
            "members_median_below": float(np.mean([per_member[m] < medians[m] for m in medians])),
            "nn_given": float(np.mean([r["nn_given"] for r in rows])),
            "median_cd_given": float(np.median([np.inf if r["empty"] else r["cd_given"]
                                                for r in rows])),
            "empty": int(sum(r["empty"] for r in rows)), "per_member_median": per_member,
            "seconds_per_sample": sps, "rows": rows}


def train_run(a, data: Path, run: Path, minutes: float, image: bool) -> tuple[dict, float]:
    ds, _ = tr.load_training_set(data)
    cfg, mcfg = train_configs("demo", int(ds.info["resolution"]), steps=a.steps,
                              max_seconds=60.0 * minutes, threads=a.threads)
    t0 = time.perf_counter()
    cond, mcfg = conditional_configs("image" if image else None, ds, run, mcfg)
    t_embed = time.perf_counter() - t0
    return tr.train(data, run, cfg, mcfg, condition=cond), t_embed


def condition_part(a, data, members, keys, clouds, meshes_of) -> tuple[list, dict, list]:
    """Image conditioning: (summaries, facts, grid rows)."""
    s, t_embed = train_run(a, data, a.out / "run", a.minutes, image=True)
    size = emb.ImagePCA.load(a.out / "run" / emb.PCA_NAME).size     # the renders' side
    pngs, _ = write_renders(data, members, a.out / "renders", a.view, size)
    seeds = list(range(a.seeds))
    ctrl, ctrl_meshes = run_samples(a.out / "run", a.out / "cond" / "uncond", a)
    ctrl_d = distances(ctrl, clouds, a.points)
    med = control_medians(members, ctrl_d)
    sums = [summarise("image-conditioned run, unconditional (cfg 0): control",
                      [r for m in members for r in cases(m, seeds, ctrl_d, keys, med[m])],
                      med, ctrl["seconds_per_sample"])]
    grid = [("uncond", [EMPTY] + ctrl_meshes)]
    for scale in a.cfg_scales:
        rows, sps, t0 = [], [], time.perf_counter()
        for m in members:
            doc, ms = run_samples(a.out / "run", a.out / "cond" / f"{m.replace('/', '_')}_s{scale:g}",
                                  a, image=pngs[m], cfg_scale=scale)
            rows += cases(m, seeds, distances(doc, clouds, a.points), keys, med[m])
            sps.append(doc["seconds_per_sample"])
            if m in members[:a.grid_members]:
                grid.append((f"{m[-6:]} cfg {scale:g}", [meshes_of[m]] + ms))
        sums.append(summarise(f"image cfg {scale:g}", rows, med, float(np.mean(sps))))
        print(f"image cfg {scale:g}: {time.perf_counter() - t0:.0f} s sampling", file=sys.stderr)
    return sums, {"train": s, "embed_seconds": t_embed, "pca_size": size,
                  "renders": {k: str(v) for k, v in pngs.items()}}, grid


def guidance_part(a, data, members, keys, clouds, meshes_of) -> tuple[list, dict, list]:
    """Image guidance on an unconditional run: (summaries, facts, grid rows)."""
    run = a.out / "run_uncond"
    s, _ = train_run(a, data, run, a.guide_minutes, image=False)
    pngs, _ = write_renders(data, members, a.out / "renders", a.view, a.guide_size)
    seeds = list(range(a.seeds))
    ctrl, ctrl_meshes = run_samples(run, a.out / "guide" / "unguided", a)
    ctrl_d = distances(ctrl, clouds, a.points)
    med = control_medians(members, ctrl_d)
    sums = [summarise("unconditional run, unguided: control",
                      [r for m in members for r in cases(m, seeds, ctrl_d, keys, med[m])],
                      med, ctrl["seconds_per_sample"])]
    grid = [("unguided", [EMPTY] + ctrl_meshes)]
    rows, sps, skipped, t0 = [], [], 0, time.perf_counter()
    for m in members:
        g = make_guidance([f"image={pngs[m]},{a.view}"], a.guide_weight,
                          image_size=a.guide_size)
        doc, ms = run_samples(run, a.out / "guide" / m.replace("/", "_"), a, guide=g)
        rows += cases(m, seeds, distances(doc, clouds, a.points), keys, med[m])
        sps.append(doc["seconds_per_sample"])
        skipped += doc["guide_skipped"]
        if m in members[:a.grid_members]:
            grid.append((f"{m[-6:]} guided", [meshes_of[m]] + ms))
    sums.append(summarise(f"image guidance w {a.guide_weight:g}", rows, med, float(np.mean(sps))))
    print(f"image guidance: {time.perf_counter() - t0:.0f} s sampling", file=sys.stderr)
    return sums, {"train": s, "guide_skipped": skipped,
                  "renders": {k: str(v) for k, v in pngs.items()}}, grid


def write_grid(path: Path, rows: list[tuple[str, list]], members: list[str], seeds: int) -> None:
    meshes, names = [], []
    for label, ms in rows:
        for j, mesh in enumerate(ms):
            meshes.append(mesh)
            names.append(label if j == 0 else f"s{j - 1}")
    if meshes:
        atomic.write_bytes(path, preview_grid(meshes, 96, seeds + 1, names))


def print_tables(doc: dict) -> None:
    print("| samples | cases | CD given < random other | CD given < control median (cases) "
          "| members with median < control's | 1-NN = given | median CD to given | empty "
          "| s/sample |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in doc["results"]:
        print(f"| {r['set']} | {r['cases']} | {r['beats_other']:.0%} | {r['beats_median']:.0%} | "
              f"{r['members_median_below']:.0%} | {r['nn_given']:.0%} | "
              f"{r['median_cd_given']:.4g} | {r['empty']} | {r['seconds_per_sample']:.2f} |")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out", type=Path)
    p.add_argument("--data", type=Path, default=None, help="an existing build (skip building)")
    p.add_argument("--categories", nargs=2, default=["chair", "car"])
    p.add_argument("--count", type=int, default=48)
    p.add_argument("--minutes", type=float, default=12.0)
    p.add_argument("--steps", type=int, default=1300)
    p.add_argument("--members", type=int, default=8)
    p.add_argument("--seeds", type=int, default=4)
    p.add_argument("--sample-steps", type=int, default=32)
    p.add_argument("--cfg-scales", type=float, nargs="+", default=[1.0, 3.0])
    p.add_argument("--view", default="preview", help="camera of the given render")
    p.add_argument("--points", type=int, default=2048)
    p.add_argument("--no-condition", action="store_true", help="skip image conditioning")
    p.add_argument("--guidance", action="store_true", help="also measure image guidance")
    p.add_argument("--guide-minutes", type=float, default=12.0)
    p.add_argument("--guide-weight", type=float, default=1.0)
    p.add_argument("--guide-size", type=int, default=64)
    p.add_argument("--grid-members", type=int, default=4)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--workers", type=int, default=1)
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    a.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    data, code = a.data, None
    if data is None:
        split = write_source(a.out / "source", a.categories, a.count)
        code = run_build_cli(source=a.out / "source", out=a.out / "data", preset="oracle",
                             resolution=32, split_csv=split, workers=a.workers, progress=False)
        data = a.out / "data"
    keys, clouds = test_members(data, a.points)
    members = pick_members(keys, a.members)
    _, meshes_of = write_renders(data, members, a.out / "renders", a.view, emb.IMAGE_SIZE)
    doc = {"data": str(data), "build_exit": code, "test_members": len(keys),
           "members": members, "seeds": a.seeds, "sample_steps": a.sample_steps,
           "view": a.view, "points": a.points, "results": [], "parts": {},
           "cpu": cpu_name(), "threads": a.threads,
           "command": " ".join(["bench/image_condition.py", *(argv or sys.argv[1:])])}
    grid: list = []
    for name, on, fn in (("condition", not a.no_condition, condition_part),
                         ("guidance", a.guidance, guidance_part)):
        if on:
            t1 = time.perf_counter()
            sums, facts, rows = fn(a, data, members, keys, clouds, meshes_of)
            facts["seconds"] = time.perf_counter() - t1
            doc["results"] += sums
            doc["parts"][name] = facts
            grid += rows
            doc["seconds"] = time.perf_counter() - t0
            atomic.write_json(a.out / "image_condition.json", doc)
    write_grid(a.out / "grid.png", grid, members, a.seeds)
    doc["seconds"] = time.perf_counter() - t0
    atomic.write_json(a.out / "image_condition.json", doc)
    for name, facts in doc["parts"].items():
        s = facts["train"]
        print(f"{name}: {s['shapes']} train members, {s['step']} steps ({s['train_seconds']:.0f} s,"
              f" final loss {s['final_loss']:.4f}); part {facts['seconds']:.0f} s")
    print(f"{len(members)} of {len(keys)} test members, {a.seeds} seeds each, view {a.view}, "
          f"{a.sample_steps} sampler steps; {cpu_name()}, {a.threads} thread(s); "
          f"{doc['seconds']:.0f} s")
    print_tables(doc)
    for r in doc["results"]:
        if "control" not in r["set"]:
            print(f"{r['set']}: {r['beats_other']:.0%} of {r['cases']} cases nearer the given "
                  f"member than a random other (>= 75%: "
                  f"{'met' if r['beats_other'] >= 0.75 else 'not met'}); {r['beats_median']:.0%} "
                  f"below the control's median", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
