"""Helpers shared by several test files (kill-like interruptions, polling)."""
from __future__ import annotations

import time

import pytest


class Interrupt(Exception):
    """What a test's loss callback raises to stop a fit as a kill would."""


def loss_callback(replace):
    """A FitCallback whose on_loss returns `replace(it, loss)`: the tests' failure injection
    (a NaN loss, an exception at some iteration)."""
    from tetrapipe.fitting.callbacks import FitCallback

    class _Replace(FitCallback):
        def on_loss(self, fitter, st, loss, terms):
            return replace(st.it, loss)

    return _Replace()


def interrupt_at(shape, grid, cfg, workdir, stop_at: int) -> None:
    """Run a fit in `workdir` that dies (as a kill would) at iteration `stop_at`."""
    from tetrapipe.fitting.fit import ShapeFitter

    def hook(it, loss):
        if it == stop_at:
            raise Interrupt()
        return loss

    f = ShapeFitter(shape, grid, cfg, workdir=workdir, callbacks=[loss_callback(hook)])
    with pytest.raises(Interrupt):
        f.run()


def wait_for(pred, timeout, what, proc=None):
    """Poll `pred` every 0.1 s; AssertionError when `proc` exits first or on timeout."""
    deadline = time.time() + timeout
    while not pred():
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"build exited ({proc.returncode}) before {what}")
        if time.time() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.1)


def fast_small(**kw):
    """The fast preset's pipeline at smoke sizes (R=16, 10 + 20 iterations)."""
    from tetrapipe.fitting.config import FitConfig

    base = dict(resolution=16, iters_stage1=10, iters_stage2=20, views=8, heldout_views=2,
                render=FitConfig.smoke().render, checkpoint_every=10, chamfer_points=1000,
                gt_points=4000, metric_samples=20_000, color_samples=20_000, surface_points=2000)
    base.update(kw)
    return FitConfig.fast(**base)
