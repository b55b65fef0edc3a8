"""Explicit behavioural cloning: an MLP head on the encoder features.

- ``bc`` (:class:`BCPolicy`): deterministic regression, loss = MSE between the predicted and the expert
  action in normalized [−1, 1] units (seed eq. 1).
- ``bc-gaussian`` (:class:`GaussianBCPolicy`): the head outputs a mean and a log standard deviation per
  action dimension; loss = Gaussian negative log-likelihood of the expert action (seed eq. 2–3);
  ``predict`` returns the mean.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import Tensor

from doughlab.policies.base import Obs, Policy, register
from doughlab.policies.ema import check_decay
from doughlab.policies.encoders import EncoderConfig, mlp
from doughlab.policies.setting import Setting


@dataclass
class BCConfig:
    """Explicit BC hyper-parameters (``hidden``: widths of the head's hidden layers; ``setting``: observation
    window and action chunk, the head outputs the whole flat chunk)."""

    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    setting: Setting = field(default_factory=Setting)
    hidden: tuple[int, ...] = (256, 256, 256)
    activation: str = "relu"
    # Gaussian head only: log σ is clamped to this range (normalized action units)
    min_log_std: float = -7.0
    max_log_std: float = 1.0
    ema_decay: float = 0.0  # > 0: predict with an EMA of the weights (``policies.ema``; diffusion's default 0.995)

    def __post_init__(self) -> None:
        check_decay(self.ema_decay)


@register
class BCPolicy(Policy):
    """MSE behavioural cloning."""

    kind = "bc"
    config_cls = BCConfig
    n_outputs_per_dim = 1

    def __init__(self, spec, action_dim, normalizer, config: BCConfig):
        super().__init__(spec, action_dim, normalizer, config)
        self.head = mlp([self.feature_dim, *config.hidden, self.n_outputs_per_dim * action_dim], config.activation)
        self._init_ema()

    def loss(self, obs: Obs, action: Tensor, generator: torch.Generator | None = None):
        x, _ = self.prepare_obs(obs)
        target = self.prepare_action(action)
        pred = self.head(self.encoder(x))
        loss = (pred - target).square().mean()
        return loss, {"mse": loss.item()}

    def _act(self, feats: Tensor, generator=None) -> Tensor:
        return self.head(feats)


@register
class GaussianBCPolicy(BCPolicy):
    """Gaussian-head behavioural cloning trained by negative log-likelihood."""

    kind = "bc-gaussian"
    n_outputs_per_dim = 2

    def distribution(self, feats: Tensor) -> tuple[Tensor, Tensor]:
        """Mean ``(B, A)`` and log σ ``(B, A)`` in normalized action units."""
        mean, log_std = self.head(feats).chunk(2, dim=-1)
        return mean, log_std.clamp(self.config.min_log_std, self.config.max_log_std)

    def loss(self, obs: Obs, action: Tensor, generator: torch.Generator | None = None):
        x, _ = self.prepare_obs(obs)
        target = self.prepare_action(action)
        mean, log_std = self.distribution(self.encoder(x))
        nll = 0.5 * ((target - mean) / log_std.exp()).square() + log_std + 0.5 * math.log(2 * math.pi)
        loss = nll.sum(-1).mean()
        return loss, {"nll": loss.item(), "mse": (mean - target).detach().square().mean().item()}

    def _act(self, feats: Tensor, generator=None) -> Tensor:
        return self.distribution(feats)[0]
