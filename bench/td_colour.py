"""The colours TetraDiffusion extracts from an export against mesh.ply, per shape.

    .venv/bin/python bench/td_colour.py --shape cow [--resolution 128] [--preset fast]
                                        [--before-td PATH/pipeline/export/td.py] [--json FILE]

Fits one shape (one process, one thread) on make_grid(R, "quartet") (the grid an export maps
onto TD's files), writes its record, and reports the record's colour PSNR (held-out views,
fit and oracle) and, per export rule, the colour TD's extraction gives every surface vertex
(TD's Tetradata.get_mesh re-implemented: sign(sdf), crossing-edge midpoints, the plain mean of
the two exported grid colours; its save_mesh bytes: clamp(c, 0, 1) * 255 truncated to uint8)
against mesh.ply's colour there: PSNR over the surface vertices, largest difference in 1/255.
The export rules: this tree's `td.to_td`, and with --before-td another tree's (e.g. a git
worktree of the commit before a change), loaded from that file. The vertex and tet sets of
the quartet grid are TD's, so the extraction runs on our grid (same surface, our order).
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))


def td_extract(grid, sdf, deform_td, color_td):
    """TD's get_mesh on our grid in TD's [0, 1] frame -> (verts, colour float, bytes)."""
    r = grid.resolution
    tv = (grid.vertices.astype(np.float64) + 1.0) / 2.0
    s = np.sign(sdf.astype(np.float64))
    pos = tv - tv.mean(0) + 2 / (r * 2) * deform_td.astype(np.float64) * 2.0
    e = np.asarray(grid.edges, np.int64)            # unique sorted pairs: TD's unique edges
    cut = (s[e[:, 0]] > 0) != (s[e[:, 1]] > 0)
    pairs = e[cut]
    w = np.stack([s[pairs[:, 0]], -s[pairs[:, 1]]], 1)
    w = w[:, ::-1] / w.sum(1, keepdims=True)
    v = (pos[pairs] * w[:, :, None]).sum(1)
    c = (color_td.astype(np.float64)[pairs] * w[:, :, None]).sum(1)
    return v, c, (np.clip(c, 0, 1) * 255).astype(np.uint8), tv.mean(0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shape", required=True)
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--preset", default="fast")
    ap.add_argument("--before-td", help="another tree's pipeline/export/td.py or pipeline/td.py (its to_td)")
    ap.add_argument("--json")
    a = ap.parse_args()

    import torch
    import trimesh

    torch.set_num_threads(1)
    from convergence import shape_paths

    from tetrapipe.fitting.fit import fit_shape
    from tetrapipe.fitting.record import write_fit_record
    from tetrapipe.flows.presets import fit_config
    from tetrapipe.pipeline import store
    from tetrapipe.pipeline.export import td
    from tetrapipe.pipeline.grid import make_grid
    from tetrapipe.pipeline.ingest import load_shape

    rules = {"this tree": td.to_td}
    if a.before_td:
        spec = importlib.util.spec_from_file_location("td_before", a.before_td)
        mod = importlib.util.module_from_spec(spec)
        sys.modules["td_before"] = mod          # its dataclasses look their module up
        spec.loader.exec_module(mod)
        rules = {"before": mod.to_td, "after": td.to_td}
    with tempfile.TemporaryDirectory() as tmp:
        path = shape_paths(Path(tmp) / "shapes")[a.shape]
        shape = load_shape(path)
        grid = make_grid(a.resolution, boundary="quartet")
        cfg = fit_config(a.preset, resolution=a.resolution)
        t0 = time.perf_counter()
        res = fit_shape(shape, grid, cfg)
        wall = time.perf_counter() - t0
        folder = Path(tmp) / "out" / a.shape
        write_fit_record(folder, shape, grid, cfg, res)
        rec = store.read_record(folder)
        ply = trimesh.load(folder / "mesh.ply", process=False)
        pv = np.asarray(ply.vertices, np.float64)
        pc = np.asarray(ply.visual.vertex_colors)[:, :3]
    doc = {"shape": a.shape, "resolution": a.resolution, "preset": a.preset, "wall_s": wall,
           "color_psnr": res.metrics["color_psnr"], "oracle_color_psnr": res.oracle["color_psnr"],
           "surface_vertices": int(len(pv)), "td": {}}
    for name, to_td in rules.items():
        s, d, c = to_td(rec.sdf, rec.deform, rec.color)
        v, col, col8, centre = td_extract(grid, s, d, c)
        assert len(v) == len(pv) and np.abs(v - ((pv + 1) / 2 - centre)).max() < 1e-4 / a.resolution
        err = col - pc / 255.0
        mse = float((err ** 2).mean())
        doc["td"][name] = {"psnr_db": 10 * np.log10(1 / max(mse, 1e-20)),
                           "max_diff_255": float(np.abs(err).max() * 255),
                           "mean_diff_255": float(np.abs(err).mean() * 255),
                           "max_byte_diff": int(np.abs(col8.astype(int) - pc.astype(int)).max())}
    print(json.dumps(doc, indent=1))
    if a.json:
        Path(a.json).write_text(json.dumps(doc, indent=1))


if __name__ == "__main__":
    main()
