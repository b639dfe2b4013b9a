"""Regression tests for issue 11 ("Hardening"), items 1, 7, 11, 12 and 15.

1: a fit checkpoint is loaded weights-only: a pickled object is refused (no code runs) and the fit
   restarts; every torch.load / np.load refuses pickles.
7: report.html links are quoted relative paths (no `javascript:`), the markdown summary escapes
   names and messages.
11: atomic writes honour the umask.
12: new folders, renamed files and a new manifest are fsynced in their parent folder.
15: a checkpoint (and the cached target views) belong to one source: another shape's, or a changed
    source's, is ignored and replaced, and the fit starts from the ground truth.
"""
from __future__ import annotations

import html.parser
import io
import os
import pickle
import re
from pathlib import Path
from urllib.parse import unquote

import numpy as np
import pytest
import torch
from helpers import interrupt_at as _interrupt_at

from tetrapipe.fitting import fit as fit_mod
from tetrapipe.fitting.config import FitConfig
from tetrapipe.fitting.fit import fit_shape
from tetrapipe.pipeline import atomic
from tetrapipe.pipeline import manifest as mf
from tetrapipe.pipeline.grid import make_grid
from tetrapipe.pipeline.ingest import load_shape
from tetrapipe.toydata.toy import make_toy_tree

ROOT = Path(__file__).resolve().parents[1]


# ---------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def toy_paths(procedural_meshes):
    return list(procedural_meshes.values())


def _path(paths, name):
    return next(p for p in paths if name in str(p))


@pytest.fixture(scope="module")
def chair(toy_paths):
    return load_shape(_path(toy_paths, "chair"))


@pytest.fixture(scope="module")
def car(toy_paths):
    return load_shape(_path(toy_paths, "car"))


@pytest.fixture(scope="module")
def grid():
    return make_grid(16)


def _cfg():
    """A short smoke fit: 10 stage-1 iterations, checkpoints at 5 and 10."""
    return FitConfig.smoke(iters_stage1=10, iters_stage2=0, checkpoint_every=5)



def _same_fit(a, b) -> None:
    np.testing.assert_array_equal(a.sdf, b.sdf)
    np.testing.assert_array_equal(a.deform, b.deform)
    np.testing.assert_array_equal(a.color, b.color)
    assert a.metrics == b.metrics


@pytest.fixture(scope="module")
def fresh_chair(chair, grid):
    return fit_shape(chair, grid, _cfg())          # no workdir: nothing cached, nothing resumed


