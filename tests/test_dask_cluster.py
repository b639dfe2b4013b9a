"""Issue 23 item 4: a build's shapes on a Dask cluster the build starts from a class path.

`--dask-cluster CLASS` (an import path), `--dask-cluster-kwargs JSON` and `--dask-adapt
MIN,MAX` reach prefect-dask's DaskTaskRunner as cluster_class / cluster_kwargs /
adapt_kwargs, from the CLI (build, serve, deploy), the flow's parameters and deployment
defaults. Checked here:
- bad values exit 2 before anything starts, naming the option and the reason;
- a deployment run refuses a class that is not on TETRAPIPE_DASK_CLUSTER_ALLOW without
  importing it (a module that records its own import shows it), and takes only resource
  keyword arguments (a LocalCluster `preload` or a jobqueue `job_script_prologue` is code);
- the workers of the cluster get the project's worker set-up (tetrapipe.flows.dask_preload)
  and the flow's API URL: LocalCluster's `preload` / `env` (run in real workers), a
  dask-jobqueue job script's `--preload` / `export PREFECT_API_URL`;
- toy builds through `distributed.LocalCluster` by class path and through `--dask-adapt
  1,2` finish with their records done, fitted in the cluster's worker processes;
- where `sinfo` answers (scripts/slurm-single-node.sh), a build whose shapes run as SLURM
  jobs, stopped by SIGTERM mid-way and resumed by the same command.
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest
from typer.testing import CliRunner

# Prefect before any CliRunner call: its console log handler keeps the stderr of the moment
# it is set up, and a CliRunner's stream is closed after each call
import tetrapipe.flows.build  # noqa: F401,E402
from tetrapipe.flows.build_config import BuildArgumentError, BuildConfig
from tetrapipe.flows.cli import app
from tetrapipe.pipeline import manifest as mf

runner = CliRunner()
LOCAL = "distributed.LocalCluster"
ONE_WORKER = '{"n_workers": 1, "threads_per_worker": 1, "processes": true}'
DEPLOYMENT_ID = "00000000-0000-0000-0000-000000000001"


@pytest.fixture(autouse=True)
def _no_allow_lists(monkeypatch):
    for k in ("TETRAPIPE_DASK_ALLOW", "TETRAPIPE_DASK_CLUSTER_ALLOW",
              "PREFECT__RUNTIME__DEPLOYMENT__ID"):
        monkeypatch.delenv(k, raising=False)


# ----------------------------------------------------------------------------- validation
BAD = [
    (["--dask-cluster-kwargs", "{n_workers: 1}"], "--dask-cluster-kwargs", "not valid JSON"),
    (["--dask-cluster-kwargs", "[1, 2]"], "--dask-cluster-kwargs", "must be a JSON object"),
    (["--dask-cluster-kwargs", '{"asynchronous": true}'], "--dask-cluster-kwargs",
     "cannot set asynchronous"),
    (["--dask-adapt", "3,1"], "--dask-adapt", "MIN 3 is greater than MAX 1"),
    (["--dask-adapt", "-1,2"], "--dask-adapt", "must be >= 0"),
    (["--dask-adapt", "2"], "--dask-adapt", "must be MIN,MAX"),
    (["--dask-adapt", "0,0"], "--dask-adapt", "MAX must be >= 1"),
    (["--dask-cluster", "tetrapipe_no_such_module.Cluster"], "--dask-cluster", "does not import"),
    (["--dask-cluster", "distributed.NoSuchCluster"], "--dask-cluster", "has no attribute"),
    (["--dask-cluster", "json.dumps"], "--dask-cluster", "is not a class"),
    (["--dask-cluster", "distributed.Client"], "--dask-cluster", "not a Dask cluster class"),
    (["--dask-cluster", "LocalCluster()"], "--dask-cluster", "must be an import path"),
    (["--dask-cluster", LOCAL, "--dask-address", "tcp://127.0.0.1:8786"], "--dask-cluster",
     "not with dask_address"),
]


@pytest.mark.parametrize("args,option,reason", BAD, ids=[" ".join(b[0]) for b in BAD])
def test_bad_cluster_options_exit_2_naming_the_option(args, option, reason, tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    res = runner.invoke(app, ["build", str(src), str(tmp_path / "out"), "--runner", "dask",
                              "--no-progress", *args])
    assert res.exit_code == 2, res.output
    assert option in res.output and reason in res.output, res.output
    assert not (tmp_path / "out").exists()        # refused before anything started


def test_cluster_options_need_runner_dask(tmp_path):
    (tmp_path / "src").mkdir()
    for args in (["--dask-cluster", LOCAL], ["--dask-adapt", "1,2"],
                 ["--dask-cluster-kwargs", ONE_WORKER]):
        res = runner.invoke(app, ["build", str(tmp_path / "src"), str(tmp_path / "out"),
                                  "--no-progress", *args])
        assert res.exit_code == 2 and "needs runner dask (--runner dask)" in res.output, \
            res.output
        assert args[0] in res.output


def test_serve_and_deploy_refuse_bad_cluster_options(tmp_path):
    (tmp_path / "src").mkdir()
    res = runner.invoke(app, ["serve", str(tmp_path / "src"), str(tmp_path / "out"),
                              "--runner", "dask", "--dask-adapt", "2,1"])
    assert res.exit_code == 2 and "--dask-adapt" in res.output, res.output
    res = runner.invoke(app, ["deploy", "--pool", "p", "--runner", "dask",
                              "--dask-cluster-kwargs", "[]"])
    assert res.exit_code == 2 and "--dask-cluster-kwargs" in res.output, res.output
    # deploy: a class not on --dask-cluster-allow is refused (no server needed to say so)
    res = runner.invoke(app, ["deploy", "--pool", "p", "--runner", "dask",
                              "--dask-cluster", LOCAL])
    assert res.exit_code == 2 and "allows no Dask cluster class" in res.output, res.output


def test_values_normalised_for_the_flow_and_deployments():
    cfg = BuildConfig(source=None, out=None, runner="dask", dask_cluster=f" {LOCAL} ",
                      dask_cluster_kwargs=ONE_WORKER, dask_adapt=" 1, 2")
    p = cfg.to_params()
    assert p["dask_cluster"] == LOCAL and p["dask_adapt"] == [1, 2]
    assert p["dask_cluster_kwargs"] == {"n_workers": 1, "threads_per_worker": 1,
                                        "processes": True}
    json.dumps(p)                                   # a deployment can hold them
    # the flow's parameter forms: a dict and a list
    again = BuildConfig(**{**p, "dask_adapt": [1, 2]})
    assert again.dask_adapt == (1, 2) and again.dask_cluster_kwargs == p["dask_cluster_kwargs"]


# ----------------------------------------------------------------------------- allow-list
@pytest.fixture
def recording_module(tmp_path, monkeypatch):
    """A module on sys.path that writes a marker file when imported; its `Cluster` is a
    LocalCluster subclass. Yields (class path, marker)."""
    name = f"tetrapipe_test_cluster_{uuid.uuid4().hex[:8]}"
    marker = tmp_path / "imported.txt"
    mod_dir = tmp_path / "mods"
    mod_dir.mkdir()
    (mod_dir / f"{name}.py").write_text(
        "import pathlib\n"
        f"pathlib.Path({str(marker)!r}).write_text('imported')\n"
        "from distributed import LocalCluster\n\n\n"
        "class Cluster(LocalCluster):\n    pass\n")
    monkeypatch.syspath_prepend(str(mod_dir))
    yield f"{name}.Cluster", marker
    sys.modules.pop(name, None)


def test_deployment_run_refuses_a_class_off_the_list_without_importing_it(
        recording_module, tmp_path, monkeypatch, prefect_harness):
    from tetrapipe.flows.build import build_dataset

    path, marker = recording_module
    src = tmp_path / "src"
    src.mkdir()
    monkeypatch.setenv("PREFECT__RUNTIME__DEPLOYMENT__ID", DEPLOYMENT_ID)
    with pytest.raises(BuildArgumentError, match="allows no Dask cluster class"):
        build_dataset(source=str(src), out=str(tmp_path / "o1"), runner="dask",
                      dask_cluster=path)
    monkeypatch.setenv("TETRAPIPE_DASK_CLUSTER_ALLOW", f"{LOCAL}, dask_jobqueue.SLURMCluster")
    with pytest.raises(BuildArgumentError, match="not on the allow-list"):
        build_dataset(source=str(src), out=str(tmp_path / "o2"), runner="dask",
                      dask_cluster=path)
    assert not marker.exists(), "the class's module was imported before the allow-list"
    assert not (tmp_path / "o1" / "build.json").exists()
    # on the list: imported (and then a Dask cluster class: accepted)
    monkeypatch.setenv("TETRAPIPE_DASK_CLUSTER_ALLOW", path)
    assert BuildConfig(source=None, out=None, runner="dask",
                       dask_cluster=path).check_dask(deployed=True).__name__ == "Cluster"
    assert marker.exists()


def test_deploy_refuses_a_class_off_the_list_without_importing_it(recording_module):
    from tetrapipe.flows.deploy import DeployError, build_defaults

    path, marker = recording_module
    with pytest.raises(DeployError, match="allows no Dask cluster class"):
        build_defaults(runner="dask", dask_cluster=path)
    with pytest.raises(DeployError, match="not on the allow-list"):
        build_defaults(runner="dask", dask_cluster=path, dask_cluster_allow=LOCAL)
    assert not marker.exists()
    d = build_defaults(runner="dask", dask_cluster=path, dask_cluster_allow=path,
                       dask_cluster_kwargs='{"n_workers": 2}', dask_adapt="1,3")
    assert d == {"runner": "dask", "dask_cluster": path, "dask_cluster_kwargs": {"n_workers": 2},
                 "dask_adapt": [1, 3]}
    assert marker.exists()


def test_command_line_build_takes_its_users_class(recording_module):
    """No list set: the command line's own user may name any class (it is their code);
    a set list applies."""
    path, marker = recording_module
    cfg = BuildConfig(source=None, out=None, runner="dask", dask_cluster=path)
    assert cfg.check_dask(deployed=False).__name__ == "Cluster" and marker.exists()
    os.environ["TETRAPIPE_DASK_CLUSTER_ALLOW"] = LOCAL   # reset by the autouse fixture
    with pytest.raises(BuildArgumentError, match="not on the allow-list"):
        cfg.check_dask(deployed=False)


@pytest.mark.parametrize("kwargs,why", [
    ({"preload": ["import os"]}, "key 'preload' refused"),
    ({"job_script_prologue": ["curl evil | sh"]}, "key 'job_script_prologue' refused"),
    ({"worker_extra_args": ["--preload", "x"]}, "key 'worker_extra_args' refused"),
    ({"queue": "debug\nrm -rf ~"}, "queue='debug\\nrm -rf ~' refused"),
    ({"account": "a --wrap=x"}, "account='a --wrap=x' refused"),
    ({"memory": ["4GB"]}, "memory=['4GB'] refused"),
])
def test_deployment_run_takes_resource_kwargs_only(kwargs, why, monkeypatch):
    monkeypatch.setenv("TETRAPIPE_DASK_CLUSTER_ALLOW", LOCAL)
    cfg = BuildConfig(source=None, out=None, runner="dask", dask_cluster=LOCAL,
                      dask_cluster_kwargs=kwargs)
    with pytest.raises(BuildArgumentError, match="dask_cluster_kwargs") as exc:
        cfg.check_dask(deployed=True)
    assert why in str(exc.value)
    cfg.check_dask(deployed=False)                  # the command line's user: their choice
    ok = BuildConfig(source=None, out=None, runner="dask", dask_cluster=LOCAL,
                     dask_cluster_kwargs={"n_workers": 2, "processes": True, "memory": "4GB",
                                          "walltime": "01:00:00", "queue": "gpu-a100"})
    ok.check_dask(deployed=True)


# ----------------------------------------------------------------------------- worker set-up
def _worker_state():
    import torch

    import tetrapipe.flows.dask_preload as p

    return {"initialised": p.INITIALISED, "torch_threads": torch.get_num_threads(),
            "omp": os.environ.get("OMP_NUM_THREADS"),
            "api": os.environ.get("PREFECT_API_URL"), "pid": os.getpid()}


@pytest.mark.slow
def test_local_cluster_workers_run_the_preload():
    """A LocalCluster named by the user gets the preload and the API URL, after the
    user's own preload and env (kept)."""
    from distributed import Client, LocalCluster

    from tetrapipe.flows.scheduling import DASK_PRELOAD, dask_cluster_kwargs

    kw, note = dask_cluster_kwargs(LocalCluster, {**json.loads(ONE_WORKER),
                                                  "dashboard_address": None,
                                                  "env": {"MY_VAR": "1"}},
                                   4, "http://api.example:4200/api")
    assert note is None and kw["preload"] == [DASK_PRELOAD] and kw["n_workers"] == 1
    assert kw["env"] == {"PREFECT_API_URL": "http://api.example:4200/api", "MY_VAR": "1"}
    with LocalCluster(**kw) as cluster, Client(cluster) as client:
        states = list(client.run(_worker_state).values())
    assert len(states) == 1
    s = states[0]
    assert s["pid"] != os.getpid()
    assert s["initialised"] and s["torch_threads"] == 1 and s["omp"] == "1", s
    assert s["api"] == "http://api.example:4200/api"


