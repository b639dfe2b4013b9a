"""A persistent stat cache of file digests: re-hash a file only when its stat changes.

Like git's index: each entry keeps a file's (size, mtime_ns, ctime_ns, inode) next to its
sha256; while `os.stat` gives the same four values the digest is trusted, so a rerun over
50,000 done shapes costs one stat per file instead of reading ShapeNet (and every
sample.npz) again. Any change of content changes mtime/ctime (a `touch` too), which re-hashes
that file only; a changed digest then changes the record key, so exactly that shape is
recomputed.

"Racily clean" entries (a file modified within `RACY_NS` of being hashed, where a second
write in the same timestamp tick could go unseen) are not trusted and are hashed again.

The same file keeps a memo of each shape's classification (`state` / `remember_state`):
the status a shape had, valid while the same inputs (config, grid, gate, split, source
path) meet the same stat of every file it was made from (meta.json, sample.npz, the source
files, and failure.json unless the shape was done: a done record is decided before it is
read), so a status of 50,000 done shapes reads no meta.json. The stats are kept as one short
digest per shape (`stats_digest`).

The cache is one file (OUT/.statcache.json), read at the start of a build or status and
written atomically at the end, by the flow process only; worker processes hash what they fit
themselves. It holds two JSON documents, one per line: the version and the memo first, the
file digests second, decoded only when a digest is needed (a status whose classifications
are all memoised never decodes them: a third of the file at 50,000 shapes). A file of the
earlier single-document layout still loads. A missing, unreadable or foreign-version file is
an empty cache (it only costs a re-hash). `verify=True` ignores every entry (a full re-hash)
and rewrites them.
"""
from __future__ import annotations

import hashlib
import os
import time
from pathlib import Path

import orjson

from tetrapipe.pipeline import atomic
from tetrapipe.pipeline.store import hash_source_file

CACHE_NAME = ".statcache.json"
VERSION = 1
#: entries whose mtime is this close to (or after) the moment they were hashed are re-hashed
RACY_NS = 2_000_000_000
#: numpy scalars in a memoised state are written as numbers (json.dumps took float64)
_NUMPY = orjson.OPT_SERIALIZE_NUMPY


def _stat(st: os.stat_result) -> list[int]:
    return [st.st_size, st.st_mtime_ns, st.st_ctime_ns, st.st_ino]


def stats_digest(stats: list) -> str:
    """A short digest of a `StatCache.stats` list: what a memo compares (equal stats, equal
    digest), stored instead of the 4 integers per file (their decoding was a quarter of the
    memo's load time)."""
    return hashlib.blake2b(repr(stats).encode(), digest_size=12).hexdigest()


