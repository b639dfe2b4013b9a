"""The `build-dataset` Prefect flow: a folder of meshes -> a validated dataset of fitted grids.

discover -> one `fit-shape` task per shape (ingest -> target views -> fit -> validate ->
write, in flows.tasks.process_shape) -> manifest -> report. The output folder is the source
of truth (pipeline.manifest): done shapes are skipped without a fit (a done record with older
metrics is re-scored from its mesh.ply in a worker, fitting.rescore: still "skipped", counted
in the summary's "rescored"), interrupted fits resume from their checkpoint, failures are
recorded per shape and never stop the batch.

Runners (`runner`):
- "process" (default): the tasks run in a ThreadPoolTaskRunner of `workers` threads, each
  handing its shape to a pipeline.workers.WorkerPool of `workers` long-lived one-core
  processes. A process that dies is replaced and its task retried (transient).
- "thread": the fit runs in the task threads themselves (debugging; one process).
- "dask": prefect-dask's DaskTaskRunner, on the cluster at `dask_address` or a local
  cluster of `workers` processes with one thread each.

Caching: the task's cache key is a hash of the record key when the shape's record is done
and its metrics are current (else no key), so Prefect's result cache (JSON outcomes: paths,
checksums, timings) sits on top of the on-disk check and can never claim a shape the folder
does not hold, nor skip a re-score.
"""
from __future__ import annotations

import hashlib
import importlib
import os
import queue
import shutil
import signal
import socket
import sys
import threading
import time
from contextlib import contextmanager
from functools import partial
from pathlib import Path
from typing import Callable, Iterator

from prefect import Flow, get_run_logger, task
from prefect.artifacts import (create_link_artifact, create_markdown_artifact,
                               create_progress_artifact, create_table_artifact,
                               update_progress_artifact)
from prefect.task_runners import ThreadPoolTaskRunner
from prefect.tasks import exponential_backoff

from flows.artifacts import safe_artifact
from flows.presets import FIT_PRESETS
from flows.tasks import grid_for, make_config, needs_rescore_at, process_shape, skip_if_done
from pipeline import atomic, manifest as mf
from pipeline.grid import BOUNDARIES, copy_grid_file, grid_meta, resolve_grid
from pipeline.lock import BuildLock, BuildLocked
from pipeline.workers import WorkerConfig, WorkerDied, WorkerPool

FLOW_NAME = "build-dataset"
RUNNERS = ("thread", "process", "dask")
PRESETS = tuple(FIT_PRESETS)
TRANSIENT = (WorkerDied, OSError, TimeoutError, MemoryError)
#: retried at most once, then recorded as a deterministic failure (reason timeout / too_large)
RETRY_ONCE = (TimeoutError, MemoryError)
#: comma-separated host:port list of the Dask schedulers a build may use (the deployment's
#: environment sets it); a deployment run refuses any other `dask_address`
DASK_ALLOW_ENV = "TETRAPIPE_DASK_ALLOW"
#: default wall-clock limit of one shape task per preset, s (generous: about 10x the measured
#: time per shape on one CPU core: smoke seconds, toy about a minute, fast 81-360 s, paper
#: 6.8 h), scaled by (R / the preset's R)^3 for a larger --resolution
TASK_TIMEOUTS = {"oracle": 600.0, "smoke": 900.0, "toy": 3600.0, "fast": 3 * 3600.0,
                 "paper": 72 * 3600.0}
#: exit status of a build stopped by SIGTERM (128 + 15)
EXIT_TERMINATED = 143
#: exit status of a build that ended Partial: some shapes failed, at most max_failed of them
EXIT_PARTIAL = 3
#: exit status of a build that ended Failed: more than max_failed of the shapes failed, or
#: none is done
EXIT_FAILED = 4
#: name of the final flow-run state (type COMPLETED) of a build with failed shapes; its
#: event, `prefect.flow-run.Partial`, is what an automation matches
PARTIAL_STATE = "Partial"
REPORT_NAME = "report.html"
#: imported by each worker process at start-up (torch, Mitsuba, the fit), off the first shape
WORKER_PRELOAD = ("flows.tasks", "fitting.fit", "fitting.record")

__all__ = ["build_dataset", "BuildArgumentError", "BuildLocked", "validate_build_args",
           "progress_listener", "FLOW_NAME", "RUNNERS"]


class BuildArgumentError(ValueError):
    """Bad build parameters (the CLI exits 2)."""


class BuildInterrupted(BaseException):
    """The build was stopped by SIGTERM (the CLI exits EXIT_TERMINATED)."""


def check_max_failed(max_failed) -> float:
    """max_failed as a float fraction in [0, 1] (BuildArgumentError otherwise)."""
    try:
        v = float(max_failed)
    except (TypeError, ValueError):
        v = float("nan")
    if isinstance(max_failed, bool) or not 0.0 <= v <= 1.0:
        raise BuildArgumentError(f"max_failed must be a fraction in [0, 1] of the shapes, "
                                 f"got {max_failed!r}")
    return v


def check_shapes_per_task(k) -> int:
    """shapes_per_task as an int >= 1 (BuildArgumentError otherwise)."""
    if isinstance(k, bool) or not isinstance(k, (int, str)) or not str(k).strip().isdigit() \
            or int(k) < 1:
        raise BuildArgumentError(f"shapes_per_task must be an integer >= 1, got {k!r}")
    return int(k)


def build_verdict(done: int, failed: int, counted: int, max_failed: float) -> tuple[str, int, str]:
    """(final state name, exit status, why) of a build with `done` and `failed` shapes among
    `counted` (the discovered shapes less those skipped for having no mesh):
    Completed / 0 when all are done (low quality included); Failed / EXIT_FAILED when none is
    done or failed / counted > max_failed; Partial / EXIT_PARTIAL otherwise."""
    if counted > 0 and done == counted:
        return "Completed", 0, f"all {counted} shapes done"
    frac = failed / counted if counted else 0.0
    if done == 0:
        return "Failed", EXIT_FAILED, (f"no shape is done ({failed} of {counted} failed)"
                                       if counted else "no shape to build")
    if frac > max_failed:
        return "Failed", EXIT_FAILED, (f"{failed} of {counted} shapes failed ({frac:.1%}), "
                                       f"above max_failed {max_failed:.1%}")
    rest = counted - done - failed
    return PARTIAL_STATE, EXIT_PARTIAL, (f"{done} of {counted} shapes done, {failed} failed "
                                         f"({frac:.1%}, at most max_failed {max_failed:.1%})"
                                         + (f", {rest} not attempted or stale" if rest else ""))


def _final_state(summary: dict):
    """The flow run's final state for a summary: Completed, Completed named Partial, or
    Failed, each with the summary as its data (the result) and a one-line message."""
    from prefect.states import Completed, Failed

    msg = summary["state_message"]
    if summary["state"] == "Failed":
        return Failed(message=msg, data=summary)
    return Completed(name=summary["state"], message=msg, data=summary)


