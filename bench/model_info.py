"""The TetUNet presets' parameter counts, and the lossless pruning's kept fraction on a dataset.

    .venv/bin/python bench/model_info.py params [toy paper128 paper192]
    .venv/bin/python bench/model_info.py prune DATASET [--preset toy] [--split train] [--rings 1 2]

`params`: weights allocated on the meta device (no memory), the hierarchy built or read from
its cache. `prune`: per level, the core (vertices within the receptive field of a training
surface) and the kept vertices of the exact pruning (tetrapipe.diffusion.prune), and of fixed-ring
dilations with --rings. DATASET: a build output OUT or OUT/consolidated.
"""
from __future__ import annotations

import argparse

import torch

from tetrapipe.diffusion.hierarchy import build_hierarchy
from tetrapipe.diffusion.prune import prune
from tetrapipe.diffusion.unet import TetUNet
from tetrapipe.flows.presets import MODEL_PRESETS, model_config
from tetrapipe.pipeline.dataset import TetDataset


def params(names: list[str]) -> None:
    for name in names:
        cfg = model_config(name)
        h = build_hierarchy(cfg.resolutions, knn=cfg.knn)
        with torch.device("meta"):
            net = TetUNet(cfg, h)
        print(f"[{name}]\n{net.describe()}")


def pruning(dataset: str, preset: str, split: str, rings: list[int]) -> None:
    cfg = model_config(preset)
    ds = TetDataset(dataset, split, normalize=False, mask_non_surface=False)
    h = build_hierarchy(cfg.resolutions, knn=cfg.knn)
    for r in [None, *rings]:
        p = prune(h, cfg, ds.channel(0, max_rows=16), rings=r)    # streamed
        print(f"{p.stats['mode']}, {len(ds)} shapes:")
        for s in p.stats["levels"]:
            print(f"  R={s['resolution']}: core {s['core']:,}, kept {s['kept']:,} of "
                  f"{s['vertices']:,} ({100 * s['kept_fraction']:.1f}%)")
        print(f"  all levels: {100 * p.stats['kept_fraction']:.1f}% kept")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="what", required=True)
    a = sub.add_parser("params", help="parameter counts of model presets")
    a.add_argument("presets", nargs="*", default=list(MODEL_PRESETS))
    b = sub.add_parser("prune", help="kept fraction of the pruning on a dataset")
    b.add_argument("dataset")
    b.add_argument("--preset", default="toy")
    b.add_argument("--split", default="train")
    b.add_argument("--rings", type=int, nargs="*", default=[], help="also fixed-ring dilations")
    args = ap.parse_args(argv)
    if args.what == "params":
        params(args.presets)
    else:
        pruning(args.dataset, args.preset, args.split, args.rings)


if __name__ == "__main__":
    main()
