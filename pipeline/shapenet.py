"""Find the shapes of a source tree: ShapeNetCore v2 / v1 layouts or plain folders of meshes.

Layouts recognised while walking the tree (os.scandir, one visit per folder):
- v2: `<synset>/<model>/models/model_normalized.obj` (textures in `<model>/images/`),
- v1: `<synset>/<model>/model.obj`,
- anything else: every OBJ/GLB/GLTF/PLY/OFF/STL file is a shape; its synset is its folder
  relative to the root ("" at the top), its model id the file stem made filesystem-safe and
  unique within the synset.
Every sub-folder of an 8-digit synset folder is a model folder, so one without its mesh still
yields a record (path None) that fails later with reason `missing_mesh` (see `tetrapipe.pipeline.ingest.load_record`).

Symlinks: real paths are resolved, and an entry (file or folder) whose real path lies outside
the root yields a record that fails with reason `outside_source`; nothing behind it is listed,
stat'ed or opened. `follow_symlinks=True` lifts that (pseudo file systems such as /proc are
still never walked). A mesh name that is not a regular file (a FIFO, a link to /dev/zero)
yields a record that fails with `not_a_file`. Such refused records have `path` None, so no
later step opens or hashes them; `problem` holds the reason.
"""
from __future__ import annotations

import copy
import csv
import hashlib
import io
import logging
import os
import re
import stat
from dataclasses import dataclass
from pathlib import Path

from tetrapipe.pipeline.formats import is_mesh_name as _is_mesh
from tetrapipe.pipeline.manifest import check_split, shape_key
from tetrapipe.pipeline.store import NotRegularFile, file_kind, read_regular

log = logging.getLogger(__name__)

#: ShapeNetCore v2's 55 categories: synset id -> short name.
SYNSETS: dict[str, str] = {
    "02691156": "airplane", "02747177": "trash bin", "02773838": "bag", "02801938": "basket",
    "02808440": "bathtub", "02818832": "bed", "02828884": "bench", "02843684": "birdhouse",
    "02871439": "bookshelf", "02876657": "bottle", "02880940": "bowl", "02924116": "bus",
    "02933112": "cabinet", "02942699": "camera", "02946921": "can", "02954340": "cap",
    "02958343": "car", "02992529": "cellphone", "03001627": "chair", "03046257": "clock",
    "03085013": "keyboard", "03207941": "dishwasher", "03211117": "display",
    "03261776": "earphone", "03325088": "faucet", "03337140": "file cabinet",
    "03467517": "guitar", "03513137": "helmet", "03593526": "jar", "03624134": "knife",
    "03636649": "lamp", "03642806": "laptop", "03691459": "loudspeaker", "03710193": "mailbox",
    "03759954": "microphone", "03761084": "microwave", "03790512": "motorbike",
    "03797390": "mug", "03928116": "piano", "03938244": "pillow", "03948459": "pistol",
    "03991062": "flowerpot", "04004475": "printer", "04074963": "remote", "04090263": "rifle",
    "04099429": "rocket", "04225987": "skateboard", "04256520": "sofa", "04330267": "stove",
    "04379243": "table", "04401088": "telephone", "04460130": "tower", "04468005": "train",
    "04530566": "watercraft", "04554684": "washer",
}

#: other names seen in papers and loaders for the same synsets
ALIASES: dict[str, str] = {
    "plane": "02691156", "aeroplane": "02691156", "ashcan": "02747177", "trashcan": "02747177",
    "trash can": "02747177", "monitor": "03211117", "motorcycle": "03790512",
    "speaker": "03691459", "pot": "03991062", "vessel": "04530566", "boat": "04530566",
    "ship": "04530566", "cellular telephone": "02992529", "mobile phone": "02992529",
    "microwaves": "03761084", "remote control": "04074963", "tin can": "02946921",
    "file": "03337140", "bookcase": "02871439", "couch": "04256520",
}

