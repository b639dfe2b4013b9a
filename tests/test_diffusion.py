"""Diffusion schedule, loss, ancestral sampler and EMA (tetrapipe.diffusion.process).

References are written independently here in float64 numpy/math (the textbook forms, not the
module's stable rewrites), and full sampler loops are checked against closed-form denoisers.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch import nn
from torch.optim.swa_utils import AveragedModel

from tetrapipe.diffusion.process import (
    EMA,
    Diffusion,
    DiffusionConfig,
    alpha_sigma,
    logsnr_schedule,
    loss_weight,
)


def ref_logsnr(t, lmin=-15.0, lmax=15.0, noise_d=32.0, image_d=128.0):
    t_min, t_max = math.atan(math.exp(-lmax / 2)), math.atan(math.exp(-lmin / 2))
    return -2 * np.log(np.tan(t_min + np.asarray(t, np.float64) * (t_max - t_min))) + 2 * math.log(noise_d / image_d)


def ref_alpha_sigma(logsnr):
    snr = np.exp(np.asarray(logsnr, np.float64))
    return np.sqrt(snr / (1 + snr)), np.sqrt(1 / (1 + snr))


# -- schedule -------------------------------------------------------------------------------

def test_logsnr_endpoints_match_range_plus_shift():
    cfg = DiffusionConfig()
    t = torch.tensor([0.0, 1.0], dtype=torch.float64)
    l = logsnr_schedule(t, cfg)
    shift = 2 * math.log(32 / 128)
    assert l.dtype == torch.float64
    assert l[0].item() == pytest.approx(15.0 + shift, abs=1e-9)
    assert l[1].item() == pytest.approx(-15.0 + shift, abs=1e-9)
    flat = DiffusionConfig(noise_d=1, image_d=1, logsnr_min=-10, logsnr_max=20)
    l = logsnr_schedule(t, flat)
    assert l.tolist() == pytest.approx([20.0, -10.0], abs=1e-9)


def test_logsnr_matches_reference_and_is_strictly_decreasing():
    t = torch.linspace(0, 1, 1001, dtype=torch.float64)
    l = logsnr_schedule(t, DiffusionConfig())
    np.testing.assert_allclose(l.numpy(), ref_logsnr(t.numpy()), rtol=0, atol=1e-10)
    assert (l[1:] < l[:-1]).all()
    # float input keeps float32, python float works too
    assert logsnr_schedule(torch.rand(5), DiffusionConfig()).dtype == torch.float32
    assert float(logsnr_schedule(0.5, DiffusionConfig())) == pytest.approx(ref_logsnr(0.5), abs=1e-5)


def test_shift_moves_logsnr_by_exactly_two_log_ratio():
    t = torch.linspace(0, 1, 257, dtype=torch.float64)
    base = logsnr_schedule(t, DiffusionConfig(noise_d=64, image_d=64))
    for noise_d, image_d in [(32, 128), (32, 32), (64, 192), (48, 24)]:
        shifted = logsnr_schedule(t, DiffusionConfig(noise_d=noise_d, image_d=image_d))
        np.testing.assert_allclose((shifted - base).numpy(), 2 * math.log(noise_d / image_d),
                                   rtol=0, atol=1e-12)
    assert DiffusionConfig.for_resolution(32).shift == 1.0
    assert DiffusionConfig.for_resolution(128).shift == 0.25
    assert DiffusionConfig().shift == 0.25


def test_alpha_sigma_unit_norm_and_snr():
    l = torch.linspace(-20, 20, 401, dtype=torch.float64)
    a, s = alpha_sigma(l)
    np.testing.assert_allclose((a ** 2 + s ** 2).numpy(), 1.0, atol=1e-12)
    np.testing.assert_allclose(torch.log(a ** 2 / s ** 2).numpy(), l.numpy(), atol=1e-9)
    ra, rs = ref_alpha_sigma(l.numpy())
    np.testing.assert_allclose(a.numpy(), ra, atol=1e-12)
    np.testing.assert_allclose(s.numpy(), rs, atol=1e-12)


def test_config_rejects_bad_values():
    for kwargs in [dict(noise_d=0), dict(image_d=-1), dict(logsnr_min=5, logsnr_max=5),
                   dict(min_snr=0), dict(offset_noise=-0.1)]:
        with pytest.raises(ValueError):
            DiffusionConfig(**kwargs)


# -- loss -----------------------------------------------------------------------------------

def test_loss_weight_formula():
    l = torch.linspace(-15, 15, 301, dtype=torch.float64)
    snr = np.exp(l.numpy())
    np.testing.assert_allclose(loss_weight(l, 5.0).numpy(), np.minimum(snr, 5) / (snr + 1), rtol=1e-12)
    np.testing.assert_allclose(loss_weight(l, 1.0).numpy(), np.minimum(snr, 1) / (snr + 1), rtol=1e-12)
    assert (loss_weight(l, None) == 1).all()
    assert torch.isfinite(loss_weight(torch.tensor([200.0, -200.0]), 5.0)).all()


def test_weighted_v_mse_equals_min_snr_weighted_x_mse():
    # the docstring's derivation: weight * ||v - v_hat||^2 == min(SNR, 5) * ||x - x_hat||^2
    g = torch.Generator().manual_seed(3)
    x = torch.rand(4, 50, 7, generator=g, dtype=torch.float64) * 2 - 1
    eps = torch.randn(4, 50, 7, generator=g, dtype=torch.float64)
    l = torch.tensor([-6.0, -0.5, 1.0, 9.0], dtype=torch.float64)
    a, s = (v[:, None, None] for v in alpha_sigma(l))
    z, v = a * x + s * eps, a * eps - s * x
    v_hat = torch.randn(4, 50, 7, generator=g, dtype=torch.float64)
    x_hat = a * z - s * v_hat
    lhs = loss_weight(l, 5.0) * (v - v_hat).square().mean(dim=(1, 2))
    rhs = torch.clamp(torch.exp(l), max=5.0) * (x - x_hat).square().mean(dim=(1, 2))
    np.testing.assert_allclose(lhs.numpy(), rhs.numpy(), rtol=1e-10)


class PerVertexLinear(nn.Module):
    """v_hat = W z + b + w_l logsnr, applied to each vertex on its own."""

    def __init__(self, c: int, seed: int):
        super().__init__()
        torch.manual_seed(seed)
        self.lin = nn.Linear(c, c)
        self.wl = nn.Parameter(torch.randn(c) * 0.1)

    def forward(self, z, logsnr):
        return self.lin(z) + self.wl * logsnr[:, None, None]


def _loss_case(seed: int, t: list[float], model_seed: int, b: int = 3, n: int = 20, c: int = 7):
    """(x0, eps, t, model) of a loss test and the reference's (logsnr, v, v_hat), computed
    in float64 numpy from the schedule's closed form, not from diffusion.process."""
    g = torch.Generator().manual_seed(seed)
    x0 = torch.rand(b, n, c, generator=g) * 2 - 1
    eps = torch.randn(b, n, c, generator=g)
    t = torch.tensor(t)
    model = PerVertexLinear(c, model_seed)
    l = ref_logsnr(t.numpy())
    a, s = ref_alpha_sigma(l)
    xn, en = x0.double().numpy(), eps.double().numpy()
    z = a[:, None, None] * xn + s[:, None, None] * en
    v = a[:, None, None] * en - s[:, None, None] * xn
    with torch.no_grad():
        v_hat = model(torch.from_numpy(z).float(), torch.from_numpy(l).float()).double().numpy()
    return (x0, eps, t, model), (l, v, v_hat)


