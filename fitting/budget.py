"""The fit's memory budget (FitConfig.memory_mb): the cached target views are the one part
of a fit's memory that a config sets freely, so a fit that would not fit its budget caches
fewer of them (and says so in its warnings, which meta.json keeps).

What a fit at R=128 holds (bench/fast.py --suite, peak RSS by phase in meta.json's
`timings.peak_rss_mb`): the process with torch, Mitsuba, the grid and the shape (~1.0-1.1 GB),
the cached views (6 MiB each at 256^2: two layers of colour, normals, depth, mask and ids,
their ray directions and the renderer's rays), and an iteration's working set (marching over
every tet, the rendered views' autograd graph, the scoring at the end: `WORK_MB_R128`, scaled
by the tet count).
"""
from __future__ import annotations

import math

from tetrapipe.pipeline.workers import address_limit_mb

#: the working set at R=128 (1.5M tets), MiB, beyond the set-up and the views: what the
#: fit adds up to its peak (the scoring at the end: 730 MB measured on the bunny under a
#: 1400 MB budget, BENCHMARKS "Fit cost on real meshes"), with a margin
WORK_MB_R128 = 850.0
TETS_R128 = 1_525_824
#: RLIMIT_AS counts address space that torch and Dr.Jit's LLVM back end reserve without
#: touching it (pipeline/workers.py): the RSS a worker's limit leaves is this much smaller
ADDRESS_RESERVE_MB = 1536
#: fewer cached views than this leave the rendered losses too few directions to be worth it
MIN_VIEWS = 8


def view_mb(resolution: int, spp: int = 1) -> float:
    """MiB one cached target view holds: 2 layers x H^2 x 30 bytes (fitting/targets.py), its
    ray directions (H^2 x 12) and the renderer's cached rays at the render resolution
    ((k H)^2 x 24, k^2 = spp)."""
    k = math.isqrt(spp)
    return (2 * resolution ** 2 * 30 + resolution ** 2 * 12 + (k * resolution) ** 2 * 24) / 2 ** 20


def work_mb(n_tets: int) -> float:
    """The iteration working set (MiB) of a grid of `n_tets` tets."""
    return WORK_MB_R128 * n_tets / TETS_R128


def resolve_budget(memory_mb: int | None) -> int | None:
    """The budget in MiB of RSS: `memory_mb` when set (0: none), else the worker's address
    limit less ADDRESS_RESERVE_MB (None where the process has no limit)."""
    if memory_mb is not None:
        return int(memory_mb) or None
    limit = address_limit_mb()
    return None if limit is None else max(1, limit - ADDRESS_RESERVE_MB)


def views_within(budget_mb: int | None, rss_mb: float | None, views: int, n_tets: int,
                 resolution: int, spp: int = 1) -> int:
    """How many of `views` cached views fit `budget_mb` on top of `rss_mb` (the process now)
    and the working set; `views` when there is no budget (or nothing is known), at least
    min(views, MIN_VIEWS)."""
    if budget_mb is None or rss_mb is None or views <= MIN_VIEWS:
        return views
    room = budget_mb - rss_mb - work_mb(n_tets)
    fit = int(room // view_mb(resolution, spp))
    return max(min(views, MIN_VIEWS), min(views, fit))
