"""What a shape's task ends with and what a build ends with: the `Outcome` of one shape, the
failure rules of a task whose retries ran out, the progress counts, and the final verdict
(state name, exit status) of the build.

Prefect-free at import (the worker processes import `Outcome`); the flow-side pieces import
Prefect where they run. Neither this module nor tetrapipe.flows.scheduling imports
tetrapipe.flows.build.
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Callable

from tetrapipe.pipeline.manifest import shape_key
from tetrapipe.pipeline.workers import WorkerDied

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
#: the status of a fit-shapes outcome whose shape raised (a transient error, a dead or killed
#: worker): the flow runs that shape again as a fit-shape task, with its retries
RETRY_ALONE = "retry-alone"
TRANSIENT = (WorkerDied, OSError, TimeoutError, MemoryError)
#: retried at most once, then recorded as a deterministic failure (reason timeout / too_large)
RETRY_ONCE = (TimeoutError, MemoryError)


class BuildInterrupted(BaseException):
    """The build was stopped by SIGTERM (the CLI exits EXIT_TERMINATED)."""


@dataclass
class Outcome:
    """One shape's result, from the worker or the flow. status: "fitted" | "skipped" |
    "failed" | RETRY_ALONE. Crosses the worker / Prefect boundary as `to_dict()` (JSON: the
    task's persisted result) and comes back by `from_dict`; one shape for all of them."""

    synset: str
    model_id: str
    status: str
    folder: str | None = None
    reason: str | None = None
    message: str | None = None
    record_key: str | None = None
    sample_sha256: str | None = None
    fit_seconds: float | None = None          # s
    task_seconds: float | None = None         # s
    resumed_from: int | None = None           # the checkpoint's iteration
    worker: dict | None = None
    transient: bool = False
    attempts: int | None = None               # of a failure: the task's tries
    rescored: bool = False
    rescored_from: int | None = None          # metrics versions of a re-score
    rescored_to: int | None = None
    rescore_error: str | None = None
    computed_at: str | None = None
    error: str | None = None                  # RETRY_ALONE: what the shape raised
    log: list | None = None                   # [[levelno, text], ...] for the task run's log

    @property
    def key(self) -> str:
        return shape_key(self.synset, self.model_id)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "Outcome":
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})

    def manifest_entry(self, split: str | None) -> dict[str, Any]:
        """The manifest.jsonl line of this outcome (a fitted or re-scored shape is "done")."""
        d = self.to_dict()
        d.pop("log", None)
        d["status"] = "failed" if self.status == "failed" else "done"
        d["split"] = split
        return d


# ------------------------------------------------------------------------- failure rules
def retry_once(exc: BaseException) -> bool:
    """A cause retried once only: a timeout, MemoryError, or a worker death that looks like
    memory exhaustion (SIGKILL: the OOM killer; SIGABRT: a C++ allocation failure)."""
    return isinstance(exc, RETRY_ONCE) or (isinstance(exc, WorkerDied) and exc.out_of_memory)


def should_retry(exc: BaseException, run_count: int, interrupted: bool) -> bool:
    """Retry only transient errors (dead worker, I/O; a timeout or an out-of-memory death
    once only: run_count <= 1); anything else fails at once; nothing while the build stops."""
    if interrupted or not isinstance(exc, TRANSIENT):
        return False
    return run_count <= 1 if retry_once(exc) else True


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


def _final_failure(exc: BaseException, timeout: float | None, memory_limit_mb: int | None,
                   retries: int = 3) -> tuple[str, str, bool, int]:
    """(reason, message, transient, attempts) of a task whose `retries` ran out. A timeout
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
    return reason, msg, True, 1 + retries


# ------------------------------------------------------------------------- the verdict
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


# ------------------------------------------------------------------------- progress
def _safe(fn: Callable[[dict], None] | None, event: dict) -> None:
    if fn is None:
        return
    try:
        fn(event)
    except Exception:  # a broken progress display must not break the build
        pass


@dataclass
class _Progress:
    """Counts outcomes; feeds the progress artifact, the `on_event` callback and the flow log.

    Holds counts only, no list of outcomes (the records on disk are the results), so the
    flow's memory stays flat in the number of shapes; the progress artifact is updated at
    most once per percent or every 10 s, not once per shape (50,000 API calls). on_event
    gets {"event": "start"|"shape"|"done"|"end", "total", "completed", "outcome" (a dict,
    per shape), "counts"}."""

    total: int
    out: Path
    on_event: Callable[[dict], None] | None = None
    completed: int = 0
    task_runs: int = 0
    counts: dict = field(default_factory=lambda: {"fitted": 0, "skipped": 0, "failed": 0,
                                                  "rescored": 0})

    def __post_init__(self) -> None:
        from prefect.artifacts import create_progress_artifact

        from tetrapipe.flows.artifacts import artifact_key, safe_artifact

        self._shown, self._shown_at = -1.0, 0.0
        self.artifact = safe_artifact(create_progress_artifact, progress=0.0,
                                      key=artifact_key("progress", self.out),
                                      description=f"shapes finished of {self.total} in {self.out}")
        self.emit("start")

    def emit(self, event: str, **kw) -> None:
        _safe(self.on_event, {"event": event, "total": self.total, "completed": self.completed,
                              "counts": dict(self.counts), **kw})

    def add_done(self, n: int) -> None:
        """n shapes found done and current (no task run): counted as skipped at once."""
        if n <= 0:
            return
        from prefect import get_run_logger

        self.counts["skipped"] += n
        self.completed += n
        get_run_logger().info(f"{n} shapes already done (records current): skipped")
        self._update(force=True)
        self.emit("done")

    def _update(self, force: bool = False) -> None:
        from prefect.artifacts import update_progress_artifact

        from tetrapipe.flows.artifacts import safe_artifact

        pct = 100.0 * self.completed / max(self.total, 1)
        now = time.monotonic()
        if self.artifact is not None and (force or pct - self._shown >= 1.0
                                          or now - self._shown_at >= 10.0
                                          or self.completed == self.total):
            safe_artifact(update_progress_artifact, self.artifact, progress=pct)
            self._shown, self._shown_at = pct, now

    def add(self, o: Outcome) -> None:
        self.counts[o.status] = self.counts.get(o.status, 0) + 1
        self.counts["rescored"] += bool(o.rescored)
        self.completed += 1
        _log_outcome(o)
        self._update()
        self.emit("shape", outcome=o.to_dict())


def _log_outcome(o: Outcome) -> None:
    from prefect import get_run_logger

    log = get_run_logger()
    if o.status == "failed":
        first = o.message.splitlines()[0] if o.message else ""
        log.warning(f"{o.key} failed: {o.reason}: {first}")
    elif o.status == "fitted":
        log.info(f"{o.key} fitted in {o.fit_seconds or 0:.1f} s"
                 + (f" (resumed from iteration {o.resumed_from})"
                    if o.resumed_from is not None else ""))
    elif o.rescored:
        log.info(f"{o.key} re-scored (metrics v{o.rescored_from} -> v{o.rescored_to}, "
                 "no refit)")
    elif o.rescore_error:
        log.warning(f"{o.key}: done, but re-scoring its older metrics failed (kept as they "
                    f"were): {o.rescore_error}")
