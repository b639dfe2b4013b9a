"""The TetraDiffusion exporter: a build output's done records -> TD's data layout.

`export_td(out, dest)` is the driver (which records, which grid order, what is written and
left out); the format itself (units, colour space, sample files, all.csv, grid mapping) is
`tetrapipe.pipeline.export.td`. Registered as "td" in `tetrapipe.pipeline.export.EXPORTERS`.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from tetrapipe.pipeline import atomic, store
from tetrapipe.pipeline import manifest as mf
from tetrapipe.pipeline.dataset import (
    NO_SPLIT,
    Selected,
    entry_counts,
    missing_split_message,
    select_records,
    write_dataset_card,
)
from tetrapipe.pipeline.export import td
from tetrapipe.pipeline.grid import make_grid
from tetrapipe.pipeline.quartet import quartet_cube


class ExportResult(list):
    """What `export_td` returns: the sample paths written (a list, as before) and `summary`,
    a JSON-able dict of what it did (counts written / left out and why, splits, warnings,
    the all.csv merge, the hierarchy)."""

    def __init__(self, paths: list[Path], summary: dict):
        super().__init__(paths)
        self.summary = summary


#: Top-level files an export writes into DEST (besides the synset and tetrahedra folders).
EXPORT_FILES = (td.SPLITS_NAME, "README.md", td.PATH_YAML)


def _split_counts(out: Path) -> dict[str, int]:
    counts: dict[str, int] = {}
    for e in mf.Manifest(out).read().values():
        if e.get("status") == "done":
            sp = e.get("split") or NO_SPLIT
            counts[sp] = counts.get(sp, 0) + 1
    return counts


def export_td(out: str | Path, dest: str | Path, include_low_quality: bool = False,
              gate: mf.QualityGate | None = None, td_grid: str | Path | None = None, *,
              split: str | None = None, merge_all_csv: str | Path | None = None,
              hierarchy=None, progress=None, command: str | None = None) -> ExportResult:
    """Write the dataset OUT in TetraDiffusion's layout, readable by its loader unchanged.

    DEST/<synset>/<model_id>/mesh_data/sample.pth per done record: ``[sdf, deform, color]``
    float32 tensors in the grid file's vertex order, deform in TD's units (ours / 2), colour
    the record's sRGB numbers unconverted (TD's space: `tetrapipe.pipeline.export.td`);
    DEST/all.csv (split from the build's split CSV; a record without one, split 'all', is
    written as 'train', TD's word for data it trains on); DEST/tetrahedra/<R>/<R>_tets.npz,
    the grid in TD's convention (see `tetrapipe.pipeline.export.td`);
    DEST/README.md, the dataset card (`tetrapipe.pipeline.card`).

    split: export only that split (TD computes its normalisation from every sample under its
    data folder; exporting `train` alone makes it the training data's); TDError listing the
    splits present when it has no done record. merge_all_csv: also append the rows to that
    all.csv (TD's lib/all.csv; `td.plan_all_csv_merge`: no duplicates, conflicts reported).
    Model ids TD's pandas lookup would not find are refused (TDError) before anything is
    written, for DEST/all.csv and the merged file alike. hierarchy: a callable
    ``(dest, R, (vertices, indices)) -> (paths, stats)`` writing TD's coarser grids and tables
    (`tetrapipe.diffusion.td_hierarchy.write_td_hierarchy`; this library cannot import it);
    with it DEST/td_path.yaml gets the config snippet for TD's config/path.yaml. progress: a
    callable ``(done, total)`` per sample written. command: the command line for the card.

    The dataset's grid must be a grid file (``build --grid FILE``) or the generated
    ``make_grid(R, "quartet")``, which is mapped by exact coordinate match onto Quartet's own
    order (`tetrapipe.pipeline.quartet.quartet_cube`, equal to TD's grid files), or with
    `td_grid` onto that file's order. Anything else (the default cube grid) raises td.TDError
    before a file is written. Every file is written atomically; a rerun rewrites the same
    bytes (the card's date aside). Returns the sample paths (an `ExportResult`).
    """
    out, dest = Path(out), Path(dest)
    _check_manifest_names(out)
    _check_dest(out, dest)
    chosen, low = _choose(out, include_low_quality, gate, split)
    metas = {s.key: store.read_meta(s.folder) for s in chosen}
    ghash, gdoc = _one_grid(out, chosen, metas)
    r = int(gdoc.get("resolution") or 0)
    perm, tv, tt = _grid_order(out, ghash, gdoc, r, td_grid)
    rows = [(s.synset or td.NO_SYNSET, s.model_id, s.split if s.split in td.SPLITS else "train")
            for s in chosen]
    merge, warnings = _plan_csv(dest, rows, merge_all_csv)
    for s in chosen:          # no symlinked folder on the way: nothing written outside DEST
        _no_dir_links(dest, td.sample_path(dest, s.synset, s.model_id).parent)
    _no_dir_links(dest, td.grid_path(dest, r).parent)
    paths = _write_samples(dest, chosen, perm, len(tv), progress)
    written, hstats = _write_tables(dest, r, (tv, tt), rows, hierarchy, merge)
    written |= set(paths)
    summary = _summary(dest, split, chosen, low, rows, r, warnings, merge, hstats,
                       entry_counts(out, split))
    _write_card(out, dest, command, summary, [metas[s.key].get("metrics") or {} for s in chosen],
                {"resolution": r, "num_vertices": len(tv), "hash": ghash,
                 "source": gdoc.get("source")})
    written.add(dest / "README.md")
    _remove_orphans(dest, written)
    return ExportResult(paths, summary)


def _check_manifest_names(out: Path) -> None:
    """TDError for a done entry whose synset or model id is no safe file name (names come
    from a file: refused, not skipped)."""
    for e in mf.Manifest(out).read().values():
        if e.get("status") == "done":
            if e.get("synset"):
                td.check_name(e["synset"], "synset")
            td.check_name(e.get("model_id"), "model id")


def _choose(out: Path, include_low_quality: bool, gate, split: str | None
            ) -> tuple[list[Selected], list[str]]:
    """The records to export (of `split` when given) and the low-quality keys left out;
    TDError when none is left."""
    chosen, low = select_records(out, include_low_quality, gate)
    entries = mf.Manifest(out).read()
    if split is not None:
        present = _split_counts(out)
        chosen = [s for s in chosen if s.split == split]
        low = [k for k in low if (entries.get(k, {}).get("split") or NO_SPLIT) == split]
        if not chosen:
            raise td.TDError(missing_split_message(split, present, out)
                             + (f" ({len(low)} low quality left out)" if low else ""))
    if not chosen:
        raise td.TDError(f"{out}: no done records to export"
                         + (f" ({len(low)} low quality left out: --include-low-quality)"
                            if low else ""))
    for s in chosen:                      # names come from a file: never a path outside DEST
        if s.synset:
            td.check_name(s.synset, "synset")
        td.check_name(s.model_id, "model id")
    return chosen, low


def _one_grid(out: Path, chosen: list[Selected], metas: dict) -> tuple[str, dict]:
    """(hash, meta.json grid doc) of the one grid every chosen record was fitted on."""
    grids = {}
    for s in chosen:
        g = metas[s.key].get("grid") or {}
        grids.setdefault(g.get("hash"), g)
    if len(grids) != 1:
        raise td.TDError(f"{out}: records on {len(grids)} different grids; rebuild")
    (ghash, gdoc), = grids.items()
    return ghash, gdoc


def _grid_order(out: Path, ghash: str, gdoc: dict, r: int, td_grid
                ) -> tuple[np.ndarray | None, np.ndarray, np.ndarray]:
    """(perm or None, TD vertices (N, 3), TD tets (T, 4)): the records' vertex i is written
    at TD's perm[i] (None: the grid file's own order already). TDError for a grid that is
    not TD's and cannot be mapped onto it exactly."""
    info = (mf.read_build_info(out) or {}).get("grid") or {}
    if td_grid is not None or gdoc.get("source") == "a15-quartet":
        if gdoc.get("source") != "a15-quartet":
            raise td.TDError(f"{out}: --td-grid maps a dataset fitted on make_grid(R, "
                             f"'quartet') onto a TD grid file; this one was fitted on "
                             f"{gdoc.get('source')!r}")
        ours = make_grid(r, boundary="quartet")
        if ours.hash != ghash:
            raise td.TDError(f"{out}: the records' quartet grid differs from this code's")
        # without --td-grid: Quartet's own order, re-enacted (equals TD's files; quartet.py)
        tv, tt = td.grid_arrays(td_grid) if td_grid is not None else quartet_cube(r)
        perm = td.lattice_permutation(ours.vertices, r, tv)
        inv = np.empty_like(perm)
        inv[perm] = np.arange(len(perm))
        if not _same_tets(inv[ours.tets], tt):
            raise td.TDError(f"{td_grid or 'quartet_cube'}: same vertices as the dataset grid "
                             f"but other tets")
        return perm, tv, tt
    if info.get("hash") == ghash and info.get("file") and (out / info["file"]).is_file():
        tv, tt = td.grid_arrays(out / info["file"])   # built with --grid FILE: its own order
        return None, tv, tt
    raise td.TDError(
        f"{out}: fitted on tetrapipe's generated {gdoc.get('source', 'a15')!r} grid (R={r}), "
        f"which is not TetraDiffusion's grid file and cannot be mapped onto it exactly; "
        f"rebuild with --grid tetrahedra/{r}/{r}_tets.npz (TD's own file) to export for "
        f"TetraDiffusion")


def _plan_csv(dest: Path, rows: list[tuple[str, str, str]], merge_all_csv
              ) -> tuple[td.CsvMerge | None, list[str]]:
    """Check the all.csv rows before anything is written: (the --merge-all-csv plan or None,
    warnings)."""
    model_ids = [m for _, m, _ in rows]
    td.check_all_csv_ids(dest / td.SPLITS_NAME, model_ids, model_ids)
    merge = td.plan_all_csv_merge(merge_all_csv, rows) if merge_all_csv is not None else None
    if merge is not None and os.path.realpath(merge.path).startswith(os.path.realpath(dest) + os.sep):
        raise td.TDError(f"{merge.path}: --merge-all-csv names a file inside the export folder")
    warnings = []
    odd = td.non_shapenet_synsets({sy for sy, _, _ in rows})
    if odd:
        warnings.append(f"synset ids that are not ShapeNet synsets: {', '.join(map(mf.printable, odd))} "
                        f"(TD's config lists shapenet_ids; these folders are its ids here)")
    return merge, warnings


def _write_samples(dest: Path, chosen: list[Selected], perm, n_grid: int, progress
                   ) -> list[Path]:
    """One sample.pth per chosen record, in TD's units and vertex order; their paths."""
    paths: list[Path] = []
    for i, s in enumerate(chosen):
        rec = store.read_record(s.folder)
        arrays = td.to_td(rec.sdf, rec.deform, rec.color, store.read_extra(s.folder, "color_linear"))
        if perm is not None:
            arrays = tuple(a[perm] for a in arrays)
        if len(arrays[0]) != n_grid:
            raise td.TDError(f"{s.folder}: {len(arrays[0])} vertices, the grid file {n_grid}")
        p = td.sample_path(dest, s.synset, s.model_id)
        td.write_sample(p, *arrays)
        paths.append(p)
        if progress is not None:
            progress(i + 1, len(chosen))
    return paths


def _write_tables(dest: Path, r: int, grid: tuple[np.ndarray, np.ndarray], rows, hierarchy,
                  merge) -> tuple[set[Path], dict | None]:
    """The grid file, all.csv, the hierarchy (and td_path.yaml) when asked for, the merged
    all.csv: (the files written under DEST, the hierarchy's stats or None)."""
    tv, tt = grid
    atomic.save_npz(td.grid_path(dest, r), compressed=True, vertices=tv, indices=tt)
    td.write_splits_csv(dest / td.SPLITS_NAME, rows)
    written = {td.grid_path(dest, r), dest / td.SPLITS_NAME}
    hstats = None
    train_split = len({sp for _, _, sp in rows}) > 1
    if hierarchy is not None:
        hpaths, hstats = hierarchy(dest, r, (tv, tt))
        written |= set(hpaths)
        atomic.write_text(dest / td.PATH_YAML, td.path_yaml(
            r, hstats["levels"], dest, {sy for sy, _, _ in rows}, train_split))
        written.add(dest / td.PATH_YAML)
    if merge is not None:
        atomic.write_bytes(merge.path, merge.text.encode("utf-8"))
    return written, hstats


def _summary(dest: Path, split, chosen: list[Selected], low: list[str], rows, r: int,
             warnings: list[str], merge, hstats, status: dict[str, int]) -> dict:
    """ExportResult.summary (JSON keys of `export --json`)."""
    by_split: dict[str, dict[str, int]] = {}
    for (sy, _, sp) in rows:
        by_split.setdefault(sp, {}).setdefault(sy, 0)
        by_split[sp][sy] += 1
    return {
        "dest": str(dest), "written": len(chosen), "split": split,
        "low_quality_included": sum(s.low_quality for s in chosen),
        "skipped_low_quality": len(low), "skipped_failed": status.get("failed", 0),
        "not_done": {k: v for k, v in status.items() if k not in ("done", "failed")},
        "splits": by_split, "warnings": warnings, "resolution": r,
        "all_csv_merge": merge.to_dict() if merge is not None else None,
        "hierarchy": hstats, "renamed_splits": sorted({s.split for s in chosen}
                                                      - set(td.SPLITS))}


def _write_card(out: Path, dest: Path, command: str | None, summary: dict,
                metrics: list[dict], grid: dict) -> None:
    """DEST/README.md, the dataset card of the export."""
    r, hstats = summary["resolution"], summary["hierarchy"]
    notes = []
    if summary["renamed_splits"]:
        notes.append(f"split(s) {', '.join(summary['renamed_splits'])} written as 'train' in "
                     f"all.csv (TD knows train / val / test only)")
    layout = ["`<synset>/<model_id>/mesh_data/sample.pth`: torch.save([sdf (N,), deform (N, 3), "
              "color (N, 3)]) float32, TD's units (deform in grid steps / 2, colour linear RGB)",
              "`all.csv`: id, synsetId, subSynsetId, modelId, split (TD's lib/all.csv)",
              f"`tetrahedra/{r}/{r}_tets.npz`: the grid, vertices in [0, 1]^3, Quartet's order"]
    if hstats is not None:
        layout.append(f"`tetrahedra/{r}/`: TD's hierarchy for cube_range {hstats['levels']} "
                      f"(coarser grids, neighbors / upsample / downsample tables); "
                      f"`{td.PATH_YAML}`: the snippet for TD's config/path.yaml")
    write_dataset_card(out, dest / "README.md", "export", command, summary["splits"], metrics,
                       {"low quality": summary["skipped_low_quality"],
                        "failed": summary["skipped_failed"],
                        "low quality (included)": summary["low_quality_included"]},
                       grid, layout, notes + summary["warnings"])


def _check_dest(out: Path, dest: Path) -> None:
    """DEST must not lie inside OUT (or hold it: export would write into a build output
    without its lock) and must be new, empty or an earlier export (it has all.csv and
    nothing but TD's layout), else TDError (issue 27, items 5 and 11)."""
    o, d = os.path.realpath(out), os.path.realpath(dest)
    if os.path.commonpath([o, d]) in (o, d):
        raise td.TDError(f"{dest}: the export folder must not lie inside {out} or contain it")
    if os.path.islink(dest):
        raise td.TDError(f"{dest}: is a symlink; export into a real folder")
    if not dest.is_dir() or not any(dest.iterdir()):
        return
    if not (dest / td.SPLITS_NAME).is_file():
        raise td.TDError(f"{dest} is not empty and holds no {td.SPLITS_NAME}: not an earlier "
                         f"export; choose a new or empty folder")
    for entry in os.scandir(dest):
        if entry.is_file(follow_symlinks=False) and entry.name in EXPORT_FILES or \
                atomic.is_temp_name(entry.name):
            continue
        if not entry.is_dir(follow_symlinks=False):
            raise td.TDError(f"{dest}: {mf.printable(entry.name)} is not part of an export "
                             f"(a {'symlink' if entry.is_symlink() else 'file'}); choose a new "
                             f"or empty folder")


def _no_dir_links(dest: Path, folder: Path) -> None:
    """TDError when a folder between DEST and `folder` exists as a symlink."""
    p = dest
    for part in folder.relative_to(dest).parts:
        p = p / part
        if p.is_symlink():
            raise td.TDError(f"{p}: a symlink inside the export folder; refused (it could "
                             f"lead outside {dest})")


def _remove_orphans(dest: Path, written: set[Path]) -> None:
    """Remove from an earlier export the sample.pth and grid files this export did not write
    (a record removed since: all.csv no longer lists it, TD's loader would trip on it), the
    hierarchy tables and td_path.yaml of an earlier --with-hierarchy export that this one did
    not write, and the folders left empty; nothing else is touched."""
    keep = {os.path.abspath(p) for p in written}
    for pattern in (f"*/*/{td.MESH_DATA}/{td.SAMPLE_NAME}", "tetrahedra/*/*_tets.npz",
                    "tetrahedra/*/*_sorted.pth", td.PATH_YAML):
        for p in dest.glob(pattern):
            if os.path.abspath(p) not in keep and p.is_file() and not p.is_symlink():
                p.unlink()
                for d in (p.parent, p.parent.parent, p.parent.parent.parent):
                    if d != dest and d.is_dir() and not any(d.iterdir()):
                        d.rmdir()


def _same_tets(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether two (T, 4) tet arrays hold the same tets (corner order and row order free)."""
    if a.shape != b.shape:
        return False
    ka, kb = np.sort(a, axis=1), np.sort(b, axis=1)
    return np.array_equal(ka[np.lexsort(ka.T[::-1])], kb[np.lexsort(kb.T[::-1])])
