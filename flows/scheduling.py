"""The build's bounded scheduler and its task runners: at most 2 x workers task runs in
flight, results read as they finish and forgotten at once (flat flow memory: 50,000 task
runs), the worker pools of the process runner, the Dask cluster of the dask runner, and the
stop flag SIGTERM sets. No rule about shapes lives here: the tasks to submit, what an
outcome means and what a failure records are passed in (tetrapipe.flows.build); this module
does not import it.
"""
from __future__ import annotations

import importlib
import os
import queue
import threading
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Callable, Iterator

from prefect import get_run_logger
from prefect.client.orchestration import get_client
from prefect.context import FlowRunContext
from prefect.task_runners import ThreadPoolTaskRunner
from prefect_dask import DaskTaskRunner

from tetrapipe.flows.build_config import BuildConfig, dask_address_canonical
from tetrapipe.flows.outcomes import RETRY_ALONE, BuildInterrupted, Outcome
from tetrapipe.flows.worker_init import WORKER_INITIALIZERS
from tetrapipe.pipeline.workers import WorkerConfig, WorkerPool

#: imported by each worker process at start-up (torch, Mitsuba, the fit), off the first shape
WORKER_PRELOAD = ("tetrapipe.flows.shape_job", "tetrapipe.fitting.fit", "tetrapipe.fitting.record")

# ------------------------------------------------------------------------- stopping
_POOLS: dict[str, WorkerPool] = {}      # pool id -> a running build's worker pool (process runner)
#: set while a build of this process is stopping (SIGTERM): nothing is retried
_INTERRUPTED = threading.Event()


def set_interrupted(on: bool = True) -> None:
    """Mark the builds of this process as stopping (or not): nothing is retried. The flow
    calls this instead of naming the Event: Prefect pickles the flow function by value for
    the dask runner, and an Event does not pickle."""
    _INTERRUPTED.set() if on else _INTERRUPTED.clear()


def interrupted() -> bool:
    """True while a build of this process is stopping."""
    return _INTERRUPTED.is_set()


def worker_pool(pool_id: str | None) -> WorkerPool:
    """The running worker pool `pool_id` of this process (process runner)."""
    pool = _POOLS.get(pool_id or "")
    if pool is None:
        raise RuntimeError(f"no worker pool {pool_id!r} in this process")
    return pool


def terminate_pools() -> None:
    """Kill the worker processes of every running build of this process (the last resort of
    a SIGTERM that the flow did not honour in time)."""
    for pool in list(_POOLS.values()):
        try:
            pool.terminate()
        except BaseException:
            pass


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


# ------------------------------------------------------------------------- the scheduler
@dataclass
class Batch:
    """What run_jobs submits and how it hands results back. fit_task(job=..., **common) runs
    one shape, chunk_task(jobs=[...], **common) several (shapes_per_task K > 1); both return
    Outcome dicts. on_outcome(job, Outcome) takes every final outcome (a RETRY_ALONE one
    never reaches it: the shape runs again alone); on_failure(job, exc) -> Outcome turns a
    task whose retries ran out into the shape's failure. task_runs counts the submissions."""

    fit_task: Any
    chunk_task: Any
    common: dict
    on_outcome: Callable[[Any, Outcome], bool]     # True: stop submitting (fail_fast)
    on_failure: Callable[[Any, BaseException], Outcome]
    task_runs: int = 0
    alone: list = field(default_factory=list)       # shapes of a chunk that raised
    inflight: dict = field(default_factory=dict)    # future -> (job, chunk)
    stop: bool = False


def _next_work(batch: Batch, chunks: Iterator, singles: Iterator):
    """(job, None) or (None, chunk) to submit next, or None when there is nothing left."""
    if batch.alone:
        return batch.alone.pop(0), None
    chunk = next(chunks, None)
    if chunk is not None:
        return None, chunk
    job = next(singles, None)
    return None if job is None else (job, None)


def _submit(tr, batch: Batch, done_q: queue.Queue, work, deferred: bool) -> None:
    job, chunk = work
    with _sigterm_deferred(deferred):
        if chunk is not None:
            fut = tr.submit(batch.chunk_task, {"jobs": chunk, **batch.common})
        else:
            fut = tr.submit(batch.fit_task, {"job": job, **batch.common})
    batch.task_runs += 1
    batch.inflight[fut] = (job, chunk)
    fut.add_done_callback(done_q.put)


def _collect(tr, batch: Batch, fut, deferred: bool) -> None:
    """Read one finished future, forget its task run, hand its outcomes on."""
    job, chunk = batch.inflight.pop(fut)
    try:
        # dask: a SIGTERM of this process waits until the result is in, so that an
        # exception out of result() is the shape's, never the signal's
        with _sigterm_deferred(deferred):
            res = fut.result()
        forget_task_run(tr, fut, res)
    except BaseException as exc:       # retries exhausted, or not retryable
        forget_task_run(tr, fut, None)
        if interrupted():
            raise BuildInterrupted("build stopped") from None
        if chunk is not None:          # the chunk task itself died: each shape alone
            batch.alone.extend(chunk)
            return
        res = batch.on_failure(job, exc).to_dict()
    for o in map(Outcome.from_dict, res if chunk is not None else [res]):
        one = job if chunk is None else next(j for j in chunk if j.key == o.key)
        if o.status == RETRY_ALONE:
            batch.alone.append(one)
        else:
            batch.stop = batch.on_outcome(one, o) or batch.stop


def run_jobs(todo: list, batch: Batch, cfg: BuildConfig, *, to_fit: int | None = None,
             cluster_class: type | None = None) -> bool:
    """Run the jobs as tasks, at most 2 x workers task runs in flight; returns True when
    on_outcome asked to stop (fail_fast). shapes_per_task 1: a fit-shape task per shape;
    K > 1: a chunk task per K shapes (K times fewer task runs, less Prefect bookkeeping per
    shape), whose shapes that raised run again alone as fit-shape tasks."""
    pool_id = batch.common["pool_id"]
    k, deferred = cfg.shapes_per_task, cfg.runner == "dask"
    limit = max(2 * cfg.workers, 2)
    chunks = iter([todo[i:i + k] for i in range(0, len(todo), k)] if k > 1 else [])
    singles = iter(todo) if k == 1 else iter(())
    with _task_runner(cfg.runner, cfg.workers, cfg.dask_address, pool_id, to_fit,
                      cfg.worker_memory_mb, cluster_class=cluster_class,
                      cluster_kwargs=cfg.dask_cluster_kwargs, adapt=cfg.dask_adapt) as tr:
        done_q: queue.Queue = queue.Queue()
        while True:
            while not batch.stop and len(batch.inflight) < limit:
                work = _next_work(batch, chunks, singles)
                if work is None:
                    break
                _submit(tr, batch, done_q, work, deferred)
            if not batch.inflight:
                return batch.stop
            _collect(tr, batch, done_q.get(), deferred)
