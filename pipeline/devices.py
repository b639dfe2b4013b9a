"""Which torch device a component runs on: one rule for the fit, training and sampling."""
from __future__ import annotations

import torch


def resolve_device(spec: str | torch.device | None = "cpu") -> torch.device:
    """"auto" -> the first CUDA device when torch sees one, else the CPU; "cpu", "cuda",
    "cuda:1", a torch.device or None (the CPU) as given. A CUDA device without CUDA raises
    ValueError naming it (not a late, cryptic failure in the first kernel)."""
    if spec is None:
        return torch.device("cpu")
    if isinstance(spec, str) and spec == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(spec)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {spec!r} requested but this torch build sees no CUDA device")
    return dev
