"""Re-scoring records with older metrics (tetrapipe.fitting.rescore, `tetrapipe rescore`, and the build's
automatic re-score): new surface metrics from mesh.ply, no refit, the record stays done.

One real smoke build (R=16, two procedural shapes, thread runner) under the Prefect test
harness; every test works on a copy of it."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from tetrapipe.pipeline import manifest as mf
from tetrapipe.pipeline import store
from tetrapipe.pipeline.surface_metrics import METRICS_VERSION, SURFACE_METRIC_KEYS, surface_metrics

SMOKE = dict(preset="smoke", resolution=16)
N_SHAPES = 2
IMAGE_KEYS = ("silhouette_iou", "depth_l1", "color_psnr")


def _meta(folder: Path) -> dict:
    return json.loads((Path(folder) / store.META_NAME).read_text())


def _write_meta(folder: Path, meta: dict) -> None:
    (Path(folder) / store.META_NAME).write_text(json.dumps(meta, indent=2, sort_keys=True))


def _folders(out: Path) -> list[Path]:
    return [mf.record_folder(out, s, m) for s, m in mf.scan_output(out)]


def downgrade(folder: Path) -> dict:
    """Make the record look scored by metrics version 1: no metrics_version, other surface
    values (chamfer x10, F-scores halved, for the fit and the oracle). Returns the original
    meta."""
    meta = _meta(folder)
    old = json.loads(json.dumps(meta))
    del old["metrics_version"]
    for m in (old["metrics"], old["metrics"]["oracle"]):
        m["chamfer_l1"] *= 10
        m["chamfer_l2"] *= 100
        for k in ("fscore_0.01", "fscore_0.02", "fscore_half_h", "fscore_h"):
            m[k] *= 0.5
    _write_meta(folder, old)
    return meta


@pytest.fixture(scope="module")
def built(procedural_tree, tmp_path_factory, prefect_harness):
    from tetrapipe.flows.build import build_dataset

    out = tmp_path_factory.mktemp("rescore") / "out"
    summary = build_dataset(source=str(procedural_tree), out=str(out), limit=N_SHAPES,
                            workers=1, runner="thread", **SMOKE)
    assert summary["fitted"] == N_SHAPES and summary["done"] == N_SHAPES
    return out


@pytest.fixture
def out(built, tmp_path):
    dst = tmp_path / "out"
    shutil.copytree(built, dst)
    return dst


def _is_done(out: Path, folder: Path) -> str | None:
    info = mf.read_build_info(out)
    return mf.is_done(folder, _meta(folder)["source"], info["config_hash"], info["grid_hash"],
                      info["num_vertices"])


# ----------------------------------------------------------------------------- the library
@pytest.mark.slow
def test_new_records_carry_the_metrics_version(built):
    from tetrapipe.fitting.rescore import needs_rescore

    for folder in _folders(built):
        meta = _meta(folder)
        assert meta["metrics_version"] == METRICS_VERSION
        assert not needs_rescore(meta)
    assert needs_rescore({}) and needs_rescore({"metrics_version": METRICS_VERSION - 1})


@pytest.mark.slow
def test_rescore_record_recomputes_surface_metrics_only(out):
    from tetrapipe.fitting.oracle import oracle_mesh
    from tetrapipe.fitting.rescore import needs_rescore, read_mesh, rescore_record
    from tetrapipe.flows.status import build_status
    from tetrapipe.pipeline.grid import make_grid
    from tetrapipe.pipeline.ingest import load_shape

    folder, other = _folders(out)
    fitted = downgrade(folder)
    old = _meta(folder)
    sample = (folder / store.SAMPLE_NAME).read_bytes()
    mesh = (folder / store.MESH_NAME).read_bytes()
    other_meta = (other / store.META_NAME).read_bytes()
    assert needs_rescore(old) and _is_done(out, folder) == old["key"]
    # a gate the fit passes and its downgraded metrics fail
    gate = mf.QualityGate(minimum={"fscore_h": fitted["metrics"]["fscore_h"]})
    info = mf.read_build_info(out)

    def state():
        return mf.classify(out, *folder.relative_to(out).parts, old["source"],
                           config_hash=info["config_hash"], grid_hash=info["grid_hash"],
                           num_vertices=info["num_vertices"], gate=gate)

    assert state().status == "done" and state().low_quality

    new = rescore_record(folder)

    assert new == _meta(folder)
    assert new["metrics_version"] == METRICS_VERSION and not needs_rescore(new)
    assert new["rescored"]["from_version"] == 1 and new["rescored"]["at"]
    # direct calls: the fit's mesh.ply and the oracle on the record's grid, same seed and n
    shape = load_shape(old["source"])
    n, seed, h = old["config"]["metric_samples"], old["config"]["seed"], old["grid"]["spacing"]
    v, f = read_mesh(folder / store.MESH_NAME)
    want_fit = surface_metrics(v, f, shape.vertices, shape.faces, h, n_samples=n, seed=seed)
    grid = make_grid(old["grid"]["resolution"])
    ov, of, _ = oracle_mesh(shape, grid)
    want_oracle = surface_metrics(ov, of, shape.vertices, shape.faces, h, n_samples=n, seed=seed)
    for k in SURFACE_METRIC_KEYS:
        assert new["metrics"][k] == want_fit[k], k
        assert new["metrics"]["oracle"][k] == want_oracle[k], k
        # and exactly what the fit itself scored (ShapeFitter.evaluate, metrics version 2)
        assert new["metrics"][k] == fitted["metrics"][k], k
        assert new["metrics"]["oracle"][k] == fitted["metrics"]["oracle"][k], k
    for k in IMAGE_KEYS:
        assert new["metrics"][k] == old["metrics"][k] == fitted["metrics"][k]
        assert new["metrics"]["oracle"][k] == old["metrics"]["oracle"][k]
    assert new["metrics"]["chamfer_l1"] != old["metrics"]["chamfer_l1"]
    assert set(new["metrics"]) == set(old["metrics"])
    # nothing else changed
    assert {k: v for k, v in new.items() if k not in ("metrics", "metrics_version", "rescored")} \
        == {k: v for k, v in old.items() if k != "metrics"}
    assert (folder / store.SAMPLE_NAME).read_bytes() == sample
    assert (folder / store.MESH_NAME).read_bytes() == mesh
    assert (other / store.META_NAME).read_bytes() == other_meta
    assert not [p for p in folder.iterdir() if p.name.endswith(".tmp")]
    # still done, and the gate sees the new metrics
    assert _is_done(out, folder) == old["key"]
    assert store.validate_record(folder, key=old["key"], num_vertices=info["num_vertices"]) == []
    assert state().status == "done" and not state().low_quality
    doc = build_status(out)
    assert (doc["done"], doc["stale"], doc["pending"], doc["failed"]) == (N_SHAPES, 0, 0, 0)
    # current now: a second call is a no-op, --force rescores to the same values
    mtime = (folder / store.META_NAME).stat().st_mtime_ns
    assert rescore_record(folder) == new
    assert (folder / store.META_NAME).stat().st_mtime_ns == mtime
    forced = rescore_record(folder, force=True)
    assert forced["metrics"] == new["metrics"] and forced["rescored"]["from_version"] == METRICS_VERSION


@pytest.mark.slow
def test_rescore_refuses_another_grid_a_changed_source_and_a_corrupt_record(out,
                                                                            procedural_tree):
    from tetrapipe.fitting.rescore import RescoreError, rescore_record

    folder, other = _folders(out)
    downgrade(folder)
    meta = _meta(folder)
    bad = json.loads(json.dumps(meta))
    bad["grid"]["hash"] = "0123456789abcdef" * 2
    _write_meta(folder, bad)
    before = (folder / store.META_NAME).read_bytes()
    with pytest.raises(RescoreError, match="grid"):
        rescore_record(folder)
    assert (folder / store.META_NAME).read_bytes() == before
    # the GT at another path with other bytes: the record is stale, not re-scorable
    _write_meta(folder, meta)
    with pytest.raises(RescoreError, match="changed since the fit"):
        rescore_record(folder, source=_meta(other)["source"])
    # sample.npz no longer matches its checksum
    (folder / store.SAMPLE_NAME).write_bytes(b"garbage")
    with pytest.raises(RescoreError, match="not a valid record"):
        rescore_record(folder)
    assert "metrics_version" not in _meta(folder)


# ----------------------------------------------------------------------------- the CLI
def _cli(*args):
    from tetrapipe.flows.cli import app

    return CliRunner().invoke(app, [str(a) for a in args])


@pytest.mark.slow
def test_cli_rescore_reports_a_bad_record_and_goes_on(out):
    from tetrapipe.pipeline.lock import BuildLock

    good, bad = _folders(out)
    fitted = downgrade(good)
    downgrade(bad)
    (bad / store.MESH_NAME).write_bytes(b"ply\nnot really\n")
    bad_meta = (bad / store.META_NAME).read_bytes()

    res = _cli("rescore", out, "--json")
    assert res.exit_code == 1, res.output
    assert str(bad) in res.output
    doc = json.loads(res.stdout)
    key = lambda f: str(f.relative_to(out))
    assert doc["rescored"] == [key(good)] and doc["current"] == []
    assert [e["shape"] for e in doc["failed"]] == [key(bad)]
    assert doc["failed"][0]["folder"] == str(bad)
    assert "rescored 1, already current 0, failed 1" in res.output
    meta = _meta(good)
    assert meta["metrics_version"] == METRICS_VERSION
    assert {k: meta["metrics"][k] for k in SURFACE_METRIC_KEYS} == \
        {k: fitted["metrics"][k] for k in SURFACE_METRIC_KEYS}
    assert (bad / store.META_NAME).read_bytes() == bad_meta        # untouched
    assert not (out / ".lock").exists()

    # once current, only the bad one is left to do; --force redoes the good one too
    res = _cli("rescore", out)
    assert res.exit_code == 1 and "rescored 0, already current 1, failed 1" in res.output
    shutil.copy(good / store.MESH_NAME, bad / store.MESH_NAME)     # fixed (scores this mesh)
    res = _cli("rescore", out, "--force")
    assert res.exit_code == 0, res.output
    assert "rescored 2, already current 0, failed 0" in res.output
    assert _meta(bad)["metrics_version"] == METRICS_VERSION

    # bad arguments and a running build: exit 2, nothing done
    assert _cli("rescore", out / "nope").exit_code == 2
    assert _cli("rescore", good / store.META_NAME).exit_code == 2
    downgrade(good)
    with BuildLock(out, command="another build"):
        res = _cli("rescore", out)
        assert res.exit_code == 2 and "being built" in res.output
    assert "metrics_version" not in _meta(good)


# ----------------------------------------------------------------------------- the build
@pytest.mark.slow
def test_build_rescores_older_records_without_refitting(out, procedural_tree):
    from tetrapipe.flows.build import build_dataset

    first, second = _folders(out)
    fitted = downgrade(first)
    untouched = (second / store.META_NAME).read_bytes()
    sample = (first / store.SAMPLE_NAME).read_bytes()

    def build(runner="thread"):
        return build_dataset(source=str(procedural_tree), out=str(out), limit=N_SHAPES,
                             workers=1, runner=runner, **SMOKE)

    s = build()
    assert (s["fitted"], s["skipped"], s["rescored"], s["done"]) == (0, N_SHAPES, 1, N_SHAPES)
    assert s["exit_code"] == 0 and "re-scored (no refit)" in (out / "report.html").read_text()
    meta = _meta(first)
    assert meta["metrics_version"] == METRICS_VERSION and meta["rescored"]["from_version"] == 1
    assert meta["metrics"] == fitted["metrics"]
    for k in ("iterations", "timings", "computed_at", "key", "sample_sha256", "resumed_from"):
        assert meta[k] == fitted[k], k                       # not refitted
    assert (first / store.SAMPLE_NAME).read_bytes() == sample
    assert (second / store.META_NAME).read_bytes() == untouched
    entry = mf.Manifest(out).read()[str(first.relative_to(out))]
    assert entry["status"] == "done" and entry["record_key"] == fitted["key"]

    # a rerun caches the skipped outcomes; a record downgraded after that must not be
    # answered from Prefect's cache (process runner: the re-score runs in a worker)
    s = build()
    assert (s["fitted"], s["skipped"], s["rescored"]) == (0, N_SHAPES, 0)
    downgrade(first)
    s = build(runner="process")
    assert (s["fitted"], s["skipped"], s["rescored"]) == (0, N_SHAPES, 1)
    assert _meta(first)["metrics"] == fitted["metrics"]
