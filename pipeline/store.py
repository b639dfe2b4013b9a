"""Per-shape records on disk: sample.npz + meta.json + mesh.ply (+ preview.png).

Layout of one record folder:
- `sample.npz`: `sdf` (N,) float32, `deform` (N,3) float32 in units of h, `color` (N,3)
  float32 in [0,1].
- `meta.json`: source path and sha256 of every source file read, grid resolution and hash,
  config and its hash, code version, metrics (+ `oracle`), timings, warnings, `key`.
- `mesh.ply`: the fitted mesh with vertex colours.
Every file is written atomically; meta.json is written last, so a folder whose meta.json
exists and validates is a complete record.
"""
from __future__ import annotations

import datetime as _dt
import errno
import hashlib
import json
import os
import stat
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path

import numpy as np

from tetrapipe.pipeline import atomic

FORMAT_VERSION = 1
SAMPLE_NAME, META_NAME, MESH_NAME, PREVIEW_NAME = "sample.npz", "meta.json", "mesh.ply", "preview.png"


class NotRegularFile(OSError):
    """A path that is not a regular file (FIFO, device, socket, folder): never opened."""


def file_kind(mode: int) -> str:
    """st_mode -> 'regular file', 'FIFO', 'character device', ... (for messages)."""
    for test, name in ((stat.S_ISREG, "regular file"), (stat.S_ISDIR, "folder"),
                       (stat.S_ISFIFO, "FIFO"), (stat.S_ISCHR, "character device"),
                       (stat.S_ISBLK, "block device"), (stat.S_ISSOCK, "socket")):
        if test(mode):
            return name
    return "special file"


def open_regular(path: str | Path) -> int:
    """os.open a regular file for reading -> fd; anything else raises NotRegularFile.

    The type is checked with os.stat (follows symlinks, never blocks) before the open, and
    again with fstat on the descriptor (the path may have been swapped in between). The open
    uses O_NONBLOCK, so even a FIFO swapped in at the last moment cannot block it.
    """
    st = os.stat(path)
    if not stat.S_ISREG(st.st_mode):
        raise NotRegularFile(errno.EINVAL, f"not a regular file ({file_kind(st.st_mode)})",
                             str(path))
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_NOCTTY", 0) \
        | getattr(os, "O_CLOEXEC", 0)
    fd = os.open(path, flags)
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise NotRegularFile(errno.EINVAL, f"not a regular file "
                                 f"({file_kind(st.st_mode)})", str(path))
    except BaseException:
        os.close(fd)
        raise
    return fd


def read_regular(path: str | Path, max_bytes: int | None = None) -> bytes:
    """The bytes of a regular file (NotRegularFile otherwise); with max_bytes, a larger file
    raises OSError(EFBIG) before anything is read."""
    fd = open_regular(path)
    with os.fdopen(fd, "rb", closefd=True) as fh:
        size = os.fstat(fh.fileno()).st_size
        if max_bytes is not None and size > max_bytes:
            raise OSError(errno.EFBIG, f"{size} bytes over the limit of {max_bytes}", str(path))
        # the size from fstat bounds the buffer (read(max_bytes + 1) would allocate it all)
        data = fh.read() if max_bytes is None else fh.read(min(size, max_bytes) + 1)
        if max_bytes is not None and len(data) > size:  # grew since the fstat: read on
            data += fh.read(max_bytes + 1 - len(data))
    if max_bytes is not None and len(data) > max_bytes:  # grew while being read
        raise OSError(errno.EFBIG, f"over the limit of {max_bytes} bytes", str(path))
    return data


def hash_source_file(path: str | Path) -> str:
    """sha256 hex of a regular file's bytes; a FIFO, device, socket or folder raises
    NotRegularFile (an OSError) instead of blocking or reading forever."""
    with os.fdopen(open_regular(path), "rb", closefd=True) as fh:
        return hashlib.file_digest(fh, "sha256").hexdigest()


def code_version() -> str:
    try:
        return metadata.version("tetrapipe")
    except metadata.PackageNotFoundError:
        return "unknown"