_SYNSET_ID = re.compile(r"^\d{8}$")
_UNSAFE = re.compile(r"[^A-Za-z0-9._-]+")


def _norm_name(name: str) -> str:
    return re.sub(r"[\s_\-]+", "", name.lower())


_BY_NAME = {_norm_name(n): s for s, n in SYNSETS.items()}
_BY_NAME.update({_norm_name(n): s for n, s in ALIASES.items()})


def synset_id(name_or_id: str) -> str | None:
    """'chair' / '03001627' / 'motorcycle' -> '03001627'; None when neither id nor known name."""
    s = str(name_or_id).strip()
    if _SYNSET_ID.match(s):
        return s
    if s.isdigit() and len(s) < 8:  # a CSV round trip through a spreadsheet drops the 0
        return s.zfill(8)
    return _BY_NAME.get(_norm_name(s))


def safe_id(name: str) -> str:
    """A file stem -> a filesystem-safe id: [A-Za-z0-9._-], no leading/trailing '.', '_' or
    '-' (so never '.' or '..'), and never empty."""
    out = _UNSAFE.sub("_", name).strip("._-")
    return out if re.search(r"[A-Za-z0-9]", out) else "model"


def name_hash(name: str) -> str:
    """8 hex digits of sha256(name): the stable suffix of an id whose name had to change."""
    return hashlib.sha256(name.encode("utf-8", "surrogateescape")).hexdigest()[:8]


def _assign_ids(raw: list[tuple]) -> list[str]:
    """Unique ids per synset for `raw` (discover's rows, sorted), stable when names are added:
    a name safe as it is keeps it (names that did not change are settled first, so adding
    `a:b` can never take `a_b`'s id); a same-stem twin of another extension gets
    `<stem>-<ext>`, then `-2`, `-3` in sort order as before; a name that had to change gets
    its safe form when nothing else claims it, else `<safe>-<sha256(name)[:8]>`, which
    depends on that name alone, never on sort order (issue 27, item 13)."""
    ids: list[str | None] = [None] * len(raw)
    taken: set[tuple[str, str]] = set()
    changed = [i for i, r in enumerate(raw) if safe_id(r[1]) != r[1]]
    claims: dict[tuple[str, str], int] = {}
    for i in changed:
        k = (raw[i][0], safe_id(raw[i][1]))
        claims[k] = claims.get(k, 0) + 1
    unchanged_ids = {(r[0], r[1]) for r in raw if safe_id(r[1]) == r[1]}
    changed_set = set(changed)
    for i, (synset, stem, _, path, folder, bad) in enumerate(raw):
        if i in changed_set:
            continue
        mid = stem
        named = path if path is not None else (bad[2] if bad and folder is None else None)
        suffix = os.path.splitext(os.fspath(named))[1] if named is not None else ""
        if (synset, mid) in taken and suffix:
            alt = safe_id(f"{stem}-{suffix.lstrip('.').lower()}")
            mid = alt if (synset, alt) not in taken else mid
        base, n = mid, 2
        while (synset, mid) in taken:
            mid, n = f"{base}-{n}", n + 1
        taken.add((synset, mid))
        ids[i] = mid
    for i in changed:
        synset, stem = raw[i][0], raw[i][1]
        mid = safe_id(stem)
        if claims[(synset, mid)] > 1 or (synset, mid) in unchanged_ids or (synset, mid) in taken:
            mid = f"{mid}-{name_hash(stem)}"
        base, n = mid, 2
        while (synset, mid) in taken:       # a hash collision of two changed names
            mid, n = f"{base}-{n}", n + 1
        taken.add((synset, mid))
        ids[i] = mid
    return ids


