"""The `build-dataset` Prefect flow: a folder of meshes -> a validated dataset of fitted grids.

discover -> decide once per shape what it needs (ShapeJob.decide: fit, re-score, nothing) ->
one `fit-shape` task per shape to work on (ingest -> target views -> fit -> validate ->
write, in tetrapipe.flows.shape_job.process_shape) -> manifest -> report. The output folder
is the source of truth (tetrapipe.pipeline.manifest): done shapes get no task run (a done
record with older metrics is re-scored from its mesh.ply in a worker, tetrapipe.fitting.rescore:
still "skipped", counted in the summary's "rescored"), interrupted fits resume from their
checkpoint, failures are recorded per shape and never stop the batch.

This module holds the flow and its tasks only, and owns what the build writes besides the
records: manifest.jsonl (appended here as outcomes arrive, rebuilt at the end) and
failure.json (written here from a failed Outcome, cleared when a shape is fitted). The
parameters are flows.build_config.BuildConfig; the bounded scheduler and task runners are
flows.scheduling; the Outcome, failure rules and verdict are flows.outcomes; the per-shape
work is flows.shape_job; the artifacts' text is flows.build_summary; the command-line
driver is flows.build_cli.

Runners (`runner`):
- "process" (default): the tasks run in a ThreadPoolTaskRunner of `workers` threads, each
  handing its shape to a pipeline.workers.WorkerPool of `workers` long-lived one-core
  processes. A process that dies is replaced and its task retried (transient).
- "thread": the fit runs in the task threads themselves (debugging; one process).
- "dask": prefect-dask's DaskTaskRunner, on the cluster at `dask_address` or a local
  cluster of `workers` processes with one thread each.

No result cache: the folder is the cache (a done shape gets no task run at all); results
are persisted as JSON outcomes (paths, checksums, timings).
"""
from __future__ import annotations

import os
import shutil
import socket
import time
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import replace
from functools import partial
from pathlib import Path
from typing import Any, Callable, Iterator

from prefect import Flow, get_run_logger, task
from prefect.artifacts import create_markdown_artifact, create_table_artifact
from prefect.cache_policies import NO_CACHE
from prefect.client.orchestration import get_client
from prefect.context import FlowRunContext
from prefect.runtime import flow_run
from prefect.tasks import exponential_backoff

from tetrapipe.flows import scheduling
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
from tetrapipe.flows.outcomes import (  # noqa: F401  (re-exported)
    EXIT_FAILED,
    EXIT_PARTIAL,
    EXIT_TERMINATED,
    PARTIAL_STATE,
    RETRY_ALONE,
    BuildInterrupted,
    Outcome,
    _final_failure,
    _final_state,
    _Progress,
    build_verdict,
    should_retry,
)
from tetrapipe.flows.report import write_report
from tetrapipe.flows.scheduling import (  # noqa: F401  (re-exported)
    _POOLS,
    WORKER_PRELOAD,
    Batch,
    forget_task_run,
    set_interrupted,
    terminate_pools,
)
from tetrapipe.flows.shape_job import DONE, KNOWN_FAILED, LOG_KEY, ShapeJob, process_shape
from tetrapipe.pipeline import atomic
from tetrapipe.pipeline import manifest as mf
from tetrapipe.pipeline.grid import copy_grid_file, grid_meta
from tetrapipe.pipeline.lock import BuildLock, BuildLocked  # noqa: F401  (re-exported)
from tetrapipe.pipeline.shapenet import discover

FLOW_NAME = "build-dataset"
REPORT_NAME = "report.html"

__all__ = ["build_dataset", "BuildArgumentError", "BuildConfig", "BuildLocked",
           "BuildInterrupted", "progress_listener", "FLOW_NAME", "RUNNERS"]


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


# ------------------------------------------------------------------------- progress
#: the progress callbacks of the builds run in this context (progress_listener adds one; the
#: flow reads them once at its start and hands them to its _Progress)
_ON_EVENT: ContextVar[tuple[Callable[[dict], None], ...]] = ContextVar(
    "tetrapipe_build_progress", default=())


