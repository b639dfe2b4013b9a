"""From per-shape records to training data: consolidated arrays, a torch Dataset, TD export.

`consolidate(out)` streams the manifest's done records (re-validated against their
checksums; low-quality ones left out unless asked for; shapes without a split, i.e. no split
CSV in the build, go to split "all") into sharded, memory-mappable .npy files:

    OUT/consolidated/splits.json
    OUT/consolidated/<split>/<synset>/shard_<j:05d>_<content key[:16]>.npy   (n_j, N, 7)

one shard per `shard_size` records of one synset of one split (synset "" is the folder
"_"), channels `CHANNELS` = sdf, deform x/y/z (units of the grid spacing h, as in the
records), r, g, b (in [0, 1]), dtype float32 (default) or float16. Record order inside a
split is sorted by (synset, model_id); shard j of a synset holds that synset's records
j*shard_size .. (j+1)*shard_size - 1 in that order. A shard's content key is the sha256 of
(shard format, dtype, vertex count, channels, its records' keys and their meta.json
`sample_sha256` in order); it is part of the file name, so a rerun keeps every shard whose
key is unchanged (the file is not touched: same inode and mtime) and writes only the
others, and the previous splits.json stays valid until the new one replaces it. Adding a
shape to a synset rewrites that synset's shards from the one the new record sorts into to
its last one (only the last when its model_id sorts last); other synsets and splits are not
touched. Shards no longer listed are removed after splits.json is written. Peak memory is a
few records: each record is read, converted and appended to its shard file one at a time.

splits.json: "splits" {split: [keys in array order]}, "shards" {split: [{"file" (relative
to consolidated/), "synset", "count", "keys", "content_key"}, ...] in array order},
"layout": "sharded", "shard_format", "dtype", "shard_size", plus "channels",
"num_vertices", "grid_hash", "grid_file", "grid_source", "resolution", "deform_units",
"deform_bound", "include_low_quality", "excluded_low_quality", "created_at". A splits.json
without "shards" is the earlier single-file layout (OUT/consolidated/<split>.npy, (S, N, 7)
float32), which TetDataset still reads.

`TetDataset(root, split)` reads one split lazily: item i is located by a cumulative-count
table (shard, row), and each shard is opened with np.load(mmap_mode="c",
allow_pickle=False) on first use and kept (nothing is read until an item is; the raw items
share the mapping). It applies a fixed normalisation (each channel to [-1, 1] by its known
bound: sdf is already +-1 after the sign-fixed stage, deformation divided by its bound,
colour * 2 - 1; TetraDiffusion itself instead scales each channel by the training set's min
and max, and masks colour to -0.01 off the surface) and non-surface masking (vertices on no
sign-crossing grid edge get sdf +-1 and deformation 0) as options; with `sdf_band=w` the
masked sdf is instead a signed band (`sdf_band`: sign x the grid-edge distance to the surface,
1/(w+1) on the surface vertices rising to 1 at w edges away), a smooth target whose sign, all
that marching tets reads, is unchanged. `blocks()` and
`channel(c)` stream the whole split shard by shard for reductions (pruning, preloading)
without holding it.

Exports to other projects' layouts live in `tetrapipe.pipeline.export` (TetraDiffusion's:
`tetrapipe.pipeline.export.td_export.export_td`).
"""
from __future__ import annotations

import hashlib
import io
import json
import logging
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np
import torch

from tetrapipe.pipeline import atomic, store
from tetrapipe.pipeline import manifest as mf
from tetrapipe.pipeline.grid import GRID_FILE_NAME, copy_grid_file, grid_from_doc
from tetrapipe.pipeline.lock import BuildLock, BuildLocked

log = logging.getLogger(__name__)

CHANNELS = ("sdf", "deform_x", "deform_y", "deform_z", "r", "g", "b")
CONSOLIDATED_DIR = "consolidated"
SPLITS_NAME = "splits.json"
NO_SPLIT = "all"
#: Version of the shard files' content (bumped when what a shard holds changes).
SHARD_FORMAT = 1
DEFAULT_SHARD_SIZE = 256
DTYPES = ("float32", "float16")
NO_SYNSET_DIR = "_"
_SHARD_FILE = re.compile(r"shard_\d{5}_[0-9a-f]{16}\.npy")
#: `TetDataset.array` assembles a sharded split in memory only up to this size.
ARRAY_MAX_BYTES = 2 << 30


@dataclass(frozen=True)
class Selected:
    """A done record chosen for a dataset."""

    synset: str
    model_id: str
    split: str
    folder: Path
    low_quality: bool

    @property
    def key(self) -> str:
        return mf.shape_key(self.synset, self.model_id)