def _is_int(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _good_entry(e) -> bool:
    """A file entry: [size, mtime_ns, ctime_ns, inode, sha256 hex, hashed_at ns]."""
    return (isinstance(e, list) and len(e) == 6 and all(_is_int(x) for x in e[:4])
            and _is_int(e[5]) and isinstance(e[4], str) and len(e[4]) == 64)


def _good_state(e) -> bool:
    """A memo: [context str, [source paths], stats digest str, stored_at ns, state dict, n]."""
    return (isinstance(e, list) and len(e) == 6 and isinstance(e[0], str)
            and isinstance(e[1], list) and all(isinstance(p, str) for p in e[1])
            and isinstance(e[2], str) and _is_int(e[3]) and isinstance(e[4], dict)
            and _is_int(e[5]) and e[5] >= 0)


class StatCache:
    """path -> sha256, trusted while the file's stat is unchanged (module docstring).

    path: the cache file (None: in memory only). Counters `hits` / `misses` say how many
    digests came from the cache / were computed.
    """

    def __init__(self, path: str | Path | None = None, verify: bool = False):
        self.path = Path(path) if path is not None else None
        self.verify = verify
        self._entries: dict[str, list] | None = {}
        self._files_text = b""           # the undecoded file-digest document (see entries)
        #: shape key -> [context, source paths, stats_digest of the record's files and the
        #: sources (see `state`), stored_at ns, state fields, how many of the record's files]
        self.states: dict[str, list] = {}
        self.hits = self.misses = 0
        self.state_hits = 0
        self._dirty = False
        if self.path is not None and not verify:
            try:
                head, _, tail = self.path.read_bytes().partition(b"\n")
                doc = orjson.loads(head)   # 0.51 s for the 39 MB memo at 50,000; json: 0.77 s
                if isinstance(doc, dict) and doc.get("version") == VERSION:
                    if isinstance(doc.get("states"), dict):
                        self.states = doc["states"]
                    if isinstance(doc.get("files"), dict):   # the single-document layout
                        self._entries = doc["files"]
                    elif tail.strip():
                        self._entries, self._files_text = None, tail
            except (OSError, ValueError, AttributeError):
                self.states, self._entries = {}, {}

    @property
    def entries(self) -> dict[str, list]:
        """path -> [size, mtime_ns, ctime_ns, inode, sha256, hashed_at ns], decoded on first
        use (an undecodable section is empty: it only costs a re-hash)."""
        if self._entries is None:
            try:
                files = orjson.loads(self._files_text)
                self._entries = files if isinstance(files, dict) else {}
            except ValueError:
                self._entries = {}
            self._files_text = b""
        return self._entries

    def _lookup(self, key: str, st: os.stat_result) -> str | None:
        e = self.entries.get(key)
        if e is None:
            return None
        if not _good_entry(e):          # malformed (a hand edit, another tool): that file only
            del self.entries[key]       # is re-hashed; the rest of the cache stays
            self._dirty = True
            return None
        if e[:4] != _stat(st) or st.st_mtime_ns >= e[5] - RACY_NS:
            return None
        return e[4]

    def _store(self, key: str, st: os.stat_result, digest: str, hashed_at: int) -> None:
        self.entries[key] = [*_stat(st), digest, hashed_at]
        self._dirty = True

    def digest(self, path: str | Path) -> str:
        """sha256 hex of a regular file (store.hash_source_file), from the cache when its stat
        is unchanged. Raises OSError (store.NotRegularFile for a FIFO / device) like it."""
        key = os.path.abspath(path)
        st = os.stat(key)
        hit = self._lookup(key, st)
        if hit is not None:
            self.hits += 1
            return hit
        self.misses += 1
        t = time.time_ns()
        digest = hash_source_file(key)
        st2 = os.stat(key)
        if _stat(st2) == _stat(st):          # unchanged while it was read: cacheable
            self._store(key, st, digest, t)
        return digest

    def verified(self, path: str | Path, digest: str | None) -> bool:
        """True when `path` is known, by its unchanged stat, to have content `digest` (a
        record's sample.npz against its meta.json checksum): no need to read it again."""
        if not digest:
            return False
        try:
            st = os.stat(path)
        except OSError:
            return False
        hit = self._lookup(os.path.abspath(path), st)
        return hit is not None and hit == digest

    def remember(self, path: str | Path, digest: str) -> None:
        """Record that `path` (just read in full and checked) has content `digest`."""
        try:
            st = os.stat(path)
        except OSError:
            return
        self._store(os.path.abspath(path), st, digest, time.time_ns())

    @staticmethod
    def stats(paths: list[str]) -> list:
        """[size, mtime_ns, ctime_ns, inode] of each path, None for an absent one."""
        out = []
        for p in paths:
            try:
                out.append(_stat(os.stat(p)))
            except FileNotFoundError:
                out.append(None)
        return out

    def state(self, key: str, context: str, own: list[str]) -> dict | None:
        """The memoised classification of shape `key` (the state's fields), when it was made
        in the same `context` and its files (the first of `own`, the record's files whose
        paths follow from the key, that it was remembered with; and the memo's source files)
        have the same stat (absent ones still absent) and were not racily modified when it
        was stored; else None. A file that cannot be stat'ed is a miss."""
        e = self.states.get(key)
        if e is None:
            return None
        if not _good_state(e):          # malformed: this shape is classified again
            del self.states[key]
            self._dirty = True
            return None
        if e[0] != context:
            return None
        try:
            now = self.stats(own[:e[5]] + e[1])
        except (OSError, ValueError, TypeError):
            return None
        if any(st is not None and st[1] >= e[3] - RACY_NS for st in now) or \
                stats_digest(now) != e[2]:
            return None
        self.state_hits += 1
        return e[4]

    def remember_state(self, key: str, context: str, own: list[str], sources: list[str],
                       state: dict) -> None:
        """Memoise shape `key`'s classification `state` (its fields), made from the record's
        files `own` (the ones it depends on, a prefix of what `state` is given) and the source
        files `sources` (absolute; absent ones included)."""
        try:
            stats = self.stats(own + sources)
        except OSError:
            return
        self.states[key] = [context, list(sources), stats_digest(stats), time.time_ns(), state,
                            len(own)]
        self._dirty = True

    def prune_states(self, keep: set[str]) -> int:
        """Drop memoised classifications of shapes not in `keep` (shape keys)."""
        return self._drop(self.states, keep)

    def prune(self, keep: set[str]) -> int:
        """Drop entries whose path is not in `keep` (absolute paths): no unbounded growth."""
        return self._drop(self.entries, keep)

    def _drop(self, table: dict, keep: set[str]) -> int:
        gone = [k for k in table if k not in keep]
        for k in gone:
            del table[k]
        self._dirty = self._dirty or bool(gone)
        return len(gone)

    def prune_missing(self) -> int:
        """Drop entries of files that no longer exist (a moved or deleted tree); returns how
        many. One stat per entry."""
        return self.prune({k for k in self.entries if os.path.exists(k)})

    def save(self) -> None:
        """Write the cache atomically (when it changed and has a file): the memo's document,
        a newline, the file digests' (passed through as read when they were never decoded)."""
        if self.path is None or not self._dirty:
            return
        head = orjson.dumps({"version": VERSION, "states": self.states}, option=_NUMPY)
        files = (self._files_text.strip() if self._entries is None else
                 orjson.dumps(self._entries, option=_NUMPY))
        atomic.write_bytes(self.path, head + b"\n" + files + b"\n")
        self._dirty = False


__all__ = ["CACHE_NAME", "StatCache"]
