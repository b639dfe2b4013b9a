"""The state of a dataset output folder: per-shape status, failure records, the manifest.

Layout under OUT (the folder is the source of truth; Prefect's database is not):
- `<synset>/<model_id>/`: the record (tetrapipe.pipeline.store: sample.npz, meta.json, mesh.ply,
  preview.png) and/or `failure.json` for a shape whose last attempt failed.
- `.work/<synset>/<model_id>/`: fit checkpoints and target views while a shape is in flight
  (removed once its record is written; kept after a failure, for debugging).
- `build.json`: the parameters of the last build (source, filters, config, grid hashes), so
  `tetrapipe status OUT` knows what "done" means without being told again.
- `manifest.jsonl`: one JSON line per shape. Workers append a line as each shape finishes
  (flock-guarded, so concurrent writers on one host or an flock-aware shared filesystem never
  interleave); the build rewrites it from the records at the end, so it always ends
  consistent with them. Readers take the last line per shape.

A shape is
- `done`: its record validates (tetrapipe.pipeline.store.validate_record) and its key equals the key
  the current sources, config and grid give;
- `failed`: no such record, and `failure.json` was written for the same inputs (same source
  bytes, config and grid);
- `stale`: a record exists but does not validate with the current key;
- `pending`: none of these.
`low_quality` (done shapes only) is set by the `QualityGate`.

The current key is computed without ingesting the shape: the files the record says it read
(meta.json `source_files`, mapped onto the shape's current location, so a moved tree still
matches) are re-hashed. Known limit: a texture that was missing at fit time and appears later
is not noticed (no file the record read changed); delete the record to refit it.
"""
from __future__ import annotations

import contextlib
import datetime as _dt
import hashlib
import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Iterator

from tetrapipe.pipeline import atomic, store
from tetrapipe.pipeline.lock import BuildLock, BuildLocked, flock_open
from tetrapipe.pipeline.statcache import CACHE_NAME, StatCache

STATUSES = ("done", "failed", "stale", "pending")
#: the failure reason of a model folder without its mesh (some ShapeNet folders, e.g. in
#: 02958343, have none): summarize() reports such shapes as "skipped", not failed
NO_MESH_REASON = "missing_mesh"
FAILURE_NAME = "failure.json"
MANIFEST_NAME = "manifest.jsonl"
BUILD_INFO_NAME = "build.json"
WORK_DIR = ".work"


# ---------------------------------------------------------------------------- layout
def record_folder(out: str | Path, synset: str, model_id: str) -> Path:
    """OUT/<synset>/<model_id> (a plain folder of meshes has synset "": OUT/<model_id>)."""
    return Path(out) / synset / model_id if synset else Path(out) / model_id


def work_folder(out: str | Path, synset: str, model_id: str) -> Path:
    """OUT/.work/<synset>/<model_id>: the fit's checkpoints and cached target views."""
    return record_folder(Path(out) / WORK_DIR, synset, model_id)


#: Names a record folder (synset or model id) may not take under OUT: consolidate's folder,
#: the fits' work folder, the names of TetraDiffusion's layout (issue 27, item 10).
RESERVED_NAMES = frozenset({"consolidated", WORK_DIR, "tetrahedra", "mesh_data"})
#: Split names that would collide with what consolidate writes in OUT/consolidated/.
RESERVED_SPLITS = frozenset({"splits.json", "grid.npz"})
#: TetraDiffusion's split vocabulary (all.csv).
TD_SPLITS = ("train", "val", "test")
_SAFE_COMPONENT = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")


