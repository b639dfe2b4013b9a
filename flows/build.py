"""The `build-dataset` Prefect flow: a folder of meshes -> a validated dataset of fitted grids.

discover -> one `fit-shape` task per shape (ingest -> target views -> fit -> validate ->
write, in tetrapipe.flows.shape_job.process_shape) -> manifest -> report. The output folder is the
source of truth (tetrapipe.pipeline.manifest): done shapes are skipped without a fit (a done record with
older metrics is re-scored from its mesh.ply in a worker, tetrapipe.fitting.rescore: still "skipped",
counted in the summary's "rescored"), interrupted fits resume from their checkpoint, failures
are recorded per shape and never stop the batch.

This module holds the flow and its tasks only: the parameters are checked by
flows.build_config.BuildConfig, the per-shape work is tetrapipe.flows.shape_job, the markdown and table
artifacts are tetrapipe.flows.build_summary, the command-line driver (progress bar, SIGTERM, exit
status) is flows.build_cli. The tasks carry their retries in their decorators; the flow
orchestrates.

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
import socket
import threading
import time
from contextlib import contextmanager
from functools import partial
from pathlib import Path
from typing import Any, Callable, Iterator

from prefect import Flow, get_run_logger, task
from prefect.artifacts import (
    create_markdown_artifact,
    create_progress_artifact,
    create_table_artifact,
    update_progress_artifact,
)
from prefect.client.orchestration import get_client
from prefect.context import FlowRunContext
from prefect.runtime import flow_run
from prefect.states import Completed, Failed
from prefect.task_runners import ThreadPoolTaskRunner
from prefect.tasks import exponential_backoff
from prefect_dask import DaskTaskRunner

from tetrapipe.flows.artifacts import artifact_key, dataset_label, report_link, safe_artifact
from tetrapipe.flows.build_config import (  # noqa: F401  (re-exported: the names tests and callers use)
    DASK_ALLOW_ENV,
    DEFAULT_MAX_FAILED,
    PRESETS,
    RUNNERS,
    TASK_TIMEOUTS,
    BuildArgumentError,
    BuildConfig,
    check_dask_address,
    check_max_failed,
    check_out_path,
    check_out_writable,
    check_shapes_per_task,
    dask_address_canonical,
    dask_allow_list,
    default_task_timeout,
    grid_for,
    make_config,
)
from tetrapipe.flows.build_summary import (
    METRICS_TABLE_ROWS,
    metrics_table,
    report_markdown,
    summary_markdown,
)
from tetrapipe.flows.report import write_report
from tetrapipe.flows.shape_job import (
    LOG_KEY,
    ShapeJob,
    needs_rescore_at,
    process_shape,
    skip_if_done,
)
from tetrapipe.flows.worker_init import WORKER_INITIALIZERS
from tetrapipe.pipeline import atomic
from tetrapipe.pipeline import manifest as mf
from tetrapipe.pipeline.grid import copy_grid_file, grid_meta
from tetrapipe.pipeline.lock import BuildLock, BuildLocked  # noqa: F401  (re-exported)
from tetrapipe.pipeline.shapenet import discover
from tetrapipe.pipeline.surface_metrics import METRICS_VERSION
from tetrapipe.pipeline.workers import WorkerConfig, WorkerDied, WorkerPool

FLOW_NAME = "build-dataset"
TRANSIENT = (WorkerDied, OSError, TimeoutError, MemoryError)
#: retried at most once, then recorded as a deterministic failure (reason timeout / too_large)
RETRY_ONCE = (TimeoutError, MemoryError)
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
WORKER_PRELOAD = ("tetrapipe.flows.shape_job", "tetrapipe.fitting.fit", "tetrapipe.fitting.record")

__all__ = ["build_dataset", "BuildArgumentError", "BuildConfig", "BuildLocked",
           "BuildInterrupted", "progress_listener", "FLOW_NAME", "RUNNERS"]



class BuildInterrupted(BaseException):
    """The build was stopped by SIGTERM (the CLI exits EXIT_TERMINATED)."""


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


#: on every build-dataset run (with the preset and the dataset's label): the lost-run
#: automation selects runs by it, CLI runs included (tetrapipe.flows.deploy.DEFAULT_TAG)
RUN_TAG = "tetrapipe"
#: set on the log records of a shape's fit log (_show_log): `tetrapipe build` keeps them off
#: its console (the run's API log and UI have them; a terminal gets one line per shape)
FIT_LOG_RECORD = "tetrapipe_fit_log"


def run_tags(preset: str, out) -> list[str]:
    """The tags of a build's flow run: "tetrapipe", the preset, the dataset's label."""
    return [RUN_TAG, str(preset), dataset_label(out)]


def build_run_name() -> str:
    """The flow run's name, "build <preset> <dataset label>" (e.g. "build toy demo-out/dataset"),
    from the run's parameters: builds are told apart in the run list."""
    p = flow_run.parameters or {}
    return f"build {p.get('preset') or 'toy'} {dataset_label(p.get('out') or '.')}"