def _progress_callback() -> Callable[[dict], None] | None:
    """One callback calling each of progress_listener's (None without any). The flow names
    this function, not the ContextVar: Prefect pickles the flow function by value for the
    dask runner, and a ContextVar does not pickle."""
    fns = _ON_EVENT.get()
    if not fns:
        return None

    def each(event: dict) -> None:
        for fn in fns:
            try:
                fn(event)
            except Exception:  # a broken progress display must not break the build
                pass
    return each


@contextmanager
def progress_listener(fn: Callable[[dict], None]) -> Iterator[None]:
    """Call fn(event) as the builds started in this block go (nested listeners all hear
    them): {"event": "start"|"shape"|"done"|"end", "total", "completed", "outcome" (per
    shape, a dict), "counts"}. The CLI's progress bar uses it."""
    token = _ON_EVENT.set((*_ON_EVENT.get(), fn))
    try:
        yield
    finally:
        _ON_EVENT.reset(token)


# ------------------------------------------------------------------------- the tasks
def _retry_transient(task, task_run, state) -> bool:
    """Retry only transient errors (outcomes.should_retry); nothing while the build stops."""
    try:
        state.result()
    except BaseException as exc:
        return should_retry(exc, getattr(task_run, "run_count", 1) or 1,
                            scheduling.interrupted())
    return False


@task(name="fit-shape", task_run_name="fit {job.synset}/{job.model_id}", retries=3,
      retry_delay_seconds=exponential_backoff(backoff_factor=1),
      retry_condition_fn=_retry_transient, cache_policy=NO_CACHE,
      result_serializer="json", persist_result=True)
def fit_shape_task(job: ShapeJob, runner: str = "process", pool_id: str | None = None,
                   timeout: float | None = None) -> dict:
    """One shape: fit it (or re-score a done record with older metrics: job.todo) where
    the runner says (see module docstring); returns its Outcome as a dict. timeout: the
    wall-clock limit of the worker's call, s (process runner: the worker is killed past
    it; None/0: none)."""
    return _fit_one(job, runner, pool_id, timeout)


def _fit_one(job: ShapeJob, runner: str, pool_id: str | None, timeout: float | None) -> dict:
    if runner == "process":
        pool = scheduling.worker_pool(pool_id)
        return _show_log(pool.run(process_shape, job, timeout=timeout or None))
    return _show_log(process_shape(job))


def _show_log(outcome: dict) -> dict:
    """Send the shape's log lines (the fit's progress, warnings, timings, metrics, quality
    verdict or failure reason; bounded by the worker: shape_job.LOG_LINES) to the task run's
    logger, where the UI shows them, and drop them from the outcome (results stay small)."""
    lines = outcome.pop(LOG_KEY, None) or []
    log = get_run_logger()
    for level, text in lines:
        log.log(int(level), f"{mf.shape_key(outcome.get('synset'), outcome.get('model_id'))}: {text}",
                extra={FIT_LOG_RECORD: True})
    return outcome



def _chunk_run_name(parameters: dict) -> str:
    jobs = parameters["jobs"]
    return f"fit {len(jobs)} shapes from {jobs[0].key}"


@task(name="fit-shapes", task_run_name=_chunk_run_name, retries=0,
      result_serializer="json", persist_result=False)
def fit_shapes_task(jobs: list[ShapeJob], runner: str = "process", pool_id: str | None = None,
                    timeout: float | None = None) -> list[dict]:
    """Several shapes in one task run (`--shapes-per-task`): each as fit-shape would, one
    after the other (each with its own worker call and timeout). A shape whose fit raises is
    returned with status RETRY_ALONE: the flow hands it to a fit-shape task of its own, so
    its retries and final failure follow the one-shape rules and the other shapes of the
    chunk are not run again."""
    out = []
    for job in jobs:
        if scheduling.interrupted():
            raise BuildInterrupted("build stopped")
        try:
            out.append(_fit_one(job, runner, pool_id, timeout))
        except Exception as exc:
            out.append(Outcome(job.synset, job.model_id, RETRY_ALONE,
                               error=f"{type(exc).__name__}: {exc}").to_dict())
    return out


