"""The reach protocol every vertex-mixing block of the TetUNet implements.

`reach(needed) -> needed_in`: given (N_out,) bool, the output vertices whose values matter,
the (N_in,) bool input vertices they read (a global operation adds what its statistics or
keys read). `tetrapipe.diffusion.prune` walks the network's graph backwards through it to
keep exactly the receptive field of the surface (`TetUNet.reach`), so a block without it
cannot be pruned: `require_reach` refuses such a block by name.
"""
from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class Reach(Protocol):
    """A block that can say which input vertices its outputs at `needed` depend on."""

    def reach(self, needed: np.ndarray) -> np.ndarray:
        """(N_out,) bool needed outputs -> (N_in,) bool inputs read (a fresh array)."""
        ...


def require_reach(block: object, where: str = "pruning") -> None:
    """TypeError naming the block's class when it (an instance, or a class) lacks `reach`."""
    ok = issubclass(block, Reach) if isinstance(block, type) else isinstance(block, Reach)
    if not ok:
        name = block.__name__ if isinstance(block, type) else type(block).__name__
        raise TypeError(f"{where}: block {name} has no reach(needed) -> needed_in "
                        f"(the tetrapipe.diffusion.reach.Reach protocol): implement it, "
                        f"returning the input vertices its outputs at `needed` read")


__all__ = ["Reach", "require_reach"]
