"""Every named preset, in one place (after nerfstudio's method_configs).

A preset names a whole component configuration; the values live in the components' own
constructors (`FitConfig.fast()`, `TrainConfig.toy()`, `ModelConfig.paper128()`), and this
registry is the only place that maps a name to one:

- `FIT_PRESETS`: `tetrapipe build --preset NAME` -> FitConfig (which holds the fit's
  RenderConfig, CameraConfig and LossWeights);
- `TRAIN_PRESETS`: `tetrapipe train --preset NAME` -> (TrainConfig, ModelConfig), the model
  scaled to the dataset's resolution (`ModelConfig.at_resolution`);
- `MODEL_PRESETS`: the network architectures by name.

Importing this module imports no torch (the configs are plain dataclasses), so `status`
stays quick.
"""
from __future__ import annotations

from typing import Callable

from tetrapipe.diffusion.config import ModelConfig, TrainConfig
from tetrapipe.fitting.config import FitConfig

FIT_PRESETS: dict[str, Callable[..., FitConfig]] = {
    "toy": FitConfig.toy,          # R=32, 128^2 views: about a minute per shape on one core
    "smoke": FitConfig.smoke,      # seconds per shape, R=16: tests
    "paper": FitConfig.paper,      # the paper's iterations and views (GPU users)
    "fast": FitConfig.fast,        # R=128 at CPU cost: pre-solve + short rendered refinement
    "oracle": FitConfig.oracle,    # no rendered optimisation: winding sign + pre-solve
}

MODEL_PRESETS: dict[str, Callable[[], ModelConfig]] = {
    "toy": ModelConfig.toy,
    "demo": ModelConfig.demo,
    "paper128": ModelConfig.paper128,
    "paper192": ModelConfig.paper192,
}

#: training preset -> (TrainConfig constructor, {data resolution or None: model preset});
#: None is the model for any other resolution (scaled to it)
TRAIN_PRESETS: dict[str, tuple[Callable[..., TrainConfig], dict[int | None, str]]] = {
    "toy": (TrainConfig.toy, {None: "toy"}),
    "category": (TrainConfig.category, {None: "toy"}),
    "demo": (TrainConfig.demo, {None: "demo"}),
    "paper": (TrainConfig.paper, {192: "paper192", None: "paper128"}),
}


def _lookup(table: dict, name: str, what: str):
    try:
        return table[name]
    except KeyError:
        raise ValueError(f"unknown {what} preset {name!r} ({', '.join(table)})") from None


def fit_config(name: str, **overrides) -> FitConfig:
    """FitConfig of build preset `name` with keyword overrides (e.g. resolution, seed)."""
    return _lookup(FIT_PRESETS, name, "fit")(**overrides)


def model_config(name: str) -> ModelConfig:
    """ModelConfig of architecture preset `name` (toy, demo, paper128, paper192)."""
    return _lookup(MODEL_PRESETS, name, "model")()


def train_configs(name: str, resolution: int | None = None,
                  **overrides) -> tuple[TrainConfig, ModelConfig]:
    """(TrainConfig with `overrides`, ModelConfig) of training preset `name` for data at
    `resolution` (None: the model preset's own level 0). "paper" takes paper192 for R=192,
    else paper128; a model whose level 0 is not the data's is scaled to it."""
    make_train, models = _lookup(TRAIN_PRESETS, name, "training")
    model = MODEL_PRESETS[models.get(resolution, models[None])]()
    return make_train(**overrides), (model if resolution is None else model.at_resolution(resolution))
