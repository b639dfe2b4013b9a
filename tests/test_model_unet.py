"""TetraConv (one-hot kernels, chunked vs dense, gradcheck) and the TetUNet."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from tetrapipe.diffusion.config import ModelConfig
from tetrapipe.diffusion.hierarchy import build_hierarchy
from tetrapipe.diffusion.tetraconv import TetraConv, tetra_conv, tetra_conv_dense
from tetrapipe.diffusion.unet import TetUNet
from tetrapipe.flows.presets import model_config


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    return build_hierarchy([12, 8], cache_dir=tmp_path_factory.mktemp("cache"))


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    cfg = ModelConfig.toy()
    return cfg, build_hierarchy(cfg.resolutions, cache_dir=tmp_path_factory.mktemp("cache"), knn=cfg.knn)


def _tables(h):
    """(name, table, N_src) for a same-level, a strided (children) and a transposed table,
    with some entries knocked out to -1."""
    nb = h.levels[0].neighbors.copy()
    down = h.down[0].copy()
    down[::3, 2] = -1
    up = h.up[0].copy()
    up[1::4, 0] = -1
    return [("neighbors", nb, h.levels[0].num_vertices), ("down", down, h.levels[0].num_vertices),
            ("up", up, h.levels[1].num_vertices)]


def test_one_hot_weight_gathers_one_bin(small):
    gen = torch.Generator().manual_seed(0)
    for name, table, n_src in _tables(small):
        k = table.shape[1]
        x = torch.randn(2, n_src, 3, generator=gen)
        for slot in (0, 1, k - 1):
            w = torch.zeros(3, k * 3)
            w[:, slot * 3:(slot + 1) * 3] = torch.eye(3)
            y = tetra_conv(x, table, w)
            t = torch.as_tensor(table[:, slot])
            want = torch.where((t >= 0)[None, :, None], x[:, t.clamp(min=0)], torch.zeros(()))
            assert torch.equal(y, want), (name, slot)


@pytest.mark.parametrize("chunk_bytes", [64, 5000, None])
def test_chunked_matches_dense_forward_and_backward(small, chunk_bytes):
    gen = torch.Generator().manual_seed(1)
    for name, table, n_src in _tables(small):
        k = table.shape[1]
        x = torch.randn(3, n_src, 4, generator=gen, dtype=torch.float64, requires_grad=True)
        w = torch.randn(5, k * 4, generator=gen, dtype=torch.float64, requires_grad=True)
        b = torch.randn(5, generator=gen, dtype=torch.float64, requires_grad=True)
        g = torch.randn(3, table.shape[0], 5, generator=gen, dtype=torch.float64)
        y1 = tetra_conv(x, table, w, b, chunk_bytes=chunk_bytes)
        grads1 = torch.autograd.grad(y1, (x, w, b), g)
        y2 = tetra_conv_dense(x, table, w, b)
        grads2 = torch.autograd.grad(y2, (x, w, b), g)
        assert torch.allclose(y1, y2, atol=1e-12), name
        for a, c in zip(grads1, grads2):
            assert torch.allclose(a, c, atol=1e-10), name


def test_tetraconv_gradcheck(small):
    gen = torch.Generator().manual_seed(2)
    for name, table, n_src in _tables(small):
        k = table.shape[1]
        x = torch.randn(1, n_src, 2, generator=gen, dtype=torch.float64, requires_grad=True)
        w = torch.randn(2, k * 2, generator=gen, dtype=torch.float64, requires_grad=True)
        b = torch.randn(2, generator=gen, dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(lambda x, w, b: tetra_conv(x, table, w, b, chunk_bytes=512),
                                        (x, w, b)), name


def test_bfloat16_tetraconv_close_to_float32(small):
    table = small.levels[0].neighbors
    gen = torch.Generator().manual_seed(3)
    x = torch.randn(1, table.shape[0], 16, generator=gen)
    conv = TetraConv(16, 8, table)
    y32 = conv(x).detach()
    y16 = tetra_conv(x.bfloat16(), table, conv.weight.bfloat16(), conv.bias.bfloat16())
    assert y16.dtype == torch.bfloat16
    assert float((y16.float() - y32).abs().max() / y32.abs().max()) < 2e-2  # bf16: 8-bit mantissa


def test_tetraconv_under_bf16_autocast_runs_in_bf16_with_float32_grads(small):
    """torch does not autocast a custom Function: TetraConv casts itself, as a Linear would,
    and its float32 parameters get float32 gradients close to the float32 pass's."""
    table = small.levels[0].neighbors
    gen = torch.Generator().manual_seed(4)
    x = torch.randn(2, table.shape[0], 16, generator=gen)
    conv = TetraConv(16, 8, table)
    y32 = conv(x)
    y32.square().mean().backward()
    g32 = conv.weight.grad.clone()
    conv.weight.grad = None
    with torch.autocast("cpu", dtype=torch.bfloat16):
        y16 = conv(x)
    assert y16.dtype == torch.bfloat16
    assert float((y16.float() - y32.detach()).abs().max() / y32.detach().abs().max()) < 2e-2
    y16.float().square().mean().backward()
    assert conv.weight.grad.dtype == torch.float32
    assert float((conv.weight.grad - g32).abs().max() / g32.abs().max()) < 5e-2


def test_groupnorm_statistics_stay_float32_under_bf16(small):
    from tetrapipe.diffusion.unet import GroupNorm

    gn = GroupNorm(4, 16)
    gen = torch.Generator().manual_seed(5)
    x = 300.0 + torch.randn(2, 500, 16, generator=gen)    # a large mean: bf16 statistics break
    ref = gn(x)
    y = gn(x.bfloat16())
    assert y.dtype == torch.bfloat16
    # the error is the input's own bf16 rounding (300 +- 1 in 8 bits: steps of 2), not the
    # statistics': computed in bf16 the variance would be mostly rounding
    xr = gn(x.bfloat16().float())
    assert float((y.float() - xr).abs().max()) < 0.05
    assert float((ref - xr).abs().max()) < 2.5


