"""The parameters of a dataset build, validated once: `BuildConfig`.

One frozen dataclass whose fields are the `build-dataset` flow's parameters (same names, same
defaults), shared by the places that take them: the CLI (`tetrapipe build`, `serve`,
`deploy`, whose options are made from the fields' metadata, checked before Prefect starts),
the flow itself (a deployment run passes them by name; the flow makes its config on its
first line) and a deployment's defaults (tetrapipe.flows.deploy.build_defaults). Every refusal is a
`BuildArgumentError` (a ValueError; the CLI exits 2) whose message names the parameter.

Three levels of checks:
- construction (`__post_init__`): the values alone (preset, runner, resolution, counts,
  limits, quality thresholds, boundary, max_failed, shapes_per_task; normalised in place:
  paths as str, lists as tuples, max_failed float, shapes_per_task int). No file is read;
- `check_paths()`: against this machine's files: SOURCE a folder, OUT creatable and
  writable, neither inside the other nor around another build, the split CSV there, the
  grid file readable (its R becomes the resolution: `fit_overrides`);
- `check_dask(deployed)`: the scheduler address against the allow-list, the cluster class
  against its allow-list and only then imported, a deployment run's cluster keyword
  arguments against the safe keys (DEPLOYED_CLUSTER_KWARGS).
A deployment's defaults get the value checks, the path checks that need no file of this
machine, and the allow-lists (`check_deployment_defaults`).
"""
from __future__ import annotations

import dataclasses
import ipaddress
import json
import math
import os
import re
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Mapping

from tetrapipe.flows.presets import FIT_PRESETS, fit_config
from tetrapipe.pipeline import manifest as mf
from tetrapipe.pipeline.grid import BOUNDARIES, load_grid, make_grid, resolve_grid
from tetrapipe.pipeline.lock import LOCK_NAME, read_lock

RUNNERS = ("thread", "process", "dask")
#: the largest fraction of failed shapes (of those with a mesh) that still ends Partial by
#: default: a build where more than 5% fail is Failed (exit 4) and alerts
DEFAULT_MAX_FAILED = 0.05
#: the fit presets' names (a live view of FIT_PRESETS: a registered preset is in it)
PRESETS = FIT_PRESETS.keys()
#: comma-separated host:port list of the Dask schedulers a build may use (the deployment's
#: environment sets it); a deployment run refuses any other `dask_address`
DASK_ALLOW_ENV = "TETRAPIPE_DASK_ALLOW"
#: comma-separated import paths of the Dask cluster classes a deployment run may start
#: (`dask_cluster`); unset: none. Importing a class path runs its module's code, so a
#: deployment run imports nothing that is not on this list
DASK_CLUSTER_ALLOW_ENV = "TETRAPIPE_DASK_CLUSTER_ALLOW"
#: the scheduler port of an address or allow-list entry without one (Dask's own default)
DASK_DEFAULT_PORT = 8786
#: the schemes a scheduler address may have (Dask's network transports)
DASK_SCHEMES = ("tcp", "tls", "ws", "wss")
#: the only dask_cluster_kwargs a deployment run takes, each a number, a bool or a short
#: plain string (DEPLOYED_KWARG_VALUE): resources, never code. Other keyword arguments of a
#: cluster class run code or shell lines (LocalCluster's preload / plugins, dask-jobqueue's
#: job_script_prologue / worker_extra_args / python / job_extra_directives: a newline in a
#: value becomes a line of the job script); a deployment sets them in its workers' Dask
#: configuration (e.g. ~/.config/dask/jobqueue.yaml), which the classes read
DEPLOYED_CLUSTER_KWARGS = ("n_workers", "threads_per_worker", "processes", "cores", "memory",
                           "memory_limit", "walltime", "queue", "account", "job_cpu",
                           "job_mem")
DEPLOYED_KWARG_VALUE = re.compile(r"[A-Za-z0-9_.:+-]{1,64}\Z")


class _TaskTimeouts(Mapping):
    """preset -> its default task timeout, s (FitPreset.task_timeout_s; a live view)."""

    def __getitem__(self, preset: str) -> float:
        return float(FIT_PRESETS[preset].task_timeout_s)

    def __iter__(self):
        return iter(FIT_PRESETS)

    def __len__(self) -> int:
        return len(FIT_PRESETS)


