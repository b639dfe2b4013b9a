"""Deployments of the tetrapipe flows on a Prefect server, run by a process work pool.

`tetrapipe deploy --pool NAME` (tetrapipe.flows.cli) calls `register_deployments`: against the server
in PREFECT_API_URL it creates the process work pool NAME if it is missing, registers one
deployment per flow (build-dataset, train, sample, evaluate; `<flow>/<name>`, name
"tetrapipe" by default) and an automation that marks lost runs Crashed. A worker started
with `prefect worker start --pool NAME` from the project's environment runs them.

Why code and not prefect.yaml: the deployments use module-path entrypoints
(`tetrapipe.flows.build.build_dataset`) with no storage and no pull steps, so the flow code is the
package installed in the worker's environment (the checkout's editable install, or the
Docker image), wherever the worker runs; a prefect.yaml names files relative to a project
folder and gets a `set_working_directory` pull step pinned to the deploying machine's path.
Nothing is built or pushed, so it works offline. Flows whose module is not there yet are
skipped with a logged note; a module that exists but fails to import is an error.

Lost runs: a worker killed with its flow-run process (kill -9, OOM, a container gone) leaves
the run Running. Every deployment sets the flow-run heartbeat to `heartbeat_s`
(job variable env PREFECT_FLOWS_HEARTBEAT_FREQUENCY); the automation (a proactive trigger:
no heartbeat and no final state within `crash_after_s` of the last heartbeat, for runs
tagged "tetrapipe") sets such a run Crashed. `prefect flow-run retry <run>` then puts the
same run back on the pool and the next worker resumes it: done shapes are skipped, an
interrupted fit continues from its checkpoint, the dead run's build lock is taken over.
"""
from __future__ import annotations

import datetime as _dt
import importlib
import inspect
import logging
import os
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence
from uuid import UUID

from prefect import Flow
from prefect.client.orchestration import get_client
from prefect.client.schemas.actions import WorkPoolCreate
from prefect.client.schemas.objects import (
    ConcurrencyLimitConfig,
    ConcurrencyLimitStrategy,
    StateType,
)
from prefect.client.schemas.schedules import CronSchedule
from prefect.deployments.runner import EntrypointType
from prefect.events.actions import ChangeFlowRunState
from prefect.events.schemas.automations import AutomationCore, EventTrigger, Posture
from prefect.exceptions import ObjectAlreadyExists, ObjectNotFound
from prefect.settings import PREFECT_API_URL
from prefect.workers.process import ProcessWorker

from tetrapipe.flows.build_config import (
    BUILD_PARAMETERS,
    DASK_ALLOW_ENV,
    DASK_CLUSTER_ALLOW_ENV,
    BuildArgumentError,
    BuildConfig,
)

log = logging.getLogger("tetrapipe.deploy")

DEFAULT_NAME = "tetrapipe"          # deployment name: `<flow>/tetrapipe`
DEFAULT_TAG = "tetrapipe"           # on every deployment (and so on their runs)
HEARTBEAT_S = 30                    # Prefect's minimum flow-run heartbeat interval
CRASH_AFTER_S = 90                  # three missed heartbeats
HEARTBEAT_ENV = "PREFECT_FLOWS_HEARTBEAT_FREQUENCY"
AUTOMATION_NAME = "tetrapipe: mark lost runs crashed"
LOST_RUN_MESSAGE = "no heartbeat for {s} s: the worker or its flow-run process is gone"
#: runs of one deployment at a time by default: a nightly build that runs past a day makes
#: the next scheduled run wait (ENQUEUE) instead of failing on the build lock
CONCURRENCY_LIMIT = 1
COLLISION_STRATEGIES = ("enqueue", "cancel-new")

__all__ = ["FlowSpec", "FLOWS", "DeployResult", "DeployError", "register_deployments",
           "ensure_work_pool", "ensure_crash_automation", "remove_crash_automation",
           "build_defaults", "flow_defaults",
           "require_api_url", "concurrency", "serve_build", "DEFAULT_NAME", "DEFAULT_TAG"]


