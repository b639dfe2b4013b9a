"""The dataset build: worker pool (unit, with stand-in work) and the `build-dataset` flow
(integration, real smoke fits on toy meshes under the Prefect test harness)."""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from helpers import wait_for as _wait_for

from tetrapipe.flows.artifacts import artifact_key
from tetrapipe.pipeline import manifest as mf
from tetrapipe.pipeline import store
from tetrapipe.pipeline.workers import WorkerConfig, WorkerDied, WorkerPool


# ----------------------------------------------------------------------------- stand-ins
# module-level so the spawned workers can import them
def _square(x):
    return x * x


def _identity_info(_):
    import torch

    return {"pid": os.getpid(), "torch_threads": torch.get_num_threads(),
            "omp": os.environ.get("OMP_NUM_THREADS")}


def _die_once(marker: str):
    """Kill its own process the first time (marker absent), succeed afterwards."""
    p = Path(marker)
    if not p.exists():
        p.write_text(str(os.getpid()))
        os.kill(os.getpid(), signal.SIGKILL)
    return os.getpid()


def _raise_value_error(msg):
    raise ValueError(msg)


def _sleep_pid(seconds):
    time.sleep(seconds)
    return os.getpid()


# ----------------------------------------------------------------------------- worker pool
def test_pool_runs_in_long_lived_single_thread_processes():
    with WorkerPool(WorkerConfig(workers=2)) as pool:
        assert pool.run(_square, 7) == 49
        infos = [pool.run(_identity_info, i) for i in range(4)]
        assert all(i["pid"] != os.getpid() for i in infos)
        assert all(i["torch_threads"] == 1 and i["omp"] == "1" for i in infos)
        # 4 calls, 2 processes: each slot keeps its process (long-lived, not one per task)
        pids = {i["pid"] for i in infos}
        assert len(pids) == 2 and pids == set(pool.pids())


def _rendezvous(folder, i, timeout):
    """Leave mark i in folder, then wait for both marks: only calls that run at once meet."""
    Path(folder, str(i)).touch()
    end = time.time() + timeout
    while time.time() < end:
        if all(Path(folder, str(j)).exists() for j in (0, 1)):
            return os.getpid(), True
        time.sleep(0.01)
    return os.getpid(), False


