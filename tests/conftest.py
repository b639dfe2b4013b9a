"""Shared test set-up. The fixtures live in the project's pytest plugin (tetrapipe.flows.testing,
registered as the `pytest11` entry point `tetrapipe`); this loads it when the project is not
installed (a bare checkout on sys.path), so the suite runs either way."""
from __future__ import annotations


def pytest_configure(config):
    pm = config.pluginmanager
    if not (pm.has_plugin("tetrapipe") or pm.has_plugin("tetrapipe.flows.testing")):
        pm.import_plugin("tetrapipe.flows.testing")
