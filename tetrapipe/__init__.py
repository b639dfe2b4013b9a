"""tetrapipe: mesh collections -> ground-truth A15 tetrahedral-grid datasets (TetraDiffusion),
fitted with Mitsuba 3, orchestrated by Prefect, and the TetraDiffusion model trained on them.

One import namespace, four sub-packages (layered; import-linter checks it):

- `tetrapipe.pipeline`: geometry, ingest, store, metrics (no renderer, no model, no Prefect)
- `tetrapipe.fitting`: the Mitsuba renderer, the fit's losses and optimiser
- `tetrapipe.diffusion`: the TetraConv U-Net, v-diffusion, training and sampling
- `tetrapipe.flows`: the Prefect flows, the CLI (`tetrapipe`, `python -m tetrapipe`), deployments

Their source lives at the repository's top level (pipeline/, fitting/, diffusion/, flows/);
pyproject's `package-dir` maps each under this namespace, so a user's own `flows` or
`diffusion` package never collides with ours. This folder holds only the namespace itself.
"""
from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("tetrapipe")
except PackageNotFoundError:  # a source tree that was never installed
    __version__ = "0+unknown"

__all__ = ["__version__"]
