"""A run checkpoint's facts checked without torch (issue 27: refused within 2 s and 300 MB).

`check_run_checkpoint` reads only plain values (the data facts, the model config, the step),
so it takes either the dict torch.load returns or the structure `peek_checkpoint` reads with
pipeline.torchfile (tensors as TensorInfo, nothing decompressed, no torch import): `tetrapipe
sample` refuses a checkpoint that asks for R=384 or a 17 GB layer before torch, the flow or
its server start. The trainer and the sampler (diffusion.train, diffusion.sample) check the
same way after their torch.load.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Callable

from tetrapipe.diffusion.config import ModelConfig
from tetrapipe.pipeline import torchfile

CHECKPOINT_NAME = "checkpoint.pt"

def model_config_from_dict(d: dict):
    """ModelConfig from its checkpointed dict."""
    return ModelConfig.from_dict(d)


#: The most parameters a run checkpoint's model config may ask for before anything is built
#: (the paper192 network is ~0.1 G): 1 G parameters, 4 GB in float32 (issue 27, item 4).
MAX_MODEL_PARAMS = 1_000_000_000
#: The most bytes a run checkpoint file may declare uncompressed (weights, EMA, optimiser).
MAX_CHECKPOINT_BYTES = 16 << 30


def estimate_parameters(model_config) -> int:
    """A lower bound on the TetUNet's parameter count from its config alone (each level's
    resblocks: two TetraConvs of 16 x C_in x C_out; the bottleneck transformer's blocks), so a
    crafted config (channels [16384] * 3: a 17 GB allocation) is refused unbuilt."""
    ch = list(model_config.channels)
    n = 0
    for c, b in zip(ch, model_config.num_blocks):
        n += 2 * 16 * c * c * int(b)
    depth = int(getattr(model_config, "vit_depth", 0) or 0)
    n += depth * 12 * ch[-1] * ch[-1]
    return n


def check_run_checkpoint(ck, path: str | Path, default_model: bool = True):
    """Check the values inside a run checkpoint before anything is built from them (they
    come from a file: weights-only loading keeps code out, not a resolution of 384 or a
    17 GB layer). ValueError naming the file: the structure (data, model_config, step,
    diffusion_config, train_config, model), the data's resolution (a multiple of 4, at most
    `grid.MAX_RESOLUTION`), its vertex count (that of the generated grid of that R, or at
    most the grid file cap), the model config (ModelConfig's own checks, level 0 = the data's
    R, at most MAX_MODEL_PARAMS parameters by `estimate_parameters`) and a finite, positive
    deform_bound. `default_model=False` (a run of a custom `model_factory`, whose config is
    its own): the model config is not read. Returns the ModelConfig (or None)."""
    def bad(why: str) -> ValueError:
        return ValueError(f"{path}: not a usable run checkpoint: {why}")

    if not isinstance(ck, dict):
        raise bad(f"a {type(ck).__name__}, not a dict")
    for k, kind in (("data", dict), ("model_config", dict), ("model", dict),
                    ("diffusion_config", dict), ("train_config", dict)):
        if not isinstance(ck.get(k), kind):
            raise bad(f"'{k}' missing or not a {kind.__name__}")
    if not isinstance(ck.get("step"), int) or isinstance(ck.get("step"), bool) or ck["step"] < 0:
        raise bad(f"step {ck.get('step')!r}")
    r = _check_run_data(ck["data"], bad)
    if not default_model:
        return None
    try:
        mcfg = model_config_from_dict(ck["model_config"])
    except (TypeError, ValueError, KeyError) as exc:
        raise bad(f"model_config: {exc}") from None
    if mcfg.resolutions[0] != r:
        raise bad(f"model level 0 is R={mcfg.resolutions[0]}, the data R={r}")
    n = estimate_parameters(mcfg)
    if n > MAX_MODEL_PARAMS:
        raise bad(f"its model config asks for at least {n:.3g} parameters, more than "
                  f"{MAX_MODEL_PARAMS:.3g} (tetrapipe.diffusion.checkpoint.MAX_MODEL_PARAMS)")
    return mcfg



def _check_run_data(data: dict, bad: Callable[[str], ValueError]) -> int:
    """`check_run_checkpoint`'s checks of the checkpoint's "data" facts; returns its R."""
    from tetrapipe.pipeline.grid import MAX_GRID_VERTICES, check_doc_resolution

    try:
        r = check_doc_resolution(data.get("resolution"), "data.resolution")
    except ValueError as exc:
        raise bad(str(exc)) from None
    nv = data.get("num_vertices")
    if not isinstance(nv, int) or isinstance(nv, bool) or not 4 <= nv <= MAX_GRID_VERTICES:
        raise bad(f"data.num_vertices {nv!r}")
    if not isinstance(data.get("grid_hash"), str):
        raise bad("data.grid_hash missing")
    if not data.get("grid_file"):
        expect = {r ** 3 // 8 + 15 * r * r // 16 + 9 * r // 4 + 2,       # the cube grid
                  r ** 3 // 8 + 15 * r * r // 16 - 3 * r // 4 + 2}      # quartet
        if nv not in expect:
            raise bad(f"data.num_vertices {nv} is not the R={r} grid's ({sorted(expect)})")
    bound = data.get("deform_bound")
    if not isinstance(bound, (int, float)) or isinstance(bound, bool) \
            or not math.isfinite(bound) or not 0 < bound <= 1e3:
        raise bad(f"data.deform_bound {bound!r} (a finite number in (0, 1000])")
    return r


def peek_checkpoint(path: str | Path):
    """The checkpoint's structure without torch (pipeline.torchfile.peek, at most
    MAX_CHECKPOINT_BYTES declared): for check_run_checkpoint before anything heavy loads.
    ValueError naming the file."""
    try:
        return torchfile.peek(path, max_bytes=MAX_CHECKPOINT_BYTES)
    except torchfile.TorchFileError as exc:
        raise ValueError(f"{path}: not a tetrapipe run checkpoint ({exc})") from None
