"""compose.yaml and the Dockerfiles, checked without a Docker engine: every service's command
parses against the CLI it names (tetrapipe / prefect / dask, as installed in this venv, the
same console scripts the images get from the tetrapipe wheel), every referenced path exists,
the env example covers every variable compose needs, and the Dask worker command, run as
written against a local scheduler, gives one-thread workers that answer their health check.
"""
from __future__ import annotations

import os
import re
import shlex
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = ROOT / "compose.yaml"
BIN = Path(sys.executable).parent
OUR_IMAGE = "tetrapipe:cpu"


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load(COMPOSE.read_text())


def _services(compose) -> dict:
    return compose["services"]


def _dockerfile(path: Path) -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) of a Dockerfile, continuation lines joined."""
    text = re.sub(r"\\\n", " ", path.read_text())
    out = []
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            ins, _, rest = line.partition(" ")
            out.append((ins.upper(), rest.strip()))
    return out


def _entrypoint(svc: dict) -> list[str]:
    ep = svc.get("entrypoint")
    if ep is None:   # the image's: docker/Dockerfile's ENTRYPOINT
        ins = dict(_dockerfile(ROOT / "docker" / "Dockerfile"))
        import json

        ep = json.loads(ins["ENTRYPOINT"])
    return [ep] if isinstance(ep, str) else list(ep)


def _interpolate(value: str, env: dict) -> str:
    """Compose's ${VAR}, ${VAR:-default}, ${VAR:?error} against env (an unset :? var fails)."""
    def sub(m):
        name, op, arg = m.group(1), m.group(2), m.group(3)
        if name in env and env[name] != "":
            return env[name]
        if op == ":?":
            raise AssertionError(f"${{{name}}} is unset: {arg}")
        return arg or ""

    return re.sub(r"\$\{(\w+)(?:(:[-?])([^}]*))?\}", sub, value)


def _env_example() -> dict:
    env = {}
    for line in (ROOT / "docker" / ".env.example").read_text().splitlines():
        if line.strip() and not line.lstrip().startswith("#"):
            k, _, v = line.partition("=")
            env[k.strip()] = v.strip()
    return env


def _command(svc: dict) -> list[str]:
    cmd = svc.get("command", [])
    cmd = shlex.split(cmd) if isinstance(cmd, str) else list(cmd)
    return [_interpolate(str(c), _env_example()) for c in _entrypoint(svc) + cmd]


def _parse_cli(argv: list[str]) -> None:
    """Parse argv with the CLI it names, without running it (unknown commands or options,
    missing arguments raise)."""
    exe, args = argv[0], argv[1:]
    assert (BIN / exe).is_file(), f"{exe} is not a console script of this environment"
    if exe == "tetrapipe":
        import typer.main

        from tetrapipe.flows.cli import app

        group = typer.main.get_command(app)
        sub = group.commands.get(args[0])
        assert sub is not None, f"tetrapipe has no command {args[0]!r}"
        sub.make_context(f"tetrapipe {args[0]}", args[1:])
    elif exe == "prefect":
        from prefect.cli._app import _app

        _app.parse_args(args, exit_on_error=False, print_error=False)
    elif exe == "dask":
        from distributed.cli import dask_scheduler, dask_worker

        cmd = {"scheduler": dask_scheduler.main, "worker": dask_worker.main}[args[0]]
        rest = args[1:]
        if "--preload" in rest:   # click would run the preload here: checked by a real worker
            i = rest.index("--preload")
            rest = rest[:i] + rest[i + 2:]
        cmd.make_context(f"dask {args[0]}", rest)
    else:
        raise AssertionError(f"unexpected executable {exe!r}")


# ----------------------------------------------------------------------------- structure
def test_services_and_profiles(compose):
    s = _services(compose)
    assert set(s) == {"postgres", "prefect-server", "register", "worker", "dask-scheduler",
                      "dask-worker"}
    assert {k for k, v in s.items() if "dask" in v.get("profiles", [])} == \
        {"dask-scheduler", "dask-worker"}
    for name, svc in s.items():
        if name != "register":   # one-shot
            assert "healthcheck" in svc, f"{name} has no health check"
    # the server runs on the PostgreSQL service, after it is healthy
    srv = s["prefect-server"]
    assert srv["environment"]["PREFECT_SERVER_DATABASE_HOST"] == "postgres"
    assert srv["environment"]["PREFECT_SERVER_DATABASE_DRIVER"] == "postgresql+asyncpg"
    assert srv["depends_on"]["postgres"]["condition"] == "service_healthy"
    assert s["worker"]["depends_on"]["prefect-server"]["condition"] == "service_healthy"
    assert s["worker"]["depends_on"]["register"]["condition"] == "service_completed_successfully"
    for name in ("worker", "register", "dask-worker"):
        assert s[name]["environment"]["PREFECT_API_URL"] == "http://prefect-server:4200/api"
    # the process pool the worker serves is the one the deployments are registered on
    pool = lambda cmd: cmd[cmd.index("--pool") + 1]
    assert pool(_command(s["worker"])) == pool(_command(s["register"])) == "tetrapipe"
    assert "process" in _command(s["worker"])


