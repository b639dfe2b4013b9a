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

`export_td(out, dest)` writes the layout TetraDiffusion's loader reads (see its docstring
and `tetrapipe.pipeline.td`).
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

from tetrapipe.pipeline import atomic, store, td
from tetrapipe.pipeline import manifest as mf
from tetrapipe.pipeline.grid import GRID_FILE_NAME, copy_grid_file, grid_from_doc, make_grid
from tetrapipe.pipeline.lock import BuildLock, BuildLocked
from tetrapipe.pipeline.quartet import quartet_cube

log = logging.getLogger(__name__)

CHANNELS = ("sdf", "deform_x", "deform_y", "deform_z", "r", "g", "b")
CONSOLIDATED_DIR = "consolidated"
SPLITS_NAME = "splits.json"
NO_SPLIT = "all"
TD_SAMPLE_NAME = td.SAMPLE_NAME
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
    shards: dict[str, list[dict]] = {}
    written = kept = done = 0
    for split in sorted(by_split):
        shards[split] = _plan_shards(split, by_split[split], metas, shard_size, dtype, n)
        for sh in shards[split]:
            path = folder / sh["file"]
            done += sh["count"]
            if _shard_intact(path, sh, old_shards.get(sh["file"]), n, dtype):
                kept += 1
                step("write", done, len(chosen))
                continue
            _write_shard(path, sh.pop("_members"), n, dtype)
            written += 1
            step("write", done, len(chosen))
        for sh in shards[split]:
            sh.pop("_members", None)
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
    failed = _entry_counts(out, None).get("failed", 0)
    notes = ([f"split '{NO_SPLIT}': the build had no split CSV for these shapes (TetDataset(out, "
              f"'{NO_SPLIT}'); export writes them as 'train' in TD's all.csv)"]
             if NO_SPLIT in counts else [])
    card = _write_card(out, folder / "README.md", "consolidate", command, counts,
                       [metas[s.key].get("metrics") or {} for s in chosen],
                       {"low quality": len(low), "failed": failed,
                        "low quality (included)": sum(s.low_quality for s in chosen)},
                       {"resolution": doc["resolution"], "num_vertices": int(n),
                        "hash": grid_hash, "source": doc["grid_source"]},
                       ["`splits.json`: splits, shard list, channels, grid hash",
                        "`<split>/<synset>/shard_<j>_<key>.npy`: (n, N, 7) "
                        f"{dtype}, channels {', '.join(CHANNELS)} (deform in grid steps h, "
                        "colour sRGB in [0, 1]); read with tetrapipe.pipeline.dataset.TetDataset",
                        *(["`grid.npz`: the grid file the records were fitted on"]
                          if grid_file else [])], notes)
    return {**doc, "shards_written": written, "shards_kept": kept, "card": str(card),
            "failed": failed}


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


class ExportResult(list):
    """What `export_td` returns: the sample paths written (a list, as before) and `summary`,
    a JSON-able dict of what it did (counts written / left out and why, splits, warnings,
    the all.csv merge, the hierarchy)."""

    def __init__(self, paths: list[Path], summary: dict):
        super().__init__(paths)
        self.summary = summary


#: Top-level files an export writes into DEST (besides the synset and tetrahedra folders).
EXPORT_FILES = (td.SPLITS_NAME, "README.md", td.PATH_YAML)


def _entry_counts(out: Path, split: str | None) -> dict[str, int]:
    """Manifest entries by status (of one split, when given): the export's 'failed' count."""
    counts: dict[str, int] = {}
    for e in mf.Manifest(out).read().values():
        if split is not None and (e.get("split") or NO_SPLIT) != split:
            continue
        st = str(e.get("status", "?"))
        counts[st] = counts.get(st, 0) + 1
    return counts


def _split_counts(out: Path) -> dict[str, int]:
    counts: dict[str, int] = {}
    for e in mf.Manifest(out).read().values():
        if e.get("status") == "done":
            sp = e.get("split") or NO_SPLIT
            counts[sp] = counts.get(sp, 0) + 1
    return counts


def missing_split_message(split: str, present: dict[str, int], where) -> str:
    """The error for a split that is not there, listing the splits that are."""
    listed = ", ".join(f"{k} ({v})" for k, v in sorted(present.items())) or "none"
    msg = f"no split '{mf.printable(split)}' in {where}; splits present: {listed}"
    if set(present) == {NO_SPLIT}:
        msg += (f" (the build had no split CSV, so every shape is in '{NO_SPLIT}'; use "
                f"'{NO_SPLIT}', or rebuild with --split-csv)")
    return msg