def select_records(out: str | Path, include_low_quality: bool = False,
                   gate: mf.QualityGate | None = None, progress=None
                   ) -> tuple[list[Selected], list[str]]:
    """Done records of OUT (manifest entries whose record still validates with its key).

    gate: the quality thresholds (default: those of OUT/build.json). progress: a callable
    ``(done, total)`` per manifest entry checked. Returns (selected sorted by split then key,
    keys left out as low quality).
    """
    out = Path(out)
    entries = mf.Manifest(out).read()
    if not entries:
        raise FileNotFoundError(f"{out / mf.MANIFEST_NAME} is missing or empty: build first")
    if gate is None:
        gate = mf.QualityGate.from_dict((mf.read_build_info(out) or {}).get("quality"))
    chosen, low = [], []
    for i, key in enumerate(sorted(entries)):
        if progress is not None:
            progress(i, len(entries))
        e = entries[key]
        if e.get("status") != "done":
            continue
        try:         # names from a file: a record folder under OUT and a safe split, or left out
            folder = mf.check_record_names(out, e.get("synset"), e.get("model_id"))
            if e.get("split"):
                mf.check_split(e["split"])
        except ValueError as exc:
            log.warning("%s: manifest entry left out: %s", out / mf.MANIFEST_NAME, exc)
            continue
        if store.validate_record(folder, key=e.get("record_key"), cache=mf.active_stat_cache()):
            continue     # changed since the manifest was written: not a done record any more
        metrics = store.read_meta(folder).get("metrics", {})
        is_low = bool(gate.issues(metrics))
        if is_low and not include_low_quality:
            low.append(key)
            continue
        chosen.append(Selected(e["synset"], e["model_id"], e.get("split") or NO_SPLIT, folder,
                               is_low))
    if progress is not None:
        progress(len(entries), len(entries))
    chosen.sort(key=lambda s: (s.split, s.key))
    return chosen, low


def _stack(rec: store.Record) -> np.ndarray:
    """(N, 7) float32 of one record in CHANNELS order."""
    return np.concatenate([rec.sdf[:, None], rec.deform, rec.color], axis=1).astype(np.float32)


def _component(name: str, what: str) -> str:
    """A split or synset name used as a folder name: one plain path component."""
    if (not isinstance(name, str) or name in (".", "..") or "/" in name or "\\" in name
            or "\0" in name):
        raise ValueError(f"unsafe {what} name {name!r} (must be a single path component)")
    return name


def _npy_header(shape: tuple, dtype: str) -> bytes:
    """The .npy (version 1.0) header of a C-order array of `shape` and `dtype`."""
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        buf, {"descr": np.lib.format.dtype_to_descr(np.dtype(dtype)), "fortran_order": False,
              "shape": tuple(int(d) for d in shape)})
    return buf.getvalue()


def _content_key(records: list[tuple[str, str]], dtype: str, n: int) -> str:
    doc = {"shard_format": SHARD_FORMAT, "dtype": dtype, "num_vertices": int(n),
           "channels": list(CHANNELS), "records": [list(r) for r in records]}
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()


def _plan_shards(split: str, members: list[Selected], metas: dict, shard_size: int,
                 dtype: str, n: int) -> list[dict]:
    """The shards of one split: per synset (sorted), consecutive runs of `shard_size`
    records in (synset, model_id) order."""
    by_synset: dict[str, list[Selected]] = {}
    for s in sorted(members, key=lambda s: (s.synset, s.model_id)):
        by_synset.setdefault(s.synset, []).append(s)
    shards = []
    for synset, recs in by_synset.items():
        folder = f"{_component(split, 'split')}/{_component(synset, 'synset') or NO_SYNSET_DIR}"
        for j in range(0, len(recs), shard_size):
            part = recs[j:j + shard_size]
            ck = _content_key([(s.key, metas[s.key]["sample_sha256"]) for s in part], dtype, n)
            shards.append({"file": f"{folder}/shard_{j // shard_size:05d}_{ck[:16]}.npy",
                           "synset": synset, "count": len(part), "keys": [s.key for s in part],
                           "content_key": ck, "_members": part})
    return shards


def _write_shard(path: Path, members: list[Selected], n: int, dtype: str) -> None:
    """Stream the records of `members` into the .npy shard `path` (atomic), one at a time."""
    with atomic.atomic_path(path) as tmp, open(tmp, "wb") as fh:
        fh.write(_npy_header((len(members), n, len(CHANNELS)), dtype))
        for s in members:
            x = _stack(store.read_record(s.folder))
            if x.shape != (n, len(CHANNELS)):
                raise ValueError(f"{s.folder}: {x.shape[0]} vertices, the dataset {n}")
            if dtype != "float32":
                x = x.astype(dtype)
                if not np.isfinite(x).all():
                    raise ValueError(f"{s.folder}: values out of {dtype} range")
            fh.write(memoryview(np.ascontiguousarray(x)).cast("B"))
        fh.flush()


