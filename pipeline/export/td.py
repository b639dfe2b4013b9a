"""TetraDiffusion (TD) interoperability: its file layout, units, colour space and grids.

TD's conventions, from its public code (boneseva/TetraDiffusion, lib/Tetradata.py and
preprocessing/):

- files ``<root>/<synset>/<model_id>/mesh_data/sample.pth``; its loader globs
  ``<root>/<synset>/*/*/sample.pth`` and takes ``model_id = path.split('/')[-3]``;
- a file is ``torch.save([sdf, deform, color])``: sdf (N,), deform (N, 3), color (N, 3)
  float32 (numpy arrays in TD's own files; tensors load as well, and are what we write, since
  ``torch.load``'s default ``weights_only=True`` refuses numpy arrays);
- ``all.csv`` with columns ``id,synsetId,subSynsetId,modelId,split`` (train / val / test),
  every model id must be in it;
- the grid ``tetrahedra/<R>/<R>_tets.npz``: ``vertices`` (N, 3) float64 in [0, 1]^3,
  ``indices`` (T, 4) int64; the loader centres the vertices by their mean;
- the mesh is ``v = tet_verts + 2 / (2R) * deform * 2.0`` marched on sign(sdf) (sdf > 0
  outside, as here: TD's fit sets vertices outside the GT's hull to +1); so a TD
  displacement is ``2 deform / R`` in its [0, 1] frame and TD deform = our deform / 2 (ours
  is in units of h = 2/R in [-1, 1]^3);
- colours are the texture's own numbers: sRGB-encoded values in [0, 1], as ours. TD's code
  names its space "linear" (nvdiffrec's ``srgb_to_rgb`` on the material's kd, ``rgb_to_srgb``
  on the exported mesh's vertex colours), but in TD's preprocessing/render/util.py both
  functions ``return f`` on their first line (the conversions below them are dead code), so
  TD fits, stores (preprocessing/train.py: ``torch.save([sdf, deform, color])``), averages
  (lib/Tetradata.py ``get_mesh``: the midpoint of each crossing edge of sign(sdf), colour the
  mean of its two grid colours) and writes (lib/ops/Utils.py: ``clamp(color, 0, 1) * 255`` as
  uint8 vertex colours) those numbers unconverted. An export therefore writes our sRGB
  colours as they are, and TD's extracted colour at a surface vertex is the mean of its two
  grid colours, which is what our marching gives at sdf = +-1 (``mesh.ply``).

Our ``make_grid(R, boundary="quartet")`` has exactly the vertex set of TD's files (another
order); ``--grid FILE`` fits on the file itself, in its order.
"""
from __future__ import annotations

import csv
import io
import json
import logging
import os
import re
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tetrapipe.pipeline import atomic, store
from tetrapipe.pipeline import manifest as mf
from tetrapipe.pipeline.grid import TetGrid, copy_grid_file, grid_meta, load_grid
from tetrapipe.pipeline.lock import BuildLock, BuildLocked
from tetrapipe.pipeline.shapenet import discover, name_hash, safe_id

try:
    from numpy._core.multiarray import _reconstruct
except ImportError:                                   # numpy < 2
    from numpy.core.multiarray import _reconstruct

log = logging.getLogger(__name__)

SAMPLE_NAME = "sample.pth"
MESH_DATA = "mesh_data"
SPLITS_NAME = "all.csv"
SPLIT_COLUMNS = ("id", "synsetId", "subSynsetId", "modelId", "split")
SPLITS = ("train", "val", "test")
#: The synset folder of records whose source tree had none (TD's glob needs one level).
NO_SYNSET = "00000000"
#: Config hash of imported records (no fit config made them). v2: TD's colour taken as it is
#: (sRGB numbers); v1 records converted it linear -> sRGB (too bright) and are stale now.
IMPORT_CONFIG_HASH = "import-td-v2"
#: What every import's config hash starts with (older versions included).
IMPORT_CONFIG_PREFIX = "import-td-v"


class TDError(ValueError):
    """A request TD's conventions cannot satisfy (the CLI exits 2; nothing is written)."""


# --------------------------------------------------------------------------- conversions
def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    """(..., 3) sRGB in [0, 1] -> linear RGB, float32 (IEC 61966-2-1; TD's util has it as
    ``_srgb_to_rgb`` but never calls it: an export does not convert)."""
    c = np.clip(np.asarray(c, np.float64), 0.0, 1.0)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4).astype(np.float32)


def linear_to_srgb(c: np.ndarray) -> np.ndarray:
    """(..., 3) linear RGB in [0, 1] -> sRGB, float32 (inverse of `srgb_to_linear`)."""
    c = np.clip(np.asarray(c, np.float64), 0.0, 1.0)
    return np.where(c <= 0.0031308, c * 12.92,
                    1.055 * np.power(np.maximum(c, 0.0031308), 1 / 2.4) - 0.055
                    ).clip(0.0, 1.0).astype(np.float32)


