"""The oracle preset (fitting/config.py): a record from the GT alone, no rendered fitting."""
from __future__ import annotations

import numpy as np
import pytest

from tetrapipe.fitting.config import FitConfig
from tetrapipe.fitting.fit import fit_shape
from tetrapipe.flows.presets import FIT_PRESETS as PRESETS
from tetrapipe.flows.presets import fit_config
from tetrapipe.pipeline.grid import make_grid
from tetrapipe.pipeline.ingest import load_shape


@pytest.fixture(scope="module")
def chair(procedural_tree):
    return load_shape(next(p for p in procedural_tree.rglob("model_normalized.obj")
                           if "chair" in str(p)))


def test_oracle_preset_is_a_sign_fixed_presolved_record(chair, tmp_path):
    cfg = FitConfig.oracle(resolution=16)
    assert "oracle" in PRESETS and cfg.iterations == 0 and cfg.presolve
    grid = make_grid(16)
    r = fit_shape(chair, grid, cfg, workdir=tmp_path)
    assert r.iterations == 0
    assert set(np.unique(r.sdf)) == {-1.0, 1.0}                     # sign-fixed like stage 2
    assert np.abs(r.deform).max() <= cfg.deform_bound2 + 1e-5       # units of h
    assert 0 <= r.color.min() and r.color.max() <= 1
    assert not list(tmp_path.glob("targets_*.npz"))                 # nothing rendered to fit
    # scored like any record, and better than the plain baseline it starts from
    for key in ("chamfer_l1", "fscore_half_h", "color_psnr", "silhouette_iou"):
        assert key in r.metrics and key in r.oracle
    assert r.metrics["chamfer_l1"] < 0.7 * r.oracle["chamfer_l1"]
    assert r.metrics["fscore_half_h"] > r.oracle["fscore_half_h"]
    # deterministic: the same record twice
    r2 = fit_shape(chair, grid, cfg)
    np.testing.assert_array_equal(r.deform, r2.deform)
    np.testing.assert_array_equal(r.color, r2.color)


def test_oracle_preset_hash_is_its_own():
    hashes = {p: fit_config(p).hash() for p in PRESETS}
    assert len(set(hashes.values())) == len(PRESETS)


def test_build_knows_every_fit_preset():
    from tetrapipe.flows import build

    assert set(build.PRESETS) == set(PRESETS) and set(build.TASK_TIMEOUTS) == set(PRESETS)
