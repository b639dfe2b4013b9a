"""Continuous-time Gaussian diffusion for TetraDiffusion: shifted cosine schedule, v-prediction.

Notation (simple diffusion, Hoogeboom et al. 2023; VDM, Kingma et al. 2021): data x (B, N, C)
in [-1, 1], time t in [0, 1] (0 = data, 1 = noise), z_t = alpha_t x + sigma_t eps with
alpha^2 + sigma^2 = 1 and SNR = alpha^2 / sigma^2 = exp(logsnr).

- Schedule: logsnr(t) = -2 log tan(t_min + t (t_max - t_min)) + 2 log(noise_d / image_d),
  with t_min = atan(exp(-logsnr_max / 2)) and t_max = atan(exp(-logsnr_min / 2)) so that the
  unshifted curve spans exactly [logsnr_min, logsnr_max]; the shift moves the whole curve by
  2 log(noise_d / image_d) (negative for image_d > noise_d: a finer grid needs more noise).
  alpha = sqrt(sigmoid(logsnr)), sigma = sqrt(sigmoid(-logsnr)).
- The network predicts v = alpha eps - sigma x from (z_t, logsnr); then
  x_hat = alpha z_t - sigma v_hat and eps_hat = sigma z_t + alpha v_hat.
- Loss: weight(logsnr) * mean (v_hat - v)^2 (masked mean over vertices when a mask is given)
  with weight = min(SNR, gamma) / (SNR + 1) (module function `loss_weight`; its docstring
  derives it from min-SNR-gamma). `prediction="x"`: the network outputs x_hat and the loss
  is min(SNR, gamma) * mean (x_hat - x)^2.
- Sampler: ancestral, `steps` uniform steps from t = 1 to t = 0, each drawing from the DDPM
  posterior q(z_s | z_t, x = x_hat); the last step returns x_hat itself (no noise added).
  `eta` < 1 shrinks each step's fresh noise as DDIM does (0: deterministic after z_1).

Randomness only comes from the torch.Generator passed in (or torch's global one when None),
so a seed fixes losses and samples. Scalars of the schedule are computed in float64 (tan
near pi/2 loses digits in float32) and applied in the data's dtype.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

#: DiffusionConfig.prediction values: what the network outputs
PREDICTIONS = ("v", "x")


@dataclass(frozen=True)
class DiffusionConfig:
    """Schedule and loss options.

    noise_d / image_d: the resolution ratio of simple diffusion's shift (the paper: 32 / 128
    at R = 128); logsnr_min / logsnr_max: the unshifted logSNR range; min_snr: gamma of the
    min-SNR weighting (None: plain v-MSE, weight 1); clip_x: clamp x_hat to [-1, 1] in the
    sampler; offset_noise: std of a per-(sample, channel) constant added to the training
    noise (Guttenberg's offset noise; 0 disables it; the sampler's noise is never offset);
    channel_weights: None (every channel alike) or one weight per channel of the v-MSE (a
    weighted mean over channels, so all-equal weights are the plain loss), e.g. more weight
    on the sdf channel, whose sign is the surface;
    channel_means / channel_stds: None, or per channel mu and s: the process then runs on
    the standardised data (x - mu) / s (the loss, the network's input and output, and the
    sampler; `sample` returns x again, and clip_x clamps x_hat to [-1, 1] in data units).
    Why: v-prediction assumes unit-variance data; for a channel of std s << 1 (the
    deformation, the colours) the network must cancel the noise in z almost exactly, and
    what it misses stays in the samples as per-vertex noise (EDM's sigma_data, Karras et
    al. 2022, does the same through its c_skip / c_out);
    prediction: "v" (the paper's: the network outputs v, x_hat = alpha z - sigma v_hat, the
    loss is the v-MSE) or "x" (it outputs x_hat itself; the loss is the x-MSE, weighted by
    min(SNR, min_snr) or 1 with min_snr None). Why "x": a briefly trained network's output
    is smooth, and with v the noise of z reaches x_hat unless v_hat cancels it exactly; with
    x an undertrained network gives smooth, blurred samples instead of noisy ones.
    """

    noise_d: float = 32.0
    image_d: float = 128.0
    logsnr_min: float = -15.0
    logsnr_max: float = 15.0
    min_snr: float | None = 5.0
    clip_x: bool = True
    offset_noise: float = 0.0
    channel_weights: tuple[float, ...] | None = None
    channel_means: tuple[float, ...] | None = None
    channel_stds: tuple[float, ...] | None = None
    prediction: str = "v"

    def __post_init__(self):
        if self.prediction not in PREDICTIONS:
            raise ValueError(f"prediction must be one of {PREDICTIONS}, got {self.prediction!r}")
        if (self.channel_means is None) != (self.channel_stds is None):
            raise ValueError("channel_means and channel_stds go together (both or neither)")
        if self.channel_stds is not None:
            mu = tuple(float(x) for x in self.channel_means)
            sd = tuple(float(x) for x in self.channel_stds)
            if len(mu) != len(sd) or not sd or any(not (x > 0 and math.isfinite(x)) for x in sd) \
                    or any(not math.isfinite(x) for x in mu):
                raise ValueError(f"channel_means / channel_stds must be finite, of one length, "
                                 f"stds > 0; got {mu}, {sd}")
            object.__setattr__(self, "channel_means", mu)
            object.__setattr__(self, "channel_stds", sd)
        if self.channel_weights is not None:
            w = tuple(float(x) for x in self.channel_weights)
            if not w or any(not x >= 0 for x in w) or not sum(w) > 0:
                raise ValueError(f"channel_weights must be >= 0 with a positive sum, got {w}")
            object.__setattr__(self, "channel_weights", w)      # a checkpoint's list -> tuple
        if not (self.noise_d > 0 and self.image_d > 0):
            raise ValueError(f"noise_d and image_d must be > 0, got {self.noise_d}, {self.image_d}")
        if not self.logsnr_min < self.logsnr_max:
            raise ValueError(f"logsnr_min {self.logsnr_min} must be < logsnr_max {self.logsnr_max}")
        if self.min_snr is not None and not self.min_snr > 0:
            raise ValueError(f"min_snr must be > 0 or None, got {self.min_snr}")
        if self.offset_noise < 0:
            raise ValueError(f"offset_noise must be >= 0, got {self.offset_noise}")

    @classmethod
    def for_resolution(cls, resolution: int, noise_d: float = 32.0, **kwargs) -> "DiffusionConfig":
        """The paper's rule at another grid resolution: image_d = R (R = 32 gives no shift)."""
        return cls(noise_d=noise_d, image_d=float(resolution), **kwargs)

    @property
    def shift(self) -> float:
        """noise_d / image_d; logSNR moves by 2 log(shift)."""
        return self.noise_d / self.image_d

    @property
    def t_min(self) -> float:
        return math.atan(math.exp(-0.5 * self.logsnr_max))

    @property
    def t_max(self) -> float:
        return math.atan(math.exp(-0.5 * self.logsnr_min))