class _SummaryFlow(Flow):
    """The build-dataset flow. Its run ends Completed, Partial (type COMPLETED) or Failed
    (build_verdict); called as a plain function it returns the build summary in all three
    cases (a Failed build's summary too, with exit_code EXIT_FAILED), and raises what the
    flow raised (BuildArgumentError, BuildLocked, BuildInterrupted). `return_state=True`
    returns the Prefect state (its .result() is the summary)."""

    def __call__(self, *args, return_state: bool = False, wait_for=None, **kwargs):
        state = super().__call__(*args, return_state=True, wait_for=wait_for, **kwargs)
        if return_state:
            return state
        if state.is_failed():
            value = state.result(raise_on_failure=False)
            if isinstance(value, dict) and "exit_code" in value:
                return value
        return state.result()


def _deployment_run() -> bool:
    """True inside a flow run of a deployment (PREFECT__RUNTIME__DEPLOYMENT__ID mocks it,
    as for prefect.runtime.deployment)."""
    if os.environ.get("PREFECT__RUNTIME__DEPLOYMENT__ID"):
        return True
    from prefect.context import FlowRunContext

    ctx = FlowRunContext.get()
    return bool(ctx is not None and ctx.flow_run is not None and ctx.flow_run.deployment_id)


def default_task_timeout(preset: str, resolution: int | None = None) -> float:
    """The default wall-clock limit (s) of one shape task of a build (TASK_TIMEOUTS)."""
    base = TASK_TIMEOUTS.get(preset, max(TASK_TIMEOUTS.values()))
    if resolution:
        own = make_config(preset).resolution
        base *= max(1.0, (int(resolution) / own) ** 3)
    return float(base)


def _dask_key(addr: str) -> tuple[str, str, int] | None:
    """(scheme, host, port) of a scheduler address: tcp://h:p, tls://h:p or h:p (port
    8786 by default), None when unparseable."""
    from urllib.parse import urlsplit

    addr = addr.strip()
    if not addr:
        return None
    if "://" not in addr:
        addr = "tcp://" + addr
    try:
        u = urlsplit(addr)
        port = u.port or 8786
    except ValueError:
        return None
    if not u.hostname or u.path not in ("", "/"):
        return None
    return u.scheme.lower(), u.hostname.lower(), port


def dask_allow_list(value: str | None = None) -> list[str]:
    """The allowed scheduler addresses: value, else env TETRAPIPE_DASK_ALLOW."""
    value = os.environ.get(DASK_ALLOW_ENV, "") if value is None else value
    return [a.strip() for a in value.split(",") if a.strip()]


def check_dask_address(address: str | None, deployed: bool = False,
                       allow: str | None = None) -> None:
    """Refuse (BuildArgumentError) a Dask scheduler address that is not on the allow-list
    (`allow`, else env TETRAPIPE_DASK_ALLOW): a Dask scheduler runs whatever pickled code it
    is sent, so a parameter must not point a build at an arbitrary one. Without an
    allow-list, a deployment run (deployed=True) takes no address at all (a local cluster
    only); a build started from the command line takes the address its user gives."""
    if not address:
        return
    allowed = dask_allow_list(allow)
    key = _dask_key(address)
    if key is None:
        raise BuildArgumentError(f"dask_address {address!r} is not a scheduler address "
                                 "(tcp://HOST:PORT)")
    if not allowed:
        if deployed:
            raise BuildArgumentError(
                f"dask_address {address!r} refused: the deployment allows no Dask scheduler "
                f"(set {DASK_ALLOW_ENV}=host:port on its workers)")
        return
    if key not in {_dask_key(a) for a in allowed}:
        raise BuildArgumentError(f"dask_address {address!r} is not on the allow-list "
                                 f"{DASK_ALLOW_ENV}={','.join(allowed)}")


def _is_within(path: Path, root: Path) -> bool:
    return path == root or root in path.parents


def check_out_path(source, out, nested_builds: bool = True) -> None:
    """Refuse (BuildArgumentError) an OUT that overlaps SOURCE or another build's output,
    after resolving real paths: OUT inside SOURCE (discovery would pick up the build's own
    mesh.ply files), OUT containing SOURCE, and (nested_builds: checks the filesystem) OUT
    inside or around another build's output folder (the sweep of leftover temp files at
    the start of a build would delete the other build's in-flight ones)."""
    src, o = Path(source).expanduser().resolve(), Path(out).expanduser().resolve()
    if o == src:
        raise BuildArgumentError("out must differ from source")
    if _is_within(o, src):
        raise BuildArgumentError(f"out {out} is inside source {source} (real path {o}): "
                                 "discovery would read the build's own records as shapes")
    if _is_within(src, o):
        raise BuildArgumentError(f"out {out} contains source {source} (real path {src}): "
                                 "pick an output folder outside the source tree")
    if not nested_builds:
        return
    from pipeline.lock import LOCK_NAME, read_lock

    def is_build(folder: Path, files=None) -> bool:
        # build.json, or a build lock in its JSON form (a bare ".lock" is anybody's)
        has = (lambda n: n in files) if files is not None else (lambda n: (folder / n).is_file())
        return has(mf.BUILD_INFO_NAME) or (has(LOCK_NAME) and read_lock(folder) is not None)

    for parent in o.parents:
        if is_build(parent):
            raise BuildArgumentError(f"out {out} is inside another build's output {parent}: "
                                     "builds must not nest")
    if o.is_dir():
        for folder, _dirs, files in os.walk(o):
            if folder != str(o) and is_build(Path(folder), set(files)):
                raise BuildArgumentError(f"out {out} contains another build's output "
                                         f"{folder}: builds must not nest")


def check_out_writable(out) -> None:
    """Refuse (BuildArgumentError) an OUT the build could not create or write: checked
    before anything starts (no Prefect server, no lock), so the error is a message."""
    o = Path(out).expanduser().absolute()
    probe = o
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    if not probe.is_dir():
        raise BuildArgumentError(f"out {out}: {probe} is not a folder")
    if not os.access(probe, os.W_OK | os.X_OK):
        what = f"out {out} is not writable" if probe == o else \
            f"out {out} cannot be created: {probe} is not writable"
        raise BuildArgumentError(what)