def check_split(name, td: bool = False) -> str:
    """A split name read from a CSV or a manifest, else ValueError saying why: with `td`
    one of train / val / test; otherwise one safe path component ([A-Za-z0-9._-], starting
    with a letter or digit, at most 128 characters) that is none of the names consolidate
    writes (splits.json, grid.npz, *.npy) and no `.lock` / `.tmp` file (issue 27, item 8)."""
    if td:
        if name not in TD_SPLITS:
            raise ValueError(f"split '{printable(name)}' is not one of {', '.join(TD_SPLITS)}")
        return name
    if (not isinstance(name, str) or not _SAFE_COMPONENT.fullmatch(name)
            or name in RESERVED_SPLITS or name.lower().endswith((".npy", ".tmp", ".lock"))):
        raise ValueError(f"split '{printable(name)}' is not a valid split name (one path "
                         f"component of letters, digits, '.', '_', '-'; not splits.json, "
                         f"grid.npz or *.npy)")
    return name


def check_record_names(out: str | Path, synset, model_id) -> Path:
    """The record folder of (synset, model_id) under OUT, after checking the names read from
    a manifest or a folder: model_id one plain path component, synset plain components (a
    plain folder tree's synset may be nested: 'sub/deeper'), neither reserved, and the folder's
    real path inside OUT's. ValueError otherwise (issue 27, item 12)."""
    if not isinstance(synset, str) or not isinstance(model_id, str):
        raise ValueError(f"record names {printable(synset)}/{printable(model_id)} are not strings")
    parts = [p for p in synset.split("/")] if synset else []
    for name in [*parts, model_id]:
        if (name in ("", ".", "..") or "\\" in name or "\0" in name or "/" in name
                or name in RESERVED_NAMES or any(ord(c) < 32 or ord(c) == 127 for c in name)):
            raise ValueError(f"unsafe record name {printable(shape_key(synset, model_id))}")
    folder = record_folder(out, synset, model_id)
    top = os.path.realpath(out)
    real = os.path.realpath(folder)
    if os.path.commonpath([top, real]) != top or real == top:
        raise ValueError(f"record folder {printable(str(folder))} lies outside {out}")
    return folder


#: What OUT may hold before its first build.json: tetrapipe's own names only.
_FRESH_OK = frozenset({".lock", CACHE_NAME, "grid.npz", WORK_DIR})


def check_out_folder(out: str | Path, force: bool = False) -> None:
    """Refuse (ValueError) an existing, non-empty OUT that holds no build.json nor manifest
    and not only tetrapipe's own files (.lock, .statcache.json, grid.npz, .work, temp files):
    a folder of other files is no build output, and a build there would sweep temp-named
    files in it and mix its records with them (issue 27, item 5). Records written with their
    manifest by the library (pipeline.store, e.g. bench/scale.py) are an output. `force`
    accepts it."""
    out = Path(out)
    if force or not out.is_dir() or (out / BUILD_INFO_NAME).is_file() \
            or (out / MANIFEST_NAME).is_file():
        return
    other = sorted(e.name for e in os.scandir(out)
                   if e.name not in _FRESH_OK and not atomic.is_temp_name(e.name))
    if other:
        shown = ", ".join(printable(n) for n in other[:3]) + (", ..." if len(other) > 3 else "")
        raise ValueError(f"{out} is not empty and holds no {BUILD_INFO_NAME} (it has {shown}): "
                         f"not a tetrapipe output folder; choose a new or empty folder "
                         f"(or pass --force where the command has it)")


_CONTROL = re.compile(r"[\x00-\x1f\x7f-\x9f\u202a-\u202e\u2066-\u2069]")


def printable(value) -> str:
    """A name (or any value) for a user-facing line: control characters (C0, DEL, C1: ANSI
    and OSC escapes, newlines) and bidi overrides escaped as \\xNN / \\uNNNN, so a crafted
    folder name cannot drive the terminal (issue 27, item 10)."""
    text = value if isinstance(value, str) else repr(value)
    return _CONTROL.sub(lambda m: (f"\\x{ord(m.group()):02x}" if ord(m.group()) < 256
                                   else f"\\u{ord(m.group()):04x}"), text)