def test_volumes_are_named_and_exist_in_the_image(compose):
    s = _services(compose)
    assert set(compose["volumes"]) >= {"source", "output", "pgdata"}
    steps = " ".join(a for i, a in _dockerfile(ROOT / "docker" / "Dockerfile") if i == "RUN")
    for name in ("worker", "register", "dask-worker"):
        mounts = dict(v.split(":", 1) for v in s[name]["volumes"])
        assert mounts == {"source": "/data/source", "output": "/data/out"}, name
    for path in ("/data/source", "/data/out"):
        assert path in steps, f"the image does not create {path} (volume ownership)"
    assert s["postgres"]["volumes"] == ["pgdata:/var/lib/postgresql/data"]


def test_every_service_command_parses(compose):
    for name, svc in _services(compose).items():
        if svc.get("image") == OUR_IMAGE:
            _parse_cli(_command(svc))
    # and the check is not a no-op: a wrong option or command is caught
    for bad in (["tetrapipe", "deploy", "--pool", "p", "--bogus"], ["tetrapipe", "nosuch"],
                ["prefect", "worker", "start", "--pool", "p", "--bogus"],
                ["dask", "worker", "tcp://x:1", "--bogus"], ["nosuch-exe"]):
        with pytest.raises(BaseException):
            _parse_cli(bad)


def test_healthchecks_target_the_ports_the_commands_open(compose):
    s = _services(compose)
    hc = lambda n: " ".join(s[n]["healthcheck"]["test"])
    assert "127.0.0.1:4200/api/health" in hc("prefect-server") and "4200" in _command(s["prefect-server"])
    assert "127.0.0.1:8787/health" in hc("dask-scheduler") and ":8787" in _command(s["dask-scheduler"])
    assert "127.0.0.1:8789/health" in hc("dask-worker") and ":8789" in _command(s["dask-worker"])
    # prefect's worker health server listens on PREFECT_WORKER_WEBSERVER_PORT, default 8080
    from prefect.settings import PREFECT_WORKER_WEBSERVER_PORT

    assert "--with-healthcheck" in _command(s["worker"])
    assert f"127.0.0.1:{PREFECT_WORKER_WEBSERVER_PORT.value()}/health" in hc("worker")
    assert "pg_isready" in hc("postgres")


def test_referenced_paths_exist(compose):
    for name, svc in _services(compose).items():
        b = svc.get("build")
        if b:
            ctx = ROOT / b["context"]
            assert ctx.is_dir() and (ctx / b["dockerfile"]).is_file(), name
        for f in svc.get("env_file", []):
            # the real env file holds secrets and is not in the repo; its template is
            assert f == "docker/.env", f
    # the secrets reach only the database and the server, not the flow-running containers
    s = _services(compose)
    assert [n for n, v in s.items() if "env_file" in v] == ["postgres"]
    for name in ("worker", "register", "dask-worker", "dask-scheduler"):
        assert not any("POSTGRES" in str(v) for v in s[name].get("environment", {}).values())
    assert (ROOT / "docker" / ".env.example").is_file()
    assert ".env" in (ROOT / "docker" / ".gitignore").read_text().split()
    for df in ("Dockerfile", "Dockerfile.gpu"):
        ins = _dockerfile(ROOT / "docker" / df)
        copies = [a.split() for i, a in ins if i == "COPY"]
        assert copies
        for parts in copies:
            if any(p.startswith("--from") for p in parts):
                continue
            for src in (p for p in parts[:-1] if not p.startswith("--")):
                assert (ROOT / src).exists(), f"{df}: COPY source {src} missing"
        user = [a for i, a in ins if i == "USER"]
        assert user and user[-1] not in ("root", "0"), f"{df} runs as root"
        assert dict(ins)["ENTRYPOINT"] == '["tetrapipe"]'
        # what reaches the build context, and what the wheel holds: tests/test_image.py
    cpu = _dockerfile(ROOT / "docker" / "Dockerfile")
    assert ("ARG", "BASE_IMAGE=python:3.11-slim-bookworm") in cpu
    gpu = _dockerfile(ROOT / "docker" / "Dockerfile.gpu")
    assert any(i == "ARG" and a.startswith("BASE_IMAGE=nvidia/cuda:") for i, a in gpu)
    assert "TETRAPIPE_MI_VARIANT=cuda_ad_rgb" in " ".join(a for i, a in gpu if i == "ENV")
    assert "TETRAPIPE_MI_VARIANT=llvm_ad_rgb" in " ".join(a for i, a in cpu if i == "ENV")


