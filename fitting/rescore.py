"""Re-score a record's surface metrics with the current metric code, without a refit.

A record's meta.json carries `metrics_version` (tetrapipe.pipeline.surface_metrics.METRICS_VERSION at
the time it was scored; missing = 1). When the metric definitions change, `rescore_record`
recomputes the surface-metric keys (`SURFACE_METRIC_KEYS`) of the fit (from the record's
mesh.ply) and of the oracle (tetrapipe.fitting.oracle.oracle_mesh on the record's grid) against the GT
(re-ingested from meta["source"] as the build does), with the record's config
(`metric_samples`, `seed`) and grid spacing, exactly as the fit scored them
(tetrapipe.fitting.fit.ShapeFitter.evaluate). Image metrics (silhouette_iou, depth_l1, color_psnr) do
not depend on the surface-metric version and are kept, as is every other field. sample.npz,
mesh.ply and preview.png are not touched, so the record key and `sample_sha256` still hold:
a re-scored record is as done as before (tetrapipe.pipeline.manifest.is_done).

No Prefect here: `tetrapipe rescore` (tetrapipe.flows.cli) and the build (tetrapipe.flows.shape_job.process_shape)
call it.
"""
from __future__ import annotations

import datetime as _dt
import io
from pathlib import Path

import numpy as np
import trimesh

from tetrapipe.fitting.oracle import oracle_mesh
from tetrapipe.pipeline import atomic, store
from tetrapipe.pipeline.grid import grid_from_doc
from tetrapipe.pipeline.ingest import load_shape
from tetrapipe.pipeline.surface_metrics import (  # noqa: F401  (re-exported: rescore's public names)
    METRICS_VERSION,
    SURFACE_METRIC_KEYS,
    metrics_version,
    needs_rescore,
    surface_metrics,
)


class RescoreError(ValueError):
    """A record that cannot be re-scored (unreadable meta.json or mesh.ply, another grid...)."""


def read_meta(folder: str | Path) -> dict:
    try:
        return store.read_meta(folder)
    except store.MetaError as exc:
        raise RescoreError(str(exc)) from None