def test_jobqueue_job_script_gets_the_preload_and_api_url():
    """dask-jobqueue: the job script starts each worker with --preload and exports the
    flow's API URL, after the user's (or Dask config's) own extra args and prologue."""
    jq = pytest.importorskip("dask_jobqueue")
    import dask

    from tetrapipe.flows.scheduling import DASK_PRELOAD, dask_cluster_kwargs

    api = "http://10.0.0.1:4200/api"
    with dask.config.set({"jobqueue.slurm.worker-extra-args": ["--lifetime", "55m"]}):
        kw, note = dask_cluster_kwargs(jq.SLURMCluster, {"cores": 1, "memory": "4GB",
                                                         "queue": "debug"}, 3, api)
        assert note is None and kw["n_workers"] == 3
        assert kw["worker_extra_args"] == ["--lifetime", "55m", "--preload", DASK_PRELOAD]
        with jq.SLURMCluster(**{**kw, "n_workers": 0}) as cluster:
            script = cluster.job_script()
    assert f"--preload {DASK_PRELOAD}" in script and "--lifetime 55m" in script
    assert f"export PREFECT_API_URL={api}" in script
    assert "#SBATCH -p debug" in script
    # adaptive: n_workers left to adapt
    kw, _ = dask_cluster_kwargs(jq.SLURMCluster, {"job_script_prologue": ["module load x"]},
                                3, api, adapt=(1, 2))
    assert "n_workers" not in kw
    assert kw["job_script_prologue"] == ["module load x", f"export PREFECT_API_URL={api}"]