def _setup_sh_packages() -> set[str]:
    """The Debian packages scripts/setup.sh installs when their libraries are missing."""
    text = (ROOT / "scripts" / "setup.sh").read_text()
    pkgs = set(re.findall(r"apt-get install -y -qq (lib[\w.+-]+)", text))
    pkgs |= set(re.findall(r"lib[\w.+-]*\.so[\w.]*:([\w.+-]+)", text))
    return pkgs


def test_images_install_what_setup_sh_installs():
    """The images do scripts/setup.sh's system part themselves (setup.sh installs a checkout
    editable with the dev tools; the images install the wheel): the same Debian packages,
    torch before the project, and a check that pymeshlab imports."""
    want = _setup_sh_packages()
    assert {"libllvm19", "libgl1", "libopengl0"} <= want, want    # the parse found the lists
    for df in ("Dockerfile", "Dockerfile.gpu"):
        runs = [a for i, a in _dockerfile(ROOT / "docker" / df) if i == "RUN"]
        apt = " ".join(a for a in runs if "apt-get install" in a)
        missing = {p for p in want if not re.search(rf"(?<![\w.+-]){re.escape(p)}(?![\w.+-])", apt)}
        assert not missing, f"{df} does not install {sorted(missing)} (scripts/setup.sh does)"
        (step,) = [a for a in runs if "torch==" in a]
        assert step.index("torch==") < step.index("tetrapipe-"), f"{df}: torch after the project"
        assert "--index-url" in step and "TORCH_INDEX_URL" in step
        assert 'import pymeshlab' in step, f"{df}: no pymeshlab import check"
        for arg in ("TORCH_INDEX_URL", "TORCH_FIND_LINKS", "TORCH_VERSION", "EXTRA_CA_CERT"):
            assert any(i == "ARG" and a.split("=")[0] == arg
                       for i, a in _dockerfile(ROOT / "docker" / df)), f"{df}: no ARG {arg}"


def test_env_example_covers_compose_and_holds_no_secret(compose):
    env = _env_example()
    used = set(re.findall(r"\$\{(\w+)", COMPOSE.read_text()))
    assert used <= set(env), f"not in docker/.env.example: {used - set(env)}"
    assert {"POSTGRES_USER", "POSTGRES_PASSWORD", "POSTGRES_DB"} <= set(env)
    assert env["POSTGRES_PASSWORD"] == "change-me"
    # interpolation without the env file fails loudly for the database credentials
    with pytest.raises(AssertionError, match="POSTGRES_PASSWORD"):
        _interpolate(_services(compose)["prefect-server"]["environment"]
                     ["PREFECT_SERVER_DATABASE_PASSWORD"], {})


# ----------------------------------------------------------------------------- dask, run
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _health(url: str) -> bool:
    try:
        with urllib.request.urlopen(url, timeout=2) as r:
            return r.status == 200
    except OSError:
        return False


@pytest.mark.slow
def test_dask_services_run_as_written(compose, tmp_path):
    """compose's dask-scheduler and dask-worker commands, with the hosts and ports mapped to
    free local ones: both answer their health checks; the worker is one process, one
    thread, and its preload put torch and drjit on one thread."""
    s = _services(compose)
    sched_port, sched_dash, worker_dash = _free_port(), _free_port(), _free_port()
    remap = {"8786": str(sched_port), ":8787": f":{sched_dash}", ":8789": f":{worker_dash}",
             "0.0.0.0": "127.0.0.1",
             "tcp://dask-scheduler:8786": f"tcp://127.0.0.1:{sched_port}"}
    cmd = lambda n: [str(BIN / c) if i == 0 else remap.get(c, c)
                     for i, c in enumerate(_command(s[n]))]
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PREFECT_", "DASK_"))}
    procs = []
    try:
        for name in ("dask-scheduler", "dask-worker"):
            log = open(tmp_path / f"{name}.log", "w")
            procs.append(subprocess.Popen(cmd(name), env=env, stdout=log,
                                          stderr=subprocess.STDOUT, start_new_session=True))
        deadline = time.time() + 90
        while not (_health(f"http://127.0.0.1:{sched_dash}/health")
                   and _health(f"http://127.0.0.1:{worker_dash}/health")):
            assert all(p.poll() is None for p in procs), \
                (tmp_path / "dask-worker.log").read_text()[-3000:]
            assert time.time() < deadline, "dask services not healthy in 90 s"
            time.sleep(0.5)
        probe = (
            "import sys\n"
            "from distributed import Client\n"
            "def threads():\n"
            "    import os, torch, drjit\n"
            "    return torch.get_num_threads(), drjit.thread_count(), os.environ.get('OMP_NUM_THREADS')\n"
            f"with Client('tcp://127.0.0.1:{sched_port}', timeout=60) as c:\n"
            "    c.wait_for_workers(1, timeout=60)\n"
            "    info = c.scheduler_info()['workers']\n"
            "    print([w['nthreads'] for w in info.values()], list(c.run(threads).values()))\n")
        r = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True,
                           text=True, timeout=120)
        assert r.returncode == 0, r.stderr[-3000:]
        assert r.stdout.strip().splitlines()[-1] == "[1] [(1, 1, '1')]", r.stdout
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                os.killpg(p.pid, 15)
                try:
                    p.wait(20)
                except subprocess.TimeoutExpired:
                    os.killpg(p.pid, 9)
                    p.wait()