def test_pool_runs_calls_concurrently_in_distinct_processes(tmp_path):
    with WorkerPool(WorkerConfig(workers=2)) as pool:
        results = [None, None]

        def call(i):
            results[i] = pool.run(_rendezvous, str(tmp_path), i, 60.0)

        threads = [threading.Thread(target=call, args=(i,)) for i in range(2)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert len({r[0] for r in results}) == 2              # two processes
        # each call saw the other's mark while it waited: they ran at once (a rendezvous, not
        # overlapping sleeps, which a loaded machine's process start-up could push apart)
        assert all(r[1] for r in results)


def test_dead_worker_is_replaced_and_reported_as_transient(tmp_path):
    marker = tmp_path / "died"
    with WorkerPool(WorkerConfig(workers=1)) as pool:
        with pytest.raises(WorkerDied):
            pool.run(_die_once, str(marker))
        assert pool.replaced == 1
        dead_pid = int(marker.read_text())
        pid = pool.run(_die_once, str(marker))      # the retry succeeds in a fresh process
        assert pid != dead_pid
        assert pool.run(_square, 3) == 9


def test_exceptions_of_the_work_propagate_unchanged():
    with WorkerPool(WorkerConfig(workers=1)) as pool:
        with pytest.raises(ValueError, match="bad shape"):
            pool.run(_raise_value_error, "bad shape")
        assert pool.replaced == 0
        assert pool.run(_square, 2) == 4


def test_max_tasks_per_worker_recycles_the_process():
    with WorkerPool(WorkerConfig(workers=1, max_tasks_per_worker=2)) as pool:
        pids = [pool.run(_sleep_pid, 0) for _ in range(4)]
        assert pids[0] == pids[1] and pids[2] == pids[3] and pids[1] != pids[2]


@pytest.mark.parametrize("limit", [1, 2, 3])
def test_recycling_after_start_never_stalls(limit):
    """start()'s probe counts as a call and may still be queued when the first call comes:
    the executor's own max_tasks_per_child must keep replacing the process (CPython
    gh-115634 stalls when calls queue behind a retiring worker)."""
    with WorkerPool(WorkerConfig(workers=1, max_tasks_per_worker=limit)).start() as pool:
        pids = [pool.run(_sleep_pid, 0, timeout=60) for _ in range(2 * limit + 2)]
    assert len(set(pids)) >= 2                  # recycled at least once, no call timed out


_INIT_MARK = "TETRAPIPE_TEST_INITIALIZER"


def _mark_initialized():
    os.environ[_INIT_MARK] = str(os.getpid())


def _env(name):
    return os.environ.get(name)


def test_initializers_run_in_each_worker_and_flows_limits_drjit():
    from tetrapipe.flows.worker_init import WORKER_INITIALIZERS

    with WorkerPool(WorkerConfig(workers=1, initializers=(_mark_initialized,))) as pool:
        assert pool.run(_env, _INIT_MARK) == str(pool.pids()[0])
    with WorkerPool(WorkerConfig(workers=1, initializers=WORKER_INITIALIZERS)) as pool:
        assert pool.run(_drjit_threads) == 1
    with WorkerPool(WorkerConfig(workers=1)) as pool:   # the library alone: drjit untouched
        assert pool.run(_has_module, "drjit") is False


def _drjit_threads():
    import drjit

    return drjit.thread_count()


def _has_module(name):
    import sys

    return name in sys.modules


def test_start_spawns_all_workers_with_preloaded_modules():
    with WorkerPool(WorkerConfig(workers=2, preload=("tetrapipe.pipeline.dataset",))).start() as pool:
        deadline = time.time() + 60
        while len(pool.pids()) < 2:
            assert time.time() < deadline
            time.sleep(0.05)
        assert pool.run(_has_module, "tetrapipe.pipeline.dataset")


def test_pool_rejects_zero_workers():
    with pytest.raises(ValueError):
        WorkerPool(WorkerConfig(workers=0))


# ----------------------------------------------------------------------------- config, job
def test_build_config_is_the_flow_signature():
    """BuildConfig's fields are build-dataset's parameters (names, order, defaults): the CLI,
    the flow and deploy check one set, and deployments pass them by name."""
    import dataclasses
    import inspect

    import tetrapipe.flows.build as fb
    from tetrapipe.flows.build_config import BuildArgumentError, BuildConfig
    from tetrapipe.flows.deploy import DeployError

    sig = inspect.signature(fb.build_dataset.fn).parameters
    flds = dataclasses.fields(BuildConfig)
    assert [f.name for f in flds] == list(sig)
    assert all(f.default == sig[f.name].default for f in flds if f.name not in ("source", "out"))
    cfg = BuildConfig(Path("src"), "out", synsets=["a"], quality=["fscore_h>=0.5"],
                      max_failed="0.5", shapes_per_task="2")
    assert (cfg.source, cfg.synsets, cfg.max_failed, cfg.shapes_per_task) == ("src", ("a",), 0.5, 2)
    assert cfg.to_params()["synsets"] == ["a"] and cfg.gate.to_dict() != BuildConfig("s", "o").gate.to_dict()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.workers = 2
    for bad, msg in (({"preset": "huge"}, "unknown preset"), ({"workers": 0}, "workers"),
                     ({"split": "train"}, "needs split_csv"), ({"boundary": "x"}, "boundary"),
                     ({"quality": ["fscore_h=1"]}, "fscore_h"),
                     ({"dask_address": "tcp://h:1"}, "needs runner dask")):
        with pytest.raises(BuildArgumentError, match=msg):
            BuildConfig("s", "o", **bad)
    assert issubclass(DeployError, BuildArgumentError) and issubclass(BuildArgumentError, ValueError)


def test_shape_job_pickles_and_names_its_folders(tmp_path):
    import pickle

    from tetrapipe.flows.shape_job import ShapeJob

    job = ShapeJob(out=str(tmp_path), record={"synset": "s", "model_id": "m", "path": None,
                                              "split": "train"},
                   preset="smoke", overrides={"resolution": 16},
                   config_hash="c", grid_hash="g", num_vertices=8)
    assert pickle.loads(pickle.dumps(job)) == job
    assert (job.synset, job.model_id, job.path, job.split) == ("s", "m", None, "train")
    assert job.key == "s/m" and job.folder == mf.record_folder(tmp_path, "s", "m")
    assert job.work == mf.work_folder(tmp_path, "s", "m")
    assert job.decide().todo == "fit" and job.decide().record_key is None


def test_shape_job_decides_once_from_its_failure(tmp_path):
    """ShapeJob.decide is the one done / known-failed check: a deterministic failure for
    the same inputs is KNOWN_FAILED (not retried) unless retry_failed, which retries it
    and marks it `retried` (its checkpoint is dropped); a transient one is simply refitted."""
    from tetrapipe.flows.shape_job import FIT, KNOWN_FAILED, ShapeJob

    job = ShapeJob(out=str(tmp_path), record={"synset": "s", "model_id": "m", "path": None},
                   preset="smoke", overrides={}, config_hash="c", grid_hash="g", num_vertices=8)
    job.folder.mkdir(parents=True)
    mf.write_failure(job.folder, synset="s", model_id="m", reason="diverged", message="x",
                     source=None, config_hash="c", grid_hash="g")
    assert job.decide().todo == KNOWN_FAILED and job.decide().failure["reason"] == "diverged"
    again = job.decide(retry_failed=True)
    assert again.todo == FIT and again.retried
    mf.write_failure(job.folder, synset="s", model_id="m", reason="io_error", message="x",
                     source=None, config_hash="c", grid_hash="g", transient=True)
    assert job.decide().todo == FIT and not job.decide().retried


# ----------------------------------------------------------------------------- the flow
# Real smoke fits (R=16) on procedural toy shapes, under the Prefect test harness.
SMOKE = dict(preset="smoke", resolution=16)
N_SHAPES = 3                                  # first shapes of the toy tree, sorted


def _meta(out, key):
    return json.loads((Path(out) / key / "meta.json").read_text())


def _done_keys(out):
    return {f"{s}/{m}" for s, m in mf.scan_output(out)
            if (Path(out) / s / m / "meta.json").exists()}


@pytest.fixture(scope="module")
def full_build(procedural_tree, tmp_path_factory, prefect_harness):
    """One uninterrupted process-runner build of N_SHAPES shapes with 2 workers."""
    from tetrapipe.flows.build import build_dataset

    out = tmp_path_factory.mktemp("build") / "out"
    summary = build_dataset(source=str(procedural_tree), out=str(out), limit=N_SHAPES,
                            workers=2, runner="process", **SMOKE)
    return out, summary


def _clean_env(tmp_path):
    env = dict(os.environ)
    for k in list(env):
        if k.startswith("PREFECT_"):
            del env[k]
    env.update(PREFECT_HOME=str(tmp_path / "prefect_home"), PREFECT_SERVER_ANALYTICS_ENABLED="false")
    return env


def _cli(*args):
    return [sys.executable, "-m", "tetrapipe.flows.cli", *map(str, args)]


@pytest.mark.slow
def test_full_build(full_build):
    out, summary = full_build
    assert summary["exit_code"] == 0
    assert (summary["done"], summary["failed"], summary["pending"], summary["stale"]) == (N_SHAPES, 0, 0, 0)
    assert summary["fitted"] == N_SHAPES and summary["skipped"] == 0
    keys = _done_keys(out)
    assert len(keys) == N_SHAPES
    info = mf.read_build_info(out)
    for key in keys:
        folder = out / key
        meta = _meta(out, key)
        assert store.validate_record(folder, key=meta["key"], num_vertices=info["num_vertices"]) == []
        assert {p.name for p in folder.iterdir()} >= {"sample.npz", "meta.json", "mesh.ply", "preview.png"}
        assert meta["config_hash"] == info["config_hash"] and meta["grid"]["hash"] == info["grid_hash"]
    # manifest consistent with the records
    entries = mf.Manifest(out).read()
    assert set(entries) == keys
    for key, e in entries.items():
        meta = _meta(out, key)
        assert e["status"] == "done" and e["record_key"] == meta["key"]
        assert e["sample_sha256"] == meta["sample_sha256"]
    assert not (out / ".work").exists()               # work folders removed after success
    assert not (out / ".lock").exists()
    assert info["state"] == "finished" and info["summary"]["done"] == N_SHAPES
    html = (out / "report.html").read_text()
    assert all(k.split("/")[1] in html for k in keys) and "preview.png" in html


@pytest.mark.slow
def test_build_publishes_prefect_artifacts(full_build):
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import ArtifactFilter, ArtifactFilterFlowRunId

    out, summary = full_build
    with get_client(sync_client=True) as client:
        arts = client.read_artifacts(artifact_filter=ArtifactFilter(
            flow_run_id=ArtifactFilterFlowRunId(any_=[summary["flow_run_id"]])))
    # one key history per dataset: build-<kind>-<dataset slug>-<hash of OUT's real path>
    keys = {kind: artifact_key(kind, out) for kind in ("progress", "metrics", "summary", "report")}
    assert all(k.startswith(f"build-{kind}-") and k.endswith(
        hashlib.sha256(os.path.realpath(out).encode()).hexdigest()[:8]) for kind, k in keys.items())
    by_key = {a.key: a for a in arts}
    assert set(keys.values()) <= set(by_key) and summary["artifacts"] == keys
    assert float(by_key[keys["progress"]].data) == pytest.approx(100.0)
    assert "fitted 3" in by_key[keys["summary"]].data
    report = by_key[keys["report"]].data          # markdown: the summary inline, no file:// link
    assert "report.html" in report and "file://" not in report and "## Worst shapes" in report
    assert f"done {N_SHAPES}" in report
    table = by_key[keys["metrics"]].data
    table = json.loads(table) if isinstance(table, str) else table
    assert len(table) == N_SHAPES and {"shape", "fscore_h", "chamfer_l1"} <= set(table[0])


@pytest.mark.slow
def test_build_run_is_named_tagged_and_its_tasks_hold_the_fit_log(full_build):
    """Prefect's conventions (issue 23), read back from the API: the run is named after the
    preset and the dataset and tagged with both, and each fit-shape task run holds its fit's
    log (progress, timings, metrics, the quality verdict)."""
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import (
        FlowRunFilter,
        FlowRunFilterId,
        LogFilter,
        LogFilterTaskRunId,
        TaskRunFilter,
    )
    from prefect.logging.handlers import APILogHandler

    out, summary = full_build
    label = "/".join(Path(out).absolute().parts[-2:])
    # the API's log worker sends in batches, in the background: what the flow logged last may
    # still be queued when the in-process build returns (a loaded machine: seconds)
    APILogHandler().flush()
    with get_client(sync_client=True) as client:
        run = client.read_flow_run(summary["flow_run_id"])
        tasks = client.read_task_runs(flow_run_filter=FlowRunFilter(
            id=FlowRunFilterId(any_=[run.id])), task_run_filter=TaskRunFilter())
        fits = [t for t in tasks if t.name.startswith("fit ")]
        deadline = time.monotonic() + 60
        while True:
            logs = client.read_logs(log_filter=LogFilter(task_run_id=LogFilterTaskRunId(
                any_=[t.id for t in fits])))
            by_task: dict = {}
            for rec in logs:
                by_task.setdefault(rec.task_run_id, []).append(rec.message)
            if set(by_task) == {t.id for t in fits} or time.monotonic() > deadline:
                break
            time.sleep(1.0)
    assert run.name == f"build smoke {label}"
    assert {"tetrapipe", "smoke", label} <= set(run.tags)
    assert len(fits) == N_SHAPES
    assert set(by_task) == {t.id for t in fits}           # every shape's task run has its log
    for msgs in by_task.values():
        text = "\n".join(msgs)
        assert "fitted in" in text and "timings:" in text and "metrics: chamfer_l1" in text
        assert "quality: " in text
        assert len(msgs) <= 200 + 1                        # bounded (shape_job.LOG_LINES)


@pytest.mark.slow
def test_rerun_does_no_fitting(full_build, procedural_tree, prefect_harness):
    from tetrapipe.flows.build import build_dataset

    out, _ = full_build
    before = {k: (_meta(out, k)["computed_at"], (out / k / "meta.json").stat().st_mtime_ns,
                  (out / k / "sample.npz").stat().st_mtime_ns) for k in _done_keys(out)}
    # what a kill -9 inside atomic_path leaves behind, and a user's dotfile that is no temp
    leftover = out / sorted(before)[0] / ".sample.npz.k3j9x_2a.tmp"
    leftover.write_bytes(b"half")
    keep = out / ".notes.tmp"
    keep.write_text("mine")
    summary = build_dataset(source=str(procedural_tree), out=str(out), limit=N_SHAPES,
                            workers=2, runner="process", **SMOKE)
    assert summary["fitted"] == 0 and summary["skipped"] == N_SHAPES and summary["exit_code"] == 0
    assert not leftover.exists() and keep.read_text() == "mine"
    keep.unlink()
    after = {k: (_meta(out, k)["computed_at"], (out / k / "meta.json").stat().st_mtime_ns,
                 (out / k / "sample.npz").stat().st_mtime_ns) for k in _done_keys(out)}
    assert after == before


@pytest.mark.slow
def test_config_change_recomputes_only_stale_shapes(full_build, procedural_tree, tmp_path,
                                                    prefect_harness):
    from tetrapipe.flows.build import build_dataset
    from tetrapipe.flows.status import build_status

    src_out, _ = full_build
    out = tmp_path / "out"
    shutil.copytree(src_out, out)
    keys = sorted(_done_keys(out))
    # a new seed is a new config: refit only the first shape under it
    s1 = build_dataset(source=str(procedural_tree), out=str(out), limit=1, workers=1,
                       runner="thread", seed=1, **SMOKE)
    assert s1["fitted"] == 1
    first = _meta(out, keys[0])
    assert first["config"]["seed"] == 1
    # status over all shapes under the new config: one done, the others stale
    info = mf.read_build_info(out)
    info["limit"] = N_SHAPES
    mf.write_build_info(out, info)
    doc = build_status(out)
    assert (doc["done"], doc["stale"], doc["pending"], doc["failed"]) == (1, N_SHAPES - 1, 0, 0)
    assert {s["model_id"] for s in doc["shapes"] if s["status"] == "stale"} == \
        {k.split("/")[1] for k in keys[1:]}
    s2 = build_dataset(source=str(procedural_tree), out=str(out), limit=N_SHAPES, workers=2,
                       runner="process", seed=1, **SMOKE)
    assert s2["fitted"] == N_SHAPES - 1 and s2["skipped"] == 1 and s2["done"] == N_SHAPES
    assert _meta(out, keys[0])["computed_at"] == first["computed_at"]      # untouched
    assert all(_meta(out, k)["config"]["seed"] == 1 for k in keys)


def test_good_and_malformed_meshes(toy_tree_bad, tmp_path, prefect_harness):
    """Each bad mesh fails with its reason, the good one is done: exit status 3 with
    --max-failed 1.0, 4 (Failed) under the default 0.05 (3 of 4 shapes with a mesh failed)."""
    from tetrapipe.flows.build_cli import run_build_cli
    from tetrapipe.toydata.toy import BAD_CASES, BAD_SYNSET

    out = tmp_path / "out"
    lines = []
    code = run_build_cli(source=toy_tree_bad, out=out, synsets=[BAD_SYNSET], workers=2,
                         runner="thread", progress=False, err=lines.append, max_failed=1.0,
                         **SMOKE)
    assert code == 3
    # the same dataset again (nothing refitted) under the default threshold: Failed
    assert run_build_cli(source=toy_tree_bad, out=out, synsets=[BAD_SYNSET], workers=2,
                         runner="thread", progress=False, err=lines.append, **SMOKE) == 4
    from tetrapipe.flows.status import build_status

    doc = build_status(out)
    st = {s["model_id"]: s for s in doc["shapes"]}
    no_mesh = [m for m, reason in BAD_CASES.items() if reason == mf.NO_MESH_REASON]
    assert len(no_mesh) == 1
    assert (doc["done"], doc["failed"], doc["skipped_no_mesh"]) == (1, len(BAD_CASES) - 1, 1)
    assert st["toy_car_0"]["status"] == "done"
    for model_id, reason in BAD_CASES.items():
        want = "skipped" if model_id in no_mesh else "failed"
        assert st[model_id]["status"] == want and st[model_id]["reason"] == reason, model_id
        failure = mf.read_failure(out / BAD_SYNSET / model_id)
        assert failure["reason"] == reason and not failure["transient"]
    assert any("report:" in line for line in lines)
    html = (out / "report.html").read_text()
    assert all(reason in html for reason in BAD_CASES.values())
    # deterministic failures are not retried by the next build (same exit status, no new attempt)
    failed_at = {m: mf.read_failure(out / BAD_SYNSET / m)["failed_at"] for m in BAD_CASES}
    time.sleep(1.1)                      # failed_at has one-second resolution
    again = run_build_cli(source=toy_tree_bad, out=out, synsets=[BAD_SYNSET], workers=1,
                          runner="thread", progress=False, err=lines.append, max_failed=1.0,
                          **SMOKE)
    assert again == 3
    assert {m: mf.read_failure(out / BAD_SYNSET / m)["failed_at"] for m in BAD_CASES} == failed_at
    # --retry-failed attempts them again (and they fail again, with the same reasons)
    assert run_build_cli(source=toy_tree_bad, out=out, synsets=[BAD_SYNSET], workers=1,
                         runner="thread", retry_failed=True, progress=False, err=lines.append,
                         max_failed=1.0, **SMOKE) == 3
    for m, reason in BAD_CASES.items():
        failure = mf.read_failure(out / BAD_SYNSET / m)
        assert failure["failed_at"] != failed_at[m] and failure["reason"] == reason


def test_fail_fast_stops_at_first_failure(toy_tree_bad, tmp_path, prefect_harness):
    from tetrapipe.flows.build import build_dataset
    from tetrapipe.toydata.toy import BAD_CASES, BAD_SYNSET

    src = tmp_path / "bad_only"
    for model_id in BAD_CASES:
        shutil.copytree(toy_tree_bad / BAD_SYNSET / model_id, src / BAD_SYNSET / model_id)
    s = build_dataset(source=str(src), out=str(tmp_path / "out"), workers=1, runner="thread",
                      fail_fast=True, **SMOKE)
    # nothing is done in this tree: the run ends Failed (exit 4); a mesh-less folder is
    # skipped, not failed
    assert s["stopped_early"] and s["exit_code"] == 4
    assert 1 <= s["failed"] < len(BAD_CASES)
    assert s["pending"] == len(BAD_CASES) - s["failed"] - s["skipped_no_mesh"]


def test_bad_arguments_exit_2(procedural_tree, tmp_path):
    from tetrapipe.flows.build_cli import run_build_cli

    msgs = []
    kw = dict(progress=False, err=msgs.append)
    assert run_build_cli(source=tmp_path / "nope", out=tmp_path / "o", **kw) == 2
    assert run_build_cli(source=procedural_tree, out=tmp_path / "o", preset="huge", **kw) == 2
    assert run_build_cli(source=procedural_tree, out=tmp_path / "o", resolution=10, **kw) == 2
    assert run_build_cli(source=procedural_tree, out=tmp_path / "o", workers=0, **kw) == 2
    assert run_build_cli(source=procedural_tree, out=tmp_path / "o", split="train", **kw) == 2
    assert run_build_cli(source=procedural_tree, out=tmp_path / "o", runner="ray", **kw) == 2
    assert run_build_cli(source=procedural_tree, out=tmp_path / "o", quality=["fscore_h=1"], **kw) == 2
    assert all(m.startswith("error: ") for m in msgs) and len(msgs) == 7
    r = subprocess.run(_cli("build", procedural_tree, tmp_path / "o", "--workers", "x"),
                       capture_output=True, text=True, env=_clean_env(tmp_path))
    assert r.returncode == 2


def test_concurrent_build_refused(procedural_tree, tmp_path, prefect_harness):
    """A build holding OUT/.lock in another process refuses a second one (exit 2)."""
    from tetrapipe.flows.build import BuildLocked, build_dataset
    from tetrapipe.flows.build_cli import run_build_cli

    out = tmp_path / "out"
    ready = tmp_path / "ready"
    holder = subprocess.Popen([sys.executable, "-c",
                               "import time, pathlib; from tetrapipe.pipeline.lock import BuildLock\n"
                               f"with BuildLock({str(out)!r}, command='tetrapipe build'):\n"
                               f"    pathlib.Path({str(ready)!r}).write_text('x'); time.sleep(120)"])
    try:
        deadline = time.time() + 30
        while not ready.exists():
            assert time.time() < deadline
            time.sleep(0.05)
        msgs = []
        assert run_build_cli(source=procedural_tree, out=out, progress=False, err=msgs.append,
                             **SMOKE) == 2
        assert "refused" in msgs[0] and f"pid {holder.pid}" in msgs[0]
        with pytest.raises(BuildLocked):
            build_dataset(source=str(procedural_tree), out=str(out), **SMOKE)
    finally:
        holder.kill()
        holder.wait()
    assert not _done_keys(out)



@pytest.mark.slow
def test_kill_9_mid_fit_resumes_from_checkpoint(full_build, procedural_tree, tmp_path,
                                                prefect_harness):
    from tetrapipe.flows.build_cli import run_build_cli

    ref_out, _ = full_build
    keys = sorted(_done_keys(ref_out))[:2]
    out = tmp_path / "out"
    env = _clean_env(tmp_path)
    log = open(tmp_path / "build.log", "w")
    proc = subprocess.Popen(_cli("build", procedural_tree, out, "--limit", 2, "--workers", 1,
                                 "--preset", "smoke", "--resolution", 16, "--no-progress"),
                            env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        first, second = (out / k for k in keys)
        ckpt = out / ".work" / keys[1] / "checkpoint.pt"
        _wait_for(lambda: (first / "meta.json").exists(), 240, "the first record", proc)
        _wait_for(ckpt.exists, 120, "the second shape's checkpoint", proc)
        t0 = ckpt.stat().st_mtime_ns
        # a later checkpoint, so the resume point is past iteration 0 (best effort)
        try:
            _wait_for(lambda: ckpt.stat().st_mtime_ns != t0, 20, "a second checkpoint", proc)
        except AssertionError:
            pass
        # while it runs, a second build on the same OUT is refused
        msgs = []
        assert run_build_cli(source=procedural_tree, out=out, progress=False, err=msgs.append,
                             **SMOKE) == 2
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        log.close()
    assert not (second / "meta.json").exists(), "the second shape finished before the kill"
    first_meta = _meta(out, keys[0])
    first_mtime = (first / "meta.json").stat().st_mtime_ns
    r = subprocess.run(_cli("build", procedural_tree, out, "--limit", 2, "--workers", 1,
                            "--preset", "smoke", "--resolution", 16, "--no-progress", "--json"),
                       env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    summary = json.loads(r.stdout)
    assert summary["fitted"] == 1 and summary["skipped"] == 1      # stale lock taken over
    assert _meta(out, keys[0]) == first_meta and (first / "meta.json").stat().st_mtime_ns == first_mtime
    resumed = _meta(out, keys[1])
    assert resumed["resumed_from"] is not None
    # same dataset as an uninterrupted build: record count and keys
    assert _done_keys(out) == set(keys)
    assert {k: _meta(out, k)["key"] for k in keys} == {k: _meta(ref_out, k)["key"] for k in keys}
    assert not (out / ".work").exists()


@pytest.mark.slow
def test_dead_worker_is_retried_and_resumes(procedural_tree, tmp_path, prefect_harness):
    """kill -9 of a worker process mid-fit: the task is retried (transient) and resumes."""
    import tetrapipe.flows.build as fb

    out = tmp_path / "out"
    src = tmp_path / "one"
    first = sorted(p for p in procedural_tree.iterdir() if p.is_dir())[0]
    model = sorted(first.iterdir())[0]
    shutil.copytree(model, src / first.name / model.name)
    key = f"{first.name}/{model.name}"
    result = {}
    t = threading.Thread(target=lambda: result.update(fb.build_dataset(
        source=str(src), out=str(out), workers=1, runner="process", **SMOKE)))
    t.start()
    ckpt = out / ".work" / key / "checkpoint.pt"
    _wait_for(lambda: ckpt.exists() or not t.is_alive(), 240, "a checkpoint")
    assert t.is_alive()
    pools = list(fb._POOLS.values())
    assert len(pools) == 1 and pools[0].pids()
    os.kill(pools[0].pids()[0], signal.SIGKILL)
    t.join(600)
    assert result["done"] == 1 and result["fitted"] == 1 and result["exit_code"] == 0
    assert pools[0].replaced == 1
    assert _meta(out, key)["resumed_from"] is not None
    assert mf.read_failure(out / key) is None


@pytest.mark.slow
def test_status_consolidate_export_cli(full_build, tmp_path):
    """The CLI verbs on a built folder: status --json (the stable interface), consolidate,
    export --format td; serve only as far as --help (deployments are another issue's)."""
    import numpy as np

    src_out, _ = full_build
    out = tmp_path / "out"
    shutil.copytree(src_out, out)
    env = _clean_env(tmp_path)
    r = subprocess.run(_cli("status", out, "--json"), capture_output=True, text=True, env=env)
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert {"done", "failed", "stale", "pending", "shapes"} <= set(doc)
    assert (doc["done"], doc["failed"], doc["stale"], doc["pending"]) == (N_SHAPES, 0, 0, 0)
    for s in doc["shapes"]:
        assert {"synset", "model_id", "status", "reason", "message", "warnings", "metrics",
                "fit_seconds", "computed_at", "low_quality"} <= set(s)
        assert s["computed_at"] == _meta(out, f"{s['synset']}/{s['model_id']}")["computed_at"]
        assert s["fit_seconds"] > 0 and "fscore_h" in s["metrics"]
    r = subprocess.run(_cli("status", out), capture_output=True, text=True, env=env)
    assert r.returncode == 0 and f"done {N_SHAPES}" in r.stdout
    assert subprocess.run(_cli("status", tmp_path / "empty"), capture_output=True,
                          env=env).returncode == 2

    r = subprocess.run(_cli("consolidate", out, "--include-low-quality"), capture_output=True,
                       text=True, env=env)
    assert r.returncode == 0, r.stderr
    splits = json.loads((out / "consolidated" / "splits.json").read_text())
    keys = [k for ks in splits["splits"].values() for k in ks]
    assert sorted(keys) == sorted(_done_keys(out))
    from tetrapipe.pipeline.dataset import TetDataset

    first = TetDataset(out, next(iter(splits["splits"])), normalize=False, mask_non_surface=False)
    rec = store.read_record(out / first.keys[0])
    np.testing.assert_array_equal(first.raw(0)[:, 0], rec.sdf)

    # the default cube grid is not TetraDiffusion's: refused, nothing written, and told how
    # (tests/test_td.py exports a --grid build and reads it with TD's loading steps)
    dest = tmp_path / "td"
    r = subprocess.run(_cli("export", out, dest, "--format", "td", "--include-low-quality"),
                       capture_output=True, text=True, env=env)
    assert r.returncode == 2 and "rebuild with --grid" in r.stderr, r.stderr
    assert not dest.exists() and "Traceback" not in r.stderr
    assert subprocess.run(_cli("export", out, dest, "--format", "obj"), capture_output=True,
                          env=env).returncode == 2
    r = subprocess.run(_cli("serve", "--help"), capture_output=True, text=True, env=env)
    assert r.returncode == 0 and "--cron" in r.stdout


def test_the_flow_is_the_one_writer_of_failure_and_manifest(tmp_path):
    """A worker's failed shape writes neither failure.json nor a manifest line: it returns
    the Outcome, and the flow's side (_Owner) writes both, once; a later fit clears the
    failure."""
    from tetrapipe.flows.build import _Owner
    from tetrapipe.flows.build_config import BuildConfig, grid_for, make_config
    from tetrapipe.flows.outcomes import Outcome
    from tetrapipe.flows.shape_job import ShapeJob, process_shape
    from tetrapipe.pipeline.shapenet import ShapeRecord

    src, out = tmp_path / "src", tmp_path / "out"
    (src / "s" / "m").mkdir(parents=True)
    fit_cfg = make_config("smoke")
    grid = grid_for(fit_cfg.resolution)
    rec = ShapeRecord("s", "s", "m", src / "s" / "m" / "model.obj", None, src)
    job = ShapeJob(out=str(out), record=rec.to_dict(), preset="smoke", overrides={},
                   config_hash=fit_cfg.hash(), grid_hash=grid.hash,
                   num_vertices=len(grid.vertices))
    o = Outcome.from_dict(process_shape(job))
    assert o.status == "failed" and o.reason == "missing_mesh" and o.log
    assert not (job.folder / mf.FAILURE_NAME).exists() and not (out / mf.MANIFEST_NAME).exists()

    class Counts:
        seen: list = []

        def add(self, outcome):
            self.seen.append(outcome.status)

    owner = _Owner(BuildConfig(str(src), str(out), preset="smoke", fail_fast=True), out,
                   Counts(), 60.0)
    assert owner(job, o) is True                          # fail_fast: stop
    failure = mf.read_failure(job.folder)
    assert failure["reason"] == "missing_mesh" and failure["config_hash"] == fit_cfg.hash()
    assert [e["status"] for e in mf.Manifest(out).entries()] == ["failed"]
    fitted = Outcome("s", "m", "fitted", record_key="k")
    assert owner(job, fitted) is False
    assert mf.read_failure(job.folder) is None
    assert [e["status"] for e in mf.Manifest(out).entries()] == ["failed", "done"]
    assert Counts.seen == ["failed", "fitted"]


def test_nested_progress_listeners_all_hear_the_build():
    """progress_listener adds a callback for the builds started in its block (the CLI's bar
    inside a caller's listener: both get every event); a broken one does not stop the rest."""
    from tetrapipe.flows import build as fb

    seen_a, seen_b = [], []
    assert fb._progress_callback() is None
    with fb.progress_listener(seen_a.append), fb.progress_listener(lambda ev: 1 / 0), \
            fb.progress_listener(seen_b.append):
        fb._progress_callback()({"event": "start"})
    assert seen_a == seen_b == [{"event": "start"}]
    assert fb._progress_callback() is None
