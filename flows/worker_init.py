"""What each fitting worker process sets at start-up beyond tetrapipe.pipeline.workers' own (one-thread
torch and BLAS, memory limit, orphan check): Dr.Jit's thread pool, which the library layer
must not name (pipeline has no renderer).

`WORKER_INITIALIZERS` goes into pipeline.workers.WorkerConfig(initializers=...) for the
build's process runner; `init_worker` is the same set-up for a Dask worker's preload:

    dask worker ... --preload "from tetrapipe.flows.worker_init import init_worker; init_worker(orphan_check_s=0)"
"""
from __future__ import annotations

import drjit

from tetrapipe.pipeline import workers


def limit_drjit_threads() -> None:
    """Dr.Jit's LLVM thread pool to one thread (one fitting process per core: the pool and
    torch's fight otherwise, 1.5-30x slower; see tetrapipe.fitting.raycast.init_mitsuba)."""
    drjit.set_thread_count(1)


#: the renderer's start-up settings of a fitting worker (tetrapipe.pipeline.workers.WorkerConfig)
WORKER_INITIALIZERS = (limit_drjit_threads,)


def init_worker(single_thread: bool = True, orphan_check_s: float = 1.0,
                preload: tuple[str, ...] = (), memory_limit_mb: int | None = 0) -> None:
    """tetrapipe.pipeline.workers.init_worker with WORKER_INITIALIZERS (when single_thread): for
    workers started by hand or by compose, e.g. a Dask worker's --preload."""
    workers.init_worker(single_thread, orphan_check_s, preload, memory_limit_mb,
                        initializers=WORKER_INITIALIZERS if single_thread else ())
