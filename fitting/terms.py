"""The fit's loss terms: one registry, name -> (how to compute it, its stages, its weight).

`ShapeFitter._step` computes the terms of the current stage in registration order (the order
of the weighted sum, and of the draws on the fit's generator, so it is part of the numbers),
weights each by its schedule and adds them up (`losses.weighted_sum`).

A new term is one function of the iteration (`Step` -> scalar tensor) and one `register`
call; its weight is a LossWeights field declared with `config.added(default)`, so it enters
`FitConfig.hash()` only when set away from that default and no record key changes.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import torch

from tetrapipe.fitting.config import FitConfig, LossWeights
from tetrapipe.fitting.losses import (
    chamfer_loss,
    image_losses,
    sample_mesh_points,
    sdf_reg_loss,
    surface_loss,
    umbrella_laplacian,
)
from tetrapipe.pipeline.surface_metrics import TriangleIndex

if TYPE_CHECKING:
    from tetrapipe.fitting.fit import ShapeFitter, _State

#: (weights, stage progress in [0, 1]) -> the term's weight this iteration
Weight = Callable[[LossWeights, float], float]


@dataclass
class Step:
    """What one iteration's terms read. v (V,3), f (F,3) long, c (V,3): the marched mesh
    (grad-carrying); pred / target: RenderOutput of the B sampled views; dirs (B,H,W,3): their
    ray directions; frac: the fraction of the stage done (st.it against the stage's length)."""

    fitter: ShapeFitter
    st: _State
    v: torch.Tensor
    f: torch.Tensor
    c: torch.Tensor
    pred: Any
    target: Any
    dirs: torch.Tensor
    frac: float
    _image: dict[str, torch.Tensor] | None = field(default=None, repr=False)

    def image(self) -> dict[str, torch.Tensor]:
        """The five image terms (losses.image_losses), computed once per iteration."""
        if self._image is None:
            self._image = image_losses(self.pred, self.target, self.dirs, self.fitter.cfg.weights)
        return self._image


def constant(name: str) -> Weight:
    """The weight is LossWeights field `name` throughout."""
    return lambda w, frac: getattr(w, name)


def linear(start: str, end: str) -> Weight:
    """From field `start` at the stage's first iteration to field `end` at its last."""
    return lambda w, frac: getattr(w, start) + (getattr(w, end) - getattr(w, start)) * frac


@dataclass(frozen=True)
class LossTerm:
    """compute(step) -> scalar tensor; stages: the fit stages (1, 2) it runs in; weight: its
    schedule; when(cfg): whether a config runs it at all (e.g. a sample count > 0)."""

    name: str
    compute: Callable[[Step], torch.Tensor]
    stages: tuple[int, ...]
    weight: Weight
    when: Callable[[FitConfig], bool] = lambda cfg: True


#: the registered terms, in the order they are computed and summed
TERMS: dict[str, LossTerm] = {}


def register(name: str, compute: Callable[[Step], torch.Tensor], *, stages=(1, 2),
             weight: Weight | None = None, when: Callable[[FitConfig], bool] | None = None
             ) -> LossTerm:
    """Add a term after the registered ones; weight: default `constant(name)`."""
    if name in TERMS:
        raise ValueError(f"loss term {name!r} is registered already")
    term = LossTerm(name, compute, tuple(stages), weight or constant(name),
                    when or (lambda cfg: True))
    TERMS[name] = term
    return term


def unregister(name: str) -> None:
    del TERMS[name]


def compute(step: Step) -> tuple[dict[str, torch.Tensor], dict[str, float]]:
    """({name: unweighted value}, {name: weight}) of the terms of `step`'s stage."""
    cfg, values, weights = step.fitter.cfg, {}, {}
    for term in TERMS.values():
        if step.st.stage in term.stages and term.when(cfg):
            values[term.name] = term.compute(step)
            weights[term.name] = term.weight(cfg.weights, step.frac)
    return values, weights


# ---------------------------------------------------------------------- the paper's terms
def _chamfer(s: Step) -> torch.Tensor:
    fit = s.fitter
    pts = sample_mesh_points(s.v, s.f, fit.cfg.chamfer_points, generator=s.st.gen)
    # a fresh GT subset each iteration: both directions on chamfer_points points
    gsel = torch.randint(len(fit.gt_points), (fit.cfg.chamfer_points,), generator=s.st.gen).numpy()
    return chamfer_loss(pts, fit.gt_points[gsel], fit.gt_tree)


def _surface(s: Step) -> torch.Tensor:
    fit = s.fitter
    sel = torch.randint(len(fit.gt_points), (fit.cfg.surface_points,), generator=s.st.gen)
    if getattr(fit, "gt_index", None) is None:   # the GT's tree, once per fit
        fit.gt_index = TriangleIndex(fit.shape.vertices, fit.shape.faces)
    cap, nv = fit.cfg.surface_vertex_cap, s.v.shape[0]
    # a fixed-size random subset of marched vertices on large surfaces (all below the cap)
    vsel = torch.randperm(nv, generator=s.st.gen)[:cap].to(s.v.device) if 0 < cap < nv else None
    return surface_loss(s.v, s.f, fit.shape.vertices, fit.shape.faces, fit.gt_points[sel.numpy()],
                        trim=fit.cfg.presolve_trim * fit.h, gt_index=fit.gt_index,
                        mesh_index=fit.reuse.mesh_index() if fit.reuse.active(s.f) else None,
                        vertex_sel=vsel)


def _image_term(name: str) -> Callable[[Step], torch.Tensor]:
    return lambda s: s.image()[name]


for _name in ("mask", "image", "depth", "normal_l1", "normal_l2"):   # losses.image_losses' order
    register(_name, _image_term(_name))
register("chamfer", _chamfer)
register("sdf_reg", lambda s: sdf_reg_loss(s.st.sdf, s.fitter.edges), stages=(1,),
         weight=linear("sdf_reg_start", "sdf_reg_end"))
register("laplace", lambda s: umbrella_laplacian(s.v, s.f) / s.fitter.h ** 2, stages=(2,),
         weight=linear("laplace_start", "laplace_end"))
register("surface", _surface, stages=(2,),
         when=lambda cfg: cfg.surface_points > 0 and cfg.weights.surface > 0)