class _LazyPath:
    """A dataclass field holding a Path that may be given as a (normalised) str and becomes a
    Path on first read: discovery at 50,000 shapes made 100,000 Path objects (0.44 s of a
    1.0 s walk) that a status never reads as paths (`ShapeRecord.mesh_text`)."""

    _REQUIRED = object()

    def __init__(self, default=_REQUIRED):
        self.default = default

    def __set_name__(self, owner, name):
        self.slot = "_" + name

    def __get__(self, obj, owner=None):
        if obj is None:                  # the dataclass asks for the field's default
            if self.default is _LazyPath._REQUIRED:
                raise AttributeError(self.slot)      # none: the field stays required
            return self.default
        v = obj.__dict__[self.slot]
        if isinstance(v, str):
            v = obj.__dict__[self.slot] = Path(v)
        return v

    def __set__(self, obj, value):
        obj.__dict__[self.slot] = value


@dataclass(frozen=True)
class ShapeRecord:
    """One shape of a source tree."""

    synset: str                  # synset id, or the relative folder for plain trees ("" top)
    synset_name: str             # table name for known synsets, else the folder name
    model_id: str                # filesystem-safe, unique within the synset
    path: Path | None = _LazyPath()   # the mesh file; None when the model folder lacks it
    split: str | None            # train / val / test from the split CSV, if given
    root: Path                   # the tree discover() walked
    folder: Path | None = _LazyPath(default=None)   # the model folder (v1/v2 layouts)
    problem: str | None = None   # why discovery refused it (outside_source, not_a_file)
    problem_path: Path | None = None  # the refused entry (path is None then)
    follow_symlinks: bool = False     # discover(follow_symlinks=...): load_record re-checks

    @property
    def mesh_text(self) -> str | None:
        """`path` as a str, without making the Path (what a status hashes and compares)."""
        v = self.__dict__["_path"]
        return v if v is None or isinstance(v, str) else str(v)

    @property
    def key(self) -> str:
        """Dataset layout key (tetrapipe.pipeline.manifest.shape_key)."""
        return shape_key(self.synset, self.model_id)

    def to_dict(self) -> dict:
        return {"synset": self.synset, "synset_name": self.synset_name,
                "model_id": self.model_id, "path": None if self.path is None else str(self.path),
                "split": self.split, "root": str(self.root),
                "folder": None if self.folder is None else str(self.folder),
                "problem": self.problem,
                "problem_path": None if self.problem_path is None else str(self.problem_path),
                "follow_symlinks": self.follow_symlinks}

    @classmethod
    def from_dict(cls, d: dict) -> "ShapeRecord":
        return cls(d["synset"], d["synset_name"], d["model_id"],
                   None if d.get("path") is None else Path(d["path"]), d.get("split"),
                   Path(d["root"]), None if d.get("folder") is None else Path(d["folder"]),
                   d.get("problem"),
                   None if d.get("problem_path") is None else Path(d["problem_path"]),
                   bool(d.get("follow_symlinks", False)))


def _exists(p: str | Path) -> bool:
    """Whether a name exists at all (a dangling link counts); never raises."""
    try:
        os.lstat(p)
        return True
    except OSError:
        return False


def _is_dir(p: str | Path) -> bool:
    try:
        return stat.S_ISDIR(os.stat(p).st_mode)
    except OSError:
        return False


def _model_mesh(folder: Path) -> Path | None:
    """The mesh of a ShapeNet model folder: v2, then v1, then any single-folder fallback.

    Any non-folder entry of the canonical names counts (a FIFO there must fail `not_a_file`,
    not `missing_mesh`); in the fallback, regular files win over special ones."""
    base = os.fspath(folder)
    for rel in ("models/model_normalized.obj", "model.obj"):
        p = os.path.join(base, rel)          # strings: pathlib costs more than the stats here
        if _exists(p) and not _is_dir(p):
            return folder / rel
    for sub in (folder / "models", folder):
        if not _is_dir(sub):
            continue
        regular, special = [], []
        try:
            with os.scandir(sub) as it:
                for e in it:
                    if not _is_mesh(e.name):
                        continue
                    try:
                        if e.is_file():
                            regular.append(e.name)
                        elif not e.is_dir():
                            special.append(e.name)
                    except OSError:
                        special.append(e.name)
        except OSError:
            continue
        meshes = sorted(regular) or sorted(special)
        if meshes:
            return sub / meshes[0]
    return None