def test_loss_matches_independent_reference():
    (x0, eps, t, model), (l, v, v_hat) = _loss_case(0, [0.05, 0.5, 0.93], 1)
    diff = Diffusion(DiffusionConfig())
    got = diff.losses(model, x0, t=t, noise=eps)
    snr = np.exp(l)
    want = np.minimum(snr, 5) / (snr + 1) * ((v_hat - v) ** 2).mean(axis=(1, 2))
    np.testing.assert_allclose(got.detach().numpy(), want, rtol=1e-5)
    assert diff.loss(model, x0, t=t, noise=eps).item() == pytest.approx(want.mean(), rel=1e-5)
    plain = Diffusion(DiffusionConfig(min_snr=None)).losses(model, x0, t=t, noise=eps)
    np.testing.assert_allclose(plain.detach().numpy(), ((v_hat - v) ** 2).mean(axis=(1, 2)), rtol=1e-5)


def test_channel_weights_give_a_weighted_mean_over_channels():
    (x0, eps, t, model), (_, v, v_hat) = _loss_case(4, [0.1, 0.5, 0.9], 2)
    c = x0.shape[2]
    w = [3.0, 1.0, 1.0, 1.0, 0.5, 0.5, 0.5]
    plain = Diffusion(DiffusionConfig(min_snr=None)).losses(model, x0, t=t, noise=eps)
    same = Diffusion(DiffusionConfig(min_snr=None, channel_weights=[2.0] * c)).losses(
        model, x0, t=t, noise=eps)
    got = Diffusion(DiffusionConfig(min_snr=None, channel_weights=w)).losses(model, x0, t=t, noise=eps)
    want = (((v_hat - v) ** 2) * np.array(w)).sum(axis=2).mean(axis=1) / sum(w)
    np.testing.assert_allclose(got.detach().numpy(), want, rtol=1e-5)
    np.testing.assert_allclose(same.detach().numpy(), plain.detach().numpy(), rtol=1e-6)
    assert DiffusionConfig(channel_weights=[1, 2]).channel_weights == (1.0, 2.0)   # checkpoint lists
    with pytest.raises(ValueError, match="channel_weights"):
        Diffusion(DiffusionConfig(channel_weights=[1.0, 1.0])).losses(model, x0, t=t, noise=eps)
    for bad in ([], [1.0, -1.0], [0.0, 0.0]):
        with pytest.raises(ValueError, match="channel_weights"):
            DiffusionConfig(channel_weights=bad)