#: default wall-clock limit of one shape task per preset, s (flows.presets: smoke seconds,
#: toy about a minute, fast 81-360 s, paper 6.8 h, times 10), scaled by (R / the preset's
#: R)^3 for a larger --resolution
TASK_TIMEOUTS: Mapping[str, float] = _TaskTimeouts()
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
    """The default wall-clock limit (s) of one shape task of a build (TASK_TIMEOUTS; an
    unknown preset is a BuildArgumentError, never some other preset's limit)."""
    if preset not in TASK_TIMEOUTS:
        raise BuildArgumentError(f"unknown preset {preset!r} ({', '.join(PRESETS)})")
    base = TASK_TIMEOUTS[preset]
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


_HOST_NAME = re.compile(r"[A-Za-z0-9](?:[A-Za-z0-9._-]{0,252}[A-Za-z0-9])?\Z")


def _dask_key(addr: str) -> tuple[str, str, int] | None:
    """(scheme, host, port) of a scheduler address as Dask itself reads it
    (distributed.comm.parse_address + parse_host_port: the scheme defaults to Dask's
    configured one, tcp, the port to 8786), or None when Dask would read it differently
    from what it looks like, or not at all: whitespace or control characters anywhere
    (Dask keeps a tab in the host), userinfo (`evil@host`: Dask's host is `evil@host`),
    a path, query or fragment, a second `://` (Dask splits at the last one), a scheme other
    than tcp / tls / ws / wss, a port that is not 1..65535 written in plain digits (Dask's
    int() takes `+1`, `1_0`, ` 1`, full-width digits; port 0 is not 8786), a host that is
    neither a plain DNS name / IPv4 address nor a bracketed IPv6 address. The address
    must be canonical: Dask's unparse of the parsed parts gives it back (the port may be
    left out). Host names are compared case-insensitively and not resolved (a DNS answer
    can change between the check and the connection)."""
    if not isinstance(addr, str) or not addr or not addr.isascii() \
            or any(c.isspace() or not c.isprintable() for c in addr):
        return None
    if addr.count("://") > 1:
        return None
    from distributed.comm.addressing import parse_address, parse_host_port, unparse_host_port

    try:
        scheme, loc = parse_address(addr)
        if scheme not in DASK_SCHEMES or any(c in loc for c in "@/?#\\%"):
            return None
        host, port = parse_host_port(loc, default_port=DASK_DEFAULT_PORT)
    except (TypeError, ValueError):
        return None
    if loc not in (unparse_host_port(host), unparse_host_port(host, port)) \
            or not 1 <= port <= 65535:
        return None
    if loc.startswith("["):
        try:
            if ipaddress.IPv6Address(host).scope_id:
                return None
        except ValueError:
            return None
    elif not _HOST_NAME.match(host):
        return None
    return scheme, host.lower(), int(port)


