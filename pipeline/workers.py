"""A pool of long-lived single-process workers for per-shape work (one core each).

Each slot is its own one-process `ProcessPoolExecutor` (spawn start method, initialised with
one thread for torch / BLAS, plus whatever `WorkerConfig.initializers` the caller adds, e.g.
tetrapipe.flows.worker_init's Dr.Jit limit: this library names no renderer). Recycling after
`max_tasks_per_worker` calls is the executor's own `max_tasks_per_child`.

What the standard library cannot do, and this module does by hand:
- isolation of a death: one shared N-process executor goes BrokenProcessPool for every task
  in flight when one process dies (segfault, OOM kill, kill -9); here only that slot breaks,
  it is replaced with a fresh process and the call raises `WorkerDied`, a transient error
  the caller retries, with the dead process's exit status (OOM or not);
- a per-call timeout that stops the work: `Future.result(timeout)` only stops waiting, the
  process goes on fitting; here the slot's process is SIGKILLed and replaced (WorkerTimeout);
- a memory limit (RLIMIT_AS in the initialiser) and an orphan check (a parent-watch thread:
  an executor's workers notice a dead parent only between tasks, not in a fit of hours).

`max_tasks_per_child` deadlocks on Python 3.11-3.13 when tasks queue behind a worker that
exits at its limit (CPython gh-115634: no replacement is spawned); a slot here never holds
more than its start-up probe and one call, a case that does not trigger it
(tests/test_build_flow.py recycles with and without start()).

`WorkerPool.run` blocks; it is meant to be called from N threads (e.g. Prefect's
ThreadPoolTaskRunner), each taking a free slot for the duration of one call.
"""
from __future__ import annotations

import importlib
import multiprocessing as mp
import os
import queue
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures import TimeoutError as FuturesTimeout
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Any, Callable

#: Environment for one-thread numerical libraries, set before they are imported.
SINGLE_THREAD_ENV = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
                     "NUMEXPR_NUM_THREADS": "1"}


class WorkerDied(RuntimeError):
    """The worker process running a call died; the call may be retried (transient).

    exitcode: the dead process's exit status where known (-9: SIGKILL, e.g. the kernel's OOM
    killer; -6: SIGABRT, e.g. a C++ allocation failure under the memory limit)."""

    def __init__(self, message: str, exitcode: int | None = None):
        super().__init__(message)
        self.exitcode = exitcode

    def __reduce__(self):
        return (type(self), (str(self), self.exitcode))

    @property
    def out_of_memory(self) -> bool:
        """The death looks like memory exhaustion (SIGKILL or SIGABRT)."""
        return self.exitcode in (-9, -6)


class WorkerTimeout(TimeoutError):
    """A call ran past its wall-clock limit; its worker process was killed and replaced."""


@dataclass
class WorkerConfig:
    workers: int = 1                      # processes (one core each)
    start_method: str = "spawn"           # fork would copy the parent's thread pools and locks
    single_thread: bool = True            # one thread for torch / BLAS in each worker
    max_tasks_per_worker: int | None = None   # recycle a process after this many calls
    orphan_check_s: float = 1.0           # a worker exits this soon after its parent dies
    preload: tuple[str, ...] = ()         # modules each worker imports at start-up
    memory_limit_mb: int | None = None    # address-space limit per worker (None: default_memory_limit_mb(), 0: off)
    #: called (no arguments) in each worker at start-up, after the one-thread environment and
    #: before the preloads: the caller's own libraries' settings (e.g. a renderer's thread
    #: pool). Module-level functions: they are pickled to the spawned process.
    initializers: tuple[Callable[[], None], ...] = ()


#: RLIMIT_AS of a worker by default: this fraction of physical memory (at least MIN_MEMORY_MB).
#: Measured VmPeak of a worker after a real fit (README "Running as a service"): 1.4 GB
#: smoke, 1.6 GB toy, a few GB fast; so the limit only stops runaway allocations.
MEMORY_FRACTION = 0.75
MIN_MEMORY_MB = 4096


def physical_memory_mb() -> int | None:
    try:
        return int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**20)
    except (ValueError, OSError, AttributeError):
        return None