# ------------------------------------------------------------------------- the flow's steps
def _discover(cfg: BuildConfig, source: str):
    try:
        return discover(source, synsets=cfg.synsets and list(cfg.synsets),
                        split_csv=cfg.split_csv, split=cfg.split, limit=cfg.limit,
                        follow_symlinks=cfg.follow_symlinks)
    except (OSError, ValueError) as exc:
        raise BuildArgumentError(f"cannot discover shapes in {source}: {exc}") from None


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


def _partition(jobs: list[ShapeJob], retry_failed: bool
               ) -> tuple[list[ShapeJob], list[Outcome], int]:
    """(jobs to run, each with its decision (ShapeJob.decide: FIT or RESCORE), outcomes of
    the shapes whose deterministic failure for the same inputs is on record: not retried
    unless retry_failed, how many shapes are done and current). Done shapes with current
    metrics get no task run at all: a task run costs ~20-50 ms of Prefect bookkeeping, 20+
    minutes for a no-op rerun of 50,000 shapes; they are counted as skipped."""
    todo, known, done = [], [], 0
    for job in (j.decide(retry_failed) for j in jobs):
        if job.todo == DONE:
            done += 1
        elif job.todo == KNOWN_FAILED:
            known.append(Outcome(job.synset, job.model_id, "failed",
                                 reason=job.failure.get("reason"),
                                 message=f"failed before with the same inputs (not retried): "
                                         f"{job.failure.get('message')}"))
        else:
            todo.append(job)
        if job.retried:
            # start over: resuming the checkpoint of a diverged fit would diverge again
            shutil.rmtree(job.work, ignore_errors=True)
        elif job.record_key is not None and os.path.isdir(job.work):
            # a fit killed between writing its record and removing its work folder leaves
            # checkpoints of a finished shape: nothing will resume them
            shutil.rmtree(job.work, ignore_errors=True)
    return todo, known, done


class _Owner:
    """The flow's side of each outcome: the one writer of manifest.jsonl lines and of
    failure.json, then the progress counts. A callable for scheduling.Batch.on_outcome
    (returns True to stop: fail_fast) and, by `failure`, its on_failure."""

    def __init__(self, cfg: BuildConfig, out: Path, progress: _Progress, timeout: float):
        self.cfg, self.manifest, self.progress, self.timeout = cfg, mf.Manifest(out), progress, timeout

    def __call__(self, job: ShapeJob, o: Outcome) -> bool:
        if o.status == "failed":
            mf.write_failure(job.folder, synset=job.synset, model_id=job.model_id,
                             reason=o.reason, message=o.message, source=job.path,
                             config_hash=job.config_hash, grid_hash=job.grid_hash,
                             transient=o.transient, attempts=o.attempts or 1)
        elif o.status == "fitted":
            mf.clear_failure(job.folder)
        if o.status in ("fitted", "failed") or o.rescored:
            self.manifest.append(o.manifest_entry(job.split))
        self.progress.add(o)
        return self.cfg.fail_fast and o.status == "failed"

    def failure(self, job: ShapeJob, exc: BaseException) -> Outcome:
        """The failed Outcome of a task whose retries ran out (outcomes._final_failure)."""
        reason, msg, transient, attempts = _final_failure(exc, self.timeout,
                                                          self.cfg.worker_memory_mb,
                                                          fit_shape_task.retries)
        return Outcome(job.synset, job.model_id, "failed", folder=str(job.folder),
                       reason=reason, message=msg, transient=transient, attempts=attempts)


