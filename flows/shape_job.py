"""The per-shape unit of work of a dataset build, as plain functions (no Prefect here).

`process_shape(job)` runs in a worker process (pipeline.workers), a Dask worker or, for
debugging, a thread: ingest -> target views -> fit (resuming from the shape's checkpoint) ->
validate -> write the record. It returns a small JSON-able outcome (paths, checksums and
timings only). Deterministic failures (ShapeError: bad input, diverged fits; and any other
exception from the library code, reason "error") are recorded in OUT/<synset>/<model>/
failure.json and returned as failed outcomes; transient ones (OSError, a dying process)
propagate so the caller can retry them.

A done record whose metrics are older than the metric code's (meta.json `metrics_version`,
fitting.rescore) is re-scored from its mesh.ply instead of being refitted: the outcome is
"skipped" (the record was done and stays done, nothing is fitted) with `rescored: true`; a
re-score that fails leaves the record as it was, "skipped" with `rescore_error` set.

A `job` is a dict (picklable and JSON-able, it crosses process boundaries):
{"out", "synset", "model_id", "path" (mesh or None), "split", "record" (ShapeRecord.to_dict()),
 "preset", "overrides" (FitConfig keyword overrides), "config_hash", "grid_hash",
 "num_vertices"}.
"""
from __future__ import annotations

import os
import shutil
import time
import traceback
from pathlib import Path

from flows.presets import fit_config
from pipeline import manifest as mf
from pipeline.errors import ShapeError
from pipeline.workers import worker_info

FIT_LOG = "fit.log"

_GRIDS: dict[int, object] = {}       # per-process grid cache: a worker fits many shapes


def make_config(preset: str, overrides: dict | None = None):
    """FitConfig of a build: a preset plus keyword overrides (e.g. resolution, seed)."""
    return fit_config(preset, **(overrides or {}))


def grid_for(resolution: int, grid_file: str | Path | None = None, boundary: str = "cube"):
    """The build's grid, cached per process: the generated A15 grid of R (cube or Quartet
    boundary), or (a build with --grid) the dataset's copy of the grid file."""
    key = (resolution, None if grid_file is None else str(grid_file), boundary)
    g = _GRIDS.get(key)
    if g is None:
        from pipeline.grid import load_grid, make_grid

        g = _GRIDS[key] = (make_grid(resolution, boundary=boundary) if grid_file is None
                           else load_grid(grid_file))
    return g


def _outcome(job: dict, status: str, **kw) -> dict:
    out = {"synset": job["synset"], "model_id": job["model_id"], "status": status,
           "folder": str(mf.record_folder(job["out"], job["synset"], job["model_id"])),
           "reason": None, "message": None, "record_key": None, "sample_sha256": None,
           "fit_seconds": None, "task_seconds": None, "resumed_from": None,
           "worker": worker_info(), "transient": False, "rescored": False}
    out.update(kw)
    return out


def skip_if_done(job: dict, rescore: bool = True) -> dict | None:
    """The 'skipped' outcome when the shape's record is already done, else None.

    A done record with older metrics is re-scored here first (outcome `rescored: true`);
    with rescore=False it is not, and None is returned: the caller hands the job on to
    process_shape (in a worker process), which re-scores it."""
    folder = mf.record_folder(job["out"], job["synset"], job["model_id"])
    key = mf.is_done(folder, job["path"], job["config_hash"], job["grid_hash"],
                     job.get("num_vertices"))
    if key is None:
        return None
    meta = _read_meta(folder)
    if meta is not None and _needs_rescore(meta):
        return _rescore(job, folder, key, meta) if rescore else None
    return _outcome(job, "skipped", record_key=key,
                    sample_sha256=(meta or {}).get("sample_sha256"))


def needs_rescore_at(folder: str | Path) -> bool:
    """True when the record in `folder` has metrics older than the metric code's."""
    meta = _read_meta(Path(folder))
    return meta is not None and _needs_rescore(meta)


def _needs_rescore(meta: dict) -> bool:
    from fitting.rescore import needs_rescore

    return needs_rescore(meta)


def _read_meta(folder: Path) -> dict | None:
    import json

    try:
        meta = json.loads((folder / "meta.json").read_text())
    except (OSError, ValueError):
        return None
    return meta if isinstance(meta, dict) else None