def _tag_run(tags: list[str]) -> None:
    """Add `tags` to this flow run where it lacks them (a deployment run has only its
    deployment's; a CLI run has them from its start). Never fails the build."""
    ctx = FlowRunContext.get()
    run = getattr(ctx, "flow_run", None)
    if run is None:
        return
    missing = [t for t in tags if t not in (run.tags or [])]
    if not missing:
        return
    try:
        with get_client(sync_client=True) as client:
            client.update_flow_run(run.id, tags=[*(run.tags or []), *missing])
    except Exception as exc:   # pragma: no cover - depends on the API server
        get_run_logger().warning(f"run not tagged {missing}: {exc}")


def _deployment_run() -> bool:
    """True inside a flow run of a deployment (PREFECT__RUNTIME__DEPLOYMENT__ID mocks it,
    as for prefect.runtime.deployment)."""
    if os.environ.get("PREFECT__RUNTIME__DEPLOYMENT__ID"):
        return True
    ctx = FlowRunContext.get()
    return bool(ctx is not None and ctx.flow_run is not None and ctx.flow_run.deployment_id)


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


# ------------------------------------------------------------------------- stopping
_POOLS: dict[str, WorkerPool] = {}      # pool id -> a running build's worker pool (process runner)
#: set while a build of this process is stopping (SIGTERM): nothing is retried
_INTERRUPTED = threading.Event()


def set_interrupted(on: bool = True) -> None:
    """Mark the builds of this process as stopping (or not): nothing is retried. The flow
    calls this instead of naming the Event: Prefect pickles the flow function by value for
    the dask runner, and an Event does not pickle."""
    _INTERRUPTED.set() if on else _INTERRUPTED.clear()


def terminate_pools() -> None:
    """Kill the worker processes of every running build of this process (the last resort of
    a SIGTERM that the flow did not honour in time)."""
    for pool in list(_POOLS.values()):
        try:
            pool.terminate()
        except BaseException:
            pass