def _shard_intact(path: Path, shard: dict, old: dict | None, n: int, dtype: str) -> bool:
    """Whether the shard file of an earlier consolidation can be kept as it is: listed there
    with the same content key, and of the size its header and shape give."""
    if old is None or old.get("content_key") != shard["content_key"]:
        return False
    try:
        size = path.stat().st_size
    except OSError:
        return False
    header = _npy_header((shard["count"], n, len(CHANNELS)), dtype)
    return size == len(header) + shard["count"] * n * len(CHANNELS) * np.dtype(dtype).itemsize


def consolidate(out: str | Path, include_low_quality: bool = False,
                gate: mf.QualityGate | None = None, *, shard_size: int = DEFAULT_SHARD_SIZE,
                dtype: str = "float32", progress=None, command: str | None = None) -> dict:
    """Write the sharded OUT/consolidated/ (module docstring) + splits.json; returns splits.json.

    shard_size: records per shard file (per split and synset). dtype: "float32" (exact) or
    "float16" (half the size; values rounded to the nearest float16, 10 mantissa bits: a
    relative error of at most 2^-11, i.e. sdf in [-1, 1] within 2^-12 near 1, deform in
    [-2, 2] h within 2^-10 h near 2 (the float16 step at 2 is 2^-9), colour within 2^-12
    near 1 (step 2^-11)). TetDataset returns float32 either way.

    Every record must be on the same grid (same vertex count and grid hash), else ValueError.
    Shards whose content key is unchanged since the last consolidation are left as they
    are; shard files, split folders and single-file <split>.npy arrays that this one does
    not list are removed. Writes the dataset card OUT/consolidated/README.md
    (`tetrapipe.pipeline.card`; `command`: the command line it names). progress: a callable
    ``(stage, done, total)``, stage "check" per manifest entry, then "write" per record.
    """
    if dtype not in DTYPES:
        raise ValueError(f"dtype must be one of {', '.join(DTYPES)}, got {dtype!r}")
    if int(shard_size) < 1:
        raise ValueError(f"shard_size must be >= 1, got {shard_size}")
    shard_size = int(shard_size)
    out = Path(out)
    try:        # a writer under OUT: not while a build (or import, rescore) runs there
        lock = BuildLock(out, command=f"tetrapipe consolidate {out}").acquire()
    except BuildLocked as exc:
        raise ValueError(str(exc)) from None
    try:
        return _consolidate_locked(out, include_low_quality, gate, shard_size, dtype, progress,
                                   command)
    finally:
        lock.release()


def _consolidate_locked(out: Path, include_low_quality: bool, gate, shard_size: int,
                        dtype: str, progress=None, command: str | None = None) -> dict:
    step = progress or (lambda stage, done, total: None)
    with mf.stat_cache(out):     # records checked in full before and unchanged are trusted
        chosen, low = select_records(out, include_low_quality, gate,
                                     progress=lambda i, n: step("check", i, n))
    if not chosen:
        raise ValueError(f"{out}: no done records to consolidate"
                         + (f" ({len(low)} low quality left out)" if low else ""))
    metas = {s.key: store.read_meta(s.folder) for s in chosen}
    grids = {(m["num_vertices"], (m.get("grid") or {}).get("hash")) for m in metas.values()}
    if len(grids) != 1:
        raise ValueError(f"{out}: records on different grids {sorted(map(str, grids))}; rebuild")
    (n, grid_hash), = grids
    first = metas[chosen[0].key]
    info = mf.read_build_info(out) or {}
    bound = float((first.get("config") or info.get("config") or {}).get("deform_bound2", 2.0))
    folder = out / CONSOLIDATED_DIR
    by_split: dict[str, list[Selected]] = {}
    for s in chosen:
        by_split.setdefault(s.split, []).append(s)
    try:
        previous = json.loads((folder / SPLITS_NAME).read_text())
    except (OSError, ValueError):
        previous = {}
    old_shards = {sh.get("file"): sh for shs in (previous.get("shards") or {}).values()
                  for sh in shs if isinstance(sh, dict)}
    shards, written, kept = _write_shards(folder, by_split, metas, shard_size, dtype, n,
                                          old_shards, lambda done: step("write", done,
                                                                        len(chosen)))
    grid_file = None
    if ((info.get("grid") or {}).get("file") and (info["grid"].get("hash") == grid_hash)
            and (out / info["grid"]["file"]).is_file()):
        copy_grid_file(out / info["grid"]["file"], folder)    # consolidated/ stands alone
        grid_file = GRID_FILE_NAME
    splits = {split: [k for sh in shs for k in sh["keys"]] for split, shs in shards.items()}
    doc = {"layout": "sharded", "shard_format": SHARD_FORMAT, "dtype": dtype,
           "shard_size": shard_size, "splits": splits, "shards": shards,
           "channels": list(CHANNELS), "num_vertices": int(n),
           "grid_hash": grid_hash, "grid_file": grid_file,
           "grid_source": (first.get("grid") or {}).get("source"),
           "resolution": (first.get("grid") or {}).get("resolution"),
           "deform_units": "h", "deform_bound": bound, "include_low_quality": include_low_quality,
           "excluded_low_quality": low, "created_at": mf.now_iso()}
    atomic.write_json(folder / SPLITS_NAME, doc)
    _remove_unlisted(folder, {sh["file"] for shs in shards.values() for sh in shs})
    counts: dict[str, dict[str, int]] = {}
    for s in chosen:
        counts.setdefault(s.split, {}).setdefault(s.synset or NO_SYNSET_DIR, 0)
        counts[s.split][s.synset or NO_SYNSET_DIR] += 1
    failed = entry_counts(out, None).get("failed", 0)
    card = _consolidate_card(out, folder, command, doc, counts, chosen, metas, low, failed)
    return {**doc, "shards_written": written, "shards_kept": kept, "card": str(card),
            "failed": failed}


