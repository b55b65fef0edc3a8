"""Diffusion policy (Chi et al. 2023): conditional denoising diffusion over action chunks.

The action is a chunk of H actions of A dimensions, a flat vector ``(B, H·A)`` (row-major ``(H, A)``) in
normalized [−1, 1] units; H is the policy's ``chunk`` (``setting.chunk``). A
denoiser ε_θ(aₜ, t, f) conditioned on the shared encoder's features f (:mod:`temporal_unet`: an MLP or a
1-D temporal U-Net with FiLM) is trained with the DDPM objective (ε-prediction):

    L = E_{a₀, ε ~ N(0, I), t ~ U{0..T−1}} ‖ε − ε_θ(√ᾱₜ·a₀ + √(1−ᾱₜ)·ε, t, f(o))‖²

(estimated per sample with ``noise_draws`` draws of (ε, t))

and sampled with DDIM (η = 0, ``inference_steps`` steps from Gaussian noise, predicted a₀ clipped to
[−1, 1]). With ``samples`` = N > 1 it draws N chunks per observation and returns the one of highest kernel
density among them (:func:`kde_mode`): the mode of the sampled distribution rather than a draw from it.
Schedules come from ``diffusers`` (DDPMScheduler for training, DDIMScheduler for sampling; it is
imported when a policy is built, not with :mod:`doughlab.policies`: importing it takes seconds).

An exponential moving average of the encoder and denoiser weights (``ema_decay``, :mod:`doughlab.policies.ema`:
the ``ema.`` entries of the state dict, saved with the checkpoint; diffusion_policy's EMA model) is updated after
every optimizer step; :meth:`predict` uses it. Every policy kind can keep one; only diffusion does by default.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from doughlab.policies.base import Obs, Policy, register
from doughlab.policies.ema import check_decay
from doughlab.policies.encoders import ACTIVATIONS, EncoderConfig
from doughlab.policies.setting import Setting
from doughlab.policies.temporal_unet import MLPDenoiser, TemporalUNet

DENOISERS = ("auto", "mlp", "unet")
PREDICTIONS = ("epsilon", "sample")
BETA_SCHEDULES = ("squaredcos_cap_v2", "linear", "scaled_linear")
SPACINGS = ("trailing", "leading", "linspace")


@dataclass
class DiffusionConfig:
    """``diffusion`` hyper-parameters.

    ``denoiser``: ``mlp``, ``unet`` or ``auto`` (the U-Net for chunks of ``unet_min_horizon`` or more steps,
    else the MLP; chosen with ``doughlab toy``, see README "Diffusion policy"). ``hidden``: the MLP's widths;
    ``unet_*``: channels per level, kernel size and GroupNorm groups. ``train_timesteps`` T of the DDPM
    schedule, ``inference_steps`` DDIM steps. ``setting``: observation window and action chunk (H =
    ``setting.chunk``; the denoiser works on the whole flat chunk). ``samples``: chunks drawn per observation
    (1: one draw, as Chi et al.; N > 1: the draw of highest Gaussian-kernel density among the N, bandwidth
    ``mode_bandwidth`` in RMS normalized-action units; an inference setting, overridable when a checkpoint is
    loaded). ``mean_shift_steps``: with N > 1, that many mean-shift iterations from the mode (the
    Gaussian-kernel weighted mean of the N draws, bandwidth ``mean_shift_bandwidth``; 0: the mode itself; inference
    only). ``noise_draws``: noised copies of each training sample per step, each with its own ε and t (the
    encoder runs once per sample; 1: Chi et al.; K > 1 averages K draws of the DDPM loss per sample, as IBC's
    loss sees many negatives per sample).
    """

    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    setting: Setting = field(default_factory=Setting)
    denoiser: str = "auto"
    unet_min_horizon: int = 8
    hidden: tuple[int, ...] = (256, 256, 256)
    activation: str = "relu"
    unet_channels: tuple[int, ...] = (64, 128)
    unet_kernel: int = 5
    unet_groups: int = 8
    time_dim: int = 64
    train_timesteps: int = 100
    inference_steps: int = 10
    timestep_spacing: str = "trailing"
    beta_schedule: str = "squaredcos_cap_v2"
    clip_sample: bool = True
    prediction: str = "epsilon"
    ema_decay: float = 0.995
    noise_draws: int = 1
    samples: int = 1
    mode_bandwidth: float = 0.1
    mean_shift_steps: int = 0
    mean_shift_bandwidth: float = 0.03

    def __post_init__(self) -> None:
        if self.denoiser not in DENOISERS:
            raise ValueError(f"diffusion denoiser must be one of {list(DENOISERS)}, got {self.denoiser!r}")
        if self.prediction not in PREDICTIONS:
            raise ValueError(f"prediction must be one of {list(PREDICTIONS)}, got {self.prediction!r}")
        if self.beta_schedule not in BETA_SCHEDULES:
            raise ValueError(f"beta_schedule must be one of {list(BETA_SCHEDULES)}, got {self.beta_schedule!r}")
        if self.timestep_spacing not in SPACINGS:
            raise ValueError(f"timestep_spacing must be one of {list(SPACINGS)}, got {self.timestep_spacing!r}")
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"unknown activation {self.activation!r}; choose one of {sorted(ACTIVATIONS)}")
        if not self.hidden or min(self.hidden) < 1:
            raise ValueError(f"hidden widths must be positive, got {self.hidden}")
        if not self.unet_channels or any(c < 1 or c % self.unet_groups for c in self.unet_channels):
            raise ValueError(f"unet_channels {self.unet_channels} must be positive multiples of "
                             f"unet_groups={self.unet_groups}")
        if self.unet_kernel < 1 or self.unet_kernel % 2 == 0:
            raise ValueError(f"unet_kernel must be odd and positive, got {self.unet_kernel}")
        if self.train_timesteps < 2:
            raise ValueError(f"train_timesteps must be ≥ 2, got {self.train_timesteps}")
        if not 1 <= self.inference_steps <= self.train_timesteps:
            raise ValueError(f"inference_steps must be in [1, train_timesteps={self.train_timesteps}], "
                             f"got {self.inference_steps}")
        check_decay(self.ema_decay)
        if self.noise_draws < 1:
            raise ValueError(f"noise_draws must be ≥ 1, got {self.noise_draws}")
        if self.samples < 1 or not self.mode_bandwidth > 0:
            raise ValueError(f"need samples ≥ 1 and mode_bandwidth > 0; got {self.samples}, {self.mode_bandwidth}")
        if self.mean_shift_steps < 0 or not self.mean_shift_bandwidth > 0:
            raise ValueError(f"need mean_shift_steps ≥ 0 and mean_shift_bandwidth > 0; got "
                             f"{self.mean_shift_steps}, {self.mean_shift_bandwidth}")
        if self.unet_min_horizon < 1 or self.time_dim < 4 or self.time_dim % 2:
            raise ValueError(f"need unet_min_horizon ≥ 1 and an even time_dim ≥ 4; got "
                             f"{self.unet_min_horizon}, {self.time_dim}")


def _schedulers(cfg: DiffusionConfig):
    """(DDPM training scheduler, DDIM sampling scheduler with ``inference_steps`` set)."""
    from diffusers.schedulers.scheduling_ddim import DDIMScheduler
    from diffusers.schedulers.scheduling_ddpm import DDPMScheduler

    kw = dict(num_train_timesteps=cfg.train_timesteps, beta_schedule=cfg.beta_schedule,
              clip_sample=cfg.clip_sample, prediction_type=cfg.prediction)
    ddpm = DDPMScheduler(**kw)
    ddim = DDIMScheduler(**kw, set_alpha_to_one=True, timestep_spacing=cfg.timestep_spacing)
    ddim.set_timesteps(cfg.inference_steps)
    return ddpm, ddim


@register
class DiffusionPolicy(Policy):
    """DDPM-trained, DDIM-sampled action-chunk diffusion with an EMA of the weights."""

    kind = "diffusion"
    config_cls = DiffusionConfig

    def __init__(self, spec, action_dim, normalizer, config: DiffusionConfig):
        super().__init__(spec, action_dim, normalizer, config)
        H = self.horizon = self.chunk  # the base class checked that action_dim is a multiple of it
        use_unet = config.denoiser == "unet" or (config.denoiser == "auto" and H >= config.unet_min_horizon)
        self.denoiser_kind = "unet" if use_unet else "mlp"
        if use_unet:
            self.denoiser: nn.Module = TemporalUNet(H, action_dim // H, self.feature_dim, tuple(config.unet_channels),
                                                    config.unet_kernel, config.unet_groups, config.time_dim)
        else:
            self.denoiser = MLPDenoiser(action_dim, self.feature_dim, tuple(config.hidden), config.time_dim,
                                        config.activation)
        self.train_scheduler, self.sampler = _schedulers(config)
        self._init_ema()

    # -- training -------------------------------------------------------------------------------------
    def loss(self, obs: Obs, action: Tensor, generator: torch.Generator | None = None):
        x, _ = self.prepare_obs(obs)
        K = self.config.noise_draws
        a0 = self.prepare_action(action)  # (B, H·A)
        feats = self.encoder(x)
        if K > 1:  # K noised copies of each sample, each its own (ε, t); the features are shared
            a0, feats = a0.repeat_interleave(K, dim=0), feats.repeat_interleave(K, dim=0)
        noise = torch.randn(a0.shape, generator=generator, device=a0.device)
        t = torch.randint(0, self.config.train_timesteps, (a0.shape[0],), generator=generator, device=a0.device)
        noisy = self.train_scheduler.add_noise(a0, noise, t)
        target = noise if self.config.prediction == "epsilon" else a0
        loss = F.mse_loss(self.denoiser(noisy, t, feats), target)
        return loss, {f"{self.config.prediction}_mse": loss.item()}

    # -- inference -----------------------------------------------------------------------------------
    def _act(self, feats: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """Normalized chunks ``(B, H·A)`` given features ``(B, F)``: one DDIM sample from Gaussian noise, or with
        ``samples`` = N > 1 the :func:`kde_mode` of N samples (refined by :func:`mean_shift` when
        ``mean_shift_steps`` > 0)."""
        N = self.config.samples
        if N == 1:
            return self._sample(feats, generator)
        B = feats.shape[0]
        candidates = self._sample(feats.repeat_interleave(N, dim=0), generator).reshape(B, N, -1)
        mode = kde_mode(candidates, self.config.mode_bandwidth)
        if self.config.mean_shift_steps:
            mode = mean_shift(mode, candidates, self.config.mean_shift_bandwidth, self.config.mean_shift_steps)
        return mode

    def _sample(self, feats: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """DDIM sample of normalized chunks ``(B, H·A)`` from Gaussian noise given features ``(B, F)``."""
        B = feats.shape[0]
        x = torch.randn((B, self.action_dim), generator=generator, device=feats.device)
        for t in self.sampler.timesteps:
            eps = self.denoiser(x, t.to(feats.device).expand(B), feats)
            x = self.sampler.step(eps, t, x, eta=0.0).prev_sample
        return x


def kde_mode(candidates: Tensor, bandwidth: float) -> Tensor:
    """The candidate of highest Gaussian-kernel density among its batch's: ``candidates (B, N, D)`` → ``(B, D)``.

    density_i = Σ_j exp(−r²_ij / (2h²)), r_ij the RMS distance ‖a_i − a_j‖ / √D, h = ``bandwidth``; ties go to
    the first. Near a discontinuity, where the samples split between two levels, it returns one from the larger
    group instead of a random one; with two equally likely modes it returns a sample in one of them (a mean or
    median would land between them)."""
    D = candidates.shape[-1]
    r2 = torch.cdist(candidates, candidates).square() / D
    density = torch.exp(-r2 / (2.0 * bandwidth ** 2)).sum(dim=-1)  # (B, N)
    best = density.argmax(dim=1)
    return candidates[torch.arange(candidates.shape[0], device=candidates.device), best]


def mean_shift(start: Tensor, candidates: Tensor, bandwidth: float, steps: int) -> Tensor:
    """``steps`` mean-shift iterations from ``start (B, D)`` over ``candidates (B, N, D)`` → ``(B, D)``.

    m ← Σ_j w_j a_j / Σ_j w_j, w_j = exp(−r²_j / (2h²)), r_j the RMS distance ‖m − a_j‖ / √D, h = ``bandwidth``:
    the local mean of the draws around the mode, which averages out the spread of the draws of one group (a
    softmax over j, so far-away draws underflow to weight 0 without a division by zero)."""
    D = candidates.shape[-1]
    m = start
    for _ in range(steps):
        r2 = (candidates - m[:, None, :]).square().sum(-1) / D  # (B, N)
        w = torch.softmax(-r2 / (2.0 * bandwidth ** 2), dim=1)
        m = (w[..., None] * candidates).sum(1)
    return m
