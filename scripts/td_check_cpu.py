"""Run TetraDiffusion's own data loading on a CPU, in a TD checkout prepared as README's
"Using the data with TetraDiffusion" says (its tetrahedra/<R>/ from `tetrapipe export
--with-hierarchy`, lib/all.csv merged, config/path.yaml from td_path.yaml).

    cd TetraDiffusion && python /path/to/tetrapipe/scripts/td_check_cpu.py

Needs TD's imports for its loader and network (torch, numpy, pandas, tqdm, omegaconf,
einops, ...); not tetrapipe. It builds TD's MeshLoader (its sample glob, all.csv assert,
masking, grid pruning through the up/down tables, statistics) with the CUDA device replaced
by the CPU, reads one item, and applies TD's TetraConv with every table of the hierarchy.
Training itself (lib/Trainer.py: accelerate, wandb, torch.compile'd UVIT) needs CUDA.
"""
from __future__ import annotations

import sys
import time

sys.path.insert(0, ".")

import torch  # noqa: E402
from omegaconf import OmegaConf  # noqa: E402


class _OneProcess:
    """The two members of accelerate's Accelerator that MeshLoader uses."""

    is_main_process = True

    def wait_for_everyone(self) -> None:
        pass


def main() -> int:
    from lib.ops.TetraConv import TetraConv
    from lib.Tetradata import MeshLoader

    cfg = OmegaConf.merge(OmegaConf.load("config/config.yaml"), OmegaConf.load("config/path.yaml"))
    t = time.perf_counter()
    ds = MeshLoader(config=cfg, device="cpu", cuda_device="cpu", accelerator=_OneProcess())
    print(f"MeshLoader: {len(ds)} samples, grid_res {cfg.dataset.grid_res}, cube_range "
          f"{list(cfg.dataset.cube_range)}, vertices per level {[len(v) for v in ds.vertices]} "
          f"({time.perf_counter() - t:.1f} s)")
    x = ds[0]
    print(f"item 0: {tuple(x.shape)} {x.dtype}, finite {bool(torch.isfinite(x).all())}")
    print(f"statistics: sdf [{float(ds.sdfs_min):.3f}, {float(ds.sdfs_max):.3f}], deform "
          f"{ds.deform_min.tolist()} .. {ds.deform_max.tolist()}")
    c = x.shape[1]
    feats = x[None]
    for i, nb in enumerate(ds.neighbors):            # same-level conv at every level
        conv = TetraConv(c, 8, 16, nb)
        n = len(ds.vertices[i])
        y = conv(torch.zeros(1, n, c))
        print(f"TetraConv neighbors level {i}: ({n}, {c}) -> {tuple(y.shape)}")
    y = TetraConv(c, c, 16, ds.downsample[-1], down_up=True)(feats)
    print(f"TetraConv downsample: {tuple(feats.shape)} -> {tuple(y.shape)}")
    z = TetraConv(c, c, 16, ds.upsample[-1], down_up=True)(y)
    print(f"TetraConv upsample: {tuple(y.shape)} -> {tuple(z.shape)}")
    # TD's TetraConv pads -1 to max(table) + 1: right only where that is the zero row
    n = [len(v) for v in ds.vertices]
    rule = [int(t.max()) + 1 == n[i] for i, t in enumerate(ds.neighbors)]
    rule += [int(t.max()) + 1 == n[i] for i, t in enumerate(ds.upsample)]
    rule += [int(t.max()) + 1 == n[i + 1] for i, t in enumerate(ds.downsample)]
    print(f"last-vertex rule after TD's grid pruning: {sum(rule)} of {len(rule)} tables")
    print("ok: TD's data loading runs on this export; training needs CUDA (lib/Trainer.py)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