def record_key(file_hashes: dict[str, str], config_hash: str, grid_hash: str) -> str:
    """The identity of a record: source bytes + config + grid + format version."""
    blob = json.dumps({"files": sorted(file_hashes.values()), "config": config_hash,
                       "grid": grid_hash, "format": FORMAT_VERSION}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:32]


def quantize_colors(colors) -> np.ndarray:
    """Colours in [0, 1] (any shape, clipped) -> uint8, rounded to nearest: the one rule for
    PLY / GLB vertex colours and rendered previews."""
    return (np.clip(np.asarray(colors), 0, 1) * 255 + 0.5).astype(np.uint8)


def ply_bytes(vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None) -> bytes:
    """Binary PLY with optional uint8 vertex colours. vertices (M,3), faces (F,3), colors (M,3)."""
    # deferred, not optional: status imports this module (through tetrapipe.pipeline.manifest) and
    # stays trimesh-free, about 1 s less at start-up; only record writers pay for it
    import trimesh

    kw = {}
    if colors is not None and len(colors):
        kw["vertex_colors"] = quantize_colors(colors)
    mesh = trimesh.Trimesh(np.asarray(vertices, np.float64), np.asarray(faces, np.int64),
                           process=False, **kw)
    return trimesh.exchange.ply.export_ply(mesh, encoding="binary")


@dataclass
class Record:
    folder: Path
    sdf: np.ndarray
    deform: np.ndarray
    color: np.ndarray
    meta: dict


