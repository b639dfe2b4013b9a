"""`--runner dask`: the per-shape tasks on a Dask cluster (prefect-dask) give the records the
process runner gives.

One build per runner of the same 3 toy shapes (smoke preset, R=16): the process runner with
2 worker processes, and the dask runner on a local cluster of 2 worker processes of one
thread each (no address: tetrapipe.flows.build starts it). The fit is deterministic for a seed on one
thread, so the arrays must agree bit for bit.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tetrapipe.pipeline import manifest as mf
from tetrapipe.pipeline import store

SMOKE = dict(preset="smoke", resolution=16)
N = 3


def _records(out: Path) -> dict[str, store.Record]:
    return {f"{s}/{m}": store.read_record(out / s / m) for s, m in mf.scan_output(out)
            if (out / s / m / "meta.json").exists()}


@pytest.mark.slow
def test_dask_local_cluster_gives_the_process_runners_records(procedural_tree, tmp_path, prefect_harness):
    from tetrapipe.flows.build import build_dataset, progress_listener

    outs, pids = {}, {}
    for runner in ("process", "dask"):
        out = tmp_path / runner
        seen = []
        with progress_listener(lambda ev: ev["event"] == "shape" and seen.append(ev["outcome"])):
            s = build_dataset(source=str(procedural_tree), out=str(out), limit=N, workers=2, runner=runner,
                              **SMOKE)
        assert (s["exit_code"], s["done"], s["fitted"]) == (0, N, N), s
        assert mf.read_build_info(out)["runner"] == runner
        outs[runner], pids[runner] = out, {o["worker"]["pid"] for o in seen}
    # the dask fits ran in the cluster's worker processes, not in this one
    import os

    assert os.getpid() not in pids["dask"] and 1 <= len(pids["dask"]) <= 2
    a, b = _records(outs["process"]), _records(outs["dask"])
    assert set(a) == set(b) and len(a) == N
    for key in a:
        ra, rb = a[key], b[key]
        assert store.validate_record(rb.folder, key=ra.meta["key"]) == []
        for name in ("sdf", "deform", "color"):
            x, y = getattr(ra, name), getattr(rb, name)
            assert x.dtype == y.dtype and x.shape == y.shape
            assert np.array_equal(x, y), f"{key} {name}: max |diff| {np.abs(x - y).max()}"
        assert ra.meta["sample_sha256"] == rb.meta["sample_sha256"]
    # manifest of the dask build consistent with its records
    entries = mf.Manifest(outs["dask"]).read()
    assert {k: e["sample_sha256"] for k, e in entries.items()} == \
        {k: r.meta["sample_sha256"] for k, r in b.items()}
    assert not list(outs["dask"].rglob("*.tmp"))
