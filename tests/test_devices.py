"""Device selection (tetrapipe.pipeline.devices) and the device fields of the fit and training configs."""
import pytest
import torch

from tetrapipe.diffusion.train import TrainConfig
from tetrapipe.flows.presets import fit_config
from tetrapipe.pipeline.devices import resolve_device


def test_resolve_device_rules():
    assert resolve_device(None) == torch.device("cpu")
    assert resolve_device("cpu") == torch.device("cpu")
    want = "cuda" if torch.cuda.is_available() else "cpu"
    assert resolve_device("auto").type == want
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="no CUDA"):
            resolve_device("cuda")


def test_device_is_where_a_fit_runs_not_what_it_computes():
    """Records keep their key whichever device fitted them."""
    for name in ("fast", "toy", "paper", "smoke"):
        assert fit_config(name, device="auto").hash() == fit_config(name).hash()
    assert TrainConfig.toy().device == "cpu" and TrainConfig.toy(device="auto").device == "auto"
