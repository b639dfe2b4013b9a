"""The per-shape unit of work of a dataset build, as plain functions (no Prefect here).

`process_shape(job)` runs in a worker process (tetrapipe.pipeline.workers), a Dask worker or, for
debugging, a thread: ingest -> target views -> fit (resuming from the shape's checkpoint) ->
validate -> write the record. It returns a small JSON-able outcome (paths, checksums and
timings only). Deterministic failures (ShapeError: bad input, diverged fits; and any other
exception from the library code, reason "error") are recorded in OUT/<synset>/<model>/
failure.json and returned as failed outcomes; transient ones (OSError, a dying process)
propagate so the caller can retry them.

A done record whose metrics are older than the metric code's (meta.json `metrics_version`,
tetrapipe.fitting.rescore) is re-scored from its mesh.ply instead of being refitted: the outcome is
"skipped" (the record was done and stays done, nothing is fitted) with `rescored: true`; a
re-score that fails leaves the record as it was, "skipped" with `rescore_error` set.

A job is a `ShapeJob`, a frozen dataclass: it crosses process boundaries by pickle (the
worker pool's spawned processes, Prefect's Dask runner), never as JSON, so it has no
to_dict / from_dict.

The fitting code (tetrapipe.fitting.fit, tetrapipe.fitting.record, tetrapipe.fitting.rescore, tetrapipe.pipeline.ingest) is imported
in the functions that use it: tetrapipe.flows.build imports this module in the flow process, which
with the process runner never fits, and those imports cost ~4 s there (torch, Mitsuba,
trimesh; measured). Worker processes preload them (tetrapipe.flows.build.WORKER_PRELOAD).
"""
from __future__ import annotations

import json
import os
import shutil
import time
import traceback
from dataclasses import dataclass
from pathlib import Path

from tetrapipe.flows.build_config import grid_for, make_config
from tetrapipe.pipeline import manifest as mf
from tetrapipe.pipeline.errors import ShapeError
from tetrapipe.pipeline.shapenet import ShapeRecord
from tetrapipe.pipeline.workers import worker_info

FIT_LOG = "fit.log"


@dataclass(frozen=True)
class ShapeJob:
    """One shape of a build, with what a worker needs to fit it and to check that it runs
    the flow's code (config_hash, grid_hash)."""

    out: str                     # the build's output folder (absolute)
    synset: str
    model_id: str
    path: str | None             # the mesh; None: a model folder without one
    split: str | None
    record: dict                 # ShapeRecord.to_dict() of the discovered shape
    preset: str
    overrides: dict              # FitConfig keyword overrides of the preset
    config_hash: str
    grid_hash: str
    num_vertices: int
    grid_file: str | None = None     # the dataset's copy of a --grid file
    boundary: str = "cube"           # the generated grid's boundary

    @property
    def key(self) -> str:
        """The shape's key, synset/model_id."""
        return f"{self.synset}/{self.model_id}"

    @property
    def folder(self) -> Path:
        """The shape's record folder."""
        return mf.record_folder(self.out, self.synset, self.model_id)

    @property
    def work(self) -> Path:
        """The shape's work folder (checkpoints, target views)."""
        return mf.work_folder(self.out, self.synset, self.model_id)

    def done_key(self) -> str | None:
        """The record key when the shape's record is done for these inputs, else None."""
        return mf.is_done(self.folder, self.path, self.config_hash, self.grid_hash,
                          self.num_vertices)


def _outcome(job: ShapeJob, status: str, **kw) -> dict:
    out = {"synset": job.synset, "model_id": job.model_id, "status": status,
           "folder": str(job.folder),
           "reason": None, "message": None, "record_key": None, "sample_sha256": None,
           "fit_seconds": None, "task_seconds": None, "resumed_from": None,
           "worker": worker_info(), "transient": False, "rescored": False}
    out.update(kw)
    return out


def skip_if_done(job: ShapeJob, rescore: bool = True) -> dict | None:
    """The 'skipped' outcome when the shape's record is already done, else None.

    A done record with older metrics is re-scored here first (outcome `rescored: true`);
    with rescore=False it is not, and None is returned: the caller hands the job on to
    process_shape (in a worker process), which re-scores it."""
    folder = job.folder
    key = job.done_key()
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
    from tetrapipe.fitting.rescore import needs_rescore  # torch: see the module docstring

    return needs_rescore(meta)


def _read_meta(folder: Path) -> dict | None:
    try:
        meta = json.loads((folder / "meta.json").read_text())
    except (OSError, ValueError):
        return None
    return meta if isinstance(meta, dict) else None


def _rescore(job: ShapeJob, folder: Path, key: str, meta: dict) -> dict:
    """Re-score a done record (no refit); the record stays done either way."""
    from tetrapipe.fitting.rescore import (  # see the module docstring
        metrics_version,
        rescore_record,
    )

    t0 = time.perf_counter()
    old = metrics_version(meta)
    try:
        grid = grid_for(int(meta["grid"]["resolution"]), job.grid_file, job.boundary)
        new = rescore_record(folder, shape=_load(job), grid=grid)
    except Exception as exc:      # the record is still done: keep it, say why, go on
        return _outcome(job, "skipped", record_key=key, sample_sha256=meta.get("sample_sha256"),
                        rescore_error=f"{type(exc).__name__}: {exc}",
                        task_seconds=time.perf_counter() - t0)
    entry = _outcome(job, "skipped", record_key=key, sample_sha256=new.get("sample_sha256"),
                     rescored=True, rescored_from=old, rescored_to=new["metrics_version"],
                     task_seconds=time.perf_counter() - t0, computed_at=new.get("computed_at"))
    mf.Manifest(job.out).append({**entry, "status": "done", "split": job.split})
    return entry


def _load(job: ShapeJob):
    from tetrapipe.pipeline.ingest import load_record  # trimesh: see the module docstring

    return load_record(ShapeRecord.from_dict(job.record))


def process_shape(job: ShapeJob) -> dict:
    """Fit one shape and write its record (see the module docstring). Returns the outcome."""
    t0 = time.perf_counter()
    done = skip_if_done(job)
    if done is not None:
        return done
    out, synset, model_id = job.out, job.synset, job.model_id
    folder, work = job.folder, job.work
    cfg = make_config(job.preset, job.overrides)
    if cfg.hash() != job.config_hash:
        raise RuntimeError(f"config hash {cfg.hash()} differs from the build's "
                           f"{job.config_hash}: worker and flow run different code")
    grid = grid_for(cfg.resolution, job.grid_file, job.boundary)
    if grid.hash != job.grid_hash:
        raise RuntimeError(f"grid hash {grid.hash} differs from the build's {job.grid_hash}")

    def fail(reason: str, message: str) -> dict:
        mf.write_failure(folder, synset=synset, model_id=model_id, reason=reason,
                         message=message, source=job.path, config_hash=job.config_hash,
                         grid_hash=job.grid_hash)
        entry = _outcome(job, "failed", reason=reason, message=message,
                         task_seconds=time.perf_counter() - t0)
        mf.Manifest(out).append({**entry, "status": "failed"})
        return entry

    work.mkdir(parents=True, exist_ok=True)
    try:
        from tetrapipe.fitting.fit import fit_shape  # see the module docstring
        from tetrapipe.fitting.record import write_fit_record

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
    mf.Manifest(out).append({**entry, "status": "done", "split": job.split})
    return entry