def to_td(sdf: np.ndarray, deform: np.ndarray, color: np.ndarray,
          color_linear: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Our record arrays -> TD's: sdf as is, deform / 2, colour as is (TD's colour is the same
    sRGB numbers: see the module's docstring). All float32. `color_linear`: the exact TD
    colour that records imported before import-td-v2 kept beside their (converted) colour;
    exported in its place, so those records still export TD's own values."""
    col = color if color_linear is None else color_linear
    return (np.asarray(sdf, np.float32), (np.asarray(deform, np.float32) * 0.5).astype(np.float32),
            np.array(col, np.float32))


def from_td(sdf: np.ndarray, deform: np.ndarray, color: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """TD arrays -> ours: sdf as is, deform * 2 (exact), colour as is (bit for bit)."""
    return (np.asarray(sdf, np.float32), (np.asarray(deform, np.float32) * 2.0).astype(np.float32),
            np.array(color, np.float32))


# --------------------------------------------------------------------------- files
def sample_path(dest: str | Path, synset: str, model_id: str) -> Path:
    """Where TD's fitting script writes (and its loader's glob finds) a shape's sample."""
    return Path(dest) / (synset or NO_SYNSET) / model_id / MESH_DATA / SAMPLE_NAME


def grid_path(dest: str | Path, resolution: int) -> Path:
    """TD's grid file of the finest level: ``tetrahedra/<R>/<R>_tets.npz``."""
    r = int(resolution)
    return Path(dest) / "tetrahedra" / str(r) / f"{r}_tets.npz"


def write_sample(path: str | Path, sdf: np.ndarray, deform: np.ndarray, color: np.ndarray) -> None:
    """``torch.save([sdf, deform, color])`` of float32 CPU tensors, atomically."""
    import torch

    buf = io.BytesIO()
    torch.save([torch.from_numpy(np.ascontiguousarray(a, np.float32)) for a in (sdf, deform, color)],
               buf)
    atomic.write_bytes(path, buf.getvalue())


def _numpy_globals() -> list:
    """What unpickling a plain numpy array needs (TD's own files hold numpy arrays):
    allow-listed for torch.load(weights_only=True), nothing else."""
    kinds = [type(np.dtype(t)) for t in (np.float16, np.float32, np.float64, np.int32, np.int64)]
    return [_reconstruct, np.ndarray, np.dtype, *kinds]


def read_sample(path: str | Path, num_vertices: int | None = None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A TD sample.pth -> (sdf (N,), deform (N, 3), color (N, 3)) float32.

    Loaded with ``weights_only=True`` (tensors, numpy arrays and lists only: a pickle that
    would run code is refused). Raises TDError naming the file for anything else.
    """
    path = Path(path)
    _check_sample_size(path, num_vertices)
    import torch  # after the size check: a refused file never pays torch's start-up

    try:
        with torch.serialization.safe_globals(_numpy_globals()):
            obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure is a bad file
        raise TDError(f"{path}: not a TetraDiffusion sample ({type(exc).__name__})") from None
    if isinstance(obj, dict):
        obj = [obj.get(k) for k in ("sdf", "deform", "color")]
    if not isinstance(obj, (list, tuple)) or len(obj) < 3:
        raise TDError(f"{path}: expected a list [sdf, deform, color], got {type(obj).__name__}")
    arrays = []
    for name, a in zip(("sdf", "deform", "color"), obj[:3]):
        if isinstance(a, torch.Tensor):
            if not a.is_floating_point():
                raise TDError(f"{path}: {name} is a {a.dtype} tensor, not floating point")
            a = a.detach().to("cpu", torch.float32).numpy()   # bfloat16 / float16 too
        if not isinstance(a, np.ndarray) or a.dtype.kind != "f":
            what = a.dtype if isinstance(a, np.ndarray) else type(a).__name__
            raise TDError(f"{path}: {name} is not a float array ({what})")
        arrays.append(np.ascontiguousarray(a, np.float32))
    sdf, deform, color = arrays
    sdf = sdf.reshape(-1)
    n = len(sdf)
    if deform.ndim != 2 or deform.shape[1] < 3 or len(deform) != n or color.shape != (n, 3):
        raise TDError(f"{path}: shapes sdf {sdf.shape}, deform {deform.shape}, color "
                      f"{color.shape} do not agree")
    if num_vertices is not None and n != num_vertices:
        raise TDError(f"{path}: {n} vertices, the grid file has {num_vertices}")
    deform = np.ascontiguousarray(deform[:, :3])      # TD's masked files append a weight column
    for name, a in (("sdf", sdf), ("deform", deform), ("color", color)):
        if not np.isfinite(a).all():
            raise TDError(f"{path}: {name} has non-finite values")
    big = float(np.abs(deform).max()) if len(deform) else 0.0
    if big > MAX_TD_DEFORM:          # before from_td doubles it (3e38 * 2 overflows float32)
        raise TDError(f"{path}: deform reaches {big:.3g}, beyond +-{MAX_TD_DEFORM:g} grid "
                      f"steps (a TD deform is within a few)")
    return sdf, deform, color


#: The largest |deform| (TD units) a sample may hold: far beyond any fit's bound (TD: 0.45-2).
MAX_TD_DEFORM = 1e4
#: What a sample.pth may hold beyond its arrays (pickle, zip records, byte-order file).
SAMPLE_SLACK_BYTES = 1 << 20


def sample_budget(num_vertices: int | None) -> int:
    """The most bytes a sample.pth of N vertices needs uncompressed: sdf, a deform of up to 4
    columns (TD's masked files add a weight) and colour, float64 at worst, plus slack. Without
    N: the grid file cap's."""
    from tetrapipe.pipeline.grid import MAX_GRID_VERTICES

    n = MAX_GRID_VERTICES if num_vertices is None else int(num_vertices)
    return 8 * 8 * n + SAMPLE_SLACK_BYTES


def _check_sample_size(path: Path, num_vertices: int | None) -> None:
    """Refuse (TDError) a sample.pth whose file or zip records declare more bytes than N
    vertices need, read from the zip directory before torch decompresses anything (a 1 MB
    deflated record can declare gigabytes: issue 27, item 2)."""
    budget = sample_budget(num_vertices)
    try:
        size = path.stat().st_size
    except OSError as exc:
        raise TDError(f"{path}: unreadable ({exc.strerror or exc})") from None
    if size > budget:
        raise TDError(f"{path}: {size} bytes, more than a sample of {num_vertices} vertices "
                      f"needs ({budget})")
    if not zipfile.is_zipfile(path):
        return                          # torch's legacy format is stored as is: the size bounds it
    try:
        with zipfile.ZipFile(path) as zf:
            declared = sum(i.file_size for i in zf.infolist())
    except (OSError, zipfile.BadZipFile, zipfile.LargeZipFile) as exc:
        raise TDError(f"{path}: not a TetraDiffusion sample ({type(exc).__name__})") from None
    if declared > budget:
        raise TDError(f"{path}: its zip records declare {declared} bytes uncompressed, more than "
                      f"a sample of {num_vertices} vertices needs ({budget}); refused before "
                      f"decompressing")


def grid_arrays(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """A grid file's (vertices (N, 3) float64 in [0, 1]^3, indices (T, 4) int64) in TD's
    convention: the file's own order and tets, its bounding box mapped onto the unit cube
    (the identity for TD's files)."""
    from tetrapipe.pipeline.grid import MAX_GRID_TETS, MAX_GRID_VERTICES

    atomic.check_npz(path, (MAX_GRID_VERTICES * 3 + MAX_GRID_TETS * 4) * 8 + (1 << 20),
                     "grid arrays")
    with np.load(path, allow_pickle=False) as z:
        v = np.asarray(z["vertices"], np.float64)
        t = np.asarray(z["indices"] if "indices" in z.files else z["tets"], np.int64)
    lo, hi = v.min(axis=0), v.max(axis=0)
    return (v - lo) / (hi - lo), t


#: How far (in cells) a TD grid file's vertex may lie off the 1/R lattice and still match.
TD_LATTICE_TOLERANCE = 0.05


def lattice_permutation(ours: np.ndarray, resolution: int, td_unit: np.ndarray) -> np.ndarray:
    """(N,) int64 `perm` with ``ours[perm[i]]`` at TD vertex i, by exact lattice match.

    ours (N, 3) in [-1, 1] (a generated grid), td_unit (N, 3) in [0, 1] (a TD file). Raises
    TDError when either is off the lattice of spacing 1/R or the vertex sets differ.
    """
    r = int(resolution)

    def keys(u: np.ndarray, what: str, tol: float) -> np.ndarray:
        x = u * r
        k = np.rint(x).astype(np.int64)
        if len(u) and np.abs(x - k).max() > tol:
            raise TDError(f"{what} vertices are not on the R={r} lattice")
        return (k[:, 0] * (r + 1) + k[:, 1]) * (r + 1) + k[:, 2]

    a = keys((np.asarray(ours, np.float64) + 1.0) / 2.0, "the dataset grid's", 1e-4)
    # TD's R=128 file was made with spacing 0.007812, not 1/128: its vertices lie up to 0.012
    # cells off the lattice (Quartet's float32 grid; quartet.TD_SPACING); matched to the
    # nearest lattice point (one to one, checked below)
    b = keys(np.asarray(td_unit, np.float64), "the TD grid file's", TD_LATTICE_TOLERANCE)
    if len(a) != len(b):
        raise TDError(f"the dataset grid has {len(a)} vertices, the TD grid file {len(b)}")
    order = np.argsort(a)
    pos = np.searchsorted(a[order], b).clip(0, len(a) - 1)
    if (len(np.unique(a)) != len(a) or len(np.unique(b)) != len(b)
            or not np.array_equal(a[order][pos], b)):
        raise TDError("the TD grid file's vertices are not the dataset grid's (another lattice "
                      "or axis convention)")
    return order[pos]


# --------------------------------------------------------------------------- names
def check_name(name: str, what: str) -> str:
    """A synset or model id read from a manifest or a source tree: one plain path component
    (no '/', '\\', '..', NUL), else TDError. Keeps a crafted manifest from writing outside."""
    if (not isinstance(name, str) or name in ("", ".", "..") or "/" in name or "\\" in name
            or "\0" in name):
        raise TDError(f"unsafe {what} {name!r} (must be a single path component)")
    return name


def read_splits_csv(path: str | Path) -> dict[str, str]:
    """TD's all.csv -> {modelId: split}."""
    path = Path(path)
    try:
        with path.open(newline="") as f:
            rows = list(csv.DictReader(f))
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise TDError(f"{path}: unreadable split table ({type(exc).__name__})") from None
    if rows and not {"modelId", "split"} <= set(rows[0]):
        raise TDError(f"{path}: a split table needs the columns modelId and split")
    return {r["modelId"]: r["split"] for r in rows}


def write_splits_csv(path: str | Path, rows: list[tuple[str, str, str]]) -> None:
    """rows (synset, model_id, split) -> TD's all.csv (atomic)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(SPLIT_COLUMNS)
    for i, (synset, model_id, split) in enumerate(rows):
        w.writerow([f"{i:06d}", synset, synset, model_id, split])
    atomic.write_bytes(path, buf.getvalue().encode())


# --------------------------------------------------------------------------- TD's all.csv
#: What pandas.read_csv reads as missing by default (pandas' STR_NA_VALUES): a model id among
#: them becomes NaN, and TD's ``assert model_id in splits['modelId'].values`` fails for it.
PANDAS_NA = frozenset({"", "#N/A", "#N/A N/A", "#NA", "-1.#IND", "-1.#QNAN", "-NaN", "-nan",
                       "1.#IND", "1.#QNAN", "<NA>", "N/A", "NA", "NULL", "NaN", "None", "n/a",
                       "nan", "null"})
_PANDAS_NUMBER = re.compile(r"\s*[+-]?((\d+\.?\d*|\.\d+)([eE][+-]?\d+)?|inf|infinity)\s*",
                            re.IGNORECASE)
_PANDAS_BOOL = frozenset({"True", "TRUE", "true", "False", "FALSE", "false"})


def pandas_unreadable_ids(column: list[str], ids: list[str]) -> dict[str, str]:
    """Which of `ids` TD could not find after pandas reads the modelId `column` (all the
    file's values, `ids` among them), with the reason. pandas' C parser reads a column as
    numbers when every value that is not missing looks like a number (and as booleans when
    every one is True/False): then no string is `in` its values. A missing-value word is NaN
    in any column. A number-like id in a column that also holds words stays a string."""
    present = [v for v in column if v not in PANDAS_NA]
    numeric = bool(present) and all(_PANDAS_NUMBER.fullmatch(v) for v in present)
    boolean = bool(present) and all(v in _PANDAS_BOOL for v in present)
    bad = {}
    for v in ids:
        if v in PANDAS_NA:
            bad[v] = "pandas reads it as a missing value (NaN)"
        elif numeric:
            bad[v] = "every modelId in the file looks like a number, so pandas reads the column as numbers"
        elif boolean:
            bad[v] = "every modelId in the file is True/False, so pandas reads the column as booleans"
    return bad


def check_all_csv_ids(path: str | Path, column: list[str], ids: list[str]) -> None:
    """TDError naming the model ids TD's loader would not find in all.csv (`pandas_unreadable_ids`)."""
    bad = pandas_unreadable_ids(column, ids)
    if bad:
        shown = "; ".join(f"'{mf.printable(k)}': {v}" for k, v in list(bad.items())[:5])
        raise TDError(f"{path}: TetraDiffusion reads all.csv with pandas and asserts "
                      f"`model_id in splits['modelId'].values`; it would fail for {len(bad)} "
                      f"model id(s): {shown}{' ...' if len(bad) > 5 else ''}. Rename those "
                      f"shapes (an id with a letter is read as text) or merge into an all.csv "
                      f"that holds other ids")


def non_shapenet_synsets(synsets) -> list[str]:
    """The synset ids among `synsets` that are not ShapeNetCore's 55 (sorted)."""
    from tetrapipe.pipeline.shapenet import SYNSETS

    return sorted({s for s in synsets if s not in SYNSETS})


@dataclass
class CsvMerge:
    """What `plan_all_csv_merge` found: the text to write and the counts."""

    path: Path
    text: str
    appended: list[str] = field(default_factory=list)
    present: list[str] = field(default_factory=list)
    conflicts: list[dict] = field(default_factory=list)

    def to_dict(self) -> dict:
        return {"path": str(self.path), "appended": len(self.appended),
                "already_present": len(self.present), "conflicts": self.conflicts}


def plan_all_csv_merge(path: str | Path, rows: list[tuple[str, str, str]]) -> CsvMerge:
    """rows (synset, model_id, split) appended to an existing TD all.csv (or a new one),
    without duplicates: a model id already in it is left as it is (TD reads the first row of
    a model id); one listed with another split or synset is a `conflict` (reported; the file's
    row stays). The file's own bytes are kept; new rows follow its column order and line ends,
    with ids counting on from its largest numeric id. TDError for an unreadable file, one
    without modelId and split columns, or model ids pandas would not read back (`check_all_csv_ids`).
    Nothing is written."""
    path = Path(path)
    text = ""
    if path.exists():
        if not path.is_file():
            raise TDError(f"{path}: not a file")
        try:
            text = path.read_bytes().decode("utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise TDError(f"{path}: unreadable ({type(exc).__name__})") from None
    elif not path.parent.is_dir():
        raise TDError(f"{path}: its folder {path.parent} does not exist")
    newline = "\r\n" if "\r\n" in text.split("\n", 1)[0] + "\n" else "\n"
    try:
        reader = csv.DictReader(io.StringIO(text, newline=""))
        existing = list(reader)
        header = list(reader.fieldnames or [])
    except csv.Error as exc:
        raise TDError(f"{path}: not a CSV file ({exc})") from None
    if text.strip() and not {"modelId", "split"} <= set(header):
        raise TDError(f"{path}: an all.csv needs the columns modelId and split, it has "
                      f"{', '.join(map(mf.printable, header)) or 'none'}")
    if not header:
        header = list(SPLIT_COLUMNS)
    by_id: dict[str, dict] = {}
    for r in existing:
        by_id.setdefault(r.get("modelId") or "", r)
    ids = [int(r["id"]) for r in existing if (r.get("id") or "").isdigit()]
    next_id = max(ids) + 1 if ids else 0
    plan = CsvMerge(path=path, text=text)
    out = io.StringIO()
    w = csv.writer(out, lineterminator=newline)
    if not text.strip():
        w.writerow(header)
    elif not text.endswith(("\n", "\r")):
        out.write(newline)
    for synset, model_id, split in rows:
        old = by_id.get(model_id)
        if old is not None:
            if old.get("split") != split or ("synsetId" in old and old.get("synsetId") != synset):
                plan.conflicts.append({"modelId": model_id, "file": {"synsetId": old.get("synsetId"),
                                       "split": old.get("split")},
                                       "export": {"synsetId": synset, "split": split}})
            else:
                plan.present.append(model_id)
            continue
        vals = {"id": f"{next_id:06d}", "synsetId": synset, "subSynsetId": synset,
                "modelId": model_id, "split": split}
        next_id += 1
        w.writerow([vals.get(c, "") for c in header])
        by_id[model_id] = vals
        plan.appended.append(model_id)
    column = [r.get("modelId") or "" for r in existing] + plan.appended
    check_all_csv_ids(path, column, [m for _, m, _ in rows])
    plan.text = (text if text.strip() else "") + out.getvalue()
    return plan


# --------------------------------------------------------------------------- TD's hierarchy
#: TD's cube_range at R=128 (its config/config.yaml) as fractions of R, coarse -> fine.
TD_LEVEL_FRACTIONS = (0.25, 0.375, 0.5, 0.75, 1.0)
#: The coarsest level of a written hierarchy (R=8: 120 vertices, more than a 16-NN table needs).
MIN_LEVEL = 8
#: The config snippet for TD's config/path.yaml that `export --with-hierarchy` writes.
PATH_YAML = "td_path.yaml"
#: TD's network lists, one entry per level (fine -> coarse), from its config.yaml.
TD_NETWORK_LISTS = {
    "GC": [True, True, True, True, True], "num_blocks": [2, 2, 2, 2, 2],
    "channel_multiplier": [1, 1, 1, 4, 8], "dropout": [0.0, 0.0, 0.0, 0.1, 0.1],
    "downsample": [True, True, True, True, False], "upsample": [False, True, True, True, True],
    "attentions": [False, False, False, False, True],
    "linear_attentions": [True, True, True, True, False],
}


def td_cube_range(resolution: int) -> list[int]:
    """The cube_range (coarse -> fine) written for a dataset of resolution R: TD's
    [32, 48, 64, 96, 128] at R=128, i.e. R x (1/4, 3/8, 1/2, 3/4, 1); at another R the same
    ratios rounded to the nearest multiple of 4 (the A15 period, which grids need), keeping
    levels >= MIN_LEVEL and strictly increasing: R=32 -> [8, 12, 16, 24, 32], 48 -> [12, 16,
    24, 36, 48], 64 -> [16, 24, 32, 48, 64], 16 -> [8, 12, 16] (3 levels)."""
    r = int(resolution)
    if r < MIN_LEVEL or r % 4:
        raise TDError(f"resolution {r}: TD's hierarchy needs a multiple of 4, at least {MIN_LEVEL}")
    levels: list[int] = []
    for f in TD_LEVEL_FRACTIONS:
        lv = r if f == 1.0 else 4 * int(round(r * f / 4))
        if lv >= MIN_LEVEL and (not levels or lv > levels[-1]):
            levels.append(lv)
    return levels


def check_cube_range(levels, resolution: int) -> list[int]:
    """A given cube_range: strictly increasing multiples of 4, >= MIN_LEVEL, ending at R
    (TD's last level is its grid_res), else TDError."""
    try:
        lv = [int(x) for x in levels]
    except (TypeError, ValueError):
        raise TDError(f"cube_range {levels!r}: not a list of integers") from None
    r = int(resolution)
    if not lv or lv[-1] != r:
        raise TDError(f"cube_range {lv} must end at the dataset's resolution {r}")
    if any(a >= b for a, b in zip(lv, lv[1:])):
        raise TDError(f"cube_range {lv} must be strictly increasing")
    bad = [x for x in lv if x % 4 or x < MIN_LEVEL]
    if bad:
        raise TDError(f"cube_range {lv}: {bad} are not multiples of 4 of at least {MIN_LEVEL}")
    return lv


#: TD's config/path.yaml `dataset` block (its repository's values), which the snippet keeps
#: but for the keys an export decides (cube_range, grid_res, shapenet_ids, train_split).
TD_DATASET_DEFAULTS = {"sdf_masking_value": 1.0, "deform_masking_value": 0.0, "training": True,
                       "num_samples": 1000000, "mask_data": True, "color": True,
                       "grid_pruning": True, "mask_lossy": True, "threshold": 0}


def path_yaml(resolution: int, levels, data_path: str | Path, shapenet_ids, train_split: bool) -> str:
    """A whole config/path.yaml for TD (main.py merges it over config/config.yaml; TD's own
    path.yaml holds data_path, results_folder and the whole `dataset` block, so this one does
    too, with TD's values for the keys an export does not decide). With other than 5 levels it
    also gives TD's network lists at that length (TD's finest entries plus its bottleneck one):
    TD indexes them per level."""
    lv = [int(x) for x in levels]
    lines = ["# TetraDiffusion config/path.yaml, written by `tetrapipe export --with-hierarchy`",
             f"data_path: {json.dumps(str(Path(data_path).resolve()))}",
             f"results_folder: {json.dumps(f'results/tetrapipe_{int(resolution)}')}"
             "   # main.py --name overrides it",
             "dataset:",
             f"  cube_range: {json.dumps(lv)}",
             f"  grid_res: {int(resolution)}",
             f"  shapenet_ids: {json.dumps(sorted(shapenet_ids))}",
             f"  train_split: {json.dumps(bool(train_split))}"
             + ("   # statistics and training from the train split only" if train_split else ""),
             *(f"  {k}: {json.dumps(v)}" for k, v in TD_DATASET_DEFAULTS.items())]
    if len(lv) != len(TD_LEVEL_FRACTIONS):
        k = len(lv)
        lines.append(f"network:   # {k} levels: one entry per level, fine -> coarse")
        for name, full in TD_NETWORK_LISTS.items():
            vals = [False] + full[1:k] if name == "upsample" else full[:k - 1] + full[-1:]
            lines.append(f"  {name}: {json.dumps(vals)}")
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------- import
@dataclass
class ImportSummary:
    """What `import_td` did: counts, the per-shape failures, where it wrote."""

    out: str
    grid_hash: str
    num_vertices: int
    imported: int = 0
    failed: int = 0
    scored: int = 0
    failures: list[dict] = field(default_factory=list)

    def to_dict(self) -> dict:
        return dict(self.__dict__)


def find_samples(src: str | Path) -> list[tuple[str, str, Path]]:
    """TD's glob ``<src>/*/*/*/sample.pth`` -> sorted (synset, model_id, path)."""
    src = Path(src)
    out = []
    for p in sorted(src.glob(f"*/*/*/{SAMPLE_NAME}")):
        out.append((p.parts[-4], p.parts[-3], p))
    return out


def _mesh_of(grid: TetGrid, sdf: np.ndarray, deform: np.ndarray, color: np.ndarray):
    """The record's mesh as TD extracts it: marched on sign(sdf) at the deformed grid
    (vertices at the crossing edges' midpoints), colours interpolated alike."""
    import torch

    from tetrapipe.pipeline.marching import marching_tets

    v = torch.from_numpy(grid.vertices + deform * np.float32(grid.spacing))
    s = torch.from_numpy(np.where(sdf < 0, -1.0, 1.0).astype(np.float32))
    with torch.no_grad():
        mv, mf_, mc = marching_tets(v, grid.tets, s, torch.from_numpy(color))
    return mv.numpy(), mf_.numpy(), mc.numpy()


def _source_meshes(meshes: str | Path | None) -> dict[tuple[str, str], Path]:
    if meshes is None:
        return {}
    return {(r.synset or NO_SYNSET, r.model_id): r.path for r in discover(meshes)
            if r.path is not None}


def import_name(name: str) -> str:
    """A synset or model id read from a TD tree, as the build's ids are made
    (`shapenet.safe_id`); a name that had to change gets the stable suffix
    `-<sha256(name)[:8]>` (so `a b` and `a_b` never share a record). Raises TDError for a
    reserved name (consolidated, .work, tetrahedra, mesh_data) or one no id can stand for."""
    if not isinstance(name, str) or name in ("", ".", ".."):
        raise TDError(f"unsafe name '{mf.printable(name)}'")
    safe = safe_id(name)
    if safe != name:
        safe = f"{safe}-{name_hash(name)}"
    if safe in mf.RESERVED_NAMES or name in mf.RESERVED_NAMES:
        raise TDError(f"reserved name '{mf.printable(name)}' (tetrapipe uses "
                      f"{', '.join(sorted(mf.RESERVED_NAMES))} itself)")
    return safe


def _check_import_out(out: Path, ghash: str, force: bool) -> None:
    """Import writes build.json, grid.npz and the manifest of OUT: refuse (TDError) an OUT that
    holds another build (not an import, or another grid), or other files and no build.json,
    unless `force` (issue 27, item 6)."""
    try:
        mf.check_out_folder(out, force)
    except ValueError as exc:
        raise TDError(str(exc)) from None
    info = mf.read_build_info(out)
    if force or info is None:
        return
    if info.get("preset") != "import-td" or not str(info.get("config_hash")).startswith(
            IMPORT_CONFIG_PREFIX):          # an older import's version is an import too
        raise TDError(f"{out} holds a build of preset {mf.printable(info.get('preset'))}, not an "
                      f"import: importing would replace its build.json, grid.npz and manifest "
                      f"(use another OUT, or --force)")
    if info.get("grid_hash") != ghash:
        raise TDError(f"{out} holds an import on another grid ({str(info.get('grid_hash'))[:12]}, "
                      f"this grid file's is {ghash[:12]}): use another OUT, or --force")


def import_td(src: str | Path, out: str | Path, grid_file: str | Path,
              meshes: str | Path | None = None, n_samples: int = 100_000, *,
              force: bool = False, progress=None, grid: TetGrid | None = None) -> ImportSummary:
    """Read a TD-fitted dataset (``SRC/<synset>/<model_id>/*/sample.pth``, optional
    ``SRC/all.csv``) into tetrapipe records in OUT, on the grid file TD fitted on.

    Each record: sample.npz (deform * 2, TD's colour as it is, so a re-export is
    bit-identical), mesh.ply (TD's extraction), meta.json
    with ``imported`` (format, source file and sha256, and the TD names when they had to
    change). With `meshes` (a source tree, e.g.
    ShapeNet) each record is scored against its source mesh normalised as tetrapipe's
    ingest does (surface metrics); otherwise its metrics say ``{"status": "imported"}`` and
    the quality gate is off. One bad file or name never stops the others (failure.json,
    reason ``unreadable``, ``bad_name``, ``outside_source``). Writes OUT/grid.npz, build.json
    and the manifest, so status, consolidate, train and export work on OUT, holding OUT's
    build lock (BuildLocked, a TDError here, while a build or another writer runs). progress:
    a callable ``(done, total)`` per sample file. OUT must
    be new, empty, or an earlier import on the same grid (`force`: any). Names are made ids
    as the build makes them (`import_name`). grid: `grid_file` already loaded and checked
    (load_grid), e.g. by a caller that refuses a bad grid before importing torch. Returns an
    ImportSummary.
    """
    src, out = Path(src), Path(out)
    if not src.is_dir():
        raise TDError(f"{src}: not a folder")
    grid_file = Path(grid_file)
    try:
        grid = grid if grid is not None else load_grid(grid_file)
    except ValueError as exc:
        raise TDError(str(exc)) from None
    samples = find_samples(src)
    if not samples:
        raise TDError(f"{src}: no <synset>/<model_id>/*/{SAMPLE_NAME} files")
    splits = read_splits_csv(src / SPLITS_NAME) if (src / SPLITS_NAME).is_file() else {}
    sources = _source_meshes(meshes)
    ghash = grid.hash               # once: TetGrid.hash hashes the arrays on every access
    _check_import_out(out, ghash, force)
    out.mkdir(parents=True, exist_ok=True)
    try:
        lock = BuildLock(out, command=f"tetrapipe import {src} {out}").acquire()
    except BuildLocked as exc:
        raise TDError(str(exc)) from None
    try:
        _check_import_out(out, ghash, force)          # again, now that nobody else writes
        return _import_locked(src, out, grid_file, grid, ghash, samples, splits, sources,
                              meshes, n_samples, progress)
    finally:
        lock.release()


def _import_locked(src, out, grid_file, grid, ghash, samples, splits, sources, meshes,
                   n_samples, progress=None) -> ImportSummary:
    copy_grid_file(grid_file, out)
    gdoc = {**grid_meta(grid), "file": "grid.npz", "origin": str(grid_file.resolve())}
    summary = ImportSummary(out=str(out), grid_hash=ghash, num_vertices=grid.num_vertices)
    states = []
    gate = _gate(bool(sources))
    src_real = os.path.realpath(src)
    seen: dict[tuple[str, str], str] = {}
    for done, (synset_td, model_td, path) in enumerate(samples):
        if progress is not None:
            progress(done, len(samples))
        names = _record_names(synset_td, model_td, path, seen, summary)
        if names is None:
            continue
        synset, model_id = names
        folder = mf.record_folder(out, synset, model_id)
        split = splits.get(model_td, "train")
        try:
            split = _check_sample(src, src_real, path, model_td, split)
            _import_sample(folder, path, (synset_td, model_td), names, grid, ghash, gdoc,
                           sources, n_samples, summary)
        except Exception as exc:  # noqa: BLE001 - one bad file never stops the import
            reason = _import_failed(folder, names, path, ghash, exc, summary)
            split = "train" if reason == "bad_name" else split
        try:
            split = mf.check_split(split, td=True)
        except ValueError:
            split = "train"
        states.append(mf.classify(out, synset, model_id, str(path.resolve()),
                                  config_hash=IMPORT_CONFIG_HASH, grid_hash=ghash,
                                  num_vertices=grid.num_vertices, gate=gate,
                                  split=split))
    if progress is not None:
        progress(len(samples), len(samples))
    mf.rebuild_manifest(out, states, config_hash=IMPORT_CONFIG_HASH, grid_hash=ghash,
                        num_vertices=grid.num_vertices, gate=gate)
    mf.write_build_info(out, {
        "source": str(src.resolve()), "out": str(out.resolve()), "preset": "import-td",
        "imported": {"format": "td", "meshes": None if meshes is None else str(meshes)},
        "resolution": grid.resolution, "config": {"preset": "import-td"},
        "config_hash": IMPORT_CONFIG_HASH, "grid_hash": ghash, "grid": gdoc,
        "num_vertices": grid.num_vertices, "quality": gate.to_dict(), "state": "completed",
        "finished_at": mf.now_iso(), "summary": {k: v for k, v in summary.to_dict().items()
                                                 if k != "failures"}})
    return summary


def _record_names(synset_td: str, model_td: str, path: Path, seen: dict,
                  summary: ImportSummary) -> tuple[str, str] | None:
    """(synset, model id) of the record a TD sample becomes, or None (counted as a failure
    in `summary`) for a bad name or one an earlier sample already made."""
    try:
        synset, model_id = import_name(synset_td), import_name(model_td)
    except TDError as exc:      # no folder to write a failure.json into: reported only
        summary.failed += 1
        summary.failures.append({"synset": mf.printable(synset_td),
                                 "model_id": mf.printable(model_td), "reason": "bad_name",
                                 "message": f"{path}: {exc}"})
        return None
    if (synset, model_id) in seen:      # <synset>/<model>/a/ and .../b/: the first wins
        summary.failed += 1
        summary.failures.append({"synset": synset, "model_id": model_id, "reason": "bad_name",
                                 "message": f"{path}: names the record {synset}/{model_id} "
                                            f"that {seen[(synset, model_id)]} made"})
        return None
    seen[(synset, model_id)] = str(path)
    return synset, model_id


def _check_sample(src: Path, src_real: str, path: Path, model_td: str, split) -> str:
    """The sample's checked split; TDError (with `reason`) for a sample file outside SRC
    (outside_source) or a split all.csv gives that is no valid name (bad_name)."""
    real = os.path.realpath(path)
    if os.path.commonpath([src_real, real]) != src_real:
        err = TDError(f"{path}: a symlink to outside {src} (its real path is {real}); "
                      f"not read")
        err.reason = "outside_source"
        raise err
    try:
        return mf.check_split(split or "train", td=True)
    except ValueError as exc:
        err = TDError(f"{src / SPLITS_NAME}: {model_td}'s {exc}")
        err.reason = "bad_name"
        raise err from None


def _import_sample(folder: Path, path: Path, td_names: tuple[str, str], names: tuple[str, str],
                   grid: TetGrid, ghash: str, gdoc: dict, sources: dict, n_samples: int,
                   summary: ImportSummary) -> None:
    """One TD sample -> a record in `folder` (sample.npz, mesh.ply, meta.json), scored
    against its source mesh when `sources` has it. The mesh, metric and torch code load
    here, once a sample is read: a tree of refused files (a deflate bomb) is done in the
    start-up of a numpy process (issue 27's bound: 2 s, 300 MB)."""
    sha = mf.hash_file(path)
    sdf_td, deform_td, color_td = read_sample(path, grid.num_vertices)
    from tetrapipe.pipeline.ingest import load_shape
    from tetrapipe.pipeline.surface_metrics import METRICS_VERSION, surface_metrics

    sdf, deform, color = from_td(sdf_td, deform_td, color_td)
    mv, mfaces, mc = _mesh_of(grid, sdf, deform, color)
    metrics: dict = {"status": "imported"}
    mesh_src = sources.get(td_names, sources.get(names))
    if mesh_src is not None:
        shape = load_shape(mesh_src)
        metrics = surface_metrics(mv, mfaces, shape.vertices, shape.faces, grid.spacing,
                                  n_samples=n_samples, path=mesh_src)
        summary.scored += 1
    hashes = {str(path.resolve()): sha}
    imported = {"format": "td", "source": str(path.resolve()), "sha256": sha,
                "scored_against": None if mesh_src is None else str(mesh_src)}
    if td_names != names:
        imported["td_names"] = {"synset": td_names[0], "model_id": td_names[1]}
    meta = {"source": str(path.resolve()), "source_files": hashes, "grid": gdoc,
            "config": {"preset": "import-td"}, "config_hash": IMPORT_CONFIG_HASH,
            "key": store.record_key(hashes, IMPORT_CONFIG_HASH, ghash),
            "metrics": metrics, "metrics_version": METRICS_VERSION,
            "imported": imported,
            "warnings": [], "timings": {},
            "mesh": {"vertices": int(len(mv)), "faces": int(len(mfaces))}}
    store.write_record(folder, sdf=sdf, deform=deform, color=color, meta=meta,
                       mesh=(mv, mfaces, mc))
    mf.clear_failure(folder)
    summary.imported += 1


def _import_failed(folder: Path, names: tuple[str, str], path: Path, ghash: str,
                   exc: Exception, summary: ImportSummary) -> str:
    """Record a sample that could not be imported (failure.json, `summary`); its reason."""
    synset, model_id = names
    reason = getattr(exc, "reason", "unreadable")
    msg = str(exc) if isinstance(exc, (TDError, ValueError)) else type(exc).__name__
    mf.write_failure(folder, synset=synset, model_id=model_id, reason=reason,
                     message=msg, source=str(path), config_hash=IMPORT_CONFIG_HASH,
                     grid_hash=ghash)
    summary.failed += 1
    summary.failures.append({"synset": synset, "model_id": model_id, "reason": reason,
                             "message": msg})
    return reason


def _gate(scored: bool) -> mf.QualityGate:
    """Scored imports keep the default thresholds; unscored ones have nothing to gate."""
    return mf.QualityGate() if scored else mf.QualityGate(minimum={}, maximum={})


__all__ = ["PANDAS_NA", "PATH_YAML", "CsvMerge", "check_all_csv_ids", "check_cube_range",
           "non_shapenet_synsets", "pandas_unreadable_ids", "path_yaml", "plan_all_csv_merge",
           "td_cube_range", "IMPORT_CONFIG_HASH", "IMPORT_CONFIG_PREFIX", "import_name", "sample_budget", "ImportSummary", "TDError", "check_name", "find_samples",
           "from_td", "grid_arrays", "grid_path", "import_td", "lattice_permutation",
           "linear_to_srgb", "read_sample", "read_splits_csv", "sample_path", "srgb_to_linear",
           "to_td", "write_sample", "write_splits_csv"]

