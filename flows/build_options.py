"""The command-line options of `tetrapipe build`, `serve` and `deploy`, made from BuildConfig's
fields: each field's option spelling, value type, metavar and help live in its dataclass
field metadata (tetrapipe.flows.build_config._param), so a build parameter is spelled once.

`config_options(names, ...)` decorates a command whose own parameters come first and whose
`**fields` receives the generated ones: it sets the function's `__signature__`, which typer
reads (inspect.signature honours it). The --preset choices and help, and --task-timeout's
help, are read from the preset registry (flows.presets.FIT_PRESETS) when the command is
defined.
"""
from __future__ import annotations

import inspect
from dataclasses import MISSING, fields
from pathlib import Path
from typing import Any, Callable, Literal, Optional, Sequence

import typer

from tetrapipe.flows.build_config import RUNNERS, TASK_TIMEOUTS, BuildConfig
from tetrapipe.flows.presets import FIT_PRESETS, fit_presets_help
from tetrapipe.pipeline.grid import BOUNDARIES

#: a field's kind -> its option's annotation (the choices: the registries when the command
#: is defined, i.e. when tetrapipe.flows.cli is imported)
_KINDS: dict[str, Callable[[], Any]] = {
    "path": lambda: Path, "int": lambda: int, "float": lambda: float, "str": lambda: str,
    "strs": lambda: list[str], "flag": lambda: bool,
    "preset": lambda: Literal[tuple(FIT_PRESETS)],
    "runner": lambda: Literal[RUNNERS],
    "boundary": lambda: Literal[BOUNDARIES],
}
_FIELDS = {f.name: f for f in fields(BuildConfig)}


def task_timeouts_help() -> str:
    """'toy 3600, smoke 900, ...': every preset's default task timeout, s."""
    return ", ".join(f"{name} {t:g}" for name, t in TASK_TIMEOUTS.items())


def option_help(name: str, deployed: bool = False, prefix: str = "") -> str:
    """The help of field `name`'s option; deployed: with what a deployment's runs add."""
    meta = _FIELDS[name].metadata
    text = meta["help"].replace("{presets}", fit_presets_help()).replace(
        "{timeouts}", task_timeouts_help())
    if deployed and meta["deployed"]:
        text += f"; {meta['deployed']}"
    return prefix + text


def _parameter(name: str, *, argument: bool, deployed: bool, prefix: str,
               no_defaults: bool) -> inspect.Parameter:
    f = _FIELDS[name]
    meta = f.metadata
    annotation = _KINDS[meta["kind"]]()
    help_text = option_help(name, deployed, prefix)
    default = None if no_defaults or f.default is MISSING else f.default
    if argument:
        info = typer.Argument(..., help=help_text)
    else:
        decls = [meta["cli"] or "--" + name.replace("_", "-")]
        kw = dict(help=help_text, **meta["bounds"])
        if meta["kind"] == "flag" and not no_defaults:
            kw["metavar"] = ""         # an on/off flag: no value type shown (cli._flag)
        elif meta["metavar"]:
            kw["metavar"] = meta["metavar"]
        info = typer.Option(default, *decls, **kw)
        if default is None:
            annotation = Optional[annotation]
    return inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, default=info,
                             annotation=annotation)


def config_options(names: Sequence[str], *, arguments: Sequence[str] = (), own_first: int = 0,
                   deployed: bool = False, prefix: str = "", no_defaults: bool = False):
    """Decorate a typer command `fn(<own parameters>, **fields)`: its signature becomes
    `arguments` (fields as positional arguments), its first `own_first` parameters, the
    options of the fields `names`, then its other parameters. deployed / prefix: the help
    of a deployment's options; no_defaults: every option defaults to None (a deployment
    keeps only the values given)."""
    def wrap(fn):
        own = [p for p in inspect.signature(fn).parameters.values()
               if p.kind is not inspect.Parameter.VAR_KEYWORD]
        common = dict(deployed=deployed, prefix=prefix, no_defaults=no_defaults)
        args = [_parameter(n, argument=True, **common) for n in arguments]
        opts = [_parameter(n, argument=False, **common) for n in names]
        params = [*args, *own[:own_first], *opts, *own[own_first:]]
        fn.__signature__ = inspect.Signature(
            [p.replace(kind=inspect.Parameter.POSITIONAL_OR_KEYWORD) for p in params])
        return fn
    return wrap
