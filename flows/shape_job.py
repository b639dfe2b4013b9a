"""The per-shape unit of work of a dataset build, as plain functions (no Prefect here).

`process_shape(job)` runs in a worker process (tetrapipe.pipeline.workers), a Dask worker or, for
debugging, a thread: ingest -> target views -> fit (resuming from the shape's checkpoint) ->
validate -> write the record. It returns a small outcome (flows.outcomes.Outcome as a dict:
paths, checksums and timings only). Deterministic failures (ShapeError: bad input, diverged
fits; and any other exception from the library code, reason "error") are returned as failed
outcomes, which the flow records in OUT/<synset>/<model>/failure.json and the manifest (the
worker writes the record only); transient ones (OSError, a dying process) propagate so the
caller can retry them.

What a shape needs is decided once, in the flow (ShapeJob.decide), and carried by its job
(`todo`): the worker does not ask again. A done record whose metrics are older than the
metric code's (meta.json `metrics_version`, pipeline.surface_metrics.needs_rescore) is
re-scored from its mesh.ply instead of being refitted (todo RESCORE): the outcome is
"skipped" (the record was done and stays done, nothing is fitted) with `rescored: true`; a
re-score that fails leaves the record as it was, "skipped" with `rescore_error` set.

A job is a `ShapeJob`, a frozen dataclass: it crosses process boundaries by pickle (the
worker pool's spawned processes, Prefect's Dask runner), never as JSON, so it has no
to_dict / from_dict.

The fitting code (tetrapipe.fitting.fit, tetrapipe.fitting.record, tetrapipe.fitting.rescore, tetrapipe.pipeline.ingest) is imported
in the functions that use it: tetrapipe.flows.build imports this module in the flow process, which
with the process runner never fits, and those imports cost ~4 s there (torch, Mitsuba,
trimesh; measured). Worker processes preload them (tetrapipe.flows.scheduling.WORKER_PRELOAD).
"""
from __future__ import annotations

import logging
import os
import shutil
import time
import traceback
from collections import deque
from dataclasses import dataclass, replace
from pathlib import Path

from tetrapipe.flows.build_config import grid_for, make_config
from tetrapipe.flows.outcomes import Outcome
from tetrapipe.pipeline import manifest as mf
from tetrapipe.pipeline import store
from tetrapipe.pipeline.errors import ShapeError
from tetrapipe.pipeline.shapenet import ShapeRecord
from tetrapipe.pipeline.surface_metrics import metrics_version, needs_rescore
from tetrapipe.pipeline.workers import worker_info

FIT_LOG = "fit.log"
#: the outcome key of a shape's log lines for its task run ([[levelno, text], ...]); the task
#: replays and removes them (tetrapipe.flows.build), so they reach neither results nor manifest
LOG_KEY = "log"
#: at most this many log lines per shape reach its task run: the first LOG_HEAD and the last
#: ones, with a line saying how many were left out between (fit.log in the work folder has
#: them all while the shape is not done); each line at most LOG_LINE_CHARS
LOG_LINES, LOG_HEAD, LOG_LINE_CHARS = 200, 20, 500


#: what a build does with a shape, decided once (tetrapipe.flows.build._partition) and
#: carried by its ShapeJob: fit it (or resume its checkpoint), re-score a done record whose
#: metrics are older than the metric code's, nothing (done and current), or nothing (its
#: deterministic failure for the same inputs is on record)
FIT, RESCORE, DONE, KNOWN_FAILED = "fit", "rescore", "done", "known_failed"


