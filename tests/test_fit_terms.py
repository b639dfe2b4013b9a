"""The fit's loss-term registry (fitting/terms.py) and callbacks (fitting/callbacks.py): a new
term is one function plus one registration, its weight (a LossWeights field declared with
config.added, here a non-zero default) leaves every preset's config hash as it was, and the
fit computes and weights it."""
import dataclasses

import pytest
import torch
from test_config_hash import PINNED

from tetrapipe.fitting import terms
from tetrapipe.fitting.callbacks import FitCallback
from tetrapipe.fitting.config import FitConfig, LossWeights, added
from tetrapipe.fitting.fit import ShapeFitter
from tetrapipe.fitting.losses import weighted_sum
from tetrapipe.pipeline.grid import make_grid
from tetrapipe.pipeline.ingest import load_shape


@dataclasses.dataclass
class ToyWeights(LossWeights):
    """LossWeights as it reads once a `toy` term's weight is added (non-zero default)."""

    toy: float = added(2.5)


def _toy(step: terms.Step) -> torch.Tensor:
    """Mean squared distance of the marched vertices from the origin."""
    return (step.v ** 2).sum(-1).mean()


@pytest.fixture
def toy_term():
    terms.register("toy", _toy)
    try:
        yield
    finally:
        terms.unregister("toy")
    assert "toy" not in terms.TERMS


class Record(FitCallback):
    def __init__(self):
        self.events = []

    def on_start(self, fitter, st):
        self.events.append(("start", st.it))

    def on_loss(self, fitter, st, loss, values):
        w = {k: terms.TERMS[k].weight(fitter.cfg.weights, fitter._stage_progress(st))
             for k in values}
        self.events.append(("loss", st.it, st.stage, list(values), w,
                            bool(torch.equal(loss, weighted_sum(values, w))),
                            float(values["toy"].detach())))
        return loss

    def on_iteration(self, fitter, st, loss):
        self.events.append(("iteration", st.it))


def test_a_registered_term_runs_in_the_fit_with_its_weight(toy_term, procedural_meshes):
    cfg = FitConfig.smoke(iters_stage1=3, iters_stage2=2, weights=ToyWeights())
    rec = Record()
    ShapeFitter(load_shape(procedural_meshes["chair"]), make_grid(16), cfg,
                callbacks=[rec]).run()
    kinds = [e[0] for e in rec.events]
    assert kinds == ["start"] + ["loss", "iteration"] * 5
    assert [e[1] for e in rec.events if e[0] == "iteration"] == [1, 2, 3, 4, 5]
    losses = [e for e in rec.events if e[0] == "loss"]
    paper = ["mask", "image", "depth", "normal_l1", "normal_l2", "chamfer"]
    for _, it, stage, names, w, summed, toy in losses:
        assert names == paper + (["sdf_reg"] if stage == 1 else ["laplace"]) + ["toy"]
        assert stage == (1 if it < 3 else 2)
        assert w["toy"] == 2.5 and summed and toy > 0      # in the loss, weighted
    assert losses[0][4]["sdf_reg"] == 0.2 and losses[-1][4]["laplace"] == pytest.approx(
        1.0 + (0.05 - 1.0) * 0.5)


def test_a_new_weight_at_its_default_leaves_every_preset_hash(toy_term):
    for name, table in PINNED.items():
        for kw, want in table.items():
            base = getattr(FitConfig, name)(**dict(kw))
            cfg = dataclasses.replace(base, weights=ToyWeights(**dataclasses.asdict(base.weights)))
            assert cfg.hash() == want, (name, kw)
            cfg.weights.toy = 1.0          # set away from its default: a new key
            assert cfg.hash() != want


def test_terms_are_registered_once():
    with pytest.raises(ValueError, match="registered already"):
        terms.register("chamfer", _toy)
    assert list(terms.TERMS) == ["mask", "image", "depth", "normal_l1", "normal_l2", "chamfer",
                                 "sdf_reg", "laplace", "surface"]
