"""How fragmented are sampled meshes? Components and the largest piece's share of the area.

    .venv/bin/python bench/sample_components.py SAMPLES [SAMPLES ...] [--reference DIR]

Per folder of `sample_*.ply` (what `tetrapipe sample` and bench/generalise.py write; or any
folder of meshes with --reference style names), the median and quartiles of
`tetrapipe.pipeline.surface_metrics.mesh_components` (faces joined through shared vertices) and of
`largest_component_share` (area of the largest component / total area: 1.0 for one
piece). The point-cloud metrics of `tetrapipe evaluate` barely see fragmentation (a chair in
30 pieces and the same chair whole have nearly the same 2,048-point cloud); this does.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from tetrapipe.pipeline.meshio import read_mesh
from tetrapipe.pipeline.surface_metrics import largest_component_share, mesh_components


def folder_stats(folder: Path, pattern: str = "sample_*.ply") -> dict:
    comps, shares = [], []
    for p in sorted(folder.glob(pattern)):
        v, f = read_mesh(p)
        comps.append(mesh_components(v, f))
        shares.append(largest_component_share(v, f))
    if not comps:
        raise SystemExit(f"{folder}: no {pattern}")
    q = lambda x: [float(np.percentile(x, k)) for k in (25, 50, 75)]  # noqa: E731
    return {"folder": str(folder), "meshes": len(comps), "components_q": q(comps),
            "largest_share_q": q(shares)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("folders", type=Path, nargs="+")
    ap.add_argument("--pattern", default="sample_*.ply", help="mesh file glob in each folder")
    a = ap.parse_args(argv)
    print(f"{'folder':60s} {'n':>3s}  components (q25 / median / q75)   largest share")
    for folder in a.folders:
        s = folder_stats(folder, a.pattern)
        c, sh = s["components_q"], s["largest_share_q"]
        print(f"{str(folder)[-60:]:60s} {s['meshes']:3d}  {c[0]:6.0f} / {c[1]:6.0f} / {c[2]:6.0f}"
              f"      {sh[0]:.3f} / {sh[1]:.3f} / {sh[2]:.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