@dataclass(frozen=True)
class ShapeJob:
    """One shape of a build, with what a worker needs to fit it and to check that it runs
    the flow's code (config_hash, grid_hash). The shape itself is `record` (ShapeRecord's
    to_dict: synset, model id, mesh path, split), held once."""

    out: str                     # the build's output folder (absolute)
    record: dict                 # ShapeRecord.to_dict() of the discovered shape
    preset: str
    overrides: dict              # FitConfig keyword overrides of the preset
    config_hash: str
    grid_hash: str
    num_vertices: int
    grid_file: str | None = None     # the dataset's copy of a --grid file
    boundary: str = "cube"           # the generated grid's boundary
    quality: dict | None = None      # the build's QualityGate (to_dict): the log's verdict
    todo: str = FIT                  # FIT | RESCORE | DONE | KNOWN_FAILED (see above)
    record_key: str | None = None    # the done record's key (RESCORE, DONE)
    retried: bool = False            # FIT of a deterministic failure on record (--retry-failed)
    failure: dict | None = None      # KNOWN_FAILED: its failure.json

    @property
    def synset(self) -> str:
        return self.record.get("synset") or ""

    @property
    def model_id(self) -> str:
        return self.record["model_id"]

    @property
    def path(self) -> str | None:
        """The mesh; None: a model folder without one."""
        return self.record.get("path")

    @property
    def split(self) -> str | None:
        return self.record.get("split")

    @property
    def key(self) -> str:
        """The shape's key (manifest.shape_key)."""
        return mf.shape_key(self.synset, self.model_id)

    @property
    def folder(self) -> Path:
        """The shape's record folder."""
        return mf.record_folder(self.out, self.synset, self.model_id)

    @property
    def work(self) -> Path:
        """The shape's work folder (checkpoints, target views)."""
        return mf.work_folder(self.out, self.synset, self.model_id)

    def decide(self, retry_failed: bool = False) -> "ShapeJob":
        """This job with `todo` (and `record_key`) decided from the shape's folder: the one
        done / re-score / known-failed check of a shape in a build."""
        key = mf.is_done(self.folder, self.path, self.config_hash, self.grid_hash,
                         self.num_vertices)
        if key is not None:
            meta = _read_meta(self.folder)
            todo = RESCORE if meta is not None and needs_rescore(meta) else DONE
            return replace(self, todo=todo, record_key=key)
        failure = mf.read_failure(self.folder)
        repeat = (failure is not None and not failure.get("transient")
                  and mf.failure_applies(failure, self.path, self.config_hash, self.grid_hash))
        if repeat and not retry_failed:
            return replace(self, todo=KNOWN_FAILED, failure=failure)
        return replace(self, todo=FIT, retried=repeat)


class FitLog:
    """A shape's log: each line is appended to its work folder's fit.log (flushed: a killed
    worker loses nothing written) and kept, bounded (LOG_LINES), for the task run that a user
    opens in Prefect's UI. Callable as the fit's `log` function."""

    def __init__(self, path: Path | None = None):
        self.path = path
        self._file = None
        self.head: list[list] = []
        self.tail: deque = deque(maxlen=LOG_LINES - LOG_HEAD)
        self.dropped = 0

    def __call__(self, msg: str, level: int = logging.INFO) -> None:
        if self.path is not None:
            if self._file is None:
                self._file = open(self.path, "a")
            self._file.write(f"{time.strftime('%H:%M:%S')} {msg}\n")
            self._file.flush()
        line = [int(level), str(msg)[:LOG_LINE_CHARS]]
        if len(self.head) < LOG_HEAD:
            self.head.append(line)
            return
        if len(self.tail) == self.tail.maxlen:
            self.dropped += 1
        self.tail.append(line)

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None

    def lines(self) -> list[list]:
        """[[levelno, text], ...]: the kept lines in order, a marker where lines were dropped."""
        gap = ([[logging.INFO, f"... {self.dropped} log lines left out (fit.log has them "
                               f"while the shape is not done)"]] if self.dropped else [])
        return [*self.head, *gap, *self.tail]

    def summary(self, meta: dict, quality: dict | None) -> None:
        """The record's warnings, timings, metrics against the oracle's and the quality
        verdict under the build's gate, as log lines."""
        for w in meta.get("warnings") or []:
            self(f"warning: {w}", logging.WARNING)
        t = meta.get("timings") or {}
        if t:
            self("timings: " + ", ".join(f"{k} {v:.1f} s" for k, v in t.items()
                                         if isinstance(v, (int, float))))
        m = dict(meta.get("metrics") or {})
        oracle = m.pop("oracle", None) or {}
        shown = [f"{k} {m[k]:.4g}" + (f" (oracle {oracle[k]:.4g})"
                                      if isinstance(oracle.get(k), (int, float)) else "")
                 for k in ("chamfer_l1", "fscore_h", "fscore_half_h", "color_psnr")
                 if isinstance(m.get(k), (int, float))]
        if shown:
            self("metrics: " + ", ".join(shown))
        issues = mf.QualityGate.from_dict(quality).issues(m)
        if issues:
            self(f"quality: low ({'; '.join(issues)})", logging.WARNING)
        else:
            self("quality: ok")