# ------------------------------------------------------------------------- arguments
def validate_build_args(source, out, resolution=None, preset="toy", split_csv=None, split=None,
                        limit=None, workers=1, runner="process", dask_address=None,
                        quality=None, seed=None, *, task_timeout=None, worker_memory_mb=None,
                        deployed=False, grid=None, boundary="cube") -> tuple[dict, "mf.QualityGate"]:
    """Check a build's parameters; returns (FitConfig overrides, quality gate).

    grid: an external grid file; its R becomes the resolution (a different `resolution`
    is refused). boundary: "cube" (default) or "quartet" (make_grid's Quartet cube, the
    vertex set of TetraDiffusion's grid files; not with `grid`).

    deployed: the build runs from a deployment (a dask_address must be on the allow-list,
    check_dask_address). Raises BuildArgumentError with a message naming the bad parameter.
    """
    if not Path(source).is_dir():
        raise BuildArgumentError(f"source {source} is not a folder")
    if Path(out).exists() and not Path(out).is_dir():
        raise BuildArgumentError(f"out {out} exists and is not a folder")
    check_out_path(source, out)
    check_out_writable(out)
    if preset not in PRESETS:
        raise BuildArgumentError(f"unknown preset {preset!r} ({', '.join(PRESETS)})")
    if resolution is not None and (resolution < 4 or resolution % 4):
        raise BuildArgumentError(f"resolution must be a positive multiple of 4, got {resolution}")
    if runner not in RUNNERS:
        raise BuildArgumentError(f"unknown runner {runner!r} ({', '.join(RUNNERS)})")
    if workers < 1:
        raise BuildArgumentError(f"workers must be >= 1, got {workers}")
    if limit is not None and limit < 1:
        raise BuildArgumentError(f"limit must be >= 1, got {limit}")
    if dask_address and runner != "dask":
        raise BuildArgumentError("--dask-address needs --runner dask")
    check_dask_address(dask_address, deployed=deployed)
    if task_timeout is not None and not (task_timeout >= 0):
        raise BuildArgumentError(f"task timeout must be >= 0 s (0: no limit), got {task_timeout}")
    if worker_memory_mb is not None and not (worker_memory_mb >= 0):
        raise BuildArgumentError(f"worker memory must be >= 0 MiB (0: no limit), got "
                                 f"{worker_memory_mb}")
    if split is not None and split_csv is None:
        raise BuildArgumentError("--split needs --split-csv")
    if split_csv is not None and not Path(split_csv).is_file():
        raise BuildArgumentError(f"split CSV {split_csv} not found")
    try:
        gate = mf.QualityGate.parse(quality) if quality else mf.QualityGate()
    except ValueError as exc:
        raise BuildArgumentError(str(exc)) from None
    overrides = {}
    if resolution is not None:
        overrides["resolution"] = int(resolution)
    if boundary not in BOUNDARIES:
        raise BuildArgumentError(f"unknown boundary {boundary!r} ({', '.join(BOUNDARIES)})")
    if grid is not None:
        try:
            overrides["resolution"] = resolve_grid(resolution, grid, boundary=boundary).resolution
        except ValueError as exc:
            raise BuildArgumentError(f"grid: {exc}") from None
    if seed is not None:
        overrides["seed"] = int(seed)
    return overrides, gate


# ------------------------------------------------------------------------- progress hooks
_LISTENERS: list[Callable[[dict], None]] = []


@contextmanager
def progress_listener(fn: Callable[[dict], None]) -> Iterator[None]:
    """Call fn(event) as the build goes: {"event": "start"|"shape"|"done"|"end", "total",
    "completed", "outcome" (per shape), "counts"}. The CLI's progress bar uses it."""
    _LISTENERS.append(fn)
    try:
        yield
    finally:
        _LISTENERS.remove(fn)


def _emit(event: dict) -> None:
    for fn in list(_LISTENERS):
        try:
            fn(event)
        except Exception:  # a broken progress display must not break the build
            pass


# ------------------------------------------------------------------------- the task
_POOLS: dict[str, WorkerPool] = {}      # pool id -> a running build's worker pool (process runner)
#: set while a build of this process is stopping (SIGTERM): nothing is retried
_INTERRUPTED = threading.Event()


def _set_interrupted(on: bool = True) -> None:
    """Set or clear _INTERRUPTED. The flow calls this instead of naming the Event: Prefect
    pickles the flow function by value for the dask runner, and an Event does not pickle."""
    _INTERRUPTED.set() if on else _INTERRUPTED.clear()


def _record_cache_key(context, inputs: dict) -> str | None:
    """Prefect cache key: a hash of the record key when the record is done and its metrics
    are current, else None (a record to re-score must reach the task body)."""
    from pipeline.surface_metrics import METRICS_VERSION

    job = inputs["job"]
    folder = mf.record_folder(job["out"], job["synset"], job["model_id"])
    key = mf.is_done(folder, job["path"], job["config_hash"], job["grid_hash"],
                     job.get("num_vertices"))
    if key is None or needs_rescore_at(folder):
        return None
    # used as a file name by Prefect's result storage: hash it (paths hold slashes)
    return hashlib.sha256(f"tetrapipe-record\0{key}\0{folder.resolve()}\0metrics-v"
                          f"{METRICS_VERSION}".encode()).hexdigest()


def _retry_once(exc: BaseException) -> bool:
    """A cause retried once only: a timeout, MemoryError, or a worker death that looks like
    memory exhaustion (SIGKILL: the OOM killer; SIGABRT: a C++ allocation failure)."""
    return isinstance(exc, RETRY_ONCE) or (isinstance(exc, WorkerDied) and exc.out_of_memory)


def _retry_transient(task, task_run, state) -> bool:
    """Retry only transient errors (dead worker, I/O; a timeout or an out-of-memory death
    once only); anything else fails at once. Nothing is retried while the build stops."""
    if _INTERRUPTED.is_set():
        return False
    try:
        state.result()
    except TRANSIENT as exc:
        if _retry_once(exc):
            return (getattr(task_run, "run_count", 1) or 1) <= 1
        return True
    except BaseException:
        return False
    return False


@task(name="fit-shape", task_run_name="fit {job[synset]}/{job[model_id]}", retries=3,
      retry_delay_seconds=exponential_backoff(backoff_factor=1),
      retry_condition_fn=_retry_transient, cache_key_fn=_record_cache_key,
      result_serializer="json", persist_result=True)
def fit_shape_task(job: dict, runner: str = "process", pool_id: str | None = None,
                   timeout: float | None = None) -> dict:
    """One shape: skip when done, else fit it (or re-score a done record with older
    metrics) where the runner says (see module docstring). timeout: the wall-clock limit
    of the worker's call, s (process runner: the worker is killed past it; None/0: none)."""
    return _fit_one(job, runner, pool_id, timeout)


def _fit_one(job: dict, runner: str, pool_id: str | None, timeout: float | None) -> dict:
    done = skip_if_done(job, rescore=False)
    if done is not None:
        return done
    if runner == "process":
        pool = _POOLS.get(pool_id or "")
        if pool is None:
            raise RuntimeError(f"no worker pool {pool_id!r} in this process")
        return pool.run(process_shape, job, timeout=timeout or None)
    return process_shape(job)


#: the status of a fit-shapes outcome whose shape raised (a transient error, a dead or killed
#: worker): the flow runs that shape again as a fit-shape task, with its retries
RETRY_ALONE = "retry-alone"


@task(name="fit-shapes", task_run_name="fit {n} shapes from {first}", retries=0,
      result_serializer="json", persist_result=False)
def fit_shapes_task(jobs: list[dict], n: int, first: str, runner: str = "process",
                    pool_id: str | None = None, timeout: float | None = None) -> list[dict]:
    """Several shapes in one task run (`--shapes-per-task`): each as fit-shape would, one
    after the other (each with its own worker call and timeout). A shape whose fit raises is
    returned as {"status": RETRY_ALONE, "error": ...}: the flow hands it to a fit-shape task
    of its own, so its retries and final failure follow the one-shape rules and the other
    shapes of the chunk are not run again. n / first: for the task-run name."""
    out = []
    for job in jobs:
        if _INTERRUPTED.is_set():
            raise BuildInterrupted("build stopped")
        try:
            out.append(_fit_one(job, runner, pool_id, timeout))
        except Exception as exc:
            out.append({"status": RETRY_ALONE, "synset": job["synset"],
                        "model_id": job["model_id"], "error": f"{type(exc).__name__}: {exc}"})
    return out


