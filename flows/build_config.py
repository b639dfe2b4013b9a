"""The parameters of a dataset build, validated once: `BuildConfig`.

One frozen dataclass whose fields are the `build-dataset` flow's parameters (same names, same
defaults), shared by the three places that take them: the CLI (`tetrapipe build`, checked
before Prefect starts), the flow itself (a deployment run passes them by name) and
`tetrapipe deploy` (a deployment's defaults, tetrapipe.flows.deploy.build_defaults). Every refusal is a
`BuildArgumentError` (a ValueError; the CLI exits 2) whose message names the parameter.

Three levels of checks:
- construction (`__post_init__`): the values alone (preset, runner, resolution, counts,
  limits, quality thresholds, boundary, max_failed, shapes_per_task; normalised in place:
  paths as str, lists as tuples, max_failed float, shapes_per_task int). No file is read;
- `check_paths()`: against this machine's files: SOURCE a folder, OUT creatable and
  writable, neither inside the other nor around another build, the split CSV there, the
  grid file readable (its R becomes the resolution: `fit_overrides`);
- `check_dask(deployed)`: the scheduler address against the allow-list.
A deployment's defaults get the value checks, the path checks that need no file of this
machine, and the allow-list (`check_deployment_defaults`).
"""
from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from tetrapipe.flows.presets import FIT_PRESETS, fit_config
from tetrapipe.pipeline import manifest as mf
from tetrapipe.pipeline.grid import BOUNDARIES, load_grid, make_grid, resolve_grid
from tetrapipe.pipeline.lock import LOCK_NAME, read_lock

RUNNERS = ("thread", "process", "dask")
PRESETS = tuple(FIT_PRESETS)
#: comma-separated host:port list of the Dask schedulers a build may use (the deployment's
#: environment sets it); a deployment run refuses any other `dask_address`
DASK_ALLOW_ENV = "TETRAPIPE_DASK_ALLOW"
#: default wall-clock limit of one shape task per preset, s (generous: about 10x the measured
#: time per shape on one CPU core: smoke seconds, toy about a minute, fast 81-360 s, paper
#: 6.8 h), scaled by (R / the preset's R)^3 for a larger --resolution
TASK_TIMEOUTS = {"oracle": 600.0, "smoke": 900.0, "toy": 3600.0, "fast": 3 * 3600.0,
                 "paper": 72 * 3600.0}
#: fields holding paths (a deployment makes them absolute: its runs start in a temp folder)
PATH_FIELDS = ("source", "out", "split_csv", "grid")


class BuildArgumentError(ValueError):
    """Bad build parameters (the CLI exits 2)."""


# ------------------------------------------------------------------------- single checks
def check_max_failed(max_failed) -> float:
    """max_failed as a float fraction in [0, 1] (BuildArgumentError otherwise)."""
    try:
        v = float(max_failed)
    except (TypeError, ValueError):
        v = float("nan")
    if isinstance(max_failed, bool) or not 0.0 <= v <= 1.0:
        raise BuildArgumentError(f"max_failed must be a fraction in [0, 1] of the shapes, "
                                 f"got {max_failed!r}")
    return v


def check_shapes_per_task(k) -> int:
    """shapes_per_task as an int >= 1 (BuildArgumentError otherwise)."""
    if isinstance(k, bool) or not isinstance(k, (int, str)) or not str(k).strip().isdigit() \
            or int(k) < 1:
        raise BuildArgumentError(f"shapes_per_task must be an integer >= 1, got {k!r}")
    return int(k)


def default_task_timeout(preset: str, resolution: int | None = None) -> float:
    """The default wall-clock limit (s) of one shape task of a build (TASK_TIMEOUTS)."""
    base = TASK_TIMEOUTS.get(preset, max(TASK_TIMEOUTS.values()))
    if resolution:
        own = make_config(preset).resolution
        base *= max(1.0, (int(resolution) / own) ** 3)
    return float(base)


def make_config(preset: str, overrides: dict | None = None):
    """FitConfig of a build: a preset plus keyword overrides (e.g. resolution, seed)."""
    return fit_config(preset, **(overrides or {}))