def logsnr_schedule(t, config: DiffusionConfig) -> torch.Tensor:
    """Shifted cosine logSNR at times t in [0, 1] (decreasing in t).

    t: tensor of any shape (or a float) -> logsnr of the same shape, in t's floating dtype
    (float32 for a float or integer input), computed in float64.
    """
    t = torch.as_tensor(t)
    out_dtype = t.dtype if t.is_floating_point() else torch.float32
    t64 = t.to(torch.float64)
    angle = config.t_min + t64 * (config.t_max - config.t_min)
    logsnr = -2.0 * torch.log(torch.tan(angle)) + 2.0 * math.log(config.shift)
    return logsnr.to(out_dtype)


def alpha_sigma(logsnr: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """alpha = sqrt(sigmoid(logsnr)), sigma = sqrt(sigmoid(-logsnr)), each logsnr's shape."""
    logsnr = torch.as_tensor(logsnr)
    return torch.sigmoid(logsnr).sqrt(), torch.sigmoid(-logsnr).sqrt()


def loss_weight(logsnr: torch.Tensor, min_snr: float | None = 5.0) -> torch.Tensor:
    """min(SNR, gamma) / (SNR + 1) with gamma = min_snr, the min-SNR-gamma weight for v-MSE.

    Derivation: with z = alpha x + sigma eps and v = alpha eps - sigma x one has
    x = alpha z - sigma v, so x - x_hat = -sigma (v - v_hat) and
    ||x - x_hat||^2 = sigma^2 ||v - v_hat||^2 = ||v - v_hat||^2 / (SNR + 1).
    Min-SNR-gamma (Hang et al. 2023) weights the x-MSE by min(SNR, gamma); expressed on the
    v-MSE that is min(SNR, gamma) / (SNR + 1). Computed as min(sigmoid(l), gamma sigmoid(-l))
    (the same quantity) so large logSNR cannot overflow. min_snr=None gives weight 1.
    logsnr (...) -> weight (...).
    """
    logsnr = torch.as_tensor(logsnr)
    if min_snr is None:
        return torch.ones_like(logsnr)
    return torch.minimum(torch.sigmoid(logsnr), min_snr * torch.sigmoid(-logsnr))


def _randn(shape, generator: torch.Generator | None, device, dtype) -> torch.Tensor:
    """Standard normal draws from `generator` (on its own device, then moved) for reproducibility."""
    gen_device = generator.device if generator is not None else device
    return torch.randn(tuple(shape), generator=generator, device=gen_device, dtype=dtype).to(device)


def _rand(shape, generator: torch.Generator | None, device, dtype) -> torch.Tensor:
    gen_device = generator.device if generator is not None else device
    return torch.rand(tuple(shape), generator=generator, device=gen_device, dtype=dtype).to(device)


def _model_device(model) -> torch.device:
    if isinstance(model, nn.Module):
        for p in model.parameters():
            return p.device
    return torch.device("cpu")


class Diffusion:
    """Training loss and ancestral sampler for a v-prediction network.

    `model(z (B, N, C), logsnr (B,)) -> v_hat (B, N, C)` is any callable (e.g.
    diffusion.unet.TetUNet). The caller chooses train/eval mode (dropout) itself.
    """

    def __init__(self, config: DiffusionConfig | None = None):
        self.config = config or DiffusionConfig()

    # -- training -------------------------------------------------------------------------
    def noise_like(self, x0: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Training noise for x0 (B, N, C): N(0, 1) plus, with offset_noise > 0, a constant
        offset_noise * N(0, 1) per (sample, channel) shared by all N vertices. -> (B, N, C)."""
        eps = _randn(x0.shape, generator, x0.device, x0.dtype)
        if self.config.offset_noise > 0:
            b, _, c = x0.shape
            eps = eps + self.config.offset_noise * _randn((b, 1, c), generator, x0.device, x0.dtype)
        return eps

    def losses(self, model, x0: torch.Tensor, generator: torch.Generator | None = None,
               mask: torch.Tensor | None = None, *, t: torch.Tensor | None = None,
               noise: torch.Tensor | None = None) -> torch.Tensor:
        """Per-sample weighted v-MSE. -> (B,) in x0's dtype.

        x0 (B, N, C) clean data in [-1, 1]; mask (B, N) or (N,) (bool or float weights): the
        mean squared error runs over masked vertices only (all channels), a sample with an
        empty mask contributes 0; t (B,) and noise (B, N, C) override the generator's draws
        (t ~ U[0, 1), noise from `noise_like`), e.g. to pin a value in a test.
        """
        if x0.ndim != 3:
            raise ValueError(f"x0 must be (B, N, C), got shape {tuple(x0.shape)}")
        b, n, c = x0.shape
        x0 = self.standardize(x0)
        if t is None:
            t = _rand((b,), generator, x0.device, torch.float32)
        t = torch.as_tensor(t, device=x0.device).reshape(b)
        eps = self.noise_like(x0, generator) if noise is None else noise.to(x0)
        logsnr = logsnr_schedule(t, self.config)  # (B,)
        alpha, sigma = alpha_sigma(logsnr.to(torch.float64))
        alpha = alpha.to(x0.dtype)[:, None, None]
        sigma = sigma.to(x0.dtype)[:, None, None]
        z = alpha * x0 + sigma * eps
        # the network's target: v = alpha eps - sigma x, or x itself
        target = x0 if self.config.prediction == "x" else alpha * eps - sigma * x0
        out = model(z, logsnr.to(x0.dtype))
        if out.shape != x0.shape:
            raise ValueError(f"model returned shape {tuple(out.shape)}, expected {tuple(x0.shape)}")
        if self.config.channel_weights is None:
            se = (out - target).square().mean(dim=2)  # (B, N)
        else:
            w = torch.tensor(self.config.channel_weights, dtype=x0.dtype, device=x0.device)
            if len(w) != c:
                raise ValueError(f"channel_weights has {len(w)} weights for {c} channels")
            se = ((out - target).square() * w).sum(dim=2) / w.sum()
        if mask is None:
            per_sample = se.mean(dim=1)
        else:
            m = torch.as_tensor(mask, device=x0.device).to(x0.dtype)
            m = m.expand(b, n) if m.ndim == 1 else m.reshape(b, n)
            per_sample = (se * m).sum(dim=1) / m.sum(dim=1).clamp_min(torch.finfo(x0.dtype).tiny)
        if self.config.prediction == "x":
            # min-SNR-gamma on the x-MSE is min(SNR, gamma) itself; None: the plain x-MSE
            g = self.config.min_snr
            weight = (torch.ones_like(logsnr, dtype=torch.float64) if g is None else
                      torch.exp(logsnr.to(torch.float64)).clamp(max=g)).to(x0.dtype)
        else:
            weight = loss_weight(logsnr.to(torch.float64), self.config.min_snr).to(x0.dtype)
        return weight * per_sample

    def loss(self, model, x0: torch.Tensor, generator: torch.Generator | None = None,
             mask: torch.Tensor | None = None, **kwargs) -> torch.Tensor:
        """Batch mean of `losses` (same arguments): a scalar to backpropagate."""
        return self.losses(model, x0, generator, mask, **kwargs).mean()

    # -- standardisation ------------------------------------------------------------------
    def _affine(self, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor] | None:
        cfg = self.config
        if cfg.channel_stds is None:
            return None
        if len(cfg.channel_stds) != like.shape[-1]:
            raise ValueError(f"channel_stds has {len(cfg.channel_stds)} values for "
                             f"{like.shape[-1]} channels")
        mu = torch.tensor(cfg.channel_means, dtype=like.dtype, device=like.device)
        sd = torch.tensor(cfg.channel_stds, dtype=like.dtype, device=like.device)
        return mu, sd

    def standardize(self, x: torch.Tensor) -> torch.Tensor:
        """Data (..., C) -> the process's space (x - mu) / s (x itself without channel stats)."""
        a = self._affine(x)
        return x if a is None else (x - a[0]) / a[1]

    def unstandardize(self, y: torch.Tensor) -> torch.Tensor:
        """Inverse of `standardize`: (..., C) -> data units."""
        a = self._affine(y)
        return y if a is None else y * a[1] + a[0]

    # -- sampling -------------------------------------------------------------------------
    def predict_x(self, model, z: torch.Tensor, logsnr: torch.Tensor) -> torch.Tensor:
        """x_hat in the process's (standardised) space: alpha z - sigma v_hat, or the network's
        output itself with prediction "x"; clamped to the image of [-1, 1] (data units) when
        config.clip_x.

        z (B, N, C), logsnr (B,) -> (B, N, C)."""
        logsnr = torch.as_tensor(logsnr, device=z.device).reshape(z.shape[0])
        out = model(z, logsnr.to(z.dtype))
        if self.config.prediction == "x":
            x_hat = out
        else:
            alpha, sigma = alpha_sigma(logsnr.to(torch.float64))
            x_hat = alpha.to(z.dtype)[:, None, None] * z - sigma.to(z.dtype)[:, None, None] * out
        if not self.config.clip_x:
            return x_hat
        a = self._affine(x_hat)
        if a is None:
            return x_hat.clamp(-1.0, 1.0)
        return torch.clamp(x_hat, (-1.0 - a[0]) / a[1], (1.0 - a[0]) / a[1])

    @torch.no_grad()
    def sample(self, model, shape, steps: int, generator: torch.Generator | None = None,
               noise: torch.Tensor | None = None, *, device=None,
               dtype: torch.dtype = torch.float32, eta: float = 1.0,
               guide=None) -> torch.Tensor:
        """Ancestral sampling from z_1 = noise to x_0. -> x0 (B, N, C).

        shape (B, N, C); steps >= 1 uniform time steps t_i = i / steps; noise: the initial
        z_1 (B, N, C) (default: drawn from `generator`), e.g. slerped noises for
        interpolation. Step t -> s draws z_s ~ q(z_s | z_t, x_hat) =
        N(alpha_s ((1 - c) z_t / alpha_t + c x_hat), c sigma_s^2) with
        c = 1 - SNR_t / SNR_s = -expm1(logsnr_t - logsnr_s); the step to t = 0 returns x_hat.
        eta in [0, 1] scales that step's noise as in DDIM (Song et al. 2021): z_s =
        alpha_s x_hat + sqrt(sigma_s^2 - var) eps_hat + sqrt(var) n with var = eta^2 c
        sigma_s^2 and eps_hat = (z_t - alpha_t x_hat) / sigma_t; eta = 1 is the ancestral
        step above (the same mean and variance), eta = 0 the deterministic DDIM sampler,
        which draws no noise after z_1.
        device: where to run (default: noise's device, else the model's, else CPU).
        guide: None, or test-time guidance (tetrapipe.diffusion.guidance.GuideRun):
        `guide(i, t_i, z_t, x_hat) -> x_hat'` is called with each step's mean prediction
        (process space, after the clamp) and its return value replaces it in that step
        (grad is enabled inside it if it needs any); None runs the unguided loop unchanged.
        """
        steps = int(steps)
        if steps < 1:
            raise ValueError(f"steps must be >= 1, got {steps}")
        eta = float(eta)
        if not 0.0 <= eta <= 1.0:
            raise ValueError(f"eta must be in [0, 1], got {eta}")
        shape = tuple(int(s) for s in shape)
        if len(shape) != 3:
            raise ValueError(f"shape must be (B, N, C), got {shape}")
        if noise is not None:
            if tuple(noise.shape) != shape:
                raise ValueError(f"noise has shape {tuple(noise.shape)}, expected {shape}")
            device = noise.device if device is None else device
            z = noise.to(device=device, dtype=dtype)
        else:
            device = _model_device(model) if device is None else device
            z = _randn(shape, generator, device, dtype)
        b = shape[0]
        logsnr = logsnr_schedule(torch.linspace(1.0, 0.0, steps + 1, dtype=torch.float64), self.config)
        for i in range(steps):
            l_t, l_s = logsnr[i], logsnr[i + 1]
            x_hat = self.predict_x(model, z, l_t.to(device).expand(b))
            if guide is not None:
                x_hat = guide(i, 1.0 - i / steps, z, x_hat)
            if i == steps - 1:
                return self.unstandardize(x_hat)
            alpha_t, sigma_t = (a.item() for a in alpha_sigma(l_t))
            alpha_s, sigma_s = (a.item() for a in alpha_sigma(l_s))
            c = -math.expm1((l_t - l_s).item())
            if eta == 1.0:
                mean = alpha_s * ((1.0 - c) / alpha_t * z + c * x_hat)
                z = mean + sigma_s * math.sqrt(c) * _randn(shape, generator, device, dtype)
                continue
            var = eta * eta * c * sigma_s * sigma_s
            eps_hat = (z - alpha_t * x_hat) / sigma_t
            z = alpha_s * x_hat + math.sqrt(max(sigma_s * sigma_s - var, 0.0)) * eps_hat
            if var > 0:
                z = z + math.sqrt(var) * _randn(shape, generator, device, dtype)
        raise AssertionError("unreachable: the loop returns at its last step")


class EMA:
    """Exponential moving average of a model's weights, on torch's `AveragedModel`:
    shadow_0 = param_0 (at construction), then shadow <- d shadow + (1 - d) param at each
    `update` (constant decay d, no warm-up; `get_ema_multi_avg_fn`, one foreach lerp).

    Buffers (e.g. normalisation statistics) are copied as they are at each update, not
    averaged (`use_buffers=False`). The averaged copy (`module`, a deep copy of the model)
    lives on the model's devices. `state_dict` is the checkpoint's "ema" entry, unchanged
    from the hand-written EMA this replaces: {"decay", "num_updates", "shadow": {parameter
    name: tensor}, "buffers": {buffer name: tensor}}, so old checkpoints load.
    """

    def __init__(self, model: nn.Module, decay: float = 0.995):
        if not 0.0 <= decay <= 1.0:
            raise ValueError(f"decay must be in [0, 1], got {decay}")
        self.model = model
        self.decay = float(decay)
        self.averaged = AveragedModel(model, multi_avg_fn=get_ema_multi_avg_fn(self.decay),
                                      use_buffers=False)
        self.averaged.requires_grad_(False)
        # AveragedModel's first update copies instead of averaging: spend it on the start
        # weights, so the k-th `update` gives d^k param_0 + sum_i (1 - d) d^(k-i) param_i
        self.averaged.update_parameters(model)

    @property
    def module(self) -> nn.Module:
        """The averaged model (the tracked model's class and keys), e.g. to sample with."""
        return self.averaged.module

    @property
    def num_updates(self) -> int:
        return int(self.averaged.n_averaged) - 1

    @property
    def shadow(self) -> dict[str, torch.Tensor]:
        """{parameter name: averaged tensor} (live views, not copies)."""
        return {k: p.detach() for k, p in self.module.named_parameters()}

    @property
    def buffers(self) -> dict[str, torch.Tensor]:
        """{buffer name: the tracked model's buffer at the last update} (live views)."""
        return {k: b.detach() for k, b in self.module.named_buffers()}

    def update(self, model: nn.Module | None = None) -> None:
        """Fold the current parameters of `model` (default: the one given at construction) in."""
        self.averaged.update_parameters(self.model if model is None else model)

    @torch.no_grad()
    def copy_to(self, model: nn.Module | None = None) -> nn.Module:
        """Write the averaged weights into `model` (default: the tracked one); returns it."""
        model = self.model if model is None else model
        shadow, buffers = self.shadow, self.buffers
        for k, p in model.named_parameters():
            p.copy_(shadow[k])
        for k, b in model.named_buffers():
            b.copy_(buffers[k])
        return model

    def state_dict(self) -> dict:
        return {"decay": self.decay, "num_updates": self.num_updates,
                "shadow": {k: v.clone() for k, v in self.shadow.items()},
                "buffers": {k: v.clone() for k, v in self.buffers.items()}}

    @torch.no_grad()
    def load_state_dict(self, state: dict) -> None:
        shadow, buffers = self.shadow, self.buffers
        missing = set(shadow) ^ set(state["shadow"])
        if missing:
            raise KeyError(f"EMA state does not match the model: {sorted(missing)[:5]}")
        self.decay = float(state["decay"])
        self.averaged.multi_avg_fn = get_ema_multi_avg_fn(self.decay)
        self.averaged.n_averaged.fill_(int(state["num_updates"]) + 1)
        for k, v in state["shadow"].items():
            shadow[k].copy_(v)
        for k, v in state.get("buffers", {}).items():
            buffers[k].copy_(v)
