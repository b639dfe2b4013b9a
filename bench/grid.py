"""Time A15 grid generation and the on-disk cache.

    .venv/bin/python bench/grid.py [R ...]        (default: 32 64 128)

Prints, per resolution: counts, generation time without cache (best of 3 for R < 128),
the first make_grid call (generate + write the cache file), the second (read + validate).
"""
from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tetrapipe.pipeline import grid as G  # noqa: E402


def timed(fn, repeat: int = 1) -> tuple[float, object]:
    best, out = float("inf"), None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def main(resolutions: list[int]) -> None:
    G.a15_tile()  # one-off qhull call (~10 ms), not part of any resolution's time
    print(f"{'R':>4} {'boundary':>8} {'V':>8} {'T':>9} {'build s':>8} {'write s':>8} "
          f"{'read s':>7} {'MB':>6}")
    with tempfile.TemporaryDirectory() as tmp:
        for r in resolutions:
            for boundary in G.BOUNDARIES:
                build, g = timed(lambda: G.build_grid(r, boundary), 1 if r >= 128 else 3)
                write, _ = timed(lambda: G.make_grid(r, cache_dir=tmp, boundary=boundary))
                read, _ = timed(lambda: G.make_grid(r, cache_dir=tmp, boundary=boundary))
                mb = G.cache_path(r, tmp, boundary).stat().st_size / 2 ** 20
                print(f"{r:>4} {boundary:>8} {g.num_vertices:>8} {g.num_tets:>9} {build:>8.3f} "
                      f"{write:>8.3f} {read:>7.3f} {mb:>6.1f}", flush=True)


if __name__ == "__main__":
    main([int(a) for a in sys.argv[1:]] or [32, 64, 128])
