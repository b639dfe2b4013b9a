"""Prefect's own cost at N task runs: the build flow over N shapes whose jobs end in milliseconds.

    .venv/bin/python bench/prefect_scale.py N [--shapes-per-task K] [--workers 2] [--work DIR]
        [--note TEXT]

Writes a ShapeNet-v2 tree of N model folders (five synsets) whose model_normalized.obj is
garbage, then runs `tetrapipe build SRC OUT --preset oracle --resolution 16 --workers W
--shapes-per-task K` once, as a subprocess with its own PREFECT_HOME (the temporary server and
its SQLite database). Every shape is a real fit-shape task run (or one of N/K fit-shapes runs)
dispatched to the worker pool, whose job fails in milliseconds with reason `parse` (recorded
in failure.json, like any failed shape): what the run costs is the flow's and Prefect's
bookkeeping per task run, not fitting. Measured: wall time, task runs per second, the CPU
seconds of the flow process and of the server (per task run: what the bookkeeping takes from
fits that fill the cores), and,
sampled every 0.5 s, the RSS of the flow process (the CLI), of the temporary server (its
uvicorn process) and of the workers, with the flow's RSS at each quarter of the run (flat in
N means the flow holds no per-shape state); the database's size at the end. One JSON line per
run goes to bench/results/prefect_scale.jsonl.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import psutil
from machine import cpu_name  # bench/machine.py

ROOT = Path(__file__).resolve().parents[1]
SYNSETS = ("02691156", "02958343", "03001627", "03790512", "04379243")


def make_tree(root: Path, n: int) -> None:
    for i in range(n):
        folder = root / SYNSETS[i % len(SYNSETS)] / f"g{i:06d}" / "models"
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "model_normalized.obj").write_bytes(b"\x00garbage " * 8)


def _cpu(p: psutil.Process) -> float:
    t = p.cpu_times()
    return t.user + t.system


def _roles(pid: int) -> dict[str, float]:
    """RSS in bytes of the flow process, the temporary server and the rest (workers), and
    the CPU seconds so far of the flow and the server ("flow_cpu", "server_cpu")."""
    out = {"flow": 0, "server": 0, "workers": 0, "flow_cpu": 0.0, "server_cpu": 0.0}
    try:
        p = psutil.Process(pid)
        out["flow"], out["flow_cpu"] = p.memory_info().rss, _cpu(p)
        for c in p.children(recursive=True):
            try:
                cmd = " ".join(c.cmdline())
                role = "server" if ("uvicorn" in cmd or "server start" in cmd) else "workers"
                out[role] += c.memory_info().rss
                if role == "server":
                    out["server_cpu"] += _cpu(c)
            except psutil.Error:
                pass
    except psutil.Error:
        pass
    return out


def run_build(cmd: list[str], env: dict) -> dict:
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env=env, cwd=ROOT)
    samples: list[tuple[float, dict]] = []

    def watch():
        while p.poll() is None:
            samples.append((time.perf_counter() - t0, _roles(p.pid)))
            time.sleep(0.5)

    th = threading.Thread(target=watch, daemon=True)
    th.start()
    out, err = p.communicate()
    th.join()
    wall = time.perf_counter() - t0
    mb = 2 ** 20
    peak = {r: round(max((s[r] for _, s in samples), default=0) / mb) for r in
            ("flow", "server", "workers")}
    # the flow's RSS at each quarter of the run: flat means no per-shape state in the flow
    quarters = []
    for q in (0.25, 0.5, 0.75, 1.0):
        before = [s["flow"] for t, s in samples if t <= q * wall and s["flow"]]
        quarters.append(round(before[-1] / mb) if before else None)
    # CPU seconds of the flow and the server: what the bookkeeping takes from the fits
    # when the fits fill the cores (the last sample, up to 0.5 s before the end)
    cpu = {r: round(max((s[r + "_cpu"] for _, s in samples), default=0.0), 1)
           for r in ("flow", "server")}
    return {"seconds": round(wall, 2), "rc": p.returncode, "stdout": out, "stderr": err[-3000:],
            "peak_rss_mb": peak, "flow_rss_quarters_mb": quarters, "cpu_s": cpu}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("n", type=int)
    ap.add_argument("--shapes-per-task", type=int, default=1)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--work", type=Path, default=None)
    ap.add_argument("--note", default=None)
    ap.add_argument("--results", type=Path,
                    default=ROOT / "bench" / "results" / "prefect_scale.jsonl")
    a = ap.parse_args(argv)
    work = a.work or Path(tempfile.mkdtemp(prefix=f"prefect{a.n}_"))
    src, out = work / "src", work / "out"
    shutil.rmtree(work / "prefect", ignore_errors=True)
    shutil.rmtree(out, ignore_errors=True)
    if not src.is_dir() or sum(1 for _ in src.glob("*/*")) != a.n:
        shutil.rmtree(src, ignore_errors=True)
        make_tree(src, a.n)
    env = {**os.environ, "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
           "PREFECT_HOME": str(work / "prefect")}
    cmd = [sys.executable, "-m", "tetrapipe.flows.cli", "build", str(src), str(out), "--preset", "oracle",
           "--resolution", "16", "--workers", str(a.workers), "--no-progress", "--json",
           "--shapes-per-task", str(a.shapes_per_task)]
    res = run_build(cmd, env)
    try:
        s = json.loads(res["stdout"])
    except ValueError:
        print(res["stderr"], file=sys.stderr)
        return 1
    db = work / "prefect" / "prefect.db"
    row = {"n": a.n, "shapes_per_task": a.shapes_per_task, "workers": a.workers,
           "seconds": res["seconds"], "rc": res["rc"], "task_runs": s.get("task_runs"),
           "failed": s.get("failed"), "state": s.get("state"),
           "task_runs_per_s": round((s.get("task_runs") or 0) / res["seconds"], 2),
           "shapes_per_s": round(a.n / res["seconds"], 2),
           "ms_per_shape": round(1000 * res["seconds"] / a.n, 1),
           "peak_rss_mb": res["peak_rss_mb"], "flow_rss_quarters_mb": res["flow_rss_quarters_mb"],
           "cpu_s": res["cpu_s"],
           "cpu_ms_per_task_run": round(1000 * sum(res["cpu_s"].values())
                                        / max(s.get("task_runs") or 1, 1), 1),
           "prefect_db_mb": round(db.stat().st_size / 2**20, 1) if db.is_file() else None,
           "machine": cpu_name(), "date": time.strftime("%Y-%m-%d %H:%M")}
    if a.note:
        row["note"] = a.note
    a.results.parent.mkdir(parents=True, exist_ok=True)
    with open(a.results, "a") as f:
        f.write(json.dumps(row) + "\n")
    print(json.dumps(row))
    if a.work is None:
        shutil.rmtree(work)
    return 0


if __name__ == "__main__":
    sys.exit(main())