_GRIDS: dict[tuple, object] = {}     # per-process grid cache: a worker fits many shapes


def grid_for(resolution: int, grid_file: str | Path | None = None, boundary: str = "cube"):
    """The build's grid, cached per process: the generated A15 grid of R (cube or Quartet
    boundary), or (a build with --grid) the dataset's copy of the grid file."""
    key = (resolution, None if grid_file is None else str(grid_file), boundary)
    g = _GRIDS.get(key)
    if g is None:
        g = _GRIDS[key] = (make_grid(resolution, boundary=boundary) if grid_file is None
                           else load_grid(grid_file))
    return g


def _dask_key(addr: str) -> tuple[str, str, int] | None:
    """(scheme, host, port) of a scheduler address: tcp://h:p, tls://h:p or h:p (port
    8786 by default), None when unparseable."""
    addr = addr.strip()
    if not addr:
        return None
    if "://" not in addr:
        addr = "tcp://" + addr
    try:
        u = urlsplit(addr)
        port = u.port or 8786
    except ValueError:
        return None
    if not u.hostname or u.path not in ("", "/"):
        return None
    return u.scheme.lower(), u.hostname.lower(), port


def dask_allow_list(value: str | None = None) -> list[str]:
    """The allowed scheduler addresses: value, else env TETRAPIPE_DASK_ALLOW."""
    value = os.environ.get(DASK_ALLOW_ENV, "") if value is None else value
    return [a.strip() for a in value.split(",") if a.strip()]


def check_dask_address(address: str | None, deployed: bool = False,
                       allow: str | None = None) -> None:
    """Refuse (BuildArgumentError) a Dask scheduler address that is not on the allow-list
    (`allow`, else env TETRAPIPE_DASK_ALLOW): a Dask scheduler runs whatever pickled code it
    is sent, so a parameter must not point a build at an arbitrary one. Without an
    allow-list, a deployment run (deployed=True) takes no address at all (a local cluster
    only); a build started from the command line takes the address its user gives."""
    if not address:
        return
    allowed = dask_allow_list(allow)
    key = _dask_key(address)
    if key is None:
        raise BuildArgumentError(f"dask_address {address!r} is not a scheduler address "
                                 "(tcp://HOST:PORT)")
    if not allowed:
        if deployed:
            raise BuildArgumentError(
                f"dask_address {address!r} refused: the deployment allows no Dask scheduler "
                f"(set {DASK_ALLOW_ENV}=host:port on its workers)")
        return
    if key not in {_dask_key(a) for a in allowed}:
        raise BuildArgumentError(f"dask_address {address!r} is not on the allow-list "
                                 f"{DASK_ALLOW_ENV}={','.join(allowed)}")


def _is_within(path: Path, root: Path) -> bool:
    return path == root or root in path.parents


def _is_build(folder: Path, files: set[str] | None = None) -> bool:
    """folder holds a build's output: build.json, or a build lock in its JSON form (a bare
    ".lock" is anybody's). files: the folder's file names, when already listed."""
    has = (lambda n: n in files) if files is not None else (lambda n: (folder / n).is_file())
    return has(mf.BUILD_INFO_NAME) or (has(LOCK_NAME) and read_lock(folder) is not None)


def check_out_path(source, out, nested_builds: bool = True) -> None:
    """Refuse (BuildArgumentError) an OUT that overlaps SOURCE or another build's output,
    after resolving real paths: OUT inside SOURCE (discovery would pick up the build's own
    mesh.ply files), OUT containing SOURCE, and (nested_builds: checks the filesystem) OUT
    inside or around another build's output folder (the sweep of leftover temp files at
    the start of a build would delete the other build's in-flight ones)."""
    src, o = Path(source).expanduser().resolve(), Path(out).expanduser().resolve()
    if o == src:
        raise BuildArgumentError("out must differ from source")
    if _is_within(o, src):
        raise BuildArgumentError(f"out {out} is inside source {source} (real path {o}): "
                                 "discovery would read the build's own records as shapes")
    if _is_within(src, o):
        raise BuildArgumentError(f"out {out} contains source {source} (real path {src}): "
                                 "pick an output folder outside the source tree")
    if not nested_builds:
        return
    for parent in o.parents:
        if _is_build(parent):
            raise BuildArgumentError(f"out {out} is inside another build's output {parent}: "
                                     "builds must not nest")
    if o.is_dir():
        for folder, _dirs, files in os.walk(o):
            if folder != str(o) and _is_build(Path(folder), set(files)):
                raise BuildArgumentError(f"out {out} contains another build's output "
                                         f"{folder}: builds must not nest")


