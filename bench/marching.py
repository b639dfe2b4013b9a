"""Marching tets timing on the A15 grid, one thread.

Per resolution: a noisy sphere SDF, a deformation and a 3-channel colour that all require
grad (what a fitting iteration sees). Times the cached `MarchingTets` forward and
forward+backward (median after warm-up), and the same work done naively (edge table rebuilt
from all tets each call, every tet classified through advanced indexing) for the ratio.

    .venv/bin/python bench/marching.py [--res 32 64 128] [--runs 15] [--no-naive]
"""
from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

import torch

from tetrapipe.pipeline.grid import make_grid
from tetrapipe.pipeline.marching import LOCAL_EDGES, TRIANGLE_COUNT, TRIANGLE_TABLE, MarchingTets


def naive_marching_tets(vertices, tets, sdf, features):
    """Reference without caching: edge table from all tets each call, all tets classified."""
    local = torch.tensor(LOCAL_EDGES)
    pairs = tets[:, local].reshape(-1, 2).sort(dim=1).values
    n = len(vertices)
    keys, tet_edges = torch.unique(pairs[:, 0] * n + pairs[:, 1], return_inverse=True)
    edges = torch.stack([keys // n, keys % n], dim=1)
    tet_edges = tet_edges.view(-1, 6)
    with torch.no_grad():
        inside = sdf < 0
        cut = inside[edges[:, 0]] != inside[edges[:, 1]]
        edge_to_vert = torch.cumsum(cut.long(), 0) - 1
        code = (inside[tets].long() * torch.tensor([1, 2, 4, 8])).sum(1)
        count = torch.as_tensor(TRIANGLE_COUNT)[code]
        tris = torch.as_tensor(TRIANGLE_TABLE)[code]  # (T, 2, 3)
        rows = torch.arange(len(tets))[:, None, None].expand_as(tris)
        keep = torch.arange(2)[None, :] < count[:, None]
        faces = edge_to_vert[tet_edges[rows[keep], tris[keep]]]
    a, b = edges[cut, 0], edges[cut, 1]
    s_a, s_b = sdf[a][:, None], sdf[b][:, None]
    w_a, w_b = s_b / (s_b - s_a), -s_a / (s_b - s_a)
    return vertices[a] * w_a + vertices[b] * w_b, faces, features[a] * w_a + features[b] * w_b


def _inputs(grid, seed=0):
    g = torch.Generator().manual_seed(seed)
    base = torch.as_tensor(grid.vertices)
    deform = (torch.rand(base.shape, generator=g) - 0.5) * (0.4 * grid.spacing)
    # Bumpy sphere: per-vertex noise of a quarter cell (std), scaled with R.
    sdf = base.norm(dim=1) - 0.6 + 0.25 * grid.spacing * torch.randn(len(base), generator=g)
    colour = torch.rand(len(base), 3, generator=g)
    return base, deform.requires_grad_(), sdf.requires_grad_(), colour.requires_grad_()


def _time(fn, runs, warmup=2):
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e3


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--res", type=int, nargs="+", default=[32, 64, 128])
    parser.add_argument("--runs", type=int, default=15)
    parser.add_argument("--no-naive", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} thread, "
          f"{os.cpu_count()} CPUs, {platform.machine()}")
    header = (f"{'R':>4} {'grid V':>8} {'grid T':>9} {'out V':>7} {'out F':>7} "
              f"{'build ms':>9} {'fwd ms':>7} {'fwd+bwd ms':>10} {'naive f+b ms':>12} {'ratio':>6}")
    print(header)
    for res in args.res:
        grid = make_grid(res)
        base, deform, sdf, colour = _inputs(grid)
        tets = torch.as_tensor(grid.tets)
        t0 = time.perf_counter()
        mt = MarchingTets.from_grid(grid)
        build = (time.perf_counter() - t0) * 1e3

        def forward():
            with torch.no_grad():
                return mt(base + deform, sdf, colour)

        def forward_backward(fn=mt):
            verts, faces, feats = fn(base + deform, sdf, colour)
            (verts.square().sum() + feats.sum()).backward()
            return verts, faces

        verts, faces = forward_backward()
        fwd = _time(forward, args.runs)
        fwd_bwd = _time(forward_backward, args.runs)
        naive = ratio = float("nan")
        if not args.no_naive:
            def naive_fn(pos, s, c):
                return naive_marching_tets(pos, tets, s, c)

            nv, nf = forward_backward(naive_fn)
            # Same table, same tet order: the very same mesh.
            assert torch.equal(nv, verts) and torch.equal(nf, faces)
            naive = _time(lambda: forward_backward(naive_fn), max(3, args.runs // 3), warmup=1)
            ratio = naive / fwd_bwd
        print(f"{res:>4} {len(grid.vertices):>8} {len(grid.tets):>9} {len(verts):>7} "
              f"{len(faces):>7} {build:>9.1f} {fwd:>7.1f} {fwd_bwd:>10.1f} {naive:>12.1f} "
              f"{ratio:>6.1f}")


if __name__ == "__main__":
    main()
