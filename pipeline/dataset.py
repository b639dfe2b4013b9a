"""From per-shape records to training data: consolidated arrays, a torch Dataset, TD export.

`consolidate(out)` writes, for each split, OUT/consolidated/<split>.npy: (S, N, 7) float32,
memory-mappable, channels `CHANNELS` = sdf, deform x/y/z (units of the grid spacing h, as in
the records), r, g, b (in [0, 1]); and OUT/consolidated/splits.json with the shape keys of
each split in array order plus the grid and normalisation facts. Records come from the
manifest's done shapes (re-validated against their checksums); low-quality ones are left
out unless asked for. Shapes without a split (no split CSV in the build) go to split "all".

`TetDataset(root, split)` reads one split with np.load(mmap_mode="c", allow_pickle=False) (nothing is read until
an item is, and the raw items share the mapping), applying a fixed normalisation (each
channel to [-1, 1] by its known bound: sdf is already +-1 after the sign-fixed stage,
deformation divided by its bound, colour * 2 - 1; TetraDiffusion itself instead scales each
channel by the training set's min and max, and masks colour to -0.01 off the surface) and
non-surface masking (vertices on no sign-crossing grid edge get sdf +-1 and deformation 0)
as options.

`export_td(out, dest)` writes the layout TetraDiffusion's loader reads (see its docstring
and `pipeline.td`).
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline import atomic
from pipeline import manifest as mf
from pipeline import store
from pipeline import td
from pipeline.grid import GRID_FILE_NAME, copy_grid_file, grid_from_doc, make_grid

CHANNELS = ("sdf", "deform_x", "deform_y", "deform_z", "r", "g", "b")
CONSOLIDATED_DIR = "consolidated"
SPLITS_NAME = "splits.json"
NO_SPLIT = "all"
TD_SAMPLE_NAME = td.SAMPLE_NAME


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
                   gate: mf.QualityGate | None = None) -> tuple[list[Selected], list[str]]:
    """Done records of OUT (manifest entries whose record still validates with its key).

    gate: the quality thresholds (default: those of OUT/build.json). Returns (selected sorted
    by split then key, keys left out as low quality).
    """
    out = Path(out)
    entries = mf.Manifest(out).read()
    if not entries:
        raise FileNotFoundError(f"{out / mf.MANIFEST_NAME} is missing or empty: build first")
    if gate is None:
        gate = mf.QualityGate.from_dict((mf.read_build_info(out) or {}).get("quality"))
    chosen, low = [], []
    for key in sorted(entries):
        e = entries[key]
        if e.get("status") != "done":
            continue
        folder = mf.record_folder(out, e["synset"], e["model_id"])
        if store.validate_record(folder, key=e.get("record_key")):
            continue     # changed since the manifest was written: not a done record any more
        metrics = json.loads((folder / store.META_NAME).read_text()).get("metrics", {})
        is_low = bool(gate.issues(metrics))
        if is_low and not include_low_quality:
            low.append(key)
            continue
        chosen.append(Selected(e["synset"], e["model_id"], e.get("split") or NO_SPLIT, folder,
                               is_low))
    chosen.sort(key=lambda s: (s.split, s.key))
    return chosen, low


def _stack(rec: store.Record) -> np.ndarray:
    """(N, 7) float32 of one record in CHANNELS order."""
    return np.concatenate([rec.sdf[:, None], rec.deform, rec.color], axis=1).astype(np.float32)


def consolidate(out: str | Path, include_low_quality: bool = False,
                gate: mf.QualityGate | None = None) -> dict:
    """Write OUT/consolidated/<split>.npy (S, N, 7) float32 + splits.json; returns splits.json.

    Every record must be on the same grid (same vertex count and grid hash), else ValueError.
    Split files of an earlier consolidation that this one does not produce are removed.
    """
    out = Path(out)
    chosen, low = select_records(out, include_low_quality, gate)
    if not chosen:
        raise ValueError(f"{out}: no done records to consolidate"
                         + (f" ({len(low)} low quality left out)" if low else ""))
    metas = {s.key: json.loads((s.folder / store.META_NAME).read_text()) for s in chosen}
    grids = {(m["num_vertices"], (m.get("grid") or {}).get("hash")) for m in metas.values()}
    if len(grids) != 1:
        raise ValueError(f"{out}: records on different grids {sorted(map(str, grids))}; rebuild")
    (n, grid_hash), = grids
    first = metas[chosen[0].key]
    info = mf.read_build_info(out) or {}
    bound = float((first.get("config") or info.get("config") or {}).get("deform_bound2", 2.0))
    folder = out / CONSOLIDATED_DIR
    splits: dict[str, list[str]] = {}
    for s in chosen:
        splits.setdefault(s.split, []).append(s.key)
    for split, keys in splits.items():
        by_key = {s.key: s for s in chosen if s.split == split}
        with atomic.atomic_path(folder / f"{split}.npy") as tmp:
            arr = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.float32,
                                            shape=(len(keys), n, len(CHANNELS)))
            for i, key in enumerate(keys):
                arr[i] = _stack(store.read_record(by_key[key].folder))
            arr.flush()
            del arr
    for old in folder.glob("*.npy"):
        if old.stem not in splits:
            old.unlink()
    grid_file = None
    if ((info.get("grid") or {}).get("file") and (info["grid"].get("hash") == grid_hash)
            and (out / info["grid"]["file"]).is_file()):
        copy_grid_file(out / info["grid"]["file"], folder)    # consolidated/ stands alone
        grid_file = GRID_FILE_NAME
    doc = {"splits": splits, "channels": list(CHANNELS), "num_vertices": int(n),
           "grid_hash": grid_hash, "grid_file": grid_file,
           "grid_source": (first.get("grid") or {}).get("source"),
           "resolution": (first.get("grid") or {}).get("resolution"),
           "deform_units": "h", "deform_bound": bound, "include_low_quality": include_low_quality,
           "excluded_low_quality": low, "created_at": mf.now_iso()}
    atomic.write_json(folder / SPLITS_NAME, doc)
    return doc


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


def normalize(x: np.ndarray, deform_bound: float, edges: np.ndarray | None = None) -> np.ndarray:
    """TetraDiffusion normalisation of (..., N, 7) raw channels -> [-1, 1] (new array).

    With `edges` (E, 2), non-surface vertices are masked: sdf +-1 (sign kept), deform 0.
    """
    y = np.empty(x.shape, np.float32)
    y[..., 0] = np.clip(x[..., 0], -1.0, 1.0)
    y[..., 1:4] = np.clip(x[..., 1:4] / deform_bound, -1.0, 1.0)
    y[..., 4:7] = x[..., 4:7] * 2.0 - 1.0
    if edges is not None:
        off = ~surface_mask(x[..., 0], edges)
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


class TetDataset:
    """torch Dataset over one consolidated split; item i: (N, 7) float32 tensor.

    root: OUT or OUT/consolidated. normalize: each channel to [-1, 1] by its fixed bound
    (module docstring); mask_non_surface: sdf +-1 and deform 0 away from the surface (needs
    the grid's edges: `dataset_grid(root)`, or pass `edges`). With neither
    option an item is a view of the memory map (no copy).
    """

    def __init__(self, root: str | Path, split: str, normalize: bool = True,
                 mask_non_surface: bool = True, edges: np.ndarray | None = None):
        folder = _consolidated(root)
        self.info = json.loads((folder / SPLITS_NAME).read_text())
        if split not in self.info["splits"]:
            raise KeyError(f"no split {split!r} in {folder} ({', '.join(self.info['splits'])})")
        self.split = split
        self.keys: list[str] = list(self.info["splits"][split])
        # copy-on-write map: items are writable views for torch, the file is never touched
        self.array = np.load(folder / f"{split}.npy", mmap_mode="c", allow_pickle=False)
        if self.array.shape != (len(self.keys), self.info["num_vertices"], len(CHANNELS)):
            raise ValueError(f"{folder / (split + '.npy')}: shape {self.array.shape} does not "
                             f"match {SPLITS_NAME}")
        self.normalize = normalize
        self.deform_bound = float(self.info["deform_bound"])
        self.edges = None
        if mask_non_surface:
            if edges is None:
                edges = dataset_grid(folder).edges
            self.edges = np.asarray(edges, np.int64)

    def __len__(self) -> int:
        return len(self.keys)

    def raw(self, i: int) -> np.ndarray:
        """(N, 7) view of item i in the memory map (raw channels)."""
        return self.array[i]

    def __getitem__(self, i: int):
        import torch

        x = self.raw(i)
        if not self.normalize and self.edges is None:
            return torch.from_numpy(x)
        if self.normalize:
            return torch.from_numpy(normalize(x, self.deform_bound, self.edges))
        y = np.array(x)
        off = ~surface_mask(x[:, 0], self.edges)
        y[off, 0] = np.where(x[off, 0] < 0, -1.0, 1.0)
        y[off, 1:4] = 0.0
        return torch.from_numpy(y)


def export_td(out: str | Path, dest: str | Path, include_low_quality: bool = False,
              gate: mf.QualityGate | None = None, td_grid: str | Path | None = None) -> list[Path]:
    """Write the dataset OUT in TetraDiffusion's layout, readable by its loader unchanged.

    DEST/<synset>/<model_id>/mesh_data/sample.pth per done record: ``[sdf, deform, color]``
    float32 tensors in the grid file's vertex order, deform in TD's units (ours / 2), colour
    linear RGB; DEST/all.csv (split from the build's split CSV, else train);
    DEST/tetrahedra/<R>/<R>_tets.npz, the grid in TD's convention (see `pipeline.td`).

    The dataset's grid must be a grid file (``build --grid FILE``), or with `td_grid` the
    generated ``make_grid(R, "quartet")``, which is mapped onto that file's order by exact
    coordinate match. Anything else (the default cube grid) raises td.TDError before a file
    is written. Every file is written atomically; a rerun rewrites the same bytes. Returns
    the sample paths.
    """
    out, dest = Path(out), Path(dest)
    chosen, _ = select_records(out, include_low_quality, gate)
    if not chosen:
        raise td.TDError(f"{out}: no done records to export")
    for s in chosen:                      # names come from a file: never a path outside DEST
        if s.synset:
            td.check_name(s.synset, "synset")
        td.check_name(s.model_id, "model id")
    grids = {}
    for s in chosen:
        g = json.loads((s.folder / store.META_NAME).read_text()).get("grid") or {}
        grids.setdefault(g.get("hash"), g)
    if len(grids) != 1:
        raise td.TDError(f"{out}: records on {len(grids)} different grids; rebuild")
    (ghash, gdoc), = grids.items()
    info = (mf.read_build_info(out) or {}).get("grid") or {}
    r = int(gdoc.get("resolution") or 0)
    perm = None
    if td_grid is not None:
        if gdoc.get("source") != "a15-quartet":
            raise td.TDError(f"{out}: --td-grid maps a dataset fitted on make_grid(R, "
                             f"'quartet') onto a TD grid file; this one was fitted on "
                             f"{gdoc.get('source')!r}")
        ours = make_grid(r, boundary="quartet")
        if ours.hash != ghash:
            raise td.TDError(f"{out}: the records' quartet grid differs from this code's")
        tv, tt = td.grid_arrays(td_grid)
        perm = td.lattice_permutation(ours.vertices, r, tv)
        inv = np.empty_like(perm)
        inv[perm] = np.arange(len(perm))
        if not _same_tets(inv[ours.tets], tt):
            raise td.TDError(f"{td_grid}: same vertices as the dataset grid but other tets")
        grid_src = Path(td_grid)
    elif info.get("hash") == ghash and info.get("file") and (out / info["file"]).is_file():
        grid_src = out / info["file"]          # built with --grid FILE: the file's own order
    else:
        raise td.TDError(
            f"{out}: fitted on tetrapipe's generated {gdoc.get('source', 'a15')!r} grid (R={r}), "
            f"which is not TetraDiffusion's grid file and cannot be mapped onto it exactly; "
            f"rebuild with --grid tetrahedra/{r}/{r}_tets.npz (TD's own file) to export for "
            f"TetraDiffusion")
    tv, tt = td.grid_arrays(grid_src)
    paths, rows = [], []
    for s in chosen:
        rec = store.read_record(s.folder)
        arrays = td.to_td(rec.sdf, rec.deform, rec.color, store.read_extra(s.folder, "color_linear"))
        if perm is not None:
            arrays = tuple(a[perm] for a in arrays)
        if len(arrays[0]) != len(tv):
            raise td.TDError(f"{s.folder}: {len(arrays[0])} vertices, the grid file {len(tv)}")
        p = td.sample_path(dest, s.synset, s.model_id)
        td.write_sample(p, *arrays)
        paths.append(p)
        rows.append((s.synset or td.NO_SYNSET, s.model_id, s.split if s.split in td.SPLITS else "train"))
    atomic.save_npz(td.grid_path(dest, r), compressed=True, vertices=tv, indices=tt)
    td.write_splits_csv(dest / td.SPLITS_NAME, rows)
    return paths


def _same_tets(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether two (T, 4) tet arrays hold the same tets (corner order and row order free)."""
    if a.shape != b.shape:
        return False
    ka, kb = np.sort(a, axis=1), np.sort(b, axis=1)
    return np.array_equal(ka[np.lexsort(ka.T[::-1])], kb[np.lexsort(kb.T[::-1])])