def shape_key(synset: str | None, model_id: str) -> str:
    """The one key of a shape: '<synset>/<model_id>', just the model id when synset is ''
    (a plain folder of meshes, whose record folder is OUT/<model_id>: record_folder)."""
    return f"{synset}/{model_id}" if synset else model_id


def now_iso() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


# ---------------------------------------------------------------------------- hashing
_HASH_MEMO: dict[tuple, str] = {}
_ACTIVE_CACHE: StatCache | None = None


def active_stat_cache() -> StatCache | None:
    """The stat cache `stat_cache` made active in this process, if any."""
    return _ACTIVE_CACHE


@contextlib.contextmanager
def stat_cache(out: str | Path, verify: bool = False, *,
               save_under_lock: bool = False) -> Iterator[StatCache]:
    """Use OUT/.statcache.json (tetrapipe.pipeline.statcache) for every source hash and record check in
    this process while the block runs; saved at the end. verify: ignore it (re-hash and
    re-validate everything) and write it anew. save_under_lock: for a reader that does not
    hold OUT's build lock (status): the cache is saved only while OUT's lock can be taken,
    for the moment of the write (a running build owns the file, and would sweep the temp
    file); otherwise the update is dropped (it only costs a re-hash)."""
    global _ACTIVE_CACHE
    prev = _ACTIVE_CACHE
    cache = StatCache(Path(out) / CACHE_NAME, verify=verify)
    _ACTIVE_CACHE = cache
    try:
        yield cache
    finally:
        _ACTIVE_CACHE = prev
        try:
            if not save_under_lock:
                cache.save()
            elif cache._dirty and Path(out).is_dir():
                try:
                    lock = BuildLock(out, command="tetrapipe status (stat cache)").acquire()
                except BuildLocked:
                    lock = None
                if lock is not None:
                    try:
                        cache.save()
                    finally:
                        lock.release()
        except OSError:
            pass            # a cache that cannot be written only costs a re-hash next time


def hash_file(path: str | Path) -> str:
    """sha256 hex of a regular file's bytes (store.hash_source_file: never blocks).

    With a stat cache active (`stat_cache`), from it: re-hashed only when the file's stat
    changed. Else memoised per process on (path, inode, size, mtime): a build checks the
    same sources several times (cache key, task, final manifest), and should read them once.
    """
    if _ACTIVE_CACHE is not None:
        return _ACTIVE_CACHE.digest(path)
    st = os.stat(path)
    memo_key = (os.fspath(path), st.st_ino, st.st_size, st.st_mtime_ns)
    hit = _HASH_MEMO.get(memo_key)
    if hit is not None:
        return hit
    # regular files only: a FIFO or device raises store.NotRegularFile (an OSError) at once
    _HASH_MEMO[memo_key] = digest = store.hash_source_file(path)
    return digest


def source_fingerprint(path: str | Path | None) -> str | None:
    """sha256 of a mesh file (None when there is none): what a failure is recorded against."""
    if path is None:
        return None
    try:
        return hash_file(path)
    except OSError:
        return None


def current_source_hashes(meta: dict, source: str | Path | None) -> dict[str, str] | None:
    """Re-hash the source files a record read, at the shape's current location.

    meta: the record's meta.json (`source`, `source_files` {path: sha256}); source: the
    shape's mesh path now (None: use meta's). Returns {path: sha256} or None when a file is
    gone.
    """
    paths = source_paths(meta, source)
    if not paths:
        return None
    out = {}
    for p in paths:
        try:
            out[p] = hash_file(p)
        except OSError:
            return None
    return out


def source_paths(meta: dict, source: str | Path | None) -> list[str]:
    """The source files a record read (meta.json's `source_files`), at the shape's current
    location (`source`: its mesh path now; None: meta's): [] when meta lists none."""
    files = meta.get("source_files")
    if not isinstance(files, dict) or not files:
        return []
    old_root = Path(str(meta.get("source", ""))).parent
    new_root = Path(source).parent if source is not None else old_root
    return [os.path.normpath(new_root / os.path.relpath(f, old_root)) for f in files]


