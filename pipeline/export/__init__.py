"""Dataset layouts of other projects: the registry `tetrapipe export --format` and
`tetrapipe import --format` offer.

An exporter is one module with an export function (and optionally an import function) plus
one entry in `EXPORTERS`; the CLI's --format choices and help are read from it. Entries name
their functions as "module:function" strings, resolved on first use, so listing the formats
(the CLI's --help, a bad --format) imports neither torch nor the format's code.

The export function's contract, as the CLI calls it:
``export(out, dest, *, include_low_quality, split, progress, command, **options)`` ->
a list of the files written with a `summary` dict (keys "written", "splits"
{split: {synset: n}}, "warnings", "low_quality_included", "skipped_low_quality",
"skipped_failed", "not_done"; optional "all_csv_merge", "hierarchy", "resolution"), where
`options` are the format's own CLI options named in `Exporter.options` ("td_grid",
"merge_all_csv", "hierarchy"). The import function's: ``import_(src, out, grid_file, *,
meshes, force, progress, grid)`` -> a summary with `imported`, `failed`, `scored`,
`failures` and `to_dict()`.
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from typing import Callable


@dataclass(frozen=True)
class Exporter:
    """One dataset layout: its name (the --format value), a one-line description for --help,
    the phrase the CLI's summary names it by, and its functions ("module:function" or the
    callable itself)."""

    name: str
    description: str
    layout: str
    export: str | Callable
    import_: str | Callable | None = None
    options: frozenset[str] = field(default_factory=frozenset)

    def export_function(self) -> Callable:
        return _resolve(self.export)

    def import_function(self) -> Callable | None:
        return None if self.import_ is None else _resolve(self.import_)


def _resolve(ref: str | Callable) -> Callable:
    if callable(ref):
        return ref
    module, _, name = ref.partition(":")
    return getattr(importlib.import_module(module), name)


EXPORTERS: dict[str, Exporter] = {
    "td": Exporter(
        name="td",
        description="TetraDiffusion's layout (<synset>/<model_id>/mesh_data/sample.pth, "
                    "all.csv, tetrahedra/<R>/<R>_tets.npz)",
        layout="TetraDiffusion layout",
        export="tetrapipe.pipeline.export.td_export:export_td",
        import_="tetrapipe.pipeline.export.td:import_td",
        options=frozenset({"td_grid", "merge_all_csv", "hierarchy"})),
}


def export_formats() -> tuple[str, ...]:
    """The names of the registered exporters, in registration order."""
    return tuple(EXPORTERS)


def import_formats() -> tuple[str, ...]:
    """The names of the registered exporters that also read their layout back."""
    return tuple(n for n, e in EXPORTERS.items() if e.import_ is not None)


def format_help(formats) -> str:
    """`name: description` of each of `formats`, for the CLI's --format help."""
    return "; ".join(f"{n}: {EXPORTERS[n].description}" for n in formats)