# ------------------------------------------------------------------------- runners
@contextmanager
def _task_runner(runner: str, workers: int, dask_address: str | None, pool_id: str,
                 to_fit: int | None = None, memory_limit_mb: int | None = None):
    """The task runner of a build (+ its worker pool for the process runner). to_fit: how
    many shapes are known to need a fit: the pool gets no more processes than that and
    starts them at once only when there is work (a rerun of a done dataset spawns none).
    memory_limit_mb: each worker's address-space limit (None: the default, 0: none). When
    the build is stopped (an exception, SIGTERM's included) the workers are killed, not
    waited for: their shapes are simply not done (a rerun resumes them)."""
    if runner == "dask":
        from prefect_dask import DaskTaskRunner

        if dask_address:
            tr = DaskTaskRunner(address=dask_address)
        else:
            # Workers must report to this flow's API; without PREFECT_API_URL (ephemeral
            # mode) each worker process would otherwise start a server of its own.
            from prefect.client.orchestration import get_client

            env = {"PREFECT_API_URL": str(get_client(sync_client=True).api_url).rstrip("/")}
            tr = DaskTaskRunner(cluster_kwargs={"n_workers": workers, "threads_per_worker": 1,
                                                "processes": True, "dashboard_address": None,
                                                "env": env})
        with tr:
            yield tr
        return
    with ThreadPoolTaskRunner(max_workers=workers) as tr:
        if runner != "process":
            if to_fit is None or to_fit > 0:
                # the fits run in this process's threads: import what they use once, here;
                # two threads importing Mitsuba at once can see it half-initialised
                # ("module 'mitsuba' has no attribute 'variant'")
                for name in (*WORKER_PRELOAD, "mitsuba"):
                    importlib.import_module(name)
            yield tr
            return
        size = workers if to_fit is None else max(1, min(workers, to_fit))
        pool = WorkerPool(WorkerConfig(workers=size, preload=WORKER_PRELOAD,
                                       memory_limit_mb=memory_limit_mb))
        if to_fit is None or to_fit > 0:
            pool.start()
        _POOLS[pool_id] = pool
        try:
            yield tr
        except BaseException:
            _INTERRUPTED.set()          # no retries of the calls the kill breaks
            pool.terminate()
            raise
        finally:
            _POOLS.pop(pool_id, None)
            pool.close()


# ------------------------------------------------------------------------- the flow
def _discover(source, synsets, split_csv, split, limit, follow_symlinks=False):
    from pipeline.shapenet import discover

    try:
        return discover(source, synsets=synsets, split_csv=split_csv, split=split, limit=limit,
                        follow_symlinks=follow_symlinks)
    except (OSError, ValueError) as exc:
        raise BuildArgumentError(f"cannot discover shapes in {source}: {exc}") from None


def _job(rec, out: Path, preset: str, overrides: dict, config_hash: str, grid_hash: str,
         num_vertices: int) -> dict:
    return {"out": str(out), "synset": rec.synset, "model_id": rec.model_id,
            "path": str(rec.path) if rec.path is not None else None, "split": rec.split,
            "record": rec.to_dict(), "preset": preset,
            "overrides": dict(overrides), "config_hash": config_hash, "grid_hash": grid_hash,
            "num_vertices": num_vertices}


def _transient_reason(exc: BaseException) -> str:
    if isinstance(exc, TimeoutError):    # an OSError too: first
        return "timeout"
    if isinstance(exc, MemoryError) or (isinstance(exc, WorkerDied) and exc.out_of_memory):
        return "too_large"
    if isinstance(exc, WorkerDied):
        return "worker_died"
    if isinstance(exc, OSError):
        return "io_error"
    return "error"


def _final_failure(exc: BaseException, timeout: float | None,
                   memory_limit_mb: int | None) -> tuple[str, str, bool, int]:
    """(reason, message, transient, attempts) of a task whose retries ran out. A timeout
    and an out-of-memory death were retried once and are recorded as deterministic for
    these inputs (the next build does not retry them; --retry-failed does)."""
    reason, msg = _transient_reason(exc), f"{type(exc).__name__}: {exc}"
    if reason == "timeout":
        limit = f"{timeout:g} s" if timeout else "its"
        return (reason, f"ran past the {limit} limit twice (--task-timeout; retried by "
                        f"--retry-failed): {msg}", False, 2)
    if reason == "too_large":
        lim = f"{memory_limit_mb} MiB" if memory_limit_mb else "the machine's"
        return (reason, f"out of memory twice under {lim} worker memory limit "
                        f"(--worker-memory; retried by --retry-failed): {msg}", False, 2)
    return reason, msg, True, 1 + fit_shape_task.retries


#: rows of the per-shape metrics table artifact: beyond this the artifact (one API request,
#: one DB row) holds the failed, stale and low-quality shapes first; report.html has them all
METRICS_TABLE_ROWS = 2000


def _metrics_table(states: list[mf.ShapeState], limit: int = METRICS_TABLE_ROWS) -> list[dict]:
    cols = ("fscore_h", "fscore_half_h", "chamfer_l1", "normal_consistency", "silhouette_iou",
            "color_psnr")
    rows = []
    if len(states) > limit:
        states = sorted(states, key=lambda st: (st.status == "done" and not st.low_quality,
                                                st.key))[:limit]
    for st in states:
        row = {"shape": st.key, "status": st.status, "low_quality": st.low_quality,
               "reason": st.reason or "", "fit_seconds": round(st.fit_seconds or 0.0, 2)}
        for c in cols:
            v = st.metrics.get(c)
            row[c] = round(v, 4) if isinstance(v, (int, float)) else None
        rows.append(row)
    return rows


#: failed shapes listed in the markdown summary (the rest are counted; the report has all)
MARKDOWN_FAILED_ROWS = 50


def _summary_markdown(summary: dict, states: list[mf.ShapeState], report: Path) -> str:
    from flows.artifacts import md_code, md_escape   # names and messages as literal text

    lines = [f"# Dataset build: {md_escape(summary['out'])}", "",
             f"- source: {md_code(summary['source'])}", f"- config: preset {md_code(summary['preset'])}, "
             f"hash `{summary['config_hash']}`, grid R={summary['resolution']} `{summary['grid_hash'][:12]}`",
             f"- shapes: {summary['shapes']} (done {summary['done']}, of which low quality "
             f"{summary['low_quality']}; failed {summary['failed']}; skipped (no mesh) "
             f"{summary.get('skipped_no_mesh', 0)}; stale {summary['stale']}; "
             f"pending {summary['pending']})",
             f"- final state: **{summary.get('state', '?')}** (exit {summary['exit_code']}): "
             f"{md_escape(summary.get('state_message', ''))}",
             f"- this run: fitted {summary['fitted']}, skipped (already done) {summary['skipped']} "
             f"(of which re-scored, no refit: {summary['rescored']}), "
             f"failed {summary['failed_now']}, in {summary['seconds']:.1f} s",
             f"- report: {md_code(report)}", ""]
    from flows.report import synset_table_markdown

    lines += ["## Per synset", "", synset_table_markdown(states), ""]
    failed = [st for st in states if st.status == "failed"]
    if failed:
        lines += ["| failed shape | reason | message |", "|---|---|---|"]
        lines += [f"| {md_escape(st.key)} | {md_escape(st.reason)} | "
                  f"{md_escape((st.message or '').splitlines()[0][:120] if st.message else '')} |"
                  for st in failed[:MARKDOWN_FAILED_ROWS]]
        if len(failed) > MARKDOWN_FAILED_ROWS:
            lines += ["", f"... and {len(failed) - MARKDOWN_FAILED_ROWS} more failed shapes "
                          f"(report.html groups them all by reason)"]
    return "\n".join(lines) + "\n"