def _rescore(job: dict, folder: Path, key: str, meta: dict) -> dict:
    """Re-score a done record (no refit); the record stays done either way."""
    from fitting.rescore import metrics_version, rescore_record

    t0 = time.perf_counter()
    old = metrics_version(meta)
    try:
        grid = grid_for(int(meta["grid"]["resolution"]), job.get("grid_file"),
                        job.get("boundary") or "cube")
        new = rescore_record(folder, shape=_load(job), grid=grid)
    except Exception as exc:      # the record is still done: keep it, say why, go on
        return _outcome(job, "skipped", record_key=key, sample_sha256=meta.get("sample_sha256"),
                        rescore_error=f"{type(exc).__name__}: {exc}",
                        task_seconds=time.perf_counter() - t0)
    entry = _outcome(job, "skipped", record_key=key, sample_sha256=new.get("sample_sha256"),
                     rescored=True, rescored_from=old, rescored_to=new["metrics_version"],
                     task_seconds=time.perf_counter() - t0, computed_at=new.get("computed_at"))
    mf.Manifest(job["out"]).append({**entry, "status": "done", "split": job.get("split")})
    return entry


def _load(job: dict):
    from pipeline.ingest import load_record
    from pipeline.shapenet import ShapeRecord

    return load_record(ShapeRecord.from_dict(job["record"]))


def process_shape(job: dict) -> dict:
    """Fit one shape and write its record (see the module docstring). Returns the outcome."""
    t0 = time.perf_counter()
    done = skip_if_done(job)
    if done is not None:
        return done
    out, synset, model_id = job["out"], job["synset"], job["model_id"]
    folder = mf.record_folder(out, synset, model_id)
    work = mf.work_folder(out, synset, model_id)
    cfg = make_config(job["preset"], job.get("overrides"))
    if cfg.hash() != job["config_hash"]:
        raise RuntimeError(f"config hash {cfg.hash()} differs from the build's "
                           f"{job['config_hash']}: worker and flow run different code")
    grid = grid_for(cfg.resolution, job.get("grid_file"), job.get("boundary") or "cube")
    if grid.hash != job["grid_hash"]:
        raise RuntimeError(f"grid hash {grid.hash} differs from the build's {job['grid_hash']}")

    def fail(reason: str, message: str) -> dict:
        mf.write_failure(folder, synset=synset, model_id=model_id, reason=reason,
                         message=message, source=job["path"], config_hash=job["config_hash"],
                         grid_hash=job["grid_hash"])
        entry = _outcome(job, "failed", reason=reason, message=message,
                         task_seconds=time.perf_counter() - t0)
        mf.Manifest(out).append({**entry, "status": "failed"})
        return entry

    work.mkdir(parents=True, exist_ok=True)
    try:
        from fitting.fit import fit_shape
        from fitting.record import write_fit_record

        shape = _load(job)
        with open(work / FIT_LOG, "a") as log:
            def echo(msg: str) -> None:
                log.write(f"{time.strftime('%H:%M:%S')} {msg}\n")
                log.flush()

            echo(f"fit {synset}/{model_id} pid {os.getpid()}")
            t_fit = time.perf_counter()
            result = fit_shape(shape, grid, cfg, workdir=work, log=echo)
            fit_seconds = time.perf_counter() - t_fit
        meta = write_fit_record(folder, shape, grid, cfg, result)
    except ShapeError as exc:
        return fail(exc.reason, str(exc))
    except (OSError, MemoryError):
        # transient: the caller retries (MemoryError, under the worker's address-space limit,
        # once only: then the build records it as too_large)
        raise
    except Exception as exc:      # a library bug on one shape must not stop the batch
        return fail("error", f"{type(exc).__name__}: {exc}\n{traceback.format_exc(limit=8)}")
    mf.clear_failure(folder)
    shutil.rmtree(work, ignore_errors=True)
    entry = _outcome(job, "fitted", record_key=meta["key"], sample_sha256=meta["sample_sha256"],
                     fit_seconds=fit_seconds, task_seconds=time.perf_counter() - t0,
                     resumed_from=meta.get("resumed_from"), computed_at=meta.get("computed_at"))
    mf.Manifest(out).append({**entry, "status": "done", "split": job.get("split")})
    return entry
