"""One reader module per mesh format (issue 25, item 5): pipeline/readers/ holds them, ingest
dispatches by suffix and keeps its public names, and the readers never import ingest."""
from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

from tetrapipe.pipeline import ingest
from tetrapipe.pipeline.formats import MESH_SUFFIXES
from tetrapipe.pipeline.readers import base, counts, obj, off, trimesh_formats

ROOT = Path(__file__).resolve().parents[1]


def test_every_suffix_has_its_reader():
    assert set(ingest.READERS) == set(MESH_SUFFIXES)
    assert ingest.reader_for(".obj") is obj.read_obj
    assert ingest.reader_for(".off") is off.read_off
    assert {ingest.reader_for(s) for s in (".glb", ".gltf", ".ply", ".stl")} == \
        {trimesh_formats.read_trimesh}


def test_ingest_keeps_its_public_names():
    from tetrapipe.pipeline.ingest import (  # noqa: F401  (the import is the test)
        AssetResolver,
        IngestConfig,
        IngestLimits,
        Material,
        clean_mesh,
        count_elements,
        load_record,
        load_shape,
        model_root,
        normalise_transform,
    )
    assert IngestConfig is base.IngestConfig and IngestLimits is base.IngestLimits
    assert Material is base.Material and AssetResolver is base.AssetResolver
    assert count_elements is counts.count_elements and model_root is base.model_root
    assert set(ingest.__all__) <= set(dir(ingest))


def test_no_reader_imports_ingest():
    for f in sorted((ROOT / "pipeline" / "readers").glob("*.py")):
        for node in ast.walk(ast.parse(f.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module or ""] if isinstance(node, ast.ImportFrom) else []
            assert not [n for n in names if n.endswith("ingest")], f
    # and loading them does not load it (no cycle through another module either)
    code = ("import sys, tetrapipe.pipeline.readers.base, tetrapipe.pipeline.readers.obj, "
            "tetrapipe.pipeline.readers.off, tetrapipe.pipeline.readers.trimesh_formats, "
            "tetrapipe.pipeline.readers.counts; "
            "print('tetrapipe.pipeline.ingest' in sys.modules)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       cwd=ROOT, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "False"


def test_readers_load_on_first_use(tmp_path):
    """An OBJ loads, and a polygon bomb is refused by its counts, without trimesh's import
    (~0.7 s of `tetrapipe inspect`'s start-up): the trimesh formats' reader loads with them."""
    import subprocess
    import sys

    (tmp_path / "tri.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 2 4\n"
                                      "f 1 3 4\nf 2 3 4\n")
    (tmp_path / "poly.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf" + " 1 2 3" * 40 + "\n")
    code = ("import sys\nfrom tetrapipe.pipeline.errors import ShapeError\n"
            "from tetrapipe.pipeline.ingest import IngestLimits, load_shape\n"
            f"s = load_shape({str(tmp_path / 'tri.obj')!r})\n"
            "try:\n"
            f"    load_shape({str(tmp_path / 'poly.obj')!r}, limits=IngestLimits(max_faces=50))\n"
            "except ShapeError as e:\n    print(e.reason)\n"
            "print(len(s.faces), 'trimesh' in sys.modules)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.stdout.split() == ["too_large", "4", "False"], r.stdout + r.stderr
