"""The fast preset end to end: `tetrapipe fit --preset fast --json`, `build --preset fast`
with workers and the quality gate, and (slow, R=128) kill -9 mid-fit -> resume."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tetrapipe.pipeline import manifest as mf
from tetrapipe.pipeline import store

pytestmark = pytest.mark.slow


def _cli(*args):
    return [sys.executable, "-m", "tetrapipe.flows.cli", *map(str, args)]


def _clean_env(tmp_path):
    env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_")}
    env.update(PREFECT_HOME=str(tmp_path / "prefect_home"), PREFECT_SERVER_ANALYTICS_ENABLED="false")
    return env


def _first_mesh(root: Path) -> Path:
    return sorted(root.glob("*/*/models/model_normalized.obj"))[0]


def test_fit_cli_fast_preset_json(procedural_tree, tmp_path):
    mesh = _first_mesh(procedural_tree)
    r = subprocess.run(_cli("fit", mesh, tmp_path / "rec", "--preset", "fast", "--resolution", 16,
                            "--json"), capture_output=True, text=True, timeout=600,
                       env=_clean_env(tmp_path))
    assert r.returncode == 0, r.stderr[-3000:]
    meta = json.loads(r.stdout)
    assert meta["config"]["presolve"] is True and meta["config"]["resolution"] == 16
    assert meta["metrics_version"] >= 2 and "presolve_s" in meta["timings"]
    m, o = meta["metrics"], meta["metrics"]["oracle"]
    assert m["chamfer_l1"] < o["chamfer_l1"] and m["fscore_h"] >= o["fscore_h"]
    assert not store.validate_record(tmp_path / "rec", key=meta["key"])


def test_build_fast_preset_with_workers_and_gate(procedural_tree, tmp_path, prefect_harness):
    from tetrapipe.flows.build import build_dataset

    out = tmp_path / "out"
    s = build_dataset(source=str(procedural_tree), out=str(out), preset="fast", resolution=16,
                      limit=2, workers=2, runner="process")
    assert (s["done"], s["failed"], s["fitted"], s["low_quality"]) == (2, 0, 2, 0)
    assert (out / "report.html").exists()
    for syn, model in mf.scan_output(out):
        meta = json.loads((out / syn / model / "meta.json").read_text())
        assert meta["config"]["presolve"] and meta["metrics"]["chamfer_l1"] < meta["metrics"]["oracle"]["chamfer_l1"]


def _wait_for(pred, timeout, what, proc):
    deadline = time.time() + timeout
    while not pred():
        if proc.poll() is not None:
            raise AssertionError(f"build exited ({proc.returncode}) before {what}")
        if time.time() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.2)


def test_r128_fast_build_survives_kill_9_mid_fit(procedural_tree, tmp_path):
    """The paper resolution end to end (about 3 minutes on one core): kill -9 during stage 1
    of an R=128 fast fit, rerun the same command, get a resumed, gated, good record."""
    out = tmp_path / "out"
    env = _clean_env(tmp_path)
    cmd = _cli("build", procedural_tree, out, "--preset", "fast", "--limit", 1, "--workers", 1,
               "--no-progress", "--json")
    log = open(tmp_path / "build.log", "w")
    proc = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT,
                            start_new_session=True)
    try:
        ckpts = lambda: list((out / ".work").glob("*/*/checkpoint.pt"))  # noqa: E731
        _wait_for(lambda: ckpts(), 300, "the first checkpoint", proc)
        t0 = ckpts()[0].stat().st_mtime_ns
        _wait_for(lambda: ckpts()[0].stat().st_mtime_ns != t0, 300, "a later checkpoint", proc)
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        log.close()
    assert not list(out.glob("*/*/meta.json")), "the fit finished before the kill"
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, (r.stdout + r.stderr)[-3000:]
    summary = json.loads(r.stdout)
    assert summary["done"] == 1 and summary["fitted"] == 1 and summary["low_quality"] == 0
    assert (out / "report.html").exists()
    (meta_path,) = out.glob("*/*/meta.json")
    meta = json.loads(meta_path.read_text())
    assert meta["grid"]["resolution"] == 128 and meta["resumed_from"] is not None
    m, o = meta["metrics"], meta["metrics"]["oracle"]
    assert m["chamfer_l1"] <= 0.8 * o["chamfer_l1"]
    assert m["fscore_half_h"] >= o["fscore_half_h"] and m["fscore_h"] >= 0.9
    assert not (out / ".work").exists()