class DeployError(BuildArgumentError):
    """Bad deployment options or a work pool of the wrong type (the CLI exits 2). A
    BuildArgumentError: bad build-dataset defaults are the build's own refusals, re-raised
    under this name by build_defaults."""


@dataclass(frozen=True)
class FlowSpec:
    """One flow to deploy: its Prefect name and where it lives (module, attribute)."""
    flow_name: str
    module: str
    attr: str


FLOWS: tuple[FlowSpec, ...] = (
    FlowSpec("build-dataset", "tetrapipe.flows.build", "build_dataset"),
    FlowSpec("train", "tetrapipe.flows.train", "train"),
    FlowSpec("sample", "tetrapipe.flows.sample", "sample"),
    FlowSpec("evaluate", "tetrapipe.flows.evaluate", "evaluate"),
)


@dataclass
class DeployResult:
    """What `register_deployments` did.

    deployments: "<flow>/<name>" -> deployment id; skipped: flow name -> why;
    pool_created: the work pool was made by this call; automation_id: the lost-run
    automation (None when disabled).
    """
    pool: str
    api_url: str = ""
    deployments: dict[str, UUID] = field(default_factory=dict)
    skipped: dict[str, str] = field(default_factory=dict)
    pool_created: bool = False
    automation_id: UUID | None = None

    def to_dict(self) -> dict:
        return {"pool": self.pool, "api_url": self.api_url, "pool_created": self.pool_created,
                "deployments": {k: str(v) for k, v in self.deployments.items()},
                "skipped": dict(self.skipped),
                "automation_id": str(self.automation_id) if self.automation_id else None}


# ----------------------------------------------------------------------------- parameters
def build_defaults(cron: str | None = None, dask_allow: str | None = None,
                   dask_cluster_allow: str | None = None, **params: Any) -> dict:
    """Validated build-dataset parameter defaults (None values dropped), checked by the
    build's own BuildConfig (tetrapipe.flows.build_config).

    Paths are made absolute (a worker runs the flow in a temporary folder, so a relative
    path would mean nothing there) but need not exist here: the workers must see them, the
    deploying machine need not. A cron schedule needs source and out (nobody passes them to
    a scheduled run). out must not lie inside source nor contain it (real paths). A
    dask_address must be on the allow-list (dask_allow, else env TETRAPIPE_DASK_ALLOW), a
    dask_cluster on its own (dask_cluster_allow, else env TETRAPIPE_DASK_CLUSTER_ALLOW;
    imported only then), dask_cluster_kwargs of the keys a deployment run takes.
    Raises DeployError naming the bad parameter.
    """
    unknown = set(params) - set(BUILD_PARAMETERS)
    if unknown:
        raise DeployError(f"unknown build-dataset parameter(s): {', '.join(sorted(unknown))}")
    p = {k: v for k, v in params.items() if v is not None}
    try:
        cfg = BuildConfig(**{"source": None, "out": None, **p}).absolute()
        cfg.check_deployment_defaults(dask_allow, dask_cluster_allow)
    except BuildArgumentError as exc:
        raise DeployError(str(exc)) from None
    if cron is not None:
        missing = [k for k in ("source", "out") if k not in p]
        if missing:
            raise DeployError(f"a cron schedule needs default {' and '.join(missing)}: a "
                              "scheduled run has nobody to pass them")
        try:
            CronSchedule(cron=cron)
        except ValueError as exc:
            raise DeployError(f"bad cron {cron!r}: {exc}") from None
    values = cfg.to_params()        # normalised: absolute paths, max_failed float, ...
    return {k: values[k] for k in p}


def flow_defaults(fl, params: dict) -> dict:
    """params checked against the flow function's signature (DeployError naming an unknown
    one); paths stay as given: the other flows resolve them on the worker."""
    names = set(inspect.signature(fl.fn).parameters)
    unknown = set(params) - names
    if unknown:
        raise DeployError(f"unknown {fl.name} parameter(s): {', '.join(sorted(unknown))} "
                          f"({', '.join(sorted(names))})")
    return {k: v for k, v in params.items() if v is not None}


