"""Dask worker preload: a fitting worker's start-up set-up (tetrapipe.flows.worker_init:
one-thread torch / BLAS / Dr.Jit) in each worker of a Dask cluster, by module name, so it
passes through a shell command line unquoted (dask-jobqueue joins `worker_extra_args`
with spaces):

    dask worker tcp://HOST:8786 --nthreads 1 --preload tetrapipe.flows.dask_preload

`tetrapipe build --runner dask` adds it to the clusters it starts (tetrapipe.flows.build:
LocalCluster's `preload`, dask-jobqueue's `worker_extra_args`, an `env` setting
DASK_DISTRIBUTED__WORKER__PRELOAD for other classes that take one).
"""
from __future__ import annotations

from tetrapipe.flows.worker_init import init_worker

#: True once this process ran the set-up (a test reads it with Client.run)
INITIALISED = False


def dask_setup(worker=None) -> None:
    """Dask's preload hook: run init_worker once per process (no orphan check: the Dask
    nanny or the batch system owns the worker's life)."""
    global INITIALISED
    if not INITIALISED:
        init_worker(orphan_check_s=0)
        INITIALISED = True
