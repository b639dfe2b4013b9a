"""The two-stage fit on a real (toy) mesh with the smoke preset: validity, quality against the
oracle, determinism, resume from a checkpoint, divergence handling, target-view caching."""
import numpy as np
import pytest
from helpers import fast_small, loss_callback
from helpers import interrupt_at as _interrupt_at

from tetrapipe.fitting import fit as fit_mod
from tetrapipe.fitting.config import FitConfig
from tetrapipe.fitting.fit import ShapeFitter, fit_shape
from tetrapipe.pipeline.errors import ShapeError
from tetrapipe.pipeline.grid import make_grid
from tetrapipe.pipeline.ingest import load_shape

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def chair(procedural_meshes):
    return load_shape(procedural_meshes["chair"])


@pytest.fixture(scope="module")
def grid():
    return make_grid(16)


@pytest.fixture(scope="module")
def baseline(chair, grid, tmp_path_factory):
    wd = tmp_path_factory.mktemp("work")
    return fit_shape(chair, grid, FitConfig.smoke(), workdir=wd), wd


def test_fit_record_is_valid_and_beats_the_oracle(baseline, grid):
    res, _ = baseline
    n = len(grid.vertices)
    assert res.sdf.shape == (n,) and res.sdf.dtype == np.float32
    assert set(np.unique(res.sdf)) <= {-1.0, 1.0}          # stage 2: sign-fixed
    assert res.deform.shape == (n, 3) and np.abs(res.deform).max() <= 2.0   # units of h
    assert res.color.min() >= 0 and res.color.max() <= 1
    assert len(res.mesh_faces) > 0 and np.isfinite(res.mesh_vertices).all()
    for key in ("chamfer_l1", "chamfer_l2", "fscore_0.01", "fscore_0.02", "fscore_half_h",
                "fscore_h", "normal_consistency", "silhouette_iou", "depth_l1", "color_psnr",
                "components"):
        assert key in res.metrics and key in res.oracle
    # the fit optimises what the oracle only samples: it must be better
    assert res.metrics["chamfer_l1"] < res.oracle["chamfer_l1"]
    assert res.metrics["silhouette_iou"] > res.oracle["silhouette_iou"]
    assert res.iterations == FitConfig.smoke().iterations


def test_outside_the_hull_stays_outside(baseline, chair, grid):
    res, _ = baseline
    outside = fit_mod._outside_hull(grid.vertices, chair.vertices)
    assert outside.any() and (res.sdf[outside] > 0).all()


def test_same_seed_same_result(baseline, chair, grid, smoke_config):
    res, _ = baseline
    again = fit_shape(chair, grid, smoke_config)     # no workdir: nothing cached
    np.testing.assert_array_equal(res.sdf, again.sdf)
    np.testing.assert_array_equal(res.deform, again.deform)
    np.testing.assert_array_equal(res.color, again.color)



def test_interrupted_fit_resumes_from_checkpoint(baseline, chair, grid, tmp_path, monkeypatch,
                                                 smoke_config):
    res, _ = baseline
    cfg = smoke_config
    _interrupt_at(chair, grid, cfg, tmp_path, cfg.checkpoint_every + 5)  # past a checkpoint
    assert (tmp_path / fit_mod.CKPT_NAME).exists()
    # the resumed fit must not render the targets again: they are cached in the workdir
    calls = []
    orig = fit_mod.Renderer.render_target

    def counting(self, *a, **k):
        calls.append(1)
        return orig(self, *a, **k)

    monkeypatch.setattr(fit_mod.Renderer, "render_target", counting)
    resumed = fit_shape(chair, grid, cfg, workdir=tmp_path)
    assert resumed.resumed_from == cfg.checkpoint_every
    # held-out views are rendered for the metrics (fit + oracle share them): one call
    assert len(calls) == 1
    np.testing.assert_array_equal(resumed.sdf, res.sdf)
    np.testing.assert_allclose(resumed.deform, res.deform, atol=1e-6)
    np.testing.assert_allclose(resumed.color, res.color, atol=1e-6)


def test_checkpoint_of_another_config_is_ignored(chair, grid, tmp_path):
    cfg = FitConfig.smoke(iters_stage1=10, iters_stage2=0, checkpoint_every=5)
    fit_shape(chair, grid, cfg, workdir=tmp_path)
    other = fit_shape(chair, grid, FitConfig.smoke(iters_stage1=10, iters_stage2=0, seed=1),
                      workdir=tmp_path)
    assert other.resumed_from is None
    assert any("another config" in w for w in other.warnings)


def test_nan_rolls_back_with_lower_lr_then_diverges(chair, grid):
    cfg = FitConfig.smoke(iters_stage1=12, iters_stage2=0, checkpoint_every=5)
    seen = []

    def once(it, loss):                            # one transient NaN: recovered
        if it == 7 and not seen:
            seen.append(it)
            return loss * float("nan")
        return loss

    res = ShapeFitter(chair, grid, cfg, callbacks=[loss_callback(once)]).run()
    assert res.rollbacks == 1 and any("rolled back to iteration 5" in w for w in res.warnings)
    assert np.isfinite(res.deform).all()

    f = ShapeFitter(chair, grid, cfg, callbacks=[
        loss_callback(lambda it, loss: loss * float("nan") if it >= 7 else loss)])
    with pytest.raises(ShapeError) as exc:
        f.run()
    assert exc.value.reason == "diverged"


def test_random_init_option_runs(chair, grid):
    res = fit_shape(chair, grid, FitConfig.smoke(init="random", iters_stage1=40, iters_stage2=10))
    assert len(res.mesh_faces) > 0
    with pytest.raises(ValueError):
        fit_shape(chair, grid, FitConfig.smoke(init="bogus"))


_fast_small = fast_small


@pytest.fixture(scope="module")
def fast_baseline(chair, grid):
    return fit_shape(chair, grid, _fast_small())


def test_fast_preset_beats_the_oracle_by_the_issue_margin(fast_baseline, grid):
    res = fast_baseline
    n = len(grid.vertices)
    assert res.sdf.shape == (n,) and set(np.unique(res.sdf)) <= {-1.0, 1.0}
    assert np.abs(res.deform).max() <= 2.0 and 0 <= res.color.min() and res.color.max() <= 1
    assert "presolve_s" in res.timings and res.iterations == 30
    kb = res.timings["keep_best_chamfer"]
    kept_presolve = any("kept the pre-solved geometry" in w for w in res.warnings)
    assert kept_presolve == (kb["presolve"] < kb["refined"])
    # closed toy chair: geometry <= 0.8x the oracle's chamfer, colour no worse
    assert res.metrics["chamfer_l1"] <= 0.8 * res.oracle["chamfer_l1"]
    assert res.metrics["color_psnr"] >= res.oracle["color_psnr"]


def test_fast_preset_resumes_mid_stage2_to_the_same_result(fast_baseline, chair, grid, tmp_path):
    cfg = _fast_small()
    _interrupt_at(chair, grid, cfg, tmp_path, cfg.iters_stage1 + cfg.checkpoint_every + 3)
    resumed = fit_shape(chair, grid, cfg, workdir=tmp_path)
    assert resumed.resumed_from == cfg.iters_stage1 + cfg.checkpoint_every
    np.testing.assert_array_equal(resumed.sdf, fast_baseline.sdf)
    np.testing.assert_allclose(resumed.deform, fast_baseline.deform, atol=1e-6)
    np.testing.assert_allclose(resumed.color, fast_baseline.color, atol=1e-6)
    assert resumed.warnings == fast_baseline.warnings     # the same keep-best decision
