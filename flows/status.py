"""`tetrapipe status OUT`: what a build of OUT would find done, failed, stale or pending.

Reads OUT/build.json (the last build's source, filters, preset and overrides), discovers the
source again and classifies every shape against the config and grid the current code makes
from those parameters (so a code change that changes the config or the grid shows up as
stale records). Fits nothing, writes nothing.
"""
from __future__ import annotations

import json
from pathlib import Path

import orjson

from tetrapipe.flows.build_config import grid_for, make_config
from tetrapipe.pipeline import manifest as mf
from tetrapipe.pipeline.grid import grid_from_doc
from tetrapipe.pipeline.shapenet import discover

# numpy scalars too, as json.dumps took float64 (orjson refuses them without the option)
_SORTED = orjson.OPT_SORT_KEYS | orjson.OPT_NON_STR_KEYS | orjson.OPT_SERIALIZE_NUMPY


class StatusError(ValueError):
    """OUT holds no build (no build.json) and no source was given."""


def build_status(out: str | Path, source: str | Path | None = None) -> dict:
    """The status document {"done", "failed", "stale", "pending", "low_quality", "shapes": [...]}
    (tetrapipe.pipeline.manifest.summarize) plus "out", "source", "config_hash", "grid_hash".

    Source files and records are checked through OUT's stat cache (tetrapipe.pipeline.statcache): only
    files whose stat changed are read."""
    with mf.stat_cache(out, save_under_lock=True):   # its one write: under OUT's lock
        return _build_status(Path(out), source)


def _build_status(out: Path, source: str | Path | None) -> dict:
    info = mf.read_build_info(out)
    if info is None:
        raise StatusError(f"{out} has no {mf.BUILD_INFO_NAME}: no build ran there")
    if info.get("imported"):
        return _imported_status(out, info)
    src = Path(source) if source is not None else Path(info["source"])
    cfg = make_config(info["preset"], info.get("overrides"))
    grid = grid_from_doc(info["grid"], out) if info.get("grid") else grid_for(cfg.resolution)
    gate = mf.QualityGate.from_dict(info.get("quality"))
    try:
        records = discover(src, synsets=info.get("synsets"), split_csv=info.get("split_csv"),
                           follow_symlinks=bool(info.get("follow_symlinks")),
                           split=info.get("split"), limit=info.get("limit"))
    except (OSError, ValueError) as exc:
        raise StatusError(f"cannot discover shapes in {src}: {exc}") from None
    # once: TetGrid.hash hashes the arrays on every access (0.1 s at R=128)
    config_hash, grid_hash, nv = cfg.hash(), grid.hash, len(grid.vertices)
    # mesh_text: the source path as discovery's str (a Path per shape was 0.2 s at 50,000)
    states = [mf.classify(out, r.synset, r.model_id, r.mesh_text, config_hash=config_hash,
                          grid_hash=grid_hash, num_vertices=nv, gate=gate,
                          split=r.split) for r in records]
    doc = mf.summarize(states)
    doc.update(out=str(out), source=str(src), config_hash=config_hash, grid_hash=grid_hash)
    return doc


def _imported_status(out: Path, info: dict) -> dict:
    """Status of an `import --format td` output: every folder in OUT, classified against
    the sample.pth it was read from (a changed or removed file shows as stale)."""
    grid = grid_from_doc(info["grid"], out)
    grid_hash, nv = grid.hash, grid.num_vertices
    gate = mf.QualityGate.from_dict(info.get("quality"))
    # against this code's import version, not build.json's: records of an older import
    # (import-td-v1 converted TD's colour) show as stale until imported again (deferred:
    # pipeline.td loads torch, which a status of a build does not need)
    from tetrapipe.pipeline.export import td

    config_hash = td.IMPORT_CONFIG_HASH if str(info.get("config_hash", "")).startswith(
        td.IMPORT_CONFIG_PREFIX) else info["config_hash"]
    entries = mf.Manifest(out).read()
    states = []
    for synset, model_id in mf.scan_output(out):
        folder = mf.record_folder(out, synset, model_id)
        meta, failure = mf._meta(folder), mf.read_failure(folder)
        src = (meta or {}).get("source") or (failure or {}).get("source")
        split = (entries.get(mf.shape_key(synset, model_id)) or {}).get("split")
        states.append(mf.classify(out, synset, model_id, src, config_hash=config_hash,
                                  grid_hash=grid_hash, num_vertices=nv,
                                  gate=gate, split=split))
    doc = mf.summarize(states)
    doc.update(out=str(out), source=info["source"], config_hash=config_hash,
               grid_hash=grid_hash)
    return doc


def status_json(doc: dict) -> str:
    """The status document as JSON text: keys sorted, the top level indented and one shape
    per line, each line compact (orjson: 50,000 shapes in 0.07 s where json's C encoder took
    0.62 s, the largest single part of a status at 50,000)."""
    parts = []
    for k in sorted(doc):
        v = doc[k]
        if k == "shapes" and isinstance(v, list) and v:
            text = "[\n" + b",\n".join(b"    " + orjson.dumps(st, option=_SORTED)
                                       for st in v).decode() + "\n  ]"
        else:
            text = orjson.dumps(v, option=_SORTED).decode()
        parts.append(f"  {json.dumps(k)}: {text}")
    return "{\n" + ",\n".join(parts) + "\n}"


def format_status(doc: dict) -> str:
    """Human-readable status: counts, then one line per shape that is not plainly done."""
    lines = [f"{mf.printable(doc['out'])}: done {doc['done']} (low quality {doc['low_quality']}), failed "
             f"{doc['failed']}, stale {doc['stale']}, pending {doc['pending']}"
             + (f", skipped (no mesh) {doc['skipped_no_mesh']}" if doc.get("skipped_no_mesh") else "")]
    for s in doc["shapes"]:
        if s["status"] == "done" and not s["low_quality"]:
            continue
        what = s["status"] + (" (low quality)" if s["low_quality"] else "")
        why = s.get("reason") or "; ".join(s.get("quality_issues") or [])
        msg = (s.get("message") or "").splitlines()[0][:100] if s.get("message") else ""
        lines.append(mf.printable(f"  {s['synset']}/{s['model_id']}: {what}"
                                  + (f": {why}" if why else "")
                                  + (f" ({msg})" if msg and s["status"] != "done" else "")))
    return "\n".join(lines)