# ------------------------------------------------------------------------- the tasks
def _record_cache_key(context, inputs: dict) -> str | None:
    """Prefect cache key: a hash of the record key when the record is done and its metrics
    are current, else None (a record to re-score must reach the task body)."""
    job: ShapeJob = inputs["job"]
    key = job.done_key()
    if key is None or needs_rescore_at(job.folder):
        return None
    # used as a file name by Prefect's result storage: hash it (paths hold slashes)
    return hashlib.sha256(f"tetrapipe-record\0{key}\0{job.folder.resolve()}\0metrics-v"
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


@task(name="fit-shape", task_run_name="fit {job.synset}/{job.model_id}", retries=3,
      retry_delay_seconds=exponential_backoff(backoff_factor=1),
      retry_condition_fn=_retry_transient, cache_key_fn=_record_cache_key,
      result_serializer="json", persist_result=True)
def fit_shape_task(job: ShapeJob, runner: str = "process", pool_id: str | None = None,
                   timeout: float | None = None) -> dict:
    """One shape: skip when done, else fit it (or re-score a done record with older
    metrics) where the runner says (see module docstring). timeout: the wall-clock limit
    of the worker's call, s (process runner: the worker is killed past it; None/0: none)."""
    return _fit_one(job, runner, pool_id, timeout)


def _fit_one(job: ShapeJob, runner: str, pool_id: str | None, timeout: float | None) -> dict:
    done = skip_if_done(job, rescore=False)
    if done is not None:
        return done
    if runner == "process":
        pool = _POOLS.get(pool_id or "")
        if pool is None:
            raise RuntimeError(f"no worker pool {pool_id!r} in this process")
        return _show_log(pool.run(process_shape, job, timeout=timeout or None))
    return _show_log(process_shape(job))


def _show_log(outcome: dict) -> dict:
    """Send the shape's log lines (the fit's progress, warnings, timings, metrics, quality
    verdict or failure reason; bounded by the worker: shape_job.LOG_LINES) to the task run's
    logger, where the UI shows them, and drop them from the outcome (results stay small)."""
    lines = outcome.pop(LOG_KEY, None) or []
    log = get_run_logger()
    for level, text in lines:
        log.log(int(level), f"{outcome.get('synset')}/{outcome.get('model_id')}: {text}",
                extra={FIT_LOG_RECORD: True})
    return outcome


#: the status of a fit-shapes outcome whose shape raised (a transient error, a dead or killed
#: worker): the flow runs that shape again as a fit-shape task, with its retries
RETRY_ALONE = "retry-alone"


def _chunk_run_name(parameters: dict) -> str:
    jobs = parameters["jobs"]
    return f"fit {len(jobs)} shapes from {jobs[0].key}"


@task(name="fit-shapes", task_run_name=_chunk_run_name, retries=0,
      result_serializer="json", persist_result=False)
def fit_shapes_task(jobs: list[ShapeJob], runner: str = "process", pool_id: str | None = None,
                    timeout: float | None = None) -> list[dict]:
    """Several shapes in one task run (`--shapes-per-task`): each as fit-shape would, one
    after the other (each with its own worker call and timeout). A shape whose fit raises is
    returned as {"status": RETRY_ALONE, "error": ...}: the flow hands it to a fit-shape task
    of its own, so its retries and final failure follow the one-shape rules and the other
    shapes of the chunk are not run again."""
    out = []
    for job in jobs:
        if _INTERRUPTED.is_set():
            raise BuildInterrupted("build stopped")
        try:
            out.append(_fit_one(job, runner, pool_id, timeout))
        except Exception as exc:
            out.append({"status": RETRY_ALONE, "synset": job.synset, "model_id": job.model_id,
                        "error": f"{type(exc).__name__}: {exc}"})
    return out


# ------------------------------------------------------------------------- runners
#: the preload of every Dask worker a build starts (tetrapipe.flows.dask_preload: one-thread
#: torch / BLAS / Dr.Jit, as the process runner's workers); a module name, so it passes
#: unquoted through a job script's command line
DASK_PRELOAD = "tetrapipe.flows.dask_preload"


def _is_jobqueue(cls: type) -> bool:
    """cls is a dask-jobqueue cluster class (SLURMCluster, PBSCluster, ...), found without
    importing dask_jobqueue."""
    return any(c.__name__ == "JobQueueCluster" and c.__module__.startswith("dask_jobqueue")
               for c in cls.__mro__)


def dask_cluster_kwargs(cluster_class: type | None, kwargs: dict | None, workers: int,
                        api_url: str, adapt: tuple[int, int] | None = None
                        ) -> tuple[dict, str | None]:
    """The keyword arguments a build starts its Dask cluster with (cluster_class None: the
    default LocalCluster of `workers` one-thread processes), and a note when the workers'
    set-up could not be passed. The user's kwargs, plus what every worker needs: the
    flow's API (PREFECT_API_URL: without it each worker would start a Prefect server of its
    own) and the preload DASK_PRELOAD, passed the way the class takes them:
    - LocalCluster and subclasses: `env` and `preload` (appended to the user's);
    - dask-jobqueue classes: `job_script_prologue` gets `export PREFECT_API_URL=...` and
      `worker_extra_args` gets `--preload ...`, after the user's values or, when the
      kwargs do not set them, the values of Dask's jobqueue configuration;
    - another class whose constructor takes `env` (e.g. dask-kubernetes' KubeCluster):
      PREFECT_API_URL and DASK_DISTRIBUTED__WORKER__PRELOAD in it;
    - any other: nothing (the note says what its workers need).
    Without adapt, n_workers defaults to `workers` where the class takes it."""
    import inspect
    import json
    import shlex

    from distributed import LocalCluster

    kw = dict(kwargs or {})
    if cluster_class is None:
        kw = {"n_workers": workers, "threads_per_worker": 1, "processes": True,
              "dashboard_address": None, **kw}
    cls = cluster_class or LocalCluster
    try:
        params = inspect.signature(cls).parameters
    except (TypeError, ValueError):
        params = {}
    if adapt is None and ("n_workers" in params or issubclass(cls, LocalCluster)):
        kw.setdefault("n_workers", workers)
    if issubclass(cls, LocalCluster):
        kw["env"] = {"PREFECT_API_URL": api_url, **(kw.get("env") or {})}
        pre = kw.get("preload") or []
        kw["preload"] = [*([pre] if isinstance(pre, str) else pre), DASK_PRELOAD]
        return kw, None
    if _is_jobqueue(cls):
        import dask

        name = kw.get("config_name") or getattr(getattr(cls, "job_cls", None),
                                                "config_name", None)

        def current(key: str) -> list:
            if kw.get(key) is not None:
                v = kw[key]
            else:
                v = dask.config.get(f"jobqueue.{name}.{key.replace('_', '-')}",
                                    default=None) if name else None
            return [v] if isinstance(v, str) else list(v or [])

        kw["job_script_prologue"] = [*current("job_script_prologue"),
                                     f"export PREFECT_API_URL={shlex.quote(api_url)}"]
        kw["worker_extra_args"] = [*current("worker_extra_args"), "--preload", DASK_PRELOAD]
        return kw, None
    if "env" in params:
        kw["env"] = {"PREFECT_API_URL": api_url,
                     "DASK_DISTRIBUTED__WORKER__PRELOAD": json.dumps([DASK_PRELOAD]),
                     **(kw.get("env") or {})}
        return kw, None
    return kw, (f"{cls.__module__}.{cls.__qualname__} takes no env or preload: start its "
                f"workers with --preload {DASK_PRELOAD} and PREFECT_API_URL={api_url}")


@contextmanager
def _sigterm_deferred(active: bool = True) -> Iterator[None]:
    """SIGTERM held back until the block ends (main thread only). Prefect's SIGTERM handler
    raises its TerminationSignal wherever the main thread is: inside DaskTaskRunner.submit,
    which serialises Prefect's context with pydantic, it surfaces as a
    PydanticSerializationError, a crash (exit 1 with a traceback); inside a Dask future's
    result() it reads as that shape's failure and the build goes on (both seen on SLURM
    with a SIGTERM just as a shape finished). The signal is re-delivered to the previous
    handler right after the block."""
    import signal

    if not active or threading.current_thread() is not threading.main_thread():
        yield
        return
    pending: list[int] = []
    old = signal.signal(signal.SIGTERM, lambda signum, frame: pending.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL if old is None else old)
        if pending:
            os.kill(os.getpid(), signal.SIGTERM)


@contextmanager
def _task_runner(runner: str, workers: int, dask_address: str | None, pool_id: str,
                 to_fit: int | None = None, memory_limit_mb: int | None = None, *,
                 cluster_class: type | None = None, cluster_kwargs: dict | None = None,
                 adapt: tuple[int, int] | None = None):
    """The task runner of a build (+ its worker pool for the process runner). to_fit: how
    many shapes are known to need a fit: the pool gets no more processes than that and
    starts them at once only when there is work (a rerun of a done dataset spawns none).
    memory_limit_mb: each worker's address-space limit (None: the default, 0: none). When
    the build is stopped (an exception, SIGTERM's included) the workers are killed, not
    waited for: their shapes are simply not done (a rerun resumes them).
    dask: the scheduler at dask_address (as checked: dask_address_canonical), else a
    cluster of cluster_class (default LocalCluster; already allow-listed and imported by
    BuildConfig.check_dask) with cluster_kwargs (dask_cluster_kwargs adds the workers'
    API URL and preload), adaptive between adapt's (minimum, maximum) workers when given."""
    if runner == "dask":
        if dask_address:
            tr = DaskTaskRunner(address=dask_address_canonical(dask_address))
        else:
            # Workers must report to this flow's API; without PREFECT_API_URL (ephemeral
            # mode) each worker process would otherwise start a server of its own.
            api_url = str(get_client(sync_client=True).api_url).rstrip("/")
            kw, note = dask_cluster_kwargs(cluster_class, cluster_kwargs, workers, api_url,
                                           adapt)
            log = get_run_logger()
            if note:
                log.warning(note)
            if cluster_class is not None and any(h in api_url for h in ("//127.", "//localhost",
                                                                         "//[::1]")):
                log.warning(f"the Prefect API {api_url} is on loopback: workers of "
                            f"{cluster_class.__name__} on other hosts cannot reach it (set "
                            "PREFECT_API_URL to a server they reach)")
            tr = DaskTaskRunner(cluster_class=cluster_class, cluster_kwargs=kw,
                                adapt_kwargs={"minimum": adapt[0], "maximum": adapt[1]}
                                if adapt else None)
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
                                       memory_limit_mb=memory_limit_mb,
                                       initializers=WORKER_INITIALIZERS))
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