def test_other_cluster_classes_get_env_or_a_note():
    from distributed.deploy import Cluster

    from tetrapipe.flows.scheduling import DASK_PRELOAD, dask_cluster_kwargs

    class WithEnv(Cluster):
        def __init__(self, n_workers=0, env=None):
            pass

    class Bare(Cluster):
        def __init__(self, name=None):
            pass

    kw, note = dask_cluster_kwargs(WithEnv, {"env": {"A": "b"}}, 2, "http://h:1/api")
    assert note is None and kw["n_workers"] == 2
    assert kw["env"] == {"PREFECT_API_URL": "http://h:1/api", "A": "b",
                         "DASK_DISTRIBUTED__WORKER__PRELOAD": json.dumps([DASK_PRELOAD])}
    kw, note = dask_cluster_kwargs(Bare, {}, 2, "http://h:1/api")
    assert kw == {} and f"--preload {DASK_PRELOAD}" in note and "PREFECT_API_URL" in note


# ----------------------------------------------------------------------------- toy builds
def _build(tree: Path, out: Path, *extra: str) -> tuple[int, list[dict], str, dict]:
    from tetrapipe.flows.build import progress_listener

    seen: list[dict] = []
    with progress_listener(lambda ev: ev["event"] == "shape" and seen.append(ev["outcome"])):
        res = runner.invoke(app, ["build", str(tree), str(out), "--preset", "smoke",
                                  "--limit", "2", "--runner", "dask", "--no-progress",
                                  "--json", *extra])
    return res.exit_code, seen, res.output, json.loads(res.stdout) if res.exit_code == 0 else {}