def dask_address_canonical(addr: str) -> str:
    """The scheduler address a build connects to: scheme://host:port as _dask_key read it
    (the port filled in), so the address checked against the allow-list and the address
    connected to are the same string. BuildArgumentError when unparseable."""
    key = _dask_key(addr)
    if key is None:
        raise BuildArgumentError(f"dask_address {addr!r} is not a scheduler address "
                                 "(tcp://HOST:PORT)")
    from distributed.comm.addressing import unparse_host_port

    return f"{key[0]}://{unparse_host_port(key[1], key[2])}"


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
    only); a build started from the command line takes the address its user gives.
    The address and the entries are read as Dask reads them (_dask_key); an entry that
    does not parse is an error of the list."""
    if not address:
        return
    allowed = dask_allow_list(allow)
    key = _dask_key(address)
    if key is None:
        raise BuildArgumentError(f"dask_address {address!r} is not a scheduler address "
                                 "(tcp://HOST:PORT; no userinfo, whitespace, path or port 0)")
    if not allowed:
        if deployed:
            raise BuildArgumentError(
                f"dask_address {address!r} refused: the deployment allows no Dask scheduler "
                f"(set {DASK_ALLOW_ENV}=host:port on its workers)")
        return
    keys = set()
    for entry in allowed:
        k = _dask_key(entry)
        if k is None:
            raise BuildArgumentError(f"{DASK_ALLOW_ENV} entry {entry!r} is not a scheduler "
                                     "address (HOST:PORT or tcp://HOST:PORT)")
        keys.add(k)
    if key not in keys:
        raise BuildArgumentError(f"dask_address {address!r} is not on the allow-list "
                                 f"{DASK_ALLOW_ENV}={','.join(allowed)}")


# ------------------------------------------------------------------------- dask clusters
_CLASS_PATH = re.compile(r"[A-Za-z_][A-Za-z0-9_]*(?:\.[A-Za-z_][A-Za-z0-9_]*)+\Z")


def check_cluster_path(path) -> str:
    """dask_cluster as an import path `package.module.Class` (syntax only: nothing is
    imported here)."""
    if not isinstance(path, str) or not _CLASS_PATH.match(path.strip()):
        raise BuildArgumentError(f"dask_cluster (--dask-cluster) must be an import path "
                                 f"such as dask_jobqueue.SLURMCluster, got {path!r}")
    return path.strip()


def check_cluster_kwargs(kwargs) -> dict | None:
    """dask_cluster_kwargs as a dict with string keys: a JSON object (a str, as the CLI
    passes it) or a dict (a flow parameter); JSON-able, so a deployment can hold it."""
    if kwargs is None:
        return None
    what = "dask_cluster_kwargs (--dask-cluster-kwargs)"
    if isinstance(kwargs, str):
        try:
            kwargs = json.loads(kwargs)
        except ValueError as exc:
            raise BuildArgumentError(f"{what} is not valid JSON: {exc}") from None
    if not isinstance(kwargs, dict):
        raise BuildArgumentError(f"{what} must be a JSON object of keyword arguments, "
                                 f"got {type(kwargs).__name__}: {kwargs!r}")
    try:
        kwargs = json.loads(json.dumps(kwargs, allow_nan=False))
    except (TypeError, ValueError) as exc:
        raise BuildArgumentError(f"{what} must hold JSON values only: {exc}") from None
    bad = [k for k in kwargs if not k.isidentifier()]
    if bad:
        raise BuildArgumentError(f"{what}: {bad[0]!r} is not a keyword argument name")
    if "asynchronous" in kwargs:
        raise BuildArgumentError(f"{what} cannot set asynchronous (the task runner does)")
    return kwargs


def check_adapt(adapt) -> tuple[int, int] | None:
    """dask_adapt as (minimum, maximum) workers: "MIN,MAX" (the CLI) or a pair (a flow
    parameter), 0 <= MIN <= MAX, MAX >= 1."""
    if adapt is None:
        return None
    what = "dask_adapt (--dask-adapt)"
    parts = adapt.split(",") if isinstance(adapt, str) else adapt
    try:
        if isinstance(parts, (dict, bytes)) or len(parts) != 2:
            raise ValueError
        lo, hi = (int(p.strip()) if isinstance(p, str) and re.fullmatch(r"-?[0-9]+", p.strip())
                  else p if isinstance(p, int) and not isinstance(p, bool) else None
                  for p in parts)
        if lo is None or hi is None:
            raise ValueError
    except (TypeError, ValueError):
        raise BuildArgumentError(f"{what} must be MIN,MAX (two integers >= 0), "
                                 f"got {adapt!r}") from None
    if lo < 0 or hi < 0:
        raise BuildArgumentError(f"{what}: worker counts must be >= 0, got {lo},{hi}")
    if lo > hi:
        raise BuildArgumentError(f"{what}: MIN {lo} is greater than MAX {hi}")
    if hi < 1:
        raise BuildArgumentError(f"{what}: MAX must be >= 1 (a cluster of no worker "
                                 "fits nothing)")
    return lo, hi


def cluster_allow_list(value: str | None = None) -> list[str]:
    """The allowed cluster class paths: value, else env TETRAPIPE_DASK_CLUSTER_ALLOW."""
    value = os.environ.get(DASK_CLUSTER_ALLOW_ENV, "") if value is None else value
    return [a.strip() for a in value.split(",") if a.strip()]


def check_cluster_allowed(path: str | None, deployed: bool = False,
                          allow: str | None = None) -> None:
    """Refuse (BuildArgumentError) a cluster class path that is not on the allow-list
    (`allow`, else env TETRAPIPE_DASK_CLUSTER_ALLOW), before anything is imported: without
    a list a deployment run takes no dask_cluster; from the command line the list applies
    when set. Exact string match of the paths."""
    if not path:
        return
    allowed = cluster_allow_list(allow)
    if not allowed:
        if deployed:
            raise BuildArgumentError(
                f"dask_cluster {path!r} refused: the deployment allows no Dask cluster class "
                f"(set {DASK_CLUSTER_ALLOW_ENV}={path} on its workers, or deploy "
                "--dask-cluster-allow)")
        return
    if path not in allowed:
        raise BuildArgumentError(f"dask_cluster {path!r} is not on the allow-list "
                                 f"{DASK_CLUSTER_ALLOW_ENV}={','.join(allowed)}")


def import_cluster_class(path: str) -> type:
    """Import the cluster class at `path` (call check_cluster_allowed first): a subclass of
    distributed.deploy.Cluster (BuildArgumentError otherwise, naming the option)."""
    import importlib

    from distributed.deploy import Cluster

    module, _, name = path.rpartition(".")
    try:
        obj = getattr(importlib.import_module(module), name)
    except ImportError as exc:
        raise BuildArgumentError(f"dask_cluster (--dask-cluster) {path!r} does not import: "
                                 f"{type(exc).__name__}: {exc}") from None
    except AttributeError:
        raise BuildArgumentError(f"dask_cluster (--dask-cluster) {path!r}: module {module} "
                                 f"has no attribute {name!r}") from None
    if not isinstance(obj, type):
        raise BuildArgumentError(f"dask_cluster (--dask-cluster) {path!r} is not a class "
                                 f"({type(obj).__name__})")
    if not issubclass(obj, Cluster):
        raise BuildArgumentError(f"dask_cluster (--dask-cluster) {path!r} is not a Dask "
                                 "cluster class (a distributed.deploy.Cluster subclass)")
    return obj


def check_deployed_cluster_kwargs(kwargs: dict | None) -> None:
    """A deployment run's dask_cluster_kwargs: keys of DEPLOYED_CLUSTER_KWARGS only, each a
    number, a bool, null or a short plain string (DEPLOYED_KWARG_VALUE)."""
    for k, v in (kwargs or {}).items():
        if k not in DEPLOYED_CLUSTER_KWARGS:
            raise BuildArgumentError(
                f"dask_cluster_kwargs key {k!r} refused in a deployment run: it takes only "
                f"{', '.join(DEPLOYED_CLUSTER_KWARGS)} (set other options in the workers' "
                "Dask configuration)")
        ok = v is None or isinstance(v, bool) or (isinstance(v, int)) or \
            (isinstance(v, float) and math.isfinite(v)) or \
            (isinstance(v, str) and DEPLOYED_KWARG_VALUE.match(v))
        if not ok:
            raise BuildArgumentError(
                f"dask_cluster_kwargs {k}={v!r} refused in a deployment run: a number, a "
                "bool or a plain string of letters, digits and ._:+- (at most 64)")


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
#: marks a field without a default (source, out: positional on the command line)
REQUIRED = dataclasses.MISSING


def _param(default, kind: str, help: str, *, cli: str | None = None, metavar: str | None = None,
           deployed: str | None = None, **bounds):
    """A BuildConfig field with what its command-line option needs (read by
    tetrapipe.flows.build_options, which makes the options of build / serve / deploy):
    kind: the option's value type (path, int, float, str, strs: repeatable, flag, preset,
    runner, boundary); help ({presets}, {timeouts}: filled in from flows.presets); cli: the
    option's spelling when it is not --<field-name>; metavar; deployed: what a deployment's
    help (serve, deploy) adds; bounds: click's min / max."""
    meta = {"kind": kind, "help": help, "cli": cli, "metavar": metavar, "deployed": deployed,
            "bounds": bounds}
    return field(metadata=meta) if default is REQUIRED else field(default=default, metadata=meta)