def concurrency(limit: int | None = CONCURRENCY_LIMIT,
                strategy: str = "enqueue") -> ConcurrencyLimitConfig | None:
    """A deployment's concurrency limit: at most `limit` runs at once (None or 0: no limit),
    a run beyond it waiting (strategy "enqueue") or cancelled ("cancel-new")."""
    if strategy not in COLLISION_STRATEGIES:
        raise DeployError(f"collision strategy must be one of {', '.join(COLLISION_STRATEGIES)}, "
                          f"got {strategy!r}")
    if limit is None or limit == 0:
        return None
    if not isinstance(limit, int) or isinstance(limit, bool) or limit < 0:
        raise DeployError(f"concurrency limit must be an integer >= 0, got {limit!r}")
    return ConcurrencyLimitConfig(limit=limit, collision_strategy=ConcurrencyLimitStrategy(
        strategy.upper().replace("-", "_")))


def require_api_url() -> str:
    """The server to register on (PREFECT_API_URL). Without one Prefect would register on a
    temporary local server that vanishes with this process: refuse (DeployError)."""
    url = PREFECT_API_URL.value()
    if not url:
        raise DeployError("PREFECT_API_URL is not set: deployments are registered on a running "
                          "Prefect server (e.g. export PREFECT_API_URL=http://127.0.0.1:4200/api)")
    return str(url)


# ----------------------------------------------------------------------------- pool
def ensure_work_pool(pool: str) -> tuple[object, bool]:
    """The process work pool `pool`, created with Prefect's default process job template
    when missing; returns (work pool, created). Raises DeployError for a pool of another
    type (its workers would not run these deployments as processes)."""
    with get_client(sync_client=True) as client:
        try:
            wp, created = client.read_work_pool(pool), False
        except ObjectNotFound:
            try:
                wp = client.create_work_pool(WorkPoolCreate(
                    name=pool, type=ProcessWorker.type,
                    base_job_template=ProcessWorker.get_default_base_job_template(),
                    description="tetrapipe flows (process worker)"))
                created = True
            except ObjectAlreadyExists:   # created meanwhile by a concurrent deploy/worker
                wp, created = client.read_work_pool(pool), False
    if wp.type != ProcessWorker.type:
        raise DeployError(f"work pool {pool!r} has type {wp.type!r}; tetrapipe deploys to a "
                          f"{ProcessWorker.type!r} pool: pick another name")
    return wp, created


# ----------------------------------------------------------------------------- automation
def ensure_crash_automation(tag: str = DEFAULT_TAG, crash_after_s: int = CRASH_AFTER_S,
                            heartbeat_s: int = HEARTBEAT_S) -> UUID:
    """(Re)create the automation that sets a run tagged `tag` Crashed when neither a
    heartbeat nor a final state arrives within crash_after_s of its last heartbeat.
    Returns its id. crash_after_s must exceed the runs' heartbeat interval heartbeat_s."""
    if crash_after_s <= heartbeat_s:
        raise DeployError(f"crash_after_s ({crash_after_s}) must exceed the heartbeat "
                          f"interval ({heartbeat_s} s)")
    name = _automation_name(tag)
    final = ("Completed", "Failed", "Cancelled", "Crashed")
    automation = AutomationCore(
        name=name, description=f"runs tagged {tag!r} that stopped sending heartbeats",
        trigger=EventTrigger(
            after={"prefect.flow-run.heartbeat"},
            expect={"prefect.flow-run.heartbeat", *(f"prefect.flow-run.{s}" for s in final)},
            match={"prefect.resource.id": "prefect.flow-run.*"},
            match_related={"prefect.resource.role": "tag",
                           "prefect.resource.id": f"prefect.tag.{tag}"},
            for_each={"prefect.resource.id"}, posture=Posture.Proactive, threshold=1,
            within=_dt.timedelta(seconds=crash_after_s)),
        actions=[ChangeFlowRunState(state=StateType.CRASHED,
                                    message=LOST_RUN_MESSAGE.format(s=crash_after_s))])
    with get_client(sync_client=True) as client:
        for old in client.read_automations_by_name(name):
            client.delete_automation(old.id)
        return client.create_automation(automation)


