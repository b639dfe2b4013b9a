"""`tetrapipe` command line. Progress and logs go to stderr; machine output to stdout.

Each verb imports what it runs inside its own function, on purpose: `tetrapipe status` of a
50,000-shape output has a 5 s budget, and importing Prefect alone costs over 1 s (torch,
Mitsuba and trimesh several more), so a verb must not pay for another verb's libraries.
Only typer, the standard library and the registries whose names the options offer load at
the top (the presets, runners, grid boundaries and dataset formats: plain tuples and
dataclasses, ~0.2 s), so a bad choice exits 2 at once.
"""
from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Literal, Optional

# Prefect's telemetry, set before anything imports Prefect (an explicit setting wins): the
# SDK's (DO_NOT_TRACK; its first-run notice otherwise lands among a build's progress lines,
# and builds run offline on clusters) and the temporary local server's, when a command
# starts one (no PREFECT_API_URL)
os.environ.setdefault("DO_NOT_TRACK", "1")
if not os.environ.get("PREFECT_API_URL"):
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")

import typer  # noqa: E402

from tetrapipe.flows.build_config import BUILD_PARAMETERS, RUNNERS  # noqa: E402
from tetrapipe.flows.build_options import config_options  # noqa: E402
from tetrapipe.flows.presets import FIT_PRESETS, TRAIN_PRESETS  # noqa: E402
from tetrapipe.pipeline.export import (  # noqa: E402
    EXPORTERS,
    export_formats,
    format_help,
    import_formats,
)
from tetrapipe.pipeline.grid import BOUNDARIES  # noqa: E402

# the choices of --preset, --runner, --boundary, --format: straight from the registries, so
# --help lists every one (oracle included) and a bad value exits 2 before any import
FitPreset = Literal[tuple(FIT_PRESETS)]
TrainPreset = Literal[tuple(TRAIN_PRESETS)]
Runner = Literal[RUNNERS]
Boundary = Literal[BOUNDARIES]
ExportFormat = Literal[export_formats()]
ImportFormat = Literal[import_formats()]
CollisionStrategy = Literal["enqueue", "cancel-new"]     # tetrapipe.flows.deploy.COLLISION_STRATEGIES
#: the BuildConfig fields each command takes as options (tetrapipe.flows.build_options)
BUILD_FIELDS = tuple(n for n in BUILD_PARAMETERS if n not in ("source", "out"))
#: a served deployment: the fields up to the Dask cluster's
SERVE_FIELDS = BUILD_FIELDS[:BUILD_FIELDS.index("dask_adapt") + 1]
#: a registered deployment's defaults
DEPLOY_FIELDS = ("source", "out", "preset", "resolution",
                 *SERVE_FIELDS[SERVE_FIELDS.index("synsets"):], "grid", "task_timeout",
                 "worker_memory_mb")

# The temporary Prefect server a command starts when no PREFECT_API_URL is set must come up
# on a loaded machine too: Prefect's default 20 s startup timeout was measured to run out
# on this 2-core VM with a training run and a test suite beside it (set before Prefect
# reads its settings; an explicit setting wins)
os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "180")

def _flag(*args, **kw):
    """An on/off option: shown in --help without a value type (typer would print `<bool>`
    after it, as though the flag took a value)."""
    return typer.Option(*args, metavar="", **kw)


app = typer.Typer(add_completion=False, no_args_is_help=True,
                  context_settings={"help_option_names": ["-h", "--help"]},
                  help="tetrapipe: meshes -> A15 tetrahedral-grid datasets (TetraDiffusion).")


