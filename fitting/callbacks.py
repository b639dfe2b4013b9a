"""Hooks of `ShapeFitter.run` in the Trainer's style (diffusion's TrainerCallback): one
method per place in the loop, each a no-op by default, called in the `callbacks` order."""
from __future__ import annotations

from typing import TYPE_CHECKING

import torch

if TYPE_CHECKING:
    from tetrapipe.fitting.fit import ShapeFitter, _State


class FitCallback:
    """Subclass and override the places you need (benchmarks watch convergence, tests inject
    failures)."""

    def on_start(self, fitter: ShapeFitter, st: _State) -> None:
        """After set-up and resume (st.it: the iterations done), before the first iteration."""

    def on_loss(self, fitter: ShapeFitter, st: _State, loss: torch.Tensor,
                terms: dict[str, torch.Tensor]) -> torch.Tensor:
        """Iteration st.it's weighted loss, before the finite check and backward; returns the
        loss the fit goes on with (a replacement injects a failure). terms: the stage's
        unweighted values by name (fitting/terms.py)."""
        return loss

    def on_iteration(self, fitter: ShapeFitter, st: _State, loss: float) -> None:
        """After each completed iteration (st.it counts it), before its checkpoint."""