def _clean_v2_mesh(folder: str) -> str | None:
    """The v2 mesh of a model folder that was reached from the root through no symlink, when
    its `models` entry is a folder and the mesh a regular file, neither of them a link: such
    a mesh is what `_model_mesh` finds and `mesh_refusal` passes (its real path is under the
    root's, and it is a regular file), known from two lstat calls. None: anything else, for
    the general path to decide (discovery at 50,000 shapes: 2 syscalls a model instead of 7)."""
    models = folder + os.sep + "models"
    try:
        if not stat.S_ISDIR(os.lstat(models).st_mode):
            return None
        mesh = models + os.sep + "model_normalized.obj"
        if stat.S_ISREG(os.lstat(mesh).st_mode):
            return mesh
    except OSError:
        pass
    return None


def _looks_like_model(folder: Path) -> bool:
    """A v2 or v1 model folder outside an 8-digit synset folder (which needs no such test)."""
    return any(_exists(folder / rel) and not _is_dir(folder / rel)
               for rel in ("models/model_normalized.obj", "model.obj"))


#: never walked, even with follow_symlinks=True
_PSEUDO_FS = ("/proc", "/sys", "/dev")


def _within(real: str, top: str) -> bool:
    return real == top or real.startswith(top.rstrip(os.sep) + os.sep)


def _no_links_below(p: Path, root: Path | None) -> bool:
    """True when `p` lies lexically under `root` and no component from below `root` down to
    `p` is a symlink: then its real path is realpath(root)/<the same relative path>. A few
    lstat calls instead of realpath's one per component from / (discovery at 50k shapes)."""
    if root is None:
        return False
    # on strings: pathlib's relative_to and joins cost 4x the lstat calls themselves
    ps, top = os.fspath(p), os.fspath(root).rstrip(os.sep)
    if ps.rstrip(os.sep) == top:
        return True
    if not ps.startswith(top + os.sep):
        return False
    q = top
    for part in ps[len(top) + 1:].split(os.sep):
        if part in ("..", ".", ""):
            return False
        q = q + os.sep + part
        if os.path.islink(q):
            return False
    return True


def _escapes(p: Path, root_real: str, follow: bool, root: Path | None = None) -> bool:
    """Whether `p` must not be used: its real path is outside the root (unless `follow`), or
    inside a pseudo file system (always, unless the root itself is there)."""
    if _no_links_below(p, root):
        real = root_real                   # same top folder: only the root's check matters
    else:
        real = os.path.realpath(p)
    if any(_within(real, fs) and not _within(root_real, fs) for fs in _PSEUDO_FS):
        return True
    return not follow and not _within(real, root_real)


def _walk(root: Path, follow_symlinks: bool = False):
    """Yield ('model', synset, model_folder, clean), ('file', synset, path, clean) and
    ('outside', synset, entry, None) items; clean: the item's path as a str when no component
    below the root down to it is a symlink, else None. A model folder in a synset folder
    comes as (.., None, clean) when clean is given: its Path is made only when needed.

    The synset of a model folder is its parent's name when that is an 8-digit id, else the
    parent's path relative to the root; plain files get their folder's relative path. Each
    folder is listed once (symlink loops are skipped); hidden entries are ignored. An entry
    that is a symlink whose real path is outside the root is yielded as 'outside' and not
    looked into, unless follow_symlinks.
    """
    root_real = os.path.realpath(root)
    seen: set[tuple[int, int]] = set()
    top = root.name if _SYNSET_ID.match(root.name) else ""
    stack = [(root, top, True)]
    while stack:
        folder, rel, clean = stack.pop()
        try:
            st = folder.stat()
            if (st.st_dev, st.st_ino) in seen:
                continue
            seen.add((st.st_dev, st.st_ino))
            with os.scandir(folder) as it:
                entries = sorted(it, key=lambda e: e.name)
        except OSError:
            continue
        synset_folder = bool(_SYNSET_ID.match(folder.name))
        # entries' paths as normalised strs, equal to str(Path(...)) (scandir's e.path of
        # "." is "./name"); a model folder in a synset folder gets no Path object here
        fs = str(folder)
        prefix = "" if fs == "." else fs if fs.endswith(os.sep) else fs + os.sep
        for e in entries:
            if e.name.startswith("."):
                continue
            try:
                link = e.is_symlink()
                if link and _escapes(lp := Path(e.path), root_real, follow_symlinks):
                    if _is_mesh(e.name) or _is_dir(lp):
                        yield ("outside", folder.name if synset_folder else rel, lp, None)
                    continue
                is_dir = e.is_dir()
            except OSError:
                continue
            below = prefix + e.name if clean and not link else None
            if is_dir and synset_folder:
                yield ("model", folder.name, None if below else Path(e.path), below)
                continue
            p = Path(e.path)
            if is_dir and _looks_like_model(p):
                yield ("model", rel, p, below)
            elif is_dir:
                stack.append((p, f"{rel}/{e.name}" if rel else e.name, below is not None))
            elif _is_mesh(e.name):
                yield ("file", rel, p, below)