def test_tetraconv_module_checks_shapes(small):
    table = small.levels[0].neighbors
    conv = TetraConv(3, 4, table)
    with pytest.raises(ValueError, match="expects"):
        conv(torch.zeros(1, table.shape[0] + 1, 3))
    with pytest.raises(ValueError, match="entries"):
        TetraConv(3, 4, np.full((5, 16), 7, np.int64), num_source=5)
    assert "weight" in conv.state_dict() and "index" not in conv.state_dict()


def test_toy_unet_forward_backward_deterministic(toy):
    cfg, h = toy
    torch.manual_seed(0)
    net = TetUNet(cfg, h)
    torch.manual_seed(0)
    twin = TetUNet(cfg, h)
    for a, b in zip(net.state_dict().values(), twin.state_dict().values()):
        assert torch.equal(a, b)                                       # seeded init
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(2, h.levels[0].num_vertices, 7, generator=gen)
    logsnr = torch.tensor([-4.0, 6.0])
    y = net(x, logsnr)
    assert y.shape == x.shape and torch.isfinite(y).all()
    assert torch.equal(y, twin(x, logsnr))                             # same weights, same output
    assert not torch.allclose(y[0], net(x, logsnr.flip(0))[0])         # logSNR conditions it
    y.square().mean().backward()
    grads = {n: p.grad for n, p in net.named_parameters()}
    assert all(g is not None and torch.isfinite(g).all() for g in grads.values())
    assert sum(bool(g.abs().sum() > 0) for g in grads.values()) == len(grads)
    assert net.num_parameters() == sum(p.numel() for p in net.parameters())


def _block_params(cin, cout, k, t):
    """ResBlock: two TetraConvs, two GroupNorms, FiLM, skip Linear when the width changes."""
    conv = lambda a, b: k * a * b + b                                  # noqa: E731
    return conv(cin, cout) + conv(cout, cout) + 4 * cout + t * 2 * cout + 2 * cout + (
        cin * cout + cout if cin != cout else 0)


def test_toy_parameter_count_matches_hand_count(toy):
    cfg, h = toy
    with torch.device("meta"):
        net = TetUNet(cfg, h)
    k, t, c = 16, cfg.time_channels, cfg.channels
    f = cfg.fourier_dim
    n = (f // 2) + (f + 1) * t + t + t * t + t                          # logSNR embedding
    n += k * 7 * c[0] + c[0]                                           # in conv
    for l in range(3):
        n += _block_params(c[l], c[l], k, t) + _block_params(2 * c[l], c[l], k, t)
    for l in range(2):
        n += 2 * (8 * c[l] * c[l + 1]) + c[l + 1] + c[l]               # down + up (knn 8)
    cb = c[-1]
    n += 2 * (2 * cb) + 3 * cb * cb + cb * cb + cb + 4 * cb * cb + 4 * cb + 4 * cb * cb + cb  # ViT
    n += 2 * c[0] + k * c[0] * 7 + 7                                   # out head
    assert net.num_parameters() == n


#: TetUNet parameters of the paper128 preset (`bench/model_info.py params paper128`),
#: pinned so that a change to the architecture shows up here.
PAPER128_PARAMETERS = 296_320_263


def test_preset_parameter_counts(tmp_path):
    """Counts do not depend on the grid (only K and the widths do), so the paper presets are
    counted on small grids with their kNN widths, on the meta device."""
    counts = {}
    for name in ("toy", "paper128", "paper192"):
        cfg = model_config(name)
        small = ModelConfig.from_dict({**cfg.to_dict(), "resolutions": [20, 16, 12, 8, 4][-cfg.num_levels:]})
        h = build_hierarchy(small.resolutions, cache_dir=tmp_path, knn=small.knn)
        with torch.device("meta"):
            counts[name] = TetUNet(small, h).num_parameters()
    assert counts["paper128"] == counts["paper192"]                   # same network, other levels
    assert counts["toy"] == 1_020_935                                 # hand-counted above
    assert counts["paper128"] == PAPER128_PARAMETERS


def test_unet_rejects_mismatched_hierarchy(toy, small):
    cfg, _ = toy
    with pytest.raises(ValueError, match="resolutions"):
        TetUNet(cfg, small)
    net = TetUNet(cfg, toy[1])
    with pytest.raises(ValueError, match="expects"):
        net(torch.zeros(1, 10, 7), torch.zeros(1))


def test_reach_covers_the_gradient_support(toy):
    """The outputs at a vertex depend (autograd) only on inputs `reach` marks, with core
    masks in place (with none, everything is reached through the global operations)."""
    from tetrapipe.diffusion.prune import push_down

    cfg, h = toy
    n0 = h.levels[0].num_vertices
    core0 = np.zeros(n0, bool)
    core0[[5, 6]] = True
    ref = h.with_core(push_down(h, core0))
    torch.manual_seed(0)
    net = TetUNet(cfg, ref).eval()
    x = torch.randn(1, n0, 7, dtype=torch.float64, requires_grad=True)
    net = net.double()
    y = net(x, torch.zeros(1, dtype=torch.float64))
    (g,) = torch.autograd.grad(y[0, 5].sum(), x)
    support = g[0].abs().sum(1).numpy() > 0
    one = np.zeros(n0, bool)
    one[5] = True
    reach = TetUNet(cfg, ref).reach(one)[0]
    assert support.any() and not (support & ~reach).any()
    assert TetUNet(cfg, h).reach(one)[0].all()