def current_key(folder: str | Path, source: str | Path | None, config_hash: str,
                grid_hash: str, meta: dict | None = None) -> str | None:
    """The key the record in `folder` would need now (None when no record or sources gone).
    meta: the record's meta.json when the caller has read it already."""
    if meta is None:
        try:
            meta = store.read_meta(folder)
        except store.MetaError:
            return None
    hashes = current_source_hashes(meta, source)
    return None if hashes is None else store.record_key(hashes, config_hash, grid_hash)


_DONE_MEMO: dict[tuple, str] = {}


def _stat_key(p: Path) -> tuple | None:
    try:
        st = os.stat(p)
    except OSError:
        return None
    return (st.st_ino, st.st_size, st.st_mtime_ns)


def is_done(folder: str | Path, source: str | Path | None, config_hash: str, grid_hash: str,
            num_vertices: int | None = None) -> str | None:
    """The record's key when the record in `folder` is complete and current, else None.

    A positive answer is memoised per process on the record files' (inode, size, mtime), as
    the source hashes are: a build asks several times per shape.
    """
    folder = Path(folder)
    memo = (str(folder), str(source), config_hash, grid_hash, num_vertices,
            _stat_key(folder / store.META_NAME), _stat_key(folder / store.SAMPLE_NAME))
    hit = _DONE_MEMO.get(memo)
    if hit is not None and current_key(folder, source, config_hash, grid_hash) == hit:
        return hit
    key = current_key(folder, source, config_hash, grid_hash)
    if key is None or store.validate_record(folder, key=key, num_vertices=num_vertices,
                                            cache=_ACTIVE_CACHE):
        return None
    _DONE_MEMO[memo] = key
    return key


# ---------------------------------------------------------------------------- quality gate
@dataclass
class QualityGate:
    """Thresholds on record metrics; a done record failing any is flagged `low_quality`.

    minimum: metric -> lowest acceptable value (higher is better, e.g. F-scores);
    maximum: metric -> highest acceptable value (lower is better, e.g. chamfer distances).
    A metric missing from the record fails its threshold.
    """

    minimum: dict[str, float] = field(default_factory=lambda: {"fscore_h": 0.9})
    maximum: dict[str, float] = field(default_factory=dict)

    def issues(self, metrics: dict | None) -> list[str]:
        metrics = metrics or {}
        out = []
        for name, lo in sorted(self.minimum.items()):
            v = metrics.get(name)
            if not isinstance(v, (int, float)) or not v >= lo:
                out.append(f"{name} {_fmt(v)} < {lo:g}")
        for name, hi in sorted(self.maximum.items()):
            v = metrics.get(name)
            if not isinstance(v, (int, float)) or not v <= hi:
                out.append(f"{name} {_fmt(v)} > {hi:g}")
        return out

    def to_dict(self) -> dict:
        return {"minimum": dict(self.minimum), "maximum": dict(self.maximum)}

    @classmethod
    def from_dict(cls, d: dict | None) -> "QualityGate":
        if not d:
            return cls()
        return cls(minimum=dict(d.get("minimum", {})), maximum=dict(d.get("maximum", {})))

    @classmethod
    def parse(cls, specs: Iterable[str]) -> "QualityGate":
        """From 'metric>=value' / 'metric<=value' strings; replaces the defaults when given."""
        lo, hi = {}, {}
        for s in specs:
            for op, target in ((">=", lo), ("<=", hi)):
                if op in s:
                    name, _, val = s.partition(op)
                    try:
                        target[name.strip()] = float(val)
                    except ValueError:
                        raise ValueError(f"bad threshold {s!r}: value is not a number") from None
                    break
            else:
                raise ValueError(f"bad threshold {s!r}: use metric>=value or metric<=value")
        return cls(minimum=lo, maximum=hi)