def mesh_refusal(p: Path | None, root_real: str, follow: bool,
             root: Path | None = None) -> tuple[str, str] | None:
    """(reason, detail) when the mesh path `p` must not be opened, else None."""
    if p is None:
        return None
    try:
        if _escapes(p, root_real, follow, root):
            return "outside_source", "its real path lies outside the source tree (a symlink)"
        st = os.stat(p)
    except FileNotFoundError:
        return None  # load_shape says missing_mesh
    except OSError as exc:
        return "not_a_file", exc.strerror or "cannot stat"
    if not stat.S_ISREG(st.st_mode):
        return "not_a_file", f"a {file_kind(st.st_mode)}, not a regular file"
    return None


def read_split_csv(path: str | Path) -> dict[tuple[str, str], str]:
    """Split CSV (id, synsetId, subSynsetId, modelId, split) -> {(synset, model_id): split}.

    Raises ValueError naming the file and the problem, never quoting its contents (it may be
    any file, /etc/passwd included). Regular files only: a FIFO or device is refused unread.
    """
    path = Path(path)
    try:
        data = read_regular(path, 1 << 30)
    except NotRegularFile as exc:
        raise ValueError(f"{path}: split CSV is {exc.strerror}") from None
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not a split CSV (not UTF-8 text: bad byte at offset "
                         f"{exc.start})") from None
    reader = csv.DictReader(io.StringIO(text, newline=""))
    try:
        cols = {c.strip(): c for c in reader.fieldnames or []}
        for need in ("synsetId", "modelId", "split"):
            if need not in cols:
                raise ValueError(f"{path}: not a split CSV: its header (line 1, "
                                 f"{len(cols)} column(s)) has no {need!r} column; need "
                                 f"synsetId, modelId and split")
        out = {}
        for row in reader:
            syn = str(row[cols["synsetId"]] or "").strip()
            syn = syn.zfill(8) if syn.isdigit() else syn
            out[(syn, str(row[cols["modelId"]] or "").strip())] = \
                str(row[cols["split"]] or "").strip()
    except csv.Error as exc:
        raise ValueError(f"{path}: not a split CSV (line {reader.line_num}: {exc})") from None
    return out


