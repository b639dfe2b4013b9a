"""The fit-cost suite (issue 28): 14 meshes of varied face count, area, holes, open sheets and
texture count, from the bundled sources and procedural ones (deterministic, written on demand).

    from suite import SUITE, suite_paths;  paths = suite_paths(Path(tmp))

| name | source | faces | what it stresses |
|---|---|---:|---|
| bunny, car, airplane, toyplane, cow, chair, motorbike | bundled (toy tree + pymeshlab) | 0.1k-11k | the BENCHMARKS set |
| cow_holes | the cow, three holes cut | 5.4k | open boundary on a closed shape |
| bunny_holes_200k | pymeshlab's bunny subdivided once, five holes | 219k | winding number / AABB cost |
| table | top + four legs, 3 textures | ~1k | large flat area (many marched faces) |
| slab | a 1.9 x 1.9 x 0.08 box, 1 texture | ~2k | the largest closed area on the grid |
| shelves | a bookcase, 5 shelves, 6 textures | ~1.7k | many parallel plates, texture count |
| sheet | an open wavy sheet, no thickness | ~20k | open area both sides of the band |
| torus_500k | a bumpy torus | 500k | face count |
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
SUITE = ("bunny,car,airplane,toyplane,cow,chair,motorbike,cow_holes,bunny_holes_200k,"
         "table,slab,shelves,sheet,torus_500k")

_PALETTE = np.array([[200, 60, 40], [40, 120, 200], [230, 190, 60], [60, 170, 90],
                     [150, 80, 170], [240, 240, 230]], np.uint8)


def _box(lo, hi, n: int = 4):
    """A closed axis-aligned box, each side an n x n grid of quads: (V, 3), (F, 3)."""
    import trimesh

    m = trimesh.creation.box(bounds=np.array([lo, hi], float))
    for _ in range(int(np.log2(n))):
        v, f = trimesh.remesh.subdivide(m.vertices, m.faces)
        m = trimesh.Trimesh(v, f, process=True)
    return np.asarray(m.vertices), np.asarray(m.faces)


def _texture(path: Path, k: int, size: int = 256) -> None:
    """A checker of palette colour k and its complement, with stripes: real texture detail."""
    from PIL import Image

    y, x = np.mgrid[:size, :size]
    check = ((x // 32 + y // 32) % 2).astype(bool)
    c0, c1 = _PALETTE[k % len(_PALETTE)], 255 - _PALETTE[k % len(_PALETTE)]
    img = np.where(check[..., None], c0, c1).astype(np.uint8)
    img[(x % 64) < 4] = 20
    Image.fromarray(img).save(path)


def _write_textured(path: Path, parts: list[tuple[np.ndarray, np.ndarray, int]]) -> Path:
    """OBJ + MTL + PNGs: parts (V, 3), (F, 3), material index; planar UVs per face (box
    projection on the two axes the face normal is least aligned with)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    mats = sorted({k for _, _, k in parts})
    mtl = []
    for k in mats:
        _texture(path.parent / f"tex{k}.png", k)
        mtl.append(f"newmtl m{k}\nKd 1 1 1\nmap_Kd tex{k}.png\n")
    (path.with_suffix(".mtl")).write_text("\n".join(mtl))
    lines = [f"mtllib {path.with_suffix('.mtl').name}"]
    faces_txt, nv, nt = [], 0, 0
    for v, f, k in parts:
        lines += ["v %.7g %.7g %.7g" % tuple(p) for p in v]
        c = v[f]
        drop = np.abs(np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0])).argmax(1)
        keep = np.array([[1, 2], [0, 2], [0, 1]])[drop]                 # (F, 2)
        uv = np.take_along_axis(c, keep[:, None, :].repeat(3, 1), axis=2) * 0.7 + 0.5
        lines += ["vt %.6f %.6f" % tuple(t) for t in uv.reshape(-1, 2)]
        faces_txt.append(f"usemtl m{k}")
        vi = f + nv + 1
        ti = np.arange(len(f) * 3).reshape(-1, 3) + nt + 1
        faces_txt += ["f %d/%d %d/%d %d/%d" % (a, ta, b, tb, cc, tc)
                      for (a, b, cc), (ta, tb, tc) in zip(vi, ti)]
        nv += len(v)
        nt += 3 * len(f)
    path.write_text("\n".join(lines + faces_txt) + "\n")
    return path