def _proc_status_mb(key: str) -> float | None:
    try:
        with open("/proc/self/status", encoding="ascii", errors="replace") as fh:
            for line in fh:
                if line.startswith(key):
                    return int(line.split()[1]) / 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def peak_rss_mb() -> float | None:
    """This process's peak resident set (VmHWM) in MiB; None where /proc is not there."""
    return _proc_status_mb("VmHWM:")


def rss_mb() -> float | None:
    """This process's resident set now (VmRSS) in MiB; None where /proc is not there."""
    return _proc_status_mb("VmRSS:")


def address_limit_mb() -> int | None:
    """This process's soft RLIMIT_AS in MiB (what `set_memory_limit` set); None: unlimited."""
    import resource

    soft, _ = resource.getrlimit(resource.RLIMIT_AS)
    return None if soft == resource.RLIM_INFINITY else int(soft // 2**20)


def default_memory_limit_mb() -> int:
    """MEMORY_FRACTION of physical memory, at least MIN_MEMORY_MB (0: unknown, no limit)."""
    phys = physical_memory_mb()
    return max(MIN_MEMORY_MB, int(phys * MEMORY_FRACTION)) if phys else 0


def set_memory_limit(limit_mb: int | None) -> None:
    """Limit this process's address space (RLIMIT_AS) to limit_mb MiB (None/0: leave it).

    RLIMIT_AS counts reserved virtual ranges too; torch and Dr.Jit's LLVM backend reserve
    less than 1.5 GB beyond what they touch in a one-thread worker (measured VmPeak after a
    real fit, see MEMORY_FRACTION), so a limit of several GB lets fits run and turns a
    runaway allocation into MemoryError (or, in C++, an abort) instead of the kernel's OOM
    killer taking the machine's memory first. Never raised above the hard limit."""
    if not limit_mb:
        return
    import resource

    want = int(limit_mb) * 2**20
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    if hard != resource.RLIM_INFINITY:
        want = min(want, hard)
    resource.setrlimit(resource.RLIMIT_AS, (want, hard))


def init_worker(single_thread: bool = True, orphan_check_s: float = 1.0,
                preload: tuple[str, ...] = (), memory_limit_mb: int | None = 0,
                initializers: tuple[Callable[[], None], ...] = ()) -> None:
    """Worker initialiser: one-thread torch / BLAS, the caller's `initializers`, preloaded
    modules, exit when the parent is gone, an address-space limit (memory_limit_mb MiB;
    None or 0: none).

    The parent-watch thread matters after kill -9 of a build: a worker would otherwise go on
    fitting (and writing checkpoints) next to the next build's worker.
    """
    if single_thread:
        os.environ.update(SINGLE_THREAD_ENV)
        try:
            # optional: the pool also serves torch-free work
            import torch
            torch.set_num_threads(1)
        except ImportError:
            pass
    for fn in initializers:
        fn()
    if orphan_check_s > 0:
        parent = os.getppid()

        def watch() -> None:
            while os.getppid() == parent:
                time.sleep(orphan_check_s)
            os._exit(70)

        threading.Thread(target=watch, name="parent-watch", daemon=True).start()
    set_memory_limit(memory_limit_mb)
    for name in preload:
        importlib.import_module(name)


def worker_info() -> dict:
    """pid and peak resident memory (MiB) of the calling process."""
    import resource

    return {"pid": os.getpid(),
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0}


def _exitcode(procs) -> int | None:
    """The exit status of the first dead process among procs (waits briefly for it)."""
    deadline = time.monotonic() + 2.0
    for p in procs:
        try:
            while p.exitcode is None and time.monotonic() < deadline:
                p.join(0.05)
            if p.exitcode is not None:
                return p.exitcode
        except (AssertionError, ValueError, AttributeError):
            continue
    return None


class WorkerPool:
    """N single-process executors; `run(fn, *args)` executes fn in a free one.

    fn and its arguments must be picklable (module-level functions).
    """

    def __init__(self, config: WorkerConfig | None = None):
        self.config = config or WorkerConfig()
        if self.config.workers < 1:
            raise ValueError(f"workers must be >= 1, got {self.config.workers}")
        self._ctx = mp.get_context(self.config.start_method)
        self._slots: list[ProcessPoolExecutor | None] = [None] * self.config.workers
        self._free: queue.Queue[int] = queue.Queue()
        for i in range(self.config.workers):
            self._free.put(i)
        self._lock = threading.Lock()
        self._closed = False
        self.replaced = 0           # workers replaced after dying

    # -------------------------------------------------------------- slots
    @property
    def memory_limit_mb(self) -> int:
        m = self.config.memory_limit_mb
        return default_memory_limit_mb() if m is None else int(m)

    def _new_executor(self) -> ProcessPoolExecutor:
        c = self.config
        return ProcessPoolExecutor(max_workers=1, mp_context=self._ctx, initializer=init_worker,
                                   initargs=(c.single_thread, c.orphan_check_s, tuple(c.preload),
                                             self.memory_limit_mb, tuple(c.initializers)),
                                   max_tasks_per_child=c.max_tasks_per_worker or None)

    def _executor(self, slot: int) -> ProcessPoolExecutor:
        with self._lock:
            if self._closed:
                raise RuntimeError("worker pool is closed")
            if self._slots[slot] is None:
                self._slots[slot] = self._new_executor()
            return self._slots[slot]

    def _replace(self, slot: int, ex: ProcessPoolExecutor) -> None:
        with self._lock:
            if self._slots[slot] is ex:
                self._slots[slot] = None      # a fresh process starts on the next call
                self.replaced += 1
        ex.shutdown(wait=False, cancel_futures=True)

    # -------------------------------------------------------------- public
    def start(self) -> "WorkerPool":
        """Start every worker now (in parallel, without waiting), so process start-up and
        preloading overlap the caller's own set-up instead of delaying the first calls."""
        for slot in range(len(self._slots)):
            self._executor(slot).submit(os.getpid)
        return self

    def run(self, fn: Callable[..., Any], *args: Any, timeout: float | None = None,
            **kwargs: Any) -> Any:
        """Run fn(*args, **kwargs) in a worker process; blocks until a slot is free.

        Raises WorkerDied when the process died during the call (the slot gets a fresh
        process), WorkerTimeout when the call ran longer than `timeout` s (None or 0: no
        limit; its process is killed and replaced); exceptions raised by fn itself
        propagate unchanged.
        """
        slot = self._free.get()
        name = getattr(fn, "__name__", fn)
        try:
            ex = self._executor(slot)
            try:
                fut = ex.submit(fn, *args, **kwargs)
                procs = dict(getattr(ex, "_processes", None) or {})
                return fut.result(timeout=timeout or None)
            except BrokenProcessPool as exc:
                procs = {**procs, **(getattr(ex, "_processes", None) or {})}
                self._replace(slot, ex)
                code = _exitcode(procs.values())
                raise WorkerDied(f"worker process died while running {name}"
                                 + (f" (exit status {code})" if code is not None else "")
                                 + f" ({exc})", exitcode=code) from None
            except FuturesTimeout:
                if fut.done():          # finished just now
                    return fut.result()
                self._kill(slot, ex)
                raise WorkerTimeout(f"{name} ran past its {timeout:g} s limit; its worker "
                                    "process was killed") from None
        finally:
            self._free.put(slot)

    def _kill(self, slot: int, ex: ProcessPoolExecutor) -> None:
        """SIGKILL the slot's process (a call that must stop now) and replace the slot."""
        for p in list((getattr(ex, "_processes", None) or {}).values()):
            try:
                p.kill()
            except (OSError, ValueError, AttributeError):
                pass
        self._replace(slot, ex)

    def terminate(self) -> None:
        """Kill every worker process now (a build stopping on SIGTERM: in-flight calls raise
        WorkerDied at once) and close the pool."""
        with self._lock:
            self._closed = True
            slots, self._slots = self._slots, [None] * len(self._slots)
        for ex in slots:
            if ex is None:
                continue
            for p in list((getattr(ex, "_processes", None) or {}).values()):
                try:
                    p.kill()
                except (OSError, ValueError, AttributeError):
                    pass
            ex.shutdown(wait=False, cancel_futures=True)

    def pids(self) -> list[int]:
        """pids of the live worker processes (started lazily, so maybe fewer than N)."""
        out = []
        with self._lock:
            for ex in self._slots:
                procs = getattr(ex, "_processes", None) or {}
                out += [p for p in procs]
        return out

    def close(self) -> None:
        with self._lock:
            self._closed = True
            slots, self._slots = self._slots, [None] * len(self._slots)
        for ex in slots:
            if ex is not None:
                ex.shutdown(wait=True, cancel_futures=True)

    def __enter__(self) -> "WorkerPool":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