# ------------------------------------------------------------------------- the flow's steps
def _discover(cfg: BuildConfig, source: str):
    try:
        return discover(source, synsets=cfg.synsets and list(cfg.synsets),
                        split_csv=cfg.split_csv, split=cfg.split, limit=cfg.limit,
                        follow_symlinks=cfg.follow_symlinks)
    except (OSError, ValueError) as exc:
        raise BuildArgumentError(f"cannot discover shapes in {source}: {exc}") from None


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


def _failure_outcome(job: ShapeJob, reason: str, message: str, transient: bool = False) -> dict:
    return {"synset": job.synset, "model_id": job.model_id, "status": "failed",
            "reason": reason, "message": message, "transient": transient}


def _partition(jobs: list[ShapeJob], retry_failed: bool
               ) -> tuple[list[ShapeJob], list[dict], int, int]:
    """(jobs to run, outcomes of shapes whose deterministic failure for the same inputs is
    on record: not retried unless retry_failed, how many of the jobs to run need a worker:
    a fit, or a re-score of a done record with older metrics, how many shapes are done and
    current). Done shapes with current metrics get no task run at all: a task run costs
    ~20-50 ms of Prefect bookkeeping even when its cache answers, 20+ minutes for a no-op
    rerun of 50,000 shapes; they are counted as skipped."""
    todo, known, to_fit, done = [], [], 0, 0
    for job in jobs:
        folder = job.folder
        if job.done_key() is not None:
            if needs_rescore_at(folder):      # re-scored in a worker (still "skipped")
                todo.append(job)
                to_fit += 1
            else:
                done += 1
            # a fit killed between writing its record and removing its work folder leaves
            # checkpoints of a finished shape: nothing will resume them
            if os.path.isdir(job.work):
                shutil.rmtree(job.work, ignore_errors=True)
            continue
        failure = mf.read_failure(folder)
        repeat = (failure is not None and not failure.get("transient")
                  and mf.failure_applies(failure, job.path, job.config_hash, job.grid_hash))
        if repeat and retry_failed:
            # start over: resuming the checkpoint of a diverged fit would diverge again
            shutil.rmtree(job.work, ignore_errors=True)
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
                                       key=artifact_key("progress", out),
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



