"""TetraConv forward + backward against torch Conv3d (3x3x3) over the same number of cells.

One thread. The TetraConv runs on the A15 grid's neighbour table (self + 15 bins) at
resolution R; the Conv3d on a D^3 volume with D^3 closest to the grid's vertex count,
same channels, batch and dtype. Each timed call is forward + backward (input, weight and
bias gradients) of ``(y * g).sum()`` with a fixed g. All variants are timed round-robin
(one call of each per round) so that the shared machine's load hits them alike; the
median per variant is reported with its ratio to Conv3d in the same dtype.

Variants:
- conv3d:          torch.nn.functional.conv3d (oneDNN), NCDHW
- dense:           one gather into (B, N, 16, C), one matmul, autograd backward
- chunked:         `tetrapipe.diffusion.tetraconv.tetra_conv` (the default), cache-sized chunks
- chunked-<bytes>: the same with another chunk size
- shuffled:        chunked, vertices numbered in a random order instead of the grid's Morton
                   order (gather locality)
- lexicographic:   chunked, vertices numbered in x, y, z order

    .venv/bin/python bench/tetraconv.py [--res 64] [--channels 64] [--batch 1] [--rounds 9]
                                        [--dtype float32 bfloat16]
"""
from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

import numpy as np
import torch
import torch.nn.functional as F

from tetrapipe.diffusion.hierarchy import build_hierarchy
from tetrapipe.diffusion.neighbors import lattice_coords
from tetrapipe.diffusion.tetraconv import CPU_CHUNK_BYTES, tetra_conv, tetra_conv_dense


def relabel(table: np.ndarray, order: np.ndarray) -> np.ndarray:
    """The same neighbour table with vertex `order[j]` renumbered j (rows and entries)."""
    new_id = np.empty_like(order)
    new_id[order] = np.arange(len(order))
    t = table[order]
    return np.where(t >= 0, new_id[np.maximum(t, 0)], -1)


def variants(table: np.ndarray, grid, chunk_sizes: list[int]) -> dict[str, tuple[np.ndarray, dict]]:
    rng = np.random.default_rng(0)
    p = lattice_coords(grid)
    out = {"dense": (table, {"dense": True}),
           "chunked": (table, {})}
    for cb in chunk_sizes:
        if cb != CPU_CHUNK_BYTES:
            out[f"chunked-{cb >> 10}KiB"] = (table, {"chunk_bytes": cb})
    out["shuffled"] = (relabel(table, rng.permutation(len(table))), {})
    out["lexicographic"] = (relabel(table, np.lexsort(p.T[::-1])), {})
    return out


def run(res: int, channels: int, batch: int, dtype: torch.dtype, rounds: int,
        chunk_sizes: list[int]) -> list[dict]:
    h = build_hierarchy([res])
    grid, table = h.levels[0].grid, h.levels[0].neighbors
    n, k, c = table.shape[0], table.shape[1], channels
    d = int(round(n ** (1.0 / 3.0)))
    gen = torch.Generator().manual_seed(0)

    def leaf(*shape, scale=1.0):
        return (torch.randn(*shape, generator=gen) * scale).to(dtype).requires_grad_()

    x = leaf(batch, n, c)
    w = leaf(c, k * c, scale=1.0 / np.sqrt(k * c))
    b = leaf(c)
    gy = torch.randn(batch, n, c, generator=gen).to(dtype)
    xc = leaf(batch, c, d, d, d)
    wc = leaf(c, c, 3, 3, 3, scale=1.0 / np.sqrt(27 * c))
    bc = leaf(c)
    gc = torch.randn(batch, c, d, d, d, generator=gen).to(dtype)

    calls = {}

    def conv3d():
        y = F.conv3d(xc, wc, bc, padding=1)
        y.backward(gc)
    calls["conv3d"] = conv3d

    for name, (t, opt) in variants(table, grid, chunk_sizes).items():
        tt = torch.as_tensor(t)
        if opt.get("dense"):
            def fn(tt=tt):
                tetra_conv_dense(x, tt, w, b).backward(gy)
        else:
            def fn(tt=tt, cb=opt.get("chunk_bytes")):
                tetra_conv(x, tt, w, b, chunk_bytes=cb).backward(gy)
        calls[name] = fn

    # correctness guard: the chunked op equals the dense reference on this input
    y1 = tetra_conv(x, torch.as_tensor(table), w, b).detach().float()
    y2 = tetra_conv_dense(x, torch.as_tensor(table), w, b).detach().float()
    tol = 1e-4 if dtype == torch.float32 else 5e-2
    err = float((y1 - y2).abs().max() / y2.abs().max())
    assert err < tol, f"chunked TetraConv differs from the dense reference: {err}"

    for fn in calls.values():          # warm-up
        fn()
    times = {name: [] for name in calls}
    for _ in range(rounds):
        for name, fn in calls.items():
            for t in (x, w, b, xc, wc, bc):
                t.grad = None
            t0 = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t0)
    base = statistics.median(times["conv3d"])
    rows = []
    for name, ts in times.items():
        med = statistics.median(ts)
        rows.append({"variant": name, "dtype": str(dtype).replace("torch.", ""), "res": res,
                     "cells": n if name != "conv3d" else d ** 3, "channels": c, "batch": batch,
                     "median_ms": med * 1e3, "min_ms": min(ts) * 1e3, "ratio": med / base})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--res", type=int, nargs="+", default=[64])
    ap.add_argument("--channels", type=int, nargs="+", default=[64])
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--rounds", type=int, default=9)
    ap.add_argument("--dtype", nargs="+", default=["float32", "bfloat16"])
    ap.add_argument("--chunk-kib", type=int, nargs="*", default=[256, 4096])
    args = ap.parse_args()
    torch.set_num_threads(1)
    print(f"# {platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch "
          f"{torch.__version__}, threads {torch.get_num_threads()}, load {os.getloadavg()[0]:.1f}")
    print("| variant | dtype | R | cells | C | B | median ms | min ms | x Conv3d |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|")
    for dt in args.dtype:
        for res in args.res:
            for c in args.channels:
                for r in run(res, c, args.batch, getattr(torch, dt), args.rounds,
                             [kib << 10 for kib in args.chunk_kib]):
                    print(f"| {r['variant']} | {r['dtype']} | {r['res']} | {r['cells']:,} | "
                          f"{r['channels']} | {r['batch']} | {r['median_ms']:.1f} | "
                          f"{r['min_ms']:.1f} | {r['ratio']:.2f} |", flush=True)


if __name__ == "__main__":
    main()
