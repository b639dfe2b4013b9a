"""One build per output folder: `OUT/.lock` holding pid, hostname and start time.

The lock is an advisory `flock` on the lock file, held for the build's lifetime, so the
kernel releases it when the holder dies (kill -9 included); the JSON inside names the holder
for the error message. Stale-lock rules:
- flock free and the file names a process on this host that is gone (or whose start time
  differs: the pid was reused): taken over;
- flock free but the file names a live process on this host: refused (a holder that lost its
  flock, e.g. the file was replaced under it: two writers would be worse than a refusal);
- flock free and the file names another host: refused, since liveness there cannot be
  checked and some shared filesystems do not propagate flock; the message says which file to
  delete once that build is known to be gone.

Why hand-written: the lock library at hand, filelock (installed with torch, not a tetrapipe
dependency), gives either an flock lock that records no holder (so a refusal cannot name the
build or its host, and a flock-free file whose recorded holder still runs is simply taken), or
a soft lock that records pid/host/start and takes over stale holders but holds no kernel lock
(so liveness rests on the pid check alone). This module needs both at once: the flock for
liveness, the record for the message and for the two refusals above. The file is also
unlinked on release (an idle OUT has no `.lock`), which `flock_open` makes safe.
"""
from __future__ import annotations

import datetime as _dt
import errno
import fcntl
import json
import os
import socket
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

LOCK_NAME = ".lock"


@dataclass(frozen=True)
class LockInfo:
    pid: int
    hostname: str
    started_at: str               # ISO time the lock was taken
    process_start: float | None   # the holder's start time (Linux /proc ticks), guards pid reuse
    command: str = ""

    @classmethod
    def current(cls, command: str = "") -> "LockInfo":
        pid = os.getpid()
        return cls(pid, socket.gethostname(),
                   _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
                   process_start_time(pid), command)

    @classmethod
    def parse(cls, text: str) -> "LockInfo | None":
        try:
            d = json.loads(text)
            return cls(int(d["pid"]), str(d["hostname"]), str(d.get("started_at", "")),
                       d.get("process_start"), str(d.get("command", "")))
        except (ValueError, KeyError, TypeError):
            return None

    def describe(self) -> str:
        return f"pid {self.pid} on {self.hostname} since {self.started_at}" + (
            f" ({self.command})" if self.command else "")


class BuildLocked(RuntimeError):
    """Another build holds the output folder's lock."""

    def __init__(self, path: Path, holder: LockInfo | None, why: str):
        self.path, self.holder = Path(path), holder
        who = holder.describe() if holder else "an unknown holder"
        super().__init__(f"{path.parent} is being built by {who}: {why}")


def process_start_time(pid: int) -> float | None:
    """Start time of `pid` in clock ticks since boot (Linux), None where unknown."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    # field 22 (starttime); the command name in field 2 may hold spaces, so split after ')'
    return float(stat.rsplit(")", 1)[1].split()[19])


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:   # exists, owned by someone else
        return True
    return True


def holder_alive(info: LockInfo) -> bool:
    """True when the process named by `info` (on this host) still runs."""
    if not pid_alive(info.pid):
        return False
    now = process_start_time(info.pid)
    return info.process_start is None or now is None or now == info.process_start


class BuildLock:
    """Exclusive lock on an output folder; use as a context manager.

    >>> with BuildLock(out):      # raises BuildLocked when another build runs
    ...     ...
    """

    def __init__(self, out: str | Path, command: str = ""):
        self.path = Path(out) / LOCK_NAME
        self.command = command
        self._fd: int | None = None
        self.took_over: LockInfo | None = None   # the stale holder replaced, if any

    def acquire(self) -> "BuildLock":
        if self._fd is not None:
            raise RuntimeError(f"{self.path} is already held by this object")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = self._open_locked()
        try:
            previous = LockInfo.parse(_read_fd(fd))
            if previous is not None and previous.pid != os.getpid():
                if previous.hostname != socket.gethostname():
                    raise BuildLocked(self.path, previous,
                                      f"held from another host; delete {self.path} if that "
                                      "build is gone")
                if holder_alive(previous):
                    raise BuildLocked(self.path, previous, "its holder is still running")
                self.took_over = previous
            info = asdict(LockInfo.current(self.command))
            data = (json.dumps(info, sort_keys=True) + "\n").encode()
            os.ftruncate(fd, 0)
            os.pwrite(fd, data, 0)
            os.fsync(fd)
        except BaseException:
            os.close(fd)
            raise
        self._fd = fd
        return self

    def _open_locked(self) -> int:
        def busy(fd: int) -> None:
            raise BuildLocked(self.path, LockInfo.parse(_read_fd(fd)),
                              "a second build on the same output is refused") from None

        return flock_open(self.path, os.O_RDWR | os.O_CREAT, 0o644, blocking=False,
                          on_busy=busy)

    def release(self) -> None:
        if self._fd is None:
            return
        try:
            # Unlink while still holding the flock, so nobody can lock the doomed inode.
            self.path.unlink(missing_ok=True)
        finally:
            os.close(self._fd)   # releases the flock
            self._fd = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def __enter__(self) -> "BuildLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def flock_open(path: str | Path, flags: int, mode: int = 0o644, *, blocking: bool = True,
               on_busy: Callable[[int], None] | None = None) -> int:
    """os.open(path, flags, mode) and take an exclusive flock on it -> the fd, holding it.

    Retries until the locked inode is still the one at `path`: a holder that unlinks the
    file on release (BuildLock) or renames a new one over it (Manifest.rewrite) while we wait
    would otherwise leave us holding a lock on an orphaned inode, which guards nothing.
    blocking=False: when another process holds the flock, `on_busy(fd)` runs (it may read the
    file, or raise instead), the fd is closed and the flock's OSError (EAGAIN / EACCES) is
    raised; any other error closes the fd and propagates.
    """
    while True:
        fd = os.open(path, flags, mode)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | (0 if blocking else fcntl.LOCK_NB))
        except OSError as exc:
            try:
                if on_busy is not None and exc.errno in (errno.EAGAIN, errno.EACCES):
                    on_busy(fd)
            finally:
                os.close(fd)
            raise
        try:
            same = os.path.samestat(os.stat(path), os.fstat(fd))
        except FileNotFoundError:
            same = False
        if same:
            return fd
        os.close(fd)


def read_lock(out: str | Path) -> LockInfo | None:
    """The holder recorded in OUT/.lock (None when absent or unreadable)."""
    try:
        return LockInfo.parse((Path(out) / LOCK_NAME).read_text())
    except OSError:
        return None


def _read_fd(fd: int) -> str:
    size = os.fstat(fd).st_size
    return os.pread(fd, size, 0).decode("utf-8", "replace") if size else ""