def _automation_name(tag: str) -> str:
    return AUTOMATION_NAME if tag == DEFAULT_TAG else f"{AUTOMATION_NAME} ({tag})"


def remove_crash_automation(tag: str = DEFAULT_TAG) -> int:
    """Delete the lost-run automation of `tag` (a deploy without it); returns how many."""
    with get_client(sync_client=True) as client:
        old = client.read_automations_by_name(_automation_name(tag))
        for a in old:
            client.delete_automation(a.id)
    return len(old)


# ----------------------------------------------------------------------------- deployments
def _load_flow(spec: FlowSpec):
    """The Flow object of spec, or None when its module does not exist (yet)."""
    try:
        module = importlib.import_module(spec.module)
    except ModuleNotFoundError as exc:
        if exc.name == spec.module:
            return None
        raise
    obj = getattr(module, spec.attr, None)
    if not isinstance(obj, Flow) or obj.name != spec.flow_name:
        raise DeployError(f"{spec.module}.{spec.attr} is not the Prefect flow {spec.flow_name!r}")
    return obj


def register_deployments(pool: str, cron: str | None = None, *,
                         build_parameters: dict | None = None,
                         parameters: dict[str, dict] | None = None,
                         name: str = DEFAULT_NAME, tags: Sequence[str] = (DEFAULT_TAG,),
                         heartbeat_s: int = HEARTBEAT_S, crash_after_s: int | None = CRASH_AFTER_S,
                         flows: Sequence[FlowSpec] = FLOWS,
                         note: Callable[[str], None] | None = None,
                         dask_allow: str | None = None,
                         dask_cluster_allow: str | None = None,
                         concurrency_limit: int | None = CONCURRENCY_LIMIT,
                         collision_strategy: str = "enqueue") -> DeployResult:
    """Register the tetrapipe deployments on the server in PREFECT_API_URL (idempotent: a
    second call updates them in place, schedules and defaults included).

    pool: process work pool (created if missing); cron: build-dataset's schedule (None: no
    schedule; a re-registration without it removes an earlier one); build_parameters:
    build-dataset parameter defaults (see build_defaults); parameters: flow name -> defaults
    for the other flows; heartbeat_s: the runs' heartbeat interval (>= 30);
    crash_after_s: the lost-run automation's window (None: no automation); flows: what to
    deploy (default FLOWS); note: called with each human-readable note (default: logged);
    dask_allow: comma-separated host:port of the Dask schedulers build-dataset runs may use
    (set as TETRAPIPE_DASK_ALLOW in the deployments' environment; None: the workers' own
    environment decides, where an unset list refuses every dask_address); dask_cluster_allow:
    likewise, the comma-separated import paths of the Dask cluster classes build-dataset
    runs may start (TETRAPIPE_DASK_CLUSTER_ALLOW); concurrency_limit / collision_strategy:
    each deployment's (`concurrency`; default one run at a time, the next one waits).
    Returns a DeployResult. Raises DeployError for bad options.
    """
    note = note or log.info
    limit = concurrency(concurrency_limit, collision_strategy)
    if heartbeat_s < HEARTBEAT_S:
        raise DeployError(f"heartbeat_s must be >= {HEARTBEAT_S} (Prefect's minimum)")
    if crash_after_s is not None and crash_after_s <= heartbeat_s:
        raise DeployError(f"crash_after_s ({crash_after_s}) must exceed heartbeat_s ({heartbeat_s})")
    if crash_after_s is not None and not tags:
        raise DeployError("the lost-run automation selects runs by tag: give a tag")
    build = build_defaults(cron, dask_allow=dask_allow, dask_cluster_allow=dask_cluster_allow,
                           **(build_parameters or {}))
    extra = dict(parameters or {})
    if "build-dataset" in extra:
        raise DeployError("build-dataset defaults go in build_parameters")
    known = {spec.flow_name for spec in flows}
    unknown = set(extra) - known
    if unknown:
        raise DeployError(f"parameters for unknown flow(s) {', '.join(sorted(unknown))} "
                          f"({', '.join(sorted(known))})")
    api_url = require_api_url()
    loaded = [(spec, _load_flow(spec)) for spec in flows]
    for spec, fl in loaded:
        if fl is not None and spec.flow_name in extra:
            extra[spec.flow_name] = flow_defaults(fl, extra[spec.flow_name])
    _, created = ensure_work_pool(pool)
    result = DeployResult(pool=pool, pool_created=created, api_url=api_url)
    if created:
        note(f"created process work pool {pool!r}")
    for spec, fl in loaded:
        if fl is None:
            result.skipped[spec.flow_name] = f"module {spec.module} not found"
            note(f"skipped {spec.flow_name}: module {spec.module} is not there yet")
            continue
        is_build = spec.flow_name == "build-dataset"
        dep = fl.to_deployment(
            name=name, entrypoint_type=EntrypointType.MODULE_PATH,
            cron=cron if is_build else None, concurrency_limit=limit,
            parameters=build if is_build else dict(extra.get(spec.flow_name, {})),
            tags=list(tags), description=(fl.description or "").strip().splitlines()[0]
            if fl.description else None,
            job_variables={"env": {HEARTBEAT_ENV: str(int(heartbeat_s)),
                                   **({DASK_ALLOW_ENV: dask_allow} if dask_allow else {}),
                                   **({DASK_CLUSTER_ALLOW_ENV: dask_cluster_allow}
                                      if dask_cluster_allow else {})}})
        result.deployments[f"{spec.flow_name}/{name}"] = dep.apply(work_pool_name=pool)
    if crash_after_s is not None and result.deployments:
        result.automation_id = ensure_crash_automation(tags[0], crash_after_s, heartbeat_s)
    elif crash_after_s is None and tags and remove_crash_automation(tags[0]):
        note("removed the lost-run automation")
    return result


