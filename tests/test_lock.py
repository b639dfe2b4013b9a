"""OUT/.lock: one build per output folder, stale locks taken over."""
from __future__ import annotations

import fcntl
import json
import os
import socket
import subprocess
import sys
import textwrap
import threading
import time

import pytest

from tetrapipe.pipeline.lock import (
    LOCK_NAME,
    BuildLock,
    BuildLocked,
    LockInfo,
    flock_open,
    holder_alive,
    process_start_time,
    read_lock,
)


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def _write_lock(out, **kw):
    info = {"pid": os.getpid(), "hostname": socket.gethostname(),
            "started_at": "2026-01-01T00:00:00+00:00", "process_start": None, "command": ""}
    info.update(kw)
    (out / LOCK_NAME).write_text(json.dumps(info))


def test_lock_records_holder_and_is_removed_on_release(tmp_path):
    with BuildLock(tmp_path, command="tetrapipe build") as lock:
        assert lock.held
        info = read_lock(tmp_path)
        assert info.pid == os.getpid() and info.hostname == socket.gethostname()
        assert info.command == "tetrapipe build" and info.started_at
        assert info.process_start == process_start_time(os.getpid())
    assert not (tmp_path / LOCK_NAME).exists()
    assert not lock.held


def test_second_lock_in_another_process_is_refused(tmp_path):
    """A live holder (another process, flock held) refuses a second build; its message names it."""
    ready = tmp_path / "ready"
    code = textwrap.dedent(f"""
        import time, pathlib
        from tetrapipe.pipeline.lock import BuildLock
        with BuildLock({str(tmp_path)!r}, command="holder"):
            pathlib.Path({str(ready)!r}).write_text("x")
            time.sleep(60)
    """)
    holder = subprocess.Popen([sys.executable, "-c", code], cwd=os.getcwd())
    try:
        deadline = time.time() + 30
        while not ready.exists():
            assert time.time() < deadline and holder.poll() is None
            time.sleep(0.05)
        with pytest.raises(BuildLocked) as err:
            BuildLock(tmp_path).acquire()
        assert err.value.holder.pid == holder.pid
        assert f"pid {holder.pid}" in str(err.value) and "refused" in str(err.value)
        # the refused attempt must leave the holder's record intact
        assert read_lock(tmp_path).pid == holder.pid
    finally:
        holder.kill()
        holder.wait()
    # kill -9 released the flock; the file still names the dead holder: taken over
    with BuildLock(tmp_path) as lock:
        assert lock.took_over is not None and lock.took_over.pid == holder.pid
        assert read_lock(tmp_path).pid == os.getpid()


def test_second_lock_in_same_process_is_refused(tmp_path):
    with BuildLock(tmp_path):
        with pytest.raises(BuildLocked):
            BuildLock(tmp_path).acquire()


def test_stale_lock_of_dead_pid_is_taken_over(tmp_path):
    dead = _dead_pid()
    _write_lock(tmp_path, pid=dead)
    with BuildLock(tmp_path) as lock:
        assert lock.took_over.pid == dead
        assert read_lock(tmp_path).pid == os.getpid()


def test_reused_pid_is_stale(tmp_path):
    """The pid is alive but its start time differs: another process got the pid."""
    parent = os.getppid()
    _write_lock(tmp_path, pid=parent, process_start=-1.0)
    assert not holder_alive(LockInfo.parse((tmp_path / LOCK_NAME).read_text()))
    with BuildLock(tmp_path) as lock:
        assert lock.took_over.pid == parent


def test_live_holder_without_flock_is_refused(tmp_path):
    parent = os.getppid()
    _write_lock(tmp_path, pid=parent, process_start=process_start_time(parent))
    with pytest.raises(BuildLocked, match="still running"):
        BuildLock(tmp_path).acquire()


def test_lock_from_another_host_is_refused_with_advice(tmp_path):
    _write_lock(tmp_path, pid=_dead_pid(), hostname="elsewhere.example")
    with pytest.raises(BuildLocked) as err:
        BuildLock(tmp_path).acquire()
    assert "elsewhere.example" in str(err.value) and str(tmp_path / LOCK_NAME) in str(err.value)


def test_garbage_lock_file_is_taken_over(tmp_path):
    (tmp_path / LOCK_NAME).write_bytes(b"\x00not json")
    with BuildLock(tmp_path) as lock:
        assert lock.took_over is None
        assert read_lock(tmp_path).pid == os.getpid()


def test_process_start_time_distinguishes_processes():
    me = process_start_time(os.getpid())
    assert me is not None and me > 0
    assert process_start_time(_dead_pid()) is None


def test_flock_open_follows_a_file_replaced_while_waiting(tmp_path):
    """A waiter whose flock is granted on an inode that was renamed away meanwhile retries on
    the file now at the path (Manifest.rewrite's case; BuildLock's unlink is the same)."""
    path = tmp_path / "f"
    path.write_text("old")
    holder = os.open(path, os.O_RDWR)
    fcntl.flock(holder, fcntl.LOCK_EX)
    got = []
    waiter = threading.Thread(target=lambda: got.append(flock_open(path, os.O_RDWR | os.O_CREAT)))
    waiter.start()
    time.sleep(0.2)   # let the waiter block on the old inode (if it is late, it opens the
    #                   new file directly: the same result, the retry unexercised)
    (tmp_path / "new").write_text("new")
    os.replace(tmp_path / "new", path)
    os.close(holder)                         # grants the old inode's flock to the waiter
    waiter.join(10)
    assert not waiter.is_alive() and len(got) == 1
    try:
        assert os.path.samestat(os.fstat(got[0]), os.stat(path))
        assert os.pread(got[0], 3, 0) == b"new"
    finally:
        os.close(got[0])


def test_flock_open_nonblocking_reports_busy_and_closes(tmp_path):
    path = tmp_path / "f"
    holder = flock_open(path, os.O_RDWR | os.O_CREAT)
    seen = []
    try:
        with pytest.raises(BlockingIOError):
            flock_open(path, os.O_RDWR, blocking=False, on_busy=seen.append)
        assert len(seen) == 1
        with pytest.raises(OSError):
            os.fstat(seen[0])                # closed after on_busy
    finally:
        os.close(holder)