def test_loss_mask_only_counts_masked_vertices():
    b, n, c = 2, 30, 7
    g = torch.Generator().manual_seed(1)
    x0 = torch.rand(b, n, c, generator=g) * 2 - 1
    eps = torch.randn(b, n, c, generator=g)
    t = torch.tensor([0.2, 0.7])
    mask = torch.zeros(b, n, dtype=torch.bool)
    mask[0, ::3] = True
    mask[1, 5:12] = True
    model = PerVertexLinear(c, 2)
    diff = Diffusion()
    full = diff.losses(model, x0, mask=mask, t=t, noise=eps)
    # the per-vertex model makes each sample's masked loss the loss of its masked subset
    for i in range(b):
        idx = mask[i].nonzero()[:, 0]
        sub = diff.losses(model, x0[i:i + 1, idx], t=t[i:i + 1], noise=eps[i:i + 1, idx])
        assert full[i].item() == pytest.approx(sub.item(), rel=1e-6)
    # values at masked-out vertices do not matter
    x1, e1 = x0.clone(), eps.clone()
    x1[~mask] = 0.9
    e1[~mask] = 5.0
    np.testing.assert_allclose(diff.losses(model, x1, mask=mask, t=t, noise=e1).detach().numpy(),
                               full.detach().numpy(), rtol=1e-6)
    # a (N,) mask broadcasts over the batch; an empty mask contributes 0
    shared = diff.losses(model, x0, mask=mask[0], t=t, noise=eps)
    assert shared[0].item() == pytest.approx(full[0].item(), rel=1e-6)
    empty = mask.clone()
    empty[1] = False
    assert diff.losses(model, x0, mask=empty, t=t, noise=eps)[1].item() == 0.0


def test_loss_is_seeded_and_backpropagates():
    x0 = torch.rand(4, 16, 7, generator=torch.Generator().manual_seed(0)) * 2 - 1
    model = PerVertexLinear(7, 0)
    diff = Diffusion()
    a = diff.loss(model, x0, torch.Generator().manual_seed(11))
    b = diff.loss(model, x0, torch.Generator().manual_seed(11))
    c = diff.loss(model, x0, torch.Generator().manual_seed(12))
    assert a.ndim == 0 and a.item() == b.item() and a.item() != c.item()
    a.backward()
    grads = [p.grad for p in model.parameters()]
    assert all(g is not None and torch.isfinite(g).all() and g.abs().sum() > 0 for g in grads)


def test_offset_noise_adds_a_shared_per_channel_offset():
    x0 = torch.zeros(4000, 32, 3)
    g = torch.Generator().manual_seed(5)
    eps = Diffusion(DiffusionConfig(offset_noise=0.5)).noise_like(x0, g)
    # variance of the vertex mean: 1/N from the iid part plus 0.25 from the shared offset
    var_mean = eps.mean(dim=1).var().item()
    assert var_mean == pytest.approx(1 / 32 + 0.25, rel=0.06)
    # within a sample the iid part is unchanged (deviation from the mean)
    assert (eps - eps.mean(dim=1, keepdim=True)).var().item() == pytest.approx(31 / 32, rel=0.02)
    plain = Diffusion().noise_like(x0, torch.Generator().manual_seed(5))
    assert plain.mean(dim=1).var().item() == pytest.approx(1 / 32, rel=0.06)


