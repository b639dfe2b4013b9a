"""A new fit preset is one registration (tetrapipe.flows.presets.register_fit_preset): the
config check, the default task timeout and the CLI's --preset choices and help all read the
registry; a preset cannot be registered without a timeout."""
from __future__ import annotations

import importlib
from typing import get_args

import pytest
from typer.testing import CliRunner

from tetrapipe.fitting.config import FitConfig
from tetrapipe.flows import presets
from tetrapipe.flows.build_config import (
    TASK_TIMEOUTS,
    BuildArgumentError,
    BuildConfig,
    default_task_timeout,
)


@pytest.fixture
def quick_preset():
    """A temporary preset 'quick' (smoke's config, 123 s), removed afterwards, with the CLI
    module re-imported around it (its options are made when it is imported)."""
    import tetrapipe.flows.cli as cli

    presets.register_fit_preset("quick", FitConfig.smoke, "a test preset", 123.0)
    try:
        yield importlib.reload(cli)
    finally:
        del presets.FIT_PRESETS["quick"]
        importlib.reload(cli)


def _option(app, verb: str, name: str):
    """The click parameter `name` of command `verb` as typer makes it (what --help shows)."""
    import typer

    cmd = typer.main.get_command(app).commands[verb]
    return next(p for p in cmd.params if p.name == name)


def test_a_registered_preset_is_everywhere(quick_preset):
    assert BuildConfig("s", "o", preset="quick").preset == "quick"
    assert TASK_TIMEOUTS["quick"] == 123.0 and default_task_timeout("quick") == 123.0
    assert default_task_timeout("quick", 32) == 123.0 * 8          # (32 / smoke's 16)^3
    for verb in ("build", "serve", "deploy"):
        opt = _option(quick_preset.app, verb, "preset")
        assert "quick" in get_args(opt.type_descriptor.annotation), verb   # a --preset choice
        assert "quick (a test preset)" in opt.help, verb               # its description
    assert "quick 123" in _option(quick_preset.app, "build", "task_timeout").help
    res = CliRunner().invoke(quick_preset.app, ["build", "s", "o", "--preset", "nope"])
    assert res.exit_code == 2 and "quick" in res.output               # the choices listed


def test_without_the_registration_it_is_nowhere():
    import tetrapipe.flows.cli as cli

    assert "quick" not in TASK_TIMEOUTS
    with pytest.raises(BuildArgumentError, match="unknown preset"):
        BuildConfig("s", "o", preset="quick")
    with pytest.raises(BuildArgumentError, match="unknown preset"):
        default_task_timeout("quick")            # never some other preset's 72 h
    assert "quick" not in get_args(_option(cli.app, "build", "preset").type_descriptor.annotation)
    assert "quick" not in _option(cli.app, "build", "task_timeout").help


@pytest.mark.parametrize("timeout", [None, 0, -1.0, True])
def test_a_preset_needs_a_task_timeout(timeout):
    with pytest.raises((TypeError, ValueError)):
        presets.register_fit_preset("bad", FitConfig.smoke, "no timeout", timeout)
    assert "bad" not in presets.FIT_PRESETS
    with pytest.raises(TypeError):
        presets.FitPreset(FitConfig.smoke, "no timeout")    # no default: it must be given
