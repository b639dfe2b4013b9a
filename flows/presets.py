"""Every named preset, in one place (after nerfstudio's method_configs).

A preset names a whole component configuration; the values live in the components' own
constructors (`FitConfig.fast()`, `TrainConfig.toy()`, `ModelConfig.paper128()`), and this
registry is the only place that maps a name to one:

- `FIT_PRESETS`: `tetrapipe build --preset NAME` -> a `FitPreset`: its FitConfig
  constructor (the FitConfig holds the fit's RenderConfig, CameraConfig and LossWeights),
  its one-line description and its default task timeout. A new fit preset is one entry
  here (or one `register_fit_preset` call): the CLI's --preset choices and help, the
  default task timeouts (build_config.TASK_TIMEOUTS) and the config check read this table;
  an entry cannot leave its timeout out;
- `TRAIN_PRESETS`: `tetrapipe train --preset NAME` -> (TrainConfig, ModelConfig), the model
  scaled to the dataset's resolution (`ModelConfig.at_resolution`);
- `MODEL_PRESETS`: the network architectures by name.

Importing this module imports no torch (the configs are plain dataclasses), so `status`
stays quick.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from tetrapipe.diffusion.config import ModelConfig, TrainConfig
from tetrapipe.fitting.config import FitConfig


@dataclass(frozen=True)
class FitPreset:
    """A build preset: make(**overrides) -> FitConfig; description (one line, for --help);
    task_timeout_s: the default wall-clock limit of one shape task, s, at the preset's own
    resolution (generous: about 10x the measured time per shape on one CPU core)."""

    make: Callable[..., FitConfig]
    description: str
    task_timeout_s: float

    def __post_init__(self) -> None:
        if isinstance(self.task_timeout_s, bool) or not (
                isinstance(self.task_timeout_s, (int, float)) and self.task_timeout_s > 0):
            raise ValueError(f"a fit preset needs a task timeout > 0 s, got "
                             f"{self.task_timeout_s!r}")


FIT_PRESETS: dict[str, FitPreset] = {
    "toy": FitPreset(FitConfig.toy, "R=32, 128^2 views: about a minute per shape on one core",
                     3600.0),
    "smoke": FitPreset(FitConfig.smoke, "seconds per shape, R=16: tests", 900.0),
    "paper": FitPreset(FitConfig.paper, "the paper's iterations and views (GPU users)",
                       72 * 3600.0),
    "fast": FitPreset(FitConfig.fast, "R=128 at CPU cost: pre-solve + short rendered "
                                      "refinement", 3 * 3600.0),
    "oracle": FitPreset(FitConfig.oracle, "no rendered optimisation: winding sign + "
                                          "pre-solve", 600.0),
}


def register_fit_preset(name: str, make: Callable[..., FitConfig], description: str,
                        task_timeout_s: float) -> FitPreset:
    """Add (or replace) fit preset `name`: the one registration a new preset needs."""
    entry = FitPreset(make, description, task_timeout_s)
    FIT_PRESETS[name] = entry
    return entry


def fit_presets_help() -> str:
    """--preset's help: every fit preset with its description."""
    return "fit preset: " + "; ".join(f"{n} ({p.description})" for n, p in FIT_PRESETS.items())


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
    return _lookup(FIT_PRESETS, name, "fit").make(**overrides)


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