def _prune_work(out: Path) -> None:
    """Remove empty folders left under OUT/.work (failed shapes keep theirs, for debugging)."""
    work = out / mf.WORK_DIR
    if not work.is_dir():
        return
    for d in sorted((p for p in work.rglob("*") if p.is_dir()), key=lambda p: -len(p.parts)):
        try:
            d.rmdir()
        except OSError:
            pass
    try:
        work.rmdir()
    except OSError:
        pass


def _failure_outcome(job: dict, reason: str, message: str, transient: bool = False) -> dict:
    return {"synset": job["synset"], "model_id": job["model_id"], "status": "failed",
            "reason": reason, "message": message, "transient": transient}


def _partition(jobs: list[dict], out: Path, config_hash: str, grid_hash: str, nv: int,
               retry_failed: bool) -> tuple[list[dict], list[dict], int, int]:
    """(jobs to run, outcomes of shapes whose deterministic failure for the same inputs is
    on record: not retried unless retry_failed, how many of the jobs to run need a worker:
    a fit, or a re-score of a done record with older metrics, how many shapes are done and
    current). Done shapes with current metrics get no task run at all: a task run costs
    ~20-50 ms of Prefect bookkeeping even when its cache answers, 20+ minutes for a no-op
    rerun of 50,000 shapes; they are counted as skipped."""
    todo, known, to_fit, done = [], [], 0, 0
    for job in jobs:
        folder = mf.record_folder(out, job["synset"], job["model_id"])
        if mf.is_done(folder, job["path"], config_hash, grid_hash, nv) is not None:
            if needs_rescore_at(folder):      # re-scored in a worker (still "skipped")
                todo.append(job)
                to_fit += 1
            else:
                done += 1
            # a fit killed between writing its record and removing its work folder leaves
            # checkpoints of a finished shape: nothing will resume them
            work = mf.work_folder(out, job["synset"], job["model_id"])
            if os.path.isdir(work):
                shutil.rmtree(work, ignore_errors=True)
            continue
        failure = mf.read_failure(folder)
        repeat = (failure is not None and not failure.get("transient")
                  and mf.failure_applies(failure, job["path"], config_hash, grid_hash))
        if repeat and retry_failed:
            # start over: resuming the checkpoint of a diverged fit would diverge again
            shutil.rmtree(mf.work_folder(out, job["synset"], job["model_id"]), ignore_errors=True)
        if repeat and not retry_failed:
            known.append(_failure_outcome(job, failure.get("reason"),
                                          f"failed before with the same inputs (not retried): "
                                          f"{failure.get('message')}"))
        else:
            todo.append(job)
            to_fit += 1
    return todo, known, to_fit, done


class _Progress:
    """Counts outcomes; feeds the progress artifact, the listeners and the flow log.

    Holds counts only, no list of outcomes (the records on disk are the results), so the
    flow's memory stays flat in the number of shapes; the progress artifact is updated at
    most once per percent or every 10 s, not once per shape (50,000 API calls)."""

    def __init__(self, total: int, out: Path):
        self.total, self.completed = total, 0
        self._shown, self._shown_at = -1.0, 0.0
        self.counts = {"fitted": 0, "skipped": 0, "failed": 0, "rescored": 0}
        self.task_runs = 0
        self.artifact = safe_artifact(create_progress_artifact, progress=0.0,
                                       key="build-progress",
                                       description=f"shapes finished of {total} in {out}")
        _emit({"event": "start", "total": total, "completed": 0, "counts": dict(self.counts)})

    def add_done(self, n: int) -> None:
        """n shapes found done and current (no task run): counted as skipped at once."""
        if n <= 0:
            return
        self.counts["skipped"] += n
        self.completed += n
        get_run_logger().info(f"{n} shapes already done (records current): skipped")
        self._update(force=True)
        _emit({"event": "done", "total": self.total, "completed": self.completed,
               "counts": dict(self.counts)})

    def _update(self, force: bool = False) -> None:
        pct = 100.0 * self.completed / max(self.total, 1)
        now = time.monotonic()
        if self.artifact is not None and (force or pct - self._shown >= 1.0
                                          or now - self._shown_at >= 10.0
                                          or self.completed == self.total):
            safe_artifact(update_progress_artifact, self.artifact, progress=pct)
            self._shown, self._shown_at = pct, now

    def add(self, o: dict) -> None:
        log = get_run_logger()
        self.counts[o["status"]] = self.counts.get(o["status"], 0) + 1
        self.counts["rescored"] += bool(o.get("rescored"))
        self.completed += 1
        name = f"{o['synset']}/{o['model_id']}"
        if o["status"] == "failed":
            first = (o.get("message") or "").splitlines()[0] if o.get("message") else ""
            log.warning(f"{name} failed: {o.get('reason')}: {first}")
        elif o["status"] == "fitted":
            log.info(f"{name} fitted in {o.get('fit_seconds') or 0:.1f} s"
                     + (f" (resumed from iteration {o['resumed_from']})"
                        if o.get("resumed_from") is not None else ""))
        elif o.get("rescored"):
            log.info(f"{name} re-scored (metrics v{o.get('rescored_from')} -> "
                     f"v{o.get('rescored_to')}, no refit)")
        elif o.get("rescore_error"):
            log.warning(f"{name}: done, but re-scoring its older metrics failed (kept as they "
                        f"were): {o['rescore_error']}")
        self._update()
        _emit({"event": "shape", "total": self.total, "completed": self.completed,
               "outcome": o, "counts": dict(self.counts)})


