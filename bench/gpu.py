"""GPU checks (issue 9, section 4), one JSON document on stdout; bench/gpu.sh runs it.

    .venv/bin/python bench/gpu.py [--device cuda] [--resolution 128] [--quick]

Sections, each in a fresh process (a Mitsuba variant is per process), each with its own
time limit so one slow part cannot eat the others' budget:
- render_agree: the same mesh and cameras rendered by `llvm_ad_rgb` on the CPU and by the
  device's variant (`cuda_ad_rgb` with CUDA torch): silhouette IoU, max |depth| and mean
  |colour| difference where both hit, and how many triangle ids differ.
- fit_fast / fit_paper: `FitConfig.fast` (whole fit) and `FitConfig.paper` (its first
  iterations) at R, on the device: iterations/s, the per-iteration split, wall seconds,
  quality against the oracle, peak device memory.
- train / sample: the `paper128` TetUNet (or paper192 at R=192) on R's grid pruned to one
  ring around two oracle shapes (the paper prunes), batch 1, AdamW 1e-4 as
  `TrainConfig.paper`: training iterations/s (median of timed steps after warm-up) and
  seconds per 32-step ancestral sample, peak device memory. The paper reports 2.8 it/s
  and 3.4 s per sample on its GPU.

`--device cpu --resolution 16 --quick` runs the same code on the CPU in about a minute: the
check that the script itself works on a machine without a GPU.
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import statistics
import sys
import tempfile
import time
import traceback
from pathlib import Path

os.environ.setdefault("IGL_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))


def _peak_mb(device) -> float | None:
    import torch

    if torch.device(device).type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 2**20
    return None


def _shape(name: str, tmp: str):
    from convergence import shape_paths

    from tetrapipe.pipeline.ingest import load_shape

    return load_shape(shape_paths(Path(tmp))[name])


# ------------------------------------------------------------------------- sections
def render_once(variant: str, device: str, tmp: str, res: int) -> dict:
    import numpy as np
    import torch

    from tetrapipe.fitting.camera import CameraConfig, fixed_cameras
    from tetrapipe.fitting.render import RenderConfig, Renderer, setup_mitsuba

    cfg = RenderConfig(resolution=res, variant=variant)
    setup_mitsuba(cfg)
    shape = _shape("bunny", tmp)
    cams = fixed_cameras(4, CameraConfig(radius=3.2, resolution=res))
    r = Renderer(cfg)
    v = torch.as_tensor(shape.vertices, dtype=torch.float32, device=device)
    f = torch.as_tensor(shape.faces, dtype=torch.long, device=device)
    c = torch.as_tensor(np.asarray(shape.color_at_points(shape.vertices)), device=device)
    with torch.no_grad():
        out = r.render(v, f, c, cams)
    path = Path(tmp) / f"render_{variant}.npz"
    np.savez(path, mask=out.mask.cpu().numpy(), depth=out.depth.cpu().numpy(),
             color=out.color.cpu().numpy(), prim=out.prim_ids.cpu().numpy())
    return {"variant": variant, "file": str(path)}


def fit_bench(preset: str, device: str, tmp: str, resolution: int, quick: bool) -> dict:
    from tetrapipe.fitting.fit import fit_shape
    from tetrapipe.flows.presets import fit_config
    from tetrapipe.pipeline.grid import make_grid

    kw = dict(resolution=resolution, device=device)
    if preset == "paper":   # its first iterations only: the speed, not the converged quality
        kw.update(iters_stage1=10 if quick else 60, iters_stage2=10 if quick else 60,
                  views=8 if quick else 96)
    if quick:
        kw.update(views=8, heldout_views=2, metric_samples=20_000, iters_stage1=10, iters_stage2=10)
    cfg = fit_config(preset, **kw)
    shape = _shape("car", tmp)
    t0 = time.perf_counter()
    r = fit_shape(shape, make_grid(resolution), cfg)
    wall = time.perf_counter() - t0
    split = r.timings["per_iteration_ms"]
    per_it = sum(split.values()) / 1e3
    return {"preset": preset, "R": resolution, "iterations": r.iterations, "wall_s": wall,
            "iterations_per_s": 1.0 / per_it if per_it else None, "split_ms": split,
            "chamfer_l1": r.metrics["chamfer_l1"], "oracle_chamfer_l1": r.oracle["chamfer_l1"],
            "color_psnr": r.metrics["color_psnr"], "peak_device_mb": _peak_mb(device)}


def train_bench(device: str, tmp: str, resolution: int, quick: bool) -> dict:
    import numpy as np
    import torch

    from tetrapipe.diffusion.process import Diffusion
    from tetrapipe.diffusion.train import default_model_factory, diffusion_config, make_pruning
    from tetrapipe.fitting.oracle import oracle_sdf
    from tetrapipe.flows.presets import train_configs
    from tetrapipe.pipeline.dataset import normalize
    from tetrapipe.pipeline.grid import make_grid

    dev = torch.device(device)
    grid = make_grid(resolution)
    raws = []
    for name in ("car", "chair"):
        s = _shape(name, tmp)
        sdf = oracle_sdf(s, grid)
        col = np.asarray(s.color_at_points(grid.vertices), np.float32)
        raws.append(np.concatenate([np.sign(sdf)[:, None], np.zeros((len(sdf), 3)), col], 1))
    data = normalize(np.stack(raws).astype(np.float32), 2.0)
    model_name = "toy" if quick else ("paper192" if resolution == 192 else "paper128")
    mcfg = train_configs("toy" if quick else "paper", resolution)[1]
    pruning = make_pruning(mcfg, resolution, 1, sdf=data[..., 0])
    model = default_model_factory(mcfg, resolution, pruning).to(dev).train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    diffusion = Diffusion(diffusion_config(resolution))
    x = torch.from_numpy(data[:, pruning.index]).to(dev)
    gen = torch.Generator().manual_seed(0)
    times = []
    for k in range(4 if quick else 25):
        if dev.type == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        loss = diffusion.loss(model, x[k % 2:k % 2 + 1], generator=gen)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        if dev.type == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    step_s = statistics.median(times[2:])
    model.eval()
    samples = []
    with torch.no_grad():
        for k in range(1 if quick else 3):
            t0 = time.perf_counter()
            diffusion.sample(model, (1, x.shape[1], x.shape[2]), 4 if quick else 32,
                                 generator=torch.Generator().manual_seed(k), device=dev)
            if dev.type == "cuda":
                torch.cuda.synchronize()
            samples.append(time.perf_counter() - t0)
    return {"model": model_name,
            "R": resolution, "kept_vertices": int(len(pruning.index)),
            "parameters": int(sum(p.numel() for p in model.parameters())),
            "train_iterations_per_s": 1.0 / step_s, "seconds_per_sample": statistics.median(samples),
            "sample_steps": 4 if quick else 32, "peak_device_mb": _peak_mb(device),
            "paper_reference": {"train_iterations_per_s": 2.8, "seconds_per_sample": 3.4}}


# ------------------------------------------------------------------------- driver
def _child(fn_name: str, args: tuple, q) -> None:
    try:
        import torch
        torch.set_num_threads(1)
        q.put({"ok": globals()[fn_name](*args)})
    except Exception:
        q.put({"error": traceback.format_exc(limit=8)})


def _run(fn_name: str, args: tuple, limit_s: float) -> dict:
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_child, args=(fn_name, args, q))
    t0 = time.perf_counter()
    p.start()
    try:
        res = q.get(timeout=limit_s)
    except Exception:
        p.kill()
        res = {"error": f"timed out after {limit_s:.0f} s"}
    p.join(timeout=10)
    res["seconds"] = time.perf_counter() - t0
    return res


def _compare(a: str, b: str) -> dict:
    import numpy as np

    x, y = np.load(a, allow_pickle=False), np.load(b, allow_pickle=False)
    ma, mb = x["mask"][:, 0, ..., 0] > 0.5, y["mask"][:, 0, ..., 0] > 0.5
    both = ma & mb
    union = (ma | mb).sum()
    da, db = x["depth"][:, 0, ..., 0], y["depth"][:, 0, ..., 0]
    ca, cb = x["color"][:, 0], y["color"][:, 0]
    return {"silhouette_iou": float(both.sum() / union) if union else 1.0,
            "max_depth_diff": float(np.abs(da - db)[both].max()) if both.any() else None,
            "mean_color_diff": float(np.abs(ca - cb)[both].mean()) if both.any() else None,
            "prim_id_mismatch": float((x["prim"][:, 0] != y["prim"][:, 0]).mean())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args()
    out: dict = {"device": a.device, "resolution": a.resolution, "quick": a.quick}
    t_all = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        try:
            import torch
            out["torch"] = torch.__version__
            out["device_name"] = (torch.cuda.get_device_name(0) if a.device.startswith("cuda")
                                  and torch.cuda.is_available() else "cpu")
        except Exception as exc:  # report, do not die: the JSON must come out
            out["device_name"] = f"unknown ({exc})"
        # on a CPU-only check both sides are the LLVM variant (the comparison then only
        # proves the script runs)
        gpu_variant = "cuda_ad_rgb" if a.device.startswith("cuda") else "llvm_ad_rgb"
        r_cpu = _run("render_once", ("llvm_ad_rgb", "cpu", tmp, 256), 90)
        r_gpu = _run("render_once", (gpu_variant, a.device, tmp, 256), 90)
        if "ok" in r_cpu and "ok" in r_gpu:
            out["render_agree"] = {"variants": ["llvm_ad_rgb", gpu_variant],
                                   **_compare(r_cpu["ok"]["file"], r_gpu["ok"]["file"])}
        else:
            out["render_agree"] = {"error": r_cpu.get("error") or r_gpu.get("error")}
        for preset, limit in (("fast", 150), ("paper", 120)):
            res = _run("fit_bench", (preset, a.device, tmp, a.resolution, a.quick), limit)
            out[f"fit_{preset}"] = res.get("ok", res)
        res = _run("train_bench", (a.device, tmp, a.resolution, a.quick), 150)
        out["train_sample"] = res.get("ok", res)
    out["total_s"] = time.perf_counter() - t_all
    print(json.dumps(out, indent=1, default=str))


if __name__ == "__main__":
    main()
