"""Memorisation metrics: how close sampled meshes come to the training shapes.

`training_shapes` gathers a build output's training split as meshes in the dataset's frame
(each record's fitted mesh and, normalised as the build normalised it, its source mesh);
`chamfer_to_training` scores meshes against them with tetrapipe.pipeline.surface_metrics' chamfer-L1
and names each one's nearest shape. Used by bench/memorise.py and tests/test_memorise.py.
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from tetrapipe.diffusion.batches import load_training_set
from tetrapipe.pipeline import manifest as mf
from tetrapipe.pipeline import store
from tetrapipe.pipeline.ingest import load_shape
from tetrapipe.pipeline.meshio import read_mesh
from tetrapipe.pipeline.surface_metrics import surface_metrics


def training_shapes(dataset_root: str | Path, split: str | None = None, gt: bool = True) -> list[dict]:
    """The training shapes of a build output, as meshes in the dataset's frame.

    Per shape of the consolidated split (the one `train` uses): {"key", "fit": (V, F) of
    its record's mesh.ply (the fitted mesh, what the model learns), "gt": (V, F) of the
    source mesh normalised as the build normalised it (tetrapipe.pipeline.ingest.load_shape; None
    when gt=False), "fit_chamfer_l1": the record's own metrics.chamfer_l1 (fit vs GT),
    "h": grid spacing}. V (n, 3) float64, F (m, 3) int64.
    """
    ds, folder = load_training_set(dataset_root, split)
    out = []
    for key in ds.keys:
        synset, model_id = key.split("/", 1)
        rec = mf.record_folder(folder.parent, synset, model_id)
        meta = store.read_meta(rec)
        g = None
        if gt:
            shape = load_shape(meta["source"])
            if not np.allclose(shape.transform, np.asarray(meta["transform"]), atol=1e-9):
                raise ValueError(f"{meta['source']}: normalisation differs from the record's")
            g = (shape.vertices, shape.faces)
        out.append({"key": key, "fit": read_mesh(rec / store.MESH_NAME), "gt": g,
                    "fit_chamfer_l1": float(meta["metrics"]["chamfer_l1"]),
                    "h": float(meta["grid"]["spacing"])})
    return out


def chamfer_to_training(meshes: Sequence[tuple[np.ndarray, np.ndarray]], shapes: list[dict],
                        n_samples: int = 100_000, seed: int = 0) -> list[dict]:
    """For each mesh (V (n, 3), F (m, 3)): chamfer-L1 (tetrapipe.pipeline.surface_metrics, same frame)
    to every training shape's fitted mesh and GT, and the nearest one (by the GT when
    available).

    Returns per mesh {"nearest", "chamfer_l1_fit", "chamfer_l1_gt", "fit_chamfer_l1",
    "ratio_gt" (chamfer_l1_gt / the shape's own fit chamfer), "ratio_fit",
    "all": {key: {"fit", "gt"}}}.
    """
    rows = []
    for v, f in meshes:
        per = {}
        for s in shapes:
            m = {"fit": surface_metrics(v, f, *s["fit"], s["h"], n_samples, seed)["chamfer_l1"]}
            if s["gt"] is not None:
                m["gt"] = surface_metrics(v, f, *s["gt"], s["h"], n_samples, seed)["chamfer_l1"]
            per[s["key"]] = m
        by = "gt" if all(s["gt"] is not None for s in shapes) else "fit"
        key = min(per, key=lambda k: per[k][by])
        own = next(s["fit_chamfer_l1"] for s in shapes if s["key"] == key)
        gt = per[key].get("gt")
        rows.append({"nearest": key, "chamfer_l1_fit": per[key]["fit"], "chamfer_l1_gt": gt,
                     "fit_chamfer_l1": own, "ratio_gt": None if gt is None else gt / own,
                     "ratio_fit": per[key]["fit"] / own, "all": per})
    return rows