# ----------------------------------------------------------------------------- serve
def serve_build(build_flow: Flow, *, parameters: dict, name: str = DEFAULT_NAME,
                cron: str | None = None, heartbeat_s: int = HEARTBEAT_S,
                concurrency_limit: int | None = CONCURRENCY_LIMIT,
                collision_strategy: str = "enqueue",
                note: Callable[[str], None] | None = None) -> None:
    """`tetrapipe serve`: serve the build-dataset flow from this process as the deployment
    `build-dataset/<name>` on PREFECT_API_URL's server, as `register_deployments` would
    register it (same name, tag, module entrypoint, concurrency limit and heartbeat, so the
    lost-run automation covers its runs), until SIGTERM or Ctrl-C stops it cleanly.

    Refuses (DeployError) without PREFECT_API_URL: Prefect would serve on a temporary server
    that vanishes with the process, taking the deployment and its runs with it. Use `serve`
    for one machine that both schedules and runs builds; `deploy` plus `prefect worker start`
    where workers run elsewhere or several flows are deployed."""
    import signal

    note = note or log.info
    if heartbeat_s < HEARTBEAT_S:
        raise DeployError(f"heartbeat must be >= {HEARTBEAT_S} s (Prefect's minimum)")
    limit = concurrency(concurrency_limit, collision_strategy)
    api_url = require_api_url()
    # the served runs are subprocesses of this one: they inherit the heartbeat setting
    os.environ[HEARTBEAT_ENV] = str(int(heartbeat_s))

    def stop(signum, frame):            # Prefect's runner shuts down on KeyboardInterrupt
        raise KeyboardInterrupt(f"signal {signum}")

    old = signal.signal(signal.SIGTERM, stop)
    note(f"serving {build_flow.name}/{name} on {api_url}: start a run with "
         f"`prefect deployment run '{build_flow.name}/{name}'`; SIGTERM or Ctrl-C stops")
    try:
        build_flow.serve(name=name, cron=cron, parameters=parameters, tags=[DEFAULT_TAG],
                         global_limit=limit, entrypoint_type=EntrypointType.MODULE_PATH,
                         print_starting_message=False)
    except KeyboardInterrupt:
        pass
    finally:
        signal.signal(signal.SIGTERM, old)
    note(f"stopped serving {build_flow.name}/{name}")
