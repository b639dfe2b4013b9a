"""Lossless pruning: the pruned TetUNet equals the unpruned one on the core; data round trip."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from tetrapipe.diffusion import unet
from tetrapipe.diffusion.config import ModelConfig
from tetrapipe.diffusion.hierarchy import build_hierarchy
from tetrapipe.diffusion.prune import dilate, prune, push_down, surface_vertices
from tetrapipe.diffusion.reach import Reach
from tetrapipe.diffusion.tetraconv import TetraConv
from tetrapipe.diffusion.unet import TetUNet
from tetrapipe.pipeline.dataset import normalize, surface_mask
from tetrapipe.pipeline.marching import marching_tets

#: Two levels, every kind of block (linear attention, self-attention, transformer), on a
#: grid large enough against the receptive field that the exact pruning drops vertices.
SMALL = dict(resolutions=[48, 40], channels=[8, 8], num_blocks=[1, 1],
             linear_attention=[True, False], attention=[False, True], dropout=[0.0, 0.0],
             vit_depth=1, knn=[8], group_norm_groups=4, attention_heads=2, attention_head_dim=4,
             vit_head_dim=4, fourier_dim=8, checkpoint=[False, False])


def _spheres(vertices, spheres):
    return np.stack([np.linalg.norm(vertices - np.asarray(c), axis=1) - r for c, r in spheres]).astype(np.float32)


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    cfg = ModelConfig(**SMALL)
    h = build_hierarchy(cfg.resolutions, cache_dir=tmp_path_factory.mktemp("cache"), knn=cfg.knn)
    sdf = _spheres(h.levels[0].grid.vertices, [((0.5, 0.5, 0.4), 0.15), ((0.4, 0.6, 0.5), 0.1)])
    return cfg, h, sdf, prune(h, cfg, sdf)


def _randomised(net: TetUNet, seed: int) -> TetUNet:
    """Every parameter (norm scales and biases included) away from its init."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in net.parameters():
            p.add_(0.2 * torch.randn(p.shape, generator=gen))
    return net.eval()


def _masked_input(h, sdf, seed):
    """Data as the dataset masks it: sdf +-1 and deform 0 off the surface; the rest random."""
    gen = np.random.default_rng(seed)
    n = h.levels[0].num_vertices
    x = np.concatenate([sdf[:, :, None] * 10, gen.uniform(-0.4, 0.4, (len(sdf), n, 3)),
                        gen.uniform(0, 1, (len(sdf), n, 3))], axis=2).astype(np.float32)
    return normalize(x, 0.45, h.levels[0].grid.edges)


def test_pruned_network_equals_unpruned_on_the_core(setup):
    cfg, h, sdf, p = setup
    assert p.exact
    n0 = h.levels[0].num_vertices
    s = p.stats["levels"][0]
    assert s["core"] < s["kept"] < n0                    # the dilation matters, and it drops some
    torch.manual_seed(0)
    ref = _randomised(TetUNet(cfg, p.reference), seed=1)
    pruned = TetUNet(cfg, p.hierarchy).eval()
    pruned.load_state_dict(ref.state_dict())               # tables are not in the state dict
    x = torch.from_numpy(_masked_input(h, sdf, seed=2))
    logsnr = torch.tensor([-2.0, 5.0])
    core_full = torch.as_tensor(np.flatnonzero(p.core[0]))
    with torch.no_grad():
        y = ref(x, logsnr)
        yp = pruned(p.gather(x), logsnr)
        assert yp.shape == (2, s["kept"], 7)
        assert torch.allclose(yp[:, torch.as_tensor(p.core_index)], y[:, core_full], atol=1e-5, rtol=1e-5)
        # whatever the dropped vertices hold, the core outputs of the full network stay
        x2 = x.clone()
        x2[:, torch.as_tensor(np.flatnonzero(~p.kept[0]))] = 3.0
        assert torch.allclose(ref(x2, logsnr)[:, core_full], y[:, core_full], atol=1e-5)
        # but the kept margin is read: changing it changes the core outputs
        x3 = x.clone()
        margin = torch.as_tensor(np.flatnonzero(p.kept[0] & ~p.core[0]))
        x3[:, margin] += 1.0
        assert not torch.allclose(ref(x3, logsnr)[:, core_full], y[:, core_full], atol=1e-3)


