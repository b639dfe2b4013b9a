"""Hardening of the build service (issue 11): the Dask allow-list (item 2), the shape-task
wall-clock limit and SIGTERM (item 3), the worker memory limit and out-of-memory deaths
(item 4), OUT overlapping SOURCE or another build (item 8), and errors as messages with
exit 2 instead of tracebacks (item 9)."""
from __future__ import annotations

import json
import os
import resource
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from helpers import wait_for as _wait_for
from typer.testing import CliRunner

from tetrapipe.flows.cli import app
from tetrapipe.pipeline import manifest as mf
from tetrapipe.pipeline.workers import WorkerConfig, WorkerDied, WorkerPool, WorkerTimeout

cli = CliRunner()
SMOKE = dict(preset="smoke", resolution=16)


def _cli(*args):
    return [sys.executable, "-m", "tetrapipe.flows.cli", *map(str, args)]


def _clean_env(tmp_path):
    env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_")}
    env.update(PREFECT_HOME=str(tmp_path / "prefect_home"), PREFECT_SERVER_ANALYTICS_ENABLED="false")
    env.pop("TETRAPIPE_DASK_ALLOW", None)
    return env


def _one_shape(procedural_tree, dest: Path) -> str:
    """A source tree of the procedural tree's first shape; returns its key."""
    first = sorted(p for p in procedural_tree.iterdir() if p.is_dir())[0]
    model = sorted(first.iterdir())[0]
    shutil.copytree(model, dest / first.name / model.name)
    return f"{first.name}/{model.name}"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:   # a zombie of ours is gone too
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


# ----------------------------------------------------------------------------- stand-ins
# module-level: the spawned workers import them (the test folder is on their sys.path)
def _sleep(seconds):
    time.sleep(seconds)
    return os.getpid()


def _rlimit_as():
    return resource.getrlimit(resource.RLIMIT_AS)[0]


def _alloc(mb):
    return len(bytearray(mb * 2**20))


def _note(job) -> None:
    with open(Path(job.out) / "attempts.txt", "a") as f:
        f.write(f"{os.getpid()}\n")


def _attempts(out: Path) -> list[int]:
    p = out / "attempts.txt"
    return [int(x) for x in p.read_text().split()] if p.exists() else []


def _hang_job(job):
    _note(job)
    time.sleep(600)


def _alloc_job(job):
    _note(job)
    return len(bytearray(64 * 2**30))     # far over any limit the test sets


def _oom_killed_job(job):
    _note(job)
    os.kill(os.getpid(), signal.SIGKILL)  # what the kernel's OOM killer does


# ----------------------------------------------------------------------------- item 2
def test_dask_address_allow_list(monkeypatch):
    from tetrapipe.flows.build import BuildArgumentError, check_dask_address

    monkeypatch.delenv("TETRAPIPE_DASK_ALLOW", raising=False)
    check_dask_address("tcp://127.0.0.1:8786")                  # the CLI user's own choice
    with pytest.raises(BuildArgumentError, match="allows no Dask scheduler"):
        check_dask_address("tcp://127.0.0.1:8786", deployed=True)
    monkeypatch.setenv("TETRAPIPE_DASK_ALLOW", "dask-scheduler:8786, 10.0.0.5:9000")
    for ok in ("tcp://dask-scheduler:8786", "dask-scheduler:8786", "tcp://dask-scheduler",
               "tcp://10.0.0.5:9000"):
        check_dask_address(ok, deployed=True)
        check_dask_address(ok)
    for bad in ("tcp://evil.example:8786", "tcp://dask-scheduler:8787", "tls://10.0.0.5:9000",
                "tcp://dask-scheduler:8786@evil:1", "not an address"):
        with pytest.raises(BuildArgumentError):
            check_dask_address(bad, deployed=True)
        with pytest.raises(BuildArgumentError):
            check_dask_address(bad)