def _outcome(job: ShapeJob, status: str, **kw) -> Outcome:
    return Outcome(synset=job.synset, model_id=job.model_id, status=status,
                   folder=str(job.folder), worker=worker_info(), **kw)


def _read_meta(folder: Path) -> dict | None:
    try:
        return store.read_meta(folder)
    except store.MetaError:
        return None


def _rescore(job: ShapeJob) -> Outcome:
    """Re-score a done record (no refit); the record stays done either way."""
    from tetrapipe.fitting.rescore import rescore_record  # see the module docstring

    t0 = time.perf_counter()
    folder, key = job.folder, job.record_key
    meta = _read_meta(folder) or {}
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
    return entry


def _load(job: ShapeJob):
    from tetrapipe.pipeline.ingest import load_record  # trimesh: see the module docstring

    return load_record(ShapeRecord.from_dict(job.record))


def process_shape(job: ShapeJob) -> dict:
    """Fit one shape and write its record, or re-score it (job.todo RESCORE); see the module
    docstring. Returns the Outcome as a dict (it crosses the worker / Prefect boundary)."""
    if job.todo == RESCORE:
        return _rescore(job).to_dict()
    t0 = time.perf_counter()
    cfg = make_config(job.preset, job.overrides)
    if cfg.hash() != job.config_hash:
        raise RuntimeError(f"config hash {cfg.hash()} differs from the build's "
                           f"{job.config_hash}: worker and flow run different code")
    grid = grid_for(cfg.resolution, job.grid_file, job.boundary)
    if grid.hash != job.grid_hash:
        raise RuntimeError(f"grid hash {grid.hash} differs from the build's {job.grid_hash}")
    job.work.mkdir(parents=True, exist_ok=True)
    flog = FitLog(job.work / FIT_LOG)

    def fail(reason: str, message: str) -> dict:
        flog(f"failed: {reason}: {message}", logging.ERROR)
        return _outcome(job, "failed", reason=reason, message=message,
                        task_seconds=time.perf_counter() - t0, log=flog.lines()).to_dict()

    try:
        from tetrapipe.fitting.fit import fit_shape  # see the module docstring
        from tetrapipe.fitting.record import write_fit_record

        shape = _load(job)
        for w in shape.warnings:
            flog(f"ingest: {w}", logging.WARNING)
        flog(f"fit {job.key} pid {os.getpid()}")
        t_fit = time.perf_counter()
        result = fit_shape(shape, grid, cfg, workdir=job.work, log=flog)
        fit_seconds = time.perf_counter() - t_fit
        meta = write_fit_record(job.folder, shape, grid, cfg, result)
    except ShapeError as exc:
        return fail(exc.reason, str(exc))
    except (OSError, MemoryError):
        # transient: the caller retries (MemoryError, under the worker's address-space limit,
        # once only: then the build records it as too_large)
        raise
    except Exception as exc:      # a library bug on one shape must not stop the batch
        return fail("error", f"{type(exc).__name__}: {exc}\n{traceback.format_exc(limit=8)}")
    finally:
        flog.close()
    shutil.rmtree(job.work, ignore_errors=True)
    flog.path = None                   # the work folder is gone: the rest is for the task run
    flog(f"fitted in {fit_seconds:.1f} s" + (f" (resumed from iteration {meta['resumed_from']})"
                                             if meta.get("resumed_from") is not None else ""))
    flog.summary(meta, job.quality)
    return _outcome(job, "fitted", record_key=meta["key"], sample_sha256=meta["sample_sha256"],
                    fit_seconds=fit_seconds, task_seconds=time.perf_counter() - t0,
                    resumed_from=meta.get("resumed_from"), computed_at=meta.get("computed_at"),
                    log=flog.lines()).to_dict()