def export_td(out: str | Path, dest: str | Path, include_low_quality: bool = False,
              gate: mf.QualityGate | None = None, td_grid: str | Path | None = None, *,
              split: str | None = None, merge_all_csv: str | Path | None = None,
              hierarchy=None, progress=None, command: str | None = None) -> ExportResult:
    """Write the dataset OUT in TetraDiffusion's layout, readable by its loader unchanged.

    DEST/<synset>/<model_id>/mesh_data/sample.pth per done record: ``[sdf, deform, color]``
    float32 tensors in the grid file's vertex order, deform in TD's units (ours / 2), colour
    the record's sRGB numbers unconverted (TD's space: `tetrapipe.pipeline.td`); DEST/all.csv (split from the build's split CSV; a record without one, split
    'all', is written as 'train', TD's word for data it trains on);
    DEST/tetrahedra/<R>/<R>_tets.npz, the grid in TD's convention (see `tetrapipe.pipeline.td`);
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
    for e in mf.Manifest(out).read().values():   # names from a file: refused, not skipped
        if e.get("status") == "done":
            if e.get("synset"):
                td.check_name(e["synset"], "synset")
            td.check_name(e.get("model_id"), "model id")
    _check_dest(out, dest)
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
    metas = {s.key: store.read_meta(s.folder) for s in chosen}
    grids = {}
    for s in chosen:
        g = metas[s.key].get("grid") or {}
        grids.setdefault(g.get("hash"), g)
    if len(grids) != 1:
        raise td.TDError(f"{out}: records on {len(grids)} different grids; rebuild")
    (ghash, gdoc), = grids.items()
    info = (mf.read_build_info(out) or {}).get("grid") or {}
    r = int(gdoc.get("resolution") or 0)
    perm = grid_src = None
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
    elif info.get("hash") == ghash and info.get("file") and (out / info["file"]).is_file():
        grid_src = out / info["file"]          # built with --grid FILE: the file's own order
    else:
        raise td.TDError(
            f"{out}: fitted on tetrapipe's generated {gdoc.get('source', 'a15')!r} grid (R={r}), "
            f"which is not TetraDiffusion's grid file and cannot be mapped onto it exactly; "
            f"rebuild with --grid tetrahedra/{r}/{r}_tets.npz (TD's own file) to export for "
            f"TetraDiffusion")
    if grid_src is not None:
        tv, tt = td.grid_arrays(grid_src)
    rows = [(s.synset or td.NO_SYNSET, s.model_id, s.split if s.split in td.SPLITS else "train")
            for s in chosen]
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
    for s in chosen:          # no symlinked folder on the way: nothing written outside DEST
        _no_dir_links(dest, td.sample_path(dest, s.synset, s.model_id).parent)
    _no_dir_links(dest, td.grid_path(dest, r).parent)
    paths: list[Path] = []
    for i, s in enumerate(chosen):
        rec = store.read_record(s.folder)
        arrays = td.to_td(rec.sdf, rec.deform, rec.color, store.read_extra(s.folder, "color_linear"))
        if perm is not None:
            arrays = tuple(a[perm] for a in arrays)
        if len(arrays[0]) != len(tv):
            raise td.TDError(f"{s.folder}: {len(arrays[0])} vertices, the grid file {len(tv)}")
        p = td.sample_path(dest, s.synset, s.model_id)
        td.write_sample(p, *arrays)
        paths.append(p)
        if progress is not None:
            progress(i + 1, len(chosen))
    atomic.save_npz(td.grid_path(dest, r), compressed=True, vertices=tv, indices=tt)
    td.write_splits_csv(dest / td.SPLITS_NAME, rows)
    written = set(paths) | {td.grid_path(dest, r), dest / td.SPLITS_NAME}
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
    by_split: dict[str, dict[str, int]] = {}
    for (sy, _, sp) in rows:
        by_split.setdefault(sp, {}).setdefault(sy, 0)
        by_split[sp][sy] += 1
    status = _entry_counts(out, split)
    summary = {
        "dest": str(dest), "written": len(paths), "split": split,
        "low_quality_included": sum(s.low_quality for s in chosen),
        "skipped_low_quality": len(low), "skipped_failed": status.get("failed", 0),
        "not_done": {k: v for k, v in status.items() if k not in ("done", "failed")},
        "splits": by_split, "warnings": warnings, "resolution": r,
        "all_csv_merge": merge.to_dict() if merge is not None else None,
        "hierarchy": hstats, "renamed_splits": sorted({s.split for s in chosen}
                                                      - set(td.SPLITS))}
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
    _write_card(out, dest / "README.md", "export", command, by_split,
                [metas[s.key].get("metrics") or {} for s in chosen],
                {"low quality": len(low), "failed": status.get("failed", 0),
                 "low quality (included)": summary["low_quality_included"]},
                {"resolution": r, "num_vertices": len(tv), "hash": ghash,
                 "source": gdoc.get("source")}, layout, notes + warnings)
    written.add(dest / "README.md")
    _remove_orphans(dest, written)
    return ExportResult(paths, summary)


def _write_card(out: Path, path: Path, verb: str, command: str | None, counts: dict,
                metrics: list[dict], left_out: dict, grid: dict, layout: list[str],
                notes: list[str]) -> Path:
    from tetrapipe.pipeline.card import dataset_card, write_card

    info = mf.read_build_info(out) or {}
    text = dataset_card(title=f"{Path(out).resolve().name}: tetrapipe dataset ({verb})",
                        written_by=command or f"tetrapipe {verb} {out}", command=None,
                        info=info, layout=layout, counts=counts, metrics=metrics,
                        left_out=left_out, grid=grid, notes=notes, version=store.code_version())
    return write_card(path, text)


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