def test_loss_rejects_wrong_shapes():
    diff = Diffusion()
    with pytest.raises(ValueError):
        diff.loss(lambda z, l: z, torch.zeros(4, 7))
    with pytest.raises(ValueError):
        diff.loss(lambda z, l: z[:, :, :3], torch.zeros(2, 4, 7))


# -- sampler --------------------------------------------------------------------------------

class ConstantDenoiser:
    """The optimal v-prediction when x0 is always the constant c: x_hat = c."""

    def __init__(self, c: torch.Tensor):
        self.c = c

    def __call__(self, z, logsnr):
        a, s = alpha_sigma(logsnr.double())
        a, s = a[:, None, None], s[:, None, None]
        return ((a * z.double() - self.c.double()) / s).to(z.dtype)


@pytest.mark.parametrize("steps", [1, 2, 7, 32])
@pytest.mark.parametrize("clip", [True, False])
@pytest.mark.parametrize("eta", [1.0, 0.5, 0.0])
def test_sampler_returns_constant_data(steps, clip, eta):
    c = torch.linspace(-0.95, 0.95, 40 * 7).reshape(1, 40, 7)
    diff = Diffusion(DiffusionConfig(clip_x=clip))
    out = diff.sample(ConstantDenoiser(c), (3, 40, 7), steps, torch.Generator().manual_seed(0),
                      eta=eta)
    assert out.shape == (3, 40, 7)
    np.testing.assert_allclose(out.numpy(), c.expand(3, 40, 7).numpy(), atol=1e-5)


def test_clip_x_clamps_predictions():
    c = torch.full((1, 10, 2), 3.0)
    on = Diffusion(DiffusionConfig(clip_x=True)).sample(ConstantDenoiser(c), (2, 10, 2), 4)
    off = Diffusion(DiffusionConfig(clip_x=False)).sample(ConstantDenoiser(c), (2, 10, 2), 4)
    assert (on == 1.0).all()
    np.testing.assert_allclose(off.numpy(), 3.0, atol=1e-5)


def gaussian_sampler_moments(mu, s2, steps, cfg):
    """Exact mean/variance of the ancestral sampler's output for x ~ N(mu, s2) per element and
    the optimal denoiser E[x | z_t] (everything is linear-Gaussian), textbook DDPM posterior."""
    l = ref_logsnr(np.linspace(1, 0, steps + 1), cfg.logsnr_min, cfg.logsnr_max, cfg.noise_d, cfg.image_d)
    a, s = ref_alpha_sigma(l)
    m, v = 0.0, 1.0
    for i in range(steps):
        k = a[i] * s2 / (a[i] ** 2 * s2 + s[i] ** 2)  # x_hat = mu + k (z - a_t mu)
        if i == steps - 1:
            return mu + k * (m - a[i] * mu), k ** 2 * v
        a_ts = a[i] / a[i + 1]
        s2_ts = s[i] ** 2 - a_ts ** 2 * s[i + 1] ** 2
        A = a_ts * s[i + 1] ** 2 / s[i] ** 2
        B = a[i + 1] * s2_ts / s[i] ** 2
        var_post = s2_ts * s[i + 1] ** 2 / s[i] ** 2
        m = (A + B * k) * m + B * mu * (1 - k * a[i])
        v = (A + B * k) ** 2 * v + var_post


class GaussianDenoiser:
    def __init__(self, mu, s2):
        self.mu, self.s2 = mu, s2

    def __call__(self, z, logsnr):
        a, s = alpha_sigma(logsnr.double())
        a, s = a[:, None, None], s[:, None, None]
        z = z.double()
        x_hat = self.mu + a * self.s2 / (a ** 2 * self.s2 + s ** 2) * (z - a * self.mu)
        return ((a * z - x_hat) / s).to(torch.float32)


