"""The hostile inputs of issue 27 (second hardening review), written to a folder so that each
refusal can be measured: `/usr/bin/time -v` on the CLI command (BENCHMARKS.md, "Hardening,
second review: bounds").

    .venv/bin/python bench/hostile_inputs.py DIR      # writes DIR/..., prints the commands

Every file is streamed (a deflate stream of zeros for the bombs), so writing them takes seconds
and little memory. The tests (tests/test_hardening2*.py) import the same makers at small sizes.
"""
from __future__ import annotations

import io
import json
import sys
import zipfile
from pathlib import Path

import numpy as np

ZERO_CHUNK = bytes(1 << 22)


def _deflated_member(zf: zipfile.ZipFile, name: str, head: bytes, zeros: int) -> None:
    """Member `name` = head + `zeros` zero bytes, deflated (streamed)."""
    info = zipfile.ZipInfo(name)
    info.compress_type = zipfile.ZIP_DEFLATED
    with zf.open(info, "w", force_zip64=True) as fh:
        fh.write(head)
        left = zeros
        while left > 0:
            n = min(left, len(ZERO_CHUNK))
            fh.write(ZERO_CHUNK[:n])
            left -= n


def npy_header(shape: tuple, dtype: str) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        buf, {"descr": np.dtype(dtype).str, "fortran_order": False, "shape": shape})
    return buf.getvalue()


def tiny_grid(path: Path, edge: float = 1e-9) -> Path:
    """Eight unused corner vertices fix the bbox, one tet with an edge of `edge` (the review's
    836-byte `tiny9.npz`: hours of `_infer_resolution` before issue 27)."""
    corners = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], np.float64)
    tet = np.array([[0.5, 0.5, 0.5], [0.5 + edge, 0.5, 0.5], [0.5, 0.5 + edge, 0.5],
                    [0.5, 0.5, 0.5 + edge]])
    np.savez(path, vertices=np.concatenate([corners, tet]), indices=np.array([[8, 9, 10, 11]]))
    return path


def grid_bomb(path: Path, n: int = 40_000_000) -> Path:
    """A deflated .npz declaring `n` float64 vertices (the review's 0.93 MB, 6.0 GB grid)."""
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as zf:
        _deflated_member(zf, "vertices.npy", npy_header((n, 3), "<f8"), n * 24)
        _deflated_member(zf, "indices.npy", npy_header((1, 4), "<i8"), 32)
    return path


def sample_bomb(path: Path, n: int = 40_000_000) -> Path:
    """A torch zip `sample.pth` re-packed with deflate whose storages declare `n` vertices
    (the review's 1.09 MB file that took import to 1.47 GB)."""
    import torch

    buf = io.BytesIO()
    torch.save([torch.zeros(1), torch.zeros(1, 3), torch.zeros(1, 3)], buf)
    src = zipfile.ZipFile(io.BytesIO(buf.getvalue()))
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as zf:
        for info in src.infolist():
            data = src.read(info)
            if "/data/" in info.filename and not info.filename.endswith(".pkl"):
                _deflated_member(zf, info.filename, b"", n * 12)
            else:
                zf.writestr(info.filename, data)
    return path


def polygon_obj(path: Path, corners: int = 6_000_000) -> Path:
    """One `f` record of `corners` corners (12 MB at 6M: 1.60 GB peak before issue 27)."""
    with open(path, "wb") as fh:
        fh.write(b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf")
        rep = b" 1 2 3" * 100_000
        for _ in range(corners // 300_000):
            fh.write(rep)
        fh.write(b"\n")
    return path


def hostile_run(folder: Path, resolution: int = 384, channels: int | None = None) -> Path:
    """A training run folder whose checkpoint.pt (weights-only, no code) claims data at
    `resolution` (384: 114 s and 10.7 GB in make_grid before issue 27) or a network of
    `channels` per level (16384: a 17 GB allocation)."""
    import torch

    from tetrapipe.diffusion.config import ModelConfig
    from tetrapipe.diffusion.process import DiffusionConfig
    from tetrapipe.diffusion.train import config_to_dict

    r = resolution
    mc = ModelConfig(resolutions=[r, r * 3 // 4 // 4 * 4, r // 2 // 4 * 4],
                     channels=[channels or 32] * 3)
    nv = r ** 3 // 8 + 15 * r * r // 16 + 9 * r // 4 + 2
    ck = {"format": 1, "step": 1, "model": {}, "ema": {}, "optimizer": {},
          "model_config": config_to_dict(mc), "train_config": {"ema_decay": 0.99},
          "diffusion_config": json.loads(json.dumps(config_to_dict(DiffusionConfig()))),
          "data": {"resolution": r, "grid_hash": "0" * 64, "num_vertices": nv,
                   "deform_bound": 2.0}}
    folder.mkdir(parents=True, exist_ok=True)
    torch.save(ck, folder / "checkpoint.pt")
    return folder


def main(argv: list[str]) -> None:
    out = Path(argv[1] if len(argv) > 1 else "hostile-inputs")
    out.mkdir(parents=True, exist_ok=True)
    tiny = tiny_grid(out / "tiny9.npz")
    tiny5 = tiny_grid(out / "tiny5.npz", edge=1e-5)
    bomb = grid_bomb(out / "grid40M.npz")
    td = out / "td"
    sample = td / "02691156" / "bomb" / "mesh_data" / "sample.pth"
    sample.parent.mkdir(parents=True, exist_ok=True)
    sample_bomb(sample)
    obj = polygon_obj(out / "polygon6M.obj")
    run384 = hostile_run(out / "run384")
    runwide = hostile_run(out / "run16384", resolution=32, channels=16384)
    grid16 = Path(__file__).resolve().parents[1] / "tests" / "data" / "td_grids" / "16_tets.npz"
    t = "/usr/bin/time -v .venv/bin/tetrapipe"
    print(f"{t} import {td} {out}/o1 --grid {tiny}")
    print(f"{t} import {td} {out}/o2 --grid {tiny5}")
    print(f"{t} import {td} {out}/o3 --grid {bomb}")
    print(f"{t} import {td} {out}/o4 --grid {grid16}")
    print(f"{t} inspect {obj}")
    print(f"{t} sample {run384} {out}/s1")
    print(f"{t} sample {runwide} {out}/s2")
    for p in (tiny, bomb, sample, obj, run384 / "checkpoint.pt"):
        print(f"# {p}: {p.stat().st_size} bytes", file=sys.stderr)


if __name__ == "__main__":
    main(sys.argv)