def _fmt(v) -> str:
    return f"{v:.4g}" if isinstance(v, (int, float)) else "missing"


# ---------------------------------------------------------------------------- failures
def write_failure(folder: str | Path, *, synset: str, model_id: str, reason: str, message: str,
                  source: str | Path | None, config_hash: str, grid_hash: str,
                  transient: bool = False, attempts: int = 1) -> dict:
    """Record a failed attempt in `folder/failure.json` (atomic). Returns what was written."""
    rec = {"synset": synset, "model_id": model_id, "reason": reason, "message": message,
           "transient": bool(transient), "attempts": int(attempts),
           "source": str(source) if source is not None else None,
           "source_sha256": source_fingerprint(source), "config_hash": config_hash,
           "grid_hash": grid_hash, "failed_at": now_iso()}
    atomic.write_json(Path(folder) / FAILURE_NAME, rec)
    return rec


def read_failure(folder: str | Path) -> dict | None:
    try:
        return json.loads((Path(folder) / FAILURE_NAME).read_text())
    except (OSError, ValueError):
        return None


def clear_failure(folder: str | Path) -> None:
    (Path(folder) / FAILURE_NAME).unlink(missing_ok=True)


def failure_applies(failure: dict, source: str | Path | None, config_hash: str,
                    grid_hash: str) -> bool:
    """True when a recorded failure was for the same source bytes, config and grid."""
    return (failure.get("config_hash") == config_hash and failure.get("grid_hash") == grid_hash
            and failure.get("source_sha256") == source_fingerprint(source))


# ---------------------------------------------------------------------------- status
@dataclass
class ShapeState:
    """One shape's status (the per-shape entry of `tetrapipe status --json`)."""

    synset: str
    model_id: str
    status: str                         # one of STATUSES
    reason: str | None = None           # failure reason (tetrapipe.pipeline.errors.REASONS, ...) / "stale"
    message: str | None = None
    warnings: list[str] = field(default_factory=list)
    metrics: dict = field(default_factory=dict)
    fit_seconds: float | None = None
    computed_at: str | None = None
    low_quality: bool = False
    quality_issues: list[str] = field(default_factory=list)
    split: str | None = None
    record_key: str | None = None
    transient: bool = False             # failed for a transient cause: the next build retries
    source: str | None = None

    @property
    def key(self) -> str:
        return shape_key(self.synset, self.model_id)

    def to_dict(self) -> dict:
        # shallow (dataclasses.asdict deep-copies every metrics dict: 35% of a 2,000-shape
        # status); the three containers are copied one level, which is all they hold
        d = dict(self.__dict__)
        d["warnings"], d["quality_issues"] = list(self.warnings), list(self.quality_issues)
        d["metrics"] = dict(self.metrics)
        return d


_STATE_DEFAULTS = {f: v for f, v in ShapeState("", "", "").to_dict().items() if f != "status"}


def _meta(folder: Path) -> dict | None:
    try:
        return store.read_meta(folder)
    except store.MetaError:
        return None


#: bump when classify's rules change: memoised classifications of older rules are ignored
CLASSIFY_VERSION = 3

_CONTEXT_BASES: dict[tuple, "hashlib._Hash"] = {}   # classify: build-wide arguments -> hash state
_ABS_OUT: dict = {}                                  # classify: OUT -> its absolute path
#: a record's files a classification reads (done ones: the first two only)
_OWN_FILES = (store.META_NAME, store.SAMPLE_NAME, FAILURE_NAME)


