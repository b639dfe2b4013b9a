"""Atomic file writes: temp file in the same folder + fsync + rename.

A reader (or a resumed run after kill -9) sees either the old file or the complete new one,
never a half-written file. The rename and every folder created on the way are fsynced in their
parent folder, so a power loss cannot drop a finished file or a new record folder. Files get
the mode a plain open() would give them: 0666 less the umask (mkstemp alone gives 0600).
"""
from __future__ import annotations

import contextlib
import io
import json
import os
import re
import tempfile
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temp path next to `path`; on success fsync it and rename it over `path`."""
    path = Path(path)
    makedirs(path.parent)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=TEMP_SUFFIX, dir=path.parent)
    try:
        os.fchmod(fd, 0o666 & ~current_umask())
    finally:
        os.close(fd)
    tmp = Path(tmp)
    try:
        yield tmp
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
        _fsync_dir(path.parent)
    finally:
        if tmp.exists():
            tmp.unlink()


#: The suffix of `atomic_path`'s temp files: ".<target>.<8 random>.tetrapipe.tmp", a name
#: no other program makes, so `sweep_temps` removes only files tetrapipe wrote.
TEMP_SUFFIX = ".tetrapipe.tmp"
# mkstemp(prefix=".<target>.", suffix=TEMP_SUFFIX): 8 random characters from [a-z0-9_]
_TEMP_NAME = re.compile(r"\..+\.[a-z0-9_]{8}\.tetrapipe\.tmp")
# what tetrapipe's writers made before TEMP_SUFFIX (".<target>.<random>.tmp"): swept only when
# <target> is a file name tetrapipe writes (by its extension), never a user's .bashrc / .tex
_LEGACY_TEMP_NAME = re.compile(
    r"\..+\.(json|jsonl|npz|npy|ply|glb|png|html|csv|pt|pth)\.[a-z0-9_]{8}\.tmp")


def is_temp_name(name: str) -> bool:
    """True for the names `atomic_path` gives its temp files (".<target>.<random>.tetrapipe.tmp",
    and the ".<target>.<random>.tmp" of earlier versions for a target of tetrapipe's file types)."""
    return _TEMP_NAME.fullmatch(name) is not None or _LEGACY_TEMP_NAME.fullmatch(name) is not None


def sweep_temps(root: str | Path) -> list[Path]:
    """Remove the temp files a killed writer left under `root`; returns what was removed.

    Only names of tetrapipe's own temp files (`is_temp_name`): a user's `.thesis.tex.a1b2c3d4.tmp`
    is not touched. Only safe while no writer is active under `root` (the build calls it holding
    the build lock, which every writer under OUT takes): a kill -9 between mkstemp and the
    rename leaves the temp file behind. Symlinked folders are not followed."""
    removed = []
    for folder, _dirs, files in os.walk(root):
        for name in files:
            if is_temp_name(name):
                path = Path(folder) / name
                with contextlib.suppress(FileNotFoundError):
                    path.unlink()
                    removed.append(path)
    return removed


@dataclass(frozen=True)
class NpyHeader:
    """What one member of a .npz declares before it is decompressed."""

    shape: tuple
    dtype: str
    nbytes: int          # max(declared array bytes, the zip entry's uncompressed size)


def npz_headers(path: str | Path) -> dict[str, NpyHeader]:
    """{array name: NpyHeader} of a .npz, read from the zip directory and each member's .npy
    header only (a few KiB decompressed, whatever the archive declares): check the sizes
    against what you expect before `np.load` decompresses anything (a 1 MB deflated member
    can declare gigabytes). Raises ValueError for a file that is not a readable .npz or a
    member that is not a .npy array."""
    out: dict[str, NpyHeader] = {}
    try:
        with zipfile.ZipFile(path) as zf:
            for info in zf.infolist():
                name = info.filename[:-4] if info.filename.endswith(".npy") else info.filename
                with zf.open(info) as fh:
                    version = np.lib.format.read_magic(fh)
                    read = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                            else np.lib.format.read_array_header_2_0)
                    shape, _fortran, dtype = read(fh, max_header_size=10_000)
                if dtype.hasobject:
                    raise ValueError(f"member {info.filename!r} holds Python objects")
                declared = int(np.prod(shape, dtype=object)) * dtype.itemsize
                out[name] = NpyHeader(tuple(shape), dtype.str, max(declared, info.file_size))
    except (OSError, EOFError, zipfile.BadZipFile, zipfile.LargeZipFile, NotImplementedError,
            RuntimeError) as exc:
        raise ValueError(f"not a readable .npz ({type(exc).__name__}: {exc})") from None
    return out


def check_npz(path: str | Path, max_bytes: int, what: str = "arrays") -> dict[str, NpyHeader]:
    """`npz_headers(path)`, refusing (ValueError naming the file) a file whose members declare
    more than `max_bytes` uncompressed in all."""
    try:
        heads = npz_headers(path)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None
    total = sum(h.nbytes for h in heads.values())
    if total > max_bytes:
        raise ValueError(f"{path}: its {what} declare {total} bytes uncompressed, more than the "
                         f"{max_bytes} expected; refused before decompressing")
    return heads


def current_umask() -> int:
    """The process umask, read without changing it (os.umask can only set it, and setting it
    to read it races with other threads creating files)."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    old = os.umask(0o022)      # no /proc (not Linux): the racy way
    os.umask(old)
    return old


def fsync_dir(folder: str | Path) -> None:
    """fsync a folder, which makes the names created or renamed in it durable (best effort:
    a file system that cannot fsync a folder is left as it is)."""
    try:
        fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


_fsync_dir = fsync_dir


def makedirs(folder: str | Path) -> Path:
    """mkdir -p `folder`, fsyncing the parent of every folder it creates (then the new folder's
    own entry survives a power loss). Returns `folder` as a Path."""
    folder = Path(folder)
    missing = []
    p = folder
    while not p.is_dir():
        missing.append(p)
        if p.parent == p:
            break
        p = p.parent
    for d in reversed(missing):
        try:
            d.mkdir()
        except FileExistsError:
            if not d.is_dir():
                raise
        fsync_dir(d.parent)   # also when a racer made it: it may not have fsynced yet
    return folder


def write_bytes(path: str | Path, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_text(path: str | Path, text: str) -> None:
    write_bytes(path, text.encode("utf-8"))


def write_json(path: str | Path, obj: Any) -> None:
    write_text(path, json.dumps(obj, indent=2, sort_keys=True, default=_json_default) + "\n")


def save_npz(path: str | Path, compressed: bool = True, **arrays: np.ndarray) -> None:
    buf = io.BytesIO()
    (np.savez_compressed if compressed else np.savez)(buf, **arrays)
    write_bytes(path, buf.getvalue())


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