def _run_jobs(todo: list[dict], progress: _Progress, *, out: Path, runner: str, workers: int,
              dask_address: str | None, fail_fast: bool, config_hash: str,
              grid_hash: str, to_fit: int | None = None, timeout: float | None = None,
              memory_limit_mb: int | None = None, shapes_per_task: int = 1) -> bool:
    """Run the shapes as tasks, at most 2 x workers task runs in flight; returns True when
    fail_fast stopped the batch. shapes_per_task 1: a fit-shape task per shape; K > 1: a
    fit-shapes task per K shapes (K times fewer task runs, so less Prefect bookkeeping per
    shape), whose shapes that raised run again alone as fit-shape tasks. Tasks whose retries
    ran out are recorded as failures (transient, or for a timeout / out-of-memory death
    deterministic: _final_failure). progress.task_runs counts the task runs submitted."""
    pool_id = f"{os.getpid()}-{id(todo)}"
    stop = fail_fast and progress.counts["failed"] > 0
    k = check_shapes_per_task(shapes_per_task)
    fit_task, chunk_task = fit_shape_task, fit_shapes_task
    if timeout and runner == "thread":
        # no worker process to kill here: Prefect's own task timeout (best effort). Not for
        # dask: a task copy made by with_options does not pickle; a Dask worker enforces no
        # limit (its own --lifetime / memory limits apply)
        fit_task = fit_shape_task.with_options(timeout_seconds=timeout)
        chunk_task = fit_shapes_task.with_options(timeout_seconds=timeout * k)
    with _task_runner(runner, workers, dask_address, pool_id, to_fit, memory_limit_mb) as tr:
        done_q: queue.Queue = queue.Queue()
        chunks = iter([todo[i:i + k] for i in range(0, len(todo), k)] if k > 1 else [])
        singles = iter(todo) if k == 1 else iter(())
        alone: list[dict] = []                 # shapes of a chunk that raised
        inflight: dict = {}

        def submit(job=None, chunk=None) -> None:
            if chunk is not None:
                fut = tr.submit(chunk_task, {"jobs": chunk, "n": len(chunk),
                                             "first": f"{chunk[0]['synset']}/{chunk[0]['model_id']}",
                                             "runner": runner, "pool_id": pool_id,
                                             "timeout": timeout})
            else:
                fut = tr.submit(fit_task, {"job": job, "runner": runner, "pool_id": pool_id,
                                           "timeout": timeout})
            progress.task_runs += 1
            inflight[fut] = (job, chunk)
            fut.add_done_callback(done_q.put)

        def submit_next() -> bool:
            if alone:
                submit(job=alone.pop(0))
                return True
            chunk = next(chunks, None)
            if chunk is not None:
                submit(chunk=chunk)
                return True
            job = next(singles, None)
            if job is None:
                return False
            submit(job=job)
            return True

        def failed(job: dict, exc: BaseException) -> dict:
            reason, msg, transient, attempts = _final_failure(exc, timeout, memory_limit_mb)
            mf.write_failure(mf.record_folder(out, job["synset"], job["model_id"]),
                             synset=job["synset"], model_id=job["model_id"], reason=reason,
                             message=msg, source=job["path"], config_hash=config_hash,
                             grid_hash=grid_hash, transient=transient, attempts=attempts)
            return _failure_outcome(job, reason, msg, transient=transient)

        while not stop and len(inflight) < max(2 * workers, 2) and submit_next():
            pass
        while inflight:
            fut = done_q.get()
            job, chunk = inflight.pop(fut)
            try:
                res = fut.result()
            except BaseException as exc:       # retries exhausted, or not retryable
                if _INTERRUPTED.is_set():
                    raise BuildInterrupted("build stopped") from None
                if chunk is not None:          # the chunk task itself died: each shape alone
                    alone.extend(chunk)
                    res = []
                else:
                    res = failed(job, exc)
            outcomes = res if chunk is not None else [res]
            for o in outcomes:
                if o.get("status") == RETRY_ALONE:
                    alone.append(next(j for j in chunk if j["synset"] == o["synset"]
                                      and j["model_id"] == o["model_id"]))
                    continue
                progress.add(o)
                stop = stop or (fail_fast and o["status"] == "failed")
            while not stop and len(inflight) < max(2 * workers, 2) and submit_next():
                pass
    return stop


def _finish(out: Path, records, info: dict, gate: mf.QualityGate, progress: _Progress,
            stopped: bool, seconds: float, max_failed: float = 1.0) -> dict:
    """Classify every shape from the folder, rebuild the manifest, write the report,
    the artifacts and build.json; returns the summary, whose "state" / "exit_code" are
    build_verdict's (a model folder without its mesh is skipped_no_mesh, not failed)."""
    config_hash, grid_hash, nv = info["config_hash"], info["grid_hash"], info["num_vertices"]
    states = [mf.classify(out, r.synset, r.model_id, r.path, config_hash=config_hash,
                          grid_hash=grid_hash, num_vertices=nv, gate=gate, split=r.split)
              for r in records]
    every = mf.rebuild_manifest(out, states, config_hash=config_hash, grid_hash=grid_hash,
                                num_vertices=nv, gate=gate)
    scache = mf.active_stat_cache()
    if scache is not None:               # memoised classifications of shapes no longer here
        scache.prune_states({st.key for st in every})
    _prune_work(out)
    doc = mf.summarize(states)
    from prefect.runtime import flow_run

    summary = {k: doc[k] for k in ("done", "failed", "stale", "pending", "low_quality")}
    no_mesh = doc["skipped_no_mesh"]           # already out of doc["failed"]
    counted = len(records) - no_mesh
    state, exit_code, why = build_verdict(summary["done"], summary["failed"], counted, max_failed)
    summary.update(shapes=len(records), fitted=progress.counts["fitted"],
                   skipped=progress.counts["skipped"], rescored=progress.counts["rescored"],
                   task_runs=progress.task_runs,
                   failed_now=progress.counts["failed"],
                   seconds=seconds, out=str(out), source=info["source"], preset=info["preset"],
                   resolution=info["resolution"], config_hash=config_hash, grid_hash=grid_hash,
                   stopped_early=stopped, report=str(out / REPORT_NAME),
                   manifest=str(out / mf.MANIFEST_NAME),
                   skipped_no_mesh=no_mesh, max_failed=max_failed,
                   failed_fraction=summary["failed"] / counted if counted else 0.0,
                   state=state, exit_code=exit_code,
                   state_message=why + (f"; {no_mesh} skipped (no mesh)" if no_mesh else ""),
                   flow_run_id=str(flow_run.id) if flow_run.id else None)
    from flows.report import write_report

    write_report(out, doc, info={**info, "summary": summary})
    safe_artifact(create_table_artifact, table=_metrics_table(states), key="build-metrics",
                   description=f"per-shape metrics of {out}" + (
                       f" ({METRICS_TABLE_ROWS} of {len(states)} shapes: failed, stale and "
                       f"low quality first; report.html has all)"
                       if len(states) > METRICS_TABLE_ROWS else ""))
    safe_artifact(create_markdown_artifact, _summary_markdown(summary, states, out / REPORT_NAME),
                   key="build-summary", description=f"build summary of {out}")
    safe_artifact(create_link_artifact, link=(out / REPORT_NAME).resolve().as_uri(),
                  link_text=REPORT_NAME, key="build-report", description=f"dataset report of {out}")
    mf.write_build_info(out, {**info, "state": "finished", "finished_at": mf.now_iso(),
                              "summary": summary})
    _emit({"event": "end", "total": len(records), "completed": progress.completed,
           "counts": dict(progress.counts), "summary": summary})
    return summary