def check_out_writable(out) -> None:
    """Refuse (BuildArgumentError) an OUT the build could not create or write: checked
    before anything starts (no Prefect server, no lock), so the error is a message."""
    o = Path(out).expanduser().absolute()
    probe = o
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    if not probe.is_dir():
        raise BuildArgumentError(f"out {out}: {probe} is not a folder")
    if not os.access(probe, os.W_OK | os.X_OK):
        what = f"out {out} is not writable" if probe == o else \
            f"out {out} cannot be created: {probe} is not writable"
        raise BuildArgumentError(what)


def _tuple(values) -> tuple[str, ...] | None:
    return None if values is None else tuple(str(v) for v in values)


# ------------------------------------------------------------------------- the config
@dataclass(frozen=True)
class BuildConfig:
    """The build-dataset flow's parameters (see tetrapipe.flows.build.build_dataset for each one),
    value-checked on construction (BuildArgumentError). source / out are None only in a
    deployment's defaults, whose runs pass them."""

    source: str | None
    out: str | None
    resolution: int | None = None
    preset: str = "toy"
    synsets: tuple[str, ...] | None = None
    split_csv: str | None = None
    split: str | None = None
    limit: int | None = None
    workers: int = 1
    runner: str = "process"
    dask_address: str | None = None
    fail_fast: bool = False
    retry_failed: bool = False
    quality: tuple[str, ...] | None = None
    seed: int | None = None
    task_timeout: float | None = None
    worker_memory_mb: int | None = None
    grid: str | None = None
    boundary: str = "cube"
    verify: bool = False
    follow_symlinks: bool = False
    max_failed: float = 1.0
    shapes_per_task: int = 1

    def __post_init__(self) -> None:
        norm = {k: None if getattr(self, k) is None else str(getattr(self, k))
                for k in PATH_FIELDS}
        norm.update(synsets=_tuple(self.synsets), quality=_tuple(self.quality),
                    max_failed=check_max_failed(self.max_failed),
                    shapes_per_task=check_shapes_per_task(self.shapes_per_task))
        for k, v in norm.items():
            object.__setattr__(self, k, v)     # frozen: normalised once, here
        if self.preset not in PRESETS:
            raise BuildArgumentError(f"unknown preset {self.preset!r} ({', '.join(PRESETS)})")
        r = self.resolution
        if r is not None and (r < 4 or r % 4):
            raise BuildArgumentError(f"resolution must be a positive multiple of 4, got {r}")
        if self.runner not in RUNNERS:
            raise BuildArgumentError(f"unknown runner {self.runner!r} ({', '.join(RUNNERS)})")
        if self.workers < 1:
            raise BuildArgumentError(f"workers must be >= 1, got {self.workers}")
        if self.limit is not None and self.limit < 1:
            raise BuildArgumentError(f"limit must be >= 1, got {self.limit}")
        if self.dask_address and self.runner != "dask":
            raise BuildArgumentError("dask_address (--dask-address) needs runner dask "
                                     "(--runner dask)")
        if self.task_timeout is not None and not self.task_timeout >= 0:
            raise BuildArgumentError(f"task_timeout (--task-timeout) must be >= 0 s "
                                     f"(0: no limit), got {self.task_timeout}")
        if self.worker_memory_mb is not None and not self.worker_memory_mb >= 0:
            raise BuildArgumentError(f"worker_memory_mb (--worker-memory) must be >= 0 MiB "
                                     f"(0: no limit), got {self.worker_memory_mb}")
        if self.split is not None and self.split_csv is None:
            raise BuildArgumentError("split (--split) needs split_csv (--split-csv)")
        if self.boundary not in BOUNDARIES:
            raise BuildArgumentError(f"unknown boundary {self.boundary!r} "
                                     f"({', '.join(BOUNDARIES)})")
        self.gate                                # the thresholds parse

    # ----------------------------------------------------------------- derived values
    @property
    def gate(self) -> mf.QualityGate:
        """The low_quality thresholds (default fscore_h>=0.9)."""
        try:
            return mf.QualityGate.parse(self.quality) if self.quality else mf.QualityGate()
        except ValueError as exc:
            raise BuildArgumentError(str(exc)) from None

    def fit_overrides(self) -> dict:
        """FitConfig keyword overrides of the preset: resolution (a grid file's R when
        `grid` is given; reads the file) and seed."""
        overrides: dict[str, Any] = {}
        if self.resolution is not None:
            overrides["resolution"] = int(self.resolution)
        if self.grid is not None:
            try:
                overrides["resolution"] = resolve_grid(self.resolution, self.grid,
                                                       boundary=self.boundary).resolution
            except ValueError as exc:
                raise BuildArgumentError(f"grid: {exc}") from None
        if self.seed is not None:
            overrides["seed"] = int(self.seed)
        return overrides

    def timeout(self, resolution: int | None = None) -> float:
        """The shape task's wall-clock limit, s: task_timeout, else the preset's default
        at `resolution` (default_task_timeout); 0: none."""
        if self.task_timeout is not None:
            return float(self.task_timeout)
        return default_task_timeout(self.preset, resolution)

    def to_params(self) -> dict[str, Any]:
        """The flow's keyword parameters (lists for the tuples: JSON-able)."""
        out = {f.name: getattr(self, f.name) for f in fields(self)}
        for k in ("synsets", "quality"):
            if out[k] is not None:
                out[k] = list(out[k])
        return out

    def absolute(self) -> "BuildConfig":
        """The same config with its paths absolute (user folders expanded), not resolved:
        a deployment's worker sees the same paths, wherever its run starts."""
        return dataclasses.replace(self, **{
            k: str(Path(getattr(self, k)).expanduser().absolute())
            for k in PATH_FIELDS if getattr(self, k) is not None})

    # ----------------------------------------------------------------- checks
    def check_paths(self) -> None:
        """Check the paths against this machine's files (see the module docstring)."""
        if self.source is None or self.out is None:
            raise BuildArgumentError("a build needs source and out")
        if not Path(self.source).is_dir():
            raise BuildArgumentError(f"source {self.source} is not a folder")
        if Path(self.out).exists() and not Path(self.out).is_dir():
            raise BuildArgumentError(f"out {self.out} exists and is not a folder")
        check_out_path(self.source, self.out)
        check_out_writable(self.out)
        if self.split_csv is not None and not Path(self.split_csv).is_file():
            raise BuildArgumentError(f"split CSV {self.split_csv} not found")

    def check_dask(self, deployed: bool = False, allow: str | None = None) -> None:
        """The Dask address against the allow-list (check_dask_address)."""
        check_dask_address(self.dask_address, deployed=deployed, allow=allow)

    def check(self, deployed: bool = False) -> dict:
        """Every check of a build about to run here (deployed: a deployment's run); returns
        the FitConfig overrides (fit_overrides)."""
        self.check_paths()
        self.check_dask(deployed)
        return self.fit_overrides()

    def check_deployment_defaults(self, dask_allow: str | None = None) -> None:
        """The checks of a deployment's defaults on the deploying machine, which need not
        see the paths: OUT apart from SOURCE (real paths, no filesystem walk), the grid
        file when it is visible here, the Dask address on the deployment's allow-list."""
        if self.source is not None and self.out is not None:
            check_out_path(self.source, self.out, nested_builds=False)
        if self.grid is not None and Path(self.grid).is_file():
            self.fit_overrides()
        self.check_dask(deployed=True, allow=dask_allow)


#: the build-dataset parameter names (= BuildConfig's fields, = the flow's parameters)
BUILD_PARAMETERS = tuple(f.name for f in fields(BuildConfig))
