"""`tetrapipe build`'s driver: check the parameters (BuildConfig) and the lock before
Prefect starts, run the build-dataset flow with a progress bar and SIGTERM handling, print
the summary and return the exit status. tetrapipe.flows.cli's `build` verb calls `run_build_cli`."""
from __future__ import annotations

import json
import logging
import os
import signal
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from prefect import tags
from rich.console import Console
from rich.default_styles import DEFAULT_STYLES
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.theme import Theme

import tetrapipe.flows.build as build_flow
from tetrapipe.flows.build import EXIT_TERMINATED, BuildInterrupted, progress_listener, run_tags
from tetrapipe.flows.build_config import BuildArgumentError, BuildConfig
from tetrapipe.flows.deploy import HEARTBEAT_ENV, HEARTBEAT_S
from tetrapipe.pipeline.lock import BuildLock, BuildLocked

#: printed when a command runs its flow on a temporary Prefect server (no PREFECT_API_URL)
TEMPORARY_SERVER_NOTE = (
    "note: no PREFECT_API_URL: starting a temporary Prefect server for this run (tens of "
    "seconds; its runs vanish with it). A persistent one avoids both: `prefect server start`, "
    "then PREFECT_API_URL=http://127.0.0.1:4200/api")


def split_list(values: list[str] | None) -> list[str] | None:
    """--synsets a,b --synsets c -> [a, b, c]."""
    if not values:
        return None
    return [v for item in values for v in item.split(",") if v.strip()] or None


def _prefect_console_handlers() -> list:
    """Prefect's console log handlers, on whichever loggers its logging config put them."""
    from prefect.logging.handlers import PrefectConsoleHandler

    loggers = [logging.getLogger(), *(lg for lg in logging.Logger.manager.loggerDict.values()
                                      if isinstance(lg, logging.Logger))]
    found: list = []
    for lg in loggers:
        found += [h for h in lg.handlers if isinstance(h, PrefectConsoleHandler) and h not in found]
    return found


def _no_fit_log(record: logging.LogRecord) -> bool:
    return not getattr(record, build_flow.FIT_LOG_RECORD, False)


@contextmanager
def fit_logs_off_console() -> Iterator[None]:
    """While a CLI build runs, the shapes' fit logs (up to 200 lines a shape, tagged by
    tetrapipe.flows.build._show_log) stay off Prefect's console handlers: they reach the
    run's API log, which the UI shows per task run, and the terminal keeps one line a shape."""
    handlers = _prefect_console_handlers()
    for h in handlers:
        h.addFilter(_no_fit_log)
    try:
        yield
    finally:
        for h in handlers:
            h.removeFilter(_no_fit_log)


class ProgressBar:
    """rich progress bar with ETA on stderr, fed by progress_listener events.

    Prefect's log lines and the bar share one rich Console while the bar is live (the bar is
    drawn on the console of Prefect's first console handler, and every other one is pointed at
    it): rich then prints each log line above the bar. With two consoles on one terminal, log
    lines were glued onto the bar's line."""

    def __init__(self, enabled: bool):
        self.enabled = enabled
        self.progress = None
        self.task_id = None
        self._swapped: list = []            # (handler, its own console) while the bar is live
        self._themed: Console | None = None  # the console the bar's styles were pushed on

    def _console(self) -> Console:
        handlers = [h for h in _prefect_console_handlers() if hasattr(h, "console")]
        if not handlers:
            return Console(stderr=True)
        console = handlers[0].console
        # Prefect's console has its own theme without rich's defaults: add the bar's styles
        console.push_theme(Theme({k: v for k, v in DEFAULT_STYLES.items()
                                  if k.startswith(("bar.", "progress."))}))
        self._themed = console
        for h in handlers[1:]:
            self._swapped.append((h, h.console))
            h.console = console
        return console

    def __call__(self, ev: dict) -> None:
        if not self.enabled:
            return
        if ev["event"] == "start":
            self.progress = Progress(TextColumn("[bold]build"), BarColumn(), MofNCompleteColumn(),
                                     TextColumn("{task.fields[counts]}"), TimeElapsedColumn(),
                                     TextColumn("ETA"), TimeRemainingColumn(),
                                     console=self._console(), transient=False)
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
        for h, console in self._swapped:
            h.console = console
        self._swapped = []
        if self._themed is not None:
            self._themed.pop_theme()
            self._themed = None


