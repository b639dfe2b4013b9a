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
from pathlib import Path
from typing import Any, Iterator

import numpy as np


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temp path next to `path`; on success fsync it and rename it over `path`."""
    path = Path(path)
    makedirs(path.parent)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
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


# mkstemp(prefix=".<target>.", suffix=".tmp"): 8 random characters from [a-z0-9_]
_TEMP_NAME = re.compile(r"\..+\.[a-z0-9_]{8}\.tmp")


def is_temp_name(name: str) -> bool:
    """True for the names `atomic_path` gives its temp files (".<target>.<random>.tmp")."""
    return _TEMP_NAME.fullmatch(name) is not None


def sweep_temps(root: str | Path) -> list[Path]:
    """Remove the temp files a killed writer left under `root`; returns what was removed.

    Only safe while no writer is active under `root` (the build calls it holding the
    build lock): a kill -9 between mkstemp and the rename leaves the temp file behind."""
    removed = []
    for folder, _dirs, files in os.walk(root):
        for name in files:
            if is_temp_name(name):
                path = Path(folder) / name
                with contextlib.suppress(FileNotFoundError):
                    path.unlink()
                    removed.append(path)
    return removed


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