def classify(out: str | Path, synset: str, model_id: str, source: str | Path | None, *,
             config_hash: str, grid_hash: str, num_vertices: int | None = None,
             gate: QualityGate | None = None, split: str | None = None) -> ShapeState:
    """Status of one shape in OUT for the given config and grid (reads files, fits nothing).

    With a stat cache active (`stat_cache`), the answer is memoised there and reused while
    the same arguments meet the same stat of every file it was made from (the record's
    meta.json, sample.npz and failure.json, the source files): a status of 50,000 unchanged
    shapes then costs a few stats per shape, no meta.json read."""
    cache = _ACTIVE_CACHE
    if cache is None or cache.verify:
        return _classify(out, synset, model_id, source, config_hash=config_hash,
                         grid_hash=grid_hash, num_vertices=num_vertices, gate=gate, split=split)
    key = shape_key(synset, model_id)
    # the arguments, hashed (the memo stays small: 50,000 of them live in one JSON file); the
    # build-wide ones are encoded once per build, not once per shape (1.2 s at 50,000)
    g = gate or QualityGate()
    shared = (config_hash, grid_hash, num_vertices,
              tuple(sorted(g.minimum.items())), tuple(sorted(g.maximum.items())))
    base = _CONTEXT_BASES.get(shared)
    if base is None:
        base = _CONTEXT_BASES[shared] = hashlib.sha256(repr((CLASSIFY_VERSION, shared)).encode())
    h = base.copy()
    h.update(f"{'' if source is None else source}\0{source is None:d}\0{split}".encode())
    context = h.hexdigest()[:24]
    top = _ABS_OUT.get(out)
    if top is None:
        top = os.path.abspath(out)
        if os.path.isabs(out):                       # a relative one follows the cwd
            _ABS_OUT[out] = top
    # record_folder, as a str (safe ids: nothing to normalise)
    folder = top + os.sep + (synset + os.sep if synset else "") + model_id
    own = [folder + os.sep + n for n in _OWN_FILES]
    hit = cache.state(key, context, own)
    if hit is not None:
        try:
            return ShapeState(synset=synset, model_id=model_id, **hit)
        except TypeError:                 # a memo of other fields: classify again
            pass
    before = cache.stats(own)
    sources: list[str] = []
    st = _classify(out, synset, model_id, source, config_hash=config_hash, grid_hash=grid_hash,
                   num_vertices=num_vertices, gate=gate, split=split, used=sources)
    if source is not None:
        sources.append(os.path.abspath(source))
    if cache.stats(own) == before:
        # only the fields that differ from a fresh state's (most are empty)
        d = {f: v for f, v in st.to_dict().items()
             if f not in ("synset", "model_id") and v != _STATE_DEFAULTS.get(f)}
        # a done record is decided before failure.json is read: its memo does not watch it
        # (one stat, of an absent file, fewer per done shape)
        deps = own[:2] if st.status == "done" else own
        cache.remember_state(key, context, deps, sorted(set(map(os.path.abspath, sources))), d)
    return st


def _classify(out: str | Path, synset: str, model_id: str, source: str | Path | None, *,
              config_hash: str, grid_hash: str, num_vertices: int | None = None,
              gate: QualityGate | None = None, split: str | None = None,
              used: list[str] | None = None) -> ShapeState:
    """classify without the memo; used: gets the source files the record's check read."""
    folder = record_folder(out, synset, model_id)
    st = ShapeState(synset, model_id, "pending", split=split,
                    source=str(source) if source is not None else None)
    meta = _meta(folder)
    if meta is not None:
        st.warnings = list(meta.get("warnings", []))
        st.metrics = dict(meta.get("metrics", {}))
        st.fit_seconds = (meta.get("timings") or {}).get("total_s")
        st.computed_at = meta.get("computed_at")
        st.record_key = meta.get("key")
        if used is not None:
            used.extend(source_paths(meta, source))
        key = current_key(folder, source, config_hash, grid_hash, meta=meta)
        problems = (["stale: a source file it was made from is gone"] if key is None else
                    store.validate_record(folder, key=key, num_vertices=num_vertices,
                                          cache=_ACTIVE_CACHE, meta=meta))
        if not problems:
            st.status = "done"
            st.quality_issues = (gate or QualityGate()).issues(st.metrics)
            st.low_quality = bool(st.quality_issues)
            return st
        st.status, st.reason, st.message = "stale", "stale", "; ".join(problems)
    failure = read_failure(folder)
    if failure is not None and failure_applies(failure, source, config_hash, grid_hash):
        st.status = "failed"
        st.reason, st.message = failure.get("reason"), failure.get("message")
        st.transient = bool(failure.get("transient"))
    return st


