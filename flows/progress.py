"""A small rich progress bar on stderr for the CLI's long verbs (export, import, consolidate,
rescore), off when stderr is not a terminal or with --no-progress. `build` has its own
(flows/build_cli.py: it shares Prefect's console).

    with progress_bar("export", enabled=progress) as bar:
        export_td(..., progress=bar.update)          # bar.update(done, total)
"""
from __future__ import annotations

import sys
from contextlib import contextmanager
from typing import Iterator


class Bar:
    """update(done, total[, stage]) draws; a no-op when disabled."""

    def __init__(self, label: str, enabled: bool, stream=None):
        self.label = label
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = bool(enabled) and bool(getattr(self.stream, "isatty", lambda: False)())
        self._progress = None
        self._task = None

    def _start(self) -> None:
        from rich.console import Console
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        self._progress = Progress(TextColumn("[bold]{task.description}"), BarColumn(),
                                  MofNCompleteColumn(), TimeElapsedColumn(), TextColumn("ETA"),
                                  TimeRemainingColumn(),
                                  console=Console(file=self.stream), transient=False)
        self._progress.start()
        self._task = self._progress.add_task(self.label, total=None)

    def update(self, done: int, total: int | None = None, stage: str | None = None) -> None:
        if not self.enabled:
            return
        if self._progress is None:
            self._start()
        desc = self.label if stage is None else f"{self.label}: {stage}"
        self._progress.update(self._task, completed=done, total=total, description=desc)

    def stage(self, stage: str, done: int, total: int | None) -> None:
        """update() with the arguments in (stage, done, total) order (consolidate's callback)."""
        self.update(done, total, stage)

    def close(self) -> None:
        if self._progress is not None:
            self._progress.stop()
            self._progress = None


@contextmanager
def progress_bar(label: str, enabled: bool = True, stream=None) -> Iterator[Bar]:
    """A `Bar` for the duration of the block, stopped on the way out (errors included)."""
    bar = Bar(label, enabled, stream)
    try:
        yield bar
    finally:
        bar.close()


__all__ = ["Bar", "progress_bar"]
