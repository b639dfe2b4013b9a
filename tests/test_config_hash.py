"""The fit's config hash (part of every record key) is pinned: these literals were computed
before the loss-term registry and the field-metadata hash rule, and a record built then must
still be done now. A change here re-fits every dataset."""
import pytest

from tetrapipe.fitting.config import FitConfig, LossWeights
from tetrapipe.pipeline import store

# preset -> {overrides: hash}; the overrides are those a build passes (resolution, seed;
# `device` says where a fit runs, never what it computes)
PINNED = {
    "toy": {(): "dc895426ca0059da", (("resolution", 16),): "20fec2180240e6aa",
            (("resolution", 32),): "dc895426ca0059da", (("resolution", 64),): "165b59499b4b38bf",
            (("resolution", 128),): "0f0fe3ee21c071cb", (("seed", 1),): "60ea9f150f1f42bc",
            (("resolution", 64), ("seed", 7)): "83773ea7674b472d",
            (("device", "cuda"),): "dc895426ca0059da"},
    "smoke": {(): "57281e05de0e8194", (("resolution", 16),): "57281e05de0e8194",
              (("resolution", 32),): "8f9edc6ea2cedb24", (("resolution", 64),): "a778f93489f17045",
              (("resolution", 128),): "f0091d7efd6e6e4a", (("seed", 1),): "f3b07a910222df3a",
              (("resolution", 64), ("seed", 7)): "2ec6d72b531e354f",
              (("device", "cuda"),): "57281e05de0e8194"},
    "paper": {(): "75b8ef8a5c69dcc8", (("resolution", 16),): "edb941fe0bdadc49",
              (("resolution", 32),): "573bc58ed163fe42", (("resolution", 64),): "d017a22c475fb28d",
              (("resolution", 128),): "75b8ef8a5c69dcc8", (("seed", 1),): "fe9203d3a65fad80",
              (("resolution", 64), ("seed", 7)): "acf0a91402dc3e8f",
              (("device", "cuda"),): "75b8ef8a5c69dcc8"},
    "fast": {(): "85134c4e8193a95f", (("resolution", 16),): "8aced88bd3189000",
             (("resolution", 32),): "29fc83c1ee918724", (("resolution", 64),): "90da725616bdb2c7",
             (("resolution", 128),): "85134c4e8193a95f", (("seed", 1),): "303f821f9530757c",
             (("resolution", 64), ("seed", 7)): "84a6547c580a513b",
             (("device", "cuda"),): "85134c4e8193a95f"},
    "oracle": {(): "d38cf1b520db6b06", (("resolution", 16),): "035440ab78e4f978",
               (("resolution", 32),): "d38cf1b520db6b06", (("resolution", 64),): "21cef61896ba4e12",
               (("resolution", 128),): "d17865f4fd49e6f3", (("seed", 1),): "3a49d1ee64661174",
               (("resolution", 64), ("seed", 7)): "e966557df49a4cc9",
               (("device", "cuda"),): "d38cf1b520db6b06"},
}

# the later-added fields, each at and away from the value it was introduced with (smoke)
PINNED_SMOKE_FIELDS = [
    ({"parity": True}, "b7d89688dd4743f8"),
    ({"presolve": True, "presolve_rounds": 4}, "c78c1f633f61d321"),
    ({"presolve": True, "presolve_rounds": 6, "presolve_trim": 2.0}, "911f8b21c11404de"),
    ({"open_band": 0}, "57281e05de0e8194"),
    ({"lr_final": 0.5, "keep_best": True}, "d85f4d422612cfd3"),
    ({"color_samples": 1000, "surface_points": 100}, "eba26e3ed7ec5f14"),
    ({"weights": LossWeights(surface=5.0)}, "c805754bf6844789"),
    ({"weights": LossWeights(chamfer=2.0)}, "5594ee083a92f773"),
]

@pytest.mark.parametrize("name", sorted(PINNED))
def test_preset_hashes_are_pinned(name):
    got = {kw: getattr(FitConfig, name)(**dict(kw)).hash() for kw in PINNED[name]}
    assert got == PINNED[name]

@pytest.mark.parametrize(("kw", "want"), PINNED_SMOKE_FIELDS)
def test_later_fields_enter_the_hash_only_away_from_their_first_value(kw, want):
    assert FitConfig.smoke(**kw).hash() == want

def test_record_key_of_a_preset_is_pinned():
    key = store.record_key({"model.obj": "ab" * 32}, FitConfig.fast().hash(), "g" * 16)
    assert key == "54cf8e9453e01032a51f73ad05095676"