def _table() -> list:
    top = (*_box((-0.9, 0.25, -0.6), (0.9, 0.33, 0.6), 8), 0)
    legs = [(*_box((x - 0.05, -0.8, z - 0.05), (x + 0.05, 0.25, z + 0.05), 4), 1 + (i % 2))
            for i, (x, z) in enumerate([(-0.8, -0.5), (0.8, -0.5), (-0.8, 0.5), (0.8, 0.5)])]
    return [top, *legs]


def _shelves() -> list:
    parts = [(*_box((-0.6, -0.9, -0.3), (-0.56, 0.9, 0.3), 4), 0),
             (*_box((0.56, -0.9, -0.3), (0.6, 0.9, 0.3), 4), 0),
             (*_box((-0.6, -0.9, -0.3), (0.6, 0.9, -0.27), 4), 5)]
    for i, y in enumerate(np.linspace(-0.88, 0.86, 5)):
        parts.append((*_box((-0.56, y, -0.27), (0.56, y + 0.03, 0.3), 4), 1 + i % 4))
    return parts


def _sheet(n: int = 100):
    """An open wavy sheet, (n x n) quads: (V, 3), (F, 3)."""
    u, w = np.meshgrid(np.linspace(-0.9, 0.9, n + 1), np.linspace(-0.9, 0.9, n + 1))
    y = 0.15 * np.sin(3 * u) * np.cos(2 * w)
    v = np.stack([u, y, w], -1).reshape(-1, 3)
    i = np.arange(n)[:, None] * (n + 1) + np.arange(n)[None, :]
    a, b, c, d = i, i + 1, i + n + 1, i + n + 2
    f = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)])
    return v, f


def _torus(faces: int = 500_000):
    """A bumpy torus of about `faces` triangles: (V, 3), (F, 3)."""
    import trimesh

    k = int(np.sqrt(faces / 2))
    m = trimesh.creation.torus(major_radius=0.6, minor_radius=0.25, major_sections=2 * k,
                               minor_sections=k // 2)
    v = np.asarray(m.vertices)
    theta = np.arctan2(v[:, 2], v[:, 0])
    r = np.linalg.norm(v[:, [0, 2]], axis=1)
    phi = np.arctan2(v[:, 1], r - 0.6)
    bump = 1 + 0.12 * np.sin(9 * theta) * np.cos(5 * phi)
    centre = np.stack([0.6 * np.cos(theta), np.zeros_like(theta), 0.6 * np.sin(theta)], 1)
    return centre + (v - centre) * bump[:, None], np.asarray(m.faces)


def suite_paths(root: Path) -> dict[str, Path]:
    """name -> mesh path of every SUITE mesh, written (deterministically) under `root`."""
    sys.path.insert(0, str(HERE))
    from init_cost import _write_obj, make_meshes

    root = Path(root)
    out = make_meshes(root)        # the toy tree, bunny_holes_200k, cow_holes
    out["table"] = _write_textured(root / "table" / "table.obj", _table())
    out["slab"] = _write_textured(root / "slab" / "slab.obj",
                                  [(*_box((-0.95, -0.04, -0.95), (0.95, 0.04, 0.95), 16), 3)])
    out["shelves"] = _write_textured(root / "shelves" / "shelves.obj", _shelves())
    out["sheet"] = _write_obj(root / "sheet.obj", *_sheet())
    out["torus_500k"] = _write_obj(root / "torus_500k.obj", *_torus())
    return {n: out[n] for n in SUITE.split(",")}


if __name__ == "__main__":       # print the suite's face counts (and check that it loads)
    import tempfile

    sys.path.insert(0, str(HERE.parent))
    from tetrapipe.pipeline.ingest import load_shape

    with tempfile.TemporaryDirectory() as tmp:
        for name, p in suite_paths(Path(tmp)).items():
            s = load_shape(p)
            area = float(np.linalg.norm(np.cross(*(s.vertices[s.faces[:, k]] - s.vertices[s.faces[:, 0]]
                                                    for k in (1, 2))), axis=1).sum() / 2)
            print(f"{name}: {len(s.faces)} faces, area {area:.2f}, "
                  f"{len(getattr(s, 'materials', None) or [])} materials")
