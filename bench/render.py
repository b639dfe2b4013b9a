"""Renderer benchmark: forward + backward time per render call, both backends, one run.

    .venv/bin/python bench/render.py [--runs 7] [--views 1] [--res 128 256] [--faces 10000 50000]
    .venv/bin/python bench/render.py --accuracy

A torus near the requested face count is re-tessellated every call (a few different counts
in rotation), as marching tets changes the mesh every iteration. The loss touches every
output (colour, both normals, depth, mask, both layers). Reported: median of `runs` timed
calls after warm-up calls, the mean per-stage split ('raycast' is the whole Dr.Jit
pass for the drjit backend), how many Dr.Jit kernels were compiled during the timed calls
(0 = no recompilation while the counts change), and the first call's time and compiled
kernels (Dr.Jit's disk cache, ~/.drjit, makes this small after the first process).

--accuracy: silhouette gradient d(sum mask)/d(scale) of each layer over the central
finite difference (step 1%) of the supersampled coverage (spp 64, no antialias), on tori
of growing density, for both backends and three silhouette-walk limits (1: only the
triangle seen at the pixel, like nvdiffrast).
"""
from __future__ import annotations

import argparse
import math
import platform
import statistics
import time

import torch
import trimesh

from tetrapipe.fitting.camera import CameraConfig, sample_cameras
from tetrapipe.fitting.raycast import kernel_stats
from tetrapipe.fitting.render import RenderConfig, Renderer


def torus_meshes(faces: int, n: int = 4) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """n tori with about `faces` triangles each, all with different counts."""
    out = []
    base = math.sqrt(faces / 4.0)             # F = 2 * major * minor, major = 2 * minor
    for k in range(n):
        minor = int(round(base * (1.0 + 0.03 * (k - n / 2))))
        g = trimesh.creation.torus(major_radius=0.6, minor_radius=0.25,
                                   major_sections=2 * minor, minor_sections=minor)
        g.apply_transform(trimesh.transformations.rotation_matrix(0.7, [1, 0, 0]))
        out.append((torch.tensor(g.vertices, dtype=torch.float32),
                    torch.tensor(g.faces, dtype=torch.long)))
    return out


def one_call(r: Renderer, v0, f, cams, timings):
    v = v0.clone().requires_grad_(True)
    c = (v0 * 0.5 + 0.5).requires_grad_(True)
    t0 = time.perf_counter()
    out = r.render(v, f, c, cams, timings=timings)
    loss = (out.color.abs().sum() + out.normal.abs().sum() + out.flat_normal.abs().sum()
            + out.depth.sum() + out.mask.sum())
    t1 = time.perf_counter()
    loss.backward()
    t2 = time.perf_counter()
    timings["backward"] = timings.get("backward", 0.0) + (t2 - t1)
    return t2 - t0


def bench(backend: str, res: int, faces: int, views: int, runs: int) -> dict:
    r = Renderer(RenderConfig(resolution=res, backend=backend))
    meshes = torus_meshes(faces)
    cams = sample_cameras(views, CameraConfig(radius=3.0, radius_jitter=0.0), seed=0)
    t0 = time.perf_counter()
    _, ks0 = kernel_stats(one_call, r, *meshes[0], cams, {})   # warm-up: kernels, caches
    first = time.perf_counter() - t0
    one_call(r, *meshes[1], cams, {})
    times, compiled = [], 0
    split: dict[str, float] = {}
    for i in range(runs):
        v, f = meshes[i % len(meshes)]
        dt, ks = kernel_stats(one_call, r, v, f, cams, split)
        compiled += sum(not k["cache_hit"] for k in ks)
        times.append(dt)
    return {"backend": backend, "res": res, "faces": int(sum(len(m[1]) for m in meshes)
                                                         / len(meshes)),
            "views": views, "median_s": statistics.median(times), "min_s": min(times),
            "split_ms": {k: 1e3 * v / runs for k, v in split.items()}, "compiled": compiled,
            "first_s": first, "first_compiled": sum(not k["cache_hit"] for k in ks0)}


def accuracy(res_list=(64, 128), faces_list=(3_000, 44_000), n_cams=3) -> None:
    print("| faces | res | backend | aa_max_walk | grad / FD, layer 0 | layer 1 |")
    print("|---|---|---|---|---|---|")
    cams = sample_cameras(n_cams, CameraConfig(radius=2.8, radius_jitter=0.0), seed=5)
    for faces in faces_list:
        v0, f = torus_meshes(faces, 1)[0]
        for res in res_list:
            ref_r = Renderer(RenderConfig(resolution=res, spp=64, antialias=False))
            with torch.no_grad():
                cov = [[ref_r.render(v0 * s, f, torch.ones_like(v0), [c]).mask[0]
                        .sum(dim=(1, 2, 3)).double() for s in (1.01, 0.99)] for c in cams]
            refs = [(a - b) / 0.02 for a, b in cov]
            for backend in ("torch", "drjit"):
                for walk in (1, 8, 64):
                    r = Renderer(RenderConfig(resolution=res, backend=backend, aa_max_walk=walk))
                    ratios = []
                    for c, ref in zip(cams, refs):
                        s = torch.tensor(1.0, requires_grad=True)
                        out = r.render(v0 * s, f, torch.ones_like(v0), [c])
                        ratios.append([float(torch.autograd.grad(out.mask[0, l].sum(), s,
                                                                 retain_graph=True)[0])
                                       / float(ref[l]) for l in range(2)])
                    cols = [" ".join(f"{x[l]:.3f}" for x in ratios) for l in range(2)]
                    print(f"| {len(f)} | {res} | {backend} | {walk} | {cols[0]} | {cols[1]} |",
                          flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=7)
    ap.add_argument("--views", type=int, default=1)
    ap.add_argument("--res", type=int, nargs="+", default=[128, 256])
    ap.add_argument("--faces", type=int, nargs="+", default=[10_000, 50_000])
    ap.add_argument("--backends", nargs="+", default=["torch", "drjit"])
    ap.add_argument("--accuracy", action="store_true", help="silhouette gradients vs FD")
    a = ap.parse_args()
    if a.accuracy:
        accuracy()
        return
    print(f"# {platform.processor() or platform.machine()}, torch {torch.__version__}, "
          f"threads 1, views/call {a.views}, median of {a.runs}")
    print("| backend | res | faces | median s | min s | mean split ms: raycast / shading / "
          "antialias / backward | kernels compiled (timed calls) | first call s (kernels "
          "compiled) |")
    print("|---|---|---|---|---|---|---|---|")
    for res in a.res:
        for faces in a.faces:
            for b in a.backends:
                m = bench(b, res, faces, a.views, a.runs)
                s = m["split_ms"]
                split = " / ".join(f"{s.get(k, 0.0):.0f}" for k in
                                   ("raycast", "shading", "antialias", "backward"))
                print(f"| {b} | {res} | {m['faces']} | {m['median_s']:.3f} | "
                      f"{m['min_s']:.3f} | {split} | {m['compiled']} | {m['first_s']:.3f} "
                      f"({m['first_compiled']}) |", flush=True)


if __name__ == "__main__":
    main()