def reported_status(status: str, reason: str | None) -> str:
    """The status a report shows: "skipped" for a model folder without a mesh (recorded as
    failed with NO_MESH_REASON), else `status`."""
    return "skipped" if status == "failed" and reason == NO_MESH_REASON else status


def summarize(states: Iterable[ShapeState]) -> dict:
    """The stable status document: {"done", "failed", "stale", "pending", "shapes": [...]}
    plus "low_quality" (a count among done) and "skipped_no_mesh": model folders without a
    mesh (reason NO_MESH_REASON), whose shape entries say status "skipped" and which count
    towards none of the four."""
    counts = dict.fromkeys(STATUSES, 0)
    low = skipped = 0
    shapes = []
    for st in states:                       # one pass: 50,000 shapes in a status
        if st.status in counts:
            counts[st.status] += 1
        low += bool(st.low_quality)
        # a shallow copy: the states are the caller's, made for this document (to_dict's
        # container copies were 0.23 s of a 50,000-shape status)
        d = dict(st.__dict__)
        d["status"] = reported_status(st.status, st.reason)
        skipped += d["status"] == "skipped"
        shapes.append(d)
    out = {**counts, "low_quality": low, "skipped_no_mesh": skipped}
    out["failed"] -= skipped
    out["shapes"] = shapes
    return out


# ---------------------------------------------------------------------------- build info
def write_build_info(out: str | Path, info: dict) -> None:
    atomic.write_json(Path(out) / BUILD_INFO_NAME, info)


def read_build_info(out: str | Path) -> dict | None:
    try:
        return json.loads((Path(out) / BUILD_INFO_NAME).read_text())
    except (OSError, ValueError):
        return None


# ---------------------------------------------------------------------------- manifest
#: os.open flags of the modes Manifest opens its file in (what open() would use)
_OPEN_FLAGS = {"a+b": os.O_RDWR | os.O_CREAT | os.O_APPEND, "a": os.O_WRONLY | os.O_CREAT | os.O_APPEND}


class Manifest:
    """OUT/manifest.jsonl: append-only per-shape lines, last line per shape wins.

    Writers take an exclusive flock on the file for each append or rewrite; a rewrite goes
    through a temp file + rename, and an appender that finds it locked a replaced inode
    re-opens the new file, so no line is lost to a concurrent rewrite.
    """

    def __init__(self, out: str | Path):
        self.path = Path(out) / MANIFEST_NAME

    def _locked(self, mode: str):
        """The manifest opened in `mode` ("a+b" or "a"), flocked (lock.flock_open: the inode
        locked is the one at the path, not one a rewrite just replaced)."""
        atomic.makedirs(self.path.parent)      # a new OUT is fsynced in its parent
        fd = flock_open(self.path, _OPEN_FLAGS[mode], 0o666)
        try:
            return os.fdopen(fd, mode)
        except BaseException:
            os.close(fd)
            raise

    def append(self, entry: dict) -> None:
        """Append one entry (needs "synset" and "model_id") as one fsynced line."""
        line = json.dumps(entry, sort_keys=True, default=atomic._json_default) + "\n"
        fh = self._locked("a+b")
        try:
            size = os.fstat(fh.fileno()).st_size
            if size:   # a line torn by a crash must not swallow this one
                fh.seek(size - 1)
                if fh.read(1) != b"\n":
                    line = "\n" + line
            fh.write(line.encode())
            fh.flush()
            os.fsync(fh.fileno())
            if not size:   # a new manifest: its name must survive a power loss too
                atomic.fsync_dir(self.path.parent)
        finally:
            fh.close()

    def rewrite(self, entries: Iterable[dict]) -> None:
        """Replace the whole manifest (atomically) with `entries`."""
        text = "".join(json.dumps(e, sort_keys=True, default=atomic._json_default) + "\n"
                       for e in entries)
        fh = self._locked("a")
        try:
            atomic.write_text(self.path, text)
        finally:
            fh.close()

    def entries(self) -> Iterator[dict]:
        """Every parseable line (a line torn by a crash is skipped)."""
        try:
            text = self.path.read_text()
        except FileNotFoundError:
            return
        for line in text.splitlines():
            try:
                e = json.loads(line)
            except ValueError:
                continue
            if isinstance(e, dict) and "synset" in e and "model_id" in e:
                yield e

    def read(self) -> dict[str, dict]:
        """{"<synset>/<model_id>": last entry}."""
        return {shape_key(e["synset"], e["model_id"]): e for e in self.entries()}