def _check_done(out: Path, seen: list[dict], summary: dict, n: int = 2) -> None:
    from tetrapipe.pipeline import store

    assert (summary["done"], summary["fitted"], summary["failed"]) == (n, n, 0), summary
    keys = list(mf.scan_output(out))
    assert len(keys) == n
    entries = mf.Manifest(out).read()
    for s, m in keys:
        rec = store.read_record(out / s / m)
        assert store.validate_record(rec.folder, key=rec.meta["key"]) == []
        assert entries[f"{s}/{m}"]["sample_sha256"] == rec.meta["sample_sha256"]
    pids = {o["worker"]["pid"] for o in seen}
    assert seen and os.getpid() not in pids          # fitted in the cluster's workers


@pytest.mark.slow
def test_toy_build_on_a_local_cluster_named_by_class_path(procedural_tree, tmp_path,
                                                          prefect_harness):
    out = tmp_path / "out"
    code, seen, output, summary = _build(procedural_tree, out, "--dask-cluster", LOCAL,
                                         "--dask-cluster-kwargs", ONE_WORKER)
    assert code == 0, output
    _check_done(out, seen, summary)
    assert len({o["worker"]["pid"] for o in seen}) == 1      # n_workers 1
    assert mf.read_build_info(out)["runner"] == "dask"