@pytest.mark.parametrize("steps", [3, 24, 1024])
def test_sampler_moments_match_exact_gaussian_recursion(steps):
    mu, s2, n = 0.3, 0.04, 20_000
    cfg = DiffusionConfig(clip_x=False)
    out = Diffusion(cfg).sample(GaussianDenoiser(mu, s2), (1, n, 1), steps,
                                torch.Generator().manual_seed(0)).double().numpy().ravel()
    m, v = gaussian_sampler_moments(mu, s2, steps, cfg)
    assert out.mean() == pytest.approx(m, abs=5 * math.sqrt(v / n))
    assert out.var() == pytest.approx(v, rel=5 * math.sqrt(2 / n))
    assert m == pytest.approx(mu, abs=1e-6)
    # ancestral sampling drops Var[x | z_t] at each step and the last step returns the
    # posterior mean, so few steps under-disperse (24 steps: 0.29 s2 with this shift); with
    # many steps the variance approaches the data's
    if steps >= 1024:
        assert v == pytest.approx(s2, rel=0.08)


def eta_sampler_moments(mu, s2, steps, cfg, eta):
    """Mean/variance of the eta-sampler's output for x ~ N(mu, s2) and the optimal denoiser:
    each step z_s = a_s x_hat + sqrt(s_s^2 - var) eps_hat + sqrt(var) n is linear in z_t,
    var = eta^2 (1 - SNR_t / SNR_s) s_s^2 (Song et al.'s DDIM sigma, written with SNRs)."""
    l = ref_logsnr(np.linspace(1, 0, steps + 1), cfg.logsnr_min, cfg.logsnr_max, cfg.noise_d, cfg.image_d)
    a, s = ref_alpha_sigma(l)
    m, v = 0.0, 1.0
    for i in range(steps):
        k = a[i] * s2 / (a[i] ** 2 * s2 + s[i] ** 2)  # x_hat = mu (1 - k a_t) + k z
        if i == steps - 1:
            return mu + k * (m - a[i] * mu), k ** 2 * v
        snr_t, snr_s = a[i] ** 2 / s[i] ** 2, a[i + 1] ** 2 / s[i + 1] ** 2
        var = eta ** 2 * (1 - snr_t / snr_s) * s[i + 1] ** 2
        r = math.sqrt(s[i + 1] ** 2 - var) / s[i]
        coef = a[i + 1] * k + r * (1 - a[i] * k)
        const = mu * (1 - k * a[i]) * (a[i + 1] - r * a[i])
        m, v = coef * m + const, coef ** 2 * v + var


@pytest.mark.parametrize("steps", [3, 24])
def test_eta_recursion_at_one_is_the_ancestral_posterior(steps):
    # the two references agree: DDIM's eta = 1 is the DDPM posterior step
    cfg = DiffusionConfig(clip_x=False)
    m1, v1 = gaussian_sampler_moments(0.3, 0.04, steps, cfg)
    m2, v2 = eta_sampler_moments(0.3, 0.04, steps, cfg, 1.0)
    assert m2 == pytest.approx(m1, rel=1e-9) and v2 == pytest.approx(v1, rel=1e-9)


@pytest.mark.parametrize("eta", [0.0, 0.5])
@pytest.mark.parametrize("steps", [3, 24])
def test_eta_sampler_moments_match_exact_gaussian_recursion(steps, eta):
    mu, s2, n = 0.3, 0.04, 20_000
    cfg = DiffusionConfig(clip_x=False)
    out = Diffusion(cfg).sample(GaussianDenoiser(mu, s2), (1, n, 1), steps,
                                torch.Generator().manual_seed(0), eta=eta).double().numpy().ravel()
    m, v = eta_sampler_moments(mu, s2, steps, cfg, eta)
    assert out.mean() == pytest.approx(m, abs=5 * math.sqrt(v / n))
    assert out.var() == pytest.approx(v, rel=5 * math.sqrt(2 / n))
    # the deterministic sampler keeps more of z_1's spread than the ancestral one
    if eta == 0.0:
        assert v > gaussian_sampler_moments(mu, s2, steps, cfg)[1]