def package_version() -> str:
    """The installed tetrapipe distribution's version ("unknown" when not installed)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("tetrapipe")
    except PackageNotFoundError:
        return "unknown"


def _print_version(value: bool) -> None:
    if value:
        typer.echo(f"tetrapipe {package_version()}")
        raise typer.Exit(0)


@app.callback()
def _root(version: bool = _flag(False, "--version", is_eager=True, callback=_print_version,
                                       help="print the version and exit")) -> None:
    pass


def _err(msg: str) -> None:
    typer.echo(msg, err=True)


def _command(verb: str, *args) -> str:
    """The command line of this invocation for a dataset card: sys.argv when it runs `verb`,
    else (called in-process, e.g. by a test) the verb and its arguments."""
    import shlex
    import sys

    if sys.argv[1:2] == [verb]:
        return shlex.join(["tetrapipe", *sys.argv[1:]])
    return shlex.join(["tetrapipe", verb, *map(str, args)])


def _fail(exc) -> None:
    """Bad input: exit 2 with the ShapeError reason on stderr."""
    reason = getattr(exc, "reason", "error")
    _err(f"error: {reason}: {exc}")
    raise typer.Exit(2)


@app.command()
def toy(out: Path = typer.Argument(..., help="folder to write the toy ShapeNet-v2 tree into"),
        samples: bool = _flag(True, help="also copy pymeshlab's sample meshes"),
        bad: bool = _flag(False, help="add malformed entries (for failure handling)"),
        seed: int = typer.Option(0, help="generator seed"),
        category: Optional[str] = typer.Option(None, help="write COUNT varied members of this "
                                               "category (airplane | car | chair | motorbike) "
                                               "and OUT/split.csv instead of the toy tree"),
        count: Optional[int] = typer.Option(None, help="members to write with --category"),
        textured: bool = _flag(True, "--textured/--plain", help="with --category: patterned atlas textures (default) or solid part colours")):
    """Write the bundled toy dataset (procedural ShapeNet-like shapes + pymeshlab samples).

    With --category C --count N: N members of procedural category C, each with its own
    proportions, part counts, thicknesses and colours, plus OUT/split.csv (train/val/test
    70/10/20 %); prints the mesh paths and the CSV path, a summary on stderr. --plain: the
    same members in solid part colours (what `tetrapipe demo` trains on)."""
    from tetrapipe.toydata.toy import SYNSETS, category_splits, make_category, make_toy_tree

    if category is None:
        if count is not None:
            _err("error: --count needs --category")
            raise typer.Exit(2)
        paths = make_toy_tree(out, samples=samples, bad=bad, seed=seed)
        for p in paths:
            typer.echo(str(p))
        return
    if category not in SYNSETS:
        _err(f"error: unknown category {category!r}; known: {', '.join(sorted(SYNSETS))}")
        raise typer.Exit(2)
    if count is None or count < 1:
        _err(f"error: --count must be an integer >= 1 with --category (got {count})")
        raise typer.Exit(2)
    if bad:
        _err("error: --bad applies to the classic toy tree only, not to --category")
        raise typer.Exit(2)
    paths = make_category(out, category, count, seed=seed, textured=textured)
    for p in paths:
        typer.echo(str(p))
    typer.echo(str(Path(out) / "split.csv"))
    splits = list(category_splits(category, count, seed).values())
    _err(f"wrote {count} {category} members ({SYNSETS[category]}) and {Path(out) / 'split.csv'}: "
         + ", ".join(f"{s} {splits.count(s)}" for s in ("train", "val", "test")))


@app.command()
def discover(root: Path = typer.Argument(..., help="ShapeNet v1/v2 tree or folder of meshes"),
             synsets: Optional[list[str]] = typer.Option(None, "--synsets", help="ids or names"),
             split_csv: Optional[Path] = typer.Option(None, help="ShapeNet split CSV"),
             split: Optional[str] = typer.Option(None, help="train / val / test"),
             limit: Optional[int] = typer.Option(None, help="at most N shapes"),
             follow_symlinks: bool = _flag(False, "--follow-symlinks", help="read through symlinks that lead outside ROOT (default: such shapes fail with outside_source)"),
             as_json: bool = _flag(False, "--json", help="JSON lines on stdout")):
    """List the shapes a build would process."""
    import csv

    from tetrapipe.pipeline.shapenet import discover as _discover

    if not root.is_dir():
        _err(f"error: {root}: not a folder" if root.exists() else f"error: {root}: no such folder")
        raise typer.Exit(2)
    if split_csv is not None and not split_csv.is_file():
        _err(f"error: split CSV {split_csv}: not found or not a file")
        raise typer.Exit(2)
    try:
        recs = _discover(root, synsets=synsets, split_csv=split_csv, split=split, limit=limit,
                         follow_symlinks=follow_symlinks)
    except (OSError, ValueError, csv.Error) as exc:   # a bad split CSV, an unreadable tree
        msg = str(exc)
        if isinstance(exc, OSError):
            msg = f"{exc.filename or root}: {exc.strerror or exc}"
        _err(f"error: {msg}")
        raise typer.Exit(2)
    for r in recs:
        if as_json:
            typer.echo(json.dumps({"synset": r.synset, "synset_name": r.synset_name,
                                   "model_id": r.model_id, "path": str(r.path) if r.path else None,
                                   "split": r.split}))
        else:
            typer.echo(f"{r.synset}\t{r.synset_name}\t{r.model_id}\t{r.path or '-'}\t{r.split or ''}")
    _err(f"{len(recs)} shapes")


@app.command()
def inspect(mesh: Path = typer.Argument(..., help="mesh file (OBJ/GLB/GLTF/PLY/OFF/STL)"),
            as_json: bool = _flag(False, "--json")):
    """Load one mesh as the pipeline does and print what was found."""
    from tetrapipe.pipeline.errors import ShapeError
    from tetrapipe.pipeline.ingest import load_shape

    try:
        s = load_shape(mesh)
    except ShapeError as exc:
        _fail(exc)
    info = {"path": str(s.path), "vertices": int(len(s.vertices)), "faces": int(len(s.faces)),
            "files": s.file_hashes(), "warnings": list(s.warnings),
            "bounds": [s.vertices.min(0).tolist(), s.vertices.max(0).tolist()]}
    typer.echo(json.dumps(info, indent=None if as_json else 2))


@app.command()
def grid(resolution: int = typer.Argument(32, help="grid resolution R (divisible by 4)"),
         cache_dir: Optional[Path] = typer.Option(None, help="grid cache folder")):
    """Generate (or load from the cache) the A15 grid and print its statistics."""
    from tetrapipe.pipeline.grid import make_grid

    t0 = time.perf_counter()
    try:
        g = make_grid(resolution, cache_dir=cache_dir)
    except ValueError as exc:
        _err(f"error: {exc}")
        raise typer.Exit(2)
    typer.echo(json.dumps({"resolution": g.resolution, "vertices": int(len(g.vertices)),
                           "tets": int(len(g.tets)), "edges": int(len(g.edges)),
                           "spacing": g.spacing, "hash": g.hash,
                           "seconds": round(time.perf_counter() - t0, 3)}))


@app.command()
def fit(mesh: Path = typer.Argument(..., help="mesh file to fit"),
        outdir: Path = typer.Argument(..., help="record folder (sample.npz, meta.json, mesh.ply, preview.png)"),
        resolution: Optional[int] = typer.Option(None, help="grid resolution (default: the preset's)"),
        preset: FitPreset = typer.Option("toy", help="fit preset"),
        seed: int = typer.Option(0, help="random seed"),
        workdir: Optional[Path] = typer.Option(None, help="checkpoints + target views (default OUTDIR/.work)"),
        device: str = typer.Option("cpu", help="torch device of the fit: cpu | cuda | auto (Mitsuba's variant follows it)"),
        grid_file: Optional[Path] = typer.Option(None, "--grid", help="fit on this grid file (Quartet / TetraDiffusion / nvdiffrec .npz: vertices + indices) instead of the generated A15 grid; R is the file's"),
        boundary: Boundary = typer.Option("cube", help="generated grid's boundary"),
        as_json: bool = _flag(False, "--json", help="print meta.json on stdout")):
    """Fit one mesh onto the A15 grid (or --grid FILE; two-stage, Mitsuba renderer) and write its record."""
    from tetrapipe.fitting.fit import fit_shape
    from tetrapipe.fitting.record import write_fit_record
    from tetrapipe.flows.presets import fit_config
    from tetrapipe.pipeline.devices import resolve_device
    from tetrapipe.pipeline.errors import ShapeError
    from tetrapipe.pipeline.grid import resolve_grid
    from tetrapipe.pipeline.ingest import load_shape

    try:
        cfg = fit_config(preset, seed=seed, device=device)
        resolve_device(device)
    except ValueError as exc:
        _err(f"error: {exc}")
        raise typer.Exit(2)
    try:
        g = resolve_grid(resolution if grid_file is not None else (resolution or cfg.resolution),
                         grid_file, boundary=boundary)
    except ValueError as exc:
        _err(f"error: {exc}")
        raise typer.Exit(2)
    cfg.resolution = g.resolution
    try:
        shape = load_shape(mesh)
        t0 = time.perf_counter()
        res = fit_shape(shape, g, cfg, workdir=workdir or outdir / ".work", log=_err)
    except ShapeError as exc:
        _fail(exc)
    meta = write_fit_record(outdir, shape, g, cfg, res)
    m = res.metrics
    _err(f"fitted {mesh} in {time.perf_counter() - t0:.1f} s: chamfer_l1 {m['chamfer_l1']:.4f} "
         f"(oracle {res.oracle['chamfer_l1']:.4f}), fscore_half_h {m['fscore_half_h']:.3f} "
         f"(oracle {res.oracle['fscore_half_h']:.3f}) -> {outdir}")
    if as_json:
        typer.echo(json.dumps(meta, indent=2, sort_keys=True))


@app.command()
def demo(out: Path = typer.Argument(Path("demo-out"), help="output folder"),
         preset: FitPreset = typer.Option("toy", help="fit preset of the toy build"),
         workers: int = typer.Option(2, help="worker processes"),
         train: bool = _flag(True, "--train/--no-train", help="train the demo model and sample after the build"),
         train_minutes: float = typer.Option(4.5, "--train-minutes", help="training time limit (minutes); a rerun on the same OUT trains on"),
         train_steps: Optional[int] = typer.Option(None, "--train-steps", help="planned training steps (default: the demo preset's 1300)"),
         samples: int = typer.Option(8, help="meshes to sample"),
         sample_steps: int = typer.Option(64, "--sample-steps", help="sampler steps"),
         category: str = typer.Option("car", help="procedural category the model trains on, in solid colours "
                                      "(car | chair | airplane | motorbike), or 'none': the toy tree's dataset"),
         category_count: int = typer.Option(64, "--category-count", help="members of the category (70% train)")):
    """Main job on the bundled toy data: toy tree -> build-dataset -> status and report; a procedural category -> build-dataset (oracle, R=32) -> train the demo model for minutes -> sample meshes."""
    for p in (out.absolute(), *out.absolute().parents):   # before the toy tree is written
        if (p / "build.json").is_file():
            _err(f"error: {out} lies in the build output {p} (it holds build.json): the demo "
                 f"writes its own source and dataset folders; choose another folder")
            raise typer.Exit(2)
    from tetrapipe.flows.demo import run_demo

    code = run_demo(out, preset=preset, workers=workers, train=train, train_minutes=train_minutes,
                    train_steps=train_steps, samples=samples, sample_steps=sample_steps,
                    category=None if category.lower() == "none" else category,
                    category_count=category_count, echo=typer.echo, err=_err)
    raise typer.Exit(0 if code in (0, 3) else code)


@app.command()
def oracle(source: Path = typer.Argument(..., help="ShapeNet tree or folder of meshes"),
           resolution: int = typer.Option(32, help="grid resolution"),
           out: Optional[Path] = typer.Option(None, help="write the oracle meshes (PLY) here")):
    """Direct baseline per shape (GT signed distance at the grid + marching tets): no fitting."""
    from tetrapipe.flows.demo import run_oracle_table

    run_oracle_table(source, resolution=resolution, out=out, echo=typer.echo)


@app.command()
@config_options(BUILD_FIELDS, arguments=("source", "out"))
def build(progress: bool = _flag(True, "--progress/--no-progress", help="progress bar on stderr"),
          as_json: bool = _flag(False, "--json", help="print the build summary as JSON on stdout"),
          **fields):
    """Build (or resume) a dataset: the Prefect flow build-dataset.

    Exit status (the flow run's final state agrees): 0 all shapes done, low quality included
    (Completed); 3 some failed, at most --max-failed of them (Partial, a COMPLETED-type
    state: event prefect.flow-run.Partial); 4 more than --max-failed failed, or no shape is
    done (Failed); 2 bad arguments or OUT locked by another build; 143 stopped by SIGTERM.
    Model folders without a mesh are skipped (skipped_no_mesh), not failed.
    """
    from tetrapipe.flows.build_cli import run_build_cli

    code = run_build_cli(progress=progress, as_json=as_json, echo=typer.echo, err=_err, **fields)
    raise typer.Exit(code)


@app.command()
def status(out: Path = typer.Argument(..., help="dataset output folder"),
           source: Optional[Path] = typer.Option(None, help="source tree (default: the last build's)"),
           as_json: bool = _flag(False, "--json", help="the stable JSON document on stdout")):
    """Counts of done / failed / stale / pending shapes and per-shape details (fits nothing)."""
    from tetrapipe.flows.status import StatusError, build_status, format_status, status_json

    try:
        doc = build_status(out, source)
    except StatusError as exc:
        _err(f"error: {exc}")
        raise typer.Exit(2)
    typer.echo(status_json(doc) if as_json else format_status(doc))


@app.command()
def rescore(out: Path = typer.Argument(..., help="dataset output folder"),
            force: bool = _flag(False, "--force", help="re-score every record, current ones too"),
            as_json: bool = _flag(False, "--json", help="the outcome as JSON on stdout"),
            progress: bool = _flag(True, "--progress/--no-progress", help="progress bar on stderr (only on a terminal)")):
    """Re-score records whose metrics are older than the metric code's, from their mesh.ply (no refit). Exit 0 all fine, 1 some failed, 2 bad arguments or OUT being built."""
    from tetrapipe.flows.progress import progress_bar
    from tetrapipe.pipeline.lock import BuildLock, BuildLocked

    if not out.is_dir():
        _err(f"error: {out} is not a folder")
        raise typer.Exit(2)
    try:
        with BuildLock(out, command=f"tetrapipe rescore {out}"), \
                progress_bar("rescore", progress) as bar:
            doc = _rescore_all(out, force, bar.update)
    except BuildLocked as exc:
        _err(f"error: {exc}")
        raise typer.Exit(2)
    if as_json:
        typer.echo(json.dumps(doc, indent=2, sort_keys=True))
    _err(f"{out}: rescored {len(doc['rescored'])}, already current {len(doc['current'])}, "
         f"failed {len(doc['failed'])}")
    raise typer.Exit(1 if doc["failed"] else 0)


def _rescore_all(out: Path, force: bool, progress=None) -> dict:
    """Re-score the records under OUT (the caller holds the build lock): {"rescored": [...],
    "current": [...], "failed": [{"shape", "folder", "error"}]}. One bad record never stops
    the others; the manifest's low_quality flags follow the new metrics."""
    from tetrapipe.fitting.rescore import (
        RescoreError,
        metrics_version,
        needs_rescore,
        read_meta,
        rescore_record,
    )
    from tetrapipe.pipeline import manifest as mf
    from tetrapipe.pipeline import store
    from tetrapipe.pipeline.grid import grid_from_doc

    info = mf.read_build_info(out) or {}
    gate = mf.QualityGate.from_dict(info.get("quality"))
    manifest = mf.Manifest(out)
    entries = manifest.read()
    grids: dict = {}
    doc: dict = {"out": str(out), "force": force, "rescored": [], "current": [], "failed": []}
    shapes = list(mf.scan_output(out))
    for i, (synset, model_id) in enumerate(shapes):
        if progress is not None:
            progress(i, len(shapes))
        folder = mf.record_folder(out, synset, model_id)
        key = mf.shape_key(synset, model_id)
        if not (folder / store.META_NAME).is_file():
            continue                    # a failure record only: nothing to score
        try:
            meta = read_meta(folder)
            if not force and not needs_rescore(meta):
                doc["current"].append(key)
                continue
            gdoc = meta.get("grid") or {}
            if "resolution" not in gdoc:
                raise RescoreError(f"{folder}: meta.json has no grid.resolution")
            # the dataset's grid (build.json's), never one a record's meta.json names alone
            ddoc = info.get("grid") or {}
            if ddoc.get("hash") and gdoc.get("hash") != ddoc.get("hash"):
                raise RescoreError(f"{folder}: meta.json's grid ({str(gdoc.get('hash'))[:12]}) "
                                   f"is not the dataset's ({str(ddoc['hash'])[:12]}, build.json)")
            if gdoc.get("hash") not in grids:
                grids[gdoc.get("hash")] = grid_from_doc(ddoc if ddoc.get("hash") else gdoc, out)
            new = rescore_record(folder, grid=grids[gdoc.get("hash")], force=force)
        except Exception as exc:        # this record only: report it and go on
            msg = str(exc) if str(folder) in str(exc) else f"{folder}: {exc}"
            _err(f"error: {type(exc).__name__}: {msg}")
            doc["failed"].append({"shape": key, "folder": str(folder),
                                  "error": f"{type(exc).__name__}: {msg}"})
            continue
        old_m, new_m = meta.get("metrics") or {}, new["metrics"]
        _err(f"rescored {key} (metrics v{metrics_version(meta)} -> v{new['metrics_version']}): "
             f"chamfer_l1 {_num(old_m.get('chamfer_l1'))} -> {_num(new_m.get('chamfer_l1'))}, "
             f"fscore_h {_num(old_m.get('fscore_h'))} -> {_num(new_m.get('fscore_h'))}")
        doc["rescored"].append(key)
        entry = entries.get(key)
        if entry is not None and entry.get("status") == "done":
            # the quality gate of the last build, on the new metrics
            low = bool(gate.issues(new_m))
            if low != bool(entry.get("low_quality")):
                manifest.append({**entry, "low_quality": low})
    if progress is not None:
        progress(len(shapes), len(shapes))
    return doc


def _num(v) -> str:
    return f"{v:.4g}" if isinstance(v, (int, float)) else "-"


@app.command()
def consolidate(out: Path = typer.Argument(..., help="dataset output folder"),
                include_low_quality: bool = _flag(False, "--include-low-quality",
                                                         help="keep records flagged low_quality"),
                dtype: str = typer.Option("float32", "--dtype",
                                          help="float32 (exact) or float16 (half the size, "
                                               "relative error <= 2^-11)"),
                shard_size: int = typer.Option(256, "--shard-size", min=1,
                                               help="records per shard file"),
                progress: bool = _flag(True, "--progress/--no-progress",
                                       help="progress bar on stderr (only on a terminal)")):
    """Sharded memory-mappable arrays OUT/consolidated/<split>/<synset>/shard_*.npy (n,N,7) + splits.json + a README.md dataset card; unchanged shards are kept."""
    from tetrapipe.flows.progress import progress_bar
    from tetrapipe.pipeline.dataset import CONSOLIDATED_DIR
    from tetrapipe.pipeline.dataset import consolidate as _consolidate

    try:
        with progress_bar("consolidate", progress) as bar:
            doc = _consolidate(out, include_low_quality=include_low_quality, dtype=dtype,
                               shard_size=shard_size, progress=bar.stage,
                               command=_command("consolidate", out))
    except (FileNotFoundError, ValueError) as exc:
        _err(f"error: {exc}")
        raise typer.Exit(2)
    for split, keys in sorted(doc["splits"].items()):
        typer.echo(f"{out / CONSOLIDATED_DIR / split}\t{len(keys)} shapes\t"
                   f"{len(doc['shards'][split])} shards")
    typer.echo(f"{doc['shards_written']} shards written, {doc['shards_kept']} unchanged ({doc['dtype']})")
    if doc["excluded_low_quality"]:
        _err(f"{len(doc['excluded_low_quality'])} low-quality records left out (--include-low-quality keeps them)")


@app.command()
def export(out: Path = typer.Argument(..., help="dataset output folder"),
           dest: Path = typer.Argument(..., help="export folder"),
           fmt: ExportFormat = typer.Option("td", "--format", help=format_help(export_formats())),
           td_grid: Optional[Path] = typer.Option(None, "--td-grid", help="TD grid file to map a dataset built on make_grid(R, 'quartet') onto (exact coordinate match); without it such a dataset is written in Quartet's own order, which equals TD's files"),
           include_low_quality: bool = _flag(False, "--include-low-quality", help="keep records flagged low_quality (left out and counted otherwise)"),
           split: Optional[str] = typer.Option(None, "--split", help="export this split only (e.g. train: TD's statistics then come from the training data)"),
           merge_all_csv: Optional[Path] = typer.Option(None, "--merge-all-csv", help="also append the rows to this all.csv (TD's lib/all.csv), without duplicates"),
           with_hierarchy: bool = _flag(False, "--with-hierarchy", help="also write TD's coarser grids and neighbour / upsample / downsample tables for its cube_range, and td_path.yaml"),
           cube_range: Optional[str] = typer.Option(None, "--cube-range", help="levels for --with-hierarchy, coarse -> fine, ending at R (default: TD's ratios, 32,48,64,96,128 at R=128)"),
           progress: bool = _flag(True, "--progress/--no-progress", help="progress bar on stderr (only on a terminal)"),
           as_json: bool = _flag(False, "--json", help="the export summary as JSON on stdout")):
    """Export the done records in another project's layout (exit 2, nothing written, when the dataset's grid cannot be TD's). Says what it wrote and what it left out."""
    from tetrapipe.flows.progress import progress_bar
    from tetrapipe.pipeline.manifest import printable

    exporter = EXPORTERS[fmt]
    for opt, flag, given in (("td_grid", "--td-grid", td_grid is not None),
                             ("merge_all_csv", "--merge-all-csv", merge_all_csv is not None),
                             ("hierarchy", "--with-hierarchy", with_hierarchy)):
        if given and opt not in exporter.options:
            _err(f"error: {flag} does not apply to --format {fmt}")
            raise typer.Exit(2)
    if td_grid is not None and not td_grid.is_file():
        _err(f"error: --td-grid {td_grid}: no such file")
        raise typer.Exit(2)
    if cube_range is not None and not with_hierarchy:
        _err("error: --cube-range needs --with-hierarchy")
        raise typer.Exit(2)
    hierarchy = None
    with progress_bar("export", progress) as bar:
        if with_hierarchy:
            from tetrapipe.diffusion.td_hierarchy import write_td_hierarchy

            levels = None if cube_range is None else [x for x in cube_range.split(",") if x.strip()]

            def hierarchy(d, r, finest):
                return write_td_hierarchy(d, r, finest, levels,
                                          progress=lambda what: bar.update(0, None, what))
        options = {k: v for k, v in (("td_grid", td_grid), ("merge_all_csv", merge_all_csv),
                                     ("hierarchy", hierarchy)) if k in exporter.options}
        try:
            res = exporter.export_function()(
                out, dest, include_low_quality=include_low_quality, split=split,
                progress=bar.update, command=_command("export", out, dest), **options)
        except (FileNotFoundError, ValueError) as exc:
            bar.close()
            _err(f"error: {printable(str(exc))}")
            raise typer.Exit(2)
    doc = res.summary
    if as_json:
        typer.echo(json.dumps(doc, indent=2, sort_keys=True))
    _export_report(doc, dest, exporter.layout, include_low_quality)


def _export_report(doc: dict, dest: Path, layout: str, include_low_quality: bool) -> None:
    """An export's summary on stderr: what was written, left out, merged and tabled."""
    for w in doc["warnings"]:
        _err(f"warning: {w}")
    per = ", ".join(f"{sp} {sum(c.values())}" for sp, c in sorted(doc["splits"].items()))
    _err(f"{doc['written']} samples written under {dest} ({layout}; {per})"
         + (f", {doc['low_quality_included']} of them low quality" if doc["low_quality_included"] else ""))
    _err(f"skipped: {doc['skipped_low_quality']} low quality"
         + ("" if include_low_quality else " (--include-low-quality keeps them)")
         + f", {doc['skipped_failed']} failed"
         + "".join(f", {n} {st}" for st, n in sorted(doc["not_done"].items())))
    if doc.get("all_csv_merge"):
        m = doc["all_csv_merge"]
        _err(f"{m['path']}: {m['appended']} rows appended, {m['already_present']} already there")
        for c in m["conflicts"][:10]:
            _err(f"warning: {m['path']}: {c['modelId']} is listed there as {c['file']}, the "
                 f"export says {c['export']}; the file's row is kept (TD reads the first)")
        if len(m["conflicts"]) > 10:
            _err(f"warning: ... {len(m['conflicts']) - 10} more conflicts (--json lists them)")
    if doc.get("hierarchy"):
        h = doc["hierarchy"]
        _err(f"TD hierarchy cube_range {h['levels']} under {dest}/tetrahedra/{doc['resolution']}/ "
             f"({h['seconds']} s); config snippet {dest}/td_path.yaml")


@app.command(name="import")
def import_(src: Path = typer.Argument(..., help="TetraDiffusion data root (<synset>/<model_id>/*/sample.pth, optional all.csv)"),
            out: Path = typer.Argument(..., help="dataset output folder to write tetrapipe records into"),
            fmt: ImportFormat = typer.Option("td", "--format", help=format_help(import_formats())),
            grid_file: Path = typer.Option(..., "--grid", help="the grid file TD fitted on (e.g. tetrahedra/128/128_tets.npz)"),
            meshes: Optional[Path] = typer.Option(None, "--meshes", help="source mesh tree (e.g. ShapeNet) to score each record against"),
            force: bool = _flag(False, "--force", help="import into an OUT that holds another build (preset or grid) or other files"),
            as_json: bool = _flag(False, "--json", help="print the import summary as JSON on stdout"),
            progress: bool = _flag(True, "--progress/--no-progress", help="progress bar on stderr (only on a terminal)")):
    """Read a TD-fitted dataset into tetrapipe records (status / consolidate / train / sample / export work on OUT). Exit 0 all imported, 3 some failed, 2 bad arguments."""
    from tetrapipe.flows.progress import progress_bar
    from tetrapipe.pipeline.grid import load_grid
    from tetrapipe.pipeline.manifest import printable

    if not grid_file.is_file():
        _err(f"error: --grid {grid_file}: no such file")
        raise typer.Exit(2)
    if meshes is not None and not meshes.is_dir():
        _err(f"error: --meshes {meshes}: not a folder")
        raise typer.Exit(2)
    try:        # a bad grid file is refused before torch and the import code load (numpy only)
        grid = load_grid(grid_file)
    except (ValueError, OSError) as exc:
        _err(f"error: --grid: {printable(str(exc))}")
        raise typer.Exit(2)
    from tetrapipe.pipeline.export.td import TDError

    import_fn = EXPORTERS[fmt].import_function()
    try:
        with progress_bar("import", progress) as bar:
            summary = import_fn(src, out, grid_file, meshes=meshes, force=force,
                                progress=bar.update, grid=grid)
    except TDError as exc:
        _err(f"error: {printable(str(exc))}")
        raise typer.Exit(2)
    doc = summary.to_dict()
    if as_json:
        typer.echo(json.dumps(doc, indent=2))
    for f in summary.failures:
        _err(printable(f"failed {f['synset']}/{f['model_id']}: {f['reason']}: {f['message']}"))
    _err(f"imported {summary.imported}, failed {summary.failed}, scored {summary.scored} -> "
         f"{printable(str(out))}")
    raise typer.Exit(0 if summary.failed == 0 else 3)


@app.command()
@config_options(SERVE_FIELDS, arguments=("source", "out"), own_first=2, deployed=True)
def serve(cron: Optional[str] = typer.Option(None, help="schedule, e.g. '0 2 * * *' (nightly rebuild)"),
          name: str = typer.Option("tetrapipe", help="deployment name: build-dataset/<name>, as `deploy` names it"),
          concurrency_limit: int = typer.Option(1, "--concurrency-limit", min=0, help="runs of the deployment at once (0: no limit)"),
          collision_strategy: CollisionStrategy = typer.Option("enqueue", "--collision-strategy", help="a run beyond the limit waits (enqueue) or is cancelled (cancel-new)"),
          heartbeat: int = typer.Option(30, help="flow-run heartbeat interval, s (>= 30): the lost-run automation of `deploy` covers served runs"),
          **fields):
    """Serve build-dataset from this process as the deployment build-dataset/<name> on PREFECT_API_URL's server (optional cron): each run picks up new shapes only. Stops cleanly on SIGTERM or Ctrl-C."""
    from tetrapipe.flows.build import build_dataset
    from tetrapipe.flows.build_cli import split_list
    from tetrapipe.flows.build_config import BuildArgumentError, BuildConfig
    from tetrapipe.flows.deploy import DeployError, serve_build

    params = {**fields, "synsets": split_list(fields["synsets"])}
    for k in ("source", "out", "split_csv"):
        params[k] = str(Path(params[k]).resolve()) if params[k] else None
    try:
        cfg = BuildConfig(**params)
        cfg.check(deployed=True)
    except BuildArgumentError as exc:
        _err(f"error: {exc}")
        raise typer.Exit(2)
    params.update({k: cfg.to_params()[k] for k in ("dask_cluster_kwargs", "dask_adapt")})
    try:
        serve_build(build_dataset, name=name, cron=cron, heartbeat_s=heartbeat,
                    parameters={k: v for k, v in params.items() if v is not None},
                    concurrency_limit=concurrency_limit, collision_strategy=collision_strategy,
                    note=_err)
    except DeployError as exc:
        _err(f"error: {exc}")
        raise typer.Exit(2)


def _flow_params(items: Optional[list[str]]) -> dict[str, dict]:
    """--param FLOW.KEY=VALUE (VALUE read as JSON, else as a string) -> {flow: {key: value}}."""
    out: dict[str, dict] = {}
    for item in items or []:
        head, eq, value = item.partition("=")
        flow_name, dot, key = head.partition(".")
        if not (eq and dot and flow_name and key):
            raise ValueError(f"--param {item!r}: expected FLOW.KEY=VALUE, e.g. train.dataset=/data/out")
        try:
            v = json.loads(value)
        except ValueError:
            v = value
        out.setdefault(flow_name, {})[key] = v
    return out


@app.command()
@config_options(DEPLOY_FIELDS, own_first=3, deployed=True, prefix="build-dataset default: ",
                no_defaults=True)
def deploy(pool: str = typer.Option(..., "--pool", help="process work pool (created if missing)"),
           name: str = typer.Option("tetrapipe", help="deployment name: <flow>/<name>"),
           cron: Optional[str] = typer.Option(None, help="build-dataset schedule, e.g. '0 2 * * *' (needs --source and --out)"),
           dask_cluster_allow: Optional[str] = typer.Option(None, "--dask-cluster-allow", metavar="CLASSES", help="Dask cluster classes build-dataset runs may start, comma-separated import paths (set as TETRAPIPE_DASK_CLUSTER_ALLOW on the runs; default: the workers' environment; unset there, every dask_cluster is refused)"),
           dask_allow: Optional[str] = typer.Option(None, "--dask-allow", help="Dask schedulers build-dataset runs may use, comma-separated host:port (set as TETRAPIPE_DASK_ALLOW on the runs; default: the workers' environment; unset there, every dask_address is refused)"),
           param: Optional[list[str]] = typer.Option(None, "--param", help="other flows' defaults: FLOW.KEY=VALUE (repeatable), e.g. train.preset=toy"),
           heartbeat: int = typer.Option(30, help="flow-run heartbeat interval, s (>= 30)"),
           concurrency_limit: int = typer.Option(1, "--concurrency-limit", min=0, help="runs of each deployment at once (0: no limit); a nightly build that runs past a day makes the next one wait"),
           collision_strategy: CollisionStrategy = typer.Option("enqueue", "--collision-strategy", help="a run beyond the limit waits (enqueue) or is cancelled (cancel-new)"),
           crash_after: int = typer.Option(90, "--crash-after", help="mark a run Crashed after this long without a heartbeat, s"),
           crash_automation: bool = _flag(True, "--crash-automation/--no-crash-automation", help="the lost-run automation"),
           as_json: bool = _flag(False, "--json", help="print what was registered as JSON on stdout"),
           **fields):
    """Register build-dataset, train, sample, evaluate as deployments on PREFECT_API_URL's server."""
    import httpx

    from tetrapipe.flows.build_cli import split_list
    from tetrapipe.flows.deploy import DeployError, register_deployments

    build = {**fields, "synsets": split_list(fields["synsets"])}
    try:
        res = register_deployments(pool, cron, build_parameters=build, parameters=_flow_params(param),
                                   name=name, heartbeat_s=heartbeat, dask_allow=dask_allow,
                                   dask_cluster_allow=dask_cluster_allow,
                                   concurrency_limit=concurrency_limit,
                                   collision_strategy=collision_strategy,
                                   crash_after_s=crash_after if crash_automation else None, note=_err)
    except (DeployError, ValueError) as exc:
        _err(f"error: {exc}")
        raise typer.Exit(2)
    except httpx.HTTPError as exc:
        from prefect.settings import PREFECT_API_URL

        _err(f"error: cannot reach the Prefect server at {PREFECT_API_URL.value()}: {exc}")
        raise typer.Exit(2)
    if as_json:
        typer.echo(json.dumps(res.to_dict(), indent=2, sort_keys=True))
    for dep, dep_id in res.deployments.items():
        _err(f"deployment {dep}\t{dep_id}")
    for flow_name, why in res.skipped.items():
        _err(f"skipped {flow_name}: {why}")
    _err(f"work pool {pool!r} on {res.api_url}: start a worker with `prefect worker start --pool {pool}`")


@app.command("train")
def train_command(dataset: Path = typer.Argument(..., help="build output (consolidated first if needed) or consolidated folder"),
                  run: Path = typer.Argument(..., help="run folder (checkpoint.pt, loss.csv, loss.png); resumes if it holds a checkpoint"),
                  preset: TrainPreset = typer.Option("toy", help="training and model preset"),
                  steps: Optional[int] = typer.Option(None, help="total steps (default: the preset's)"),
                  batch: Optional[int] = typer.Option(None, help="batch size (default: the preset's)"),
                  max_minutes: Optional[float] = typer.Option(None, "--max-minutes", help="stop (with a checkpoint) after this much training"),
                  seed: Optional[int] = typer.Option(None, help="seed (default: the preset's)"),
                  device: Optional[str] = typer.Option(None, help="cpu | cuda | auto (default: the preset's, cpu)"),
                  amp: Optional[str] = typer.Option(None, help="bf16: bfloat16 autocast (1.2-1.4x faster on CPUs with AVX-512 BF16 / AMX; default float32)"),
                  threads: Optional[int] = typer.Option(None, help="torch threads (default: the preset's, 1; give the cores when nothing else runs)"),
                  condition: Optional[str] = typer.Option(None, "--condition", metavar="label|image[:ENCODER]",
                                                          help="a conditional model: on each record's synset (label), or on embeddings of renders of each shape (image: the built-in PCA, stored in RUN; image:module.path:callable: your encoder of an RGBA image)"),
                  as_json: bool = _flag(False, "--json", help="print the summary as JSON on stdout")):
    """Train (or resume) the TetraDiffusion model on a dataset: the Prefect flow train."""
    for name, value in (("--threads", threads), ("--steps", steps), ("--batch", batch)):
        if value is not None and value < 1:
            _err(f"error: {name} must be >= 1, got {value}")
            raise typer.Exit(2)
    if max_minutes is not None and not max_minutes > 0:
        _err(f"error: --max-minutes must be > 0, got {max_minutes}")
        raise typer.Exit(2)
    from tetrapipe.flows.train import parse_condition
    from tetrapipe.flows.train import train as train_flow

    try:
        parse_condition(condition)
    except ValueError as exc:
        _err(f"error: {exc}")
        raise typer.Exit(2)

    try:
        s = train_flow(dataset=str(dataset), run=str(run), preset=preset, steps=steps, batch=batch,
                       max_seconds=None if max_minutes is None else 60.0 * max_minutes, seed=seed,
                       device=device, amp=amp, threads=threads, condition=condition)
    except (FileNotFoundError, KeyError, ValueError) as exc:
        _err(f"error: {exc}")
        raise typer.Exit(2)
    if as_json:
        typer.echo(json.dumps(s, indent=2, sort_keys=True))
    speed = f", {s['steps_per_second']:.2f} steps/s" if s.get("steps_per_second") else ""
    final = f", loss {s['final_loss']:.4f}" if s.get("final_loss") is not None else ""
    _err(f"{run}: step {s['step']}/{s['steps']} ({s['steps_done']} this run{speed}{final}); "
         f"loss curve {s['loss_png']}")


GuideRamp = Literal["constant", "linear"]      # tetrapipe.diffusion.guidance.RAMPS


@app.command("sample")
def sample_command(run: Path = typer.Argument(..., help="training run folder"),
                   out: Path = typer.Argument(..., help="output folder (PLY, GLB, npz, preview.png, samples.json)"),
                   count: int = typer.Option(4, help="meshes to sample"),
                   steps: int = typer.Option(32, help="sampler steps"),
                   seed: int = typer.Option(0, help="sample k uses seed + k"),
                   interpolate: Optional[tuple[int, int]] = typer.Option(None, "--interpolate", metavar="SEED_A SEED_B",
                                                                         help="slerp between the noises of two seeds"),
                   frames: int = typer.Option(8, help="interpolation frames"),
                   device: str = typer.Option("cpu", help="cpu | cuda | auto"),
                   eta: float = typer.Option(1.0, help="sampler noise: 1 ancestral (DDPM posterior), 0 deterministic DDIM"),
                   guide: Optional[list[str]] = typer.Option(None, "--guide", metavar="TERM=VALUE[@WEIGHT]",
                                                             help="test-time guidance term (repeatable): volume=V, extent=X,Y,Z, color=#rrggbb, image=FILE[,CAMERA] (CAMERA: preview, front, back, left, right, top, bottom or AZ:EL[:DIST])"),
                   guide_weight: float = typer.Option(1.0, "--guide-weight", help="scales every guide term (0: the unguided samples, bit for bit)"),
                   guide_tmax: float = typer.Option(1.0, "--guide-tmax", help="guide only at sampler times t <= T (1 = noise, 0 = data)"),
                   guide_tmin: float = typer.Option(0.0, "--guide-tmin", help="guide only at t >= T"),
                   guide_ramp: GuideRamp = typer.Option("constant", "--guide-ramp", help="strength over [tmin, tmax]: constant, or linear from 0 at tmax to 1 at tmin"),
                   guide_image_size: int = typer.Option(64, "--guide-image-size", help="pixels (square) an image term's target is resized to and rendered at"),
                   label: Optional[str] = typer.Option(None, "--label", metavar="SYNSET", help="a label-conditioned run: sample this synset (id or name)"),
                   image: Optional[Path] = typer.Option(None, "--image", metavar="FILE", help="an image-conditioned run: sample from the embedding of this picture (a render of a shape: RGBA, or RGB on white)"),
                   cfg_scale: float = typer.Option(1.0, "--cfg-scale", help="classifier-free guidance scale with --label / --image (1: the conditional model, 0: unconditional, > 1: stronger)"),
                   as_json: bool = _flag(False, "--json", help="print samples.json (with each sample's guidance trace) on stdout")):
    """Sample coloured meshes from a trained run (EMA weights): the Prefect flow sample."""
    from tetrapipe.diffusion.checkpoint import (
        CHECKPOINT_NAME,
        check_run_checkpoint,
        peek_checkpoint,
    )

    if cfg_scale != 1.0 and label is None and image is None:
        _err("error: --cfg-scale needs --label or --image")
        raise typer.Exit(2)
    ckpt = run / CHECKPOINT_NAME
    if ckpt.is_file():   # its values checked before torch, a flow, a model or a grid start
        try:
            ck = peek_checkpoint(ckpt)
            check_run_checkpoint(ck, ckpt)
            from tetrapipe.diffusion.condition import condition_input

            condition_input(ck.get("condition"), run, label, image)   # the label / image
        except ValueError as exc:
            _err(f"error: {exc}")
            raise typer.Exit(2)
    from tetrapipe.flows.sample import make_guidance

    try:      # every --guide value checked (and image files read) before anything starts
        make_guidance(guide, guide_weight, guide_tmax, guide_tmin, guide_ramp, guide_image_size)
    except ValueError as exc:
        _err(f"error: --guide: {exc}")
        raise typer.Exit(2)
    from tetrapipe.flows.sample import sample as sample_flow

    try:
        doc = sample_flow(run=str(run), out=str(out), count=count, steps=steps, seed=seed,
                          interpolate=list(interpolate) if interpolate else None, frames=frames,
                          device=device, eta=eta, guide=guide or None, guide_weight=guide_weight,
                          guide_tmax=guide_tmax, guide_tmin=guide_tmin, guide_ramp=guide_ramp,
                          guide_image_size=guide_image_size, label=label,
                          image=None if image is None else str(image), cfg_scale=cfg_scale)
    except (FileNotFoundError, ValueError) as exc:
        _err(f"error: {exc}")
        raise typer.Exit(2)
    if as_json:
        typer.echo(json.dumps(doc, indent=2, sort_keys=True))
    for e in doc["samples"]:
        gd = e.get("guidance")
        extra = "" if gd is None else (f"\tguided {gd['applied']} steps, {gd['skipped']} skipped "
                                       f"(no surface / non-finite), volume {e['measures']['volume']:.4g}")
        _err(f"{e['ply']}\t{e['faces']} faces{extra}")
    _err(f"{len(doc['samples'])} meshes, {doc['seconds_per_sample']:.2f} s per sample; preview {doc['preview']}")


@app.command("evaluate")
def evaluate_command(samples: Path = typer.Argument(..., help="folder of sampled meshes"),
                     reference: Path = typer.Argument(..., help="built dataset folder (its records' mesh.ply) or folder of meshes"),
                     points: int = typer.Option(2048, help="points per cloud"),
                     emd_max_pairs: Optional[int] = typer.Option(None, help="exact EMD up to this many pairs, subset EMD beyond"),
                     seed: int = typer.Option(0, help="point sampling seed"),
                     as_json: bool = _flag(False, "--json", help="the metrics as JSON on stdout")):
    """1-NNA, MMD and COV with CD and EMD of samples against references: the Prefect flow evaluate."""
    from tetrapipe.flows.evaluate import evaluate as evaluate_flow
    from tetrapipe.flows.evaluate import format_metrics
    from tetrapipe.pipeline.errors import ShapeError

    try:
        doc = evaluate_flow(samples=str(samples), reference=str(reference), n_points=points,
                            emd_max_pairs=emd_max_pairs, seed=seed)
    except ShapeError as exc:
        _fail(exc)
    except (FileNotFoundError, ValueError) as exc:
        _err(f"error: {exc}")
        raise typer.Exit(2)
    typer.echo(json.dumps(doc, indent=2, sort_keys=True) if as_json else format_metrics(doc))


def main() -> None:
    app()


if __name__ == "__main__":
    main()