# ----------------------------------------------------------------------------- security
def _published(svc: dict) -> list[tuple[str, str, str]]:
    """(host ip, host port, container port) of each published port, interpolated with the
    env example (short syntax IP:HOST:CONTAINER / HOST:CONTAINER / CONTAINER, or long)."""
    out = []
    for p in svc.get("ports", []):
        if isinstance(p, dict):
            out.append((str(p.get("host_ip", "")), str(p.get("published", "")),
                        str(p.get("target", ""))))
            continue
        parts = _interpolate(str(p), _env_example()).split(":")
        parts = [""] * (3 - len(parts)) + parts
        out.append(tuple(parts))
    return out


OVERRIDE = ROOT / "compose.dask-ports.yaml"


def test_published_ports_bind_loopback_and_dask_is_not_published(compose):
    s = _services(compose)
    published = {n: _published(v) for n, v in s.items() if v.get("ports")}
    assert set(published) == {"prefect-server"}, "only the Prefect API is published by default"
    assert published["prefect-server"] == [("127.0.0.1", "4200", "4200")]
    for name, svc in s.items():
        assert not any(c in ("8786", "8787", "8789") for _, _, c in _published(svc)), name
    # the override that publishes the Dask scheduler binds it to loopback too
    extra = yaml.safe_load(OVERRIDE.read_text())["services"]
    assert set(extra) == {"dask-scheduler"}
    ports = _published(extra["dask-scheduler"])
    assert {c for _, _, c in ports} == {"8786", "8787"}
    for name, svc in list(s.items()) + list(extra.items()):
        for ip, _, _ in _published(svc):
            assert ip == "127.0.0.1", f"{name} publishes on {ip or 'every interface'}"


def test_api_auth_string_required_and_passed(compose):
    s = _services(compose)
    env = _env_example()
    assert env.get("PREFECT_SERVER_API_AUTH_STRING"), "docker/.env.example must name it"
    auth = env["PREFECT_SERVER_API_AUTH_STRING"]
    srv = s["prefect-server"]["environment"]["PREFECT_SERVER_API_AUTH_STRING"]
    assert _interpolate(srv, env) == auth
    # compose refuses to start without it (${VAR:?...}), on the server and every client
    with pytest.raises(AssertionError, match="PREFECT_SERVER_API_AUTH_STRING"):
        _interpolate(srv, {})
    for name in ("worker", "register", "dask-worker", "dask-scheduler"):
        client = s[name]["environment"]["PREFECT_API_AUTH_STRING"]
        assert _interpolate(client, env) == auth, name
        with pytest.raises(AssertionError, match="PREFECT_SERVER_API_AUTH_STRING"):
            _interpolate(client, {})
    # the setting names are Prefect's own
    from prefect.settings import PREFECT_API_AUTH_STRING, PREFECT_SERVER_API_AUTH_STRING

    assert PREFECT_API_AUTH_STRING.name == "PREFECT_API_AUTH_STRING"
    assert PREFECT_SERVER_API_AUTH_STRING.name == "PREFECT_SERVER_API_AUTH_STRING"


def test_builds_in_compose_take_only_the_compose_dask_scheduler(compose, monkeypatch):
    from tetrapipe.flows.build import BuildArgumentError, check_dask_address

    s = _services(compose)
    allow = s["worker"]["environment"]["TETRAPIPE_DASK_ALLOW"]
    assert s["register"]["environment"]["TETRAPIPE_DASK_ALLOW"] == allow
    monkeypatch.setenv("TETRAPIPE_DASK_ALLOW", allow)
    sched = _command(s["dask-worker"])[2]               # the address the Dask workers join
    check_dask_address(sched, deployed=True)
    with pytest.raises(BuildArgumentError):
        check_dask_address("tcp://attacker.example:8786", deployed=True)