def test_eta_zero_is_deterministic_and_eta_one_is_the_default():
    model = PerVertexLinear(7, 4)
    diff = Diffusion()
    noise = torch.randn(2, 12, 7, generator=torch.Generator().manual_seed(1))
    a = diff.sample(model, (2, 12, 7), 8, torch.Generator().manual_seed(1), noise=noise, eta=0.0)
    b = diff.sample(model, (2, 12, 7), 8, torch.Generator().manual_seed(2), noise=noise, eta=0.0)
    assert torch.equal(a, b)
    half = diff.sample(model, (2, 12, 7), 8, torch.Generator().manual_seed(2), noise=noise, eta=0.5)
    assert not torch.equal(a, half)
    g1, g2 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    assert torch.equal(diff.sample(model, (2, 12, 7), 8, g1),
                       diff.sample(model, (2, 12, 7), 8, g2, eta=1.0))
    for bad in (-0.1, 1.5):
        with pytest.raises(ValueError, match="eta"):
            diff.sample(model, (2, 12, 7), 8, eta=bad)


def test_sampler_is_seeded_and_reproducible():
    model = PerVertexLinear(7, 4)
    diff = Diffusion()
    a = diff.sample(model, (2, 12, 7), 8, torch.Generator().manual_seed(9))
    b = diff.sample(model, (2, 12, 7), 8, torch.Generator().manual_seed(9))
    c = diff.sample(model, (2, 12, 7), 8, torch.Generator().manual_seed(10))
    assert torch.equal(a, b) and not torch.equal(a, c)
    assert not a.requires_grad
    # given noise fixes z_1: one step then ignores the generator
    noise = torch.randn(2, 12, 7, generator=torch.Generator().manual_seed(1))
    one_a = diff.sample(model, (2, 12, 7), 1, torch.Generator().manual_seed(1), noise=noise)
    one_b = diff.sample(model, (2, 12, 7), 1, torch.Generator().manual_seed(2), noise=noise)
    assert torch.equal(one_a, one_b)
    # drawing z_1 from the generator equals passing the same draw as noise
    g = torch.Generator().manual_seed(9)
    z1 = torch.randn(2, 12, 7, generator=g)
    assert torch.equal(diff.sample(model, (2, 12, 7), 8, g, noise=z1), a)


def test_sampler_pinned_regression_number():
    # a tiny seeded random linear model and 8 steps; pins the whole loop (schedule,
    # posterior, clipping, noise order). Recompute only for a deliberate change.
    model = PerVertexLinear(7, 1234)
    out = Diffusion().sample(model, (2, 5, 7), 8, torch.Generator().manual_seed(0))
    assert out.sum().item() == pytest.approx(PINNED_SUM, abs=1e-4)
    assert out.abs().max().item() <= 1.0
    ddim = Diffusion().sample(model, (2, 5, 7), 8, torch.Generator().manual_seed(0), eta=0.0)
    assert ddim.sum().item() == pytest.approx(PINNED_SUM_DDIM, abs=1e-4)


PINNED_SUM = -14.62088680267334
PINNED_SUM_DDIM = -7.009944915771484


def test_sampler_rejects_bad_arguments():
    diff = Diffusion()
    model = PerVertexLinear(3, 0)
    with pytest.raises(ValueError):
        diff.sample(model, (1, 4, 3), 0)
    with pytest.raises(ValueError):
        diff.sample(model, (4, 3), 2)
    with pytest.raises(ValueError):
        diff.sample(model, (1, 4, 3), 2, noise=torch.zeros(1, 5, 3))


# -- EMA ------------------------------------------------------------------------------------

def test_ema_matches_closed_form_and_round_trips():
    model = nn.Sequential(nn.Linear(3, 2), nn.BatchNorm1d(2))
    with torch.no_grad():
        for p in model.parameters():
            p.fill_(1.0)
    ema = EMA(model, decay=0.9)
    values = [2.0, -1.0, 4.0, 0.5]
    for k, val in enumerate(values):
        with torch.no_grad():
            for p in model.parameters():
                p.fill_(val)
            model[1].running_mean.fill_(10.0 + k)
        ema.update()
    want = 0.9 ** 4 * 1.0 + sum(0.1 * 0.9 ** (3 - k) * v for k, v in enumerate(values))
    for t in ema.shadow.values():
        np.testing.assert_allclose(t.numpy(), want, rtol=1e-6)
    assert ema.num_updates == 4
    assert (ema.buffers["1.running_mean"] == 13.0).all()

    other = nn.Sequential(nn.Linear(3, 2), nn.BatchNorm1d(2))
    assert ema.copy_to(other) is other
    for p in other.parameters():
        np.testing.assert_allclose(p.detach().numpy(), want, rtol=1e-6)
    assert (other[1].running_mean == 13.0).all()
    for p in model.parameters():  # the tracked model is untouched
        assert (p == 0.5).all()

    fresh = EMA(nn.Sequential(nn.Linear(3, 2), nn.BatchNorm1d(2)))
    fresh.load_state_dict(ema.state_dict())
    assert fresh.decay == 0.9 and fresh.num_updates == 4
    for k in ema.shadow:
        assert torch.equal(fresh.shadow[k], ema.shadow[k])
    fresh.update(model)
    ema.update()
    for k in ema.shadow:
        assert torch.equal(fresh.shadow[k], ema.shadow[k])
    with pytest.raises(KeyError):
        EMA(nn.Linear(3, 2)).load_state_dict(ema.state_dict())
    with pytest.raises(ValueError):
        EMA(model, decay=1.5)