def forget_task_run(runner, fut, result) -> None:
    """Drop what Prefect 3 keeps of a finished task run for the flow's whole life: the thread
    pool runner's cancel event (`_cancel_events`, one per task run, never pruned) and the
    flow run context's links from the result (and each of its items) to its state
    (`run_results`, for passing results into later tasks as dependencies). The build reads
    each result once and passes none on, and together they were 7 KB a task run
    (tracemalloc of a 2,000-shape build: 9.3 MB over 1,300 task runs; flow RSS 330 -> 380 MB
    over a 10,000-shape build, about 350 MB at 50,000). Attributes a Prefect version lacks
    are skipped."""
    events = getattr(runner, "_cancel_events", None)
    if isinstance(events, dict):
        events.pop(getattr(fut, "task_run_id", None), None)
    ctx = FlowRunContext.get()
    links = getattr(ctx, "run_results", None)
    if isinstance(links, dict) and result is not None:
        links.pop(id(result), None)
        # its items, a dict's keys too (a result unpickled from a worker has keys of its own)
        items = [*result.keys(), *result.values()] if isinstance(result, dict) else (
            result if isinstance(result, (list, tuple)) else ())
        for v in items:
            links.pop(id(v), None)


def _run_jobs(todo: list[ShapeJob], progress: _Progress, cfg: BuildConfig, *, out: Path,
              config_hash: str, grid_hash: str, to_fit: int | None = None,
              timeout: float | None = None) -> bool:
    """Run the shapes as tasks, at most 2 x workers task runs in flight; returns True when
    fail_fast stopped the batch. shapes_per_task 1: a fit-shape task per shape; K > 1: a
    fit-shapes task per K shapes (K times fewer task runs, so less Prefect bookkeeping per
    shape), whose shapes that raised run again alone as fit-shape tasks. Tasks whose retries
    ran out are recorded as failures (transient, or for a timeout / out-of-memory death
    deterministic: _final_failure). progress.task_runs counts the task runs submitted."""
    pool_id = f"{os.getpid()}-{id(todo)}"
    runner, workers, k = cfg.runner, cfg.workers, cfg.shapes_per_task
    stop = cfg.fail_fast and progress.counts["failed"] > 0
    fit_task, chunk_task = fit_shape_task, fit_shapes_task
    if timeout and runner == "thread":
        # no worker process to kill here: Prefect's own task timeout (best effort). Not for
        # dask: a task copy made by with_options does not pickle; a Dask worker enforces no
        # limit (its own --lifetime / memory limits apply)
        fit_task = fit_shape_task.with_options(timeout_seconds=timeout)
        chunk_task = fit_shapes_task.with_options(timeout_seconds=timeout * k)
    # the cluster class again through its allow-list (imported once, at the flow's start)
    cluster_class = cfg.check_dask(deployed=_deployment_run()) if runner == "dask" else None
    with _task_runner(runner, workers, cfg.dask_address, pool_id, to_fit,
                      cfg.worker_memory_mb, cluster_class=cluster_class,
                      cluster_kwargs=cfg.dask_cluster_kwargs, adapt=cfg.dask_adapt) as tr:
        done_q: queue.Queue = queue.Queue()
        chunks = iter([todo[i:i + k] for i in range(0, len(todo), k)] if k > 1 else [])
        singles = iter(todo) if k == 1 else iter(())
        alone: list[ShapeJob] = []              # shapes of a chunk that raised
        inflight: dict = {}
        common = {"runner": runner, "pool_id": pool_id, "timeout": timeout}

        def submit(job=None, chunk=None) -> None:
            with _sigterm_deferred(runner == "dask"):
                if chunk is not None:
                    fut = tr.submit(chunk_task, {"jobs": chunk, **common})
                else:
                    fut = tr.submit(fit_task, {"job": job, **common})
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

        def failed(job: ShapeJob, exc: BaseException) -> dict:
            reason, msg, transient, attempts = _final_failure(exc, timeout, cfg.worker_memory_mb)
            mf.write_failure(job.folder, synset=job.synset, model_id=job.model_id,
                             reason=reason, message=msg, source=job.path,
                             config_hash=config_hash, grid_hash=grid_hash,
                             transient=transient, attempts=attempts)
            return _failure_outcome(job, reason, msg, transient=transient)

        while not stop and len(inflight) < max(2 * workers, 2) and submit_next():
            pass
        while inflight:
            fut = done_q.get()
            job, chunk = inflight.pop(fut)
            try:
                # dask: a SIGTERM of this process waits until the result is in, so that an
                # exception out of result() is the shape's, never the signal's
                with _sigterm_deferred(runner == "dask"):
                    res = fut.result()
                forget_task_run(tr, fut, res)
            except BaseException as exc:       # retries exhausted, or not retryable
                forget_task_run(tr, fut, None)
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
                    alone.append(next(j for j in chunk if j.synset == o["synset"]
                                      and j.model_id == o["model_id"]))
                    continue
                progress.add(o)
                stop = stop or (cfg.fail_fast and o["status"] == "failed")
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
                   flow_run_id=str(flow_run.id) if flow_run.id else None,
                   artifacts={kind: artifact_key(kind, out)
                              for kind in ("progress", "metrics", "summary", "report")})
    write_report(out, doc, info={**info, "summary": summary})
    safe_artifact(create_table_artifact, table=metrics_table(states),
                  key=artifact_key("metrics", out),
                  description=f"per-shape metrics of {out}" + (
                      f" ({METRICS_TABLE_ROWS} of {len(states)} shapes: failed, stale and "
                      f"low quality first; report.html has all)"
                      if len(states) > METRICS_TABLE_ROWS else ""))
    safe_artifact(create_markdown_artifact, summary_markdown(summary, states, out / REPORT_NAME),
                  key=artifact_key("summary", out), description=f"build summary of {out}")
    # the report as markdown, readable in the UI from any host; the link only where a base
    # URL serves OUT (a file:// link opens neither from the UI nor from another machine)
    link = report_link(out, REPORT_NAME)
    safe_artifact(create_markdown_artifact,
                  report_markdown(summary, states, out / REPORT_NAME, link=link,
                                  label=dataset_label(out)),
                  key=artifact_key("report", out), description=f"dataset report of {out}")
    mf.write_build_info(out, {**info, "state": "finished", "finished_at": mf.now_iso(),
                              "summary": summary})
    _emit({"event": "end", "total": len(records), "completed": progress.completed,
           "counts": dict(progress.counts), "summary": summary})
    return summary


