"""Denoisers ε_θ(aₜ, t, f) for the diffusion policy: an MLP and a 1-D temporal U-Net with FiLM conditioning.

Both map a noisy flat action chunk ``(B, H·A)`` (row-major ``(H, A)``), diffusion timesteps ``(B,)`` and
encoder features ``(B, F)`` to the predicted noise ``(B, H·A)``. The conditioning vector is
``[MLP(sinusoidal(t)), f]``.

- :class:`MLPDenoiser`: an MLP over the flat chunk aₜ whose hidden layers are FiLM-modulated by the
  conditioning vector (for short chunks).
- :class:`TemporalUNet`: convolutions along the chunk's H steps (channels = A), as in Chi et al. 2023: per
  level two residual blocks (conv → GroupNorm → Mish, twice) whose first conv's output is modulated by
  FiLM (scale, bias from the conditioning vector), a stride-2 downsampling, the mirrored up path with skip
  connections. H is zero-padded to a multiple of 2^(levels−1) and the output cropped back.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from doughlab.policies.encoders import activation_module


class SinusoidalEmbedding(nn.Module):
    """Timesteps ``(B,)`` → ``(B, dim)``: [sin(t·ωᵢ), cos(t·ωᵢ)], ωᵢ = 10000^(−i/(dim/2−1))."""

    def __init__(self, dim: int):
        super().__init__()
        if dim < 4 or dim % 2:
            raise ValueError(f"timestep embedding dimension must be even and ≥ 4, got {dim}")
        half = dim // 2
        self.register_buffer("freqs", torch.exp(-math.log(10000.0) * torch.arange(half) / (half - 1)),
                             persistent=False)

    def forward(self, t: Tensor) -> Tensor:
        arg = t.float()[:, None] * self.freqs
        return torch.cat([arg.sin(), arg.cos()], dim=-1)


class MLPDenoiser(nn.Module):
    """ε = Linear(h_L), h_{l+1} = act(W_l·h_l·(1 + γ_l(c)) + β_l(c)), h₀ = aₜ: an MLP over the flat chunk
    with every hidden layer FiLM-modulated by c = [MLP(sinusoidal(t)), f]."""

    def __init__(self, flat_dim: int, feature_dim: int, hidden: tuple[int, ...], time_dim: int = 64,
                 activation: str = "relu"):
        super().__init__()
        self.time = nn.Sequential(SinusoidalEmbedding(time_dim), nn.Linear(time_dim, 2 * time_dim), nn.Mish(),
                                  nn.Linear(2 * time_dim, time_dim))
        sizes = [flat_dim, *hidden]
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in zip(sizes[:-1], sizes[1:], strict=True))
        self.films = nn.ModuleList(nn.Linear(time_dim + feature_dim, 2 * b) for b in hidden)
        self.act = activation_module(activation)
        self.out = nn.Linear(hidden[-1], flat_dim)

    def forward(self, x: Tensor, t: Tensor, feats: Tensor) -> Tensor:
        cond = torch.cat([self.time(t), feats], dim=-1)
        h = x
        for layer, film in zip(self.layers, self.films, strict=True):
            scale, bias = film(cond).chunk(2, dim=-1)
            h = self.act(layer(h) * (1 + scale) + bias)
        return self.out(h)


class ConvNormMish(nn.Sequential):
    """Conv1d (same length) → GroupNorm → Mish on ``(B, C, H)``."""

    def __init__(self, c_in: int, c_out: int, kernel: int, groups: int):
        super().__init__(nn.Conv1d(c_in, c_out, kernel, padding=kernel // 2), nn.GroupNorm(groups, c_out), nn.Mish())


class FiLMResBlock(nn.Module):
    """Two :class:`ConvNormMish`; the first's output is ``scale·h + bias`` with (scale, bias) = Linear(cond)."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel: int, groups: int):
        super().__init__()
        self.conv1 = ConvNormMish(c_in, c_out, kernel, groups)
        self.conv2 = ConvNormMish(c_out, c_out, kernel, groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * c_out))
        self.skip = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: Tensor, cond: Tensor) -> Tensor:
        scale, bias = self.film(cond).unsqueeze(-1).chunk(2, dim=1)  # (B, C, 1) each
        h = self.conv1(x) * scale + bias
        return self.conv2(h) + self.skip(x)


class TemporalUNet(nn.Module):
    """1-D U-Net over the chunk's time axis (see module docstring); ``channels`` per level."""

    def __init__(self, horizon: int, action_dim: int, feature_dim: int, channels: tuple[int, ...] = (64, 128),
                 kernel: int = 5, groups: int = 8, time_dim: int = 64):
        super().__init__()
        if not channels or any(c % groups for c in channels):
            raise ValueError(f"U-Net channels {channels} must be non-empty multiples of groups={groups}")
        self.horizon, self.action_dim = horizon, action_dim
        self.multiple = 2 ** (len(channels) - 1)
        self.time = nn.Sequential(SinusoidalEmbedding(time_dim), nn.Linear(time_dim, 4 * time_dim), nn.Mish(),
                                  nn.Linear(4 * time_dim, time_dim))
        cond = time_dim + feature_dim
        self.down = nn.ModuleList()
        c_prev = action_dim
        for i, c in enumerate(channels):
            last = i == len(channels) - 1
            self.down.append(nn.ModuleList([FiLMResBlock(c_prev, c, cond, kernel, groups),
                                            FiLMResBlock(c, c, cond, kernel, groups),
                                            nn.Identity() if last else nn.Conv1d(c, c, 3, stride=2, padding=1)]))
            c_prev = c
        self.mid = nn.ModuleList([FiLMResBlock(c_prev, c_prev, cond, kernel, groups) for _ in range(2)])
        self.up = nn.ModuleList()
        for c_skip, c in zip(reversed(channels[1:]), reversed(channels[:-1]), strict=True):
            self.up.append(nn.ModuleList([FiLMResBlock(2 * c_skip, c, cond, kernel, groups),
                                          FiLMResBlock(c, c, cond, kernel, groups),
                                          nn.ConvTranspose1d(c, c, 4, stride=2, padding=1)]))
        self.final = nn.Sequential(ConvNormMish(channels[0], channels[0], kernel, groups),
                                   nn.Conv1d(channels[0], action_dim, 1))

    def forward(self, x: Tensor, t: Tensor, feats: Tensor) -> Tensor:
        B = x.shape[0]
        h = x.reshape(B, self.horizon, self.action_dim).transpose(1, 2)  # (B, A, H)
        pad = -self.horizon % self.multiple
        if pad:
            h = nn.functional.pad(h, (0, pad))
        cond = torch.cat([self.time(t), feats], dim=-1)
        skips = []
        for block1, block2, down in self.down:
            h = block2(block1(h, cond), cond)
            skips.append(h)
            h = down(h)
        for block in self.mid:
            h = block(h, cond)
        for block1, block2, upsample in self.up:  # the shallowest skip is left unused (as Chi et al.)
            h = block2(block1(torch.cat([h, skips.pop()], dim=1), cond), cond)
            h = upsample(h)
        out = self.final(h)[..., :self.horizon]  # (B, A, H)
        return out.transpose(1, 2).reshape(B, -1)