def test_ema_default_decay():
    assert EMA(nn.Linear(2, 2)).decay == 0.995


def test_ema_is_torchs_averaged_model_with_the_hand_written_numerics():
    """The library EMA equals, bit for bit, the hand-written one it replaced (shadow from the
    start weights, then shadow.lerp_(param, 1 - d) per update; buffers copied, integer ones
    too), and a checkpoint "ema" entry in that EMA's format loads and copies out."""
    torch.manual_seed(0)
    model = nn.Sequential(nn.Linear(4, 8), nn.BatchNorm1d(8), nn.Linear(8, 2))
    d = 0.97
    ema = EMA(model, decay=d)
    assert isinstance(ema.averaged, AveragedModel) and ema.num_updates == 0
    ref = {k: p.detach().clone() for k, p in model.named_parameters()}
    for _ in range(6):
        with torch.no_grad():
            for p in model.parameters():
                p.add_(torch.randn_like(p))
            model(torch.randn(5, 4))           # train mode: moves the BatchNorm statistics
        ema.update()
        for k, p in model.named_parameters():
            ref[k].lerp_(p.detach(), 1.0 - d)
    assert ema.num_updates == 6
    for k, p in model.named_parameters():
        assert torch.equal(ema.shadow[k], ref[k]) and not torch.equal(ref[k], p.detach()), k
    for k, b in model.named_buffers():
        assert torch.equal(ema.buffers[k], b), k
    assert int(ema.buffers["1.num_batches_tracked"]) == 6

    old = {"decay": d, "num_updates": 6, "shadow": {k: v.clone() for k, v in ref.items()},
           "buffers": {k: b.clone() for k, b in model.named_buffers()}}
    assert ema.state_dict().keys() == old.keys()
    plain = nn.Sequential(nn.Linear(4, 8), nn.BatchNorm1d(8), nn.Linear(8, 2))
    loaded = EMA(plain, decay=0.5)
    loaded.load_state_dict(old)
    assert loaded.decay == d and loaded.num_updates == 6
    loaded.copy_to(plain)
    for k, p in plain.named_parameters():
        assert torch.equal(p.detach(), ref[k]), k
    # the averaged copy holds no graph and the tracked model's weights stay its own
    assert not any(p.requires_grad for p in ema.module.parameters())
    assert all(p.requires_grad for p in model.parameters())


# -- standardisation ------------------------------------------------------------------------

def test_channel_stats_validation():
    with pytest.raises(ValueError, match="together"):
        DiffusionConfig(channel_means=(0.0,))
    with pytest.raises(ValueError, match="stds > 0"):
        DiffusionConfig(channel_means=(0.0, 0.0), channel_stds=(1.0, 0.0))
    with pytest.raises(ValueError, match="one length"):
        DiffusionConfig(channel_means=(0.0,), channel_stds=(1.0, 2.0))
    c = DiffusionConfig(channel_means=[0, 1], channel_stds=[1, 2])     # a checkpoint's lists
    assert c.channel_means == (0.0, 1.0) and c.channel_stds == (1.0, 2.0)
    diff = Diffusion(c)
    x = torch.randn(2, 5, 2)
    torch.testing.assert_close(diff.unstandardize(diff.standardize(x)), x)
    torch.testing.assert_close(diff.standardize(x)[..., 1], (x[..., 1] - 1) / 2)
    with pytest.raises(ValueError, match="channel_stds has 2 values for 3"):
        diff.standardize(torch.zeros(1, 4, 3))


