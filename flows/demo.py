"""The README's main job (`make demo` / `tetrapipe demo`): write the toy tree, build its
dataset with the build-dataset flow (Mitsuba fits, malformed entries failing with their
reasons), print the status; then write a procedural category (`tetrapipe.toydata.toy.make_category`,
64 cars in solid colours by default), build it with the `oracle` preset at R=32, train the
demo model on its train split (the train flow, preset "demo", up to 4.5 minutes on 2 threads) and
sample a few meshes from it (the sample flow); and
`tetrapipe oracle`, a quick per-shape table of the direct baseline (no fitting).

Layout of OUT: source/ (toy tree), dataset/ (its build output, report.html),
category-source/ + category/ (the category's tree, split.csv and build output), run/
(checkpoint, loss.csv, loss.png), samples/ (PLY + GLB + npz per mesh, preview.png,
samples.json). With category None the model trains on dataset/ instead."""
from __future__ import annotations

import time
from pathlib import Path

from tetrapipe.fitting.oracle import oracle_mesh, oracle_sdf
from tetrapipe.flows.build import EXIT_FAILED
from tetrapipe.flows.build_cli import run_build_cli
from tetrapipe.flows.sample import sample as sample_flow
from tetrapipe.flows.status import build_status, format_status
from tetrapipe.flows.train import train as train_flow
from tetrapipe.pipeline import atomic
from tetrapipe.pipeline.errors import ShapeError
from tetrapipe.pipeline.grid import make_grid
from tetrapipe.pipeline.ingest import load_record
from tetrapipe.pipeline.shapenet import discover
from tetrapipe.pipeline.store import ply_bytes
from tetrapipe.pipeline.surface_metrics import surface_metrics
from tetrapipe.toydata.toy import CATEGORIES, make_category, make_toy_tree

#: the category the demo's model trains on, its size and grid resolution. Cars, in solid
#: part colours: at R=32 a chair's legs, seat and slats are one or two cells thick, and a
#: few minutes of training leave them in pieces; a car's body and cabin are 5-15 cells
#: across (BENCHMARKS.md, "make demo")
DEMO_CATEGORY, DEMO_CATEGORY_COUNT, DEMO_CATEGORY_RESOLUTION = "car", 64, 32
#: the demo's training preset (tetrapipe.flows.presets.TRAIN_PRESETS: x-prediction on standardised
#: channels, the small network) and its torch threads (the demo has the machine to itself
#: by then)
DEMO_TRAIN_PRESET, DEMO_TRAIN_THREADS = "demo", 2
#: minutes of training in the demo
DEMO_TRAIN_MINUTES = 4.5


def run_demo(out: Path, preset: str = "toy", workers: int = 2, train: bool = True,
             train_minutes: float = DEMO_TRAIN_MINUTES, train_steps: int | None = None,
             samples: int = 8, sample_steps: int = 64, category: str | None = DEMO_CATEGORY,
             category_count: int = DEMO_CATEGORY_COUNT, echo=print, err=print) -> int:
    """Toy tree (with malformed entries) -> build-dataset -> status; then the category ->
    build-dataset (oracle, R=32) -> train -> sample.

    preset: the fit preset of the toy tree's build (toy | smoke | fast | paper); the model is
    always the `demo` training preset's (scaled to the dataset's grid). train=False stops after the toy tree's
    build. category: the procedural category the model trains on (`category_count` members
    in solid colours, seed 0, its train split), or None to train on the toy tree's dataset.
    train_minutes / train_steps: training stops at whichever comes first; train_steps also
    sets the planned length of the learning-rate schedule (default: the demo preset's 1,300),
    and a rerun resumes the run and trains another train_minutes, up to it (so
    `--train-steps 6000 --train-minutes 20` on the same OUT trains the demo's model on).
    Returns the toy build's exit status (3:
    the malformed entries failed, as they should; the rest is done), or 2 on bad arguments,
    or the category build's status when that one found nothing to train on.
    """
    if train and (samples < 1 or sample_steps < 1 or train_minutes <= 0 or category_count < 4):
        err(f"error: samples and sample_steps must be >= 1, train_minutes > 0 and "
            f"category_count >= 4, got {samples}, {sample_steps}, {train_minutes}, {category_count}")
        return 2
    if train and category is not None and category not in CATEGORIES:
        err(f"error: unknown category {category!r}; choose from {', '.join(CATEGORIES)} or none")
        return 2
    out = Path(out)
    src, dataset = out / "source", out / "dataset"
    make_toy_tree(src, samples=True, bad=True)
    t0 = time.perf_counter()
    # the toy tree's malformed entries fail on purpose (4 of 11): their share must not make the
    # build Failed under the default --max-failed 0.05; a build with no shape done still is
    code = run_build_cli(source=src, out=dataset, preset=preset, workers=workers, echo=echo,
                         err=err, max_failed=1.0)
    if code in (2, EXIT_FAILED):       # bad arguments, or no shape done: nothing to train on
        return code
    echo(format_status(build_status(dataset, src)))
    echo(f"demo: build exit status {code} in {time.perf_counter() - t0:.0f} s "
         f"(3 = the malformed toy entries failed with their reasons, as intended)")
    echo(f"report: {dataset / 'report.html'}")
    if train:
        train_on = dataset
        if category is not None:
            train_on = out / "category"
            ccode = build_category(out / "category-source", train_on, category, category_count,
                                   workers=workers, echo=echo, err=err)
            if ccode in (2, EXIT_FAILED):
                return ccode
        train_and_sample(train_on, out / "run", out / "samples", minutes=train_minutes,
                         steps=train_steps, count=samples, sample_steps=sample_steps, echo=echo,
                         threads=DEMO_TRAIN_THREADS)
    echo(f"demo: done in {time.perf_counter() - t0:.0f} s")
    return code