# ---------------------------------------------------------------------------- item 1
class _Evil:
    """Unpickling this runs a shell command that creates `marker`."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch '{self.marker}'",)


def _payloads(marker: Path) -> dict[str, bytes]:
    zipped = io.BytesIO()
    torch.save({"sdf": _Evil(marker), "meta": {}}, zipped)   # torch's zip format
    return {"zip": zipped.getvalue(), "raw_pickle": pickle.dumps(_Evil(marker))}


def test_payload_would_run_code_if_unpickled(tmp_path):
    # the payloads below are real: a plain unpickle runs the command
    marker = tmp_path / "ran"
    pickle.loads(_payloads(marker)["raw_pickle"])
    assert marker.exists()


def test_checkpoint_loads_weights_only(chair, grid, tmp_path):
    fit_shape(chair, grid, _cfg(), workdir=tmp_path)
    d = torch.load(tmp_path / fit_mod.CKPT_NAME, weights_only=True, map_location="cpu")
    assert isinstance(d["sdf"], torch.Tensor) and isinstance(d["gen"], torch.Tensor)
    assert set(d["meta"]) == {"config_hash", "grid_hash", "source_hash"}


@pytest.mark.parametrize("kind", ["zip", "raw_pickle"])
def test_malicious_checkpoint_runs_no_code_and_the_fit_restarts(kind, chair, grid, fresh_chair,
                                                                 tmp_path):
    marker = tmp_path / "pwned"
    work = tmp_path / "work"
    work.mkdir()
    (work / fit_mod.CKPT_NAME).write_bytes(_payloads(marker)[kind])
    res = fit_shape(chair, grid, _cfg(), workdir=work)
    assert not marker.exists(), "unpickling the checkpoint ran code"
    assert res.resumed_from is None and res.iterations == _cfg().iterations
    assert any("checkpoint refused" in w for w in res.warnings), res.warnings
    _same_fit(res, fresh_chair)                     # a clean restart from the ground truth
    # and the planted file was replaced by a real (weights-only) checkpoint
    torch.load(work / fit_mod.CKPT_NAME, weights_only=True)


def test_checkpoint_of_the_wrong_layout_is_refused(chair, grid, tmp_path):
    buf = io.BytesIO()
    torch.save({"sdf": "not a tensor"}, buf)
    (tmp_path / fit_mod.CKPT_NAME).write_bytes(buf.getvalue())
    res = fit_shape(chair, grid, _cfg(), workdir=tmp_path)
    assert res.resumed_from is None
    assert any("checkpoint refused" in w for w in res.warnings), res.warnings


_LOAD = re.compile(r"\b(torch\.load|np\.load|numpy\.load)\(")


def _calls(text: str):
    """(line number, call text up to its closing parenthesis) of each loader call."""
    for m in _LOAD.finditer(text):
        depth, i = 0, m.end() - 1
        while i < len(text):
            depth += {"(": 1, ")": -1}.get(text[i], 0)
            if depth == 0:
                break
            i += 1
        yield text.count("\n", 0, m.start()) + 1, m.group(1), text[m.start():i + 1]


_PENDING: set[str] = set()      # files exempt from the scan (none)


def test_every_loader_refuses_pickles():
    bad = []
    for sub in ("pipeline", "fitting", "flows", "toydata", "bench"):
        for path in sorted((ROOT / sub).rglob("*.py")):
            rel = path.relative_to(ROOT).as_posix()
            if rel in _PENDING:
                continue
            for line, fn, call in _calls(path.read_text()):
                need = "weights_only=True" if fn == "torch.load" else "allow_pickle=False"
                if need not in call.replace(" ", ""):
                    bad.append(f"{rel}:{line}: {call}")
    assert not bad, "loaders that may unpickle:\n" + "\n".join(bad)


def test_cached_targets_with_an_object_array_are_rendered_again(chair, grid, tmp_path):
    import dataclasses

    from tetrapipe.fitting import targets as tg
    from tetrapipe.fitting.camera import sample_cameras

    cfg = _cfg()
    cams = sample_cameras(cfg.views, dataclasses.replace(cfg.camera, resolution=cfg.render.resolution),
                          seed=cfg.seed)
    key = tg._key(chair, cams, cfg.render, "src")
    marker = tmp_path / "pwned"
    np.savez(tmp_path / f"targets_{key}.npz", color=np.array([_Evil(marker)], dtype=object))
    out = tg.load_or_render_targets(chair, cams, cfg.render, tmp_path, source_hash="src")
    assert not marker.exists()
    assert out.views.color.shape[0] == len(cams)


# ---------------------------------------------------------------------------- item 15
def test_workdir_reused_across_meshes_does_not_resume(chair, car, grid, tmp_path):
    cfg = _cfg()
    fit_shape(chair, grid, cfg, workdir=tmp_path)          # leaves a checkpoint at the end
    assert (tmp_path / fit_mod.CKPT_NAME).exists()
    logs = []
    res = fit_shape(car, grid, cfg, workdir=tmp_path, log=logs.append)
    assert res.resumed_from is None, "resumed from another shape's checkpoint"
    assert not any("resumed" in m for m in logs)
    assert any("another source" in w for w in res.warnings), res.warnings
    assert res.iterations == cfg.iterations
    _same_fit(res, fit_shape(car, grid, cfg))              # exactly a fresh fit of the car
    # the chair's target views were replaced, not kept beside the car's
    assert len(list(tmp_path.glob("targets_*.npz"))) == 1
    d = torch.load(tmp_path / fit_mod.CKPT_NAME, weights_only=True)
    assert d["meta"]["source_hash"] == fit_mod.shape_source_hash(car)


def test_source_changed_between_kill_and_rerun_restarts_from_the_ground_truth(grid, tmp_path):
    cfg = _cfg()
    src, work = tmp_path / "src", tmp_path / "work"
    path = _path(make_toy_tree(src, samples=False), "chair")
    _interrupt_at(load_shape(path), grid, cfg, work, stop_at=7)   # killed past the checkpoint at 5
    assert (work / fit_mod.CKPT_NAME).exists()
    before = path.read_bytes()
    make_toy_tree(src, samples=False, seed=1)                     # the source changes
    assert path.read_bytes() != before
    changed = load_shape(path)
    res = fit_shape(changed, grid, cfg, workdir=work)
    assert res.resumed_from is None
    assert any("another source" in w for w in res.warnings), res.warnings
    _same_fit(res, fit_shape(changed, grid, cfg))


def test_same_source_still_resumes(chair, grid, fresh_chair, tmp_path):
    cfg = _cfg()
    _interrupt_at(chair, grid, cfg, tmp_path, stop_at=7)
    res = fit_shape(chair, grid, cfg, workdir=tmp_path)
    assert res.resumed_from == 5
    np.testing.assert_array_equal(res.sdf, fresh_chair.sdf)
    np.testing.assert_array_equal(res.deform, fresh_chair.deform)
    np.testing.assert_array_equal(res.color, fresh_chair.color)


def test_source_hash_without_file_hashes(chair):
    class Bare:     # a shape built in memory: identified by its arrays
        pass

    a, b = Bare(), Bare()
    for s in (a, b):
        s.vertices, s.faces, s.transform = chair.vertices.copy(), chair.faces.copy(), chair.transform
    assert fit_mod.shape_source_hash(a) == fit_mod.shape_source_hash(b)
    b.vertices = b.vertices + 1e-6
    assert fit_mod.shape_source_hash(a) != fit_mod.shape_source_hash(b)
    assert fit_mod.shape_source_hash(chair) != fit_mod.shape_source_hash(a)


# ---------------------------------------------------------------------------- item 11
@pytest.mark.parametrize("umask,mode", [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_atomic_writes_honour_the_umask(umask, mode, tmp_path):
    old = os.umask(umask)
    try:
        atomic.write_bytes(tmp_path / "a.bin", b"x")
        atomic.write_json(tmp_path / "b.json", {"a": 1})
        atomic.save_npz(tmp_path / "c.npz", x=np.zeros(3))
        atomic.write_text(tmp_path / "new" / "d.txt", "x")
    finally:
        os.umask(old)
    for name in ("a.bin", "b.json", "c.npz", "new/d.txt"):
        assert (tmp_path / name).stat().st_mode & 0o777 == mode, name


def test_current_umask_reads_it_without_changing_it():
    old = os.umask(0o027)
    try:
        assert atomic.current_umask() == 0o027
        assert atomic.current_umask() == 0o027
    finally:
        os.umask(old)


# ---------------------------------------------------------------------------- item 12
@pytest.fixture
def synced(monkeypatch):
    """Paths os.fsync was called on (files and folders), in order."""
    seen: list[str] = []
    real = os.fsync

    def fsync(fd):
        try:
            seen.append(os.readlink(f"/proc/self/fd/{fd if isinstance(fd, int) else fd.fileno()}"))
        except OSError:
            pass
        return real(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    return seen


def test_new_folders_and_renames_are_fsynced_in_their_parent(tmp_path, synced):
    target = tmp_path / "out" / "synset" / "model" / "meta.json"
    atomic.write_json(target, {"a": 1})
    for folder in (tmp_path, tmp_path / "out", tmp_path / "out" / "synset",
                   tmp_path / "out" / "synset" / "model"):
        assert str(folder) in synced, (folder, synced)


def test_a_record_folder_is_fsynced_in_its_parent(chair, grid, tmp_path, synced, monkeypatch):
    from tetrapipe.fitting import record
    from tetrapipe.fitting.fit import FitResult

    n = len(grid.vertices)
    sdf = np.where(np.arange(n) % 2 == 0, -1.0, 1.0).astype(np.float32)
    res = FitResult(sdf=sdf, deform=np.zeros((n, 3), np.float32),
                    color=np.full((n, 3), 0.5, np.float32),
                    mesh_vertices=np.eye(3, dtype=np.float32),
                    mesh_faces=np.array([[0, 1, 2]], np.int64),
                    mesh_colors=np.full((3, 3), 0.5, np.float32),
                    metrics={}, oracle={}, timings={})
    monkeypatch.setattr(record, "preview_png", lambda *a, **k: b"png")
    folder = mf.record_folder(tmp_path / "out", "03001627", "m1")
    folder.mkdir(parents=True)          # made by someone else, without fsync
    synced.clear()
    record.write_fit_record(folder, chair, grid, _cfg(), res, renderer=object())
    assert str(folder.parent) in synced and str(folder) in synced


def test_a_new_manifest_is_fsynced_in_its_folder(tmp_path, synced):
    out = tmp_path / "out"
    mf.Manifest(out).append({"synset": "s", "model_id": "m", "status": "done"})
    assert str(out / mf.MANIFEST_NAME) in synced
    assert str(out) in synced and str(tmp_path) in synced


# ---------------------------------------------------------------------------- item 7
_NAMES = [("javascript:alert(document.domain)", "javascript:alert(document.domain)"),
          ("03001627", "a#b"), ("03001627", "q?x=1&y=2"), ("03001627", "100%25 done"),
          ("03001627", "it's <b>bold</b>"), ("JavaScript:x", "m")]


class _Links(html.parser.HTMLParser):
    def __init__(self):
        super().__init__()
        self.urls: list[str] = []

    def handle_starttag(self, tag, attrs):
        self.urls += [v for k, v in attrs if k in ("href", "src") and v is not None]


def test_report_links_are_quoted_relative_paths(tmp_path):
    from tetrapipe.flows.report import render_report

    out = tmp_path / "out"
    shapes, real = [], set()
    for synset, model in _NAMES:
        p = mf.record_folder(out, synset, model) / "preview.png"
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(b"png")
        real.add(os.path.relpath(p, out))
        shapes.append({"synset": synset, "model_id": model, "status": "done",
                       "metrics": {"fscore_h": 0.5}})
    shapes.append({"synset": "03001627", "model_id": "<img src=x onerror=alert(1)>",
                   "status": "failed", "reason": "unreadable",
                   "message": "<script>alert(1)</script>"})
    text = render_report(out, {"shapes": shapes, "done": len(_NAMES), "failed": 1})
    parser = _Links()
    parser.feed(text)
    assert parser.urls
    for url in parser.urls:
        assert url.startswith("./"), url
        assert "javascript:" not in url.lower(), url
        assert not any(c in url for c in "#?'\" <>"), url
        assert unquote(url[2:]) in real, url
    assert {unquote(u[2:]) for u in parser.urls} == real
    assert "<script>alert(1)" not in text and "<img src=x" not in text and "<b>bold" not in text


def test_markdown_summary_escapes_names_and_messages(tmp_path):
    from tetrapipe.flows.build_summary import summary_markdown as _summary_markdown

    summary = {"out": "out](javascript:alert(1))", "source": "/src`x", "preset": "toy",
               "config_hash": "c" * 16, "resolution": 16, "grid_hash": "g" * 16, "shapes": 1,
               "done": 0, "low_quality": 0, "failed": 1, "stale": 0, "pending": 0, "fitted": 0,
               "skipped": 0, "rescored": 0, "failed_now": 1, "seconds": 1.0, "exit_code": 4,
               "state": "Failed", "state_message": "0 of 1 done"}
    st = mf.ShapeState(synset="s|x", model_id="[click](javascript:alert(1))", status="failed",
                       reason="unreadable", message="<img src=x onerror=alert(1)> | *b*\nsecond")
    md = _summary_markdown(summary, [st], tmp_path / "report.html")
    row = [ln for ln in md.splitlines() if ln.startswith("| ") and "unreadable" in ln]
    assert len(row) == 1
    # exactly three cells: every pipe from a name or message is escaped
    assert len(re.findall(r"(?<!\\)\|", row[0])) == 4, row[0]
    assert "](" not in md.replace("\\]\\(", "")       # no link syntax survives
    assert "<img" not in md and "second" not in md
    assert "``/src`x``" in md                         # the source path as one code span


def test_artifacts_stay_bounded_at_scale():
    # at 50k shapes the table artifact and the markdown summary hold the shapes that need a
    # look first, capped (report.html holds them all)
    from tetrapipe.flows.build_summary import MARKDOWN_FAILED_ROWS, METRICS_TABLE_ROWS
    from tetrapipe.flows.build_summary import metrics_table as _metrics_table
    from tetrapipe.flows.build_summary import summary_markdown as _summary_markdown

    states = [mf.ShapeState(synset="s", model_id=f"m{i:05d}",
                            status="failed" if i % 50 == 0 else "done", reason="unreadable")
              for i in range(3 * METRICS_TABLE_ROWS)]
    rows = _metrics_table(states)
    assert len(rows) == METRICS_TABLE_ROWS
    assert rows[0]["status"] == "failed" and sum(r["status"] == "failed" for r in rows) == 120
    summary = {"out": "o", "source": "s", "preset": "toy", "config_hash": "c", "resolution": 16,
               "grid_hash": "g" * 16, "shapes": len(states), "done": 5880, "low_quality": 0,
               "failed": 120, "stale": 0, "pending": 0, "fitted": 0, "skipped": 0,
               "rescored": 0, "failed_now": 0, "seconds": 1.0, "exit_code": 3}
    md = _summary_markdown(summary, states, Path("report.html"))
    assert md.count("| s/m") == MARKDOWN_FAILED_ROWS and "and 70 more failed shapes" in md