@dataclass(frozen=True)
class BuildConfig:
    """The build-dataset flow's parameters, value-checked on construction
    (BuildArgumentError): the one carrier of a build's parameters. Each field's metadata
    holds its help and CLI spelling (_param; the options of build / serve / deploy are made
    from it: tetrapipe.flows.build_options). source / out are None only in a deployment's
    defaults, whose runs pass them. task_timeout: None: the preset's default
    (default_task_timeout), 0: none; worker_memory_mb: None: 3/4 of physical memory, 0:
    none; dask_address / dask_cluster: allow-listed in a deployment run (check_dask), which
    takes only DEPLOYED_CLUSTER_KWARGS; grid: the dataset keeps a copy (OUT/grid.npz) and
    its R becomes the resolution; verify: ignore the stat cache (OUT/.statcache.json)."""

    source: str | None = _param(REQUIRED, "path", "ShapeNet v1/v2 tree or folder of meshes",
                                deployed="a path the workers see")
    out: str | None = _param(REQUIRED, "path", "dataset output folder (resumable)",
                             deployed="a path the workers see")
    resolution: int | None = _param(None, "int", "grid resolution R (default: the preset's)")
    preset: str = _param("toy", "preset", "{presets}")
    synsets: tuple[str, ...] | None = _param(None, "strs", "ids or names (repeat or "
                                                           "comma-separate)")
    split_csv: str | None = _param(None, "path", "ShapeNet split CSV")
    split: str | None = _param(None, "str", "train / val / test (needs --split-csv)")
    limit: int | None = _param(None, "int", "at most N shapes")
    workers: int = _param(1, "int", "worker processes (one core each)")
    runner: str = _param("process", "runner", "where the fits run")
    dask_address: str | None = _param(None, "str", "existing Dask scheduler (tcp://...)")
    dask_cluster: str | None = _param(
        None, "str", "start a Dask cluster of this class (import path, e.g. "
        "dask_jobqueue.SLURMCluster; needs --runner dask)", metavar="CLASS",
        deployed="on the runs' TETRAPIPE_DASK_CLUSTER_ALLOW (deploy --dask-cluster-allow)")
    dask_cluster_kwargs: dict | None = _param(
        None, "str", "the cluster class's keyword arguments, a JSON object, e.g. "
        "'{\"cores\": 1, \"memory\": \"4GB\"}' (default class: the local cluster's)",
        metavar="JSON", deployed="a run takes resource keys only: n_workers, cores, memory, "
        "walltime, queue, ...")
    dask_adapt: tuple[int, int] | None = _param(
        None, "str", "adaptive cluster of MIN to MAX workers (default: --workers, fixed)",
        metavar="MIN,MAX")
    fail_fast: bool = _param(False, "flag", "stop at the first failed shape")
    retry_failed: bool = _param(False, "flag", "retry shapes that failed before with the "
                                               "same inputs")
    quality: tuple[str, ...] | None = _param(None, "strs", "low_quality thresholds, e.g. "
                                                           "'fscore_h>=0.9' (repeatable)")
    seed: int | None = _param(None, "int", "fit seed (default: the preset's)")
    task_timeout: float | None = _param(
        None, "float", "wall-clock limit of one shape, s (default: by preset, {timeouts}; "
        "0: none); past it the worker is killed, retried once, then reason timeout")
    worker_memory_mb: int | None = _param(
        None, "int", "address-space limit of each worker process, MiB (default: 3/4 of "
        "physical memory; 0: none); out of memory twice: reason too_large",
        cli="--worker-memory")
    grid: str | None = _param(
        None, "path", "fit on this grid file (Quartet / TetraDiffusion / nvdiffrec .npz) "
        "instead of the generated A15 grid; R and vertex order are the file's (needed to "
        "export for TetraDiffusion)", deployed="a path the workers see")
    boundary: str = _param("cube", "boundary", "generated grid's boundary: cube (covers "
                           "[-1,1]^3), quartet (Quartet's cube: TetraDiffusion's vertex set, "
                           "see export --td-grid)")
    verify: bool = _param(False, "flag", "re-hash every source file and re-validate every "
                                         "record (ignore the stat cache)")
    follow_symlinks: bool = _param(False, "flag", "read through symlinks that lead outside "
                                   "SOURCE (default: such shapes fail with outside_source)")
    max_failed: float = _param(
        DEFAULT_MAX_FAILED, "float", "above this fraction of failed shapes (of those with a "
        "mesh) the run is Failed and the exit status 4 (1.0: only a build with no shape done "
        "is Failed)", metavar="FRACTION", min=0.0, max=1.0)
    shapes_per_task: int = _param(
        1, "int", "shapes per Prefect task run (K > 1: K times fewer task runs; for the "
        "seconds-per-shape oracle preset at scale)", metavar="K", min=1)

    def __post_init__(self) -> None:
        norm = {k: None if getattr(self, k) is None else str(getattr(self, k))
                for k in PATH_FIELDS}
        norm.update(synsets=_tuple(self.synsets), quality=_tuple(self.quality),
                    max_failed=check_max_failed(self.max_failed),
                    shapes_per_task=check_shapes_per_task(self.shapes_per_task),
                    dask_cluster=None if self.dask_cluster is None
                    else check_cluster_path(self.dask_cluster),
                    dask_cluster_kwargs=check_cluster_kwargs(self.dask_cluster_kwargs),
                    dask_adapt=check_adapt(self.dask_adapt))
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
        for name, opt in (("dask_cluster", "--dask-cluster"),
                          ("dask_cluster_kwargs", "--dask-cluster-kwargs"),
                          ("dask_adapt", "--dask-adapt")):
            if getattr(self, name) is not None and self.runner != "dask":
                raise BuildArgumentError(f"{name} ({opt}) needs runner dask (--runner dask)")
            if getattr(self, name) is not None and self.dask_address:
                raise BuildArgumentError(
                    f"{name} ({opt}) configures a cluster the build starts: not with "
                    "dask_address (--dask-address), an existing scheduler")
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
        for k in ("synsets", "quality", "dask_adapt"):
            if out[k] is not None:
                out[k] = list(out[k])
        if out["dask_cluster_kwargs"] is not None:
            out["dask_cluster_kwargs"] = dict(out["dask_cluster_kwargs"])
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

    def check_dask(self, deployed: bool = False, allow: str | None = None,
                   cluster_allow: str | None = None) -> type | None:
        """The Dask address against its allow-list (check_dask_address); the cluster class
        against its allow-list (check_cluster_allowed: `cluster_allow`, else env
        TETRAPIPE_DASK_CLUSTER_ALLOW), then, and only then, imported (import_cluster_class);
        a deployment run's cluster kwargs against DEPLOYED_CLUSTER_KWARGS. Returns the
        cluster class (None without dask_cluster)."""
        check_dask_address(self.dask_address, deployed=deployed, allow=allow)
        if deployed:
            check_deployed_cluster_kwargs(self.dask_cluster_kwargs)
        if self.dask_cluster is None:
            return None
        check_cluster_allowed(self.dask_cluster, deployed=deployed, allow=cluster_allow)
        return import_cluster_class(self.dask_cluster)

    def check(self, deployed: bool = False) -> dict:
        """Every check of a build about to run here (deployed: a deployment's run); returns
        the FitConfig overrides (fit_overrides)."""
        self.check_paths()
        self.check_dask(deployed)
        return self.fit_overrides()

    def check_deployment_defaults(self, dask_allow: str | None = None,
                                  dask_cluster_allow: str | None = None) -> None:
        """The checks of a deployment's defaults on the deploying machine, which need not
        see the paths: OUT apart from SOURCE (real paths, no filesystem walk), the grid
        file when it is visible here, the Dask address and cluster class on the deployment's
        allow-lists (the class imported only when on its list), the cluster kwargs a
        deployment run takes."""
        if self.source is not None and self.out is not None:
            check_out_path(self.source, self.out, nested_builds=False)
        if self.grid is not None and Path(self.grid).is_file():
            self.fit_overrides()
        self.check_dask(deployed=True, allow=dask_allow, cluster_allow=dask_cluster_allow)


#: the build-dataset parameter names (= BuildConfig's fields, = the flow's parameters)
BUILD_PARAMETERS = tuple(f.name for f in fields(BuildConfig))
