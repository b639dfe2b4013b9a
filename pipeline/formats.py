"""The mesh file formats tetrapipe reads, by suffix (lower case): one list for discovery,
ingest and evaluation."""
from __future__ import annotations

MESH_SUFFIXES = (".obj", ".glb", ".gltf", ".ply", ".off", ".stl")


def is_mesh_name(name: str) -> bool:
    """A visible file name with one of MESH_SUFFIXES (any case)."""
    return name.lower().endswith(MESH_SUFFIXES) and not name.startswith(".")