def test_dask_address_refused_by_build_flow_and_deploy(procedural_tree, tmp_path, monkeypatch,
                                                       prefect_harness):
    from tetrapipe.flows.build import BuildArgumentError, build_dataset
    from tetrapipe.flows.build_cli import run_build_cli
    from tetrapipe.flows.deploy import DeployError, build_defaults

    monkeypatch.setenv("TETRAPIPE_DASK_ALLOW", "dask-scheduler:8786")
    msgs = []
    assert run_build_cli(source=procedural_tree, out=tmp_path / "o", runner="dask",
                         dask_address="tcp://evil:8786", progress=False, err=msgs.append) == 2
    assert "allow-list" in msgs[0] and "evil" in msgs[0]
    # the flow parameter of a deployment run (deployment id set): no list -> no address
    monkeypatch.delenv("TETRAPIPE_DASK_ALLOW")
    monkeypatch.setenv("PREFECT__RUNTIME__DEPLOYMENT__ID", "00000000-0000-0000-0000-000000000001")
    with pytest.raises(BuildArgumentError, match="allows no Dask scheduler"):
        build_dataset(source=str(procedural_tree), out=str(tmp_path / "o"), runner="dask",
                      dask_address="tcp://127.0.0.1:8786", **SMOKE)
    assert not (tmp_path / "o").exists()
    # deploy: a default dask_address must be on --dask-allow (or the environment's list)
    with pytest.raises(DeployError, match="allows no Dask scheduler"):
        build_defaults(runner="dask", dask_address="tcp://evil:8786")
    with pytest.raises(DeployError, match="allow-list"):
        build_defaults(runner="dask", dask_address="tcp://evil:8786",
                       dask_allow="dask-scheduler:8786")
    p = build_defaults(runner="dask", dask_address="tcp://dask-scheduler:8786",
                       dask_allow="dask-scheduler:8786")
    assert p["dask_address"] == "tcp://dask-scheduler:8786"
    r = cli.invoke(app, ["deploy", "--pool", "p", "--runner", "dask", "--dask-address",
                         "tcp://evil:8786"])
    assert r.exit_code == 2 and "Traceback" not in r.output


# ----------------------------------------------------------------------------- item 3
def test_pool_timeout_kills_the_worker_and_replaces_it():
    with WorkerPool(WorkerConfig(workers=1)) as pool:
        pid = pool.run(_sleep, 0)
        t0 = time.perf_counter()
        with pytest.raises(WorkerTimeout, match="limit"):
            pool.run(_sleep, 60, timeout=1.0)
        assert time.perf_counter() - t0 < 10
        deadline = time.time() + 10
        while _alive(pid):
            assert time.time() < deadline, "the timed-out worker still runs"
            time.sleep(0.05)
        assert pool.replaced == 1
        assert pool.run(_sleep, 0) != pid            # a fresh process
        assert pool.run(_sleep, 0.1, timeout=60) != pid


def test_default_task_timeout_scales_with_the_preset():
    from tetrapipe.flows.build import default_task_timeout
    from tetrapipe.flows.build_config import BuildConfig

    t = {p: default_task_timeout(p) for p in ("smoke", "toy", "fast", "paper")}
    assert 0 < t["smoke"] < t["toy"] < t["fast"] < t["paper"]
    assert t["paper"] >= 10 * 6.8 * 3600          # 10x the measured CPU time per shape
    assert default_task_timeout("fast", 192) > t["fast"]
    with pytest.raises(ValueError, match="timeout"):
        BuildConfig(".", "/tmp/x-never", task_timeout=-1)


def test_task_timeout_fails_as_timeout_after_one_retry(procedural_tree, tmp_path, monkeypatch,
                                                       prefect_harness):
    import tetrapipe.flows.build as fb

    src, out = tmp_path / "src", tmp_path / "out"
    key = _one_shape(procedural_tree, src)
    monkeypatch.setattr(fb, "process_shape", _hang_job)
    monkeypatch.setattr("tetrapipe.flows.scheduling.WORKER_PRELOAD", ())
    t0 = time.perf_counter()
    s = fb.build_dataset(source=str(src), out=str(out), workers=1, task_timeout=12, **SMOKE)
    assert time.perf_counter() - t0 < 120
    assert s["failed"] == 1 and s["exit_code"] == 4       # nothing done: the run failed
    failure = mf.read_failure(out / key)
    assert failure["reason"] == "timeout" and failure["transient"] is False
    assert failure["attempts"] == 2 and "12 s" in failure["message"]
    pids = _attempts(out)
    assert 1 <= len(pids) <= 2          # retried once at most (a slow start may eat one)
    time.sleep(1.5)
    assert not any(_alive(p) for p in pids), "a timed-out worker was not killed"
    # the next build does not retry it for the same inputs
    s2 = fb.build_dataset(source=str(src), out=str(out), workers=1, task_timeout=12, **SMOKE)
    assert s2["failed"] == 1 and _attempts(out) == pids