def _write_shards(folder: Path, by_split: dict[str, list[Selected]], metas: dict,
                  shard_size: int, dtype: str, n: int, old_shards: dict, step
                  ) -> tuple[dict[str, list[dict]], int, int]:
    """Write the shards whose content key changed (others are kept untouched): (the shard
    list of each split, shards written, shards kept). step(done) after each shard."""
    shards: dict[str, list[dict]] = {}
    written = kept = done = 0
    for split in sorted(by_split):
        shards[split] = _plan_shards(split, by_split[split], metas, shard_size, dtype, n)
        for sh in shards[split]:
            path = folder / sh["file"]
            done += sh["count"]
            if _shard_intact(path, sh, old_shards.get(sh["file"]), n, dtype):
                kept += 1
                step(done)
                continue
            _write_shard(path, sh.pop("_members"), n, dtype)
            written += 1
            step(done)
        for sh in shards[split]:
            sh.pop("_members", None)
    return shards, written, kept


def _consolidate_card(out: Path, folder: Path, command: str | None, doc: dict, counts: dict,
                      chosen: list[Selected], metas: dict, low: list[str], failed: int) -> Path:
    """consolidated/README.md, the dataset card of a consolidation."""
    notes = ([f"split '{NO_SPLIT}': the build had no split CSV for these shapes (TetDataset(out, "
              f"'{NO_SPLIT}'); export writes them as 'train' in TD's all.csv)"]
             if NO_SPLIT in counts else [])
    return write_dataset_card(
        out, folder / "README.md", "consolidate", command, counts,
        [metas[s.key].get("metrics") or {} for s in chosen],
        {"low quality": len(low), "failed": failed,
         "low quality (included)": sum(s.low_quality for s in chosen)},
        {"resolution": doc["resolution"], "num_vertices": doc["num_vertices"],
         "hash": doc["grid_hash"], "source": doc["grid_source"]},
        ["`splits.json`: splits, shard list, channels, grid hash",
         "`<split>/<synset>/shard_<j>_<key>.npy`: (n, N, 7) "
         f"{doc['dtype']}, channels {', '.join(CHANNELS)} (deform in grid steps h, "
         "colour sRGB in [0, 1]); read with tetrapipe.pipeline.dataset.TetDataset",
         *(["`grid.npz`: the grid file the records were fitted on"]
           if doc["grid_file"] else [])], notes)


def _remove_unlisted(folder: Path, listed: set[str]) -> None:
    """Remove from consolidated/ the single-file split arrays and the shard files not in
    `listed`, then the folders left empty (nothing else is touched)."""
    for old in folder.glob("*.npy"):
        old.unlink()
    for d in sorted((p for p in folder.iterdir() if p.is_dir()), reverse=True):
        for root, dirs, files in os.walk(d, topdown=False):
            rel = Path(root).relative_to(folder).as_posix()
            for name in files:
                if _SHARD_FILE.fullmatch(name) and f"{rel}/{name}" not in listed:
                    (Path(root) / name).unlink()
            if not os.listdir(root):
                os.rmdir(root)