def _run(cfg: BuildConfig, todo: list[ShapeJob], owner: _Owner, timeout: float) -> bool:
    """Run the jobs to do (scheduling.run_jobs); True when fail_fast stopped the batch."""
    fit_task, chunk_task = fit_shape_task, fit_shapes_task
    if timeout and cfg.runner == "thread":
        # no worker process to kill here: Prefect's own task timeout (best effort). Not for
        # dask: a task copy made by with_options does not pickle; a Dask worker enforces no
        # limit (its own --lifetime / memory limits apply)
        fit_task = fit_shape_task.with_options(timeout_seconds=timeout)
        chunk_task = fit_shapes_task.with_options(timeout_seconds=timeout * cfg.shapes_per_task)
    # the cluster class again through its allow-list (imported once, at the flow's start)
    cluster_class = cfg.check_dask(deployed=_deployment_run()) if cfg.runner == "dask" else None
    batch = Batch(fit_task, chunk_task,
                  {"runner": cfg.runner, "pool_id": f"{os.getpid()}-{id(todo)}",
                   "timeout": timeout},
                  on_outcome=owner, on_failure=owner.failure,
                  stop=cfg.fail_fast and owner.progress.counts["failed"] > 0)
    try:
        return scheduling.run_jobs(todo, batch, cfg, to_fit=len(todo),
                                   cluster_class=cluster_class)
    finally:
        owner.progress.task_runs = batch.task_runs


def _grid(cfg: BuildConfig, out: Path, resolution: int):
    """(grid, grid_file, its build.json doc): the generated A15 grid, or (--grid) the
    dataset's own copy of the grid file."""
    if cfg.grid is None:
        tet_grid = grid_for(resolution, boundary=cfg.boundary)
        return tet_grid, None, grid_meta(tet_grid)
    copied = copy_grid_file(cfg.grid, out)
    tet_grid = grid_for(resolution, copied)
    return tet_grid, str(copied), {**grid_meta(tet_grid), "file": copied.name,
                                   "origin": str(Path(cfg.grid).resolve())}


def _build_info(cfg: BuildConfig, out: Path, overrides: dict, timeout: float) -> dict:
    """build.json's document at the start of a build (its keys are an interface): the
    config's parameters that it records, plus what they resolve to here."""
    fit_cfg = make_config(cfg.preset, overrides)
    p = cfg.to_params()
    info = {k: p[k] for k in ("synsets", "follow_symlinks", "split", "limit", "preset",
                              "runner", "workers", "worker_memory_mb")}
    info.update(source=str(Path(cfg.source).resolve()), out=str(out),
                split_csv=str(Path(cfg.split_csv).resolve()) if cfg.split_csv else None,
                overrides=overrides, resolution=fit_cfg.resolution, config=fit_cfg.to_dict(),
                config_hash=fit_cfg.hash(), quality=cfg.gate.to_dict(),
                started_at=mf.now_iso(), hostname=socket.gethostname(), state="running",
                task_timeout=timeout)
    return info