@pytest.mark.parametrize("clip", [True, False])
def test_standardised_sampler_returns_data_units(clip):
    # the optimal denoiser of constant data, in the standardised space, samples the data
    mu, sd = (0.5, -0.2, 0.1), (0.3, 0.05, 0.6)
    c = torch.linspace(-0.9, 0.9, 30 * 3).reshape(1, 30, 3)
    diff = Diffusion(DiffusionConfig(clip_x=clip, channel_means=mu, channel_stds=sd))
    out = diff.sample(ConstantDenoiser(diff.standardize(c)), (2, 30, 3), 6,
                      torch.Generator().manual_seed(0))
    np.testing.assert_allclose(out.numpy(), c.expand(2, 30, 3).numpy(), atol=1e-5)
    # clip_x bounds x_hat to [-1, 1] in data units
    far = torch.full((1, 30, 3), 3.0)
    out = diff.sample(ConstantDenoiser(diff.standardize(far)), (1, 30, 3), 3)
    np.testing.assert_allclose(out.numpy(), 1.0 if clip else 3.0, atol=1e-5)


def test_standardised_gaussian_moments():
    # x ~ N(mu, s2) standardised with (mu, s) is unit-variance: the sampler's output, mapped
    # back, has mean mu and variance s2 times the unit-variance recursion's
    mu, s2, n, steps = 0.3, 0.04, 20_000, 24
    cfg = DiffusionConfig(clip_x=False, channel_means=(mu,), channel_stds=(math.sqrt(s2),))
    out = Diffusion(cfg).sample(GaussianDenoiser(0.0, 1.0), (1, n, 1), steps,
                                torch.Generator().manual_seed(0)).double().numpy().ravel()
    m, v = gaussian_sampler_moments(0.0, 1.0, steps, DiffusionConfig(clip_x=False))
    assert out.mean() == pytest.approx(mu + math.sqrt(s2) * m, abs=5 * math.sqrt(s2 * v / n))
    assert out.var() == pytest.approx(s2 * v, rel=5 * math.sqrt(2 / n))


# -- x-prediction ---------------------------------------------------------------------------

class GaussianXDenoiser(GaussianDenoiser):
    """The same optimal denoiser, outputting x_hat instead of v_hat."""

    def __call__(self, z, logsnr):
        a, s = alpha_sigma(logsnr.double())
        a, s = a[:, None, None], s[:, None, None]
        v = super().__call__(z, logsnr).double()
        return (a * z.double() - s * v).to(torch.float32)


@pytest.mark.parametrize("eta", [1.0, 0.0])
def test_x_prediction_samples_what_the_v_network_samples(eta):
    # the sampler only sees x_hat: the same denoiser in either parametrisation gives the
    # same samples for the same seed
    mu, s2 = 0.3, 0.04
    shape, g = (1, 500, 1), lambda: torch.Generator().manual_seed(4)
    v = Diffusion(DiffusionConfig(clip_x=False)).sample(GaussianDenoiser(mu, s2), shape, 12, g(), eta=eta)
    x = Diffusion(DiffusionConfig(clip_x=False, prediction="x")).sample(
        GaussianXDenoiser(mu, s2), shape, 12, g(), eta=eta)
    torch.testing.assert_close(x, v, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("min_snr", [None, 5.0])
def test_x_prediction_loss_is_the_weighted_x_mse(min_snr):
    model = PerVertexLinear(7, 3)
    x0 = torch.rand(3, 20, 7, generator=torch.Generator().manual_seed(0)) * 2 - 1
    t = torch.tensor([0.1, 0.5, 0.9])
    eps = torch.randn(3, 20, 7, generator=torch.Generator().manual_seed(1))
    got = Diffusion(DiffusionConfig(prediction="x", min_snr=min_snr)).losses(model, x0, t=t, noise=eps)
    cfg = DiffusionConfig()
    l = ref_logsnr(t.double().numpy(), noise_d=cfg.noise_d, image_d=cfg.image_d)
    a, s = ref_alpha_sigma(l)
    z = torch.tensor(a)[:, None, None] * x0.double() + torch.tensor(s)[:, None, None] * eps.double()
    out = model(z.float(), torch.tensor(l, dtype=torch.float32)).double()
    w = np.ones(3) if min_snr is None else np.minimum(np.exp(l), min_snr)
    want = torch.tensor(w) * (out - x0.double()).square().mean(dim=(1, 2))
    torch.testing.assert_close(got.double(), want, rtol=1e-4, atol=1e-6)
    with pytest.raises(ValueError, match="prediction"):
        DiffusionConfig(prediction="eps")
