"""Error types shared by the library.

`ShapeError` is the only exception type raised for bad input meshes: batch code catches it,
records `reason` (a short machine-readable word) and moves on to the next shape.
"""
from __future__ import annotations

from pathlib import Path

#: Reasons used across the project (a stable vocabulary users filter on).
REASONS = (
    "missing_mesh",   # a model folder without its mesh file
    "unreadable",     # the file cannot be parsed as a mesh of its format
    "not_a_file",     # the mesh path is a FIFO, device, socket, ... (never opened)
    "outside_source", # a symlink leads outside the source tree (discover(follow_symlinks=False))
    "refused",        # a file the mesh needs (a glTF buffer) lies outside the model folder or
                      # is an absolute path: never opened
    "unsupported",    # the extension is not a known mesh format
    "empty",          # zero-byte file or no vertices
    "no_faces",       # vertices but no (triangle-able) faces: lines or points only
    "non_finite",     # NaN / inf coordinates
    "degenerate",     # every face has zero area, or zero extent
    "bad_name",       # a name read from a file (split, synset, model id) that is not a safe
                      # path component, or is reserved (issue 27, items 8-10)
    "too_large",      # over IngestLimits' max_faces / max_vertices / max_bytes, counted from
                      # the file's headers / records before the mesh is allocated
    "diverged",       # the fit produced NaN / inf after its retries
    # recorded by batch builds (not raised as ShapeError):
    "worker_died",    # transient: the worker process died, retries ran out
    "io_error",       # transient: an OSError, retries ran out
    "timeout",        # the shape task ran past its wall-clock limit twice (worker killed)
    "error",          # an unexpected exception in library code (a bug: see the message)
)


class ShapeError(ValueError):
    """Bad input shape. `reason` is one of REASONS; the message names the file."""

    def __init__(self, reason: str, path: str | Path | None, detail: str = ""):
        self.reason = reason
        self.path = str(path) if path is not None else None
        self.detail = detail
        where = f"{self.path}: " if self.path else ""
        super().__init__(f"{where}{reason}" + (f" ({detail})" if detail else ""))

    def __reduce__(self):  # picklable across worker processes
        return (ShapeError, (self.reason, self.path, self.detail))