@partial(_SummaryFlow, name=FLOW_NAME, log_prints=True)
def build_dataset(source: str, out: str, resolution: int | None = None, preset: str = "toy",
                  synsets: list[str] | None = None, split_csv: str | None = None,
                  split: str | None = None, limit: int | None = None, workers: int = 1,
                  runner: str = "process", dask_address: str | None = None,
                  fail_fast: bool = False, retry_failed: bool = False,
                  quality: list[str] | None = None, seed: int | None = None,
                  task_timeout: float | None = None,
                  worker_memory_mb: int | None = None, grid: str | None = None,
                  boundary: str = "cube", verify: bool = False,
                  follow_symlinks: bool = False, max_failed: float = 1.0,
                  shapes_per_task: int = 1) -> dict:
    """Build (or resume) the dataset of `source` in `out`; returns the build summary.

    Parameters carry the CLI options' names. quality: thresholds "metric>=value" /
    "metric<=value" (default fscore_h>=0.9) for the low_quality flag; retry_failed: also
    retry shapes whose recorded failure was deterministic; seed: the fit's seed;
    task_timeout: wall-clock limit of one shape task, s (None: default_task_timeout of the
    preset, 0: none; past it the worker is killed, retried once, then reason "timeout");
    worker_memory_mb: each worker's address-space limit, MiB (None: 3/4 of physical
    memory, 0: none; an out-of-memory death is retried once, then reason "too_large");
    dask_address: must be on TETRAPIPE_DASK_ALLOW in a deployment run; grid: fit on this grid
    file (Quartet / TetraDiffusion / nvdiffrec .npz) instead of the generated A15 grid, its R
    and vertex order kept (copied to OUT/grid.npz; its hash is part of every record key);
    boundary: the generated grid's, "cube" or "quartet" (see validate_build_args); verify:
    re-hash every source file and re-validate every record in full, ignoring the stat cache
    (OUT/.statcache.json, pipeline.statcache; by default a file whose size, mtime, ctime
    and inode are unchanged is not read again); follow_symlinks: read through symlinks that
    lead outside SOURCE (default: such shapes fail with reason outside_source); max_failed:
    the largest fraction of failed shapes (of those with a mesh) that still ends Partial;
    shapes_per_task: shapes per task run (default 1; K > 1 cuts the task runs K-fold, for
    presets of seconds per shape such as oracle: see _run_jobs).
    The flow run's final state (build_verdict): Completed when every shape is done (low
    quality included); Completed named "Partial" (event prefect.flow-run.Partial) when some
    failed, at most max_failed of them; Failed when more failed, or none is done. A model
    folder without its mesh (reason missing_mesh) is skipped: "skipped_no_mesh", not failed.
    Called as a function it returns the summary whatever the state (return_state=True: the
    state, whose result is the summary).
    The summary: {"done", "failed" (missing_mesh excluded), "stale", "pending",
    "low_quality" (status counts over the discovered shapes), "skipped_no_mesh", "fitted",
    "skipped", "rescored" (of the skipped, the done records re-scored for newer metrics),
    "failed_now" (this run), "state" (Completed | Partial | Failed), "state_message",
    "exit_code" (0 Completed, EXIT_PARTIAL 3, EXIT_FAILED 4), "max_failed",
    "failed_fraction", "stopped_early", "report", "manifest", "flow_run_id", ...}.
    Raises BuildArgumentError for bad parameters, BuildLocked when another build holds OUT.
    """

    log = get_run_logger()
    t0 = time.perf_counter()
    _set_interrupted(False)
    deployed = _deployment_run()           # a run of a deployment: dask_address allow-listed
    overrides, gate = validate_build_args(source, out, resolution, preset, split_csv, split,
                                          limit, workers, runner, dask_address, quality, seed,
                                          task_timeout=task_timeout,
                                          worker_memory_mb=worker_memory_mb, deployed=deployed,
                                          grid=grid, boundary=boundary)
    max_failed = check_max_failed(max_failed)
    shapes_per_task = check_shapes_per_task(shapes_per_task)
    grid_file = grid
    if task_timeout is None:
        task_timeout = default_task_timeout(preset, overrides.get("resolution"))
    out_p = Path(out).absolute()
    source = str(Path(source).resolve())    # absolute paths in records survive a cwd change
    out_p.mkdir(parents=True, exist_ok=True)
    with BuildLock(out_p, command=f"{FLOW_NAME} {source} {out_p}") as lock, \
            mf.stat_cache(out_p, verify=verify) as scache:
        if lock.took_over is not None:
            log.warning(f"took over a stale lock ({lock.took_over.describe()})")
        swept = atomic.sweep_temps(out_p)     # leftovers of a killed writer; none is active now
        if swept:
            log.warning(f"removed {len(swept)} temp file(s) left by an interrupted write, "
                        f"e.g. {swept[0]}")
        cfg = make_config(preset, overrides)
        grid_doc = None
        if grid_file is not None:       # the dataset keeps its own copy of the grid file
            copied = copy_grid_file(grid_file, out_p)
            grid = grid_for(cfg.resolution, copied)
            grid_doc = {**grid_meta(grid), "file": copied.name,
                        "origin": str(Path(grid_file).resolve())}
            grid_file = str(copied)
        else:
            grid = grid_for(cfg.resolution, boundary=boundary)
        config_hash, grid_hash, nv = cfg.hash(), grid.hash, int(len(grid.vertices))
        records = _discover(source, synsets, split_csv, split, limit, follow_symlinks)
        info = {"source": source, "out": str(out_p), "synsets": synsets,
                "follow_symlinks": follow_symlinks,
                "split_csv": str(Path(split_csv).resolve()) if split_csv else None,
                "split": split, "limit": limit, "preset": preset, "overrides": overrides,
                "resolution": cfg.resolution, "config": cfg.to_dict(), "config_hash": config_hash,
                "grid_hash": grid_hash, "num_vertices": nv, "quality": gate.to_dict(),
                "grid": grid_doc or grid_meta(grid), "runner": runner, "workers": workers, "started_at": mf.now_iso(),
                "hostname": socket.gethostname(), "state": "running",
                "task_timeout": task_timeout, "worker_memory_mb": worker_memory_mb}
        mf.write_build_info(out_p, info)
        jobs = [{**_job(r, out_p, preset, overrides, config_hash, grid_hash, nv),
                 "grid_file": grid_file, "boundary": boundary} for r in records]
        log.info(f"{len(jobs)} shapes from {source}: preset {preset}, R={cfg.resolution}, "
                 f"{workers} worker(s), runner {runner}")
        todo, known_failed, to_fit, already = _partition(jobs, out_p, config_hash, grid_hash, nv,
                                                         retry_failed)
        progress = _Progress(len(jobs), out_p)
        progress.add_done(already)
        for o in known_failed:
            progress.add(o)
        try:
            stopped = _run_jobs(todo, progress, out=out_p, runner=runner, workers=workers,
                                dask_address=dask_address, fail_fast=fail_fast,
                                config_hash=config_hash, grid_hash=grid_hash, to_fit=to_fit,
                                timeout=task_timeout, memory_limit_mb=worker_memory_mb,
                                shapes_per_task=shapes_per_task)
        except BaseException:       # SIGTERM (Prefect's TerminationSignal, BuildInterrupted)
            _set_interrupted()
            try:
                mf.write_build_info(out_p, {**info, "state": "interrupted",
                                            "finished_at": mf.now_iso()})
            except BaseException:
                pass
            log.warning("build stopped: shapes in flight are not done (a rerun resumes them)")
            raise
        if stopped:
            log.warning(f"--fail-fast: stopped after the first failure; "
                        f"{len(jobs) - progress.completed} shapes not attempted")
        summary = _finish(out_p, records, info, gate, progress, stopped, time.perf_counter() - t0,
                          max_failed=max_failed)
        scache.prune_missing()
        log.info(f"source and record checks: {scache.hits} from the stat cache, "
                 f"{scache.misses} hashed" + (" (--verify)" if verify else ""))
        log.info(f"done {summary['done']}/{len(jobs)} (low quality {summary['low_quality']}), "
                 f"failed {summary['failed']}; fitted {summary['fitted']}, skipped "
                 f"{summary['skipped']} (re-scored {summary['rescored']}) in "
                 f"{summary['seconds']:.1f} s; report {summary['report']}")
        (log.info if summary["state"] == "Completed" else log.warning)(
            f"final state {summary['state']}: {summary['state_message']}")
        return _final_state(summary)