@contextmanager
def stop_on_sigterm(grace_s: float = 25.0) -> Iterator[None]:
    """While the build runs, SIGTERM stops it: BuildInterrupted unwinds the flow (worker
    processes killed, records as they are, the lock released); should that take more than
    grace_s, the workers are killed and the process exits EXIT_TERMINATED anyway."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    armed = threading.Event()

    def last_resort() -> None:
        time.sleep(grace_s)
        build_flow.terminate_pools()
        print(f"error: build stopped by SIGTERM (forced after {grace_s:g} s)", file=sys.stderr,
              flush=True)
        os._exit(EXIT_TERMINATED)     # the kernel releases the flock on OUT/.lock

    def handler(signum, frame):
        build_flow.set_interrupted()
        if not armed.is_set():
            armed.set()
            threading.Thread(target=last_resort, name="sigterm-deadline", daemon=True).start()
        raise BuildInterrupted(f"stopped by signal {signum}")

    old = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def command_config(**fields) -> BuildConfig:
    """The BuildConfig of `tetrapipe build`'s options (repeatable --synsets split at commas,
    an empty --quality list as none, the grid file's path made absolute)."""
    fields.update(synsets=split_list(fields.get("synsets")), quality=fields.get("quality") or None)
    if fields.get("grid"):
        fields["grid"] = str(Path(fields["grid"]).absolute())
    return BuildConfig(**fields)


def run_build_cli(cfg: BuildConfig | None = None, *, progress=True, as_json=False, echo=print,
                  err=None, **fields) -> int:
    """`tetrapipe build`: validate, refuse a locked OUT, run the flow, print the summary.
    cfg: the build's config, or its fields as keyword arguments (command_config).

    Returns the exit status, agreeing with the flow run's final state (build_verdict):
    0 all shapes done (state Completed; low quality included, model folders without a mesh
    skipped), EXIT_PARTIAL 3 some failed, at most max_failed of them (state Partial, type
    COMPLETED), EXIT_FAILED 4 more than max_failed failed or none is done (state Failed),
    2 bad arguments or OUT locked by another build, EXIT_TERMINATED 143 stopped by SIGTERM
    (shapes in flight are not done; a rerun resumes them).
    """
    err = err or (lambda m: print(m, file=sys.stderr))
    try:
        cfg = cfg if cfg is not None else command_config(**fields)
        cfg.check()
        if Path(cfg.out).is_dir():          # refuse early, before Prefect starts
            BuildLock(cfg.out).acquire().release()
    except (BuildArgumentError, BuildLocked) as exc:
        err(f"error: {exc}")
        return 2
    from prefect.settings import PREFECT_API_URL

    if PREFECT_API_URL.value():
        # heartbeats: the lost-run automation (tetrapipe deploy) then covers CLI runs too,
        # which carry its tag (run_tags)
        os.environ.setdefault(HEARTBEAT_ENV, str(HEARTBEAT_S))
    else:
        err(TEMPORARY_SERVER_NOTE)
    bar = ProgressBar(progress)
    try:
        with stop_on_sigterm(), progress_listener(bar), tags(*run_tags(cfg.preset, cfg.out)), \
                fit_logs_off_console():
            # by module attribute: a test replaces the flow to see that it never starts
            summary = build_flow.build_dataset(**cfg.to_params())
    except (BuildArgumentError, BuildLocked) as exc:
        err(f"error: {exc}")
        return 2
    except BuildInterrupted:
        bar.close()
        err(f"error: build of {cfg.out} stopped by SIGTERM: finished shapes are kept, shapes in "
            "flight are not done (rerun the same command to resume them)")
        return EXIT_TERMINATED
    finally:
        bar.close()
    if as_json:
        echo(json.dumps(summary, indent=2, sort_keys=True))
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