def dataset_grid(root: str | Path):
    """The TetGrid of a consolidated dataset (OUT or OUT/consolidated): its copy of an
    external grid file when it has one, else the generated A15 grid; hash-checked."""
    folder = _consolidated(root)
    info = json.loads((folder / SPLITS_NAME).read_text())
    try:
        return grid_from_doc({"file": info.get("grid_file"), "resolution": info["resolution"],
                              "source": info.get("grid_source"), "hash": info["grid_hash"]},
                             folder)
    except ValueError as exc:
        raise ValueError(f"{folder}: {exc}; pass the grid's edges") from None


def _consolidated(root: str | Path) -> Path:
    root = Path(root)
    return root if (root / SPLITS_NAME).is_file() else root / CONSOLIDATED_DIR


def surface_mask(sdf: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """(N,) bool: vertices on a grid edge whose ends differ in sign (sdf < 0 is inside, as
    in marching tets). sdf (N,) or (B, N) -> same leading shape."""
    inside = sdf < 0
    cross = inside[..., edges[:, 0]] != inside[..., edges[:, 1]]          # (..., E)
    mask = np.zeros(sdf.shape, bool)
    if sdf.ndim == 1:
        mask[edges[cross, 0]] = True
        mask[edges[cross, 1]] = True
        return mask
    b, e = np.nonzero(cross)
    mask[b, edges[e, 0]] = True
    mask[b, edges[e, 1]] = True
    return mask


def edge_adjacency(edges: np.ndarray, n: int):
    """(n, n) float32 CSR matrix of the grid's edges (E, 2), both directions: what
    `sdf_band` steps with. Build it once per grid (E is 1.9 million at R=128)."""
    from scipy.sparse import coo_matrix

    e = np.asarray(edges, np.int64)
    return coo_matrix((np.ones(2 * len(e), np.float32), (np.r_[e[:, 0], e[:, 1]],
                                                         np.r_[e[:, 1], e[:, 0]])),
                      shape=(n, n)).tocsr()


def sdf_band(sdf: np.ndarray, edges: np.ndarray, width: int, adjacency=None) -> np.ndarray:
    """Signed band of a sign field: (..., N) float32, sign(sdf) x min(1, (d + 1) / (width + 1))
    with d the distance in grid edges from each vertex to the nearest surface vertex
    (`surface_mask`: d = 0 on a sign-crossing edge). The sign, and so the marched surface
    (every crossing edge has equal magnitudes at both ends: the midpoint, as with +-1), is
    that of `sdf`; the magnitude rises smoothly to 1 over `width` edges. sdf (N,) or (B, N),
    edges (E, 2); adjacency: `edge_adjacency(edges, N)` when the caller keeps one (else built
    here); a shape without a surface gives +-1 everywhere.

    Why: a +-1 target asks the network for a step at the surface; its errors there flip
    single vertices (fragments). A smooth target of the same sign is what truncated-SDF
    diffusion models train on. Multi-source breadth-first search for all rows at once: one
    sparse (N, N) x (N, B) product per ring."""
    sdf = np.asarray(sdf)
    width = int(width)
    if width < 1:
        raise ValueError(f"sdf_band width must be >= 1, got {width}")
    rows = sdf.reshape(-1, sdf.shape[-1])
    e = np.asarray(edges, np.int64)
    adj = edge_adjacency(e, rows.shape[1]) if adjacency is None else adjacency
    frontier = surface_mask(rows, e).T                     # (N, B)
    reached = frontier.copy()
    dist = np.where(frontier, 0, width).astype(np.float32)
    for k in range(1, width):
        frontier = (adj @ frontier.astype(np.float32) > 0) & ~reached
        dist[frontier] = k
        reached |= frontier
    mag = np.minimum(1.0, (dist.T + 1.0) / (width + 1.0)).astype(np.float32)
    return np.where(rows < 0, -mag, mag).reshape(sdf.shape)


def normalize(x: np.ndarray, deform_bound: float, edges: np.ndarray | None = None,
              band: int = 0, adjacency=None) -> np.ndarray:
    """TetraDiffusion normalisation of (..., N, 7) raw channels -> [-1, 1] (new array).

    With `edges` (E, 2), non-surface vertices are masked: sdf +-1 (sign kept), deform 0;
    band > 0 (needs edges) then makes the sdf channel `sdf_band(sdf, edges, band, adjacency)`.
    """
    y = np.empty(x.shape, np.float32)
    y[..., 0] = np.clip(x[..., 0], -1.0, 1.0)
    y[..., 1:4] = np.clip(x[..., 1:4] / deform_bound, -1.0, 1.0)
    y[..., 4:7] = x[..., 4:7] * 2.0 - 1.0
    if band and edges is None:
        raise ValueError("an sdf band needs the grid's edges")
    if edges is not None:
        off = ~surface_mask(x[..., 0], edges)
        if band:
            y[..., 0] = sdf_band(x[..., 0], edges, band, adjacency)
        else:
            y[..., 0] = np.where(off, np.where(x[..., 0] < 0, -1.0, 1.0), y[..., 0])
        y[..., 1:4][off] = 0.0
    return y


def denormalize(y: np.ndarray, deform_bound: float) -> np.ndarray:
    """Inverse of `normalize` (without the masking): (..., N, 7) in [-1,1] -> raw channels."""
    x = np.empty(y.shape, np.float32)
    x[..., 0] = y[..., 0]
    x[..., 1:4] = y[..., 1:4] * deform_bound
    x[..., 4:7] = (y[..., 4:7] + 1.0) * 0.5
    return x


class MissingSplit(KeyError):
    """A split that a consolidated dataset does not have (a KeyError, as before); the message
    lists the splits present."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


#: What a `TetDataset` item is: the (N, 7) tensor (default) or a dict (`TetDataset.item`).
ITEM_KINDS = ("tensor", "dict")


def resolve_synsets(selection, available) -> list[str]:
    """Synset ids or names ('chair', '03001627', 'motorcycle') -> ids, in the order given;
    ValueError naming what matches none of `available` (the dataset's synsets)."""
    from tetrapipe.pipeline.shapenet import synset_id

    if isinstance(selection, str):
        selection = [x for x in selection.split(",") if x.strip()]
    avail = list(available)
    out, bad = [], []
    for x in selection:
        x = str(x).strip()
        sid = x if x in avail else synset_id(x)
        if sid is None or sid not in avail:
            bad.append(x)
        elif sid not in out:
            out.append(sid)
    if bad:
        raise ValueError(f"synset(s) {', '.join(map(mf.printable, bad))} not in the dataset "
                         f"(it has {', '.join(avail) or 'none'})")
    return out


class TetDataset(torch.utils.data.Dataset):
    """torch Dataset over one consolidated split; item i: (N, 7) float32 tensor, or a dict.

    root: OUT or OUT/consolidated. split: a split name splits.json lists (train / val / test
    from the build's split CSV; "all" when the build had none); a missing one raises
    `MissingSplit` (a KeyError) listing the splits present. normalize: each channel to [-1, 1]
    by its fixed bound (module docstring); mask_non_surface: sdf +-1 and deform 0 away from the
    surface (needs the grid's edges: `dataset_grid(root)`, or pass `edges`); sdf_band: w > 0
    makes the normalised sdf the signed band of `sdf_band` (with normalize and
    mask_non_surface). With neither option and a float32 dataset a tensor item is a view of
    the memory map (no copy); a float16 one is converted to float32.

    synsets: only these categories (ids or names, e.g. ["chair", "02691156"]); `classes` is
    then that list in that order, else every synset of the dataset (all splits, sorted), so a
    synset has the same `label` in every split. item: "tensor" (default: the (N, 7) tensor,
    what the trainer and the existing callers read) or "dict": ``sdf`` (N,), ``deform`` (N, 3),
    ``color`` (N, 3) float32 tensors (the same values as the tensor's channels), ``synset``,
    ``label`` (index into `classes`), ``model_id``, ``split``, ``key``, ``index``; torch's
    default collate batches either. transform: a callable applied to each item (after the
    normalisation) before it is returned.

    Reads the sharded layout (shards opened on first use and kept open) and the earlier
    single-file <split>.npy. `blocks()` / `channel(c)` stream the (selected) split shard by shard.
    """

    def __init__(self, root: str | Path, split: str, normalize: bool = True,
                 mask_non_surface: bool = True, edges: np.ndarray | None = None,
                 sdf_band: int = 0, *, synsets=None, item: str = "tensor", transform=None):
        folder = _consolidated(root)
        self.folder = folder
        self.info = json.loads((folder / SPLITS_NAME).read_text())
        if split not in self.info["splits"]:
            present = {k: len(v) for k, v in self.info["splits"].items()}
            raise MissingSplit(missing_split_message(split, present, folder / SPLITS_NAME))
        if item not in ITEM_KINDS:
            raise ValueError(f"item must be one of {', '.join(ITEM_KINDS)}, got {item!r}")
        self.split = split
        self.item = item
        self.transform = transform
        all_keys: list[str] = list(self.info["splits"][split])
        self.num_vertices = int(self.info["num_vertices"])
        if "shards" in self.info:
            shards = self.info["shards"][split]
            self.dtype = np.dtype(self.info.get("dtype", "float32"))
            if [k for sh in shards for k in sh["keys"]] != all_keys:
                raise ValueError(f"{folder / SPLITS_NAME}: the shards of {split!r} do not list "
                                 f"its keys in order")
            self._files = [folder / sh["file"] for sh in shards]
            counts = [int(sh["count"]) for sh in shards]
        else:                                  # the earlier layout: one <split>.npy
            self.dtype = np.dtype(np.float32)
            self._files = [folder / f"{split}.npy"]
            counts = [len(all_keys)]
        # starts[j] = index of shard j's first row; starts[-1] = rows in the split
        self._starts = np.concatenate([[0], np.cumsum(counts, dtype=np.int64)])
        self._maps: list[np.ndarray | None] = [None] * len(self._files)
        every = sorted({_key_synset(k) for ks in self.info["splits"].values() for k in ks})
        if synsets is None:
            self.classes = every
            self._rows = None                  # every row of the split, in order
            self.keys = all_keys
        else:
            self.classes = resolve_synsets(synsets, every)
            want = set(self.classes)
            self._rows = np.array([i for i, k in enumerate(all_keys) if _key_synset(k) in want],
                                  np.int64)
            self.keys = [all_keys[i] for i in self._rows]
        self._label = {s: i for i, s in enumerate(self.classes)}
        if "shards" not in self.info:
            self._shard(0)                     # as before: the file is checked up front
        self.normalize = normalize
        self.sdf_band = int(sdf_band)
        self._adjacency = None
        if self.sdf_band and not (normalize and mask_non_surface):
            raise ValueError("sdf_band needs normalize=True and mask_non_surface=True")
        self.deform_bound = float(self.info["deform_bound"])
        self.edges = None
        if mask_non_surface:
            if edges is None:
                edges = dataset_grid(folder).edges
            self.edges = np.asarray(edges, np.int64)

    def __len__(self) -> int:
        return len(self.keys)

    @property
    def adjacency(self):
        """`edge_adjacency` of the grid, built on first use (only an sdf band needs it)."""
        if self.edges is None or not self.sdf_band:
            return None
        if self._adjacency is None:
            self._adjacency = edge_adjacency(self.edges, self.num_vertices)
        return self._adjacency

    @property
    def num_shards(self) -> int:
        return len(self._files)

    def _open(self, j: int) -> np.ndarray:
        # copy-on-write map: items are writable views for torch, the file is never touched
        a = np.load(self._files[j], mmap_mode="c", allow_pickle=False)
        want = (int(self._starts[j + 1] - self._starts[j]), self.num_vertices, len(CHANNELS))
        if a.shape != want or a.dtype != self.dtype:
            raise ValueError(f"{self._files[j]}: {a.shape} {a.dtype} does not match "
                             f"{SPLITS_NAME} ({want} {self.dtype})")
        return a

    def _shard(self, j: int) -> np.ndarray:
        a = self._maps[j]
        if a is None:
            a = self._maps[j] = self._open(j)
        return a

    def locate(self, i: int) -> tuple[int, int]:
        """(shard, row) of item i (negative i counts from the end)."""
        n = len(self)
        i = int(i)
        if i < 0:
            i += n
        if not 0 <= i < n:
            raise IndexError(f"index {i} out of range for {n} items")
        if self._rows is not None:
            i = int(self._rows[i])
        j = int(np.searchsorted(self._starts, i, side="right")) - 1
        return j, i - int(self._starts[j])

    def raw(self, i: int) -> np.ndarray:
        """(N, 7) view of item i in its shard's memory map (raw channels, stored dtype)."""
        j, r = self.locate(i)
        return self._shard(j)[r]

    def _selected(self, j: int) -> np.ndarray | None:
        """Rows of shard j in the selection (None: all of them)."""
        if self._rows is None:
            return None
        lo, hi = int(self._starts[j]), int(self._starts[j + 1])
        sel = self._rows[(self._rows >= lo) & (self._rows < hi)]
        return sel - lo

    def _pieces(self, max_rows: int | None):
        """(first item index, rows of shard j to read) for the selection, shard by shard."""
        first = 0
        for j in range(len(self._files)):
            sel = self._selected(j)
            count = int(self._starts[j + 1] - self._starts[j]) if sel is None else len(sel)
            if count == 0:
                continue
            a = self._maps[j] if self._maps[j] is not None else self._open(j)
            step = count if max_rows is None else max(1, int(max_rows))
            for lo in range(0, count, step):
                rows = slice(lo, lo + step) if sel is None else sel[lo:lo + step]
                yield first + lo, a, rows
            first += count
            del a

    def blocks(self, max_rows: int | None = None) -> Iterator[tuple[int, np.ndarray]]:
        """(first index, (b, N, 7) float32 raw channels) for the whole (selected) split in
        order, shard by shard (at most `max_rows` rows at a time). Each shard is mapped only
        while it is read, so memory stays at one block."""
        for first, a, rows in self._pieces(max_rows):
            yield first, np.asarray(a[rows], np.float32)

    def channel(self, c: int | str, max_rows: int | None = None) -> Iterator[np.ndarray]:
        """(b, N) float32 blocks of raw channel c (index or a CHANNELS name) for the whole
        (selected) split in order (see `blocks`): e.g. the training sdf for pruning, `channel(0)`."""
        c = CHANNELS.index(c) if isinstance(c, str) else int(c)
        for _, a, rows in self._pieces(max_rows):
            yield np.asarray(a[rows, :, c] if isinstance(rows, slice) else a[rows][:, :, c],
                             np.float32)

    @property
    def array(self) -> np.ndarray:
        """(S, N, 7) raw channels of the whole (selected) split: the memory map itself when the
        split is one float32 file read whole, else a float32 copy assembled from the shards
        (refused above ARRAY_MAX_BYTES: stream with `blocks` / `channel` instead)."""
        if len(self._files) == 1 and self.dtype == np.float32 and self._rows is None:
            return self._shard(0)
        size = len(self) * self.num_vertices * len(CHANNELS) * 4
        if size > ARRAY_MAX_BYTES:
            raise MemoryError(f"split {self.split!r} is {size / 2**30:.1f} GiB in float32: "
                              f"read it with TetDataset.blocks() or .channel()")
        x = np.empty((len(self), self.num_vertices, len(CHANNELS)), np.float32)
        for lo, b in self.blocks():
            x[lo:lo + len(b)] = b
        return x

    def _tensor(self, i: int) -> torch.Tensor:
        x = self.raw(i)
        if x.dtype != np.float32:
            x = x.astype(np.float32)
        if not self.normalize and self.edges is None:
            return torch.from_numpy(x)
        if self.normalize:
            return torch.from_numpy(normalize(x, self.deform_bound, self.edges, self.sdf_band,
                                              self.adjacency))
        y = np.array(x)
        off = ~surface_mask(x[:, 0], self.edges)
        y[off, 0] = np.where(x[off, 0] < 0, -1.0, 1.0)
        y[off, 1:4] = 0.0
        return torch.from_numpy(y)

    def __getitem__(self, i: int):
        x = self._tensor(i)
        if self.item == "dict":
            key = self.keys[int(i)]
            synset = _key_synset(key)
            x = {"sdf": x[:, 0], "deform": x[:, 1:4], "color": x[:, 4:7], "synset": synset,
                 "label": self._label.get(synset, -1), "model_id": key.rsplit("/", 1)[-1],
                 "split": self.split, "key": key, "index": int(i) % len(self)}
        return self.transform(x) if self.transform is not None else x


def _key_synset(key: str) -> str:
    """The synset of a shape key 'synset/model_id' (a plain tree's synset may hold '/')."""
    return key.rsplit("/", 1)[0] if "/" in key else ""


def entry_counts(out: Path, split: str | None) -> dict[str, int]:
    """Manifest entries by status (of one split, when given): the 'failed' count of the
    dataset card (consolidate, exports)."""
    counts: dict[str, int] = {}
    for e in mf.Manifest(out).read().values():
        if split is not None and (e.get("split") or NO_SPLIT) != split:
            continue
        st = str(e.get("status", "?"))
        counts[st] = counts.get(st, 0) + 1
    return counts


def missing_split_message(split: str, present: dict[str, int], where) -> str:
    """The error for a split that is not there, listing the splits that are."""
    listed = ", ".join(f"{k} ({v})" for k, v in sorted(present.items())) or "none"
    msg = f"no split '{mf.printable(split)}' in {where}; splits present: {listed}"
    if set(present) == {NO_SPLIT}:
        msg += (f" (the build had no split CSV, so every shape is in '{NO_SPLIT}'; use "
                f"'{NO_SPLIT}', or rebuild with --split-csv)")
    return msg


def write_dataset_card(out: Path, path: Path, verb: str, command: str | None, counts: dict,
                metrics: list[dict], left_out: dict, grid: dict, layout: list[str],
                notes: list[str]) -> Path:
    """OUT's dataset card (README.md) at `path`, for `verb` (consolidate, export)."""
    from tetrapipe.pipeline.card import dataset_card, write_card

    info = mf.read_build_info(out) or {}
    text = dataset_card(title=f"{Path(out).resolve().name}: tetrapipe dataset ({verb})",
                        written_by=command or f"tetrapipe {verb} {out}", command=None,
                        info=info, layout=layout, counts=counts, metrics=metrics,
                        left_out=left_out, grid=grid, notes=notes, version=store.code_version())
    return write_card(path, text)
