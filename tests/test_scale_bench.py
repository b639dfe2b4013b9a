"""bench/scale.py end to end at a small N (issue 12: tests at a few hundred shapes in CI):
the generated tree with its broken 1%, synthesised records that the build accepts as done,
a no-op rerun that fits nothing and starts no task run, a touched texture that refits
nothing, one changed mesh that refits exactly one shape, status twice, consolidate."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow


def test_scale_bench_runs_and_reruns_do_what_they_say(tmp_path):
    results = tmp_path / "scale.jsonl"
    # a subprocess, as a user runs it (its process pool pickles the script's functions)
    res = subprocess.run([sys.executable, str(ROOT / "bench" / "scale.py"), "200", "--work",
                          str(tmp_path / "w"), "--results", str(results), "--shapes-per-task", "4"],
                         cwd=ROOT, capture_output=True, text=True, timeout=1200)
    assert res.returncode == 0, res.stderr[-3000:]
    row = json.loads(results.read_text())
    steps = row["steps"]
    broken = 200 - row["synthesised"]
    assert broken == 2                                       # 1%: a garbage OBJ and a mesh-less folder
    first = steps["first check (cold cache)"]
    assert (first["done"], first["fitted"], first["skipped"]) == (198, 0, 198)
    assert (first["failed"], first["skipped_no_mesh"]) == (1, 1), row
    noop = steps["no-op rerun"]
    assert (noop["fitted"], noop["skipped"], noop["done"]) == (0, 198, 198)
    assert noop["task_runs"] == 0                            # known failures are not retried
    assert steps["touch 1 texture"]["fitted"] == 0
    assert steps["1 mesh changed"]["fitted"] == 1 and steps["1 mesh changed"]["done"] == 198
    assert steps["status --json"]["rc"] == steps["status --json again"]["rc"] == 0
    assert steps["consolidate"]["rc"] == 0
    assert row["shapes_per_task"] == 4 and row["prefect_db_bytes"] > 0
    assert not (tmp_path / "w").exists()                     # removed without --keep