# ------------------------------------------------------------------------- CLI driver
def _split_list(values: list[str] | None) -> list[str] | None:
    """--synsets a,b --synsets c -> [a, b, c]."""
    if not values:
        return None
    return [v for item in values for v in item.split(",") if v.strip()] or None


class _ProgressBar:
    """rich progress bar with ETA on stderr, fed by progress_listener events."""

    def __init__(self, enabled: bool):
        self.enabled = enabled
        self.progress = None
        self.task_id = None

    def __call__(self, ev: dict) -> None:
        if not self.enabled:
            return
        if ev["event"] == "start":
            from rich.console import Console
            from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn,
                                       TimeElapsedColumn, TimeRemainingColumn)

            self.progress = Progress(TextColumn("[bold]build"), BarColumn(), MofNCompleteColumn(),
                                     TextColumn("{task.fields[counts]}"), TimeElapsedColumn(),
                                     TextColumn("ETA"), TimeRemainingColumn(),
                                     console=Console(stderr=True), transient=False)
            self.progress.start()
            self.task_id = self.progress.add_task("build", total=ev["total"], counts="")
        elif self.progress is not None:
            c = ev["counts"]
            self.progress.update(self.task_id, completed=ev["completed"],
                                 counts=f"fitted {c.get('fitted', 0)} skipped {c.get('skipped', 0)} "
                                        f"failed {c.get('failed', 0)}")
            if ev["event"] == "end":
                self.close()

    def close(self) -> None:
        if self.progress is not None:
            self.progress.stop()
            self.progress = None


@contextmanager
def _stop_on_sigterm(grace_s: float = 25.0) -> Iterator[None]:
    """While the build runs, SIGTERM stops it: BuildInterrupted unwinds the flow (worker
    processes killed, records as they are, the lock released); should that take more than
    grace_s, the workers are killed and the process exits EXIT_TERMINATED anyway."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    armed = threading.Event()

    def last_resort() -> None:
        time.sleep(grace_s)
        for pool in list(_POOLS.values()):
            try:
                pool.terminate()
            except BaseException:
                pass
        print(f"error: build stopped by SIGTERM (forced after {grace_s:g} s)", file=sys.stderr,
              flush=True)
        os._exit(EXIT_TERMINATED)     # the kernel releases the flock on OUT/.lock

    def handler(signum, frame):
        _INTERRUPTED.set()
        if not armed.is_set():
            armed.set()
            threading.Thread(target=last_resort, name="sigterm-deadline", daemon=True).start()
        raise BuildInterrupted(f"stopped by signal {signum}")

    old = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def run_build_cli(*, source, out, resolution=None, preset="toy", synsets=None, split_csv=None,
                  split=None, limit=None, workers=1, runner="process", dask_address=None,
                  fail_fast=False, retry_failed=False, quality=None, seed=None,
                  progress=True, as_json=False, echo=print, err=None, task_timeout=None,
                  worker_memory_mb=None, grid=None, boundary="cube", verify=False,
                  follow_symlinks=False, max_failed=1.0, shapes_per_task=1) -> int:
    """`tetrapipe build`: validate, refuse a locked OUT, run the flow, print the summary.

    Returns the exit status, agreeing with the flow run's final state (build_verdict):
    0 all shapes done (state Completed; low quality included, model folders without a mesh
    skipped), EXIT_PARTIAL 3 some failed, at most max_failed of them (state Partial, type
    COMPLETED), EXIT_FAILED 4 more than max_failed failed or none is done (state Failed),
    2 bad arguments or OUT locked by another build, EXIT_TERMINATED 143 stopped by SIGTERM
    (shapes in flight are not done; a rerun resumes them).
    """
    import json as _json

    err = err or (lambda m: print(m, file=sys.stderr))
    if not os.environ.get("PREFECT_API_URL"):
        # the temporary local server would otherwise log a failed telemetry call offline
        os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    params = dict(source=str(source), out=str(out), resolution=resolution, preset=preset,
                  synsets=_split_list(synsets), split_csv=str(split_csv) if split_csv else None,
                  split=split, limit=limit, workers=workers, runner=runner,
                  dask_address=dask_address, fail_fast=fail_fast, retry_failed=retry_failed,
                  quality=list(quality) if quality else None, seed=seed,
                  task_timeout=task_timeout, worker_memory_mb=worker_memory_mb,
                  grid=str(Path(grid).absolute()) if grid else None, boundary=boundary,
                  verify=verify, follow_symlinks=follow_symlinks, max_failed=max_failed,
                  shapes_per_task=shapes_per_task)
    try:
        check_max_failed(max_failed)
        check_shapes_per_task(shapes_per_task)
        validate_build_args(params["source"], params["out"], resolution, preset,
                            params["split_csv"], split, limit, workers, runner, dask_address,
                            params["quality"], seed, task_timeout=task_timeout,
                            worker_memory_mb=worker_memory_mb, grid=params["grid"],
                            boundary=boundary)
        if Path(out).is_dir():          # refuse early, before Prefect starts
            BuildLock(out).acquire().release()
    except (BuildArgumentError, BuildLocked) as exc:
        err(f"error: {exc}")
        return 2
    bar = _ProgressBar(progress)
    try:
        with _stop_on_sigterm(), progress_listener(bar):
            summary = build_dataset(**params)
    except (BuildArgumentError, BuildLocked) as exc:
        err(f"error: {exc}")
        return 2
    except BuildInterrupted:
        bar.close()
        err(f"error: build of {out} stopped by SIGTERM: finished shapes are kept, shapes in "
            "flight are not done (rerun the same command to resume them)")
        return EXIT_TERMINATED
    finally:
        bar.close()
    if as_json:
        echo(_json.dumps(summary, indent=2, sort_keys=True))
    err(f"{summary['done']}/{summary['shapes']} shapes done (low quality {summary['low_quality']}), "
        f"{summary['failed']} failed"
        + (f", {summary['skipped_no_mesh']} skipped (no mesh)" if summary.get("skipped_no_mesh")
           else "")
        + f"; fitted {summary['fitted']}, skipped {summary['skipped']} "
        + (f"(re-scored {summary['rescored']}) " if summary.get("rescored") else "")
        + f"in {summary['seconds']:.1f} s")
    err(f"state {summary['state']} (exit {summary['exit_code']}): {summary['state_message']}")
    err(f"report: {summary['report']}")
    return int(summary["exit_code"])


def run_toy_build(out: str | Path, preset: str = "toy", workers: int | None = None,
                  bad: bool = True, progress: bool = True, echo=print, err=None) -> int:
    """The README's main job: write the bundled toy tree to OUT/toy, build OUT/dataset from it
    (resumable: a second call skips what is done) and print where the report is.

    Returns the build's exit status (3 with bad=True: the malformed toy entries fail, by
    design, and are reported).
    """
    from pipeline.toy import make_toy_tree

    out = Path(out)
    src = out / "toy"
    make_toy_tree(src, samples=True, bad=bad)
    workers = workers or max(1, min(2, os.cpu_count() or 1))
    return run_build_cli(source=src, out=out / "dataset", preset=preset, workers=workers,
                         progress=progress, echo=echo, err=err)
