"""tetrapipe as a service: a real `prefect server start` (SQLite, then PostgreSQL), the
deployments of `tetrapipe deploy`, `prefect worker start` subprocesses, and a worker killed
in the middle of a flow run.

Everything runs in subprocesses with a clean environment (no PREFECT_* from the session's
test harness), a temporary PREFECT_HOME and free ports on 127.0.0.1. The build flow runs
on the procedural toy tree with the smoke preset at R=16 (a second or two per shape).
PostgreSQL comes from Debian's postgresql package (.ci/run installs it); as root, initdb
and pg_ctl run as the package's `postgres` user, since PostgreSQL refuses to run as root.
"""
from __future__ import annotations

import glob
import json
import os
import pwd
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from contextlib import contextmanager
from pathlib import Path

import pytest

from tetrapipe.flows.deploy import AUTOMATION_NAME
from tetrapipe.pipeline import manifest as mf
from tetrapipe.pipeline import store

PREFECT = str(Path(sys.executable).with_name("prefect"))
SMOKE = {"preset": "smoke", "resolution": 16}
FINAL = {"COMPLETED", "FAILED", "CANCELLED", "CRASHED"}


# ----------------------------------------------------------------------------- processes
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _clean_env(home: Path, **extra: str) -> dict:
    """This process's environment without PREFECT_* settings, plus a private PREFECT_HOME."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_")}
    env.update(PREFECT_HOME=str(home), PREFECT_SERVER_ANALYTICS_ENABLED="false",
               PREFECT_UI_ENABLED="false", **extra)
    return env


def _wait_for(pred, timeout: float, what: str, procs=()):
    deadline = time.time() + timeout
    while True:
        v = pred()
        if v:
            return v
        for p, log in procs:
            if p.poll() is not None:
                raise AssertionError(f"{what}: {p.args[:3]} exited ({p.returncode}):\n"
                                     f"{Path(log).read_text()[-3000:]}")
        if time.time() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.2)


def _stop(proc: subprocess.Popen, sig=signal.SIGTERM, timeout: float = 20) -> None:
    """Stop a process started in its own session, and its children."""
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, sig)
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        except ProcessLookupError:
            pass


def _processes() -> dict[int, tuple[int, str]]:
    """pid -> (parent pid, state letter) of every process."""
    procs = {}
    for stat in glob.glob("/proc/[0-9]*/stat"):
        try:
            fields = Path(stat).read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        procs[int(Path(stat).parent.name)] = (int(fields[1]), fields[0])
    return procs


def _tree(pid: int) -> list[int]:
    """pid and all its descendants. The worker starts each flow run in a session of its
    own, so killing the worker's process group would leave the flow run going."""
    procs, out, todo = _processes(), [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        todo += [c for c, (ppid, _) in procs.items() if ppid == p]
    return out


def _alive(pids: list[int]) -> list[int]:
    procs = _processes()
    return [p for p in pids if p in procs and procs[p][1] != "Z"]


@contextmanager
def prefect_server(tmp: Path, db_env: dict | None = None):
    """`prefect server start` on a free 127.0.0.1 port, on SQLite in tmp or on the database
    that db_env's settings name; yields (api_url, env for clients)."""
    home = tmp / "prefect_home"
    home.mkdir(parents=True, exist_ok=True)
    port = _free_port()
    db_env = db_env or {"PREFECT_API_DATABASE_CONNECTION_URL":
                        f"sqlite+aiosqlite:///{home / 'prefect.db'}"}
    env = _clean_env(home, **db_env)
    log = tmp / "server.log"
    with open(log, "w") as fh:
        proc = subprocess.Popen([PREFECT, "server", "start", "--host", "127.0.0.1",
                                 "--port", str(port)], env=env, stdout=fh,
                                stderr=subprocess.STDOUT, start_new_session=True)
    api = f"http://127.0.0.1:{port}/api"

    def healthy() -> bool:
        try:
            with urllib.request.urlopen(f"{api}/health", timeout=2) as r:
                return r.status == 200
        except OSError:
            return False

    try:
        _wait_for(healthy, 120, "the Prefect server", [(proc, log)])
        client_env = _clean_env(home, PREFECT_API_URL=api, PREFECT_WORKER_QUERY_SECONDS="1")
        yield api, client_env
    finally:
        _stop(proc)


@contextmanager
def worker(env: dict, pool: str, log: Path):
    """`prefect worker start --pool POOL` in its own process group; yields the Popen."""
    with open(log, "a") as fh:
        proc = subprocess.Popen([PREFECT, "worker", "start", "--pool", pool], env=env,
                                stdout=fh, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        yield proc
    finally:
        _stop(proc)


def _pg_bin() -> Path | None:
    found = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"))
    return Path(found[-1]).parent if found else None


@contextmanager
def postgres_server():
    """A throwaway PostgreSQL cluster on a free port; yields the Prefect server settings
    that use it, given by parts as compose.yaml gives them (trust auth: the password is
    sent only if asked for)."""
    bindir = _pg_bin()
    # mkdtemp, not tmp_path: pytest's folders are 0700 root, the postgres user must enter it
    base = Path(tempfile.mkdtemp(prefix="tetrapipe_pg_"))
    as_user: list[str] = []
    if os.geteuid() == 0:          # PostgreSQL will not run as root
        try:
            pw = pwd.getpwnam("postgres")
        except KeyError:
            pytest.skip("running as root and there is no `postgres` user to run PostgreSQL as")
        os.chown(base, pw.pw_uid, pw.pw_gid)
        as_user = ["runuser", "-u", "postgres", "--"]
    port, data, log = _free_port(), base / "data", base / "postgres.log"

    def run(*cmd):
        r = subprocess.run(as_user + [str(bindir / cmd[0]), *cmd[1:]], capture_output=True,
                           text=True, timeout=120)
        assert r.returncode == 0, f"{cmd[0]} failed: {r.stdout[-2000:]}{r.stderr[-2000:]}"

    try:
        run("initdb", "-D", str(data), "-U", "tetrapipe", "--auth=trust", "-E", "UTF8",
            "--no-sync")
        run("pg_ctl", "-D", str(data), "-l", str(log), "-w", "-t", "60",
            "-o", f"-h 127.0.0.1 -p {port} -k {base} -F", "start")
        try:
            run("createdb", "-h", "127.0.0.1", "-p", str(port), "-U", "tetrapipe", "prefect")
            yield {"PREFECT_SERVER_DATABASE_DRIVER": "postgresql+asyncpg",
                   "PREFECT_SERVER_DATABASE_HOST": "127.0.0.1",
                   "PREFECT_SERVER_DATABASE_PORT": str(port),
                   "PREFECT_SERVER_DATABASE_USER": "tetrapipe",
                   "PREFECT_SERVER_DATABASE_PASSWORD": "change-me",
                   "PREFECT_SERVER_DATABASE_NAME": "prefect"}
        finally:
            run("pg_ctl", "-D", str(data), "-m", "fast", "-w", "stop")
    finally:
        shutil.rmtree(base, ignore_errors=True)


# ----------------------------------------------------------------------------- API
@contextmanager
def api_client(api: str):
    from prefect.client.orchestration import get_client
    from prefect.settings import PREFECT_API_URL, temporary_settings

    with temporary_settings(updates={PREFECT_API_URL: api}):
        with get_client(sync_client=True) as c:
            yield c


def run_state(api: str, run_id: str) -> str:
    with api_client(api) as c:
        return c.read_flow_run(run_id).state.type.value


def wait_state(api: str, run_id: str, states: set[str], timeout: float, procs=()) -> str:
    got = {}

    def reached():
        got["s"] = run_state(api, run_id)
        return got["s"] in states

    try:
        _wait_for(reached, timeout, f"flow run {run_id} to reach {sorted(states)}", procs)
    except AssertionError as exc:
        raise AssertionError(f"{exc} (state {got.get('s')})") from None
    return got["s"]


def cli(env: dict, *args, timeout: float = 180) -> subprocess.CompletedProcess:
    return subprocess.run([str(a) for a in args], env=env, capture_output=True, text=True,
                          timeout=timeout, cwd=Path(__file__).resolve().parents[1])


def deploy(env: dict, pool: str, *args) -> dict:
    r = cli(env, sys.executable, "-m", "tetrapipe.flows.cli", "deploy", "--pool", pool, "--json", *args)
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout)


def trigger(env: dict, deployment: str, **params) -> str:
    """`prefect deployment run` as the README has it; returns the flow run id."""
    args = [PREFECT, "deployment", "run", deployment]
    for k, v in params.items():
        args += ["-p", f"{k}={json.dumps(v)}"]
    r = cli(env, *args)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    m = re.search(r"UUID:\s*([0-9a-f-]{36})", r.stdout)
    assert m, r.stdout
    return m.group(1)


def _limit(dep) -> tuple:
    """(limit, collision strategy) of a deployment's concurrency limit."""
    lim = dep.global_concurrency_limit.limit if dep.global_concurrency_limit else dep.concurrency_limit
    strategy = dep.concurrency_options.collision_strategy if dep.concurrency_options else None
    return lim, getattr(strategy, "value", strategy)


# ----------------------------------------------------------------------------- checks
def check_dataset(out: Path, expected: set[str]) -> dict:
    """The dataset is complete and consistent: every expected record validates against the
    build's grid, the manifest agrees with the records, no temp/work/lock files are left.
    Returns build.json."""
    info = mf.read_build_info(out)
    assert info is not None and info["state"] == "finished", info
    done = {f"{s}/{m}" for s, m in mf.scan_output(out) if (out / s / m / "meta.json").exists()}
    assert done == expected
    entries = mf.Manifest(out).read()
    assert set(entries) == expected
    lines = (out / mf.MANIFEST_NAME).read_text().splitlines()
    assert [json.loads(line)["status"] for line in lines] == ["done"] * len(expected)  # no torn line
    for key in expected:
        meta = json.loads((out / key / "meta.json").read_text())
        assert store.validate_record(out / key, key=meta["key"],
                                     num_vertices=info["num_vertices"]) == [], key
        assert entries[key]["status"] == "done" and entries[key]["record_key"] == meta["key"]
        assert entries[key]["sample_sha256"] == meta["sample_sha256"]
    leftovers = [str(p) for p in out.rglob("*") if p.name.endswith(".tmp")]
    assert leftovers == [], leftovers
    assert not (out / ".work").exists() and not (out / ".lock").exists()
    assert info["summary"]["done"] == len(expected) and info["summary"]["failed"] == 0
    return info


def first_keys(tree: Path, n: int) -> set[str]:
    from tetrapipe.pipeline.shapenet import discover

    return {f"{r.synset}/{r.model_id}" for r in discover(tree, limit=n)}


def deploy_build_and_check(api: str, env: dict, tmp: Path, tree: Path, pool: str,
                           evaluate: bool = False) -> None:
    """deploy (twice: idempotent) -> worker -> trigger build-dataset -> wait -> dataset;
    evaluate: then run the evaluate deployment on the same worker (dataset vs itself)."""
    out = tmp / "dataset"
    res = deploy(env, pool, "--preset", "smoke", "--resolution", "16", "--limit", "3",
                 "--source", tree, "--out", out, "--cron", "0 3 * * *",
                 "--param", "train.preset=toy", "--param", "sample.count=2")
    assert res["pool_created"] is True
    assert set(res["deployments"]) == {f"{f}/tetrapipe" for f in
                                       ("build-dataset", "train", "sample", "evaluate")}
    with api_client(api) as c:
        wp = c.read_work_pool(pool)
        assert wp.type == "process"
        dep = c.read_deployment_by_name("build-dataset/tetrapipe")
        assert dep.work_pool_name == pool and "tetrapipe" in dep.tags
        assert dep.parameters == {"preset": "smoke", "resolution": 16, "limit": 3,
                                  "source": str(tree), "out": str(out)}
        assert [s.schedule.cron for s in dep.schedules] == ["0 3 * * *"]
        assert dep.job_variables["env"]["PREFECT_FLOWS_HEARTBEAT_FREQUENCY"] == "30"
        # one run at a time: a second scheduled run waits instead of failing on the lock
        assert _limit(dep) == (1, "ENQUEUE")
        assert c.read_deployment_by_name("train/tetrapipe").parameters == {"preset": "toy"}
        assert c.read_deployment_by_name("sample/tetrapipe").parameters == {"count": 2}
        (auto,) = c.read_automations_by_name(AUTOMATION_NAME)
        assert str(auto.id) == res["automation_id"]
        assert auto.trigger.within.total_seconds() == 90
    # again without --cron: same deployments, updated in place, schedule gone
    again = deploy(env, pool, "--preset", "smoke", "--resolution", "16", "--limit", "3",
                   "--source", tree, "--out", out, "--no-crash-automation")
    assert again["pool_created"] is False and again["deployments"] == res["deployments"]
    with api_client(api) as c:
        assert c.read_deployment_by_name("build-dataset/tetrapipe").schedules == []
        assert c.read_automations_by_name(AUTOMATION_NAME) == []
        # a pool of another type is refused, by name
        from prefect.client.schemas.actions import WorkPoolCreate

        c.create_work_pool(WorkPoolCreate(name="not-process", type="docker"))
    r = cli(env, sys.executable, "-m", "tetrapipe.flows.cli", "deploy", "--pool", "not-process")
    assert r.returncode == 2 and "work pool 'not-process' has type 'docker'" in r.stderr, r.stderr
    with worker(env, pool, tmp / "worker.log") as w:
        run_id = trigger(env, "build-dataset/tetrapipe")     # the deployment's defaults
        state = wait_state(api, run_id, FINAL, 300, [(w, tmp / "worker.log")])
        assert state == "COMPLETED", (tmp / "worker.log").read_text()[-3000:]
        if evaluate:   # another flow's deployment on the same worker
            ev_id = trigger(env, "evaluate/tetrapipe", samples=str(out), reference=str(out),
                            n_points=256)
            state = wait_state(api, ev_id, FINAL, 300, [(w, tmp / "worker.log")])
            assert state == "COMPLETED", (tmp / "worker.log").read_text()[-3000:]
            with api_client(api) as c:
                from prefect.client.schemas.filters import ArtifactFilter, ArtifactFilterFlowRunId

                arts = c.read_artifacts(artifact_filter=ArtifactFilter(
                    flow_run_id=ArtifactFilterFlowRunId(any_=[ev_id])))
                assert arts, "the evaluate run published no artifact"
    info = check_dataset(out, first_keys(tree, 3))
    assert info["summary"]["fitted"] == 3 and info["summary"]["flow_run_id"] == run_id
    with api_client(api) as c:     # a deployment run is named and tagged like a CLI run
        run = c.read_flow_run(run_id)
    label = "/".join(out.absolute().parts[-2:])
    assert run.name == f"build smoke {label}" and {"tetrapipe", "smoke", label} <= set(run.tags)
    assert (out / "report.html").is_file()


# ----------------------------------------------------------------------------- tests
def test_deploy_refuses_bad_options_before_contacting_a_server(tmp_path):
    env = _clean_env(tmp_path / "home", PREFECT_API_URL="http://127.0.0.1:9/api")
    py = [sys.executable, "-m", "tetrapipe.flows.cli", "deploy", "--pool", "p"]
    for args, msg in ((["--preset", "huge"], "'huge' is not one of"),
                      (["--collision-strategy", "later"], "'later' is not one of"),
                      (["--cron", "0 2 * * *"], "cron schedule needs default source and out"),
                      (["--cron", "not a cron", "--source", "/a", "--out", "/b"], "bad cron"),
                      (["--param", "train.bogus=1"], "unknown train parameter(s): bogus"),
                      (["--param", "train"], "expected FLOW.KEY=VALUE"),
                      (["--param", "nosuch.x=1"], "unknown flow(s) nosuch"),
                      (["--heartbeat", "5"], "heartbeat_s must be >= 30"),
                      (["--crash-after", "30"], "must exceed heartbeat_s")):
        r = cli(env, *py, *args, timeout=60)
        assert r.returncode == 2 and msg in r.stderr, (args, r.stderr)
    # no server address: refused (an ephemeral server would forget the deployments)
    r = cli(_clean_env(tmp_path / "home"), *py, timeout=60)
    assert r.returncode == 2 and "PREFECT_API_URL is not set" in r.stderr
    # a server that is not there: a clear error naming it
    r = cli(env, *py, timeout=120)
    assert r.returncode == 2 and "cannot reach the Prefect server at http://127.0.0.1:9/api" in r.stderr


def test_build_defaults_are_absolute_and_checked(tmp_path, monkeypatch):
    from tetrapipe.flows.deploy import DeployError, build_defaults

    monkeypatch.chdir(tmp_path)
    p = build_defaults(source="src", out="out", preset="smoke", limit=None)
    assert p == {"source": str(tmp_path / "src"), "out": str(tmp_path / "out"), "preset": "smoke"}
    for kw, msg in (({"resolution": 18}, "multiple of 4"), ({"runner": "ray"}, "unknown runner"),
                    ({"dask_address": "tcp://x:8786"}, "needs runner dask"),
                    ({"source": "a", "out": "a"}, "out must differ"),
                    ({"nope": 1}, "unknown build-dataset parameter")):
        with pytest.raises(DeployError, match=msg):
            build_defaults(**kw)


@pytest.mark.slow
def test_deploy_worker_build_on_sqlite_server(procedural_tree, tmp_path):
    with prefect_server(tmp_path) as (api, env):
        deploy_build_and_check(api, env, tmp_path, procedural_tree, "tetrapipe-sqlite", evaluate=True)


@pytest.mark.slow
@pytest.mark.skipif(_pg_bin() is None, reason="PostgreSQL binaries not installed "
                    "(/usr/lib/postgresql/*/bin: apt-get install postgresql; .ci/run does)")
def test_deploy_worker_build_on_postgres_server(procedural_tree, tmp_path):
    import yaml

    compose = yaml.safe_load((Path(__file__).resolve().parents[1] / "compose.yaml").read_text())
    server_env = compose["services"]["prefect-server"]["environment"]
    with postgres_server() as db_env, prefect_server(tmp_path, db_env) as (api, env):
        # the same settings as compose's server
        assert set(db_env) == {k for k in server_env if k.startswith("PREFECT_SERVER_DATABASE_")}
        deploy_build_and_check(api, env, tmp_path, procedural_tree, "tetrapipe-pg")
        # the server really is on PostgreSQL: a backend serves its database
        r = subprocess.run(["ps", "-o", "args=", "-u", "postgres" if os.geteuid() == 0
                            else str(os.getuid())], capture_output=True, text=True)
        assert "tetrapipe prefect" in r.stdout      # a backend serving the prefect database


@pytest.mark.slow
def test_worker_killed_mid_run_is_crashed_then_retried_to_a_complete_dataset(procedural_tree, tmp_path):
    """kill -9 the worker and its flow-run process during a build: the lost-run automation
    marks the run Crashed (no heartbeat), `prefect flow-run retry` puts it back on the pool,
    a new worker resumes it: done records are kept, the rest fitted, nothing half-written."""
    n, pool, out = 4, "tetrapipe-kill", tmp_path / "dataset"
    keys = first_keys(procedural_tree, n)
    with prefect_server(tmp_path) as (api, env):
        # the shortest lost-run window Prefect allows (heartbeats every 30 s)
        deploy(env, pool, "--preset", "smoke", "--resolution", "16", "--limit", str(n),
               "--heartbeat", "30", "--crash-after", "35")
        wlog = tmp_path / "worker1.log"
        with worker(env, pool, wlog) as w1:
            run_id = trigger(env, "build-dataset/tetrapipe", source=str(procedural_tree), out=str(out))
            done = lambda: [k for k in keys if (out / k / "meta.json").exists()]
            first = _wait_for(done, 300, "the first record", [(w1, wlog)])
            victims = _tree(w1.pid)    # worker, flow-run process, the build's fit processes
            for pid in victims:
                os.kill(pid, signal.SIGKILL)
            w1.wait()
            _wait_for(lambda: not _alive(victims), 30, "the killed processes to be gone")
        assert len(victims) >= 3, victims    # the flow-run process and a fit worker too
        kept = {k: (out / k / "meta.json").stat().st_mtime_ns for k in done()}
        assert first and len(kept) < n, "the build finished before the kill"
        assert run_state(api, run_id) == "RUNNING"     # nobody told the server
        assert wait_state(api, run_id, FINAL, 180) == "CRASHED"
        with api_client(api) as c:
            assert "no heartbeat" in (c.read_flow_run(run_id).state.message or "")
        wlog2 = tmp_path / "worker2.log"
        with worker(env, pool, wlog2) as w2:
            r = cli(env, PREFECT, "flow-run", "retry", run_id)
            assert r.returncode == 0, r.stdout + r.stderr
            assert wait_state(api, run_id, FINAL, 300, [(w2, wlog2)]) == "COMPLETED", \
                wlog2.read_text()[-3000:]
    info = check_dataset(out, keys)
    s = info["summary"]
    assert s["flow_run_id"] == run_id
    assert s["skipped"] >= len(kept) and s["fitted"] + s["skipped"] == n
    # the records finished before the kill were not rewritten
    assert {k: (out / k / "meta.json").stat().st_mtime_ns for k in kept} == kept


def test_serve_refuses_without_a_server(tmp_path):
    """serve on a temporary server would lose the deployment and its runs with the process."""
    (tmp_path / "src").mkdir()
    r = cli(_clean_env(tmp_path / "home"), sys.executable, "-m", "tetrapipe", "serve",
            tmp_path / "src", tmp_path / "out", timeout=120)
    assert r.returncode == 2 and "PREFECT_API_URL is not set" in r.stderr, r.stderr


@pytest.mark.slow
def test_serve_agrees_with_deploy_and_stops_cleanly_on_sigterm(procedural_tree, tmp_path):
    """`tetrapipe serve`: the deployment deploy would register (build-dataset/tetrapipe, tag,
    one run at a time), a run of it completes, named and tagged, and SIGTERM stops the
    process with exit 0 and no traceback."""
    out = tmp_path / "dataset"
    with prefect_server(tmp_path) as (api, env):
        log = tmp_path / "serve.log"
        with open(log, "w") as fh:
            proc = subprocess.Popen([sys.executable, "-m", "tetrapipe", "serve", procedural_tree,
                                     out, "--preset", "smoke", "--resolution", "16", "--limit",
                                     "2"], env=env, stdout=fh, stderr=subprocess.STDOUT,
                                    start_new_session=True)
        try:
            def deployed():
                with api_client(api) as c:
                    try:
                        return c.read_deployment_by_name("build-dataset/tetrapipe")
                    except Exception:
                        return None
            dep = _wait_for(deployed, 120, "the served deployment", [(proc, log)])
            assert "tetrapipe" in dep.tags and _limit(dep) == (1, "ENQUEUE")
            assert dep.entrypoint == "tetrapipe.flows.build.build_dataset"
            run_id = trigger(env, "build-dataset/tetrapipe")
            state = wait_state(api, run_id, FINAL, 300, [(proc, log)])
            assert state == "COMPLETED", log.read_text()[-3000:]
            with api_client(api) as c:
                run = c.read_flow_run(run_id)
            label = "/".join(out.absolute().parts[-2:])
            assert run.name == f"build smoke {label}" and {"tetrapipe", "smoke", label} <= set(run.tags)
            check_dataset(out, first_keys(procedural_tree, 2))
        finally:
            proc.send_signal(signal.SIGTERM)
            rc = proc.wait(timeout=60)
        text = log.read_text()
        assert rc == 0, text[-3000:]
        assert "Traceback" not in text, text[-3000:]
        assert "prefect deployment run 'build-dataset/tetrapipe'" in text
        assert "stopped serving build-dataset/tetrapipe" in text


@pytest.mark.slow
def test_lost_cli_build_is_crashed_by_the_automation(procedural_tree, tmp_path):
    """A `tetrapipe build` against a server carries the tetrapipe tag and sends heartbeats:
    killed with -9, its run is marked Crashed by the automation `deploy` installed, as a
    deployment run would be."""
    n, out = 4, tmp_path / "dataset"
    keys = first_keys(procedural_tree, n)
    with prefect_server(tmp_path) as (api, env):
        deploy(env, "tetrapipe-cli", "--heartbeat", "30", "--crash-after", "35")
        log = tmp_path / "build.log"
        with open(log, "w") as fh:
            proc = subprocess.Popen([sys.executable, "-m", "tetrapipe", "build", procedural_tree,
                                     out, "--preset", "smoke", "--resolution", "16", "--limit",
                                     str(n), "--no-progress", "--json"], env=env, stdout=fh,
                                    stderr=subprocess.STDOUT, start_new_session=True)
        done = lambda: [k for k in keys if (out / k / "meta.json").exists()]
        _wait_for(done, 300, "the first record", [(proc, log)])
        info = mf.read_build_info(out)
        victims = _tree(proc.pid)
        for pid in victims:
            os.kill(pid, signal.SIGKILL)
        proc.wait()
        run_id = None
        with api_client(api) as c:
            from prefect.client.schemas.filters import FlowRunFilter, FlowRunFilterTags

            runs = c.read_flow_runs(flow_run_filter=FlowRunFilter(
                tags=FlowRunFilterTags(all_=["tetrapipe", "smoke"])))
            (run,) = [r for r in runs if r.name.startswith("build smoke ")]
            run_id = str(run.id)
        assert info is not None and len(done()) < n, "the build finished before the kill"
        assert "no PREFECT_API_URL" not in log.read_text()     # no temporary server note
        assert wait_state(api, run_id, FINAL, 180) == "CRASHED"
        with api_client(api) as c:
            assert "no heartbeat" in (c.read_flow_run(run_id).state.message or "")