def scan_output(out: str | Path) -> list[tuple[str, str]]:
    """(synset, model_id) of every folder in OUT holding a record or a failure, sorted.

    Looks two levels deep (<synset>/<model_id>) and one level (<model_id>, for plain
    folders of meshes); skips dot-folders (.work) and consolidated/ exports.
    """
    out = Path(out)
    found = set()
    if not out.is_dir():
        return []
    for d1 in os.scandir(out):
        if not d1.is_dir() or d1.name.startswith(".") or d1.name == "consolidated":
            continue
        if _has_record(Path(d1.path)):
            found.add(("", d1.name))
            continue
        for d2 in os.scandir(d1.path):
            if d2.is_dir() and not d2.name.startswith(".") and _has_record(Path(d2.path)):
                found.add((d1.name, d2.name))
    return sorted(found)


def _has_record(folder: Path) -> bool:
    return (folder / store.META_NAME).is_file() or (folder / FAILURE_NAME).is_file()


def manifest_entry(st: ShapeState, out: str | Path) -> dict:
    """The manifest line of a shape: its status plus where its record is."""
    folder = record_folder(out, st.synset, st.model_id)
    e = {"synset": st.synset, "model_id": st.model_id, "status": st.status, "reason": st.reason,
         "split": st.split, "record_key": st.record_key, "low_quality": st.low_quality,
         "computed_at": st.computed_at, "path": os.path.relpath(folder, out),
         "source": st.source}
    meta = _meta(folder) if st.status == "done" else None
    if meta is not None:
        e["sample_sha256"] = meta.get("sample_sha256")
    return e


def rebuild_manifest(out: str | Path, states: Iterable[ShapeState], *, config_hash: str,
                     grid_hash: str, num_vertices: int | None = None,
                     gate: QualityGate | None = None) -> list[ShapeState]:
    """Rewrite OUT/manifest.jsonl from the records on disk.

    states: the shapes of this build (already classified); folders in OUT that are not
    among them (earlier builds over other filters) are classified too, from their own
    meta.json's source. Returns every state written, sorted by shape key.
    """
    by_key = {st.key: st for st in states}
    for synset, model_id in scan_output(out):
        k = shape_key(synset, model_id)
        if k in by_key:
            continue
        folder = record_folder(out, synset, model_id)
        meta, failure = _meta(folder), read_failure(folder)
        source = (meta or {}).get("source") or (failure or {}).get("source")
        by_key[k] = classify(out, synset, model_id, source, config_hash=config_hash,
                             grid_hash=grid_hash, num_vertices=num_vertices, gate=gate)
    ordered = [by_key[k] for k in sorted(by_key)]
    Manifest(out).rewrite(manifest_entry(st, out) for st in ordered
                          if st.status != "pending")
    return ordered