@partial(_SummaryFlow, name=FLOW_NAME, log_prints=True, flow_run_name=build_run_name)
def build_dataset(source: str, out: str, resolution: int | None = None, preset: str = "toy",
                  synsets: list[str] | None = None, split_csv: str | None = None,
                  split: str | None = None, limit: int | None = None, workers: int = 1,
                  runner: str = "process", dask_address: str | None = None,
                  dask_cluster: str | None = None,
                  dask_cluster_kwargs: dict[str, Any] | str | None = None,
                  dask_adapt: list[int] | str | None = None,
                  fail_fast: bool = False, retry_failed: bool = False,
                  quality: list[str] | None = None, seed: int | None = None,
                  task_timeout: float | None = None,
                  worker_memory_mb: int | None = None, grid: str | None = None,
                  boundary: str = "cube", verify: bool = False,
                  follow_symlinks: bool = False, max_failed: float = DEFAULT_MAX_FAILED,
                  shapes_per_task: int = 1) -> dict:
    """Build (or resume) the dataset of `source` in `out`; returns the build summary.

    Parameters carry the CLI options' names. quality: thresholds "metric>=value" /
    "metric<=value" (default fscore_h>=0.9) for the low_quality flag; retry_failed: also
    retry shapes whose recorded failure was deterministic; seed: the fit's seed;
    task_timeout: wall-clock limit of one shape task, s (None: default_task_timeout of the
    preset, 0: none; past it the worker is killed, retried once, then reason "timeout");
    worker_memory_mb: each worker's address-space limit, MiB (None: 3/4 of physical
    memory, 0: none; an out-of-memory death is retried once, then reason "too_large");
    dask_address: must be on TETRAPIPE_DASK_ALLOW in a deployment run; dask_cluster: the
    import path of the Dask cluster class to start (e.g. dask_jobqueue.SLURMCluster; on
    TETRAPIPE_DASK_CLUSTER_ALLOW in a deployment run, which imports nothing else),
    dask_cluster_kwargs its keyword arguments (a JSON object; a deployment run takes only
    DEPLOYED_CLUSTER_KWARGS), dask_adapt [MIN, MAX] (or "MIN,MAX") adaptive workers (all
    three: runner dask, no dask_address; see dask_cluster_kwargs for what the build adds);
    grid: fit on this grid
    file (Quartet / TetraDiffusion / nvdiffrec .npz) instead of the generated A15 grid, its R
    and vertex order kept (copied to OUT/grid.npz; its hash is part of every record key);
    boundary: the generated grid's, "cube" or "quartet" (tetrapipe.flows.build_config.BuildConfig); verify:
    re-hash every source file and re-validate every record in full, ignoring the stat cache
    (OUT/.statcache.json, tetrapipe.pipeline.statcache; by default a file whose size, mtime, ctime
    and inode are unchanged is not read again); follow_symlinks: read through symlinks that
    lead outside SOURCE (default: such shapes fail with reason outside_source); max_failed:
    the largest fraction of failed shapes (of those with a mesh) that still ends Partial;
    shapes_per_task: shapes per task run (default 1; K > 1 cuts the task runs K-fold, for
    presets of seconds per shape such as oracle: see _run_jobs). The parameters are checked by BuildConfig.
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
    set_interrupted(False)
    cfg = BuildConfig(source=source, out=out, resolution=resolution, preset=preset,
                      synsets=synsets, split_csv=split_csv, split=split, limit=limit,
                      workers=workers, runner=runner, dask_address=dask_address,
                      dask_cluster=dask_cluster, dask_cluster_kwargs=dask_cluster_kwargs,
                      dask_adapt=dask_adapt,
                      fail_fast=fail_fast, retry_failed=retry_failed, quality=quality,
                      seed=seed, task_timeout=task_timeout, worker_memory_mb=worker_memory_mb,
                      grid=grid, boundary=boundary, verify=verify,
                      follow_symlinks=follow_symlinks, max_failed=max_failed,
                      shapes_per_task=shapes_per_task)
    _tag_run(run_tags(cfg.preset, out))
    # a run of a deployment: dask_address and dask_cluster allow-listed
    overrides, gate = cfg.check(deployed=_deployment_run()), cfg.gate
    task_timeout = cfg.timeout(overrides.get("resolution"))
    out_p = Path(out).absolute()
    source = str(Path(source).resolve())    # absolute paths in records survive a cwd change
    try:        # a non-empty folder that no build made is not swept, nor built into
        mf.check_out_folder(out_p)
    except ValueError as exc:
        raise BuildArgumentError(str(exc)) from None
    out_p.mkdir(parents=True, exist_ok=True)
    with BuildLock(out_p, command=f"{FLOW_NAME} {source} {out_p}") as lock, \
            mf.stat_cache(out_p, verify=verify) as scache:
        if lock.took_over is not None:
            log.warning(f"took over a stale lock ({lock.took_over.describe()})")
        swept = atomic.sweep_temps(out_p)     # leftovers of a killed writer; none is active now
        if swept:
            log.warning(f"removed {len(swept)} temp file(s) left by an interrupted write, "
                        f"e.g. {swept[0]}")
        fit_cfg = make_config(preset, overrides)
        grid_file, grid_doc = None, None
        if grid is not None:            # the dataset keeps its own copy of the grid file
            copied = copy_grid_file(grid, out_p)
            tet_grid = grid_for(fit_cfg.resolution, copied)
            grid_doc = {**grid_meta(tet_grid), "file": copied.name,
                        "origin": str(Path(grid).resolve())}
            grid_file = str(copied)
        else:
            tet_grid = grid_for(fit_cfg.resolution, boundary=boundary)
        config_hash, grid_hash, nv = fit_cfg.hash(), tet_grid.hash, int(len(tet_grid.vertices))
        records = _discover(cfg, source)
        info = {"source": source, "out": str(out_p), "synsets": synsets,
                "follow_symlinks": follow_symlinks,
                "split_csv": str(Path(split_csv).resolve()) if split_csv else None,
                "split": split, "limit": limit, "preset": preset, "overrides": overrides,
                "resolution": fit_cfg.resolution, "config": fit_cfg.to_dict(),
                "config_hash": config_hash, "grid_hash": grid_hash, "num_vertices": nv,
                "quality": gate.to_dict(), "grid": grid_doc or grid_meta(tet_grid),
                "runner": runner, "workers": workers, "started_at": mf.now_iso(),
                "hostname": socket.gethostname(), "state": "running",
                "task_timeout": task_timeout, "worker_memory_mb": worker_memory_mb}
        mf.write_build_info(out_p, info)
        jobs = [ShapeJob(out=str(out_p), synset=r.synset, model_id=r.model_id,
                         path=str(r.path) if r.path is not None else None, split=r.split,
                         record=r.to_dict(), preset=preset, overrides=dict(overrides),
                         config_hash=config_hash, grid_hash=grid_hash, num_vertices=nv,
                         grid_file=grid_file, boundary=boundary, quality=gate.to_dict())
                for r in records]
        log.info(f"{len(jobs)} shapes from {source}: preset {preset}, R={fit_cfg.resolution}, "
                 f"{workers} worker(s), runner {runner}")
        todo, known_failed, to_fit, already = _partition(jobs, retry_failed)
        progress = _Progress(len(jobs), out_p)
        progress.add_done(already)
        for o in known_failed:
            progress.add(o)
        try:
            stopped = _run_jobs(todo, progress, cfg, out=out_p, config_hash=config_hash,
                                grid_hash=grid_hash, to_fit=to_fit, timeout=task_timeout)
        except BaseException:       # SIGTERM (Prefect's TerminationSignal, BuildInterrupted)
            set_interrupted()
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
                          max_failed=cfg.max_failed)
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
