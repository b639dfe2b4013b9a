"""pytest plugin (entry point `pytest11: tetrapipe`) for testing flows built on tetrapipe.

Fixtures:
- `toy_tree`: a session-wide toy ShapeNet-v2 tree (tetrapipe.toydata.toy: procedural airplane, car,
  chair, motorbike + pymeshlab's samples) in a temporary folder. Treat it as read-only.
- `toy_tree_bad`: the same with the malformed entries (missing mesh, garbage, no faces, NaN).
- `procedural_tree`: the procedural shapes only (no pymeshlab samples: quicker fits).
- `procedural_meshes`: {category: mesh path} of `procedural_tree`.
- `prefect_harness`: a session-wide Prefect test harness (temporary SQLite database and
  API server), with result storage in a temporary folder and analytics off.
- `smoke_config`: the "smoke" fit preset (seconds per shape, R=16).

Prefect and the fitting code are imported inside the fixtures (the one place in the project
where imports stay in functions on purpose): the plugin loads in every pytest run of an
environment with tetrapipe installed, and must cost nothing where its fixtures go unused.
"""
from __future__ import annotations

import os
from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def toy_tree(tmp_path_factory) -> Path:
    """Root of the toy ShapeNet-v2 tree (good shapes only)."""
    from tetrapipe.toydata.toy import make_toy_tree

    root = tmp_path_factory.mktemp("toy_tree")
    make_toy_tree(root, samples=True, bad=False)
    return root


@pytest.fixture(scope="session")
def toy_tree_bad(tmp_path_factory) -> Path:
    """Root of a toy tree that also holds the malformed entries (tetrapipe.toydata.toy.BAD_CASES)."""
    from tetrapipe.toydata.toy import make_toy_tree

    root = tmp_path_factory.mktemp("toy_tree_bad")
    make_toy_tree(root, samples=True, bad=True)
    return root


@pytest.fixture(scope="session")
def procedural_tree(tmp_path_factory) -> Path:
    """Root of a toy tree of the four procedural shapes only (quicker fits); read-only."""
    from tetrapipe.toydata.toy import make_toy_tree

    root = tmp_path_factory.mktemp("procedural_tree")
    make_toy_tree(root, samples=False, bad=False)
    return root


@pytest.fixture(scope="session")
def procedural_meshes(procedural_tree) -> dict[str, Path]:
    """{"airplane" | "car" | "chair" | "motorbike": mesh path} of `procedural_tree`."""
    return {p.parts[-3].removeprefix("toy_").rsplit("_", 1)[0]: p
            for p in sorted(procedural_tree.glob("*/*/models/model_normalized.obj"))}


@pytest.fixture(scope="session")
def prefect_harness(tmp_path_factory):
    """Run flows against a throwaway Prefect server and storage for the whole session."""
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    from prefect.settings import (
        PREFECT_LOCAL_STORAGE_PATH,
        PREFECT_SERVER_ANALYTICS_ENABLED,
        temporary_settings,
    )
    from prefect.testing.utilities import prefect_test_harness

    storage = tmp_path_factory.mktemp("prefect_storage")
    with temporary_settings(updates={PREFECT_LOCAL_STORAGE_PATH: str(storage),
                                     PREFECT_SERVER_ANALYTICS_ENABLED: False}):
        with prefect_test_harness(server_startup_timeout=120):
            yield storage


@pytest.fixture
def smoke_config():
    """The smoke fitting preset (a few seconds per shape on one core)."""
    from tetrapipe.flows.presets import fit_config

    return fit_config("smoke")