@pytest.mark.slow
def test_sigterm_stops_the_build_within_30_s_and_a_rerun_completes(procedural_tree, tmp_path):
    from tetrapipe.pipeline import atomic
    from tetrapipe.pipeline.lock import BuildLock

    out = tmp_path / "out"
    env = _clean_env(tmp_path)
    args = ["build", procedural_tree, out, "--limit", 2, "--workers", 1, "--preset", "smoke",
            "--resolution", 16, "--no-progress"]
    log = open(tmp_path / "build.log", "w")
    proc = subprocess.Popen(_cli(*args), env=env, stdout=log, stderr=subprocess.STDOUT,
                            start_new_session=True)
    try:
        _wait_for(lambda: any((out / ".work").rglob("checkpoint.pt")) if (out / ".work").is_dir()
                  else False, 300, "a fit in flight", proc)
        fit_logs = list((out / ".work").rglob("fit.log"))
        worker_pids = {int(line.rsplit("pid", 1)[1]) for f in fit_logs
                       for line in f.read_text().splitlines() if " pid " in line}
        t0 = time.time()
        proc.send_signal(signal.SIGTERM)
        try:
            rc = proc.wait(30)
        except subprocess.TimeoutExpired:
            raise AssertionError("the build ignored SIGTERM for 30 s") from None
        took = time.time() - t0
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        log.close()
    text = (tmp_path / "build.log").read_text()
    assert rc == 143, text[-3000:]
    assert "stopped by SIGTERM" in text and "Traceback" not in text, text[-3000:]
    assert took < 30
    time.sleep(1.5)                    # the workers' parent-watch exits them within 1 s
    assert worker_pids and not any(_alive(p) for p in worker_pids)
    # the lock is free and the records consistent: nothing half-written outside .work
    BuildLock(out).acquire().release()
    assert not [p for p in out.rglob("*") if atomic.is_temp_name(p.name)
                and mf.WORK_DIR not in p.parts]
    assert json.loads((out / mf.BUILD_INFO_NAME).read_text())["state"] == "interrupted"
    r = subprocess.run(_cli(*args, "--json"), env=env, capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    summary = json.loads(r.stdout)
    assert summary["done"] == 2 and summary["failed"] == 0


# ----------------------------------------------------------------------------- item 4
def test_worker_memory_limit():
    from tetrapipe.pipeline.workers import default_memory_limit_mb, physical_memory_mb

    with WorkerPool(WorkerConfig(workers=1, memory_limit_mb=3072)) as pool:
        assert pool.run(_rlimit_as) == 3072 * 2**20
        with pytest.raises(MemoryError):
            pool.run(_alloc, 8192)
        assert pool.run(_alloc, 64) == 64 * 2**20      # the worker survives it
        assert pool.replaced == 0
    with WorkerPool(WorkerConfig(workers=1, memory_limit_mb=0)) as pool:
        assert pool.run(_rlimit_as) == resource.getrlimit(resource.RLIMIT_AS)[0]
    # the default: a fraction of physical memory, at least 4 GiB
    d = default_memory_limit_mb()
    assert 4096 <= d <= max(4096, physical_memory_mb())
    assert WorkerPool(WorkerConfig(workers=1)).memory_limit_mb == d


@pytest.mark.parametrize("job", [_alloc_job, _oom_killed_job], ids=["MemoryError", "SIGKILL"])
def test_out_of_memory_is_too_large_after_one_retry(job, procedural_tree, tmp_path, monkeypatch,
                                                    prefect_harness):
    import tetrapipe.flows.build as fb

    src, out = tmp_path / "src", tmp_path / "out"
    key = _one_shape(procedural_tree, src)
    monkeypatch.setattr(fb, "process_shape", job)
    monkeypatch.setattr("tetrapipe.flows.scheduling.WORKER_PRELOAD", ())
    s = fb.build_dataset(source=str(src), out=str(out), workers=1, worker_memory_mb=3072,
                         **SMOKE)
    assert s["failed"] == 1
    failure = mf.read_failure(out / key)
    assert failure["reason"] == "too_large" and failure["transient"] is False, failure
    assert failure["attempts"] == 2 and "3072 MiB" in failure["message"]
    assert len(_attempts(out)) == 2                   # one retry, not three
    s2 = fb.build_dataset(source=str(src), out=str(out), workers=1, worker_memory_mb=3072,
                          **SMOKE)
    assert s2["failed"] == 1 and len(_attempts(out)) == 2    # not retried by the next build


def test_worker_died_keeps_its_exit_status():
    e = WorkerDied("x", exitcode=-9)
    assert e.out_of_memory and not WorkerDied("x", exitcode=-11).out_of_memory
    import pickle

    assert pickle.loads(pickle.dumps(e)).exitcode == -9


# ----------------------------------------------------------------------------- item 8
def _build_code(source, out, **kw):
    from tetrapipe.flows.build_cli import run_build_cli

    msgs = []
    code = run_build_cli(source=source, out=out, progress=False, err=msgs.append, **SMOKE, **kw)
    return code, " ".join(msgs)


def test_out_inside_source_refused(procedural_tree, tmp_path, monkeypatch):
    import tetrapipe.flows.build as fb

    monkeypatch.setattr(fb, "build_dataset", lambda **kw: pytest.fail("the flow started"))
    src = tmp_path / "src"
    shutil.copytree(procedural_tree, src)
    code, msg = _build_code(src, src / "dataset")
    assert code == 2 and "inside source" in msg
    # through a symlink: real paths are compared
    (tmp_path / "link").symlink_to(src)
    code, msg = _build_code(src, tmp_path / "link" / "dataset")
    assert code == 2 and "inside source" in msg
    r = cli.invoke(app, ["build", str(src), str(src / "sub" / "out"), "--no-progress"])
    assert r.exit_code == 2 and "Traceback" not in r.output


def test_out_containing_source_refused(procedural_tree, tmp_path, monkeypatch):
    import tetrapipe.flows.build as fb

    monkeypatch.setattr(fb, "build_dataset", lambda **kw: pytest.fail("the flow started"))
    src = tmp_path / "top" / "src"
    shutil.copytree(procedural_tree, src)
    code, msg = _build_code(src, tmp_path / "top")
    assert code == 2 and "contains source" in msg


def test_out_around_or_inside_another_build_refused(procedural_tree, tmp_path, monkeypatch):
    import tetrapipe.flows.build as fb

    monkeypatch.setattr(fb, "build_dataset", lambda **kw: pytest.fail("the flow started"))
    other = tmp_path / "all" / "other-build"
    other.mkdir(parents=True)
    mf.write_build_info(other, {"state": "running"})
    code, msg = _build_code(procedural_tree, tmp_path / "all")
    assert code == 2 and "contains another build's output" in msg
    code, msg = _build_code(procedural_tree, other / "nested")
    assert code == 2 and "inside another build's output" in msg
    # a running build's lock alone marks it too (before its build.json is written)
    (other / mf.BUILD_INFO_NAME).unlink()
    from tetrapipe.pipeline.lock import BuildLock

    with BuildLock(other, command="tetrapipe build"):
        code, msg = _build_code(procedural_tree, tmp_path / "all")
    assert code == 2 and "another build" in msg
    from tetrapipe.flows.build import check_out_path

    (other / ".lock").write_text("12345\n")     # somebody else's lock file: not a build
    check_out_path(procedural_tree, tmp_path / "all")
    # its own earlier build.json is no obstacle to a rerun
    mine = tmp_path / "mine"
    mine.mkdir()
    mf.write_build_info(mine, {"state": "finished"})
    check_out_path(procedural_tree, mine)


def test_deploy_refuses_overlapping_source_and_out(tmp_path):
    from tetrapipe.flows.deploy import DeployError, build_defaults

    with pytest.raises(DeployError, match="inside source"):
        build_defaults(source=str(tmp_path / "s"), out=str(tmp_path / "s" / "o"))
    with pytest.raises(DeployError, match="contains source"):
        build_defaults(source=str(tmp_path / "o" / "s"), out=str(tmp_path / "o"))
    (tmp_path / "s").mkdir()
    (tmp_path / "l").symlink_to(tmp_path / "s")
    with pytest.raises(DeployError, match="inside source"):
        build_defaults(source=str(tmp_path / "s"), out=str(tmp_path / "l" / "o"))
    r = cli.invoke(app, ["deploy", "--pool", "p", "--source", str(tmp_path / "s"), "--out",
                         str(tmp_path / "s" / "o")])
    assert r.exit_code == 2 and "inside source" in r.output and "Traceback" not in r.output


# ----------------------------------------------------------------------------- item 9
def _deny_writes(monkeypatch, path: Path) -> None:
    """Make `path` read-only: chmod, and for root (who writes anyway) os.access says no."""
    path.chmod(0o555)
    if os.geteuid() == 0:
        real = os.access

        def access(p, mode, *a, **kw):
            if mode & os.W_OK and Path(p).absolute() == path.absolute():
                return False
            return real(p, mode, *a, **kw)

        monkeypatch.setattr(os, "access", access)


@pytest.mark.parametrize("where", ["out", "parent"])
def test_read_only_out_is_a_message_and_exit_2(where, procedural_tree, tmp_path, monkeypatch):
    import tetrapipe.flows.build as fb

    monkeypatch.setattr(fb, "build_dataset", lambda **kw: pytest.fail("the flow started"))
    ro = tmp_path / "ro"
    ro.mkdir()
    out = ro if where == "out" else ro / "new" / "dataset"
    try:
        _deny_writes(monkeypatch, ro)
        r = cli.invoke(app, ["build", str(procedural_tree), str(out), "--no-progress"])
    finally:
        ro.chmod(0o755)
    assert r.exit_code == 2, r.output
    assert "not writable" in r.output and "Traceback" not in r.output
    assert isinstance(r.exception, SystemExit)


def test_out_under_a_file_is_a_message_and_exit_2(procedural_tree, tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    r = subprocess.run(_cli("build", procedural_tree, f / "out", "--no-progress"),
                       capture_output=True, text=True, env=_clean_env(tmp_path), timeout=120)
    assert r.returncode == 2, r.stderr[-2000:]
    assert "not a folder" in r.stderr and "Traceback" not in r.stderr + r.stdout


def test_discover_errors_are_messages_and_exit_2(procedural_tree, tmp_path):
    r = subprocess.run(_cli("discover", tmp_path / "missing"), capture_output=True, text=True,
                       env=_clean_env(tmp_path), timeout=120)
    assert r.returncode == 2 and "missing" in r.stderr
    assert "Traceback" not in r.stderr + r.stdout
    bad = tmp_path / "bad.csv"
    bad.write_text("id,synset\n1,2\n")
    cases = [[str(tmp_path / "missing")], [str(procedural_tree / "nope")],
             [str(procedural_tree), "--split-csv", str(bad), "--split", "train"],
             [str(procedural_tree), "--split-csv", str(tmp_path / "none.csv"), "--split", "train"],
             [str(procedural_tree), "--split-csv", str(tmp_path), "--split", "train"]]
    binary = tmp_path / "binary.csv"
    binary.write_bytes(b"\xff\xfe\x00garbage\x00\n\x00")
    cases.append([str(procedural_tree), "--split-csv", str(binary), "--split", "train"])
    for args in cases:
        r = cli.invoke(app, ["discover", *args])
        assert r.exit_code == 2, (args, r.output)
        assert "error:" in r.output and "Traceback" not in r.output, (args, r.output)
        assert isinstance(r.exception, SystemExit), (args, r.exception)
