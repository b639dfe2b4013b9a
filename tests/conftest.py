"""Shared test set-up. The fixtures live in the project's pytest plugin (tetrapipe.flows.testing,
registered as the `pytest11` entry point `tetrapipe`); this loads it when the project is not
installed (a bare checkout on sys.path), so the suite runs either way."""
from __future__ import annotations


def pytest_configure(config):
    pm = config.pluginmanager
    if not (pm.has_plugin("tetrapipe") or pm.has_plugin("tetrapipe.flows.testing")):
        pm.import_plugin("tetrapipe.flows.testing")
    # Prefect's console log handler keeps the stderr it finds when Prefect sets up its logging
    # (at the first flow run). Set up first inside a test's CliRunner, it would keep that
    # runner's stream, closed after the test, and every later Prefect log line would fail
    # ("I/O operation on closed file", then a RecursionError in the handler's error path).
    from prefect.logging.configuration import setup_logging

    setup_logging()