def test_pruned_tables_are_the_full_tables_restricted(setup):
    cfg, h, sdf, p = setup
    ph = p.hierarchy
    for lv_full, lv in zip(h.levels, ph.levels):
        idx = lv.index
        back = np.where(lv.neighbors >= 0, idx[np.maximum(lv.neighbors, 0)], -1)
        full = lv_full.neighbors[idx]
        assert np.array_equal(back[back >= 0], full[back >= 0])   # kept entries unchanged, in place
        assert not np.isin(full[back < 0], idx).any()              # only dropped ones became -1
        assert lv.grid.num_vertices == len(idx)
        assert set(np.unique(lv.grid.tets).tolist()) <= set(range(len(idx)))
    for l in range(len(h.down)):
        fi, ci = ph.levels[l].index, ph.levels[l + 1].index
        d = ph.down[l]
        assert np.array_equal(np.where(d >= 0, fi[np.maximum(d, 0)], -1)[d >= 0], h.down[l][ci][d >= 0])
        u = ph.up[l]
        assert np.array_equal(np.where(u >= 0, ci[np.maximum(u, 0)], -1)[u >= 0], h.up[l][fi][u >= 0])
    # the core is the sign-crossing set of the shapes, pushed down
    assert np.array_equal(p.core[0], surface_vertices(sdf, h.levels[0].grid.edges))
    assert np.array_equal(p.core[1], push_down(h, p.core[0])[1])


@pytest.mark.parametrize("rings", [None, 1])
def test_unprune_restores_the_masked_data_and_the_mesh(setup, rings):
    cfg, h, sdf, p0 = setup
    p = p0 if rings is None else prune(h, cfg, sdf, rings=rings)
    if rings is not None:
        assert not p.exact and p.hierarchy.levels[0].core is None
        assert np.array_equal(p.kept[0], dilate(p.core[0], h.levels[0].grid.edges, 1))
    x = _masked_input(h, sdf, seed=3)
    back = p.unprune(p.gather(x))
    assert back.shape == x.shape
    assert np.array_equal(np.sign(back[..., 0]), np.sign(x[..., 0]))    # every vertex's sign
    assert np.array_equal(back[..., 1:4], x[..., 1:4])                  # deform (0 when dropped)
    assert np.array_equal(back[:, p.index], x[:, p.index])              # kept: untouched
    grid = h.levels[0].grid
    for i in range(len(x)):
        meshes = [marching_tets(torch.from_numpy(grid.vertices), torch.from_numpy(grid.tets),
                                torch.from_numpy(np.ascontiguousarray(a[i, :, 0])),
                                torch.from_numpy(np.ascontiguousarray(a[i, :, 4:7])))
                  for a in (x, back)]
        for u, v in zip(*meshes):
            assert torch.equal(u, v)
    # torch in, torch out
    t = p.unprune(torch.from_numpy(p.gather(x)))
    assert isinstance(t, torch.Tensor) and np.array_equal(t.numpy(), back)


def test_surface_vertices_matches_the_dataset_masking(setup):
    _, h, sdf, _ = setup
    edges = h.levels[0].grid.edges
    assert np.array_equal(surface_vertices(sdf, edges), surface_mask(sdf, edges).any(0))
    assert np.array_equal(surface_vertices(sdf[0], edges), surface_mask(sdf[0], edges))


def test_toy_network_reaches_the_whole_toy_grid(tmp_path):
    """Documented fact: the toy U-Net's receptive field spans the R=32 grid from a small
    sphere, so the exact pruning keeps every vertex (use `rings` for a real cut)."""
    cfg = ModelConfig.toy()
    h = build_hierarchy(cfg.resolutions, cache_dir=tmp_path, knn=cfg.knn)
    sdf = _spheres(h.levels[0].grid.vertices, [((0.0, 0.0, 0.0), 0.2)])
    assert prune(h, cfg, sdf).stats["kept_fraction"] == 1.0
    assert prune(h, cfg, sdf, rings=2).stats["levels"][0]["kept_fraction"] < 0.5


def test_prune_rejects_bad_input(setup):
    cfg, h, sdf, p = setup
    with pytest.raises(ValueError, match="empty"):
        prune(h, cfg, np.ones((1, h.levels[0].num_vertices), np.float32))
    with pytest.raises(ValueError, match="vertices"):
        prune(h, cfg, sdf[:, :10])
    with pytest.raises(ValueError, match="already pruned"):
        prune(p.hierarchy, cfg, sdf)