def read_mesh(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (M,3) float64, faces (F,3) int64) of a record's mesh.ply, as written
    (no merging or cleaning: the values the fit scored, float32 widened exactly)."""
    path = Path(path)
    try:
        data = path.read_bytes()
        m = trimesh.load(io.BytesIO(data), file_type="ply", process=False, force="mesh")
        v = np.asarray(m.vertices, np.float64).reshape(-1, 3)
        f = np.asarray(m.faces, np.int64).reshape(-1, 3)
    except Exception as exc:
        raise RescoreError(f"unreadable {path}: {type(exc).__name__}: {exc}") from None
    if len(f) and (f.min() < 0 or f.max() >= len(v)):
        raise RescoreError(f"unreadable {path}: face index outside [0, {len(v)})")
    return v, f


def _config_value(meta: dict, name: str, folder: Path):
    cfg = meta.get("config")
    if not isinstance(cfg, dict) or not isinstance(cfg.get(name), int):
        raise RescoreError(f"{folder}: meta.json has no config.{name}")
    return cfg[name]


def check_grid(meta: dict, grid, folder: str | Path) -> None:
    """Refuse a grid that is not the one the record was made on."""
    g = meta.get("grid") or {}
    if g.get("hash") != grid.hash:
        raise RescoreError(
            f"{folder}: the record was made on grid {str(g.get('hash'))[:12]} "
            f"(R={g.get('resolution')}, source {g.get('source')!r}); the grid at hand is "
            f"{grid.hash[:12]} (R={grid.resolution}, source {grid.source!r}): cannot re-score "
            "its oracle on another grid")


def check_source(meta: dict, shape, folder: str | Path) -> None:
    """Refuse a GT whose files differ from the ones the record was fitted to (a stale record
    is refitted by the build, not re-scored)."""
    files = meta.get("source_files")
    if not isinstance(files, dict) or not files:
        raise RescoreError(f"{folder}: meta.json has no source_files")
    try:
        now = shape.file_hashes()
    except OSError as exc:
        raise RescoreError(f"{folder}: cannot hash the source files: {exc}") from None
    if sorted(now.values()) != sorted(files.values()):
        raise RescoreError(f"{folder}: the source {shape.path} changed since the fit (the "
                           "record is stale: a build refits it)")


def rescore_metrics(meta: dict, shape, grid, mesh: tuple[np.ndarray, np.ndarray],
                    folder: str | Path = "") -> dict:
    """The record's new "metrics" ({... fit keys, "oracle": {...}}): surface keys
    recomputed for the fit mesh and the oracle, every other key kept."""
    folder = Path(folder)
    check_grid(meta, grid, folder)
    n_samples = _config_value(meta, "metric_samples", folder)
    seed = _config_value(meta, "seed", folder)
    try:
        h = float((meta.get("grid") or {})["spacing"])
    except (KeyError, TypeError, ValueError):
        raise RescoreError(f"{folder}: meta.json has no grid.spacing") from None
    old = meta.get("metrics")
    old = dict(old) if isinstance(old, dict) else {}
    old_oracle = old.pop("oracle", None)
    old_oracle = dict(old_oracle) if isinstance(old_oracle, dict) else {}
    path = getattr(shape, "path", None)

    def score(v, f) -> dict:
        return surface_metrics(v, f, shape.vertices, shape.faces, h, n_samples=n_samples,
                               seed=seed, path=path)

    fit = score(*mesh)
    ov, of, _ = oracle_mesh(shape, grid)
    oracle = score(ov, of)
    return {**old, **fit, "oracle": {**old_oracle, **oracle}}


def rescore_record(folder: str | Path, *, shape=None, grid=None, source: str | Path | None = None,
                   force: bool = False) -> dict:
    """Re-score the record in `folder` and rewrite its meta.json (atomically). Returns the new
    meta.

    shape: the ingested GT (default: tetrapipe.pipeline.ingest.load_shape of `source`, else of
    meta["source"], as the build's loader does); grid: the record's grid (default: the
    cached grid of meta["grid"]["resolution"], tetrapipe.pipeline.grid.make_grid); its hash must equal
    meta["grid"]["hash"]. Records already at METRICS_VERSION are re-scored only with
    `force`, else returned as they are. Adds "rescored": {"from_version", "to_version",
    "at"}. Raises RescoreError (record problems), ShapeError (the GT no longer ingests).
    """
    folder = Path(folder)
    meta = read_meta(folder)
    old_version = metrics_version(meta)
    if old_version > METRICS_VERSION:
        raise RescoreError(f"{folder}: scored with metrics version {old_version}, newer than "
                           f"this code's {METRICS_VERSION}: refusing to downgrade")
    if not force and not needs_rescore(meta):
        return meta
    problems = store.validate_record(folder)
    if problems:
        raise RescoreError(f"{folder}: not a valid record: {'; '.join(problems)}")
    if grid is None:
        gdoc = meta.get("grid") or {}
        if not isinstance(gdoc, dict) or "resolution" not in gdoc:
            raise RescoreError(f"{folder}: meta.json has no grid.resolution")
        try:
            grid = grid_from_doc({k: v for k, v in gdoc.items() if k != "hash"})
        except (ValueError, TypeError) as exc:
            raise RescoreError(f"{folder}: grid R={gdoc.get('resolution')}: {exc}") from None
    check_grid(meta, grid, folder)      # before the (slower) ingest
    mesh = read_mesh(folder / store.MESH_NAME)
    if shape is None:
        src = source if source is not None else meta.get("source")
        if not src:
            raise RescoreError(f"{folder}: meta.json has no source")
        shape = load_shape(src)
    check_source(meta, shape, folder)       # a stale record is refitted, not re-scored
    metrics = rescore_metrics(meta, shape, grid, mesh, folder)
    new = dict(meta)
    new["metrics"] = metrics
    new["metrics_version"] = METRICS_VERSION
    new["rescored"] = {"from_version": old_version, "to_version": METRICS_VERSION,
                       "at": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")}
    atomic.write_json(folder / store.META_NAME, new)
    return new


__all__ = ["RescoreError", "SURFACE_METRIC_KEYS", "METRICS_VERSION", "metrics_version",
           "needs_rescore", "read_mesh", "rescore_metrics", "rescore_record", "check_grid",
           "check_source"]