def _jobs(cfg: BuildConfig, out: Path, info: dict, records) -> list[ShapeJob]:
    """One ShapeJob per discovered shape, and info's grid keys filled in."""
    tet_grid, grid_file, info["grid"] = _grid(cfg, out, info["resolution"])
    info.update(grid_hash=tet_grid.hash, num_vertices=int(len(tet_grid.vertices)))
    base = ShapeJob(out=str(out), record={}, preset=cfg.preset, overrides=info["overrides"],
                    config_hash=info["config_hash"], grid_hash=info["grid_hash"],
                    num_vertices=info["num_vertices"], grid_file=grid_file,
                    boundary=cfg.boundary, quality=info["quality"])
    return [replace(base, record=r.to_dict(), overrides=dict(info["overrides"]))
            for r in records]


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
    progress.emit("end", summary=summary)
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

    The parameters are BuildConfig's fields, with the CLI options' names (each one's help
    is its field's metadata in tetrapipe.flows.build_config: `tetrapipe build --help`); they
    become the config on the first line, checked by it (BuildArgumentError), and are read
    from it only. The flow run's final state (build_verdict): Completed when every shape is
    done (low quality included); Completed named "Partial" (event prefect.flow-run.Partial)
    when some failed, at most max_failed of them; Failed when more failed, or none is done.
    A model folder without its mesh (reason missing_mesh) is skipped ("skipped_no_mesh"),
    not failed. Called as a function it returns the summary whatever the state
    (return_state=True: the state, whose result is the summary): {"done", "failed"
    (missing_mesh excluded), "stale", "pending", "low_quality" (status counts over the
    discovered shapes), "skipped_no_mesh", "fitted", "skipped", "rescored" (of the skipped,
    the done records re-scored for newer metrics), "failed_now" (this run), "state"
    (Completed | Partial | Failed), "state_message", "exit_code" (0 Completed,
    EXIT_PARTIAL 3, EXIT_FAILED 4), "max_failed", "failed_fraction", "stopped_early",
    "report", "manifest", "flow_run_id", ...}. Raises BuildLocked when another build
    holds OUT.
    """
    cfg = BuildConfig(**locals())           # the parameters, from here on only as cfg
    t0, log, on_event = time.perf_counter(), get_run_logger(), _progress_callback()
    set_interrupted(False)
    _tag_run(run_tags(cfg.preset, cfg.out))
    # a run of a deployment: dask_address and dask_cluster allow-listed
    overrides = cfg.check(deployed=_deployment_run())
    out_p = Path(cfg.out).absolute()
    try:        # a non-empty folder that no build made is not swept, nor built into
        mf.check_out_folder(out_p)
    except ValueError as exc:
        raise BuildArgumentError(str(exc)) from None
    out_p.mkdir(parents=True, exist_ok=True)
    info = _build_info(cfg, out_p, overrides, cfg.timeout(overrides.get("resolution")))
    with BuildLock(out_p, command=f"{FLOW_NAME} {info['source']} {out_p}") as lock, \
            mf.stat_cache(out_p, verify=cfg.verify) as scache:
        if lock.took_over is not None:
            log.warning(f"took over a stale lock ({lock.took_over.describe()})")
        swept = atomic.sweep_temps(out_p)     # leftovers of a killed writer; none is active now
        if swept:
            log.warning(f"removed {len(swept)} temp file(s) left by an interrupted write, "
                        f"e.g. {swept[0]}")
        records = _discover(cfg, info["source"])  # absolute paths: records survive a cwd change
        jobs = _jobs(cfg, out_p, info, records)
        mf.write_build_info(out_p, info)
        log.info(f"{len(jobs)} shapes from {info['source']}: preset {cfg.preset}, "
                 f"R={info['resolution']}, {cfg.workers} worker(s), runner {cfg.runner}")
        todo, known_failed, already = _partition(jobs, cfg.retry_failed)
        progress = _Progress(len(jobs), out_p, on_event=on_event)
        progress.add_done(already)
        for o in known_failed:
            progress.add(o)
        stopped = _run_or_mark(cfg, out_p, info, todo, progress)
        if stopped:
            log.warning(f"--fail-fast: stopped after the first failure; "
                        f"{len(jobs) - progress.completed} shapes not attempted")
        summary = _finish(out_p, records, info, cfg.gate, progress, stopped,
                          time.perf_counter() - t0, max_failed=cfg.max_failed)
        scache.prune_missing()
        _log_summary(summary, scache, len(jobs), cfg.verify)
        return _final_state(summary)


def _run_or_mark(cfg: BuildConfig, out: Path, info: dict, todo: list[ShapeJob],
                 progress: _Progress) -> bool:
    """_run, with build.json marked "interrupted" when it is stopped (SIGTERM: Prefect's
    TerminationSignal, BuildInterrupted)."""
    try:
        return _run(cfg, todo, _Owner(cfg, out, progress, info["task_timeout"]),
                    info["task_timeout"])
    except BaseException:
        set_interrupted()
        try:
            mf.write_build_info(out, {**info, "state": "interrupted",
                                      "finished_at": mf.now_iso()})
        except BaseException:
            pass
        get_run_logger().warning("build stopped: shapes in flight are not done (a rerun "
                                 "resumes them)")
        raise


def _log_summary(summary: dict, scache, shapes: int, verify: bool) -> None:
    log = get_run_logger()
    log.info(f"source and record checks: {scache.hits} from the stat cache, "
             f"{scache.misses} hashed" + (" (--verify)" if verify else ""))
    log.info(f"done {summary['done']}/{shapes} (low quality {summary['low_quality']}), "
             f"failed {summary['failed']}; fitted {summary['fitted']}, skipped "
             f"{summary['skipped']} (re-scored {summary['rescored']}) in "
             f"{summary['seconds']:.1f} s; report {summary['report']}")
    (log.info if summary["state"] == "Completed" else log.warning)(
        f"final state {summary['state']}: {summary['state_message']}")