# ----------------------------------------------------------------- the reach protocol
class NeighbourMix(torch.nn.Module):
    """A level block for the registry test: x + TetraConv over the level's neighbours."""

    def __init__(self, channels: int, neighbors: np.ndarray):
        super().__init__()
        self.conv = TetraConv(channels, channels, neighbors)

    @classmethod
    def from_config(cls, config, level, lv):
        return cls(config.channels[level], lv.neighbors)

    def forward(self, x):
        return x + self.conv(x)

    def reach(self, needed):
        return self.conv.reach(needed) | needed


class BlindMix(NeighbourMix):
    """NeighbourMix with a wrong reach (as if it read no neighbour)."""

    def reach(self, needed):
        return np.asarray(needed, bool).copy()


class NoReach(torch.nn.Module):
    """A level block that mixes vertices (a mean over them) and cannot say which."""

    @classmethod
    def from_config(cls, config, level, lv):
        return cls()

    def forward(self, x):
        return x + x.mean(dim=1, keepdim=True)


@pytest.fixture
def registry(monkeypatch):
    """LEVEL_BLOCKS as a copy the test may extend (the module's entries untouched)."""
    monkeypatch.setattr(unet, "LEVEL_BLOCKS", dict(unet.LEVEL_BLOCKS))
    return unet.LEVEL_BLOCKS


def test_every_block_implements_the_reach_protocol(setup):
    cfg, h, sdf, p = setup
    net = TetUNet(cfg, p.reference)
    kinds = {type(b) for b in net.blocks()}
    assert kinds >= {TetraConv, unet.LevelBlock, unet.ResBlock, unet.LinearAttention,
                     unet.SelfAttention, unet.TransformerBlock, unet.OutHead}
    assert all(isinstance(b, Reach) for b in net.blocks())
    assert set(unet.LEVEL_BLOCKS) == {"linear", "self"}
    assert not isinstance(torch.nn.Linear(2, 2), Reach)


def test_a_new_level_block_is_one_class_and_one_registration(setup, registry):
    """Registered under a name and named by ModelConfig.level_blocks, the block is built
    into the network and the exact pruning follows its reach: the pruned network still
    equals the unpruned one on the core."""
    _, h, sdf, _ = setup
    unet.register_level_block("neighbour-mix")(NeighbourMix)
    cfg = ModelConfig(**{**SMALL, "linear_attention": [False, False],
                         "level_blocks": ["neighbour-mix", None]})
    p = prune(h, cfg, sdf)
    net = TetUNet(cfg, p.reference)
    assert isinstance(net.encoder[0][0].attn, NeighbourMix)
    assert "neighbour-mix" in net.describe()
    torch.manual_seed(0)
    ref = _randomised(net, seed=1)
    pruned = TetUNet(cfg, p.hierarchy).eval()
    pruned.load_state_dict(ref.state_dict())
    x = torch.from_numpy(_masked_input(h, sdf, seed=2))
    logsnr = torch.tensor([-2.0, 5.0])
    core_full = torch.as_tensor(np.flatnonzero(p.core[0]))
    with torch.no_grad():
        y = ref(x, logsnr)[:, core_full]
        yp = pruned(p.gather(x), logsnr)[:, torch.as_tensor(p.core_index)]
    assert torch.allclose(yp, y, atol=1e-5, rtol=1e-5)
    # the block's reach counts: the same block claiming to read only `needed` keeps fewer
    unet.register_level_block("blind-mix")(BlindMix)
    blind = ModelConfig(**{**SMALL, "linear_attention": [False, False],
                           "level_blocks": ["blind-mix", None]})
    assert prune(h, blind, sdf).kept[0].sum() < p.kept[0].sum()


def test_a_block_without_reach_is_refused_by_name(setup, registry):
    _, h, sdf, _ = setup
    with pytest.raises(TypeError, match=r"level block 'mean': block NoReach has no reach"):
        unet.register_level_block("mean")(NoReach)
    assert "mean" not in registry
    registry["mean"] = NoReach                      # slipped in without the registration
    cfg = ModelConfig(**{**SMALL, "linear_attention": [False, False],
                         "level_blocks": ["mean", None]})
    with pytest.raises(TypeError, match=r"pruning: block NoReach has no reach\(needed\)"):
        prune(h, cfg, sdf)
    # the ring pruning reads no reach, so it still works
    assert not prune(h, cfg, sdf, rings=1).exact
    with pytest.raises(ValueError, match=r"no level block 'nothing' \(registered: linear, mean"):
        TetUNet(ModelConfig(**{**SMALL, "linear_attention": [False, False],
                               "level_blocks": ["nothing", None]}), h)
    with pytest.raises(ValueError, match="keep one"):
        ModelConfig(**{**SMALL, "level_blocks": ["mean", None]})