def discover(root: str | Path, synsets=None, split_csv: str | Path | None = None,
             split: str | None = None, limit: int | None = None, *,
             follow_symlinks: bool = False) -> list[ShapeRecord]:
    """Walk a source tree -> records sorted by (synset, model_id).

    synsets: ids or names (str or iterable); unknown names match folder names. split_csv +
    split: keep that split only and set record.split (split_csv alone just labels records).
    limit applies after filtering. follow_symlinks: walk and read through symlinks whose
    real path is outside `root` (default: such entries become records failing with
    `outside_source`, nothing behind them is read).
    """
    root = Path(root)
    if not root.is_dir():
        raise ValueError(f"{root}: not a folder")
    if split is not None and split_csv is None:
        raise ValueError("split needs split_csv")
    root_real = os.path.realpath(root)

    # (synset, stem, sort key, mesh path, model folder, (reason, detail, entry) or None)
    raw: list[tuple] = []

    def add(synset, stem, p, mesh, folder):
        bad = mesh_refusal(mesh, root_real, follow_symlinks, root)
        if bad is not None:
            raw.append((synset, stem, str(p), None, folder, (*bad, mesh)))
        else:
            raw.append((synset, stem, str(p), mesh, folder, None))

    if _looks_like_model(root):  # the root is itself one model folder
        syn = root.parent.name if _SYNSET_ID.match(root.parent.name) else ""
        add(syn, root.name, root, _model_mesh(root), root)
    else:
        for kind, synset, p, clean in _walk(root, follow_symlinks):
            mesh = _clean_v2_mesh(clean) if kind == "model" and clean else None
            if mesh is not None:                   # nothing to refuse (_clean_v2_mesh)
                raw.append((synset, os.path.basename(clean), clean, mesh, clean, None))
            elif kind == "model":
                p = Path(clean) if p is None else p
                add(synset, p.name, p, _model_mesh(p), p)
            elif kind == "file":
                add(synset, p.stem, p, p, None)
            else:  # a symlink out of the tree: refused unread
                log.warning("%s: symlink to outside the source tree refused "
                            "(follow_symlinks=False)", p)
                stem = p.stem if _is_mesh(p.name) else p.name
                raw.append((synset, stem, str(p), None, None,
                            ("outside_source", "a symlink to outside the source tree", p)))

    # safe, unique ids within each synset; sorted first so the suffixes are deterministic
    raw.sort(key=lambda r: (r[0], r[2]))
    records: list[ShapeRecord] = []
    for (synset, stem, _, path, folder, bad), mid in zip(raw, _assign_ids(raw)):
        name = SYNSETS.get(synset, synset.rsplit("/", 1)[-1])
        problem, ppath = (bad[0], bad[2]) if bad else (None, None)
        records.append(ShapeRecord(synset, name, mid, path, None, root, folder, problem, ppath,
                                   follow_symlinks))

    if split_csv is not None:
        table = read_split_csv(split_csv)
        by_model: dict[str, str | None] = {}
        for (_, m), s in table.items():  # model ids are unique across ShapeNet in practice
            by_model[m] = s if m not in by_model else (s if by_model[m] == s else None)
        records = [_with_split(r, table.get((r.synset, r.model_id), by_model.get(r.model_id)),
                               split_csv)
                   for r in records]
        if split is not None:
            records = [r for r in records if r.split == split]

    if synsets is not None:
        wanted = [synsets] if isinstance(synsets, str) else list(synsets)
        ids = {synset_id(w) for w in wanted} - {None}
        names = {_norm_name(str(w)) for w in wanted}
        records = [r for r in records if r.synset in ids or _norm_name(r.synset) in names
                   or _norm_name(r.synset_name) in names]

    records.sort(key=lambda r: (r.synset, r.model_id))
    return records[:limit] if limit is not None else records


def _with_split(r: ShapeRecord, split: str | None, split_csv=None) -> ShapeRecord:
    """r with its split; a split that is not a valid name (`manifest.check_split`: '..',
    'a/b', 'splits.json', HTML) makes that shape fail with reason `bad_name` (its row only:
    the others go on; issue 27, item 8)."""
    new = copy.copy(r)                   # the lazy paths stay unmade
    split = split or None                # an empty cell: no split
    if split is not None:
        try:
            check_split(split)
        except ValueError:
            if new.problem is None:
                object.__setattr__(new, "problem", "bad_name")
                object.__setattr__(new, "problem_path",
                                   Path(split_csv) if split_csv is not None else None)
            split = None
    object.__setattr__(new, "split", split)
    return new