def write_record(folder: str | Path, *, sdf: np.ndarray, deform: np.ndarray, color: np.ndarray,
                 meta: dict, mesh: tuple | None = None, preview_png: bytes | None = None,
                 extra: dict[str, np.ndarray] | None = None) -> dict:
    """Write one record atomically (meta.json last). Returns the meta written.

    extra: further arrays kept in sample.npz beside the three channels (e.g. an imported
    record's exact source colour, ``color_linear``); readers of the channels ignore them."""
    folder = Path(folder)
    sdf = np.ascontiguousarray(sdf, np.float32)
    deform = np.ascontiguousarray(deform, np.float32)
    color = np.ascontiguousarray(color, np.float32)
    problems = validate_arrays(sdf, deform, color)
    if problems:
        raise ValueError(f"{folder}: refusing to write an invalid record: {'; '.join(problems)}")
    extra = {k: np.ascontiguousarray(v) for k, v in (extra or {}).items()}
    if {"sdf", "deform", "color"} & extra.keys():
        raise ValueError(f"{folder}: extra arrays may not replace a channel")
    atomic.save_npz(folder / SAMPLE_NAME, sdf=sdf, deform=deform, color=color, **extra)
    if mesh is not None:
        atomic.write_bytes(folder / MESH_NAME, ply_bytes(*mesh))
    if preview_png is not None:
        atomic.write_bytes(folder / PREVIEW_NAME, preview_png)
    meta = dict(meta)
    meta.setdefault("format_version", FORMAT_VERSION)
    meta.setdefault("code_version", code_version())
    meta.setdefault("computed_at", _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"))
    meta["num_vertices"] = int(sdf.shape[0])
    meta["sample_sha256"] = hash_source_file(folder / SAMPLE_NAME)
    atomic.write_json(folder / META_NAME, meta)
    return meta


def validate_arrays(sdf: np.ndarray, deform: np.ndarray, color: np.ndarray,
                    num_vertices: int | None = None) -> list[str]:
    """Problems with a record's arrays (empty list = valid)."""
    out = []
    n = sdf.shape[0] if sdf.ndim == 1 else -1
    if sdf.ndim != 1 or sdf.dtype != np.float32:
        out.append(f"sdf must be (N,) float32, got {sdf.shape} {sdf.dtype}")
    for name, a in (("deform", deform), ("color", color)):
        if a.shape != (n, 3) or a.dtype != np.float32:
            out.append(f"{name} must be ({n},3) float32, got {a.shape} {a.dtype}")
    if num_vertices is not None and n != num_vertices:
        out.append(f"{n} vertices, grid has {num_vertices}")
    for name, a in (("sdf", sdf), ("deform", deform), ("color", color)):
        if not np.isfinite(a).all():
            out.append(f"{name} has non-finite values")
    if not out:
        if not ((sdf > 0).any() and (sdf < 0).any()):
            out.append("sdf has no sign change (no surface)")
        if (color < 0).any() or (color > 1).any():
            out.append("color outside [0,1]")
    return out


def read_extra(folder: str | Path, name: str) -> np.ndarray | None:
    """An extra array of a record's sample.npz (see `write_record`), or None."""
    with np.load(Path(folder) / SAMPLE_NAME, allow_pickle=False) as z:
        return z[name] if name in z.files else None


#: The largest meta.json read (a record's is a few KB; timings, warnings and metrics stay small).
META_MAX_BYTES = 8 << 20


class MetaError(ValueError):
    """A record's meta.json that cannot be read, is too large, or is not a JSON object."""


def read_meta(folder: str | Path) -> dict:
    """The record's meta.json -> dict: the one reader of the file (size checked before
    reading, a JSON object required). Raises MetaError naming the file and the reason
    (missing included)."""
    path = Path(folder) / META_NAME
    try:
        fd = open_regular(path)
        with os.fdopen(fd, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            if size > META_MAX_BYTES:
                raise MetaError(f"{path}: {size} bytes, more than {META_MAX_BYTES} for a meta.json")
            meta = json.loads(f.read(META_MAX_BYTES + 1))
    except MetaError:
        raise
    except (OSError, ValueError) as exc:
        raise MetaError(f"{path}: unreadable: {exc}") from None
    if not isinstance(meta, dict):
        raise MetaError(f"{path}: not a JSON object")
    return meta


#: Bytes per vertex a record's sample.npz may declare uncompressed (sdf, deform, color,
#: color_linear in float64 at worst), and its fixed slack.
_SAMPLE_BYTES_PER_VERTEX, _SAMPLE_SLACK = 10 * 8, 1 << 20


def read_record(folder: str | Path) -> Record:
    folder = Path(folder)
    meta = read_meta(folder)
    n = meta.get("num_vertices")
    n = n if isinstance(n, int) and not isinstance(n, bool) and 0 < n <= 1 << 24 else 1 << 24
    # sizes from the zip directory and .npy headers before anything is decompressed
    atomic.check_npz(folder / SAMPLE_NAME, _SAMPLE_BYTES_PER_VERTEX * n + _SAMPLE_SLACK,
                     f"arrays (meta.json: {n} vertices)")
    with np.load(folder / SAMPLE_NAME, allow_pickle=False) as z:
        return Record(folder, z["sdf"], z["deform"], z["color"], meta)


def validate_record(folder: str | Path, key: str | None = None,
                    num_vertices: int | None = None, cache=None,
                    meta: dict | None = None) -> list[str]:
    """Problems with the record in `folder` (empty = complete, valid and, if given, same key).

    cache: a pipeline.statcache.StatCache. A record whose sample.npz the cache knows, by its
    unchanged stat, to match meta.json's checksum was validated in full before: only its
    meta.json is read (key, vertex count; `meta` when the caller read it already). A full
    validation that passes is remembered."""
    folder = Path(folder)
    if not (folder / META_NAME).exists():
        return ["no meta.json"]
    if cache is not None:
        if meta is None:
            try:
                meta = read_meta(folder)
            except MetaError as exc:
                return [f"unreadable record: {exc}"]
        if cache.verified(folder / SAMPLE_NAME, meta.get("sample_sha256")):
            problems = []
            if num_vertices is not None and meta.get("num_vertices") != num_vertices:
                problems.append(f"{meta.get('num_vertices')} vertices, grid has {num_vertices}")
            if key is not None and meta.get("key") != key:
                problems.append("stale: key differs (source, config, grid or format changed)")
            return problems
    try:
        rec = read_record(folder)
    except Exception as exc:
        return [f"unreadable record: {exc}"]
    problems = validate_arrays(rec.sdf, rec.deform, rec.color, num_vertices)
    digest = hash_source_file(folder / SAMPLE_NAME)
    if rec.meta.get("sample_sha256") != digest:
        problems.append("sample.npz does not match meta.json's checksum")
    elif cache is not None and not problems:
        cache.remember(folder / SAMPLE_NAME, digest)
    if key is not None and rec.meta.get("key") != key:
        problems.append("stale: key differs (source, config, grid or format changed)")
    return problems