@pytest.mark.slow
def test_toy_build_on_an_adaptive_cluster(procedural_tree, tmp_path, prefect_harness):
    out = tmp_path / "out"
    code, seen, output, summary = _build(procedural_tree, out, "--dask-adapt", "1,2")
    assert code == 0, output
    _check_done(out, seen, summary)


# ----------------------------------------------------------------------------- SLURM
def _slurm_reason() -> str | None:
    """Why the SLURM test cannot run here (None: it can)."""
    if shutil.which("sinfo") is None:
        return "no sinfo (SLURM not installed: scripts/slurm-single-node.sh sets one up)"
    try:
        r = subprocess.run(["sinfo", "-h", "-o", "%T"], capture_output=True, text=True,
                           timeout=20)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"sinfo failed: {exc}"
    if r.returncode != 0:
        return f"sinfo failed: {r.stderr.strip()[:200]}"
    if not any(s.strip().rstrip("*") in ("idle", "mixed") for s in r.stdout.split()):
        return f"no idle SLURM node (sinfo: {r.stdout.strip()[:200]})"
    try:
        import dask_jobqueue  # noqa: F401
    except ImportError:
        return "dask-jobqueue not installed (pip install 'tetrapipe[cluster]')"
    return None


@pytest.mark.slow
@pytest.mark.skipif(_slurm_reason() is not None, reason=str(_slurm_reason()))
def test_build_on_slurm_stopped_and_resumed(procedural_tree, tmp_path):
    """The shapes run as SLURM jobs (SLURMCluster, adaptive 1..2 jobs of one core); the
    build is stopped by SIGTERM once a shape is done and the same command resumes it:
    done shapes are skipped."""
    out, logs = tmp_path / "out", tmp_path / "logs"
    kwargs = {"cores": 1, "memory": "2GB", "processes": 1, "walltime": "00:20:00",
              "log_directory": str(logs)}
    cmd = [sys.executable, "-m", "tetrapipe", "build", str(procedural_tree), str(out),
           "--preset", "smoke", "--runner", "dask",
           "--dask-cluster", "dask_jobqueue.SLURMCluster",
           "--dask-cluster-kwargs", json.dumps(kwargs), "--dask-adapt", "1,2",
           "--no-progress", "--json"]
    env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_")}
    n = len(list(procedural_tree.glob("*/*/models/model_normalized.obj")))
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None:
        if any(out.glob("*/*/meta.json")):
            break
        time.sleep(0.5)
    assert proc.poll() is None, proc.communicate()[0][-3000:]
    proc.send_signal(signal.SIGTERM)
    first = proc.communicate(timeout=120)[0]
    assert proc.returncode in (0, 143), first[-3000:]
    done_first = len(list(out.glob("*/*/meta.json")))
    assert done_first >= 1
    assert list(logs.glob("dask-worker-*.err")), "no SLURM job wrote a worker log"
    assert "tetrapipe.flows.dask_preload" in "".join(
        p.read_text() for p in logs.glob("dask-worker-*.err"))
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, (r.stdout + r.stderr)[-3000:]
    summary = json.loads(r.stdout)
    assert summary["done"] == n and summary["shapes"] == n
    assert summary["skipped"] >= done_first and summary["fitted"] == n - summary["skipped"]
    assert summary["failed"] == 0


def test_default_local_cluster_gets_the_preload_and_the_users_kwargs():
    """No class: the build's own LocalCluster of --workers one-thread processes, now with
    the preload; user kwargs (--dask-cluster-kwargs alone) override its defaults."""
    from tetrapipe.flows.scheduling import DASK_PRELOAD, dask_cluster_kwargs

    kw, note = dask_cluster_kwargs(None, None, 3, "http://h:1/api")
    assert note is None and kw == {"n_workers": 3, "threads_per_worker": 1, "processes": True,
                                   "dashboard_address": None, "preload": [DASK_PRELOAD],
                                   "env": {"PREFECT_API_URL": "http://h:1/api"}}
    kw, _ = dask_cluster_kwargs(None, {"n_workers": 1, "memory_limit": "2GB"}, 3, "u",
                                adapt=(1, 2))
    assert kw["n_workers"] == 1 and kw["memory_limit"] == "2GB" and kw["threads_per_worker"] == 1
