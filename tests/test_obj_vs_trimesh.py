"""The OBJ parser (pipeline/obj.py, through tetrapipe.pipeline.ingest.load_shape) against trimesh's OBJ
loader, on pymeshlab's bundled sample meshes (tetrapipe.toydata.toy.sample_mesh_dir).

Documented differences, both before cleaning only: trimesh drops vertices no face uses
(airplane.obj: 1617 of them) and duplicates a vertex for each distinct UV it carries
(bunny10k_textured.obj: 5051 -> 6451); tetrapipe.pipeline.obj keeps the vertex list as written.
ingest's cleaning (merge coincident vertices, drop unused ones) and normalisation, applied
to trimesh's arrays as well, make the two identical, order included.
"""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from tetrapipe.pipeline.ingest import clean_mesh, load_shape, normalise_transform
from tetrapipe.pipeline.obj import decode_text, parse_obj
from tetrapipe.toydata.toy import sample_mesh_dir

SAMPLES = sorted(sample_mesh_dir().glob("*.obj"))


def test_the_samples_are_there():
    names = {p.name for p in SAMPLES}
    assert {"airplane.obj", "bunny.obj", "bunny10k_textured.obj", "cow.obj", "cube.obj"} <= names


def _trimesh(path):
    return trimesh.load(path, force="mesh", process=False)


@pytest.mark.parametrize("path", SAMPLES, ids=lambda p: p.name)
def test_parse_obj_gives_trimesh_triangles(path):
    """Raw parse: every triangle, as its three corner positions in order (so orientation and
    fan triangulation too), equals trimesh's, face for face."""
    obj = parse_obj(decode_text(path.read_bytes()))
    m = _trimesh(path)
    assert obj.faces.shape == m.faces.shape
    np.testing.assert_array_equal(obj.vertices[obj.faces], np.asarray(m.vertices)[m.faces])


@pytest.mark.parametrize("path", SAMPLES, ids=lambda p: p.name)
def test_load_shape_equals_trimesh_after_the_same_cleaning(path):
    shape = load_shape(path)
    m = _trimesh(path)
    clean = clean_mesh(m.vertices, m.faces)
    t = normalise_transform(clean.vertices)
    np.testing.assert_array_equal(shape.faces, clean.faces)
    np.testing.assert_array_equal(shape.vertices, clean.vertices @ t[:3, :3].T + t[:3, 3])
    np.testing.assert_array_equal(shape.transform, t)
    assert np.abs(shape.vertices).max() == pytest.approx(0.95)


def test_textured_sample_has_trimesh_uvs_per_corner():
    path = sample_mesh_dir() / "bunny10k_textured.obj"
    shape = load_shape(path)
    m = _trimesh(path)
    assert len(m.vertices) > len(shape.vertices)          # trimesh split at UV seams
    clean = clean_mesh(m.vertices, m.faces)
    uv = np.asarray(m.visual.uv, np.float64)[m.faces][clean.face_index]
    np.testing.assert_array_equal(shape.corner_uvs, uv.astype(np.float32))
    assert shape.textured and not shape.warnings