def build_category(src: Path, out: Path, category: str, count: int, workers: int = 2,
                   resolution: int = DEMO_CATEGORY_RESOLUTION, echo=print, err=print) -> int:
    """`count` members of a procedural category (seed 0, solid part colours) and their split
    CSV under src, built into out by the build-dataset flow with the oracle preset at
    `resolution`; returns the build's exit status (a rerun finds the records done and fits
    nothing)."""
    t0 = time.perf_counter()
    make_category(src, category, count, seed=0, textured=False)
    code = run_build_cli(source=src, out=out, preset="oracle", resolution=resolution,
                         split_csv=src / "split.csv", workers=workers, echo=echo, err=err)
    echo(f"demo: {count} procedural {category}s built with the oracle preset at R={resolution} "
         f"(exit status {code}) in {time.perf_counter() - t0:.0f} s: {out}")
    return code


def train_and_sample(dataset: Path, run: Path, samples_dir: Path, minutes: float = 3.0,
                     steps: int | None = None, count: int = 4, sample_steps: int = 32,
                     echo=print, preset: str = DEMO_TRAIN_PRESET,
                     threads: int | None = None) -> tuple[dict, dict]:
    """The demo's second half: the train flow (`preset`, at most `minutes` of training or
    `steps` steps, `threads` torch threads) on a build output, then the sample flow (`count`
    meshes, `sample_steps` sampler steps, seeds 0..count-1). Prints where the run, loss
    curve and samples are; returns (training summary, samples.json document)."""
    t0 = time.perf_counter()
    s = train_flow(dataset=str(dataset), run=str(run), preset=preset, steps=steps,
                   max_seconds=60.0 * minutes, threads=threads)
    speed = f", {s['steps_per_second']:.2f} steps/s" if s.get("steps_per_second") else ""
    loss = f", final loss {s['final_loss']:.4f}" if s.get("final_loss") is not None else ""
    echo(f"demo: trained the {preset} model ({s['parameters']:,} parameters) on {s['shapes']} shapes: "
         f"step {s['step']}/{s['steps']} ({s['steps_done']} this run{speed}{loss}) in "
         f"{time.perf_counter() - t0:.0f} s")
    echo(f"run: {run} (checkpoint {s['checkpoint']}); loss curve: {s['loss_png']}")
    t1 = time.perf_counter()
    doc = sample_flow(run=str(run), out=str(samples_dir), count=count, steps=sample_steps, seed=0)
    echo(f"demo: sampled {len(doc['samples'])} meshes ({sample_steps} steps, "
         f"{doc['seconds_per_sample']:.2f} s per sample) in {time.perf_counter() - t1:.0f} s")
    for e in doc["samples"]:
        echo(f"  {e['ply']}  {e['glb']}  {e['faces']} faces")
    echo(f"samples: {samples_dir} (preview {doc['preview']})")
    return s, doc


def run_oracle_table(source: Path, resolution: int = 32, out: Path | None = None,
                     echo=print) -> list[dict]:
    """discover -> ingest -> grid -> oracle SDF -> marching tets, one row per shape."""
    recs = discover(source)
    t0 = time.perf_counter()
    grid = make_grid(resolution)
    echo(f"grid R={resolution}: {len(grid.vertices)} vertices, {len(grid.tets)} tets "
         f"({time.perf_counter() - t0:.2f} s)")
    rows = []
    echo(f"{'shape':42s} {'faces':>7s} {'out F':>7s} {'comp':>4s} {'CD-L1':>7s} {'F@h/2':>6s}  status")
    for r in recs:
        name = f"{r.synset_name}/{r.model_id}"
        try:
            shape = load_record(r)
            sdf = oracle_sdf(shape, grid)
            v, f, c = oracle_mesh(shape, grid, sdf)
            m = surface_metrics(v, f, shape.vertices, shape.faces, grid.spacing, n_samples=20_000)
            if out is not None:
                atomic.write_bytes(Path(out) / r.synset / f"{r.model_id}.ply", ply_bytes(v, f, c))
            row = dict(shape=name, faces=len(shape.faces), out_faces=len(f),
                       components=m["components"], chamfer_l1=m["chamfer_l1"],
                       fscore_half_h=m["fscore_half_h"], status="ok")
            echo(f"{name:42s} {len(shape.faces):7d} {len(f):7d} {m['components']:4d} "
                 f"{m['chamfer_l1']:7.4f} {m['fscore_half_h']:6.3f}  ok")
        except ShapeError as exc:
            row = dict(shape=name, status="failed", reason=exc.reason, message=str(exc))
            echo(f"{name:42s} {'':7s} {'':7s} {'':4s} {'':7s} {'':6s}  failed: {exc.reason}")
        rows.append(row)
    ok = sum(r["status"] == "ok" for r in rows)
    echo(f"{ok} of {len(rows)} shapes meshed" + (f"; meshes in {out}" if out else ""))
    return rows
